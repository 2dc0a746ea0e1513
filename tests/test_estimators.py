"""The extended Kalman filter: against the discrete Riccati equation on a linear model,
and on the paper's arm against the true state."""

import dataclasses
import math

import numpy as np
import pytest
from pydrake.math import DiscreteAlgebraicRiccatiEquation
from pydrake.systems.analysis import Simulator
from pydrake.systems.framework import DiagramBuilder
from pydrake.systems.primitives import ConstantVectorSource

from drake_arm.arm_model import ArmModel, JointLimits
from drake_arm.estimators import (
    ESTIMATOR_STAT_NAMES,
    EkfConfig,
    ExtendedKalmanFilter,
    _Filter,
    _Posterior,
)


class LinearModel(ArmModel):
    """q̈ = −k q − c q̇ + u/m per joint (two decoupled joints): ẋ = A x + B u."""

    def __init__(self, k=(4.0, 9.0), c=(0.5, 0.2), m=(2.0, 0.5)):
        self.k, self.c, self.m = (np.array(v) for v in (k, c, m))

    @property
    def joint_names(self):
        return ("a", "b")

    @property
    def limits(self):
        return JointLimits((-3.0, -3.0), (3.0, 3.0), (10.0, 10.0), (20.0, 20.0))

    @property
    def key(self):
        return ("linear", tuple(self.k), tuple(self.c), tuple(self.m))

    def matrices(self):
        n = 2
        A = np.zeros((2 * n, 2 * n))
        A[:n, n:] = np.eye(n)
        A[n:, :n] = -np.diag(self.k)
        A[n:, n:] = -np.diag(self.c)
        B = np.vstack([np.zeros((n, n)), np.diag(1 / self.m)])
        return A, B

    def forward_dynamics(self, x, u):
        import casadi as ca

        A, B = self.matrices()
        return ca.mtimes(ca.DM(A), x) + ca.mtimes(ca.DM(B), u)

    def inverse_dynamics(self, q, v, vdot):
        return self.m * (vdot + self.c * v + self.k * q)


def rk4_matrices(A, B, h):
    """RK4 of ẋ = A x + B u with u held, as x⁺ = Φ x + Γ u (a hand expansion)."""
    hA = h * A
    terms = [np.eye(len(A)), hA, hA @ hA / 2, hA @ hA @ hA / 6, hA @ hA @ hA @ hA / 24]
    phi = sum(terms)
    gamma = sum(term / (i + 1) for i, term in enumerate(terms[:4])) @ (h * B)
    return phi, gamma


@pytest.mark.parametrize("measurement", ["position", "state"])
@pytest.mark.parametrize("disturbance", [False, True])
def test_ekf_on_linear_model_is_the_steady_state_kalman_filter(measurement, disturbance):
    model = LinearModel()
    h = 0.05
    config = EkfConfig(period=h, measurement=measurement, disturbance=disturbance)
    filt = _Filter(config, model)
    A, B = model.matrices()
    phi, gamma = rk4_matrices(A, B, h)
    if disturbance:  # z = [x; d], x⁺ = Φ x + Γ (u + d), d⁺ = d
        phi = np.block([[phi, gamma], [np.zeros((2, 4)), np.eye(2)]])
    C = filt.H
    # The prior covariance of the steady-state filter solves the dual DARE.
    P_ss = DiscreteAlgebraicRiccatiEquation(phi.T, C.T, filt.W, filt.V)
    K_ss = P_ss @ C.T @ np.linalg.inv(C @ P_ss @ C.T + filt.V)

    rng = np.random.default_rng(0)
    z, P = filt.initial(rng.normal(size=C.shape[0]))
    for _ in range(3000):
        z, P = filt.predict(z, P, rng.normal(size=2))
        prior = P
        z, P, _ = filt.correct(z, P, rng.normal(size=C.shape[0]))
    gain = prior @ C.T @ np.linalg.inv(C @ prior @ C.T + filt.V)
    np.testing.assert_allclose(prior, P_ss, rtol=1e-8, atol=1e-8 * np.abs(P_ss).max())
    np.testing.assert_allclose(gain, K_ss, rtol=1e-8, atol=1e-8)

    # The mean follows the same linear recursion as the textbook filter.
    z_ref, P_ref = filt.initial(np.ones(C.shape[0]))
    z, P = z_ref.copy(), P_ref.copy()
    for k in range(20):
        u, y = np.array([math.sin(k), 1.0]), np.full(C.shape[0], 0.1 * k)
        z, P = filt.predict(z, P, u)
        z, P, _ = filt.correct(z, P, y)
        z_ref = phi @ z_ref + (np.vstack([gamma, np.zeros((2, 2))]) if disturbance else gamma) @ u
        P_ref = phi @ P_ref @ phi.T + filt.W
        K = P_ref @ C.T @ np.linalg.inv(C @ P_ref @ C.T + filt.V)
        z_ref = z_ref + K @ (y - C @ z_ref)
        P_ref = (np.eye(len(z)) - K @ C) @ P_ref
    np.testing.assert_allclose(z, z_ref, rtol=1e-10, atol=1e-12)


