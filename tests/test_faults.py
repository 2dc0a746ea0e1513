"""Run-time faults: the fault systems, and the controllers' detection and handling.

Oracles: exact integrals of the injected torque (an Integrator downstream),
the noise as a pure function of (seed, sample index), the held torque equal
to the previous sample's, the clipped reference equal to a solve with the
clipped reference, and the bounds themselves (never NaN, never beyond them).
"""

import dataclasses
import math

import numpy as np
import pytest
from pydrake.systems.analysis import Simulator
from pydrake.systems.framework import DiagramBuilder
from pydrake.systems.primitives import (
    ConstantVectorSource,
    Integrator,
    LinearSystem,
    LogVectorOutput,
)

from drake_arm.controllers import ocp
from drake_arm.controllers.casadi_backend import CasadiBackend
from drake_arm.controllers.nmpc import STAT_INDEX, STAT_NAMES, STATUSES, NmpcController
from drake_arm.controllers.ocp import NmpcConfig
from drake_arm.controllers.pid import FAULT_INDEX, FAULT_NAMES, PidConfig, PidController
from drake_arm.faults import MeasurementNoise, SensorDropout, TorqueDisturbance, TorquePulse
from drake_arm.plant import TwoLinkArm
from drake_arm.references import ReferenceSource, Sinusoid
from tests.conftest import preview_at

# --- TorqueDisturbance ------------------------------------------------------------------


def test_torque_disturbance_adds_exactly_the_pulses_impulse():
    # A 0.1 ms pulse inside a 1 s run: an integrator stepping over it would miss its
    # impulse entirely. The edges are timed events, so ∫ τ dt is exact to round-off.
    pulses = [TorquePulse(0.3, 1e-4, (2.0, 3.0)), TorquePulse(0.31, 0.2, 5.0)]
    builder = DiagramBuilder()
    control = builder.AddSystem(ConstantVectorSource([0.5, -1.0]))
    disturbance = builder.AddSystem(TorqueDisturbance(pulses))
    integrator = builder.AddSystem(Integrator(2))
    builder.Connect(control.get_output_port(), disturbance.get_input_port_control())
    builder.Connect(disturbance.get_output_port_torque(), integrator.get_input_port())
    simulator = Simulator(builder.Build())
    simulator.AdvanceTo(1.0)
    impulse = integrator.get_output_port().Eval(
        integrator.GetMyContextFromRoot(simulator.get_context())
    )
    expected = np.array([0.5, -1.0]) + 2.0 * 1e-4 * np.array([1.0, 1.5]) + 5.0 * 0.2
    np.testing.assert_allclose(impulse, expected, rtol=0, atol=1e-14)


def test_torque_disturbance_starting_inside_a_pulse_applies_it():
    disturbance = TorqueDisturbance([TorquePulse(1.0, 1.0, (2.0, 0.0))])
    simulator = Simulator(disturbance)
    context = simulator.get_mutable_context()
    context.SetTime(1.5)
    disturbance.get_input_port_control().FixValue(context, [0.0, 0.0])
    simulator.Initialize()
    np.testing.assert_array_equal(disturbance.get_output_port_torque().Eval(context), [2, 0])


def test_torque_disturbance_output_at_times_and_validation():
    disturbance = TorqueDisturbance([TorquePulse(0.0, 0.5, (1.0, -2.0))])
    simulator = Simulator(disturbance)
    context = simulator.get_mutable_context()
    disturbance.get_input_port_control().FixValue(context, [3.0, 4.0])
    port = disturbance.get_output_port_torque()
    np.testing.assert_array_equal(port.Eval(context), [4.0, 2.0])  # active at t = 0
    simulator.AdvanceTo(0.499)
    np.testing.assert_array_equal(port.Eval(context), [4.0, 2.0])
    # [start, end): off from the end on. (AdvanceTo(0.5) stops before the events at 0.5.)
    simulator.AdvanceTo(0.5 + 1e-9)
    np.testing.assert_array_equal(port.Eval(context), [3.0, 4.0])
    np.testing.assert_array_equal(disturbance.disturbance_at(0.25), [1.0, -2.0])
    with pytest.raises(ValueError, match=r"TorquePulse\.duration = 0\.0 .*> 0"):
        TorquePulse(1.0, 0.0, 1.0)
    with pytest.raises(ValueError, match=r"TorquePulse\.start = -1\.0 .*>= 0"):
        TorquePulse(-1.0, 1.0, 1.0)
    with pytest.raises(ValueError, match=r"TorquePulse\.torque = \(1\.0, nan\).*finite"):
        TorquePulse(0.0, 1.0, (1.0, math.nan))
    with pytest.raises(TypeError, match=r"pulses\[0\]"):
        TorqueDisturbance([(0.0, 1.0, 1.0)])


# --- MeasurementNoise -------------------------------------------------------------------


