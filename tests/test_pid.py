"""The sampled PID baseline: its formula sample by sample, the hold, saturation,
anti-windup, and the closed loop against Drake's continuous PidController."""

import dataclasses
import math
import os
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest
from pydrake.systems.analysis import DiscreteTimeApproximation, Simulator
from pydrake.systems.controllers import PidController as DrakePidController
from pydrake.systems.framework import DiagramBuilder
from pydrake.systems.primitives import (
    ConstantVectorSource,
    Linearize,
    LinearSystem,
    LogVectorOutput,
)

from drake_arm import TwoLinkArm
from drake_arm.controllers.pid import (
    ANTI_WINDUP_MODES,
    FAULT_INDEX,
    PID_PRESETS,
    PidConfig,
    PidController,
    pid_preset,
)
from drake_arm.references import ReferenceSource, Sinusoid
from tests.conftest import random_states

REPO = Path(__file__).resolve().parent.parent


def sample(pid, context, x, x_ref):
    """Apply one periodic update with inputs (x, x_ref) to ``context``; return τ, s."""
    pid.get_input_port_estimated_state().FixValue(context, x)
    pid.get_input_port_desired_state().FixValue(context, x_ref)
    context.SetDiscreteState(pid.EvalUniquePeriodicDiscreteUpdate(context))
    return (
        pid.get_output_port_control().Eval(context).copy(),
        pid.get_output_port_saturated().Eval(context).copy(),
    )


# --- configuration ---------------------------------------------------------------------


def test_config_broadcasts_scalars_to_pairs():
    config = PidConfig(kp=3, ki=(1.0, 2.0), kd=np.float64(0.5), dt=0.01)
    assert config.kp == (3.0, 3.0) and config.ki == (1.0, 2.0) and config.kd == (0.5, 0.5)
    assert config.torque_limit == (20.0, 20.0) and config.anti_windup == "clamp"
    assert isinstance(config.dt, float)
    assert PidConfig(kp=np.array([1.0, 2.0]), ki=0, kd=0, dt=1).kp == (1.0, 2.0)


@pytest.mark.parametrize(
    "changes, expected",
    [
        ({"kp": -1.0}, r"PidConfig\.kp = -1\.0 .*joint 1 has -1\.0.*finite and >= 0"),
        ({"ki": (1.0, math.nan)}, r"PidConfig\.ki = \(1\.0, nan\).*joint 2 has nan"),
        ({"kd": math.inf}, r"PidConfig\.kd = inf.*finite and >= 0"),
        (
            {"kp": (1.0, 2.0, 3.0), "ki": (1.0, 2.0)},
            r"PidConfig\.ki = \(1\.0, 2\.0\).*2 entries.*3 numbers, as kp has",
        ),
        ({"kp": []}, r"PidConfig\.kp = \[\].*0 entries"),
        ({"kd": "20"}, r"PidConfig\.kd = '20'.*an entry is not a real number"),
        ({"ki": None}, r"PidConfig\.ki = None.*neither a number nor a sequence"),
        ({"kp": True}, r"PidConfig\.kp = True"),
        ({"dt": 0.0}, r"PidConfig\.dt = 0\.0 .*finite number > 0"),
        ({"dt": -0.01}, r"PidConfig\.dt = -0\.01 .*finite number > 0"),
        ({"dt": math.nan}, r"PidConfig\.dt = nan"),
        ({"dt": math.inf}, r"PidConfig\.dt = inf"),
        ({"torque_limit": 0.0}, r"PidConfig\.torque_limit = 0\.0 .*finite and > 0"),
        ({"torque_limit": (20.0, -1.0)}, r"PidConfig\.torque_limit = \(20\.0, -1\.0\)"),
        ({"anti_windup": "back-calculation"}, r"anti_windup = 'back-calculation'.*'clamp'"),
    ],
)
def test_config_rejects_bad_values_naming_field_value_and_range(changes, expected):
    arguments = dict(kp=1.0, ki=1.0, kd=1.0, dt=0.01) | changes
    with pytest.raises(ValueError, match=expected):
        PidConfig(**arguments)


def test_config_zero_gains_are_allowed():
    assert PidConfig(kp=0, ki=0, kd=0, dt=0.1).kp == (0.0, 0.0)