def _statistics(ekf, context) -> dict:
    values = ekf.get_output_port_estimator_statistics().Eval(context)
    return dict(zip(ESTIMATOR_STAT_NAMES, values, strict=True))


def _run_filter(model, config, y_value, u_value, samples):
    builder = DiagramBuilder()
    ekf = builder.AddSystem(ExtendedKalmanFilter(config, model))
    y = builder.AddSystem(ConstantVectorSource(np.asarray(y_value, dtype=float)))
    u = builder.AddSystem(ConstantVectorSource(np.asarray(u_value, dtype=float)))
    builder.Connect(y.get_output_port(), ekf.get_input_port_measurement())
    builder.Connect(u.get_output_port(), ekf.get_input_port_control())
    diagram = builder.Build()
    simulator = Simulator(diagram)
    simulator.AdvanceTo(samples * config.period)
    context = ekf.GetMyContextFromRoot(simulator.get_context())
    return ekf, context


def test_constant_disturbance_is_estimated_on_the_linear_model():
    """A joint held still at q = 0.1 against its spring with u = 0 needs d = k·m·q: the
    filter's disturbance estimate converges there."""
    model = LinearModel()
    config = EkfConfig(period=0.02, measurement="position", disturbance=True)
    q = np.array([0.1, -0.05])
    ekf, context = _run_filter(model, config, q, [0.0, 0.0], 2000)
    d = ekf.get_output_port_disturbance().Eval(context)
    np.testing.assert_allclose(d, model.m * model.k * q, rtol=1e-6)
    x = ekf.get_output_port_estimated_state().Eval(context)
    np.testing.assert_allclose(x, [*q, 0, 0], atol=1e-7)
    stats = _statistics(ekf, context)
    assert stats["initialized"] == 1 and stats["resets"] == 0 and stats["skipped_corrections"] == 0


