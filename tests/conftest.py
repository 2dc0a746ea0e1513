"""Shared fixtures: a seeded random generator and random arm states."""

import numpy as np
import pytest


@pytest.fixture
def rng():
    """A fixed-seed generator, so every test sees the same 'random' samples."""
    return np.random.default_rng(20261214)


def random_states(rng, n, angle=np.pi, speed=5.0):
    """n states [θ1, θ2, θ̇1, θ̇2] drawn uniformly inside the given bounds."""
    lo = np.array([-angle, -angle, -speed, -speed])
    return rng.uniform(lo, -lo, size=(n, 4))
