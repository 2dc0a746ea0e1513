"""The hand-wired scripts of diagrams/ (arm_nmpc.py, arm_pid.py, iiwa_nmpc_vs_pid.py), run for
real into a temporary folder, their outputs checked against independent references: the URDF
read with ElementTree (effort and position limits, link names), a fresh MultibodyPlant driven
by the logged torques, the PID law evaluated on the logs, and the package's own closed loop
(SimulateClosedLoop) on the scenario files."""

import base64
import dataclasses
import importlib.util
import json
import re
import xml.etree.ElementTree as ET
from pathlib import Path

import numpy as np
import pytest
from pydrake.multibody.parsing import Parser
from pydrake.multibody.plant import MultibodyPlant
from pydrake.systems.analysis import Simulator

from drake_arm.diagram import SimulateClosedLoop
from drake_arm.metrics import metrics_from_run
from drake_arm.resources import MODELS_DIR
from drake_arm.scenario import load_scenario

ROOT = Path(__file__).resolve().parent.parent
THREE_LINK = MODELS_DIR / "three_link_arm.urdf"
IIWA = MODELS_DIR / "iiwa14.urdf"


def load_script(name: str):
    spec = importlib.util.spec_from_file_location(name, ROOT / "diagrams" / f"{name}.py")
    module = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(module)
    return module


def urdf_joints(path: Path) -> dict[str, dict[str, float]]:
    """The movable joints of a URDF in file order: {name: {lower, upper, effort}}."""
    joints = {}
    for joint in ET.parse(path).getroot().findall("joint"):  # not <transmission>s
        if joint.get("type") == "fixed":
            continue
        limit = joint.find("limit")
        joints[joint.get("name")] = {
            key: float(limit.get(key, "nan")) for key in ("lower", "upper", "effort")
        }
    return joints


def urdf_links(path: Path) -> list[str]:
    """The links of a URDF that have visual geometry (what Meshcat draws)."""
    links = ET.parse(path).getroot().findall("link")
    return [link.get("name") for link in links if link.find("visual") is not None]


def meshcat_blobs(page: str) -> list[bytes]:
    """The Meshcat commands a StaticHtml page embeds (base64 msgpack data URIs), raw."""
    blobs = re.findall(r'fetch\("data:application/octet-binary;base64,([A-Za-z0-9+/=]*)"\)', page)
    return [base64.b64decode(blob) for blob in blobs]


def assert_meshcat_page(path: Path, links) -> None:
    page = path.read_text(encoding="utf-8")
    assert "MeshCat" in page  # the viewer's code is inline: the page plays offline
    blobs = meshcat_blobs(page)
    assert any(b"set_animation" in blob for blob in blobs)  # the recording is in the page
    drawn = b"".join(blobs)
    assert links
    for link in links:
        assert f"/{link}".encode() in drawn, link


def assert_png(path: Path) -> None:
    assert path.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n" and path.stat().st_size > 10_000


def printed_rows(text: str, joints) -> dict[str, tuple[float, float, float]]:
    """{joint: (max |e|, max |τ|, limit)} from the scripts' summary lines."""
    rows = {}
    for line in text.splitlines():
        match = re.match(r"\s*(\S+): max \|e\| = (\S+) rad, max \|τ\| = \s*(\S+) / (\S+) N·m", line)
        if match:
            rows[match[1]] = tuple(float(v) for v in match.groups()[1:])
    assert list(rows) == list(joints)
    return rows


def one_step_states(urdf: Path, t, x, held) -> np.ndarray:
    """x(t_k+1) predicted from the logged x(t_k) by a MultibodyPlant parsed afresh from
    ``urdf`` (no drake_arm code) under the torque ``held[k]`` held over [t_k, t_k+1)
    (accurate RK3); one step at a time, so that the unstable arm cannot amplify the
    integrators' differences."""
    plant = MultibodyPlant(0.0)
    Parser(plant).AddModels(str(urdf))
    plant.Finalize()
    simulator = Simulator(plant)
    simulator.get_mutable_integrator().set_target_accuracy(1e-10)
    context = simulator.get_mutable_context()
    states = []
    for k in range(len(t) - 1):
        context.SetTime(t[k])
        plant.SetPositionsAndVelocities(context, x[k])
        plant.get_actuation_input_port().FixValue(context, held[k])
        simulator.Initialize()
        simulator.AdvanceTo(t[k + 1])
        states.append(plant.GetPositionsAndVelocities(context).copy())
    return np.array(states)


