"""End-effector path references: inverse kinematics along Cartesian paths, splined.

Oracles: MultibodyPlant's ``CalcPointsPositions`` (through
``RobotModel.end_effector_positions``) for the point the IK references put on
the path, to 1e-6 m at the samples (the task's bound; the solver's polish
reaches 1e-9 m); central differences of q_ref for v_ref and v̇_ref; the shapes'
own geometry (radius, plane) by hand.
"""

import dataclasses
import math
import re

import numpy as np
import pytest

from drake_arm.end_effector import (
    CartesianPath,
    MakeEndEffectorPathReference,
    plane_axes,
)
from drake_arm.robot_model import LoadRobotModel
from drake_arm.scenario import ScenarioError, loads_scenario

PAPER_ARM = "package://drake_arm/two_link_arm.urdf"
THREE_LINK = "package://drake_arm/three_link_arm.urdf"
IIWA = "package://drake_arm/iiwa14.urdf"
PI = math.pi

# The circle for the paper's arm: the tip (link2, 1 m along it) in the x-z plane.
CIRCLE = CartesianPath(
    shape="circle", center=(0.3, 0.0, 1.7), radius=0.2, normal=(0.0, 1.0, 0.0), period=6.0
)


def _reference(source, path, frame, offset, *, guess=None, step=0.05):
    robot = LoadRobotModel(source)
    limits = robot.limits
    reference = MakeEndEffectorPathReference(
        robot,
        path,
        frame=frame,
        offset=offset,
        lower=limits.position_lower,
        upper=limits.position_upper,
        velocity_limit=limits.velocity,
        initial_guess=guess,
        sample_step=step,
    )
    return robot, reference


CASES = {
    "paper_arm_circle": (PAPER_ARM, CIRCLE, "link2", (0.0, 0.0, 1.0), None),
    "three_link_line": (
        THREE_LINK,
        CartesianPath(shape="line", start=(0.59, 0.12, 0.7), end=(0.59, 0.4, 0.46), period=4.0),
        "tool",  # welded to the forearm: merged into its joint's node
        (0.0, 0.0, 0.0),
        [0.2, 0.5, 0.8],
    ),
    "iiwa_figure8": (
        IIWA,
        CartesianPath(
            shape="figure8", center=(0.55, 0.0, 0.55), radius=0.2, normal=(1.0, 0.0, 0.0),
            period=8.0,
        ),  # fmt: skip
        "iiwa_link_7",
        (0.0, 0.0, 0.1),
        [0.0, 0.5, 0.0, -1.2, 0.0, 0.6, 0.0],
    ),
}


@pytest.mark.parametrize("case", list(CASES))
def test_ik_reference_puts_the_point_on_the_path(case):
    source, path, frame, offset, guess = CASES[case]
    robot, reference = _reference(source, path, frame, offset, guess=guess)
    times = reference.sample_times
    q = reference.evaluate_many(times)[:, : robot.num_joints]
    drake = robot.end_effector_positions(q, reference.frame, offset)
    np.testing.assert_allclose(drake, path.positions(times), rtol=0, atol=1e-6)
    # Between the samples the spline is an interpolation: close, not exact (5 cm steps).
    middle = (times[:-1] + times[1:]) / 2
    q_middle = reference.evaluate_many(middle)[:, : robot.num_joints]
    between = robot.end_effector_positions(q_middle, reference.frame, offset)
    assert np.max(np.linalg.norm(between - path.positions(middle), axis=1)) < 1e-4
    # Inside the bounds the controller enforces.
    limits = robot.limits
    assert np.all(q >= np.array(limits.position_lower)) and np.all(q <= limits.position_upper)


def test_velocities_and_accelerations_are_the_splines_derivatives_and_a_lap_repeats():
    robot, reference = _reference(PAPER_ARM, CIRCLE, "link2", (0.0, 0.0, 1.0))
    n, h = robot.num_joints, 1e-5
    times = np.array([0.013, 1.7, 2.95, 5.999, 7.3])  # 7.3 s: the second lap
    rows = reference.evaluate_many(times)
    plus, minus = reference.evaluate_many(times + h), reference.evaluate_many(times - h)
    np.testing.assert_allclose(rows[:, n : 2 * n], (plus - minus)[:, :n] / (2 * h), atol=1e-6)
    np.testing.assert_allclose(
        rows[:, 2 * n :], (plus - minus)[:, n : 2 * n] / (2 * h), atol=1e-4
    )
    # Periodic: one period later the same position, velocity and acceleration, and the
    # joint path closes smoothly at t = T (the periodic end condition).
    np.testing.assert_allclose(reference.evaluate_many(times + 6.0), rows, atol=1e-12)
    across = reference.evaluate_many(np.array([6.0 - 1e-9, 6.0 + 1e-9]))
    np.testing.assert_allclose(across[0], across[1], atol=1e-6)
    # evaluate and evaluate_many agree.
    q, v, vdot = reference.evaluate(1.7)
    np.testing.assert_array_equal(np.concatenate([q, v, vdot]), rows[1])


