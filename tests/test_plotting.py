"""Tests of drake_arm.plotting: files written, valid PNGs, plotted data equal to the inputs.

Oracles: hand-written forward kinematics for the end-effector path (the
paper's eqs. (16)-(17) in drake_arm.dynamics, and trigonometry written here
for a spatial 3-DOF arm); the figure objects' own line data (what matplotlib
draws) compared with the arrays that went in; PNG headers read by hand.
Traces are synthetic (sinusoids plus noise): no controller runs here.
"""

import dataclasses
import math
import struct

import numpy as np
import pytest
from matplotlib.colors import to_hex

from drake_arm import dynamics
from drake_arm.params import ArmParams
from drake_arm.plant import urdf_with_params
from drake_arm.plotting import (
    CONTROLLER_COLORS,
    FIGURE_FILES,
    Trace,
    arm_reach,
    end_effector_figure,
    end_effector_path,
    joint_angles_figure,
    plot_torques,
    save_png,
    solve_times_figure,
    torques_figure,
    tracking_errors_figure,
    write_comparison_plots,
)
from drake_arm.resources import PAPER_ARM_URL
from drake_arm.robot_model import LoadRobotModel, RobotModel


def _reference(t):
    amplitude, omega = np.array([0.4, 0.3]), np.array([0.8, 1.3])
    q = amplitude * np.sin(np.outer(t, omega))
    v = amplitude * omega * np.cos(np.outer(t, omega))
    return np.hstack([q, v])


def _trace(rng, controller, dt, duration=3.0, *, name=None, offset=0.0):
    t = np.arange(0.0, duration, dt)
    x_ref = _reference(t)
    x = x_ref + rng.normal(0.0, 0.02, x_ref.shape) + offset
    u = np.clip(rng.normal(0.0, 12.0, (t.size, 2)), -20.0, 20.0)
    solve_time = rng.uniform(0.005, 0.05, t.size) if controller == "nmpc" else None
    return Trace(
        name=name or f"{controller.upper()} dt={dt:g}",
        controller=controller,
        dt=dt,
        t=t,
        x=x,
        x_ref=x_ref,
        u=u,
        torque_limit=20.0,
        solve_time=solve_time,
        control_period=dt,
    )


@pytest.fixture
def paper_traces(rng):
    """The paper's four runs (NMPC and PID at dt 0.01 and 0.1), short and synthetic."""
    return [_trace(rng, c, dt) for c in ("nmpc", "pid") for dt in (0.01, 0.1)]


def _lines_by_label(ax):
    return {line.get_label(): line for line in ax.get_lines()}


def _png_size(path):
    data = path.read_bytes()
    assert data[:8] == b"\x89PNG\r\n\x1a\n", f"{path} is not a PNG"
    assert data[12:16] == b"IHDR"
    width, height = struct.unpack(">II", data[16:24])
    return width, height, len(data)


def test_trace_validation_names_the_field(rng):
    good = _trace(rng, "pid", 0.1)
    with pytest.raises(ValueError, match="controller"):
        Trace("a", "lqr", 0.1, good.t, good.x, good.x_ref, good.u, 20.0)
    with pytest.raises(ValueError, match=r"Trace\.x_ref has shape"):
        Trace("a", "pid", 0.1, good.t, good.x, good.x_ref[:-1], good.u, 20.0)
    with pytest.raises(ValueError, match=r"Trace\.u has shape"):
        Trace("a", "pid", 0.1, good.t, good.x, good.x_ref, good.u[:, :1], 20.0)
    with pytest.raises(ValueError, match="torque_limit"):
        Trace("a", "pid", 0.1, good.t, good.x, good.x_ref, good.u, -1.0)
    with pytest.raises(ValueError, match=r"torque_limit = \(20.0, 20.0, 20.0\)"):
        Trace("a", "pid", 0.1, good.t, good.x, good.x_ref, good.u, (20.0, 20.0, 20.0))
    with pytest.raises(ValueError, match=r"Trace\.x has shape"):
        Trace("a", "pid", 0.1, good.t, good.x[:, :3], good.x_ref, good.u, 20.0)
    with pytest.raises(ValueError, match="joint_names"):
        Trace("a", "pid", 0.1, good.t, good.x, good.x_ref, good.u, 20.0, joint_names=("a",))
    # One limit is every joint's; n limits are per joint.
    assert Trace("a", "pid", 0.1, good.t, good.x, good.x_ref, good.u, 20).torque_limit == (
        20.0,
        20.0,
    )
    per_joint = Trace("a", "pid", 0.1, good.t, good.x, good.x_ref, good.u, (20, 7))
    assert per_joint.torque_limit == (20.0, 7.0) and per_joint.num_joints == 2
    with pytest.raises(ValueError, match="increasing"):
        Trace("a", "pid", 0.1, good.t[::-1], good.x, good.x_ref, good.u, 20.0)
    # control_period None means the sampling period.
    assert Trace("a", "pid", 0.1, good.t, good.x, good.x_ref, good.u, 20.0).control_period == 0.1