def noisy(noise, t, x=np.zeros(4)):
    context = noise.CreateDefaultContext()
    context.SetTime(t)
    noise.get_input_port_state().FixValue(context, x)
    return noise.get_output_port_estimated_state().Eval(context).copy()


def test_measurement_noise_is_a_function_of_seed_and_sample_index():
    std = (0.01, 0.02, 0.0, 0.5)
    noise = MeasurementNoise(std, seed=7, period=0.01)
    twin = MeasurementNoise(std, seed=7, period=0.01)
    x = np.array([0.1, -0.2, 0.3, 0.4])
    # Held on [k·T, (k+1)·T), identical in another Context and another instance.
    np.testing.assert_array_equal(noisy(noise, 0.03, x), noisy(noise, 0.0399, x))
    np.testing.assert_array_equal(noisy(noise, 0.03, x), noisy(twin, 0.03, x))
    np.testing.assert_allclose(noisy(noise, 0.03, x) - x, noise.noise(3), rtol=0, atol=1e-16)
    assert noise.sample_index(3 * 0.01) == 3 and noise.sample_index(0.3) == 30
    assert not np.array_equal(noisy(noise, 0.03), noisy(noise, 0.04))
    other_seed = MeasurementNoise(std, seed=8, period=0.01)
    assert not np.array_equal(noisy(noise, 0.03), noisy(other_seed, 0.03))
    # The zero-std entry is exact; the others have the asked-for spread.
    draws = np.array([noise.noise(k) for k in range(4000)])
    assert np.all(draws[:, 2] == 0.0)
    # Standard error of a std estimate from n draws is std/√(2n) ≈ 1.1 %: allow 6 %.
    np.testing.assert_allclose(draws.std(axis=0)[[0, 1, 3]], [0.01, 0.02, 0.5], rtol=0.06)
    np.testing.assert_allclose(draws.mean(axis=0)[[0, 1, 3]], 0.0, atol=0.05 * 0.5)


def test_measurement_noise_validation():
    with pytest.raises(ValueError, match=r"MeasurementNoise\.std = -0\.1 .*>= 0"):
        MeasurementNoise(-0.1, seed=0, period=0.01)
    with pytest.raises(ValueError, match=r"MeasurementNoise\.std = \(0\.1, 0\.1\).*4"):
        MeasurementNoise((0.1, 0.1), seed=0, period=0.01, num_joints=2)
    with pytest.raises(ValueError, match=r"MeasurementNoise\.seed = -3 .*integer >= 0"):
        MeasurementNoise(0.1, seed=-3, period=0.01)
    with pytest.raises(ValueError, match=r"MeasurementNoise\.period = 0 .*> 0"):
        MeasurementNoise(0.1, seed=0, period=0)


def test_sensor_dropout_gives_nan_inside_its_intervals_only():
    dropout = SensorDropout([(0.2, 0.1)], num_states=4)
    x = np.array([0.1, 0.2, 0.3, 0.4])
    for t, out in [(0.19, False), (0.2, True), (0.29, True), (0.3001, False)]:
        context = dropout.CreateDefaultContext()
        context.SetTime(t)
        dropout.get_input_port_state().FixValue(context, x)
        value = dropout.get_output_port_estimated_state().Eval(context)
        assert np.all(np.isnan(value)) if out else np.array_equal(value, x), (t, value)
    with pytest.raises(ValueError, match=r"intervals\[0\]\.duration = -1"):
        SensorDropout([(0.0, -1)], num_states=4)


# --- PID faults -------------------------------------------------------------------------


def pid_sample(pid, context, x, x_ref):
    pid.get_input_port_estimated_state().FixValue(context, x)
    pid.get_input_port_desired_state().FixValue(context, x_ref)
    context.SetDiscreteState(pid.EvalUniquePeriodicDiscreteUpdate(context))
    fault = pid.get_output_port_fault().Eval(context)
    return pid.get_output_port_control().Eval(context).copy(), dict(
        zip(FAULT_NAMES, fault, strict=True)
    )


def test_pid_holds_the_last_torque_and_integrator_on_a_non_finite_input():
    pid = PidController(PidConfig(kp=10, ki=5, kd=1, dt=0.01, torque_limit=4.0))
    context = pid.CreateDefaultContext()
    assert pid.get_output_port_fault().size() == len(FAULT_NAMES)
    good = np.array([0.1, -0.5, 0.0, 0.0])
    torque, fault = pid_sample(pid, context, good, np.zeros(4))
    np.testing.assert_array_equal(torque, [-1.0, 4.0])  # joint 2 clipped at the limit
    saturated = pid.get_output_port_saturated()
    np.testing.assert_array_equal(saturated.Eval(context), [0.0, 1.0])
    integral = pid.get_integral(context)
    for bad_x, bad_ref, flag in [
        ([0.0, math.nan, 0, 0], np.zeros(4), "measurement_fault"),
        (good, [0.0, 0.0, math.inf, 0], "reference_fault"),
        ([math.inf] * 4, [math.nan] * 4, "measurement_fault"),
    ]:
        held, fault = pid_sample(pid, context, bad_x, bad_ref)
        np.testing.assert_array_equal(held, torque)
        np.testing.assert_array_equal(pid.get_integral(context), integral)
        assert fault[flag] == 1.0
        # A held sample clips nothing: the saturation flags do not go stale.
        np.testing.assert_array_equal(saturated.Eval(context), [0.0, 0.0])
    assert fault["held_samples"] == 3 and fault["samples"] == 4
    _, fault = pid_sample(pid, context, good, np.zeros(4))  # recovers, flags drop
    assert fault["measurement_fault"] == 0 and fault["reference_fault"] == 0
    assert fault["held_samples"] == 3 and fault["samples"] == 5