def test_presets_are_the_papers_gains():
    assert PID_PRESETS == ("table1", "table2_dt0.01", "table2_dt0.1")
    expected = {
        "table1": (500.0, 100.0, 20.0, 0.01),
        "table2_dt0.01": (400.0, 100.0, 20.0, 0.01),
        "table2_dt0.1": (30.0, 15.0, 1.2, 0.1),
    }
    for name, (kp, ki, kd, dt) in expected.items():
        config = pid_preset(name)
        assert (config.kp, config.ki, config.kd) == ((kp, kp), (ki, ki), (kd, kd))
        assert config.dt == dt and config.torque_limit == (20.0, 20.0)
        assert config.anti_windup == "none"  # the paper's external saturation
    changed = pid_preset("table1", dt=0.1, anti_windup="clamp")
    assert changed.dt == 0.1 and changed.anti_windup == "clamp" and changed.kp == (500.0, 500.0)
    with pytest.raises(ValueError, match=r"unknown PID preset 'table3'.*'table1'"):
        pid_preset("table3")
    with pytest.raises(ValueError, match=r"PidConfig\.dt = -1"):
        pid_preset("table1", dt=-1)


# --- the system, sample by sample -------------------------------------------------------


def test_ports_and_declarations():
    pid = PidController(PidConfig(kp=1, ki=1, kd=1, dt=0.01))
    assert pid.get_input_port_estimated_state().get_name() == "estimated_state"
    assert pid.get_input_port_desired_state().get_name() == "desired_state"
    assert pid.get_output_port_control().get_name() == "control"
    assert pid.get_output_port_saturated().get_name() == "saturated"
    assert [pid.get_input_port(i).size() for i in range(2)] == [4, 4]
    assert [pid.get_output_port(i).size() for i in range(2)] == [2, 2]
    # Zero-order hold: the outputs read state, so no algebraic loop is possible.
    assert not any(pid.HasDirectFeedthrough(i, j) for i in range(2) for j in range(2))
    assert pid.num_continuous_states() == 0
    timing = pid.GetUniquePeriodicDiscreteUpdateAttribute()  # exactly one periodic update
    assert timing.period_sec() == 0.01 and timing.offset_sec() == 0.0  # first sample at t = 0
    with pytest.raises(TypeError, match="config must be a PidConfig"):
        PidController({"kp": 1})


def test_proportional_only_output_is_kp_times_error_per_joint(rng):
    kp = np.array([3.0, 70.0])
    pid = PidController(PidConfig(kp=tuple(kp), ki=0, kd=0, dt=0.01, torque_limit=1e6))
    context = pid.CreateDefaultContext()
    np.testing.assert_array_equal(pid.get_output_port_control().Eval(context), [0, 0])
    for x, x_ref in zip(random_states(rng, 20), random_states(rng, 20), strict=True):
        torque, saturated = sample(pid, context, x, x_ref)
        for joint in range(2):  # written out per joint, independent of the vector code
            assert torque[joint] == pytest.approx(kp[joint] * (x_ref[joint] - x[joint]), 1e-14)
        np.testing.assert_array_equal(saturated, [0, 0])


def test_derivative_term_uses_the_velocity_error(rng):
    kd = (2.0, 5.0)
    pid = PidController(PidConfig(kp=0, ki=0, kd=kd, dt=0.01, torque_limit=1e6))
    context = pid.CreateDefaultContext()
    for x, x_ref in zip(random_states(rng, 10), random_states(rng, 10), strict=True):
        torque, _ = sample(pid, context, x, x_ref)
        expected = [kd[0] * (x_ref[2] - x[2]), kd[1] * (x_ref[3] - x[3])]
        np.testing.assert_allclose(torque, expected, rtol=1e-14)


def test_integral_grows_by_error_times_dt_per_sample(rng):
    ki, dt = np.array([2.0, 0.5]), 0.05
    pid = PidController(PidConfig(kp=0, ki=tuple(ki), kd=0, dt=dt, torque_limit=1e6))
    context = pid.CreateDefaultContext()
    running_sum = np.zeros(2)  # Σ_{j<k} e_j
    for x, x_ref in zip(random_states(rng, 15), random_states(rng, 15), strict=True):
        before = pid.get_integral(context)
        torque, _ = sample(pid, context, x, x_ref)
        error = x_ref[:2] - x[:2]
        # u_k uses I_k (the samples before k), then I grows by e_k·dt.
        np.testing.assert_allclose(torque, ki * running_sum * dt, rtol=1e-12, atol=1e-15)
        np.testing.assert_allclose(pid.get_integral(context) - before, error * dt, rtol=1e-12)
        running_sum += error
    np.testing.assert_allclose(pid.get_integral(context), running_sum * dt, rtol=1e-12)