def test_end_effector_path_equals_hand_kinematics():
    # Poses whose tip is known by inspection, θ = 0 upright, positive towards +x.
    x = np.array(
        [
            [0.0, 0.0, 0.0, 0.0],  # straight up: (0, L1 + L2)
            [math.pi / 2, 0.0, 0.0, 0.0],  # straight along +x: (L1 + L2, 0)
            [math.pi / 2, -math.pi / 2, 0.0, 0.0],  # elbow at (L1, 0), forearm up
            [math.pi, 0.0, 0.0, 0.0],  # hanging down
            [0.0, math.pi, 0.0, 0.0],  # folded back onto the shoulder
        ]
    )
    params = ArmParams(L1=1.0, L2=0.5)
    robot = RobotModel("short forearm", text=urdf_with_params(params))
    expected = np.array([[0.0, 1.5], [1.5, 0.0], [1.0, 0.5], [0.0, -1.5], [0.0, 0.5]])
    path = end_effector_path(x, robot, body="link2", offset=(0.0, 0.0, 0.5))
    np.testing.assert_allclose(path[:, [0, 2]], expected, atol=1e-12)
    np.testing.assert_allclose(path[:, 1], 0.0, atol=1e-12)  # the x-z plane
    # Joint positions alone (T, n) are accepted too; other widths are not.
    np.testing.assert_allclose(
        end_effector_path(x[:, :2], robot, body="link2", offset=(0, 0, 0.5)), path
    )
    with pytest.raises(ValueError, match=r"expected \(T, 4\) states or \(T, 2\)"):
        end_effector_path(x[:, :3], robot)
    with pytest.raises(ValueError, match="not a body"):
        end_effector_path(x, robot, body="link9")


@pytest.mark.parametrize("params", [ArmParams(), ArmParams(L1=0.7, L2=1.3)])
def test_paper_arm_end_effector_via_the_robot_model_equals_eqs_16_17(rng, params):
    # drake_arm.dynamics.forward_kinematics is the paper's eqs. (16)-(17), written by hand.
    q = rng.uniform(-math.pi, math.pi, (50, 2))
    _, tip = dynamics.forward_kinematics(q.T, params)
    if params == ArmParams():
        robot = LoadRobotModel(PAPER_ARM_URL)
        np.testing.assert_allclose(end_effector_path(q)[:, [0, 2]], np.asarray(tip).T, atol=1e-12)
    else:
        robot = RobotModel("other lengths", text=urdf_with_params(params))
    path = end_effector_path(q, robot, body="link2", offset=(0.0, 0.0, params.L2))
    np.testing.assert_allclose(path[:, [0, 2]], np.asarray(tip).T, atol=1e-12)
    np.testing.assert_allclose(path[:, 1], 0.0, atol=1e-12)
    assert arm_reach(robot) == pytest.approx(params.L1 + params.L2)


