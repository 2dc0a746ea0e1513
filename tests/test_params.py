"""ArmParams validation and defaults (Table 1)."""

import math

import pytest

from drake_arm import ArmParams


def test_defaults_are_table_1():
    p = ArmParams()
    assert (p.M1, p.M2, p.L1, p.L2, p.g) == (1.0, 1.0, 1.0, 1.0, 9.81)


@pytest.mark.parametrize("field", ["M1", "M2", "L1", "L2", "g"])
@pytest.mark.parametrize("value", [0.0, -1.0, math.nan, math.inf, "1.0"])
def test_bad_values_name_field_value_and_range(field, value):
    with pytest.raises(ValueError) as info:
        ArmParams(**{field: value})
    message = str(info.value)
    assert f"ArmParams.{field}" in message
    assert repr(value) in message
    assert "finite number > 0" in message


def test_package_exports_resolve_to_their_modules():
    import drake_arm
    from drake_arm.controllers.nmpc import NmpcController
    from drake_arm.controllers.pid import PidController

    assert drake_arm.PidController is PidController
    assert drake_arm.NmpcController is NmpcController
    for name in drake_arm.__all__:
        assert getattr(drake_arm, name) is not None, name
    with pytest.raises(AttributeError, match="no attribute 'Nope'"):
        drake_arm.Nope
