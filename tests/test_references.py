"""References: exact derivatives, the preview layout, bounds checks, bad input."""

import numpy as np
import pytest
from pydrake.trajectories import PiecewisePolynomial

from drake_arm.references import (
    ReferenceSource,
    Sinusoid,
    TrajectoryReference,
    unpack_preview,
)


def _central(f, t, eps=1e-6):
    return (f(t + eps) - f(t - eps)) / (2 * eps)


def test_sinusoid_derivatives_match_finite_differences():
    reference = Sinusoid(offset=(0.1, -0.2), amplitude=(0.4, 0.3), frequency=(0.8, 1.3), phase=1.0)
    for t in (0.0, 0.7, 13.1):
        q, v, vdot = reference.evaluate(t)
        np.testing.assert_allclose(v, _central(lambda s: reference.evaluate(s)[0], t), atol=1e-8)
        np.testing.assert_allclose(vdot, _central(lambda s: reference.evaluate(s)[1], t), atol=1e-8)
    # Hand value: a + A·sin(φ) at t = 0.
    np.testing.assert_allclose(
        reference.evaluate(0.0)[0], [0.1 + 0.4 * np.sin(1), -0.2 + 0.3 * np.sin(1)]
    )


def test_vectorised_evaluation_equals_one_time_at_a_time():
    times = np.linspace(-1.0, 7.0, 9)
    knots = np.array([[0.0, 0.5, -0.2, 0.1], [0.0, -0.3, 0.4, 0.0]])
    trajectory = TrajectoryReference(
        PiecewisePolynomial.CubicShapePreserving([0, 1, 2, 3], knots, True)
    )
    for reference in (Sinusoid(), trajectory):
        rows = reference.evaluate_many(times)
        assert rows.shape == (len(times), 6)
        for t, row in zip(times, rows, strict=True):
            np.testing.assert_allclose(
                row, np.concatenate(reference.evaluate(t)), rtol=0, atol=1e-15
            )


def test_trajectory_reference_uses_the_trajectorys_derivatives_and_holds_outside():
    knots = np.array([[0.0, 0.5, -0.2], [0.0, -0.3, 0.4]])
    pp = PiecewisePolynomial.CubicShapePreserving([0.0, 1.0, 2.0], knots, True)
    reference = TrajectoryReference(pp)
    q, v, vdot = reference.evaluate(0.6)
    np.testing.assert_allclose(q, pp.value(0.6).ravel())
    np.testing.assert_allclose(v, pp.EvalDerivative(0.6, 1).ravel())
    np.testing.assert_allclose(vdot, pp.EvalDerivative(0.6, 2).ravel())
    q, v, vdot = reference.evaluate(5.0)
    np.testing.assert_allclose(q, knots[:, -1])
    np.testing.assert_array_equal(v, [0.0, 0.0])
    with pytest.raises(ValueError, match=r"trajectory has shape \(3, 1\); expected \(2, 1\)"):
        TrajectoryReference(PiecewisePolynomial(np.zeros((3, 1))))


def test_reference_source_ports_follow_the_preview_layout():
    reference = Sinusoid()
    source = ReferenceSource(reference, horizon_steps=5, step=0.1)
    context = source.CreateDefaultContext()
    context.SetTime(2.3)
    q, v, _ = reference.evaluate(2.3)
    np.testing.assert_allclose(source.get_output_port_desired_state().Eval(context), [*q, *v])
    q_ref, v_ref, vdot_ref = unpack_preview(source.get_output_port_preview().Eval(context))
    assert q_ref.shape == (6, 2)
    for k in range(6):
        expected = reference.evaluate(2.3 + 0.1 * k)
        np.testing.assert_allclose(q_ref[k], expected[0], atol=1e-15)
        np.testing.assert_allclose(v_ref[k], expected[1], atol=1e-15)
        np.testing.assert_allclose(vdot_ref[k], expected[2], atol=1e-15)


def test_references_that_leave_the_angle_bounds_are_rejected():
    Sinusoid(offset=(1.0, 0.0), amplitude=(2.0, 0.5)).check_within(np.pi)
    with pytest.raises(
        ValueError, match=r"\|offset\| \+ \|amplitude\| = 3.3 rad; allowed <= 3.142"
    ):
        Sinusoid(offset=(1.0, 0.0), amplitude=(2.3, 0.5)).check_within(np.pi)
    pp = PiecewisePolynomial.FirstOrderHold([0.0, 1.0], np.array([[0.0, 4.0], [0.0, 0.0]]))
    # 4·t first exceeds π just after t = π/4 = 0.785 s (the first such sample).
    with pytest.raises(
        ValueError, match=r"leaves the angle bounds: \|q_ref\| = 3.14\d* rad at t = 0.78"
    ):
        TrajectoryReference(pp).check_within(np.pi)


@pytest.mark.parametrize(
    "kwargs, message",
    [
        (
            {"amplitude": (1.0, 2.0, 3.0)},
            r"Sinusoid.amplitude = \(1.0, 2.0, 3.0\): give one number",
        ),
        ({"frequency": (np.nan, 1.0)}, r"Sinusoid.frequency = .*every entry must be finite"),
    ],
)
def test_bad_sinusoids(kwargs, message):
    with pytest.raises(ValueError, match=message):
        Sinusoid(**kwargs)


def test_bad_reference_source_arguments():
    with pytest.raises(TypeError, match="reference must be a JointReference"):
        ReferenceSource("sine")
    with pytest.raises(ValueError, match=r"horizon_steps = -1: must be an integer >= 0"):
        ReferenceSource(Sinusoid(), horizon_steps=-1)
    with pytest.raises(ValueError, match=r"step = 0.0: must be a finite number > 0"):
        ReferenceSource(Sinusoid(), horizon_steps=5, step=0.0)