def test_the_shapes_geometry():
    u, w = plane_axes((0.0, 1.0, 0.0))
    np.testing.assert_array_equal(u, [1.0, 0.0, 0.0])  # x: the first axis normal to y
    np.testing.assert_allclose(w, [0.0, 0.0, -1.0])  # y × x
    times = np.linspace(0.0, 6.0, 37)
    p = CIRCLE.positions(times)
    np.testing.assert_allclose(np.linalg.norm(p - [0.3, 0.0, 1.7], axis=1), 0.2, atol=1e-15)
    np.testing.assert_array_equal(p[:, 1], 0.0)
    np.testing.assert_allclose(p[0], [0.5, 0.0, 1.7], atol=1e-15)
    eight = CartesianPath(shape="figure8", center=(1, 2, 3), radius=0.5, normal=(0, 0, 2))
    q = eight.positions(np.linspace(0.0, 1.0, 201))  # holds φ = π/4 (t = 1/8)
    np.testing.assert_allclose(q[:, 2], 3.0)
    assert np.ptp(q[:, 0]) == pytest.approx(1.0) and np.ptp(q[:, 1]) == pytest.approx(0.5)
    line = CartesianPath(shape="line", start=(0, 0, 1), end=(1, 0, 1), period=2.0)
    np.testing.assert_allclose(line.positions([0.0, 0.5, 1.0, 2.0])[:, 0], [0, 0.5, 1, 0])
    rows = ((0, 0, 0, 1), (1, 1, 0, 1), (3, 1, 1, 1))
    waypoints = CartesianPath(shape="waypoints", waypoints=rows)
    np.testing.assert_allclose(
        waypoints.positions([0.0, 1.0, 3.0, 9.0]), [[0, 0, 1], [1, 0, 1], [1, 1, 1], [1, 1, 1]],
        atol=1e-15,
    )  # fmt: skip


def test_unreachable_and_singular_points_are_errors_naming_the_time_and_point():
    far = CartesianPath(
        shape="circle", center=(0.3, 0.0, 1.9), radius=0.3, normal=(0.0, 1.0, 0.0), period=2.0
    )
    # By hand: the first sample (every 0.02 s) farther than L1 + L2 = 2 m from the shoulder.
    times = np.linspace(0.0, 2.0, 101)
    first = int(np.flatnonzero(np.linalg.norm(far.positions(times), axis=1) > 2.0)[0])
    assert times[first] == pytest.approx(1.12)
    with pytest.raises(ValueError, match=r"\[0.02107, 0, 2.01\] m at t = 1.12 s is out of reach"):
        _reference(PAPER_ARM, far, "link2", (0.0, 0.0, 1.0), step=0.02)
    # The line ends with the arm stretched straight up (|p| = L1 + L2 = 2 m at t = 1 s).
    stretched = CartesianPath(shape="line", start=(0.0, 0.0, 1.5), end=(0.0, 0.0, 2.0), period=2.0)
    with pytest.raises(ValueError, match=r"\[0, 0, 2\] m at t = 1 s is singular"):
        _reference(PAPER_ARM, stretched, "link2", (0.0, 0.0, 1.0), step=0.02)
    with pytest.raises(ValueError, match="frame = 'tool' is not a body or frame"):
        _reference(PAPER_ARM, CIRCLE, "tool", (0.0, 0.0, 1.0))
    # A lap in 50 ms: about 25 m/s at the tip, beyond the joints' 10 rad/s.
    fast = dataclasses.replace(CIRCLE, period=0.05)
    with pytest.raises(ValueError, match=r"t = 0.01 s: joint 1 must move at .* rad/s from the "
                                         r"sample before \(limit 10 rad/s\)"):  # fmt: skip
        _reference(PAPER_ARM, fast, "link2", (0.0, 0.0, 1.0), step=0.01)


SCENARIO = """
name: circle
reference: !EndEffectorPath {{frame: link2, offset: [0.0, 0.0, 1.0], shape: circle,
  center: [0.3, 0.0, 1.7], radius: 0.2, normal: [0.0, 1.0, 0.0], period: 6.0{extra}}}
duration: 1.0
"""