def test_end_effector_figure_draws_the_paths_of_each_trace(paper_traces):
    figure = end_effector_figure(paper_traces)
    (ax,) = figure.axes
    lines = _lines_by_label(ax)
    for trace in paper_traces:
        q1, q2 = trace.x[:, 0], trace.x[:, 1]
        tip_x = np.sin(q1) + np.sin(q1 + q2)  # L1 = L2 = 1 m
        tip_z = np.cos(q1) + np.cos(q1 + q2)
        np.testing.assert_allclose(lines[trace.name].get_xdata(), tip_x, atol=1e-12)
        np.testing.assert_allclose(lines[trace.name].get_ydata(), tip_z, atol=1e-12)
    # All four runs track one reference: drawn once, from the densest trace.
    reference = lines["reference"]
    q_ref = paper_traces[0].x_ref
    np.testing.assert_allclose(
        reference.get_ydata(), np.cos(q_ref[:, 0]) + np.cos(q_ref[:, 0] + q_ref[:, 1])
    )
    assert ax.get_aspect() == 1.0
    assert "x [m]" in ax.get_xlabel() and "z [m]" in ax.get_ylabel()
    # The paper's arm, given explicitly, draws the same figure.
    robot = LoadRobotModel(PAPER_ARM_URL)
    again = end_effector_figure(paper_traces, robot, body="link2", offset=(0, 0, 1.0))
    for trace in paper_traces:
        np.testing.assert_array_equal(
            _lines_by_label(again.axes[0])[trace.name].get_xydata(),
            lines[trace.name].get_xydata(),
        )


def test_distinct_references_are_drawn_separately(rng):
    a = _trace(rng, "nmpc", 0.1, name="a")
    b = _trace(rng, "pid", 0.1, name="b")
    b = Trace("b", "pid", 0.1, b.t, b.x, b.x_ref + 0.2, b.u, 20.0)
    labels = set(_lines_by_label(joint_angles_figure([a, b]).axes[0]))
    assert {"reference (a)", "reference (b)"} <= labels


def test_joint_angles_errors_and_torques_plot_the_inputs(paper_traces):
    angles = joint_angles_figure(paper_traces)
    errors = tracking_errors_figure(paper_traces)
    torques = torques_figure(paper_traces)
    for j in range(2):
        angle_lines = _lines_by_label(angles.axes[j])
        error_lines = _lines_by_label(errors.axes[j])
        torque_lines = _lines_by_label(torques.axes[j])
        for trace in paper_traces:
            np.testing.assert_array_equal(angle_lines[trace.name].get_xdata(), trace.t)
            np.testing.assert_array_equal(angle_lines[trace.name].get_ydata(), trace.x[:, j])
            np.testing.assert_array_equal(
                error_lines[trace.name].get_ydata(), trace.x[:, j] - trace.x_ref[:, j]
            )
            np.testing.assert_array_equal(torque_lines[trace.name].get_ydata(), trace.u[:, j])
            # A zero-order hold is drawn as steps.
            assert torque_lines[trace.name].get_drawstyle() == "steps-post"
        # ±torque_limit as horizontal lines.
        levels = {
            float(line.get_ydata()[0])
            for line in torques.axes[j].get_lines()
            if np.ptp(line.get_ydata()) == 0 and len(line.get_ydata()) == 2
        }
        assert levels == {20.0, -20.0}
        assert "[rad]" in angles.axes[j].get_ylabel()
        assert "[N·m]" in torques.axes[j].get_ylabel()
    assert angles.axes[1].get_xlabel() == "time t [s]"
    # The paper's figures keep their layout: two rows, 10 × 6 in.
    for figure in (angles, errors, torques):
        assert len(figure.axes) == 2
        np.testing.assert_allclose(figure.get_size_inches(), (10.0, 6.0))
    assert angles.axes[0].get_title(loc="left") == "Joint 1"


def test_paper_runs_get_one_style_each_with_the_controller_hue(paper_traces):
    lines = _lines_by_label(joint_angles_figure(paper_traces).axes[0])
    styles = {
        (to_hex(lines[tr.name].get_color()), lines[tr.name].get_linestyle()) for tr in paper_traces
    }
    assert len(styles) == 4
    for trace in paper_traces:
        assert to_hex(lines[trace.name].get_color()) in CONTROLLER_COLORS[trace.controller]


def test_solve_times_plot_only_nmpc_with_the_control_periods(paper_traces):
    figure = solve_times_figure(paper_traces)
    (ax,) = figure.axes
    lines = _lines_by_label(ax)
    assert ax.get_yscale() == "log"
    for trace in paper_traces:
        if trace.controller == "pid":
            assert trace.name not in lines
            continue
        k = np.arange(trace.solve_time.size)
        np.testing.assert_allclose(lines[trace.name].get_xdata(), k * trace.dt)
        np.testing.assert_array_equal(lines[trace.name].get_ydata(), trace.solve_time)
    for period in (0.01, 0.1):
        np.testing.assert_array_equal(lines[f"control period {period:g} s"].get_ydata(), period)