def test_nan_measurement_skips_the_correction_and_divergence_resets():
    model = LinearModel()
    config = EkfConfig(period=0.05, measurement="position")
    ekf, context = _run_filter(model, config, [math.nan, 0.0], [0.0, 0.0], 10)
    stats = _statistics(ekf, context)
    assert stats["initialized"] == 0 and stats["skipped_corrections"] == 11
    assert np.all(np.isnan(ekf.get_output_port_estimated_state().Eval(context)))

    # An unstable model without corrections (NaN measurements from t = 0.05 s on, after
    # a first good one) blows the covariance up: a reset, counted, and NaN out.
    unstable = LinearModel(k=(-400.0, -400.0), c=(0.0, 0.0))
    config = EkfConfig(period=0.05, measurement="position", max_variance=1e4)
    builder = DiagramBuilder()
    ekf = builder.AddSystem(ExtendedKalmanFilter(config, unstable))
    nan = builder.AddSystem(ConstantVectorSource([math.nan, math.nan]))
    u = builder.AddSystem(ConstantVectorSource([0.0, 0.0]))
    builder.Connect(nan.get_output_port(), ekf.get_input_port_measurement())
    builder.Connect(u.get_output_port(), ekf.get_input_port_control())
    simulator = Simulator(builder.Build())
    context = ekf.GetMyContextFromRoot(simulator.get_mutable_context())
    filt = _Filter(config, unstable)
    z, P = filt.initial(np.zeros(2))
    context.get_mutable_abstract_state(0).set_value(_Posterior(time=0.0, z=z, P=P))
    simulator.Initialize()
    variances = []
    for k in range(1, 12):
        simulator.AdvanceTo(k * 0.05)
        variances.append(ekf.get_output_port_variance().Eval(context).max())
    stats = _statistics(ekf, context)
    assert stats["resets"] == 1 and stats["initialized"] == 0
    finite = [v for v in variances if np.isfinite(v)]
    assert finite == sorted(finite) and finite[-1] <= 1e4 and len(finite) < len(variances)
    assert np.all(np.isnan(ekf.get_output_port_estimated_state().Eval(context)))


def test_bad_config_names_the_field():
    with pytest.raises(ValueError, match=r"EkfConfig.measurement = 'velocity'"):
        EkfConfig(period=0.01, measurement="velocity")
    with pytest.raises(ValueError, match=r"EkfConfig.period = -1"):
        EkfConfig(period=-1)
    with pytest.raises(ValueError, match=r"EkfConfig.position_std\[1\] = -0.1"):
        EkfConfig(period=0.01, position_std=(1e-3, -0.1)).stds(2)
    with pytest.raises(ValueError, match=r"EkfConfig.velocity_std = \(1, 2, 3\).*give 2 numbers"):
        EkfConfig(period=0.01, velocity_std=(1, 2, 3)).stds(2)


# -- In the closed loop ------------------------------------------------------------------


def _paper_nmpc(duration, **changes):
    import dataclasses

    from drake_arm.studies.paper_2020 import paper_scenarios

    (base,) = [s for s in paper_scenarios() if s.controller.kind == "nmpc" and s.dt == 0.01]
    return dataclasses.replace(base, duration=duration, **changes)


def test_position_only_encoders_track_within_twice_the_exact_state_nmpc():
    """Encoders with 0.5 mrad noise and an EKF for the velocities (the paper's NMPC at
    dt = 0.01 s): tracking within 2x of the NMPC that reads the exact state, and the
    estimate within a few noise levels of the plant's true state."""
    from drake_arm.diagram import SimulateClosedLoop
    from drake_arm.metrics import metrics_from_run
    from drake_arm.scenario import EstimatorSpec, FaultSpec

    exact = metrics_from_run(SimulateClosedLoop(_paper_nmpc(3.0)))
    noisy = _paper_nmpc(
        3.0,
        estimator=EstimatorSpec(measurement="position"),
        faults=FaultSpec(noise_std=[5e-4, 5e-4, 0.0, 0.0]),
    )
    result = SimulateClosedLoop(noisy)
    metrics = metrics_from_run(result)
    assert result.completed and result.x_hat.shape == result.x.shape
    assert np.all(np.array(metrics["error"]["rms"]) <= 2 * np.array(exact["error"]["rms"]))
    # The estimate against the plant's state (the truth), not against the measurement.
    rms = np.sqrt(np.mean((result.x_hat - result.x) ** 2, axis=0))
    np.testing.assert_allclose(metrics["estimation_error"]["rms"], rms, rtol=1e-12)
    assert np.all(rms[:2] < 5e-4) and np.all(rms[2:] < 1e-2)
    assert metrics["estimation_error"]["samples_without_estimate"] == 0