def test_scenario_tag_and_its_errors():
    scenario = loads_scenario(SCENARIO.format(extra=""))
    reference = scenario.joint_reference()
    q0, v0, _ = reference.evaluate(0.0)
    np.testing.assert_array_equal(scenario.x0, np.concatenate([q0, v0]))  # starts on it
    assert reference is scenario.joint_reference()  # the IK runs once
    text = SCENARIO.format(extra="")
    for old, new, message in (
        ("shape: circle", "shape: spiral", "EndEffectorPath.shape = 'spiral' is not allowed"),
        ("radius: 0.2", "radius: -1.0", "EndEffectorPath.radius = -1.0 is not allowed"),
        ("[0.0, 0.0, 1.0]", "[1.0, 2.0]", r"EndEffectorPath.offset = \[1.0, 2.0\] is not"),
        ("frame: link2", "frame: tool", "Scenario.reference: frame = 'tool' is not a body"),
        ("radius: 0.2", "radius: 0.5", r"Scenario.reference: the point .* at t = .* s is out of"),
        ("period: 6.0", "period: 6.0, waypoints: [[0, 0, 0, 1]]", "waypoints and file are for"),
        ("period: 6.0", "period: 6.0, colour: red", "unknown key 'reference.colour'"),
    ):  # fmt: skip
        with pytest.raises(ScenarioError, match=message):
            loads_scenario(text.replace(old, new))


def test_end_effector_error_of_a_run_against_a_hand_computation():
    """A run's `end_effector_error`: the arm held on the IK samples gives 0 (to the IK's
    1e-9 m); rotated by δ about the shoulder (the world's y axis through the origin) every
    point moves by 2·|p|·sin(δ/2), the chord of its circle about the shoulder."""
    from types import SimpleNamespace

    from drake_arm.metrics import run_end_effector_errors

    scenario = loads_scenario(SCENARIO.format(extra=""))
    reference = scenario.joint_reference()
    t = reference.sample_times[:50]
    q = reference.evaluate_many(t)[:, :2]
    run = SimpleNamespace(scenario=scenario, reference=reference, t=t, x=np.hstack([q, 0 * q]))
    exact = run_end_effector_errors(run)
    assert exact["max"] < 1e-8 and exact["rms"] <= exact["max"]
    delta = 1e-3
    run.x = np.hstack([q + [delta, 0.0], 0 * q])
    chord = 2 * np.linalg.norm(reference.target_positions(t), axis=1) * np.sin(delta / 2)
    moved = run_end_effector_errors(run)
    assert moved["mean"] == pytest.approx(chord.mean(), abs=1e-8)
    assert moved["max"] == pytest.approx(chord.max(), abs=1e-8)
    assert moved["rms"] == pytest.approx(np.sqrt(np.mean(chord**2)), abs=1e-8)
    # A joint-space task has none.
    assert run_end_effector_errors(SimpleNamespace(reference=None)) is None


def test_cli_run_of_a_path_writes_the_end_effector_error_plot_and_replay(tmp_path):
    import json

    from test_replay import _messages

    from drake_arm.cli import main

    (tmp_path / "circle.yaml").write_text(SCENARIO.format(extra=""))
    assert main(["run", "--scenario", str(tmp_path / "circle.yaml"), "--out",
                 str(tmp_path / "out"), "--quiet"]) == 0  # fmt: skip
    (run,) = json.loads((tmp_path / "out" / "metrics.json").read_text())["runs"]
    error = run["end_effector_error"]
    assert 0 < error["mean"] <= error["rms"] <= error["max"] < 2e-3  # m
    table = (tmp_path / "out" / "table.md").read_text()
    assert "EE RMS (mm)" in table and f"{1e3 * error['rms']:.3f}" in table
    assert "The paper's Table 2" not in table  # a workspace task, not the paper's study
    # The replay draws the target circle (beside the arm at x offset 0) and the tip's trace.
    page = (tmp_path / "out" / "replay.html").read_text()
    lines = {m["path"]: m for m in _messages(page) if "drake_arm_paths" in m.get("path", "")}
    assert set(lines) == {"/drake/drake_arm_paths/target_0",
                          "/drake/drake_arm_paths/NMPC_dt_0_1_trace"}  # fmt: skip
    target = lines["/drake/drake_arm_paths/target_0"]["object"]["geometries"][0]
    _, _, data = target["data"]["attributes"]["position"]["array"]  # msgpack ext: float32
    vertices = np.frombuffer(data, np.float32)
    np.testing.assert_allclose(
        np.linalg.norm(vertices.reshape(-1, 3) - [0.3, 0.0, 1.7], axis=1), 0.2, atol=1e-6
    )