def check_arm_run(out: Path, printed: str, urdf: Path, *, dt: float, duration: float):
    """What both arm scripts must produce; returns the logs."""
    joints = urdf_joints(urdf)
    n = len(joints)
    for name in ("replay.html", "tracking_errors.png", "logs.npz", "summary.json"):
        assert (out / name).is_file(), name
    assert_png(out / "tracking_errors.png")
    assert_meshcat_page(out / "replay.html", urdf_links(urdf))
    logs = np.load(out / "logs.npz")
    t, x, x_ref, u = logs["t"], logs["x"], logs["x_ref"], logs["u"]
    np.testing.assert_allclose(t, dt * np.arange(round(duration / dt) + 1), atol=1e-9)
    assert x.shape == x_ref.shape == (t.size, 2 * n) and u.shape == (t.size, n)
    assert np.all(np.isfinite(x)) and np.all(np.isfinite(u))

    # The reference is the documented cosines about the bent pose, from the URDF's limits.
    lower = np.array([joint["lower"] for joint in joints.values()])
    upper = np.array([joint["upper"] for joint in joints.values()])
    pose, amplitude = (
        (lower + upper) / 2 + (upper - lower) / 8,
        np.minimum(0.3, (upper - lower) / 16),
    )
    omega = 0.5 + 0.1 * np.arange(n)
    q_ref = pose + amplitude * np.cos(omega * t[:, None])
    v_ref = -amplitude * omega * np.sin(omega * t[:, None])
    np.testing.assert_allclose(x_ref, np.hstack([q_ref, v_ref]), atol=1e-12)
    np.testing.assert_allclose(x[0], np.concatenate([pose + amplitude, np.zeros(n)]))  # at rest

    # The written and printed figures are those of the logs; the torques within the URDF's.
    summary = json.loads((out / "summary.json").read_text())
    effort = np.array([joint["effort"] for joint in joints.values()])
    assert summary["joints"] == list(joints)
    np.testing.assert_allclose(summary["max_error"], np.abs(x - x_ref)[:, :n].max(0), rtol=1e-12)
    np.testing.assert_allclose(summary["max_torque"], np.abs(u).max(0), rtol=1e-12)
    np.testing.assert_array_equal(summary["torque_limit"], effort)
    assert np.all(np.abs(u) <= effort + 1e-9)
    rows = printed_rows(printed, joints)
    for j, joint in enumerate(joints):
        e, tau, limit = rows[joint]
        assert e == pytest.approx(summary["max_error"][j], rel=6e-3)
        assert tau == pytest.approx(summary["max_torque"][j], abs=6e-3)
        assert limit == effort[j]

    # The logged torques are what drove the logged states: a plant of our own, driven by the
    # torque logged at t_k+1 over [t_k, t_k+1), follows the logged states (the loggers publish
    # before the controller's update, so the sample at t_k+1 holds the torque of t_k).
    np.testing.assert_array_equal(u[0], np.zeros(n))  # the hold before the first update
    gap = np.abs(one_step_states(urdf, t, x, u[1:]) - x[1:]).max()
    assert gap < 2e-6, gap  # the scripts integrate to a relative accuracy of 1e-6
    shifted = np.abs(one_step_states(urdf, t, x, u[:-1]) - x[1:]).max()  # one sample off
    assert shifted > 100 * gap, (shifted, gap)
    return t, x, x_ref, u


