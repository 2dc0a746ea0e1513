"""The NMPC on arms other than the paper's: 3 and 7 joints from their URDFs.

Oracles: LQR (the unconstrained OCP with the linearised model and the DARE
terminal weight is LQR, for any n), the backends against each other (IPOPT,
the fast SQP, Drake's MathematicalProgram), the implicit midpoint rule against
its closed form on a linear system, the PID on the same task, and the paper's
hand-written equations against the generated model on the paper's own study.
"""

import dataclasses

import numpy as np
import pytest
from pydrake.systems.controllers import DiscreteTimeLinearQuadraticRegulator

from drake_arm.arm_model import ArmModel, EquationsArmModel, JointLimits
from drake_arm.controllers import ocp
from drake_arm.controllers.casadi_backend import CasadiBackend
from drake_arm.controllers.drake_backend import DrakeBackend
from drake_arm.controllers.fast_backend import SqpBackend, SqpOptions
from drake_arm.controllers.ocp import nmpc_config_for
from drake_arm.diagram import SimulateClosedLoop
from drake_arm.metrics import metrics_from_run
from drake_arm.references import Sinusoid
from drake_arm.resources import IIWA14_URL, THREE_LINK_ARM_URL
from drake_arm.robot_model import LoadRobotModel
from drake_arm.scenario import Scenario, load_scenario
from drake_arm.studies.paper_2020 import paper_scenarios
from tests.conftest import UNCONSTRAINED, preview_at

SCENARIOS = __import__("pathlib").Path(__file__).resolve().parents[1] / "scenarios"
# Rest poses away from q = 0 (where gravity needs torque and the arm is bent).
ARMS = {
    3: (THREE_LINK_ARM_URL, (0.2, 0.4, 0.6)),
    7: (IIWA14_URL, (0.0, 0.5, 0.0, -1.2, 0.0, 0.6, 0.0)),
}


def _config(n: int, **fields) -> ocp.NmpcConfig:
    url, pose = ARMS[n]
    model = LoadRobotModel(url).arm_model()
    defaults = dict(
        horizon=5,
        dt=0.05,
        Q=(100.0,) * n + (1.0,) * n,
        R=(1e-3,) * n,
        terminal_pose=pose,
        prediction_method="implicit_midpoint" if n == 7 else "rk4",
    )
    return nmpc_config_for(model, **{**defaults, **fields}), model, pose


@pytest.mark.parametrize("n", [3, 7])
def test_unconstrained_linear_ocp_reproduces_lqr(n, rng):
    config, model, pose = _config(n, **UNCONSTRAINED)
    backend = CasadiBackend(config, model, linearize_about=pose)
    x_rest, u_rest = ocp.rest_point(pose, model)
    A, B = ocp.linearize_rk4(config, model, x_rest, u_rest)
    K, _ = DiscreteTimeLinearQuadraticRegulator(A, B, np.diag(config.Q), np.diag(config.R))
    preview = preview_at(Sinusoid(offset=pose, amplitude=0.0, frequency=1.0, phase=0.0), 0, config)
    for _ in range(3):
        x0 = x_rest + rng.normal(scale=[0.1] * n + [0.3] * n)
        solution = backend.solve(ocp.make_problem(x0, preview, config, model))
        assert solution.success, solution.status
        np.testing.assert_allclose(solution.u0, u_rest - K @ (x0 - x_rest), atol=1e-4)


def _random_problems(config, model, pose, rng, count):
    n = config.num_joints
    for _ in range(count):
        reference = Sinusoid(
            offset=pose,
            amplitude=rng.uniform(0.05, 0.3, n),
            frequency=rng.uniform(0.3, 1.5, n),
            phase=rng.uniform(0, 6, n),
        )
        x0 = np.concatenate([np.array(pose) + rng.uniform(-0.1, 0.1, n), rng.uniform(-0.3, 0.3, n)])
        preview = preview_at(reference, float(rng.uniform(0, 10)), config)
        yield ocp.make_problem(x0, preview, config, model)


@pytest.mark.parametrize("n", [3, 7])
def test_backends_agree_on_random_problems(n, rng):
    """IPOPT (exact Hessian), the fast SQP (Gauss-Newton, no JIT here) and Drake's SNOPT
    reach the same optimum, within every bound."""
    config, model, pose = _config(n, max_iter=1000)  # SNOPT: ~150 major iterations cold
    ipopt = CasadiBackend(config, model)
    others = [
        SqpBackend(config, model, options=SqpOptions(jit="off")),
        DrakeBackend(config, model),
        # IPOPT on the cost's constant (Gauss-Newton) Hessian: the same KKT point.
        CasadiBackend(dataclasses.replace(config, ipopt_hessian="gauss-newton"), model),
    ]
    u_min, u_max = config.torque_bounds()
    for problem in _random_problems(config, model, pose, rng, 3):
        expected = ipopt.solve(problem)
        assert expected.success, expected.status
        for backend in others:
            solution = backend.solve(problem)
            assert solution.success and not solution.fallback, solution.status
            # 1e-4 N·m, or 2e-5 relative: at 7 DOF the torques reach 90 N·m and SNOPT's
            # optimality tolerance (relative, 1e-8 on the cost's scale) leaves ~1e-5 of them.
            np.testing.assert_allclose(solution.u0, expected.u0, rtol=2e-5, atol=1e-4)
            assert solution.cost == pytest.approx(expected.cost, rel=1e-6, abs=1e-9)
            assert np.all(solution.U >= u_min - 1e-9) and np.all(solution.U <= u_max + 1e-9)
        # The plan satisfies the model: each interval's defect is zero.
        for k in range(config.horizon):
            defect = ocp.prediction_defect(
                config, model, expected.X[k], expected.U[k], expected.X[k + 1]
            )
            assert np.max(np.abs(np.asarray(defect, dtype=float))) < 1e-7