def test_solve_times_without_nmpc_still_writes_a_figure(rng, tmp_path):
    figure = solve_times_figure([_trace(rng, "pid", 0.1)])
    assert "no NMPC traces" in figure.axes[0].texts[0].get_text()


def test_write_comparison_plots_writes_valid_pngs(paper_traces, tmp_path):
    paths = write_comparison_plots(tmp_path / "plots", paper_traces)
    assert [p.name for p in paths] == list(FIGURE_FILES.values())
    for path in paths:
        width, height, size = _png_size(path)
        assert 600 <= width <= 2000 and 300 <= height <= 2000, (path.name, width, height)
        assert size > 10_000, f"{path.name} is suspiciously small ({size} bytes)"


def test_plot_functions_return_the_path_and_reject_empty_input(paper_traces, tmp_path):
    path = plot_torques(tmp_path / "deep" / "torques.png", paper_traces)
    assert path == tmp_path / "deep" / "torques.png" and path.is_file()
    with pytest.raises(ValueError, match="empty"):
        plot_torques(tmp_path / "x.png", [])
    with pytest.raises(ValueError, match="unique"):
        plot_torques(tmp_path / "x.png", [paper_traces[0], paper_traces[0]])


# --- Arms of more than two joints.
def _spatial_urdf(height=0.3, l1=0.8, l2=0.6):
    """A 3-DOF arm: a base yaw about z, then a shoulder and an elbow pitching about y."""

    def link(name, z):
        return f"""
  <link name="{name}">
    <inertial><origin xyz="0 0 {z}"/><mass value="1"/>
      <inertia ixx="0.01" ixy="0" ixz="0" iyy="0.01" iyz="0" izz="0.01"/></inertial>
    <visual><origin xyz="0 0 {z / 2}"/><geometry><cylinder length="{z}" radius="0.03"/>
      </geometry></visual>
  </link>"""

    def joint(name, parent, child, z, axis):
        return f"""
  <joint name="{name}" type="revolute">
    <parent link="{parent}"/><child link="{child}"/>
    <origin xyz="0 0 {z}"/><axis xyz="{axis}"/>
    <limit lower="-3" upper="3" effort="30" velocity="5"/>
  </joint>
  <transmission type="SimpleTransmission" name="{name}_t">
    <actuator name="{name}_m"/><joint name="{name}"/><mechanicalReduction>1</mechanicalReduction>
  </transmission>"""

    return f"""<?xml version="1.0"?>
<robot name="yaw_arm">
  <link name="world"/>
  <link name="base"><visual><geometry><box size="0.2 0.2 0.1"/></geometry></visual></link>
  <joint name="base_weld" type="fixed"><parent link="world"/><child link="base"/></joint>
  {link("turntable", height)}{link("upper", l1)}{link("fore", l2)}
  {joint("yaw", "base", "turntable", 0.0, "0 0 1")}
  {joint("shoulder", "turntable", "upper", height, "0 1 0")}
  {joint("elbow", "upper", "fore", l1, "0 1 0")}
</robot>"""


def _spatial_tip(q, height=0.3, l1=0.8, l2=0.6):
    """Hand-written kinematics of _spatial_urdf's forearm tip (l2 along the forearm)."""
    yaw, q1, q2 = q[:, 0], q[:, 1], q[:, 2]
    reach = l1 * np.sin(q1) + l2 * np.sin(q1 + q2)  # in the arm's vertical plane
    z = height + l1 * np.cos(q1) + l2 * np.cos(q1 + q2)
    return np.column_stack([np.cos(yaw) * reach, np.sin(yaw) * reach, z])


@pytest.fixture(scope="module")
def spatial_robot():
    return RobotModel("yaw_arm", text=_spatial_urdf())


def _trace3(rng, controller, dt, *, duration=2.0, limits=(30.0, 20.0, 10.0), names=None):
    t = np.arange(0.0, duration, dt)
    amplitude, omega = np.array([0.8, 0.4, 0.3]), np.array([0.7, 1.1, 1.9])
    q_ref = amplitude * np.sin(np.outer(t, omega))
    x_ref = np.hstack([q_ref, amplitude * omega * np.cos(np.outer(t, omega))])
    x = x_ref + rng.normal(0.0, 0.02, x_ref.shape)
    u = rng.uniform(-1.0, 1.0, (t.size, 3)) * np.array(limits)
    return Trace(
        f"{controller.upper()} dt={dt:g}",
        controller,
        dt,
        t,
        x,
        x_ref,
        u,
        limits,
        solve_time=rng.uniform(0.001, 0.01, t.size) if controller == "nmpc" else None,
        joint_names=names,
    )