def test_arm_nmpc_tracks_within_the_urdf_limits(tmp_path, capsys):
    script = load_script("arm_nmpc")
    out = tmp_path / "nmpc"
    status = script.main(["--backend", "casadi", "--duration", "1.0", "--out", str(out)])
    assert status == 0
    t, x, x_ref, u = check_arm_run(out, capsys.readouterr().out, THREE_LINK, dt=0.05, duration=1.0)
    # The NMPC tracks: far inside the PID's 1e-2 rad (a broken controller drifts by the
    # reference's 0.3 rad swing in a second) and uses real torque.
    assert np.abs(x - x_ref)[:, :3].max() < 1e-3
    assert np.abs(u[:, 1]).max() > 1.0  # the shoulder holds the bent arm against gravity


def test_arm_pid_applies_the_saturated_pid_law(tmp_path, capsys):
    script = load_script("arm_pid")
    out = tmp_path / "pid"
    assert script.main(["--duration", "1.0", "--out", str(out)]) == 0
    dt = 0.005
    t, x, x_ref, u = check_arm_run(out, capsys.readouterr().out, THREE_LINK, dt=dt, duration=1.0)
    # τ_k = clip(Kp·e + Ki·I + Kd·ė) with conditional integration, evaluated here on the logs.
    kp, ki, kd = (np.array(g) for g in (script.KP, script.KI, script.KD))
    limit = np.array([joint["effort"] for joint in urdf_joints(THREE_LINK).values()])
    integral, expected = np.zeros(3), []
    for x_k, x_ref_k in zip(x[:-1], x_ref[:-1], strict=True):
        e, e_dot = x_ref_k[:3] - x_k[:3], x_ref_k[3:] - x_k[3:]
        raw = kp * e + ki * integral + kd * e_dot
        expected.append(np.clip(raw, -limit, limit))
        integral = integral + np.where((np.abs(raw) > limit) & (e * raw > 0), 0.0, e * dt)
    np.testing.assert_allclose(u[1:], np.array(expected), atol=1e-9)
    assert 1e-3 < np.abs(x - x_ref)[:, :3].max() < 0.1  # a PID's lag, not a fall


