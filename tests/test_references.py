"""References: exact derivatives, the preview layout, bounds checks, bad input."""

import re

import numpy as np
import pytest
from pydrake.trajectories import PiecewisePolynomial

from drake_arm.references import (
    ReferenceSource,
    Sinusoid,
    TrajectoryReference,
    preview_width,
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
    with pytest.raises(ValueError, match=r"trajectory has shape \(2, 2\); expected \(n, 1\)"):
        TrajectoryReference(PiecewisePolynomial(np.zeros((2, 2))))


def test_reference_source_ports_follow_the_preview_layout():
    reference = Sinusoid()
    source = ReferenceSource(reference, horizon_steps=5, step=0.1)
    context = source.CreateDefaultContext()
    context.SetTime(2.3)
    q, v, _ = reference.evaluate(2.3)
    np.testing.assert_allclose(source.get_output_port_desired_state().Eval(context), [*q, *v])
    q_ref, v_ref, vdot_ref = unpack_preview(source.get_output_port_preview().Eval(context), 2)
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


# --- n joints ---------------------------------------------------------------------------


def test_preview_width_is_three_entries_per_joint():
    assert [preview_width(n) for n in (1, 2, 3, 7)] == [3, 6, 9, 21]
    for bad in (0, -1, 2.0, True):
        with pytest.raises(ValueError, match=rf"num_joints = {bad!r} .*integer >= 1"):
            preview_width(bad)
    with pytest.raises(ValueError, match=r"preview has 10 entries.*num_joints = 3.*3·n = 9"):
        unpack_preview(np.zeros(10), 3)


def test_three_joint_sinusoid_derivatives_match_finite_differences():
    reference = Sinusoid(
        offset=(0.1, -0.2, 0.3), amplitude=(0.4, 0.3, -0.7), frequency=(0.8, 1.3, -2.1),
        phase=(1.0, 0.0, -0.4),
    )  # fmt: skip
    assert reference.num_joints == 3
    for t in (0.0, 0.7, 13.1):
        q, v, vdot = reference.evaluate(t)
        assert q.shape == v.shape == vdot.shape == (3,)
        np.testing.assert_allclose(v, _central(lambda s: reference.evaluate(s)[0], t), atol=1e-8)
        np.testing.assert_allclose(vdot, _central(lambda s: reference.evaluate(s)[1], t), atol=1e-8)
        # Each joint on its own, written out with math (no vector code).
        for i in range(3):
            a, A = reference.offset[i], reference.amplitude[i]
            w, phi = reference.frequency[i], reference.phase[i]
            assert q[i] == pytest.approx(a + A * np.sin(w * t + phi), abs=1e-15)
    rows = reference.evaluate_many(np.array([0.0, 0.7]))
    assert rows.shape == (2, 9)
    np.testing.assert_allclose(rows[1], np.concatenate(reference.evaluate(0.7)), atol=1e-15)


def test_sinusoid_scalars_broadcast_to_the_n_the_sequences_fix():
    reference = Sinusoid(offset=0.1, amplitude=(1.0, 2.0, 3.0), frequency=(1, 1, 1), phase=0)
    assert reference.offset == (0.1,) * 3 and reference.phase == (0.0,) * 3
    assert Sinusoid(amplitude=0.0).amplitude == (0.0, 0.0)  # the defaults fix n = 2
    with pytest.raises(ValueError, match=r"every field is one number.*number of joints"):
        Sinusoid(offset=0.0, amplitude=0.1, frequency=1.0, phase=0.0)
    with pytest.raises(
        ValueError,
        match=r"Sinusoid\.frequency = \(1, 2\): give one number or one per joint \(3, as offset"
        r".*lengths offset 3, amplitude 3, frequency 2",
    ):
        Sinusoid(offset=(0, 0, 0), amplitude=(1, 2, 3), frequency=(1, 2), phase=0)
    with pytest.raises(ValueError, match=r"Sinusoid\.phase = \[\[0\.0\]\]: .*flat sequence"):
        Sinusoid(phase=[[0.0]])


def test_five_row_trajectory_preview_layout_matches_direct_evaluation():
    rng = np.random.default_rng(5)
    breaks = [0.0, 0.4, 1.0, 1.5]
    knots = rng.uniform(-1.0, 1.0, (5, len(breaks)))
    pp = PiecewisePolynomial.CubicWithContinuousSecondDerivatives(breaks, knots, True)
    reference = TrajectoryReference(pp)
    assert reference.num_joints == 5
    N, h = 4, 0.15
    source = ReferenceSource(reference, horizon_steps=N, step=h)
    assert source.num_joints == 5
    assert source.get_output_port_desired_state().size() == 10
    assert source.get_output_port_preview().size() == 15 * (N + 1)
    context = source.CreateDefaultContext()
    for t in (0.05, 0.9, 1.2):  # the last preview runs past the end: held, at rest
        context.SetTime(t)
        preview = source.get_output_port_preview().Eval(context)
        q_ref, v_ref, vdot_ref = unpack_preview(preview, 5)
        assert q_ref.shape == v_ref.shape == vdot_ref.shape == (N + 1, 5)
        for k in range(N + 1):
            s = t + k * h
            inside = s <= pp.end_time()
            node = preview[15 * k : 15 * (k + 1)]  # the raw layout: [q (5); v (5); v̇ (5)]
            np.testing.assert_allclose(node[:5], pp.value(min(s, 1.5)).ravel(), atol=1e-14)
            expected_v = pp.EvalDerivative(s, 1).ravel() if inside else np.zeros(5)
            expected_vdot = pp.EvalDerivative(s, 2).ravel() if inside else np.zeros(5)
            np.testing.assert_allclose(node[5:10], expected_v, atol=1e-13)
            np.testing.assert_allclose(node[10:], expected_vdot, atol=1e-12)
            np.testing.assert_array_equal(q_ref[k], node[:5])
            np.testing.assert_array_equal(v_ref[k], node[5:10])
            np.testing.assert_array_equal(vdot_ref[k], node[10:])
        desired = source.get_output_port_desired_state().Eval(context)
        np.testing.assert_array_equal(desired, preview[:10])
    assert any(t + N * h > pp.end_time() for t in (0.05, 0.9, 1.2))


def _bound_error(check) -> tuple[int, float, float]:
    """(joint, value, time) parsed from the bound error ``check()`` raises."""
    with pytest.raises(ValueError) as info:
        check()
    message = str(info.value)
    joint = int(re.search(r"joint (\d+)", message).group(1))
    value = float(re.search(r"q_ref = (-?[\d.e+-]+) rad", message).group(1))
    time = float(re.search(r"t = (-?[\d.e+-]+) s", message).group(1))
    return joint, value, time, message


def test_sinusoid_per_joint_bounds_name_joint_value_time_and_range():
    reference = Sinusoid(
        offset=(0.0, 0.5, 0.0), amplitude=(0.25, 0.25, -0.125), frequency=(1.0, 2.0, 3.0),
        phase=(0.0, 0.3, 0.0),
    )  # fmt: skip
    reference.check_within(lower=(-0.25, 0.25, -0.125), upper=(0.25, 0.75, 0.125))  # reached
    # Joint 2 peaks at 0.5 + 0.25 = 0.75 rad above its upper bound 0.7.
    joint, value, t, message = _bound_error(
        lambda: reference.check_within(lower=-1.0, upper=(1.0, 0.7, 1.0))
    )
    assert joint == 2 and value == pytest.approx(0.75) and "allowed [-1, 0.7] rad" in message
    assert reference.evaluate(t)[0][1] == pytest.approx(0.75, abs=1e-4)  # the time is right
    assert 0 <= t < 2 * np.pi / 2.0  # the first such time
    # Joint 3 (A < 0) dips to −0.1 rad below its lower bound 0.
    joint, value, t, message = _bound_error(
        lambda: reference.check_within(lower=(-1.0, -1.0, 0.0), upper=1.0)
    )
    assert joint == 3 and value == pytest.approx(-0.125) and "allowed [0, 1] rad" in message
    assert reference.evaluate(t)[0][2] == pytest.approx(-0.125, abs=1e-4)
    # The symmetric form still works and names the joint.
    with pytest.raises(
        ValueError, match=r"joint 2: \|offset\| \+ \|amplitude\| = 0.75 rad; allowed <= 0.7 rad"
    ):
        reference.check_within(0.7)
    with pytest.raises(ValueError, match=r"upper = \(1\.0, 2\.0\) .*one per joint \(3\)"):
        reference.check_within(lower=0.0, upper=(1.0, 2.0))
    with pytest.raises(ValueError, match=r"joint 2 has lower = 0\.5 >= upper = 0\.5"):
        reference.check_within(lower=(0.0, 0.5, 0.0), upper=0.5)
    with pytest.raises(ValueError, match=r"either limit or lower and upper"):
        reference.check_within(1.0, lower=-1.0, upper=1.0)


def test_trajectory_per_joint_bounds_report_the_first_sample_outside():
    # Five joints, joint 4 ramps 0 → 2 rad over [0, 1] s; bounds [-1, 1.5] on joint 4.
    values = np.zeros((5, 2))
    values[3, 1] = 2.0
    values[4, :] = -0.5
    reference = TrajectoryReference(PiecewisePolynomial.FirstOrderHold([0.0, 1.0], values))
    lower, upper = [-1.0, -1.0, -1.0, -1.0, -0.6], [1.0, 1.0, 1.0, 1.5, 0.0]
    joint, value, t, message = _bound_error(
        lambda: reference.check_within(lower=lower, upper=upper, samples=101)
    )
    # The oracle: the first of the 101 samples where 2·t > 1.5, i.e. t = 0.76 s.
    assert joint == 4 and t == pytest.approx(0.76) and value == pytest.approx(1.52)
    assert "allowed [-1, 1.5] rad" in message
    reference.check_within(lower=lower, upper=[1.0, 1.0, 1.0, 2.0, 0.0])  # inside everywhere
    joint, value, t, _ = _bound_error(lambda: reference.check_within(lower=-0.4, upper=2.0))
    assert (joint, value, t) == (5, -0.5, 0.0)  # joint 5 sits at −0.5 < −0.4 from the start