def test_cli_live_meshcat_prints_its_url_and_checks_the_rate(tmp_path, capsys):
    from drake_arm.cli import main

    (tmp_path / "circle.yaml").write_text(SCENARIO.format(extra="").replace("1.0\n", "0.3\n"))
    out = str(tmp_path / "out")
    scenario = str(tmp_path / "circle.yaml")
    assert main(["run", "--scenario", scenario, "--out", out, "--quiet", "--meshcat",
                 "--realtime-rate", "4"]) == 0  # fmt: skip
    assert re.search(r"Meshcat live view at http://\S+:\d+", capsys.readouterr().err)
    assert main(["run", "--scenario", scenario, "--out", out, "--realtime-rate", "4"]) == 2
    assert "give --meshcat too" in capsys.readouterr().err
    assert main(["run", "--scenario", scenario, "--out", out, "--meshcat",
                 "--realtime-rate", "0"]) == 2  # fmt: skip
    assert "must be a finite number > 0" in capsys.readouterr().err


# --- Mode (b): the NMPC penalises the end-effector error in its cost, no IK along the path.


def test_end_effector_cost_term_equals_the_plants_kinematics():
    """The transcribed cost with W_p > 0 minus the same cost with W_p = 0 is
    W_p Σ_{k=1..N} ‖p(q_k) − p*_k‖², p from MultibodyPlant's CalcPointsPositions."""
    import dataclasses

    from drake_arm.controllers.ocp import NmpcConfig, OcpProblem
    from drake_arm.controllers.transcription import Transcription

    robot = LoadRobotModel(IIWA)
    model = robot.arm_model()
    n, N, weight, offset = 7, 4, 1e4, (0.0, 0.0, 0.1)
    limits = model.limits
    base = NmpcConfig(
        horizon=N, dt=0.05, Q=(1.0,) * 14, R=(1e-3,) * 7, terminal_cost="stage",
        position_lower=limits.position_lower, position_upper=limits.position_upper,
        velocity_limit=limits.velocity, torque_limit=limits.effort,
        prediction_method="implicit_midpoint",
    )  # fmt: skip
    with_ee = dataclasses.replace(
        base, end_effector_weight=weight, end_effector_frame="iiwa_link_7",
        end_effector_offset=offset,
    )  # fmt: skip
    rng = np.random.default_rng(3)
    X = rng.uniform(-1.0, 1.0, (N + 1, 2 * n))
    U = rng.uniform(-5.0, 5.0, (N, n))
    p_ref = rng.uniform(-0.5, 0.5, (N + 1, 3))
    problem = OcpProblem(x0=X[0], x_ref=0.5 * X, u_ref=0.5 * U, p_ref=p_ref)
    plain, tracked = Transcription(base, model), Transcription(with_ee, model)
    w = plain.pack(X, U)
    f_plain = float(plain.oracle(w, plain.parameters(problem))[0])
    f_tracked = float(tracked.oracle(w, tracked.parameters(problem))[0])
    points = robot.end_effector_positions(X[1:, :n], "iiwa_link_7", offset)
    expected = weight * np.sum((points - p_ref[1:]) ** 2)
    assert f_tracked - f_plain == pytest.approx(expected, rel=1e-12)
    assert plain.num_p + 3 * (N + 1) == tracked.num_p
    with pytest.raises(ValueError, match="give OcpProblem.p_ref"):
        tracked.parameters(OcpProblem(x0=X[0], x_ref=X, u_ref=U))
    with pytest.raises(ValueError, match="backend = 'fast'.*end_effector_weight > 0"):
        dataclasses.replace(with_ee, backend="fast")


COST = SCENARIO.replace("period: 6.0{extra}", "period: 6.0, tracking: cost{extra}").replace(
    "name: circle\n",
    "name: circle_cost\ncontroller: {{Q: [0.01, 0.01, 0.01, 0.01], terminal_cost: stage}}\n",
)