class _LinearArm(ArmModel):
    """ẋ = A x + B u for one joint: a damped, spring-loaded mass (no mock: a real model)."""

    stiffness, damping, inertia = 4.0, 30.0, 0.05  # N·m/rad, N·m·s/rad, kg·m²
    A = np.array([[0.0, 1.0], [-stiffness / inertia, -damping / inertia]])
    B = np.array([[0.0], [1.0 / inertia]])

    joint_names = ("spring",)
    limits = JointLimits(-3.0, 3.0, 100.0, 100.0)
    key = ("linear-test-arm",)

    def forward_dynamics(self, x, u):
        return self.A @ x + self.B @ u

    def inverse_dynamics(self, q, v, vdot):
        return self.inertia * vdot + self.damping * v + self.stiffness * q

    def damping_rate(self, q) -> float:
        return self.damping / self.inertia  # 600/s


def test_implicit_midpoint_is_the_cayley_map_and_stable_where_rk4_is_not():
    """On ẋ = A x + B u the implicit midpoint rule is x⁺ = (I − hA/2)⁻¹((I + hA/2) x + hBu)
    exactly; with h·|λ| = 30 it decays where RK4 blows up."""
    model = _LinearArm()
    h = 0.05  # the stiff mode: λ ≈ −600/s
    config = ocp.NmpcConfig(
        dt=h, Q=(1.0, 1.0), R=(1.0,), position_lower=-3, position_upper=3,
        velocity_limit=100, torque_limit=100, prediction_method="implicit_midpoint",
    )  # fmt: skip
    step = ocp.prediction_function(config, model)
    I = np.eye(2)  # noqa: E741
    expected_A = np.linalg.solve(I - h / 2 * model.A, I + h / 2 * model.A)
    expected_B = np.linalg.solve(I - h / 2 * model.A, h * model.B)
    x, u = np.array([0.3, -1.0]), np.array([2.0])
    np.testing.assert_allclose(
        np.asarray(step(x, u)).ravel(), expected_A @ x + expected_B @ u, atol=1e-12
    )
    A_lin, B_lin = ocp.linearize_rk4(config, model, x, u)
    np.testing.assert_allclose(A_lin, expected_A, atol=1e-10)
    np.testing.assert_allclose(B_lin, expected_B, atol=1e-10)
    assert np.max(np.abs(np.linalg.eigvals(expected_A))) < 1.0
    rk4 = dataclasses.replace(config, prediction_method="rk4")
    A_rk4, _ = ocp.linearize_rk4(rk4, model, x, u)
    assert np.max(np.abs(np.linalg.eigvals(A_rk4))) > 1.0
    # The automatic substeps for RK4 restore stability: (h / m)·λ <= 1.
    assert ocp.prediction_substeps_for(model, h, [0.0]) == 30


def _shortened(name: str, duration: float) -> Scenario:
    return dataclasses.replace(load_scenario(SCENARIOS / name), duration=duration)


@pytest.mark.slow
@pytest.mark.parametrize(
    "nmpc_file, pid_file, duration",
    [
        ("three_link_arm.yaml", "three_link_arm_pid.yaml", 4.0),
        ("iiwa14.yaml", "iiwa14_pid.yaml", 1.0),
    ],
)
def test_nmpc_holds_every_bound_and_tracks_better_than_the_pid(nmpc_file, pid_file, duration):
    nmpc = _shortened(nmpc_file, duration)
    if nmpc.num_joints == 7:  # IPOPT here: the fast backend's JIT build takes ~40 s at 7 DOF
        nmpc = dataclasses.replace(
            nmpc, controller=dataclasses.replace(nmpc.controller, backend="casadi")
        )
    runs = [SimulateClosedLoop(scenario) for scenario in (nmpc, _shortened(pid_file, duration))]
    (nmpc_metrics, pid_metrics) = (metrics_from_run(run) for run in runs)
    for run, metrics in zip(runs, (nmpc_metrics, pid_metrics), strict=True):
        assert run.completed, run.stopped_reason
        assert metrics["torque_violations"] == 0
        assert run.left_bounds_time is None
        assert len(metrics["error"]["rms"]) == nmpc.num_joints
    assert nmpc_metrics["solver_failures"] == 0
    limits = nmpc.limits
    assert np.all(np.abs(runs[0].u) <= np.array(limits.effort) + 1e-9)
    # Better on every joint, by a wide margin on the worst one.
    nmpc_rms, pid_rms = (np.array(m["error"]["rms"]) for m in (nmpc_metrics, pid_metrics))
    assert np.all(nmpc_rms < pid_rms), (nmpc_rms, pid_rms)
    assert np.max(nmpc_rms) < 0.2 * np.max(pid_rms)


@pytest.mark.slow
def test_paper_study_with_the_generated_model_equals_the_hand_written_equations():
    """The paper's NMPC runs (10 s of each dt) predicting with the model generated from the
    URDF give the errors of the same runs predicting with dynamics.py to 1e-8 rad."""
    for scenario in paper_scenarios(duration=10.0):
        if scenario.controller.kind != "nmpc":
            continue
        generated = SimulateClosedLoop(scenario)
        equations = SimulateClosedLoop(scenario, controller_model=EquationsArmModel())
        assert generated.completed and equations.completed
        np.testing.assert_allclose(generated.x, equations.x, rtol=0, atol=1e-8)
        a, b = metrics_from_run(generated)["error"], metrics_from_run(equations)["error"]
        for key in ("mean", "max", "rms"):
            np.testing.assert_allclose(a[key], b[key], rtol=0, atol=1e-8)