def test_pid_holds_when_finite_but_absurd_inputs_overflow_its_law():
    # kd·ė = 10 · 2e308 overflows (the reference's 1e308 rad/s is clipped to the bound).
    pid = PidController(PidConfig(kp=10, ki=5, kd=10, dt=0.01))
    context = pid.CreateDefaultContext()
    torque, _ = pid_sample(pid, context, [0.1, 0.0, 0.0, 0.0], np.zeros(4))
    with np.errstate(over="ignore", invalid="ignore"):
        held, fault = pid_sample(pid, context, [0.0, 0.0, -1e308, 1e308], [0, 0, 1e308, -1e308])
    np.testing.assert_array_equal(held, torque)
    assert fault["numerical_fault"] == 1.0 and fault["held_samples"] == 1
    assert np.all(np.isfinite(pid.get_integral(context)))


def test_pid_on_a_non_finite_input_before_any_good_sample_gives_zero():
    pid = PidController(PidConfig(kp=10, ki=5, kd=1, dt=0.01))
    context = pid.CreateDefaultContext()
    torque, fault = pid_sample(pid, context, [math.nan] * 4, np.zeros(4))
    np.testing.assert_array_equal(torque, [0.0, 0.0])
    assert fault["measurement_fault"] == 1.0


def test_pid_clips_a_reference_outside_its_limits_and_flags_it():
    config = PidConfig(kp=1, ki=0, kd=1, dt=0.01, torque_limit=100.0)
    pid = PidController(config)
    context = pid.CreateDefaultContext()
    torque, fault = pid_sample(pid, context, np.zeros(4), [4.0, -1.0, 0.0, -30.0])
    # e = (π, −1), ė = (0, −10): τ = Kp·e + Kd·ė with the clipped reference.
    np.testing.assert_allclose(torque, [math.pi, -1.0 - 10.0], rtol=0, atol=1e-15)
    assert fault["reference_clipped"] == 1.0 and fault["held_samples"] == 0
    _, fault = pid_sample(pid, context, np.zeros(4), [1.0, -1.0, 0.0, 0.0])
    assert fault["reference_clipped"] == 0.0


def test_pid_closed_loop_through_a_sensor_dropout_stays_finite_and_in_limits():
    config = PidConfig(kp=500, ki=100, kd=20, dt=0.01)
    builder = DiagramBuilder()
    arm = builder.AddSystem(TwoLinkArm())
    pid = builder.AddSystem(PidController(config))
    dropout = builder.AddSystem(SensorDropout([(0.5, 0.05)], num_states=4))
    source = builder.AddSystem(ReferenceSource(Sinusoid()))
    builder.Connect(arm.get_output_port_state(), dropout.get_input_port_state())
    builder.Connect(dropout.get_output_port_estimated_state(), pid.get_input_port_estimated_state())
    builder.Connect(source.get_output_port_desired_state(), pid.get_input_port_desired_state())
    builder.Connect(pid.get_output_port_control(), arm.get_input_port_torque())
    torque_log = LogVectorOutput(pid.get_output_port_control(), builder, config.dt)
    fault_log = LogVectorOutput(pid.get_output_port_fault(), builder, config.dt)
    simulator = Simulator(builder.Build())
    simulator.AdvanceTo(1.0)
    context = simulator.get_context()
    torque = torque_log.FindLog(context).data()
    faults = fault_log.FindLog(context).data()
    assert np.all(np.isfinite(torque)) and np.max(np.abs(torque)) <= 20.0
    # Samples at 0.50, 0.51, ..., 0.54 s see NaN: five held samples, then recovery.
    assert faults[FAULT_INDEX["held_samples"], -1] == 5
    assert faults[FAULT_INDEX["measurement_fault"], -1] == 0
    q = arm.GetMyContextFromRoot(context).get_continuous_state_vector().CopyToVector()[:2]
    assert np.all(np.abs(q) < 1.0)  # the arm is still up


# --- NMPC faults ------------------------------------------------------------------------