def test_exact_measurements_give_the_true_state_and_the_pid_reads_the_estimate():
    """With the model exact and no noise the filter's estimate is the plant's state to
    1e-6 (its prediction is the plant's dynamics), for the PID's loop too."""
    import dataclasses

    from drake_arm.diagram import SimulateClosedLoop
    from drake_arm.scenario import EstimatorSpec
    from drake_arm.studies.paper_2020 import paper_scenarios

    (pid,) = [s for s in paper_scenarios() if s.controller.kind == "pid" and s.dt == 0.01]
    for scenario in (
        _paper_nmpc(1.0, estimator=EstimatorSpec(measurement="position")),
        dataclasses.replace(pid, duration=1.0, estimator=EstimatorSpec(measurement="position")),
    ):
        result = SimulateClosedLoop(scenario)
        assert result.completed
        np.testing.assert_allclose(result.x_hat, result.x, atol=1e-6)
        assert np.all(result.d_hat == 0.0)  # no disturbance model: zeros


def test_estimator_in_yaml_and_its_bad_values(tmp_path):
    from drake_arm.scenario import ScenarioError, loads_scenario

    scenario = loads_scenario(
        "estimator: {measurement: position, disturbance: true, position_std: 0.001}\n"
    )
    config = scenario.estimator_config()
    assert config.measurement == "position" and config.disturbance
    assert config.position_std == (0.001, 0.001) and config.period == scenario.dt
    assert loads_scenario("name: x\n").estimator is None
    for text, match in [
        ("estimator: {measurement: velocity}", r"EstimatorSpec.measurement = 'velocity'"),
        ("estimator: {position_std: -0.1}", r"EstimatorSpec.position_std\[0\] = -0.1"),
        ("estimator: {position_std: 0.0}", r"EstimatorSpec.position_std\[0\] = 0.0"),
        (
            "estimator: {velocity_process_std: [1, 2, 3]}",
            r"EstimatorSpec.velocity_process_std = \[1.0, 2.0, 3.0\].*2 joints",
        ),
        ("estimator: {disturbance: maybe}", r"estimator.disturbance"),
    ]:
        with pytest.raises(ScenarioError, match=match):
            loads_scenario(text)


# -- Offset-free NMPC --------------------------------------------------------------------


def test_offset_free_nmpc_removes_a_constant_torque_disturbance():
    """A constant torque [1.5, −0.8] N·m on the paper's arm held at a pose: the NMPC with
    the estimator's disturbance (state or encoders) settles on the pose to 1e-6 rad and
    estimates the torque to 1e-6 N·m; the nominal NMPC keeps an offset of centiradians."""
    from drake_arm.diagram import SimulateClosedLoop
    from drake_arm.scenario import (
        EstimatorSpec,
        FaultSpec,
        NmpcSpec,
        SinusoidSpec,
        TorquePulseSpec,
        default_scenario,
    )

    push = np.array([1.5, -0.8])
    pulse = TorquePulseSpec(start=0.0, duration=100.0, torque=list(push))
    faults = FaultSpec(torque_pulses=[pulse])

    def final_error(estimator):
        scenario = default_scenario(
            duration=8.0,
            reference=SinusoidSpec(offset=[0.2, -0.1], amplitude=[0.0, 0.0]),
            controller=NmpcSpec(dt=0.05),
            faults=faults,
            estimator=estimator,
        )
        result = SimulateClosedLoop(scenario)
        assert result.completed
        return np.abs(result.x[-20:, :2] - result.x_ref[-20:, :2]).max(), result

    nominal, _ = final_error(None)
    assert nominal > 1e-2
    for measurement in ("state", "position"):
        error, result = final_error(EstimatorSpec(measurement=measurement, disturbance=True))
        assert error < 1e-6
        np.testing.assert_allclose(result.d_hat[-1], push, atol=1e-6)
        assert result.scenario.controller_config().disturbance_input