def test_iiwa_nmpc_vs_pid_matches_the_scenario_files(tmp_path, capsys):
    script = load_script("iiwa_nmpc_vs_pid")
    # The script's settings are those of the scenario files.
    nmpc_file = load_scenario(ROOT / "scenarios" / "iiwa14.yaml")
    pid_file = load_scenario(ROOT / "scenarios" / "iiwa14_pid.yaml")
    assert script.NMPC == nmpc_file.controller and script.PID == pid_file.controller
    assert dataclasses.asdict(nmpc_file.reference) == script.REFERENCE
    assert dataclasses.asdict(pid_file.reference) == script.REFERENCE

    out, duration = tmp_path / "iiwa", 1.0
    # The scenario's fast SQP backend without its C compilation (a minute at 7 DOF).
    status = script.main(["--duration", str(duration), "--out", str(out)])
    assert status == 0
    printed = capsys.readouterr().out
    for name in (
        "metrics.json",
        "table.md",
        "replay.html",
        "tracking_errors.png",
        "torques.png",
        "joint_angles.png",
        "end_effector.png",
        "solve_times.png",
    ):
        assert (out / name).is_file(), name
    assert list(out.glob("diagram.*"))
    for name in ("tracking_errors.png", "torques.png"):
        assert_png(out / name)
    assert_meshcat_page(out / "replay.html", urdf_links(IIWA))
    page = (out / "replay.html").read_text(encoding="utf-8")
    assert "NMPC" in page and "PID" in page  # the legend of the side-by-side replay

    runs = json.loads((out / "metrics.json").read_text())["runs"]
    nmpc, pid = runs
    assert (nmpc["controller"], nmpc["backend"], nmpc["dt"]) == ("nmpc", "fast", 0.05)
    assert (pid["controller"], pid["dt"]) == ("pid", 0.002)
    assert nmpc["samples"] == 20 and pid["samples"] == 500
    joints = urdf_joints(IIWA)
    effort = [joint["effort"] for joint in joints.values()]
    for run in runs:
        assert run["completed"] and run["torque_violations"] == 0
        assert run["torque_limit"] == effort
        assert all(
            tau <= limit + 1e-9 for tau, limit in zip(run["torque_abs_max"], effort, strict=True)
        )
    assert nmpc["solver_failures"] == 0
    assert max(nmpc["error"]["max"]) < 5e-3 < max(pid["error"]["max"])

    # The hand-wired loops equal the package's closed loop of the scenario files: the PID
    # exactly, the NMPC (IPOPT there, SQP here: the same optimum) to the solvers' tolerance.
    pid_reference = metrics_from_run(
        SimulateClosedLoop(dataclasses.replace(pid_file, duration=duration))
    )
    np.testing.assert_allclose(pid["error"]["max"], pid_reference["error"]["max"], rtol=1e-9)
    np.testing.assert_allclose(pid["torque_abs_max"], pid_reference["torque_abs_max"], rtol=1e-9)
    ipopt = dataclasses.replace(nmpc_file.controller, backend="casadi")
    nmpc_reference = metrics_from_run(
        SimulateClosedLoop(dataclasses.replace(nmpc_file, controller=ipopt, duration=duration))
    )
    np.testing.assert_allclose(nmpc["error"]["max"], nmpc_reference["error"]["max"], atol=1e-6)
    np.testing.assert_allclose(
        nmpc["torque_abs_max"], nmpc_reference["torque_abs_max"], rtol=1e-4, atol=1e-3
    )

    # The printed table holds the numbers of metrics.json.
    for j, joint in enumerate(joints):
        (line,) = [line for line in printed.splitlines() if line.strip().startswith(joint + " ")]
        cells = [cell.strip() for cell in line.split("|")]
        assert float(cells[1]) == pytest.approx(nmpc["error"]["max"][j], rel=6e-3)
        assert float(cells[2]) == pytest.approx(pid["error"]["max"][j], rel=6e-3)
        assert float(cells[3]) == pytest.approx(nmpc["torque_abs_max"][j], abs=6e-3)
        tau, limit = (float(v) for v in cells[4].split("/"))
        assert tau == pytest.approx(pid["torque_abs_max"][j], abs=6e-3) and limit == effort[j]
    match = re.search(r"solve time: mean (\S+) ms, p99 (\S+) ms", printed)
    assert float(match[1]) == pytest.approx(1e3 * nmpc["solve_time"]["mean"], abs=6e-3)
    assert float(match[2]) == pytest.approx(1e3 * nmpc["solve_time"]["p99"], abs=6e-3)


@pytest.mark.parametrize("name", ["arm_nmpc", "arm_pid"])
def test_a_bad_model_is_one_line_and_status_2(name, tmp_path, capsys):
    script = load_script(name)
    missing = tmp_path / "no_such_arm.urdf"
    floating = tmp_path / "floating.urdf"
    floating.write_text('<robot name="x"><link name="a"/></robot>')
    broken = tmp_path / "broken.urdf"
    broken.write_text("<robot")
    for model, words in ((missing, "not found"), (floating, "floating"), (broken, "parse")):
        assert script.main(["--model", str(model), "--out", str(tmp_path / "out")]) == 2
        captured = capsys.readouterr()
        (line,) = captured.err.strip().splitlines()
        assert line.startswith(f"{name}: error: ") and str(model.name) in line and words in line
        assert "None" not in line and "Traceback" not in line
    assert not (tmp_path / "out").exists()


@pytest.mark.parametrize("name", ["arm_nmpc", "arm_pid", "iiwa_nmpc_vs_pid"])
def test_help_shows_the_docstring(name, capsys):
    script = load_script(name)
    with pytest.raises(SystemExit) as exit:
        script.main(["--help"])
    assert exit.value.code == 0
    text = " ".join(capsys.readouterr().out.split())
    assert " ".join(script.__doc__.split()[:8]) in text
    for option in ("--duration", "--out"):
        assert option in text


def test_pid_gains_must_fit_the_model(tmp_path, capsys):
    script = load_script("arm_pid")
    iiwa = "package://drake_arm/iiwa14.urdf"
    assert script.main(["--model", iiwa, "--out", str(tmp_path / "out")]) == 2  # 3 gains, 7 joints
    assert "give 1 number or 7" in capsys.readouterr().err