class ControllerAlone:
    """An NmpcController in a Simulator of its own, inputs fixed by the test."""

    def __init__(self, config, *, backend=None):
        self.controller = NmpcController(config, backend=backend)
        self.simulator = Simulator(self.controller)
        self.context = self.simulator.get_mutable_context()
        self.config = config

    def step(self, k, x_hat, preview):
        """Fix the inputs, run the update at k·dt, return (torque, statistics)."""
        self.controller.get_input_port_estimated_state().FixValue(self.context, x_hat)
        self.controller.get_input_port_reference_preview().FixValue(self.context, preview)
        self.simulator.AdvanceTo((k + 0.5) * self.config.dt)
        torque = self.controller.get_output_port_control().Eval(self.context).copy()
        stats = self.controller.get_output_port_solver_statistics().Eval(self.context)
        return torque, dict(zip(STAT_NAMES, stats, strict=True))


def assert_safe(torque, limit=20.0):
    assert np.all(np.isfinite(torque)) and np.all(np.abs(torque) <= limit), torque


def test_statistics_are_deterministic_and_timings_are_a_record_apart():
    """The statistics vector holds no wall-clock time (so Contexts and logs of two runs are
    identical); the update times are the controller's TimingRecord, one row per update."""
    assert "solve_time" not in STAT_NAMES and "step_time" not in STAT_NAMES
    assert STATUSES.index("NonFinite_Measurement") == 27
    alone = ControllerAlone(NmpcConfig())
    record = alone.controller.timing_record
    config = alone.config
    for k in range(3):
        alone.step(k, np.zeros(4), preview_at(Sinusoid(), k * config.dt, config))
    times = record.array()
    assert times.shape == (3, 3)
    np.testing.assert_allclose(times[:, 0], [0.0, 0.1, 0.2])  # t of each update
    assert np.all(times[:, 1] > 0) and np.all(times[:, 2] >= times[:, 1])  # step ⊇ solve


def test_nmpc_counts_consecutive_failures_and_resets_after_a_success():
    config = NmpcConfig(velocity_limit=0.5)  # 5 rad/s cannot be stopped in one step
    alone = ControllerAlone(config)
    preview = preview_at(Sinusoid(offset=(0.3, 0.0), amplitude=0.0), 0.0, config)
    feasible, infeasible = np.array([0.2, 0.1, 0, 0]), np.array([0, 0, 5.0, 5.0])
    sequence = [feasible, infeasible, infeasible, infeasible, feasible, infeasible]
    expected_run = [0, 1, 2, 3, 0, 1]
    for k, (x_hat, run) in enumerate(zip(sequence, expected_run, strict=True)):
        torque, stats = alone.step(k, x_hat, preview)
        assert_safe(torque)
        assert stats["consecutive_failures"] == run, (k, stats)
        assert stats["success"] == float(run == 0)
    assert stats["failures"] == 4 and stats["samples"] == 6
    # The failing status is IPOPT's, and an infeasible one is flagged as such.
    status = STATUSES[int(stats["status"])]
    assert stats["infeasible"] == float(status == "Infeasible_Problem_Detected"), status


def test_nmpc_non_finite_measurement_and_reference_use_the_fallback_plan():
    config = NmpcConfig()
    alone = ControllerAlone(config)
    reference = Sinusoid()
    x_hat = np.array([0.05, -0.05, 0.0, 0.0])
    torque, stats = alone.step(0, x_hat, preview_at(reference, 0.0, config))
    assert stats["success"] == 1.0
    plan = alone.controller.get_last_solution(alone.context)
    bad_preview = preview_at(reference, 0.1, config)
    bad_preview[3] = math.nan
    cases = [
        ([math.nan, 0, 0, 0], preview_at(reference, 0.1, config), "measurement_fault"),
        (x_hat, bad_preview, "reference_fault"),
    ]
    for k, (x, preview, flag) in enumerate(cases, start=1):
        torque, stats = alone.step(k, np.array(x), preview)
        assert stats[flag] == 1.0 and stats["fallback"] == 1.0 and stats["success"] == 0.0
        assert stats["consecutive_failures"] == k
        np.testing.assert_array_equal(torque, plan.U[k])  # the plan for this sample
        assert_safe(torque)
    assert STATUSES[int(stats["status"])] == "NonFinite_Reference"
    assert stats["measurement_fault"] == 0.0


def test_nmpc_clips_a_reference_outside_the_bounds_and_solves_the_clipped_problem():
    config = NmpcConfig()
    outside = Sinusoid(offset=(3.5, 0.0), amplitude=0.0)  # |θ1_ref| > π
    inside = Sinusoid(offset=(math.pi, 0.0), amplitude=0.0)
    alone = ControllerAlone(config)
    x_hat = np.array([0.2, 0.0, 0.0, 0.0])
    torque, stats = alone.step(0, x_hat, preview_at(outside, 0.0, config))
    assert stats["reference_clipped"] == 1.0 and stats["success"] == 1.0
    oracle = CasadiBackend(config).solve(
        ocp.make_problem(x_hat, preview_at(inside, 0.0, config), config)
    )
    assert oracle.success
    np.testing.assert_allclose(torque, oracle.u0, atol=1e-6)
    clipped, report = ocp.check_reference(preview_at(outside, 0.0, config), config)
    np.testing.assert_array_equal(clipped, preview_at(inside, 0.0, config))
    assert report.finite and report.clipped