@pytest.fixture
def traces3(rng):
    names = ("yaw", "shoulder", "elbow")
    return [_trace3(rng, c, dt, names=names) for c in ("nmpc", "pid") for dt in (0.01, 0.1)]


def test_three_joint_traces_make_figures_with_three_rows(traces3):
    limits = traces3[0].torque_limit
    for make in (joint_angles_figure, tracking_errors_figure, torques_figure):
        figure = make(traces3)
        assert len(figure.axes) == 3, make.__name__
        for j, ax in enumerate(figure.axes):
            # The rows carry the joints' names (from the traces).
            assert ax.get_title(loc="left").startswith(
                f"Joint {j + 1} ({traces3[0].joint_names[j]})"
            )
            lines = _lines_by_label(ax)
            for trace in traces3:
                column = {
                    "joint_angles_figure": trace.x[:, j],
                    "tracking_errors_figure": trace.x[:, j] - trace.x_ref[:, j],
                    "torques_figure": trace.u[:, j],
                }[make.__name__]
                np.testing.assert_array_equal(lines[trace.name].get_ydata(), column)
        assert figure.axes[2].get_xlabel() == "time t [s]"
    # Each torque row draws its own joint's ±limit, and names it in its title.
    torques = torques_figure(traces3)
    for j, ax in enumerate(torques.axes):
        levels = {
            float(line.get_ydata()[0])
            for line in ax.get_lines()
            if np.ptp(line.get_ydata()) == 0 and len(line.get_ydata()) == 2
        }
        assert levels == {limits[j], -limits[j]}
        assert f"±{limits[j]:g} N·m" in ax.get_title(loc="left")
    # The legend has one entry for the limits; the rows' titles say which.
    (legend,) = torques.legends
    texts = [text.get_text() for text in legend.get_texts()]
    assert [t for t in texts if t.startswith("torque limit")] == [
        "torque limit (each row's, in its title)"
    ]


def test_joint_names_argument_overrides_the_traces(traces3):
    figure = joint_angles_figure(traces3, joint_names=("a", "b", "c"))
    assert [ax.get_title(loc="left") for ax in figure.axes] == [
        "Joint 1 (a)",
        "Joint 2 (b)",
        "Joint 3 (c)",
    ]
    with pytest.raises(ValueError, match="joint_names"):
        joint_angles_figure(traces3, joint_names=("a", "b"))


def test_traces_of_different_arms_are_refused(rng, paper_traces, traces3):
    with pytest.raises(ValueError, match="numbers of joints"):
        joint_angles_figure([paper_traces[0], traces3[1]])


def test_spatial_end_effector_figure_has_three_projections(traces3, spatial_robot):
    figure = end_effector_figure(traces3, spatial_robot, offset=(0.0, 0.0, 0.6))
    assert len(figure.axes) == 3
    projections = {"x-y": (0, 1), "x-z": (0, 2), "y-z": (1, 2)}
    for ax in figure.axes:
        (view,) = [name for name in projections if f"({name})" in ax.get_title()]
        h, v = projections[view]
        assert ax.get_aspect() == 1.0
        assert ax.get_xlabel() == f"{'xyz'[h]} [m]" and ax.get_ylabel() == f"{'xyz'[v]} [m]"
        lines = _lines_by_label(ax)
        for trace in traces3:
            tip = _spatial_tip(trace.x)
            np.testing.assert_allclose(lines[trace.name].get_xdata(), tip[:, h], atol=1e-12)
            np.testing.assert_allclose(lines[trace.name].get_ydata(), tip[:, v], atol=1e-12)
        tip_ref = _spatial_tip(traces3[0].x_ref)
        np.testing.assert_allclose(lines["reference"].get_xdata(), tip_ref[:, h], atol=1e-12)
    # The default end effector is the origin of the last joint's body (the elbow here).
    elbow = end_effector_path(traces3[0].x, spatial_robot)
    np.testing.assert_allclose(elbow, _spatial_tip(traces3[0].x, l2=0.0), atol=1e-12)