def test_full_pid_sample_and_warm_integrator():
    pid = PidController(PidConfig(kp=(10, 20), ki=(1, 2), kd=(3, 4), dt=0.1, torque_limit=1e3))
    context = pid.CreateDefaultContext()
    pid.set_integral(context, [0.5, -0.25])
    torque, _ = sample(pid, context, [0.1, 0.2, 0.3, 0.4], [0.0, 0.5, 1.0, -1.0])
    # e = (-0.1, 0.3), ė = (0.7, -1.4), I = (0.5, -0.25)
    np.testing.assert_allclose(torque, [-1 + 0.5 + 2.1, 6 - 0.5 - 5.6], rtol=1e-14)
    np.testing.assert_allclose(pid.get_integral(context), [0.5 - 0.01, -0.25 + 0.03], rtol=1e-14)
    with pytest.raises(ValueError, match="integral"):
        pid.set_integral(context, [1.0, 2.0, 3.0])


def test_output_is_held_and_changes_only_at_sample_times():
    dt, kp = 0.1, 2.0
    reference = Sinusoid()
    builder = DiagramBuilder()
    pid = builder.AddSystem(PidController(PidConfig(kp=kp, ki=0, kd=0, dt=dt, torque_limit=1e3)))
    source = builder.AddSystem(ReferenceSource(reference))
    at_rest = builder.AddSystem(ConstantVectorSource(np.zeros(4)))
    builder.Connect(source.get_output_port_desired_state(), pid.get_input_port_desired_state())
    builder.Connect(at_rest.get_output_port(), pid.get_input_port_estimated_state())
    diagram = builder.Build()
    simulator = Simulator(diagram)
    pid_context = pid.GetMyContextFromRoot(simulator.get_context())

    def control_at(t):
        simulator.AdvanceTo(t)
        return pid.get_output_port_control().Eval(pid_context).copy()

    def expected(k):  # P-only with θ = 0: τ = Kp·θ_ref(k·dt)
        return kp * reference.evaluate(k * dt)[0]

    np.testing.assert_array_equal(control_at(0.0), [0, 0])  # nothing sampled yet
    epsilon = 1e-7
    for k in range(1, 6):
        held = control_at(k * dt - 0.6 * dt)
        np.testing.assert_allclose(held, expected(k - 1), rtol=1e-13)
        np.testing.assert_array_equal(control_at(k * dt - 0.2 * dt), held)
        np.testing.assert_array_equal(control_at(k * dt - epsilon), held)
        after = control_at(k * dt + epsilon)
        np.testing.assert_allclose(after, expected(k), rtol=1e-13)
        assert np.all(np.abs(after - held) > 1e-3)  # the reference moved: a real change


# --- saturation and anti-windup ---------------------------------------------------------


@pytest.mark.parametrize("anti_windup", ANTI_WINDUP_MODES)
def test_torque_never_exceeds_the_limit(rng, anti_windup):
    limit = np.array([20.0, 7.5])
    kp, ki, kd = np.array([500.0, 30.0]), np.array([100.0, 15.0]), np.array([20.0, 1.2])
    config = PidConfig(
        kp=tuple(kp), ki=tuple(ki), kd=tuple(kd), dt=0.1, torque_limit=tuple(limit),
        anti_windup=anti_windup,
    )  # fmt: skip
    pid = PidController(config)
    context = pid.CreateDefaultContext()
    saturations = 0
    for x, x_ref in zip(random_states(rng, 300), random_states(rng, 300), strict=True):
        integral = pid.get_integral(context)
        unsaturated = kp * (x_ref[:2] - x[:2]) + ki * integral + kd * (x_ref[2:] - x[2:])
        torque, saturated = sample(pid, context, x, x_ref)
        assert np.all(np.abs(torque) <= limit)
        np.testing.assert_array_equal(saturated, np.abs(unsaturated) > limit)
        inside = np.abs(unsaturated) <= limit
        np.testing.assert_allclose(torque[inside], unsaturated[inside], rtol=1e-12)
        np.testing.assert_array_equal(
            torque[~inside], np.sign(unsaturated[~inside]) * limit[~inside]
        )
        saturations += int(saturated.sum())
    assert 100 < saturations < 600  # both regimes were exercised


