"""Physical parameters of the two-link arm (the paper's Table 1)."""

from __future__ import annotations

import dataclasses
import math

from drake_arm.bounds import check_number


def check_positive_finite(owner: str, name: str, value: float) -> None:
    """Raise a ValueError naming ``owner.name`` unless ``value`` is finite and > 0 (a bool
    is not a number here: ``dt=True`` is a mistake, not 1 s)."""
    try:
        ok = not isinstance(value, bool) and math.isfinite(value) and value > 0
    except TypeError:
        ok = False
    if not ok:
        raise ValueError(
            f"{owner}.{name} = {value!r} is not allowed: it must be a finite number > 0"
        )


@dataclasses.dataclass(frozen=True)
class ArmParams:
    """Masses, lengths and gravity of the planar two-link arm.

    The masses are point masses at the link ends, which is what the inertia
    matrix of eqs. (5)-(8) describes. Defaults are the paper's Table 1.
    """

    M1: float = 1.0  # kg, point mass at the elbow (end of link 1)
    M2: float = 1.0  # kg, point mass at the end effector (end of link 2)
    L1: float = 1.0  # m, shoulder to elbow
    L2: float = 1.0  # m, elbow to end effector
    g: float = 9.81  # m/s², gravitational acceleration (acts along -z)

    def __post_init__(self):
        for field in dataclasses.fields(self):
            check_positive_finite("ArmParams", field.name, getattr(self, field.name))
            check_number("ArmParams", field.name, getattr(self, field.name), _KEYS[field.name])


# The bounds (bounds.LIMITS) of ArmParams' fields.
_KEYS = dict(M1="mass", M2="mass", L1="length", L2="length", g="gravity")
