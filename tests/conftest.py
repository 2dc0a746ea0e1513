"""Shared test helpers: a seeded random generator, random arm states, NMPC previews."""

import numpy as np
import pytest

from drake_arm.references import ReferenceSource

# NMPC bounds so wide that no constraint is ever active: the OCP is unconstrained.
UNCONSTRAINED = dict(position_lower=-1e3, position_upper=1e3, velocity_limit=1e3, torque_limit=1e3)


@pytest.fixture
def rng():
    """A fixed-seed generator, so every test sees the same 'random' samples."""
    return np.random.default_rng(20261214)


def random_states(rng, n, angle=np.pi, speed=5.0):
    """n states [θ1, θ2, θ̇1, θ̇2] drawn uniformly inside the given bounds."""
    lo = np.array([-angle, -angle, -speed, -speed])
    return rng.uniform(lo, -lo, size=(n, 4))


def preview_at(reference, t, config):
    """The ``reference_preview`` input an NmpcController with ``config`` sees at time t.

    A copy: tests may change it (e.g. to inject a NaN)."""
    source = ReferenceSource(reference, horizon_steps=config.horizon, step=config.h)
    context = source.CreateDefaultContext()
    context.SetTime(t)
    return source.get_output_port_preview().Eval(context).copy()