def test_clamp_stops_the_integrator_while_saturated_and_none_keeps_it_growing():
    x, x_ref = np.zeros(4), np.array([1.0, -1.0, 0.0, 0.0])  # e = (1, −1): Kp·e saturates
    dt, steps = 0.01, 10
    for mode in ANTI_WINDUP_MODES:
        pid = PidController(PidConfig(kp=100, ki=50, kd=0, dt=dt, anti_windup=mode))
        context = pid.CreateDefaultContext()
        for _ in range(steps):
            torque, saturated = sample(pid, context, x, x_ref)
            np.testing.assert_array_equal(torque, [20.0, -20.0])
            np.testing.assert_array_equal(saturated, [1.0, 1.0])
        integral = pid.get_integral(context)
        if mode == "clamp":
            np.testing.assert_array_equal(integral, [0.0, 0.0])
        else:
            np.testing.assert_allclose(integral, [steps * dt, -steps * dt], rtol=1e-12)


def test_clamp_integrates_when_that_unwinds_the_saturation():
    # A wound-up integrator keeps joint 1 saturated at +20 N·m although e < 0:
    # integrating e reduces u, so conditional integration must allow it.
    pid = PidController(PidConfig(kp=10, ki=100, kd=0, dt=0.1, anti_windup="clamp"))
    context = pid.CreateDefaultContext()
    pid.set_integral(context, [1.0, 0.0])
    x, x_ref = np.array([0.05, 0.0, 0, 0]), np.zeros(4)  # e = (−0.05, 0)
    torque, saturated = sample(pid, context, x, x_ref)
    assert torque[0] == 20.0 and saturated[0] == 1.0  # u = −0.5 + 100 = 99.5
    assert pid.get_integral(context)[0] == pytest.approx(1.0 - 0.005, abs=1e-15)
    # Once back inside the limit, the integrator integrates whatever the sign.
    pid.set_integral(context, [0.1, 0.0])
    x_ref = np.array([0.1, 0.0, 0, 0])  # e = (0.05, 0): u = 0.5 + 10 = 10.5 < 20
    torque, saturated = sample(pid, context, x, x_ref)
    assert torque[0] == pytest.approx(10.5) and saturated[0] == 0.0
    assert pid.get_integral(context)[0] == pytest.approx(0.1 + 0.005, abs=1e-15)


# --- bad inputs -------------------------------------------------------------------------


# Non-finite inputs hold the last torque and are flagged: tests/test_faults.py.


# --- closed loops -----------------------------------------------------------------------


def closed_loop(controller, reference, duration, *, log_period=1e-3, accuracy=1e-9):
    """Run ``controller`` (ports named as Drake's PidController's) on the arm from rest
    at q_ref(0); return (times, arm states, desired states, controls)."""
    builder = DiagramBuilder()
    arm = builder.AddSystem(TwoLinkArm())
    builder.AddSystem(controller)
    source = builder.AddSystem(ReferenceSource(reference))
    builder.Connect(arm.get_output_port_state(), controller.GetInputPort("estimated_state"))
    builder.Connect(
        source.get_output_port_desired_state(), controller.GetInputPort("desired_state")
    )
    builder.Connect(controller.GetOutputPort("control"), arm.get_input_port_torque())
    logs = [
        LogVectorOutput(port, builder, log_period)
        for port in (
            arm.get_output_port_state(),
            source.get_output_port_desired_state(),
            controller.GetOutputPort("control"),
        )
    ]
    simulator = Simulator(builder.Build())
    context = simulator.get_mutable_context()
    q0 = reference.evaluate(0.0)[0]
    arm.GetMyMutableContextFromRoot(context).SetContinuousState(np.concatenate([q0, [0, 0]]))
    simulator.get_mutable_integrator().set_target_accuracy(accuracy)
    simulator.AdvanceTo(duration)
    found = [log.FindLog(context) for log in logs]
    return (found[0].sample_times(), *(log.data().T for log in found))