def test_check_reference_reports_the_torque_a_reference_needs_beyond_the_limit():
    config = NmpcConfig()
    _, followable = ocp.check_reference(preview_at(Sinusoid(), 0.0, config), config)
    assert followable.torque_excess == 0.0 and not followable.unfollowable
    # Held at θ1 = 1.5 rad, θ2 = 0: gravity alone needs (M1 + M2)·g·L1·sin θ1 +
    # M2·g·L2·sin θ1 = 3·9.81·sin 1.5 ≈ 29.36 N·m at the shoulder.
    held = Sinusoid(offset=(1.5, 0.0), amplitude=0.0)
    _, report = ocp.check_reference(preview_at(held, 0.0, config), config)
    assert report.torque_excess == pytest.approx(3 * 9.81 * math.sin(1.5) - 20.0, rel=1e-12)
    assert report.unfollowable and not report.clipped


def test_nmpc_time_cap_stops_ipopt_and_falls_back():
    # A cap no solve can meet: IPOPT stops before its first iteration, every time.
    config = NmpcConfig(max_solve_time=1e-9)
    alone = ControllerAlone(config)
    preview = preview_at(Sinusoid(), 0.0, config)
    for k in range(3):
        torque, stats = alone.step(k, np.array([0.1, 0.0, 0.0, 0.0]), preview)
        assert_safe(torque)
        assert stats["time_overrun"] == 1.0 and stats["fallback"] == 1.0
        assert STATUSES[int(stats["status"])] == "Maximum_WallTime_Exceeded"
        assert stats["consecutive_failures"] == k + 1
    np.testing.assert_array_equal(torque, 0.0)  # no plan ever: the initial held torque


@pytest.mark.parametrize("solver", ["ipopt", "snopt"])
def test_nmpc_time_cap_with_the_drake_backend(solver):
    from drake_arm.controllers.drake_backend import DrakeBackend

    config = NmpcConfig(backend="drake", max_solve_time=1e-9)
    alone = ControllerAlone(config, backend=DrakeBackend(config, solver=solver))
    torque, stats = alone.step(0, np.array([0.1, 0, 0, 0]), preview_at(Sinusoid(), 0, config))
    assert stats["time_overrun"] == 1.0 and stats["success"] == 0.0
    np.testing.assert_array_equal(torque, 0.0)


class _ReportsSlowSolves(CasadiBackend):
    """Solves as usual but reports a solve time of 10 s: a converged but late answer."""

    def solve(self, problem, warm_start=None):
        return dataclasses.replace(super().solve(problem, warm_start), solve_time=10.0)


def test_nmpc_treats_a_converged_but_late_solve_as_a_failure():
    config = NmpcConfig(max_solve_time=5.0)  # IPOPT's real solves take milliseconds
    alone = ControllerAlone(config, backend=_ReportsSlowSolves(config))
    torque, stats = alone.step(0, np.array([0.1, 0, 0, 0]), preview_at(Sinusoid(), 0, config))
    assert STATUSES[int(stats["status"])] == "Solve_Time_Exceeded"
    assert stats["time_overrun"] == 1.0 and stats["success"] == 0.0
    assert alone.controller.get_last_solution(alone.context).status == "Solve_Time_Exceeded"
    # With the cap off the same backend's answers are accepted.
    for cap in (None, math.inf):
        uncapped = NmpcConfig(max_solve_time=cap)
        assert uncapped.solve_time_cap is None
        alone = ControllerAlone(uncapped, backend=_ReportsSlowSolves(uncapped))
        _, stats = alone.step(0, np.array([0.1, 0, 0, 0]), preview_at(Sinusoid(), 0, uncapped))
        assert stats["success"] == 1.0 and stats["time_overrun"] == 0.0


def closed_loop(controller, source, duration, *, preview=True):
    """Run ``controller`` on the TwoLinkArm from rest at the reference's q(0)."""
    builder = DiagramBuilder()
    arm = builder.AddSystem(TwoLinkArm())
    builder.AddSystem(controller)
    builder.AddSystem(source)
    builder.Connect(arm.get_output_port_state(), controller.GetInputPort("estimated_state"))
    if preview:
        reference_port = source.get_output_port_preview()
        builder.Connect(reference_port, controller.GetInputPort("reference_preview"))
        stats_port = controller.GetOutputPort("solver_statistics")
    else:
        reference_port = source.get_output_port_desired_state()
        builder.Connect(reference_port, controller.GetInputPort("desired_state"))
        stats_port = controller.GetOutputPort("saturated")
    builder.Connect(controller.GetOutputPort("control"), arm.get_input_port_torque())
    dt = controller.config.dt
    logs = [
        LogVectorOutput(port, builder, dt)
        for port in (arm.get_output_port_state(), controller.GetOutputPort("control"), stats_port)
    ]
    simulator = Simulator(builder.Build())
    context = simulator.get_mutable_context()
    q0 = source.reference.evaluate(0.0)[0]
    arm.GetMyMutableContextFromRoot(context).SetContinuousState(np.concatenate([q0, [0, 0]]))
    simulator.AdvanceTo(duration)
    return [log.FindLog(context).data().T for log in logs]