def test_a_planar_arm_of_three_joints_is_drawn_in_the_x_z_plane(rng, spatial_robot):
    # The yaw held at 0: every point at y = 0, so one x-z axes as for the paper's arm.
    trace = _trace3(rng, "pid", 0.1)
    flat = np.array(trace.x)
    flat[:, [0, 3]] = 0.0
    planar = Trace("flat", "pid", 0.1, trace.t, flat, flat, trace.u, trace.torque_limit)
    (ax,) = end_effector_figure([planar], spatial_robot, offset=(0, 0, 0.6)).axes
    tip = _spatial_tip(flat)
    np.testing.assert_allclose(_lines_by_label(ax)["flat"].get_xdata(), tip[:, 0], atol=1e-12)
    np.testing.assert_allclose(_lines_by_label(ax)["flat"].get_ydata(), tip[:, 2], atol=1e-12)
    assert "z [m]" in ax.get_ylabel()


def test_write_comparison_plots_of_a_three_joint_arm(traces3, spatial_robot, tmp_path):
    paths = write_comparison_plots(tmp_path, traces3, spatial_robot, offset=(0, 0, 0.6))
    assert [p.name for p in paths] == list(FIGURE_FILES.values())
    for path in paths:
        width, height, size = _png_size(path)
        assert 600 <= width <= 2000 and 300 <= height <= 2000, (path.name, width, height)
        assert size > 10_000, f"{path.name} is suspiciously small ({size} bytes)"
    # The default robot is the paper's 2-joint arm: a 3-joint trace needs its own.
    with pytest.raises(ValueError, match=r"expected \(T, 4\) states"):
        end_effector_figure(traces3)


# --- The PNG files and the figures' layout.
def test_save_png_writes_the_pixels_of_matplotlibs_savefig(paper_traces, tmp_path):
    # The oracle: matplotlib's own savefig at its default level, decoded by Pillow.
    from PIL import Image

    for make in (
        lambda: end_effector_figure(paper_traces),
        lambda: solve_times_figure(paper_traces),
    ):
        for dpi in (120, 90):
            figure = make()
            path = save_png(figure, tmp_path / "ours.png", dpi=dpi)
            figure.savefig(tmp_path / "matplotlib.png", format="png", dpi=dpi)
            with Image.open(path) as ours, Image.open(tmp_path / "matplotlib.png") as theirs:
                assert ours.mode == theirs.mode == "RGBA" and ours.size == theirs.size
                assert ours.info["dpi"] == theirs.info["dpi"]
                np.testing.assert_array_equal(np.asarray(ours), np.asarray(theirs))
            # The same figure, the same bytes.
            again = save_png(figure, tmp_path / "again.png", dpi=dpi)
            assert again.read_bytes() == path.read_bytes()


def _overlap(a, b) -> bool:
    return a.x0 < b.x1 - 1 and b.x0 < a.x1 - 1 and a.y0 < b.y1 - 1 and b.y0 < a.y1 - 1


def _check_texts_fit(figure):
    """Every axes with its ticks, labels and title inside the figure, apart from the other
    axes, the figure's title and the legend (to a pixel); the legend inside too."""
    canvas = figure.canvas
    canvas.draw()
    renderer = canvas.get_renderer()
    page = figure.bbox
    boxes = [ax.get_tightbbox(renderer) for ax in figure.axes]
    others = [legend.get_window_extent(renderer) for legend in figure.legends]
    if figure._suptitle is not None:
        others.append(figure._suptitle.get_window_extent(renderer))
    for box in boxes + others:
        assert page.x0 - 1 <= box.x0 and box.x1 <= page.x1 + 1, (box, page)
        assert page.y0 - 1 <= box.y0 and box.y1 <= page.y1 + 1, (box, page)
    for i, box in enumerate(boxes):
        for other in boxes[i + 1 :] + others:
            assert not _overlap(box, other), (figure.axes[i].get_title(), box, other)