def test_disturbance_parameter_zero_is_the_nominal_ocp_and_d_shifts_the_torque():
    """The OCP with disturbance_input and d = 0 has the nominal OCP's solution (IPOPT, to
    1e-9); with d the plan's torque is the nominal plan's minus d when no bound is active
    (the linear-in-u dynamics see u + d: the same states)."""
    import dataclasses

    from drake_arm.controllers.casadi_backend import CasadiBackend
    from drake_arm.controllers.ocp import NmpcConfig, make_checked_problem
    from drake_arm.references import Sinusoid
    from tests.conftest import preview_at

    config = NmpcConfig(horizon=5, dt=0.05)
    offset_free = dataclasses.replace(config, disturbance_input=True)
    preview = preview_at(Sinusoid(), 0.3, config)
    x0 = np.array([0.01, -0.02, 0.0, 0.1]) + np.concatenate(Sinusoid().evaluate(0.3)[:2])
    nominal_problem, _ = make_checked_problem(x0, preview, config)
    nominal = CasadiBackend(config).solve(nominal_problem)
    backend = CasadiBackend(offset_free)
    zero_problem, _ = make_checked_problem(x0, preview, offset_free, disturbance=[0.0, 0.0])
    zero = backend.solve(zero_problem)
    np.testing.assert_allclose(zero.U, nominal.U, atol=1e-9)
    d = np.array([0.7, -0.3])
    pushed_problem, _ = make_checked_problem(x0, preview, offset_free, disturbance=d)
    np.testing.assert_allclose(pushed_problem.u_ref, nominal_problem.u_ref - d, atol=1e-12)
    pushed = backend.solve(pushed_problem)
    np.testing.assert_allclose(pushed.X, nominal.X, atol=1e-7)
    np.testing.assert_allclose(pushed.U, nominal.U - d, atol=1e-7)


def test_offset_free_is_refused_where_it_cannot_work():

    from drake_arm.controllers.drake_backend import DrakeBackend
    from drake_arm.controllers.ocp import NmpcConfig, OcpProblem

    with pytest.raises(ValueError, match="disturbance_input = True is not allowed with backend"):
        DrakeBackend(NmpcConfig(disturbance_input=True))  # the config is casadi's
    for backend in ("drake", "compiled"):
        with pytest.raises(ValueError, match=rf"backend = '{backend}' is not allowed with dist"):
            NmpcConfig(backend=backend, disturbance_input=True)
    with pytest.raises(ValueError, match="NmpcConfig.disturbance_input = 1"):
        NmpcConfig(disturbance_input=1)
    with pytest.raises(ValueError, match="disturbance has non-finite entries"):
        OcpProblem(np.zeros(4), np.zeros((6, 4)), np.zeros((5, 2)), disturbance=[np.nan, 0])


# -- Adaptive: the payload's mass ---------------------------------------------------------


def test_mass_parametrized_model_is_the_arm_carrying_that_mass():
    """M(q; m), h(q, v; m) interpolated from 0 and 1 kg give the forward dynamics of Drake's
    parse of the arm carrying m (here 0.37 kg), at random states and torques, to 1e-10."""
    import casadi as ca

    from drake_arm.arm_model import PayloadArmModel
    from drake_arm.resources import THREE_LINK_ARM_URL
    from drake_arm.robot_model import LoadRobotModel, Payload

    robot = LoadRobotModel(THREE_LINK_ARM_URL)
    body = "forearm"
    point = (0.05, -0.02, 0.3)
    unit = robot.with_payloads([Payload(body, 1.0, point)]).arm_model()
    carried = robot.with_payloads([Payload(body, 0.37, point)]).arm_model()
    model = PayloadArmModel(robot.arm_model(), unit)
    n = robot.num_joints
    x, u, m = ca.SX.sym("x", 2 * n), ca.SX.sym("u", n), ca.SX.sym("m")
    model.mass = m
    f = ca.Function("f", [x, u, m], [model.forward_dynamics(x, u)])
    g = ca.Function("g", [x, u], [carried.forward_dynamics(x, u)])
    rng = np.random.default_rng(3)
    for _ in range(20):
        xs, us = rng.uniform(-2, 2, 2 * n), rng.uniform(-10, 10, n)
        np.testing.assert_allclose(np.array(f(xs, us, 0.37)), np.array(g(xs, us)), atol=1e-10)