@pytest.mark.slow
def test_nmpc_on_a_reference_the_torque_limit_cannot_follow():
    """1.5 rad amplitudes need more than the 20 N·m limit (gravity alone ~29 N·m).

    Measured over 4 s: the reference's torque exceeds the limit by up to 16.5
    N·m (at 64-75 % of the samples). At dt = 0.1 s the NMPC cuts the corners
    and every solve succeeds (max |θ| = 2.9 rad); at dt = 0.01 s (h = 0.01 s,
    a 0.05 s horizon) the arm falls and spins, 256 of the 400 OCPs fail, 245
    of them reported infeasible, the first at t = 1.44 s (this test runs 1.6 s).
    Either way the torque stays within the limit.
    """
    config = NmpcConfig(dt=0.01)
    reference = Sinusoid(amplitude=(1.5, 1.5))
    source = ReferenceSource(reference, horizon_steps=config.horizon, step=config.h)
    x, torque, stats = closed_loop(NmpcController(config), source, 1.6)
    assert_safe(torque, config.torque_limit)
    assert np.all(np.isfinite(x))
    excess = stats[1:, STAT_INDEX["torque_reference_excess"]]
    assert np.max(excess) > 5.0
    assert np.any(np.abs(torque) > np.array(config.torque_limit) - 1e-6)  # the limit is active
    failures = stats[-1, STAT_INDEX["failures"]]
    assert failures == np.sum(stats[1:, STAT_INDEX["success"]] == 0.0) > 0
    assert np.sum(stats[1:, STAT_INDEX["infeasible"]]) > 0
    assert np.max(stats[1:, STAT_INDEX["consecutive_failures"]]) > 1


@pytest.mark.slow
def test_pid_on_a_reference_the_torque_limit_cannot_follow_saturates_safely():
    config = PidConfig(kp=500, ki=100, kd=20, dt=0.01)
    source = ReferenceSource(Sinusoid(amplitude=(1.5, 1.5)))
    x, torque, saturated = closed_loop(PidController(config), source, 3.0, preview=False)
    assert_safe(torque)
    assert np.all(np.isfinite(x))
    assert np.mean(saturated) > 0.05


# --- n joints ---------------------------------------------------------------------------


def test_three_joint_torque_disturbance_impulse_and_pulse_timing():
    pulses = [
        TorquePulse(0.2, 0.3, (1.0, -2.0, 4.0)),
        TorquePulse(0.4, 1e-4, 7.0),  # one number: every joint
        TorquePulse(0.7, 0.1, (0.0, 0.0, -3.0)),
    ]
    disturbance = TorqueDisturbance(pulses)
    assert disturbance.num_joints == 3
    assert disturbance.get_input_port_control().size() == 3
    assert disturbance.get_output_port_torque().size() == 3
    # Exact impulse through an integrator: the edges are timed events.
    builder = DiagramBuilder()
    control = builder.AddSystem(ConstantVectorSource([0.5, -1.0, 2.0]))
    builder.AddSystem(disturbance)
    integrator = builder.AddSystem(Integrator(3))
    builder.Connect(control.get_output_port(), disturbance.get_input_port_control())
    builder.Connect(disturbance.get_output_port_torque(), integrator.get_input_port())
    simulator = Simulator(builder.Build())
    simulator.AdvanceTo(1.0)
    impulse = integrator.get_output_port().Eval(
        integrator.GetMyContextFromRoot(simulator.get_context())
    )
    expected = (
        np.array([0.5, -1.0, 2.0])
        + 0.3 * np.array([1.0, -2.0, 4.0])
        + 1e-4 * 7.0
        + 0.1 * np.array([0.0, 0.0, -3.0])
    )
    np.testing.assert_allclose(impulse, expected, rtol=0, atol=1e-14)
    # d(t) on each side of each edge, [start, end).
    for t, d in [
        (0.1999, [0, 0, 0]),
        (0.2, [1, -2, 4]),
        (0.4, [8, 5, 11]),
        (0.4001, [1, -2, 4]),
        (0.5, [0, 0, 0]),
        (0.75, [0, 0, -3]),
        (0.8, [0, 0, 0]),
    ]:
        np.testing.assert_array_equal(disturbance.disturbance_at(t), d, err_msg=f"t = {t}")