@pytest.mark.slow
def test_closed_loop_matches_drakes_continuous_pid_at_small_dt():
    # Gains that hold the upright arm with margin (Kp1 well above the 29.4 N·m/rad
    # gravity stiffness); peak torque ≈ 21 N·m, far inside the 200 N·m limit, so
    # the limit never acts and the two control laws must agree as dt → 0.
    kp, ki, kd = (150.0, 60.0), (40.0, 20.0), (30.0, 10.0)
    reference, duration = Sinusoid(), 2.0
    drakes = closed_loop(DrakePidController(kp=kp, ki=ki, kd=kd), reference, duration)
    tracking = np.max(np.abs(drakes[1][:, :2] - drakes[2][:, :2]))
    assert tracking > 1e-2  # the loop does work, so agreement is not trivial
    difference = {}
    for dt in (1e-3, 2e-3):
        ours = closed_loop(
            PidController(PidConfig(kp=kp, ki=ki, kd=kd, dt=dt, torque_limit=200.0)),
            reference,
            duration,
        )
        np.testing.assert_array_equal(ours[0], drakes[0])
        assert len(ours[0]) == 2001 and np.max(np.abs(ours[3])) < 200.0
        difference[dt] = np.max(np.abs(ours[1][:, :2] - drakes[1][:, :2]))
    print(f"max |θ_sampled − θ_continuous| over 2 s: {difference} rad; tracking {tracking:.3f}")
    assert difference[1e-3] < 1e-3  # measured 2.2e-4 rad
    # A zero-order hold and a forward-Euler integral are first-order in dt.
    assert 1.8 < difference[2e-3] / difference[1e-3] < 2.2


def closed_loop_spectral_radius(config):
    """Spectral radius of the sampled PID on the arm linearized upright (θ_ref = 0)."""
    arm = TwoLinkArm()
    context = arm.CreateDefaultContext()
    arm.get_input_port_torque().FixValue(context, [0.0, 0.0])  # G(0) = 0: an equilibrium
    plant = DiscreteTimeApproximation(Linearize(arm, context), config.dt)  # ZOH
    A, B, dt = plant.A(), plant.B(), config.dt
    kp, ki, kd = (np.diag(gain) for gain in (config.kp, config.ki, config.kd))
    # z = [θ, θ̇, I]: u = −Kp θ − Kd θ̇ + Ki I, I⁺ = I − θ dt
    gain = np.hstack([-kp, -kd, ki])
    closed = np.vstack(
        [
            np.hstack([A, np.zeros((4, 2))]) + B @ gain,
            np.hstack([-dt * np.eye(2), np.zeros((2, 4))]),
        ]
    )
    closed[4:, 4:] += np.eye(2)
    return max(abs(np.linalg.eigvals(closed)))


@pytest.mark.slow
def test_table1_gains_hold_the_arm_at_dt_001_but_not_at_dt_01():
    # Theory: the linearized sampled loop is stable at 0.01 s and far from it at 0.1 s.
    assert closed_loop_spectral_radius(pid_preset("table1")) < 1.0
    assert closed_loop_spectral_radius(pid_preset("table1", dt=0.1)) > 10.0
    reference = Sinusoid()
    _, x, x_ref, torque = closed_loop(
        PidController(pid_preset("table1")), reference, 3.0, log_period=0.01, accuracy=1e-6
    )
    assert np.max(np.abs(x[:, :2] - x_ref[:, :2])) < 0.1
    assert np.max(np.abs(torque)) <= 20.0
    _, x, _, torque = closed_loop(
        PidController(pid_preset("table1", dt=0.1)), reference, 3.0, log_period=0.01, accuracy=1e-6
    )
    assert np.max(np.abs(torque)) <= 20.0  # saturation holds even while it falls
    assert not np.all(np.abs(x[:, :2]) <= math.pi)  # it fell over


def test_state_lives_in_the_context():
    # Two contexts of one system do not share the integrator or the held torque.
    pid = PidController(PidConfig(kp=1, ki=1, kd=0, dt=0.1))
    first, second = pid.CreateDefaultContext(), pid.CreateDefaultContext()
    sample(pid, first, np.zeros(4), [1.0, 1.0, 0, 0])
    np.testing.assert_array_equal(pid.get_integral(second), [0, 0])
    np.testing.assert_array_equal(pid.get_output_port_control().Eval(second), [0, 0])
    assert np.all(pid.get_integral(first) > 0)