def test_adaptive_estimate_finds_a_payload_picked_up_during_the_run():
    """The plant picks up 0.3 kg at the forearm's tip at t = 1 s (its states equal the run
    without it until then, and differ after); the filter's mass estimate, from encoders,
    is within 10 % of 0.3 kg within 0.5 s and stays there."""
    from drake_arm.diagram import SimulateClosedLoop
    from drake_arm.scenario import EstimatorSpec, FaultSpec, PayloadStepSpec

    tip = [0.0, 0.0, 1.0]
    step = PayloadStepSpec(time=1.0, body="link2", mass=0.3, position=tip)
    estimator = EstimatorSpec(measurement="position", payload_body="link2", payload_position=tip)
    result = SimulateClosedLoop(
        _paper_nmpc(2.5, faults=FaultSpec(payload_steps=[step]), estimator=estimator)
    )
    without = SimulateClosedLoop(_paper_nmpc(2.5, estimator=estimator))
    assert result.completed
    before, after = result.t <= 1.0, result.t >= 1.2
    np.testing.assert_array_equal(result.x[before], without.x[before])
    assert np.abs(result.x[after] - without.x[after]).max() > 1e-3
    np.testing.assert_allclose(result.mass_hat[before], 0.0, atol=1e-5)  # 10 mg
    np.testing.assert_allclose(without.mass_hat, 0.0, atol=1e-5)
    settled = result.t >= 1.5
    assert np.all(np.abs(result.mass_hat[settled] - 0.3) <= 0.03)


def test_payload_estimator_and_steps_name_their_bad_fields():
    from drake_arm.scenario import (
        EstimatorSpec,
        FaultSpec,
        PayloadStepSpec,
        ScenarioError,
        default_scenario,
        loads_scenario,
    )

    with pytest.raises(ValueError, match=r"EstimatorSpec.payload_body = 'link9' is not a body"):
        default_scenario(estimator=EstimatorSpec(payload_body="link9"))
    # A mass on the base (welded to the world) or on the shoulder's axis moves with no
    # joint: unobservable.
    for body in ("base", "link1"):
        with pytest.raises(ValueError, match=rf"payload_body = '{body}'.*acts on no joint"):
            default_scenario(estimator=EstimatorSpec(payload_body=body))
    bad = FaultSpec(payload_steps=[PayloadStepSpec(time=1.0, body="link7", mass=0.3)])
    with pytest.raises(ValueError, match=r"FaultSpec.payload_steps\[0\].body = 'link7'"):
        default_scenario(faults=bad)
    with pytest.raises(ScenarioError, match=r"PayloadStepSpec.mass = -0.3"):
        loads_scenario("faults: {payload_steps: [{time: 1, body: link2, mass: -0.3}]}")
    with pytest.raises(ScenarioError, match=r"payload_steps\[0\].time = -1"):
        loads_scenario("faults: {payload_steps: [{time: -1, body: link2, mass: 0.3}]}")
    with pytest.raises(ScenarioError, match=r"EstimatorSpec.payload_position = \[1.0\]"):
        loads_scenario("estimator: {payload_body: link2, payload_position: [1.0]}")


def test_estimation_study_writes_its_table_plots_and_the_adaptive_convergence(tmp_path):
    import json

    from drake_arm.studies.estimation_study import PAYLOAD_MASS, run_estimation_study

    records, files = run_estimation_study(tmp_path, duration=3.0, cases=["payload picked up"])
    assert [f.name for f in files] == [
        "estimation_study.md",
        "estimation_study.json",
        "estimation_study.png",
        "estimation_study_mass.png",
    ]
    assert all(f.stat().st_size > 0 for f in files)
    (adaptive,) = [r for r in records if "payload_convergence_time" in r]
    assert adaptive["payload_convergence_time"] is not None
    assert adaptive["payload_convergence_time"] <= 2.0  # the target
    assert abs(adaptive["payload_mass_final"] - PAYLOAD_MASS) <= 0.1 * PAYLOAD_MASS
    saved = json.loads(files[1].read_text())
    assert [r["name"] for r in saved["runs"]] == [r["name"] for r in records]
    assert "within 10 %" in files[0].read_text()