def test_torque_disturbance_size_comes_from_the_pulses_or_num_joints():
    idle = TorqueDisturbance(num_joints=3)
    context = idle.CreateDefaultContext()
    idle.get_input_port_control().FixValue(context, [1.0, 2.0, 3.0])
    np.testing.assert_array_equal(idle.get_output_port_torque().Eval(context), [1, 2, 3])
    assert TorqueDisturbance([TorquePulse(0, 1, 2.0)], num_joints=4).disturbance_at(0.5).shape == (
        4,
    )
    with pytest.raises(ValueError, match=r"num_joints = None .*no pulse has one torque per joint"):
        TorqueDisturbance()
    with pytest.raises(ValueError, match=r"num_joints = None"):
        TorqueDisturbance([TorquePulse(0, 1, 2.0)])
    with pytest.raises(
        ValueError,
        match=r"pulses\[1\]\.torque = \(1\.0, 2\.0\) .*2 entries"
        r".*\(3, as pulses\[0\]\.torque has 3\)",
    ):
        TorqueDisturbance([TorquePulse(0, 1, (1.0, 2.0, 3.0)), TorquePulse(1, 1, (1.0, 2.0))])
    with pytest.raises(ValueError, match=r"pulses\[0\]\.torque = .*3 entries.*\(2, as num_joints"):
        TorqueDisturbance([TorquePulse(0, 1, (1.0, 2.0, 3.0))], num_joints=2)
    with pytest.raises(ValueError, match=r"TorqueDisturbance\.num_joints = 0 .*integer >= 1"):
        TorqueDisturbance(num_joints=0)


def test_three_joint_measurement_noise_statistics_follow_the_seed():
    std = (0.01, 0.0, 0.03, 0.2, 0.5, 0.0)  # [θ1..θ3, θ̇1..θ̇3]
    noise = MeasurementNoise(std, seed=11, period=0.02)
    assert noise.num_joints == 3
    assert noise.get_input_port_state().size() == noise.get_output_port_estimated_state().size()
    assert noise.get_input_port_state().size() == 6
    x = np.linspace(-1.0, 1.0, 6)
    # The draw of sample k is numpy's generator seeded with (seed, k), scaled by std.
    for k in (0, 1, 17):
        draw = np.array(std) * np.random.default_rng((11, k)).standard_normal(6)
        np.testing.assert_array_equal(noise.noise(k), draw)
        np.testing.assert_allclose(noisy(noise, k * 0.02 + 0.001, x) - x, draw, atol=1e-15)
    twin = MeasurementNoise(std, seed=11, period=0.02)
    np.testing.assert_array_equal(noisy(noise, 0.5, x), noisy(twin, 0.5, x))
    other = MeasurementNoise(std, seed=12, period=0.02)
    assert not np.array_equal(noisy(noise, 0.5, x), noisy(other, 0.5, x))
    draws = np.array([noise.noise(k) for k in range(4000)])
    assert np.all(draws[:, [1, 5]] == 0.0)  # zero std: exact
    noisy_entries = [0, 2, 3, 4]
    # Standard error of a std estimate from n draws is std/√(2n) ≈ 1.1 %: allow 6 %.
    np.testing.assert_allclose(
        draws.std(axis=0)[noisy_entries], np.array(std)[noisy_entries], rtol=0.06
    )
    scaled = draws[:, noisy_entries] / np.array(std)[noisy_entries]
    np.testing.assert_allclose(scaled.mean(axis=0), 0.0, atol=0.06)  # 4σ of 1/√4000
    correlation = np.corrcoef(scaled.T) - np.eye(4)
    assert np.max(np.abs(correlation)) < 0.07  # independent entries
    same = MeasurementNoise(0.1, seed=11, period=0.02, num_joints=3)
    np.testing.assert_array_equal(
        same.noise(4), 0.1 * np.random.default_rng((11, 4)).standard_normal(6)
    )


def test_measurement_noise_size_errors():
    with pytest.raises(ValueError, match=r"MeasurementNoise\.std = 0\.1 .*without num_joints"):
        MeasurementNoise(0.1, seed=0, period=0.01)
    with pytest.raises(ValueError, match=r"std = \(0\.1, 0\.1, 0\.1\) .*3 entries; give 2n"):
        MeasurementNoise((0.1, 0.1, 0.1), seed=0, period=0.01)
    with pytest.raises(
        ValueError, match=r"std = \(0\.1, 0\.1, 0\.1, 0\.1\) .*give one number or 6"
    ):
        MeasurementNoise((0.1,) * 4, seed=0, period=0.01, num_joints=3)
    with pytest.raises(ValueError, match=r"MeasurementNoise\.num_joints = 2\.0 .*integer >= 1"):
        MeasurementNoise(0.1, seed=0, period=0.01, num_joints=2.0)