def test_benchmark_script_runs(tmp_path):
    result = subprocess.run(
        [sys.executable, str(REPO / "benchmarks" / "pid_presets.py"), "--duration", "0.3"],
        capture_output=True,
        text=True,
        cwd=tmp_path,
        env=os.environ | {"PYTHONPATH": str(REPO)},
        timeout=120,
    )
    assert result.returncode == 0, result.stderr
    for name in PID_PRESETS:
        assert f"{name}:" in result.stdout
    assert "table1 gains at dt=0.1" in result.stdout and "spectral radius" in result.stdout


# --- n joints ---------------------------------------------------------------------------


def test_config_takes_n_from_the_sequences_and_broadcasts_scalars():
    config = PidConfig(kp=(1.0, 2.0, 3.0), ki=0.5, kd=np.array([0.0, 1.0, 2.0]), dt=0.01)
    assert config.num_joints == 3
    assert config.ki == (0.5, 0.5, 0.5) and config.kd == (0.0, 1.0, 2.0)
    assert config.torque_limit == (20.0,) * 3 and config.velocity_limit == (10.0,) * 3
    assert config.position_lower == (-math.pi,) * 3 and config.position_upper == (math.pi,) * 3
    # The first sequence among the per-joint fields fixes n, whatever field it is.
    assert PidConfig(kp=1, ki=1, kd=1, dt=0.01, torque_limit=(1, 2, 3, 4)).kp == (1.0,) * 4
    one = PidConfig(kp=[5.0], ki=0, kd=0, dt=0.1, position_lower=-1.0, position_upper=[2.0])
    assert one.num_joints == 1 and one.position_lower == (-1.0,)
    # All scalars: the paper's two joints.
    assert PidConfig(kp=1, ki=1, kd=1, dt=0.01).num_joints == 2


@pytest.mark.parametrize(
    "changes, expected",
    [
        (
            {"kp": (1.0, 2.0, 3.0), "kd": (1.0, 2.0)},
            r"PidConfig\.kd = \(1\.0, 2\.0\) .*2 entries.*3 numbers, as kp has.*>= 0",
        ),
        (
            {"kp": (1.0,) * 7, "torque_limit": (20.0,) * 6},
            r"PidConfig\.torque_limit = \(20\.0, .*6 entries.*7 numbers, as kp has.*> 0",
        ),
        (
            {"torque_limit": (5.0, 5.0, 5.0), "velocity_limit": (1.0, 2.0)},
            r"PidConfig\.velocity_limit = \(1\.0, 2\.0\).*3 numbers, as torque_limit has",
        ),
        (
            {"kp": (1.0, 2.0, 3.0), "velocity_limit": (1.0, 0.0, 1.0)},
            r"PidConfig\.velocity_limit = \(1\.0, 0\.0, 1\.0\).*joint 2 has 0\.0.*number > 0",
        ),
        (
            {"kp": (1.0, 2.0, 3.0), "position_lower": (-1.0, 0.5, -1.0), "position_upper": 0.5},
            r"PidConfig\.position_upper = 0\.5 .*joint 2 has 0\.5.*> position_lower",
        ),
        (
            {"position_lower": (-1.0, -math.inf)},
            r"PidConfig\.position_lower = \(-1\.0, -inf\).*joint 2 has -inf.*finite",
        ),
        ({"position_upper": math.nan}, r"PidConfig\.position_upper = nan .*joint 1 has nan"),
    ],
)
def test_n_joint_config_errors_name_field_value_and_allowed_range(changes, expected):
    arguments = dict(kp=1.0, ki=1.0, kd=1.0, dt=0.01) | changes
    with pytest.raises(ValueError, match=expected):
        PidConfig(**arguments)


@pytest.mark.parametrize("n", [1, 3, 7])
def test_ports_are_sized_from_the_config(n):
    pid = PidController(PidConfig(kp=(1.0,) * n, ki=0, kd=0, dt=0.01))
    assert pid.num_joints == n
    assert [pid.get_input_port(i).size() for i in range(2)] == [2 * n, 2 * n]
    assert [pid.get_output_port(i).size() for i in range(2)] == [n, n]
    assert pid.get_output_port_fault().size() == 6
    context = pid.CreateDefaultContext()
    pid.set_integral(context, np.arange(n, dtype=float))
    np.testing.assert_array_equal(pid.get_integral(context), np.arange(n))
    with pytest.raises(ValueError, match=rf"integral = .* must be {n} finite numbers"):
        pid.set_integral(context, np.zeros(n + 1))