def test_cli_run_with_an_estimator_writes_its_logs_and_picture(tmp_path):
    """`drake-arm run` of a scenario with an estimator: logs.csv carries x̂ and d̂ (equal to
    the Python API's run of the same scenario), and estimation.png is written."""
    from drake_arm.cli import main
    from drake_arm.diagram import SimulateClosedLoop
    from drake_arm.scenario import load_scenario

    path = tmp_path / "encoders.yaml"
    path.write_text(
        "name: encoders\ncontroller: {dt: 0.05}\nduration: 1.0\n"
        "estimator: {measurement: position, disturbance: true}\n"
        "faults: {noise_std: [0.0005, 0.0005, 0.0, 0.0]}\n"
    )
    out = tmp_path / "out"
    assert main(["run", "--scenario", str(path), "--out", str(out), "--quiet"]) == 0
    assert (out / "estimation.png").stat().st_size > 0
    header = (out / "logs.csv").read_text().splitlines()[0].split(",")
    table = np.loadtxt(out / "logs.csv", delimiter=",", skiprows=1)
    result = SimulateClosedLoop(load_scenario(path))
    for i, name in enumerate(["theta1_hat", "theta2_hat", "theta1_dot_hat", "theta2_dot_hat"]):
        np.testing.assert_allclose(table[:, header.index(name)], result.x_hat[:, i], rtol=1e-9)
    np.testing.assert_allclose(table[:, header.index("d1_hat")], result.d_hat[:, 0], atol=1e-9)


def test_adaptive_nmpc_ocp_with_mass_m_is_the_ocp_of_the_arm_carrying_m():
    """The NLP with payload_input and m = 0.37 kg as a parameter gives IPOPT's plan of the
    NLP built on Drake's parse of the arm carrying 0.37 kg (to 1e-7), and the feed-forward
    is that arm's inverse dynamics (to 1e-10)."""
    import dataclasses

    from drake_arm.arm_model import PayloadArmModel
    from drake_arm.controllers.casadi_backend import CasadiBackend
    from drake_arm.controllers.ocp import NmpcConfig, make_checked_problem
    from drake_arm.references import Sinusoid
    from drake_arm.resources import PAPER_ARM_URL
    from drake_arm.robot_model import LoadRobotModel, Payload
    from tests.conftest import preview_at

    robot = LoadRobotModel(PAPER_ARM_URL)
    tip = (0.0, 0.0, 1.0)
    model = PayloadArmModel(
        robot.arm_model(), robot.with_payloads([Payload("link2", 1.0, tip)]).arm_model()
    )
    carried = robot.with_payloads([Payload("link2", 0.37, tip)]).arm_model()
    # Q_N = Q: the LQR terminal weight is the nominal arm's (linearised without payload).
    config = NmpcConfig(horizon=5, dt=0.05, terminal_cost="stage")
    adaptive = dataclasses.replace(config, payload_input=True)
    preview = preview_at(Sinusoid(), 0.3, config)
    x0 = np.array([0.01, -0.02, 0.0, 0.1]) + np.concatenate(Sinusoid().evaluate(0.3)[:2])
    expected_problem, _ = make_checked_problem(x0, preview, config, carried)
    problem, _ = make_checked_problem(x0, preview, adaptive, model.with_mass(0.37))
    np.testing.assert_allclose(problem.u_ref, expected_problem.u_ref, atol=1e-10)
    problem = dataclasses.replace(problem, payload_mass=0.37)
    plan = CasadiBackend(adaptive, model).solve(problem)
    expected = CasadiBackend(config, carried).solve(expected_problem)
    assert plan.success and expected.success
    np.testing.assert_allclose(plan.U, expected.U, atol=1e-7)
    np.testing.assert_allclose(plan.X, expected.X, atol=1e-9)
    with pytest.raises(ValueError, match="payload_input = True needs a PayloadArmModel"):
        CasadiBackend(adaptive, robot.arm_model())
    with pytest.raises(ValueError, match="backend = 'compiled' is not allowed with payload"):
        NmpcConfig(backend="compiled", payload_input=True)


