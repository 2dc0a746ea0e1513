"""Tests of drake_arm.plotting: files written, valid PNGs, plotted data equal to the inputs.

Oracles: hand-written forward kinematics for the end-effector path; the
figure objects' own line data (what matplotlib draws) compared with the
arrays that went in; PNG headers read by hand.
"""

import math
import struct

import numpy as np
import pytest
from matplotlib.colors import to_hex

from drake_arm.params import ArmParams
from drake_arm.plotting import (
    CONTROLLER_COLORS,
    FIGURE_FILES,
    Trace,
    end_effector_figure,
    end_effector_path,
    joint_angles_figure,
    plot_torques,
    solve_times_figure,
    torques_figure,
    tracking_errors_figure,
    write_comparison_plots,
)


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
    expected = np.array([[0.0, 1.5], [1.5, 0.0], [1.0, 0.5], [0.0, -1.5], [0.0, 0.5]])
    np.testing.assert_allclose(end_effector_path(x, params), expected, atol=1e-12)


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