@pytest.mark.parametrize("anti_windup", ANTI_WINDUP_MODES)
def test_five_joints_sample_by_sample_against_a_scalar_per_joint_law(rng, anti_windup):
    # The law written out for one joint at a time with Python floats, independent of
    # the vectorised code: u = Kp e + Ki I + Kd ė, clip, conditional integration.
    n, dt = 5, 0.02
    kp, ki = rng.uniform(0, 60, n), rng.uniform(0, 40, n)
    kd, limit = rng.uniform(0, 5, n), rng.uniform(2, 30, n)
    config = PidConfig(
        kp=tuple(kp), ki=tuple(ki), kd=tuple(kd), dt=dt, torque_limit=tuple(limit),
        anti_windup=anti_windup, position_lower=-10.0, position_upper=10.0, velocity_limit=50.0,
    )  # fmt: skip
    pid = PidController(config)
    context = pid.CreateDefaultContext()
    integral = [0.0] * n
    saturations = 0
    for _ in range(200):
        x, x_ref = rng.uniform(-2, 2, 2 * n), rng.uniform(-2, 2, 2 * n)
        torque, saturated = sample(pid, context, x, x_ref)
        for i in range(n):
            e, e_rate = float(x_ref[i] - x[i]), float(x_ref[n + i] - x[n + i])
            u = float(kp[i]) * e + float(ki[i]) * integral[i] + float(kd[i]) * e_rate
            tau = max(-float(limit[i]), min(float(limit[i]), u))
            is_saturated = abs(u) > limit[i]
            assert torque[i] == pytest.approx(tau, rel=1e-12, abs=1e-12)
            assert saturated[i] == float(is_saturated)
            if not (anti_windup == "clamp" and is_saturated and e * u > 0):
                integral[i] += e * dt
            saturations += is_saturated
        np.testing.assert_allclose(pid.get_integral(context), integral, rtol=1e-12, atol=1e-14)
    assert 100 < saturations < 900  # both regimes were exercised


def test_reference_is_clipped_into_per_joint_bounds():
    # P-only (Kp = 1) on θ = 0: τ_i = clip(θ_ref,i, lower_i, upper_i); Kd = 0 so the
    # velocity clip shows in the flag only. Asymmetric bounds per joint.
    lower, upper = (-0.5, 0.2, -3.0), (0.5, 1.0, -1.0)
    config = PidConfig(
        kp=1.0, ki=0.0, kd=(0.0, 0.0, 0.0), dt=0.1, torque_limit=1e3,
        position_lower=lower, position_upper=upper, velocity_limit=(1.0, 2.0, 3.0),
    )  # fmt: skip
    pid = PidController(config)
    context = pid.CreateDefaultContext()
    fault = pid.get_output_port_fault()
    x = np.zeros(6)
    torque, _ = sample(pid, context, x, [0.4, 0.5, -2.0, 0.0, 0.0, 0.0])  # all inside
    np.testing.assert_array_equal(torque, [0.4, 0.5, -2.0])
    assert fault.Eval(context)[FAULT_INDEX["reference_clipped"]] == 0.0
    torque, _ = sample(pid, context, x, [0.9, 0.0, -0.5, 0.0, 0.0, 0.0])  # each joint outside
    np.testing.assert_array_equal(torque, [0.5, 0.2, -1.0])
    assert fault.Eval(context)[FAULT_INDEX["reference_clipped"]] == 1.0
    torque, _ = sample(pid, context, x, [0.0, 0.5, -2.0, 0.0, 0.0, 3.5])  # joint 3's velocity
    np.testing.assert_array_equal(torque, [0.0, 0.5, -2.0])
    assert fault.Eval(context)[FAULT_INDEX["reference_clipped"]] == 1.0
    # With Kd, the clipped velocity reaches the torque: τ = Kd·clip(θ̇_ref).
    pid = PidController(dataclasses.replace(config, kp=0.0, kd=(1.0, 1.0, 1.0)))
    context = pid.CreateDefaultContext()
    torque, _ = sample(pid, context, x, [0.0, 0.5, -2.0, -4.0, 1.5, 3.5])
    np.testing.assert_array_equal(torque, [-1.0, 1.5, 3.0])