def test_end_effector_figures_keep_their_texts_inside_and_apart(
    rng, paper_traces, traces3, spatial_robot
):
    _check_texts_fit(end_effector_figure(paper_traces))
    # A tall figure (the paths' extent), negative tick labels, two legend rows.
    fallen = dataclasses.replace(paper_traces[3], name="PID fell", x=paper_traces[3].x * 4.0)
    many = (
        paper_traces
        + [fallen]
        + [dataclasses.replace(trace, name=f"{trace.name} again") for trace in paper_traces]
    )
    _check_texts_fit(end_effector_figure(many))
    # A spatial arm: three projections, and with a target a fourth, 3-D view.
    _check_texts_fit(end_effector_figure(traces3, spatial_robot, offset=(0, 0, 0.6)))
    target = end_effector_path(traces3[0].x_ref, spatial_robot, offset=(0, 0, 0.6))
    _check_texts_fit(
        end_effector_figure(traces3, spatial_robot, offset=(0, 0, 0.6), target=target[::7])
    )


def _label_value(text: str) -> float:
    """The number a log axis label such as 10⁻³ or 2×10⁻² stands for (read back here)."""
    digits = str.maketrans("⁻⁰¹²³⁴⁵⁶⁷⁸⁹", "-0123456789")
    coefficient, _, power = text.rpartition("×")
    assert power.startswith("10"), text
    return float(coefficient or 1.0) * 10.0 ** int(power[2:].translate(digits))


def test_solve_time_axis_labels_are_plain_text_at_matplotlibs_ticks(paper_traces, rng):
    from matplotlib.ticker import LogFormatterSciNotation

    # The paper's runs span decades (decade labels only); one run at 0.012-0.04 s under
    # a 0.05 s period spans less than a decade (matplotlib labels the 2, 3, 5 × 10⁻² too).
    narrow = dataclasses.replace(
        paper_traces[0], dt=0.05, control_period=0.05,
        solve_time=rng.uniform(0.012, 0.04, paper_traces[0].solve_time.size),
    )  # fmt: skip
    for traces in (paper_traces, [narrow]):
        figure = solve_times_figure(traces)
        figure.canvas.draw()
        axis = figure.axes[0].yaxis
        low, high = sorted(axis.get_view_interval())
        labelled = 0  # labels drawn (in the view)
        for ticks, formatter in (
            (axis.get_major_ticks(len(axis.get_majorticklocs())), LogFormatterSciNotation()),
            (
                axis.get_minor_ticks(len(axis.get_minorticklocs())),
                LogFormatterSciNotation(labelOnlyBase=False),
            ),
        ):
            locs = [tick.get_loc() for tick in ticks]
            formatter.axis = axis
            formatter.set_locs(locs)
            for tick, loc in zip(ticks, locs, strict=True):
                text = tick.label1.get_text()
                assert "$" not in text  # no mathtext
                # Labelled where matplotlib's own formatter labels, with the same number.
                assert bool(text) == bool(formatter(loc)), (loc, text, formatter(loc))
                if text:
                    assert _label_value(text) == pytest.approx(loc, rel=1e-9)
                    labelled += low <= loc <= high
        assert labelled >= 2


def test_time_figures_keep_their_texts_inside_and_apart(paper_traces, traces3):
    for traces in (paper_traces, traces3):
        for make in (joint_angles_figure, tracking_errors_figure, torques_figure):
            _check_texts_fit(make(traces))
        _check_texts_fit(solve_times_figure(traces))


def _pixels(figure) -> np.ndarray:
    figure.canvas.draw()
    return np.asarray(figure.canvas.buffer_rgba()).copy()


def test_given_title_positions_are_matplotlibs_automatic_ones(
    paper_traces, traces3, spatial_robot, monkeypatch
):
    # The oracle: the same figure made with matplotlib's automatic title placement
    # (y=None), which moves a title up past any decoration above its axes; the figures
    # have none there, so the same pixels.
    from drake_arm import plotting

    makers = (
        lambda: end_effector_figure(paper_traces),
        lambda: end_effector_figure(traces3, spatial_robot, offset=(0.0, 0.0, 0.6)),
        lambda: joint_angles_figure(paper_traces),
        lambda: tracking_errors_figure(traces3),
        lambda: torques_figure(paper_traces),
        lambda: solve_times_figure(paper_traces),
    )
    for make in makers:
        given = make()
        with monkeypatch.context() as patch:
            patch.setattr(plotting, "_TITLE_Y", None)
            automatic = make()
        flat = [i for i, ax in enumerate(given.axes) if ax.name == "rectilinear"]
        assert flat and not any(given.axes[i]._autotitlepos for i in flat)
        assert all(automatic.axes[i]._autotitlepos for i in flat)
        np.testing.assert_array_equal(_pixels(given), _pixels(automatic))