def test_nmpc_end_effector_cost_tracks_the_circle_without_ik():
    from drake_arm.diagram import SimulateClosedLoop
    from drake_arm.metrics import metrics_from_run

    scenario = loads_scenario(COST.format(extra="").replace("duration: 1.0", "duration: 3.0"))
    reference = scenario.joint_reference()
    # No IK along the path: the joint reference is the start pose, the task the circle.
    q0, v0, _ = reference.evaluate(2.0)
    np.testing.assert_array_equal(q0, reference.evaluate(0.0)[0])
    assert not np.any(v0)
    tip = scenario.robot.end_effector_positions(np.array([scenario.x0[:2]]), "link2", (0, 0, 1))
    np.testing.assert_allclose(tip[0], [0.5, 0.0, 1.7], atol=1e-9)  # starts on the circle
    assert scenario.controller_config().end_effector_weight == 1e5
    record = metrics_from_run(SimulateClosedLoop(scenario))
    assert record["completed"] and record["solver_failures"] == 0
    assert record["torque_violations"] == 0 and record["faults"]["left_bounds_time"] is None
    assert record["end_effector_error"]["rms"] < 2e-3  # m, the bound
    for text, message in (
        (COST.format(extra="").replace(
            "{Q: [0.01, 0.01, 0.01, 0.01], terminal_cost: stage}", "!PidSpec {kp: 1}"),
         "tracking = 'cost' is the NMPC's"),
        (COST.format(extra="").replace("terminal_cost: stage", "backend: fast"),
         "backend = 'fast'.*is not allowed with end_effector_weight > 0"),
    ):  # fmt: skip
        with pytest.raises(ScenarioError, match=message):
            loads_scenario(text)


def test_a_urdf_frame_in_the_casadi_kinematics_the_ik_and_the_metrics():
    """A `<frame>` fixed to link2 (the tip, turned 0.3 rad): CasADi's frame_position equals
    MultibodyPlant's CalcPointsPositions on that frame to 1e-12 at random q, and a path of a
    point offset in it is reproduced by the IK references to 1e-6 m."""
    from drake_arm.casadi_dynamics import CasadiDynamics
    from drake_arm.resources import MODELS_DIR
    from drake_arm.robot_model import RobotModel

    text = (MODELS_DIR / "two_link_arm.urdf").read_text().replace(
        "</robot>", '<frame name="tip" link="link2" xyz="0 0 1" rpy="0 0.3 0"/></robot>'
    )
    robot = RobotModel("two_link_arm with a tip frame", text=text)
    plant = robot.plant
    dynamics = CasadiDynamics(plant, robot.model_instance)
    context = plant.CreateDefaultContext()
    frame = plant.GetFrameByName("tip")
    rng = np.random.default_rng(7)
    for _ in range(20):
        q, offset = rng.uniform(-PI, PI, 2), rng.uniform(-0.3, 0.3, 3)
        plant.SetPositions(context, q)
        drake = plant.CalcPointsPositions(context, frame, offset, plant.world_frame()).ravel()
        got = np.asarray(dynamics.frame_position(q, "tip", offset)).ravel()
        np.testing.assert_allclose(got, drake, rtol=0, atol=1e-12)
    limits = robot.limits
    offset = (0.05, 0.0, 0.0)  # 5 cm along the frame's turned x axis
    reference = MakeEndEffectorPathReference(
        robot, CIRCLE, frame="tip", offset=offset, lower=limits.position_lower,
        upper=limits.position_upper, velocity_limit=limits.velocity, sample_step=0.1,
    )  # fmt: skip
    q = reference.evaluate_many(reference.sample_times)[:, :2]
    np.testing.assert_allclose(
        robot.end_effector_positions(q, "tip", offset), CIRCLE.positions(reference.sample_times),
        rtol=0, atol=1e-6,
    )  # fmt: skip


def test_end_effector_figure_draws_the_target_and_a_3d_view_for_a_spatial_arm():
    from drake_arm.plotting import Trace, end_effector_figure

    path, frame, offset, guess = CASES["iiwa_figure8"][1:]
    robot, reference = _reference(IIWA, path, frame, offset, guess=guess)
    t = reference.sample_times[:40]
    x_ref = reference.evaluate_many(t)[:, :14]
    trace = Trace(name="NMPC dt=0.05", controller="nmpc", dt=0.05, t=t, x=x_ref, x_ref=x_ref,
                  u=np.zeros((t.size, 7)), torque_limit=100.0)  # fmt: skip
    target = reference.target_positions(t)
    figure = end_effector_figure([trace], robot, body=frame, offset=offset, target=target)
    assert len(figure.axes) == 4 and figure.axes[3].name == "3d"
    for ax, (h, v) in zip(figure.axes[:3], ((0, 1), (0, 2), (1, 2)), strict=True):
        (line,) = [line for line in ax.lines if line.get_label() == "target path"]
        np.testing.assert_array_equal(line.get_xydata(), target[:, [h, v]])
    # Equal scales in 3-D: the same span on every axis (the flat path is not stretched).
    limits = np.array(figure.axes[3].get_w_lims()).reshape(3, 2)  # (min, max) of x, y, z
    np.testing.assert_allclose(np.diff(limits, axis=1).ravel(), np.ptp(target[:, 1]), rtol=1e-9)