def double_integrators(inverse_mass):
    """n decoupled double integrators q̈_i = u_i / m_i as a LinearSystem, state [q; q̇]."""
    n = len(inverse_mass)
    A = np.block([[np.zeros((n, n)), np.eye(n)], [np.zeros((n, n)), np.zeros((n, n))]])
    B = np.vstack([np.zeros((n, n)), np.diag(inverse_mass)])
    return LinearSystem(A, B, np.eye(2 * n), np.zeros((2 * n, n)))


def linear_closed_loop(controller, plant, reference, duration, log_period=1e-3):
    """(times, plant states, controls) of ``controller`` on ``plant`` from rest at q_ref(0)."""
    builder = DiagramBuilder()
    builder.AddSystem(plant)
    builder.AddSystem(controller)
    source = builder.AddSystem(ReferenceSource(reference))
    builder.Connect(plant.get_output_port(), controller.GetInputPort("estimated_state"))
    builder.Connect(
        source.get_output_port_desired_state(), controller.GetInputPort("desired_state")
    )
    builder.Connect(controller.GetOutputPort("control"), plant.get_input_port())
    state_log = LogVectorOutput(plant.get_output_port(), builder, log_period)
    control_log = LogVectorOutput(controller.GetOutputPort("control"), builder, log_period)
    simulator = Simulator(builder.Build())
    context = simulator.get_mutable_context()
    q0 = reference.evaluate(0.0)[0]
    plant.GetMyMutableContextFromRoot(context).SetContinuousState(
        np.concatenate([q0, np.zeros_like(q0)])
    )
    simulator.get_mutable_integrator().set_target_accuracy(1e-10)
    simulator.AdvanceTo(duration)
    states, controls = state_log.FindLog(context), control_log.FindLog(context)
    return states.sample_times(), states.data().T, controls.data().T


@pytest.mark.slow
@pytest.mark.parametrize("n", [3, 7])
def test_n_joint_pid_matches_drakes_continuous_pid_on_double_integrators(n):
    # Per-joint gains and masses all different, so a mixed-up joint would show. For
    # q̈ = u/m the loop s³ + (kd/m)s² + (kp/m)s + ki/m is stable when kd·kp > ki·m.
    i = np.arange(n)
    kp, ki, kd = 20.0 + 10.0 * i, 5.0 + 3.0 * i, 8.0 + i
    inverse_mass = 1.0 / (1.0 + 0.2 * i)
    reference = Sinusoid(
        offset=tuple(0.1 * i - 0.2), amplitude=tuple(0.3 + 0.05 * i),
        frequency=tuple(1.0 + 0.3 * i), phase=tuple(0.5 * i),
    )  # fmt: skip
    duration = 2.0
    _, x_drake, u_drake = linear_closed_loop(
        DrakePidController(kp=kp, ki=ki, kd=kd), double_integrators(inverse_mass), reference,
        duration,
    )  # fmt: skip
    q_ref = reference.evaluate_many(np.linspace(0.0, duration, len(x_drake)))[:, :n]
    tracking = np.max(np.abs(x_drake[:, :n] - q_ref))
    assert tracking > 1e-2  # the loop works, so agreement is not trivial
    difference = {}
    for dt in (1e-3, 2e-3):
        config = PidConfig(kp=tuple(kp), ki=tuple(ki), kd=tuple(kd), dt=dt, torque_limit=1e3)
        times, x_ours, u_ours = linear_closed_loop(
            PidController(config), double_integrators(inverse_mass), reference, duration
        )
        assert len(times) == 2001 and x_ours.shape == (2001, 2 * n)
        assert np.max(np.abs(u_ours)) < 0.5 * 1e3  # unsaturated
        difference[dt] = np.max(np.abs(x_ours[:, :n] - x_drake[:, :n]), axis=0)
    print(f"n = {n}: max |q_sampled − q_continuous| per joint: {difference}; {tracking=:.3f}")
    assert np.all(difference[1e-3] < 1e-3)  # measured 0.9e-4 to 5.3e-4 rad (n = 7)
    # A zero-order hold and a forward-Euler integral are first-order in dt, per joint.
    ratio = difference[2e-3] / difference[1e-3]
    assert np.all((1.8 < ratio) & (ratio < 2.2)), ratio