def test_sensor_dropout_of_a_three_joint_state():
    dropout = SensorDropout([(0.2, 0.1), (0.5, 0.05)], num_states=6)
    assert dropout.num_states == 6 and dropout.get_input_port_state().size() == 6
    x = np.arange(1.0, 7.0)
    for t, out in [(0.0, False), (0.2, True), (0.3001, False), (0.52, True), (0.55, False)]:
        context = dropout.CreateDefaultContext()
        context.SetTime(t)
        dropout.get_input_port_state().FixValue(context, x)
        value = dropout.get_output_port_estimated_state().Eval(context)
        assert value.shape == (6,)
        assert np.all(np.isnan(value)) if out else np.array_equal(value, x), (t, value)
    with pytest.raises(ValueError, match=r"SensorDropout\.num_states = 0 .*integer >= 1"):
        SensorDropout([], num_states=0)


def test_three_joint_pid_through_all_three_faults_on_double_integrators():
    # n = 3 end to end: every fault system sized by n, the PID holds its torque
    # while the sensor is out and never leaves its limits.
    n, dt = 3, 0.01
    config = PidConfig(kp=(40.0, 30.0, 20.0), ki=5.0, kd=(12.0, 10.0, 8.0), dt=dt, torque_limit=8.0)
    A = np.block([[np.zeros((n, n)), np.eye(n)], [np.zeros((n, 2 * n))]])
    B = np.vstack([np.zeros((n, n)), np.eye(n)])
    builder = DiagramBuilder()
    plant = builder.AddSystem(LinearSystem(A, B, np.eye(2 * n), np.zeros((2 * n, n))))
    pid = builder.AddSystem(PidController(config))
    noise = builder.AddSystem(MeasurementNoise(1e-3, seed=2, period=dt, num_joints=n))
    dropout = builder.AddSystem(SensorDropout([(0.5, 0.05)], num_states=2 * n))
    pulse = TorquePulse(0.3, 0.1, (5.0, 0.0, -5.0))
    disturbance = builder.AddSystem(TorqueDisturbance([pulse]))
    reference = Sinusoid(offset=0.0, amplitude=(0.3, 0.2, 0.1), frequency=(1, 2, 3), phase=0.0)
    source = builder.AddSystem(ReferenceSource(reference))
    builder.Connect(plant.get_output_port(), noise.get_input_port_state())
    builder.Connect(noise.get_output_port_estimated_state(), dropout.get_input_port_state())
    builder.Connect(dropout.get_output_port_estimated_state(), pid.get_input_port_estimated_state())
    builder.Connect(source.get_output_port_desired_state(), pid.get_input_port_desired_state())
    builder.Connect(pid.get_output_port_control(), disturbance.get_input_port_control())
    builder.Connect(disturbance.get_output_port_torque(), plant.get_input_port())
    control_log = LogVectorOutput(pid.get_output_port_control(), builder, dt)
    applied_log = LogVectorOutput(disturbance.get_output_port_torque(), builder, dt)
    fault_log = LogVectorOutput(pid.get_output_port_fault(), builder, dt)
    simulator = Simulator(builder.Build())
    simulator.AdvanceTo(1.0)
    context = simulator.get_context()
    times = control_log.FindLog(context).sample_times()
    control = control_log.FindLog(context).data().T
    applied = applied_log.FindLog(context).data().T
    faults = fault_log.FindLog(context).data()
    assert control.shape == (len(times), 3) and np.all(np.abs(control) <= 8.0)
    assert faults[FAULT_INDEX["held_samples"], -1] == 5  # samples 0.50 .. 0.54 s
    out = (times > 0.5 + 1e-9) & (times < 0.55 - 1e-9)
    np.testing.assert_array_equal(control[out], np.repeat(control[[50]], out.sum(), axis=0))
    during = (times > 0.3 + 1e-9) & (times < 0.4 - 1e-9)
    np.testing.assert_allclose(applied[during] - control[during], [[5.0, 0.0, -5.0]] * 9)
    np.testing.assert_array_equal(
        applied[~during & (times > 0.41)], control[~during & (times > 0.41)]
    )


def test_a_finite_reference_whose_torque_overflows_is_reported_not_raised():
    """A finite preview whose feed-forward torque overflows (M·v̇_ref with v̇_ref = ±1e308:
    +inf and −inf, whose sum is NaN) is reported as an unusable reference; the NMPC keeps
    a finite torque within the limit (its previous plan's) instead of raising inside the
    simulation."""
    config = NmpcConfig()
    alone = ControllerAlone(config)
    torque, stats = alone.step(0, np.zeros(4), preview_at(Sinusoid(), 0.0, config))
    assert stats["reference_fault"] == 0.0 and stats["success"] == 1.0
    # Per node [q_ref (2), v_ref (2), v̇_ref (2)]: finite, inside the state bounds.
    huge = np.tile([0.1, 0.1, 0.0, 0.0, 1e308, -1e308], config.horizon + 1)
    assert np.all(np.isfinite(huge))
    torque, stats = alone.step(1, np.zeros(4), huge)
    assert stats["reference_fault"] == 1.0 and stats["success"] == 0.0
    assert stats["fallback"] == 1.0 and stats["torque_reference_excess"] == np.inf
    assert_safe(torque)
