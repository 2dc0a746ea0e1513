"""The NMPC's reference governor: a reference the torque limits cannot follow is tracked
scaled towards its centre, so the arm is not led where it cannot be held (issue 12)."""

import dataclasses

import numpy as np
import pytest

from drake_arm.arm_model import EquationsArmModel
from drake_arm.controllers.ocp import (
    GOVERNOR_BISECTIONS,
    NmpcConfig,
    _preview_nodes,
    make_checked_problem,
)
from drake_arm.references import Sinusoid
from tests.conftest import preview_at

MODEL = EquationsArmModel()


def _problems(reference, t, fraction):
    config = NmpcConfig(horizon=5, dt=0.01, prediction_step=0.1)
    governed = dataclasses.replace(config, reference_governor=fraction)
    preview = preview_at(reference, t, config)
    x0 = np.zeros(4)
    plain, report = make_checked_problem(x0, preview, config, MODEL)
    scaled, _ = make_checked_problem(x0, preview, governed, MODEL)
    return config, preview, plain, scaled, report


def test_an_unfollowable_reference_is_scaled_by_the_largest_factor_the_torque_allows():
    reference = Sinusoid(amplitude=(1.5, 1.5), frequency=(0.8, 1.3), phase=(np.pi / 2,) * 2)
    fraction = 0.7
    config, preview, plain, scaled, report = _problems(reference, 2.0, fraction)
    assert report.unfollowable
    limit = fraction * np.array(config.torque_limit)
    # One factor α about the centre (q = 0, at rest: the default terminal pose) for every
    # entry of the preview: positions and velocities ...
    nodes = _preview_nodes(preview, config)
    ratio = scaled.x_ref / nodes[:, :4]
    alpha = float(np.median(ratio))
    np.testing.assert_allclose(ratio, alpha, rtol=1e-12)
    assert 0.0 < alpha < 1.0
    # ... and its torque, by the model's inverse dynamics (an independent evaluation), is
    # within the fraction; a factor one bisection step larger is not.
    def torque(a):
        q, v, vdot = (a * nodes[:5, k : k + 2] for k in (0, 2, 4))
        return MODEL.inverse_dynamics(q, v, vdot)

    assert np.all(np.abs(torque(alpha)) <= limit + 1e-12)
    np.testing.assert_allclose(scaled.u_ref, torque(alpha), atol=1e-12)
    step = 2.0**-GOVERNOR_BISECTIONS
    assert np.any(np.abs(torque(alpha + step)) > limit)
    assert np.any(np.abs(plain.u_ref) >= np.array(config.torque_limit) - 1e-12)  # clipped


def test_a_reference_within_the_fraction_is_untouched():
    small = Sinusoid(amplitude=(0.1, 0.1), frequency=(0.5, 0.5))
    config, _, plain, scaled, report = _problems(small, 1.0, 0.7)
    assert np.all(np.abs(plain.u_ref) < 0.7 * np.array(config.torque_limit))
    np.testing.assert_array_equal(scaled.x_ref, plain.x_ref)
    np.testing.assert_array_equal(scaled.u_ref, plain.u_ref)


def test_bad_fraction_names_the_field():
    for value in (0.0, 1.5, True, "0.5"):
        with pytest.raises(ValueError, match="NmpcConfig.reference_governor"):
            NmpcConfig(reference_governor=value)


@pytest.mark.slow
def test_the_guarded_nmpc_keeps_the_arm_within_its_bounds_on_the_1_5_rad_reference():
    """The fault study's 1.5 rad reference (the paper's NMPC at dt = 0.01 s): the arm
    leaves its bounds at 3.78 s without the guards, and not with them (the defaults:
    the reference governor and the terminal hold at 0.9; tests/test_terminal_hold.py)."""
    from drake_arm.diagram import SimulateClosedLoop
    from drake_arm.studies.fault_study import fault_study_scenarios

    runs = fault_study_scenarios(
        0.01, 5.0, cases=["reference 1.5 rad, unguarded", "reference 1.5 rad"]
    )
    (plain, guarded) = [s for _, s in runs if s.controller.kind == "nmpc"]
    assert plain.controller.reference_governor is None
    assert plain.controller.terminal_hold is None
    assert guarded.controller_config().reference_governor == 0.9
    assert guarded.controller_config().terminal_hold == 0.9
    left = SimulateClosedLoop(plain)
    kept = SimulateClosedLoop(guarded)
    assert left.left_bounds_time is not None and left.left_bounds_time < 4.0
    assert kept.completed and kept.left_bounds_time is None
    limits = guarded.limits
    assert np.all(np.abs(kept.x[:, :2]) <= np.array(limits.position_upper))