def test_adaptive_nmpc_uses_the_estimated_payload():
    """0.3 kg picked up at t = 1 s: the NMPC that takes the filter's mass estimate tracks
    the rest of the run at least 2x better (RMS per joint) than the NMPC that does not."""
    from drake_arm.diagram import SimulateClosedLoop
    from drake_arm.scenario import EstimatorSpec, FaultSpec, PayloadStepSpec

    tip = [0.0, 0.0, 1.0]
    step = PayloadStepSpec(time=1.0, body="link2", mass=0.3, position=tip)
    faults = FaultSpec(payload_steps=[step])
    adaptive = _paper_nmpc(
        3.0,
        faults=faults,
        estimator=EstimatorSpec(measurement="position", payload_body="link2", payload_position=tip),
    )
    assert adaptive.controller_config().payload_input
    runs = [SimulateClosedLoop(s) for s in (adaptive, _paper_nmpc(3.0, faults=faults))]
    late = runs[0].t >= 1.5
    rms = [np.sqrt(np.mean((r.x[late, :2] - r.x_ref[late, :2]) ** 2, axis=0)) for r in runs]
    assert np.all(rms[0] * 2 <= rms[1]), rms
    assert abs(runs[0].mass_hat[-1] - 0.3) < 0.03


# --- the tracking floor (drake_arm/studies/tracking_bound.py) -----------------------------


def test_the_tracking_floor_is_zero_on_a_followable_reference_and_below_the_nmpc():
    """The floor (the least Σ|q − q_ref|² of any torque sequence within the limits, the
    future known) is 0 where the reference starts at rest and can be followed, and no
    more than an NMPC's own error on the same arm and discretisation."""
    from drake_arm.arm_model import EquationsArmModel
    from drake_arm.controllers.ocp import nmpc_preset
    from drake_arm.params import ArmParams
    from drake_arm.scenario import default_reference
    from drake_arm.studies.tracking_bound import best_tracking

    config = nmpc_preset("table2_dt0.01")
    reference = default_reference().to_reference(2)
    nominal = best_tracking(EquationsArmModel(), reference, config, duration=1.0)
    assert nominal.status == "Solve_Succeeded"
    assert max(nominal.rms) < 1e-6
    heavy_model = EquationsArmModel(ArmParams(M2=1.5))
    heavy = best_tracking(heavy_model, reference, config, duration=0.99)  # the run's nodes
    assert heavy.status == "Solve_Succeeded" and min(heavy.rms) > 1e-3
    assert np.all(np.abs(heavy.u) <= 20.0 + 1e-6)
    # An NMPC that knows the heavier arm exactly is one such torque sequence (held for
    # dt = h, the plant integrated to 1e-9): its summed squared error is at least the floor's.
    from drake_arm.diagram import SimulateClosedLoop
    from drake_arm.scenario import ArmSpec, NmpcSpec, Scenario

    spec = dataclasses.replace(
        NmpcSpec.from_preset("table2_dt0.01"), reference_governor=None, terminal_hold=None
    )
    scenario = Scenario(arm=ArmSpec(M2=1.5), plant="lagrange", controller=spec, duration=1.0)
    run = SimulateClosedLoop(scenario)
    assert run.completed and len(run.t) == 100
    np.testing.assert_allclose(run.t, heavy.t, atol=1e-12)
    nmpc_sum = float(np.sum((run.x[:, :2] - run.x_ref[:, :2]) ** 2))
    floor_sum = float(np.sum((heavy.q - reference.evaluate_many(heavy.t)[:, :2]) ** 2))
    assert floor_sum <= nmpc_sum + 1e-9
    assert floor_sum > 0.1 * nmpc_sum  # the floor is not a trivial one
