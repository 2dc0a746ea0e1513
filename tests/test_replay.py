"""Tests of drake_arm.replay: the Meshcat HTML replay and the diagram picture.

Oracles: the HTML's own scene commands (msgpack, decoded here by a minimal
independent reader) compared with hand-written kinematics of the logged
angles (for the paper's arm, for the paper's arm with other link lengths and
for 3-joint arms given as URDF strings); a real browser (headless Chromium
with SwiftShader WebGL) showing the arms' colours and moving them between two screenshots.
"""

import base64
import html
import re
import shutil
import struct
import subprocess

import numpy as np
import pytest
from matplotlib.colors import rgb_to_hsv
from pydrake.systems.framework import DiagramBuilder
from pydrake.systems.primitives import ConstantVectorSource, LogVectorOutput

from drake_arm import replay
from drake_arm.params import ArmParams
from drake_arm.plant import URDF_PATH, TwoLinkArm, urdf_with_params
from drake_arm.plotting import Trace, trace_colors
from drake_arm.replay import (
    REPLAY_PREFIX,
    WriteDiagramPicture,
    WriteReplayHtml,
    WriteTraceReplayHtml,
    replay_frames,
    resample_states,
)
from drake_arm.robot_model import RobotModel

FPS = 30.0
NMPC_COLOR = (0.1, 0.35, 0.95, 1.0)  # blue, hue ≈ 224°
PID_COLOR = (0.95, 0.25, 0.1, 1.0)  # red-orange, hue ≈ 11°
SPACING = 2.5  # m, the default 1.25·(L1 + L2)


# --- A minimal msgpack reader (the subset Meshcat writes), to read the HTML's commands.
def _unpack(data: bytes):
    value, _ = _decode(data, 0)
    return value


def _decode(b, i):  # noqa: C901 (one branch per msgpack type)
    c = b[i]
    i += 1
    if c <= 0x7F:
        return c, i
    if c >= 0xE0:
        return c - 0x100, i
    if 0x80 <= c <= 0x8F:
        return _map(b, i, c & 0x0F)
    if 0x90 <= c <= 0x9F:
        return _array(b, i, c & 0x0F)
    if 0xA0 <= c <= 0xBF:
        n = c & 0x1F
        return b[i : i + n].decode(), i + n
    if c in (0xC0, 0xC2, 0xC3):
        return {0xC0: None, 0xC2: False, 0xC3: True}[c], i
    if c == 0xCA:
        return struct.unpack(">f", b[i : i + 4])[0], i + 4
    if c == 0xCB:
        return struct.unpack(">d", b[i : i + 8])[0], i + 8
    widths = {0xCC: 1, 0xCD: 2, 0xCE: 4, 0xCF: 8, 0xD0: 1, 0xD1: 2, 0xD2: 4, 0xD3: 8}
    if c in widths:
        n = widths[c]
        return int.from_bytes(b[i : i + n], "big", signed=c >= 0xD0), i + n
    lengths = {0xC4: 1, 0xC5: 2, 0xC6: 4, 0xD9: 1, 0xDA: 2, 0xDB: 4}
    if c in lengths:
        k = lengths[c]
        n = int.from_bytes(b[i : i + k], "big")
        raw = bytes(b[i + k : i + k + n])
        return (raw if c <= 0xC6 else raw.decode()), i + k + n
    if c in (0xDC, 0xDD, 0xDE, 0xDF):
        k = 2 if c in (0xDC, 0xDE) else 4
        n = int.from_bytes(b[i : i + k], "big")
        return (_array if c <= 0xDD else _map)(b, i + k, n)
    fixext = {0xD4: 1, 0xD5: 2, 0xD6: 4, 0xD7: 8, 0xD8: 16}
    if c in fixext:
        n = fixext[c]
        return ("ext", b[i], bytes(b[i + 1 : i + 1 + n])), i + 1 + n
    if c in (0xC7, 0xC8, 0xC9):
        k = {0xC7: 1, 0xC8: 2, 0xC9: 4}[c]
        n = int.from_bytes(b[i : i + k], "big")
        return ("ext", b[i + k], bytes(b[i + k + 1 : i + k + 1 + n])), i + k + 1 + n
    raise ValueError(f"msgpack type byte 0x{c:02x} is not supported by this reader")


def _array(b, i, n):
    out = []
    for _ in range(n):
        value, i = _decode(b, i)
        out.append(value)
    return out, i


def _map(b, i, n):
    out = {}
    for _ in range(n):
        key, i = _decode(b, i)
        out[key], i = _decode(b, i)
    return out, i


def _messages(page: str) -> list[dict]:
    """The Meshcat commands embedded in a StaticHtml page (base64 msgpack data URIs)."""
    blobs = re.findall(r'fetch\("data:application/octet-binary;base64,([A-Za-z0-9+/=]*)"\)', page)
    return [_unpack(base64.b64decode(blob)) for blob in blobs]


# --- The replay under test: two arms swinging through large angles, and the reference.
def _angles(t, phase):
    return np.column_stack(
        [1.0 * np.sin(2 * np.pi * t / 4 + phase), 0.6 * np.sin(2 * np.pi * t / 2 + phase)]
    )


def _states(q):
    return np.hstack([q, np.zeros_like(q)])


@pytest.fixture(scope="module")
def run():
    t = np.arange(0.0, 4.0, 0.01)  # 100 Hz log, downsampled to 30 fps
    return {
        "t": t,
        "arms": {"NMPC dt=0.01": _states(_angles(t, 0.0)), "PID dt=0.01": _states(_angles(t, 0.4))},
        "colors": {"NMPC dt=0.01": NMPC_COLOR, "PID dt=0.01": PID_COLOR},
        "reference": _states(_angles(t, 0.0) * 0.9),
    }


@pytest.fixture(scope="module")
def replay_html(run, tmp_path_factory):
    return WriteReplayHtml(tmp_path_factory.mktemp("replay") / "out" / "replay.html", **run)


@pytest.fixture(scope="module")
def page(replay_html):
    return replay_html.read_text(encoding="utf-8")


@pytest.fixture(scope="module")
def animation(page):
    (message,) = [m for m in _messages(page) if m["type"] == "set_animation"]
    return message


def _tracks(animation, path):
    (entry,) = [a for a in animation["animations"] if a["path"] == path]
    return {track["name"]: track["keys"] for track in entry["clip"]["tracks"]}


def test_replay_html_is_self_contained(page):
    # No external script, style, image or frame: everything is inline.
    assert not re.search(r"<script\b[^>]*\bsrc\s*=", page, re.IGNORECASE)
    assert not re.search(r"<link\b[^>]*\bhref\s*=", page, re.IGNORECASE)
    # The markup outside the inline scripts loads nothing from a URL either
    # (Meshcat's code itself mentions https URLs, e.g. a WebXR help link).
    markup = re.sub(r"(<script\b[^>]*>).*?(</script>)", r"\1\2", page, flags=re.DOTALL)
    assert not re.search(r"""\b(?:src|href)\s*=\s*["']?(?:https?:)?//""", markup, re.IGNORECASE)
    assert not re.search(r"@import|url\(\s*[\"']?(?:https?:)?//", markup, re.IGNORECASE)
    assert "MeshCat" in page  # Meshcat's viewer code is in the page itself
    # Every scene command is a data: URI, none is fetched from a server.
    assert not re.search(r"fetch\(\s*[\"'](?!data:)", page)
    # The legend names each arm.
    assert "NMPC dt=0.01" in page and "PID dt=0.01" in page and "reference" in page


def test_replay_holds_the_recorded_motion_of_each_arm(run, animation):
    t = run["t"]
    kept, frames = replay_frames(t, FPS)
    np.testing.assert_array_equal(frames, np.round(t[kept] * FPS))  # at most half a frame off
    assert np.all(np.diff(frames) == 1)  # 100 Hz log: one sample per 30 fps frame
    assert animation["options"]["play"] is True  # autoplay on load
    assert animation["options"]["repetitions"] > 1  # loops
    L1 = ArmParams().L1
    slots = [("NMPC_dt_0_01", run["arms"]["NMPC dt=0.01"], 0.0)]
    slots += [("PID_dt_0_01", run["arms"]["PID dt=0.01"], SPACING)]
    slots += [("reference_0", run["reference"], 0.0), ("reference_1", run["reference"], SPACING)]
    for model, x, offset in slots:
        base = f"/drake/{REPLAY_PREFIX}/{model}/two_link_arm"
        link1 = _tracks(animation, f"{base}/link1")
        link2 = _tracks(animation, f"{base}/link2")
        assert [key["time"] for key in link1[".quaternion"]] == frames.tolist()
        q1 = x[kept, 0]
        # link1 turns by θ1 about +y: quaternion [x, y, z, w] = [0, sin(θ1/2), 0, cos(θ1/2)].
        quaternions = np.array([key["value"] for key in link1[".quaternion"]])
        angle = 2 * np.arctan2(quaternions[:, 1], quaternions[:, 3])
        np.testing.assert_allclose(np.angle(np.exp(1j * (angle - q1))), 0.0, atol=1e-9)
        np.testing.assert_allclose(quaternions[:, [0, 2]], 0.0, atol=1e-12)
        # link2's frame is at the elbow: shoulder + L1·[sin θ1, ·, cos θ1].
        elbow = np.array([key["value"] for key in link2[".position"]])
        np.testing.assert_allclose(elbow[:, 0], offset + L1 * np.sin(q1), atol=1e-9)
        np.testing.assert_allclose(elbow[:, 2], L1 * np.cos(q1), atol=1e-9)
        q12 = x[kept, 0] + x[kept, 1]
        quaternions = np.array([key["value"] for key in link2[".quaternion"]])
        angle = 2 * np.arctan2(quaternions[:, 1], quaternions[:, 3])
        np.testing.assert_allclose(np.angle(np.exp(1j * (angle - q12))), 0.0, atol=1e-9)


def test_arms_carry_their_colours_and_the_reference_is_translucent(page):
    materials = {}
    for message in _messages(page):
        if message["type"] == "set_object" and "/link" in message["path"]:
            (material,) = message["object"]["materials"]
            model = message["path"].split("/")[3]
            materials.setdefault(model, set()).add(
                (material["color"], material["opacity"], material["transparent"])
            )

    def channels(color: int):
        return np.array([(color >> 16) & 0xFF, (color >> 8) & 0xFF, color & 0xFF])

    for model, rgba in (("NMPC_dt_0_01", NMPC_COLOR), ("PID_dt_0_01", PID_COLOR)):
        ((color, opacity, transparent),) = materials[model]  # one colour for all its links
        # Within one step of 8-bit quantisation (Drake truncates, 255·c).
        np.testing.assert_allclose(channels(color), 255 * np.array(rgba[:3]), atol=1.0)
        assert opacity == 1.0 and not transparent
    reference = materials["reference_0"]
    assert len(reference) == 1
    ((_, opacity, transparent),) = reference
    assert opacity == pytest.approx(replay.REFERENCE_COLOR.a()) and transparent


def test_overlapping_layout_has_one_reference_arm(run, tmp_path):
    path = WriteReplayHtml(tmp_path / "overlap.html", spacing=0.0, legend=False, **run)
    page = path.read_text(encoding="utf-8")
    assert "drake-arm-legend" not in page
    (animation,) = [m for m in _messages(page) if m["type"] == "set_animation"]
    models = {a["path"].split("/")[3] for a in animation["animations"]}
    assert models == {"NMPC_dt_0_01", "PID_dt_0_01", "reference_0"}
    bases = [
        _tracks(animation, f"/drake/{REPLAY_PREFIX}/{m}/two_link_arm/base")[".position"][0]["value"]
        for m in ("NMPC_dt_0_01", "PID_dt_0_01", "reference_0")
    ]
    # All shoulders at x = z = 0, one behind the other (+y, away from the camera).
    np.testing.assert_allclose(np.array(bases)[:, [0, 2]], 0.0)
    assert bases[0][1] < bases[1][1] < bases[2][1]


def test_arm_names_that_clash_get_unique_models(run, tmp_path):
    q = run["arms"]["NMPC dt=0.01"]
    arms = {"a b": q, "a-b": q, "reference 0": q}
    colors = dict.fromkeys(arms, NMPC_COLOR)
    path = WriteReplayHtml(
        tmp_path / "names.html", t=run["t"], arms=arms, colors=colors, reference=q
    )
    (animation,) = [m for m in _messages(path.read_text()) if m["type"] == "set_animation"]
    models = {a["path"].split("/")[3] for a in animation["animations"]}
    assert len(models) == 6  # three arms, three reference arms


def test_replay_rejects_bad_input(run, tmp_path):
    good = dict(run)
    with pytest.raises(ValueError, match="colors has no entry"):
        WriteReplayHtml(tmp_path / "a.html", **{**good, "colors": {"NMPC dt=0.01": NMPC_COLOR}})
    with pytest.raises(ValueError, match=r"arms\['PID dt=0.01'\] has shape"):
        arms = {**good["arms"], "PID dt=0.01": good["arms"]["PID dt=0.01"][:-1]}
        WriteReplayHtml(tmp_path / "a.html", **{**good, "arms": arms})
    with pytest.raises(ValueError, match=r"has shape \(400, 4\); expected \(400, 6\) states"):
        WriteReplayHtml(tmp_path / "a.html", **{**good, "robot": _three_link_robot()})
    with pytest.raises(TypeError, match="RobotModel"):
        WriteReplayHtml(tmp_path / "a.html", **{**good, "robot": ArmParams()})
    with pytest.raises(ValueError, match="increasing"):
        WriteReplayHtml(tmp_path / "a.html", **{**good, "t": good["t"][::-1]})
    with pytest.raises(ValueError, match=r"colors\['NMPC dt=0.01'\]"):
        colors = {**good["colors"], "NMPC dt=0.01": (2.0, 0.0, 0.0)}
        WriteReplayHtml(tmp_path / "a.html", **{**good, "colors": colors})
    assert not (tmp_path / "a.html").exists()


def test_replay_frames_keep_one_sample_per_frame():
    t = np.arange(0.0, 1.0, 0.01)  # 100 Hz for ~1 s
    indices, frames = replay_frames(t, 10.0)
    np.testing.assert_array_equal(indices, [*range(0, 100, 10), 99])
    np.testing.assert_array_equal(frames, [*range(10), 10])  # t = 0.99 s rounds to frame 10
    # A log slower than the frame rate keeps every sample, 3 frames apart at 10 Hz / 30 fps.
    slow = np.arange(0.0, 2.0, 0.1)
    indices, frames = replay_frames(slow, 30.0)
    np.testing.assert_array_equal(indices, np.arange(slow.size))
    np.testing.assert_array_equal(frames, 3 * np.arange(slow.size))
    # The animation starts at t[0].
    indices, frames = replay_frames(np.array([3.0, 3.5]), 30.0)
    np.testing.assert_array_equal(frames, [0, 15])
    np.testing.assert_array_equal(replay_frames(np.array([3.0]), 30.0)[1], [0])


def test_resample_states_is_exact_on_linear_motion():
    t_from = np.arange(0.0, 1.0, 0.1)
    x_from = np.column_stack([2.0 * t_from, 1.0 - t_from])
    t_to = np.array([0.05, 0.33, 0.9])
    np.testing.assert_allclose(
        resample_states(t_from, x_from, t_to), np.column_stack([2.0 * t_to, 1.0 - t_to])
    )


def test_trace_replay_puts_runs_of_two_rates_on_one_time_base(tmp_path):
    def trace(controller, dt):
        t = np.arange(0.0, 2.0 + dt / 2, dt)
        x = _states(np.column_stack([0.5 * t, -0.25 * t]))  # linear: interpolation is exact
        u = np.zeros((t.size, 2))
        return Trace(f"{controller} {dt}", controller, dt, t, x, x, u, 20.0)

    traces = [trace("nmpc", 0.01), trace("pid", 0.1)]
    path = WriteTraceReplayHtml(tmp_path / "replay.html", traces, legend=False)
    (animation,) = [m for m in _messages(path.read_text()) if m["type"] == "set_animation"]
    t = traces[0].t  # the densest trace's time base
    kept, frames = replay_frames(t, FPS)
    for model, offset in (("nmpc_0_01", 0.0), ("pid_0_1", SPACING)):
        keys = _tracks(animation, f"/drake/{REPLAY_PREFIX}/{model}/two_link_arm/link2")
        assert [key["time"] for key in keys[".position"]] == frames.tolist()
        elbow_x = np.array([key["value"][0] for key in keys[".position"]])
        np.testing.assert_allclose(elbow_x, offset + np.sin(0.5 * t[kept]), atol=1e-9)
    # The arms get the figures' colours.
    materials = {
        m["path"].split("/")[3]: m["object"]["materials"][0]["color"]
        for m in _messages(path.read_text())
        if m["type"] == "set_object" and m["path"].endswith("/link1/nmpc_0_01/two_link_arm/Sphere")
    }
    expected = int(trace_colors(traces)["nmpc 0.01"][1:], 16)
    np.testing.assert_allclose(
        [(materials["nmpc_0_01"] >> s) & 0xFF for s in (16, 8, 0)],
        [(expected >> s) & 0xFF for s in (16, 8, 0)],
        atol=1,
    )


# --- Other models: the replay draws the arm it is given.
def _three_link_urdf(*, on_world: bool = False) -> str:
    """The paper's URDF with a third link (0.5 m, a 0.5 kg point mass at its end) on a
    "wrist" joint about +y at the end of link2; ``on_world``: without the base, the
    shoulder's revolute joint hung directly on the world."""
    text = URDF_PATH.read_text(encoding="utf-8")
    text = text.replace('<robot name="two_link_arm">', '<robot name="three_link_arm">')
    link3 = """
  <link name="link3">
    <inertial><origin xyz="0 0 0.5"/><mass value="0.5"/>
      <inertia ixx="0" ixy="0" ixz="0" iyy="0" iyz="0" izz="0"/></inertial>
    <visual><origin xyz="0 0 0.25"/><geometry><cylinder length="0.5" radius="0.02"/></geometry>
    </visual>
    <visual><origin xyz="0 0 0.5"/><geometry><sphere radius="0.05"/></geometry></visual>
  </link>
  <joint name="wrist" type="continuous">
    <parent link="link2"/><child link="link3"/>
    <origin xyz="0 0 1.0"/><axis xyz="0 1 0"/><limit effort="10" velocity="10"/>
  </joint>
  <transmission type="SimpleTransmission" name="wrist_trans">
    <actuator name="wrist_motor"/><joint name="wrist"/>
    <mechanicalReduction>1</mechanicalReduction>
  </transmission>
</robot>"""
    text = text.replace("</robot>", link3)
    if on_world:
        text = re.sub(r'<link name="base">.*?</link>', "", text, flags=re.DOTALL)
        text = re.sub(r'<joint name="base_weld".*?</joint>', "", text, flags=re.DOTALL)
        text = text.replace('<parent link="base"/>', '<parent link="world"/>')
    return text


def _three_link_robot(*, on_world: bool = False) -> RobotModel:
    return RobotModel("three_link_arm", text=_three_link_urdf(on_world=on_world))


def _angles3(t, phase):
    return np.column_stack([_angles(t, phase), 0.8 * np.sin(2 * np.pi * t / 3 + phase)])


def _planar_angle(quaternions):
    """The rotation angle about +y of quaternions [x, y, z, w] that turn about +y only."""
    np.testing.assert_allclose(quaternions[:, [0, 2]], 0.0, atol=1e-12)
    return 2 * np.arctan2(quaternions[:, 1], quaternions[:, 3])


def _same_angle(a, b):
    np.testing.assert_allclose(np.angle(np.exp(1j * (a - b))), 0.0, atol=1e-9)


def _geometry_bodies(page, robot_name):
    """Model -> {body: {(colour, opacity)}} of the geometry the page's scene draws."""
    bodies = {}
    for message in _messages(page):
        if message["type"] != "set_object" or f"/{robot_name}/" not in message["path"]:
            continue
        parts = message["path"].split("/")  # /drake/<prefix>/<model>/<robot>/<body>/...
        (material,) = message["object"]["materials"]
        entry = bodies.setdefault(parts[3], {}).setdefault(parts[5], set())
        entry.add((material["color"], material["opacity"]))
    return bodies


@pytest.fixture(scope="module")
def three_link_run(run):
    t = run["t"]
    return {
        "t": t,
        "arms": {
            "NMPC dt=0.01": _states(_angles3(t, 0.0)),
            "PID dt=0.01": _angles3(t, 0.4),  # positions alone are fine too
        },
        "colors": run["colors"],
        "reference": _states(_angles3(t, 0.0) * 0.9),
    }


@pytest.mark.parametrize("on_world", [False, True], ids=["welded_base", "joint_on_world"])
def test_a_three_joint_model_is_drawn_and_moved_for_each_arm(three_link_run, tmp_path, on_world):
    robot = _three_link_robot(on_world=on_world)
    assert robot.num_joints == 3
    path = WriteReplayHtml(tmp_path / "three.html", robot=robot, **three_link_run)
    page = path.read_text(encoding="utf-8")
    (animation,) = [m for m in _messages(page) if m["type"] == "set_animation"]
    spacing = 1.25 * (1.0 + 1.0 + 0.5)  # the default: 1.25 × the arm's reach
    x_ref = three_link_run["reference"]
    slots = [
        ("NMPC_dt_0_01", three_link_run["arms"]["NMPC dt=0.01"], 0.0, NMPC_COLOR),
        ("PID_dt_0_01", three_link_run["arms"]["PID dt=0.01"], spacing, PID_COLOR),
        ("reference_0", x_ref, 0.0, None),
        ("reference_1", x_ref, spacing, None),
    ]
    # Every arm, and every reference arm, draws the geometry of all three links.
    geometry = _geometry_bodies(page, "three_link_arm")
    assert set(geometry) == {slot[0] for slot in slots}
    links = {"link1", "link2", "link3"}
    for model, *_ in slots:
        assert links <= set(geometry[model]), (model, sorted(geometry[model]))
        assert ("base" in geometry[model]) is not on_world
    for model, _, _, rgba in slots[:2]:
        # The three links of an arm take its colour.
        colours = set().union(*(geometry[model][link] for link in links))
        ((colour, opacity),) = colours
        channels = np.array([(colour >> 16) & 0xFF, (colour >> 8) & 0xFF, colour & 0xFF])
        np.testing.assert_allclose(channels, 255 * np.array(rgba[:3]), atol=1.0)
        assert opacity == 1.0
    ((_, opacity),) = set().union(*(geometry["reference_0"][link] for link in links))
    assert opacity == pytest.approx(replay.REFERENCE_COLOR.a())
    # Each link moves as hand-written planar kinematics of the logged angles say.
    kept, frames = replay_frames(three_link_run["t"], FPS)
    for model, x, offset, _ in slots:
        q = x[kept]
        base = f"/drake/{REPLAY_PREFIX}/{model}/three_link_arm"
        tracks = {link: _tracks(animation, f"{base}/{link}") for link in sorted(links)}
        assert [key["time"] for key in tracks["link3"][".position"]] == frames.tolist()
        shoulder = np.array([key["value"] for key in tracks["link1"][".position"]])
        # The reference arms stand a little behind (+y, away from the camera) their arm.
        depth = shoulder[0, 1]
        assert depth == 0.0 if model.startswith(("NMPC", "PID")) else 0.0 < depth < 0.2
        np.testing.assert_allclose(shoulder, np.tile([offset, depth, 0.0], (kept.size, 1)))
        wrist = np.array([key["value"] for key in tracks["link3"][".position"]])
        np.testing.assert_allclose(
            wrist[:, 0], offset + np.sin(q[:, 0]) + np.sin(q[:, 0] + q[:, 1]), atol=1e-9
        )
        np.testing.assert_allclose(wrist[:, 1], depth, atol=1e-9)
        np.testing.assert_allclose(
            wrist[:, 2], np.cos(q[:, 0]) + np.cos(q[:, 0] + q[:, 1]), atol=1e-9
        )
        for j, link in enumerate(sorted(links)):
            quaternions = np.array([key["value"] for key in tracks[link][".quaternion"]])
            _same_angle(_planar_angle(quaternions), np.sum(q[:, : j + 1], axis=1))


def test_the_replay_draws_other_link_lengths_as_given(run, tmp_path):
    # The paper's arm with a 0.5 m upper arm: drawn as such (no refusal).
    params = ArmParams(L1=0.5)
    robot = RobotModel("short upper arm", text=urdf_with_params(params))
    path = WriteReplayHtml(tmp_path / "short.html", robot=robot, legend=False, **run)
    (animation,) = [m for m in _messages(path.read_text()) if m["type"] == "set_animation"]
    kept, _ = replay_frames(run["t"], FPS)
    spacing = 1.25 * (params.L1 + params.L2)
    for model, x, offset in (("PID_dt_0_01", run["arms"]["PID dt=0.01"], spacing),):
        keys = _tracks(animation, f"/drake/{REPLAY_PREFIX}/{model}/two_link_arm/link2")
        elbow = np.array([key["value"] for key in keys[".position"]])
        q1 = x[kept, 0]
        np.testing.assert_allclose(elbow[:, 0], offset + 0.5 * np.sin(q1), atol=1e-9)
        np.testing.assert_allclose(elbow[:, 2], 0.5 * np.cos(q1), atol=1e-9)


def test_trace_replay_of_a_three_joint_arm(tmp_path):
    t = np.arange(0.0, 1.0, 0.05)
    q = _angles3(t, 0.2)
    trace = Trace("nmpc 3", "nmpc", 0.05, t, _states(q), _states(q), np.zeros((t.size, 3)), 10.0)
    path = WriteTraceReplayHtml(tmp_path / "t3.html", [trace], robot=_three_link_robot())
    (animation,) = [m for m in _messages(path.read_text()) if m["type"] == "set_animation"]
    keys = _tracks(animation, f"/drake/{REPLAY_PREFIX}/nmpc_3/three_link_arm/link3")
    quaternions = np.array([key["value"] for key in keys[".quaternion"]])
    kept, _ = replay_frames(t, FPS)
    _same_angle(_planar_angle(quaternions), np.sum(q[kept], axis=1))


# --- The real-browser test.
def _chromium():
    for name in ("chromium", "chromium-browser"):
        if found := shutil.which(name):
            return found
    return None


def _screenshot(chromium, html, png, budget_ms, profile):
    """Load ``html`` in headless Chromium, let ``budget_ms`` of virtual time pass, screenshot."""
    command = [
        chromium,
        "--headless",
        "--no-sandbox",
        "--use-angle=swiftshader",
        "--enable-unsafe-swiftshader",
        "--disable-background-networking",
        "--disable-component-update",
        "--disable-dev-shm-usage",
        "--no-first-run",
        "--hide-scrollbars",
        f"--user-data-dir={profile}",
        "--window-size=1000,700",
        f"--virtual-time-budget={budget_ms}",
        f"--screenshot={png}",
        html.as_uri(),
    ]
    result = subprocess.run(command, capture_output=True, text=True, timeout=120, check=False)
    assert result.returncode == 0 and png.is_file(), (
        f"chromium failed (exit {result.returncode}):\n{result.stderr[-3000:]}"
    )
    from PIL import Image  # matplotlib's dependency

    with Image.open(png) as image:
        return np.asarray(image.convert("RGB"))


def _pixels_of_hue(image, rgba):
    """Mask of the pixels with the hue of ``rgba`` (±25°), saturated and not dark.

    Hue, not the exact RGB: Meshcat's Phong shading and sRGB handling darken
    and shift the rendered colour, but keep its hue.
    """
    hsv = rgb_to_hsv(image / 255.0)
    hue = rgb_to_hsv(np.array(rgba[:3]))[0]
    distance = np.abs((hsv[..., 0] - hue + 0.5) % 1.0 - 0.5)
    mask = (distance < 25 / 360) & (hsv[..., 1] > 0.5) & (hsv[..., 2] > 0.12)
    mask[:170, :520] = False  # the legend (its swatches carry the same colours)
    return mask


@pytest.mark.slow
def test_replay_plays_in_a_real_browser(replay_html, tmp_path):
    chromium = _chromium()
    if chromium is None:
        pytest.skip("chromium is not installed (apt-get install chromium; .ci/run does this)")
    # Two page loads, screenshots after 1.5 s and 2.7 s of virtual time: the
    # animation (4 s, looping) autoplays, so the arms must have moved. 1.2 s
    # apart, no pose of these sinusoids repeats (half a period, 2 s, could
    # show θ1 ≈ 0 twice with the same θ2).
    frames = [
        _screenshot(chromium, replay_html, tmp_path / f"{ms}.png", ms, tmp_path / f"profile{ms}")
        for ms in (1500, 2700)
    ]
    masks = {}
    for name, rgba in (("NMPC", NMPC_COLOR), ("PID", PID_COLOR)):
        masks[name] = [_pixels_of_hue(frame, rgba) for frame in frames]
        for k, mask in enumerate(masks[name]):
            assert mask.sum() > 400, (
                f"{name} arm colour barely on screen in frame {k}: {mask.sum()}"
            )
        moved = np.count_nonzero(masks[name][0] ^ masks[name][1])
        assert moved > 300, f"the {name} arm did not move between the frames ({moved} pixels)"
    # The two arms are in different places (side by side).
    nmpc_x = np.nonzero(masks["NMPC"][0])[1].mean()
    pid_x = np.nonzero(masks["PID"][0])[1].mean()
    assert nmpc_x < pid_x  # NMPC first, so on the left
    assert np.mean(np.any(frames[0] != frames[1], axis=-1)) > 0.002


# --- The diagram picture.
def _small_diagram():
    builder = DiagramBuilder()
    arm = builder.AddSystem(TwoLinkArm())
    torque = builder.AddSystem(ConstantVectorSource(np.zeros(2)))
    builder.Connect(torque.get_output_port(), arm.get_input_port_torque())
    return builder.Build()


def _wired_diagram():
    """_small_diagram's arm and torque with loggers on both: four connections."""
    builder = DiagramBuilder()
    arm = builder.AddSystem(TwoLinkArm())
    torque = builder.AddSystem(ConstantVectorSource(np.zeros(2)))
    builder.Connect(torque.get_output_port(), arm.get_input_port_torque())
    for port in (arm.get_output_port(0), arm.get_output_port(0), torque.get_output_port()):
        LogVectorOutput(port, builder)
    return builder.Build()


def test_diagram_picture_is_an_svg_with_dot(tmp_path):
    if shutil.which("dot") is None:
        pytest.skip("graphviz dot is not installed; the .dot fallback is tested separately")
    path = WriteDiagramPicture(_small_diagram(), tmp_path / "diagram.svg")
    assert path == tmp_path / "diagram.svg"
    text = path.read_text()
    assert "<svg" in text and "TwoLinkArm" in text


def test_diagram_picture_falls_back_to_dot_text(tmp_path, monkeypatch):
    monkeypatch.setattr(replay.shutil, "which", lambda name: None)
    diagram = _wired_diagram()
    path = WriteDiagramPicture(diagram, tmp_path / "diagram.svg")
    assert path == tmp_path / "diagram.dot"
    assert not (tmp_path / "diagram.svg").exists()
    text, written = diagram.GetGraphvizString(), path.read_text()
    # Drake's text, with the systems' ids renumbered from 0 and the edges sorted.
    renumbered = re.sub(r"\d+", "#", text).splitlines()
    assert sorted(re.sub(r"\d+", "#", written).splitlines()) == sorted(renumbered)
    assert written.startswith("digraph _0 {") and "cluster0diagram" in written
    edges = [line for line in written.splitlines() if " -> " in line]
    assert len(edges) == 4 and edges == sorted(edges)


def test_diagram_picture_depends_on_the_diagram_only(tmp_path, monkeypatch):
    # Each build gets new system ids, and the edges come in memory-address order; here
    # also the edges reversed: the same file every time.
    monkeypatch.setattr(replay.shutil, "which", lambda name: None)
    texts = [_wired_diagram().GetGraphvizString() for _ in range(2)]
    assert texts[0] != texts[1]  # the ids differ
    lines = texts[1].splitlines(keepends=True)
    edges = [i for i, line in enumerate(lines) if " -> " in line]
    shuffled = list(lines)
    for i, j in zip(edges, reversed(edges), strict=True):
        shuffled[i] = lines[j]
    written = [
        WriteDiagramPicture(text, tmp_path / f"{k}.svg").read_text()
        for k, text in enumerate([*texts, "".join(shuffled)])
    ]
    assert written[0] == written[1] == written[2]
    other = WriteDiagramPicture(_small_diagram(), tmp_path / "small.svg").read_text()
    assert other != written[0]


def _nested_diagram():
    """A diagram with a sub-diagram that exports ports, and names that look like ids."""
    from pydrake.systems.primitives import PassThrough

    inner = DiagramBuilder()
    passing = inner.AddSystem(PassThrough(2))
    passing.set_name("x_s12 cluster3")
    inner.ExportInput(passing.get_input_port(), "in")
    inner.ExportOutput(passing.get_output_port(), "out")
    sub = inner.Build()
    sub.set_name("top s99")
    builder = DiagramBuilder()
    source = builder.AddSystem(ConstantVectorSource(np.zeros(2)))
    builder.AddSystem(sub)
    builder.Connect(source.get_output_port(), sub.get_input_port(0))
    LogVectorOutput(sub.get_output_port(0), builder)
    return builder.Build()


def test_diagram_picture_renumbers_ids_only_where_they_are_names(tmp_path, monkeypatch):
    monkeypatch.setattr(replay.shutil, "which", lambda name: None)
    texts = [_nested_diagram().GetGraphvizString(max_depth=2) for _ in range(2)]
    assert texts[0] != texts[1]
    written = [
        WriteDiagramPicture(t, tmp_path / f"{i}.svg").read_text() for i, t in enumerate(texts)
    ]
    assert written[0] == written[1]
    text = written[0]
    # The names keep their text; the ids, wherever they name a system, are renumbered
    # from 0 in order of appearance (the exported ports' clusters and nodes too).
    assert "top s99" in text and "x_s12 cluster3" in text
    assert text.startswith("digraph _0 {")
    for name in ("cluster0diagram", "subgraph clusters", "in [", "out ["):
        assert name in text
    ids = {int(m) for m in re.findall(r"(?m)^s(\d+)(?:in|out)? \[", text)}
    assert ids == set(range(1, len(ids) + 1))
    edges = [line for line in text.splitlines() if " -> " in line]
    nodes = set(re.findall(r"(?m)^(s\d+(?:in|out)?) \[", text))
    assert len(edges) == 4 and all(
        end.split(":")[0] in nodes for line in edges for end in line.split(" -> ")
    )


# --- The camera's framing: the box around every drawn geometry at every shown pose.
def _bounds_pose_by_pose(plant, scene_graph, plant_context, models, position_indices, kept):
    """The box as a plain loop: each kept sample's pose of each body, its points moved by
    R @ points.T + t, one min and max at a time."""
    low, high = np.full(3, np.inf), np.full(3, -np.inf)
    q_full = plant.GetPositions(plant_context).copy()
    bodies = [
        pair for model, _ in models for pair in replay._body_points(plant, scene_graph, model)
    ]
    for k in kept:
        for indices, (_, q) in zip(position_indices, models, strict=True):
            q_full[indices] = q[k]
        plant.SetPositions(plant_context, q_full)
        for body, points in bodies:
            X_WB = plant.EvalBodyPoseInWorld(plant_context, body)
            world = (X_WB.rotation().matrix() @ points.T).T + X_WB.translation()
            low = np.minimum(low, world.min(axis=0))
            high = np.maximum(high, world.max(axis=0))
    return low[0], high[0], low[1], high[1], low[2], high[2]


def _iiwa_run(t):
    from drake_arm.resources import IIWA14_URL
    from drake_arm.robot_model import LoadRobotModel

    robot = LoadRobotModel(IIWA14_URL)
    bent = np.array([0.0, 0.5, 0.0, -1.2, 0.0, 0.6, 0.0])
    swing = np.sin(2 * np.pi * np.outer(t, [0.5, 0.7, 0.6, 0.8, 0.9, 1.0, 1.1]))
    arms = {"NMPC": bent + 0.4 * swing, "PID": bent + 0.5 * swing[:, ::-1]}
    colors = {"NMPC": NMPC_COLOR, "PID": PID_COLOR}
    return robot, {"t": t, "arms": arms, "colors": colors, "reference": bent + 0.3 * swing}


@pytest.mark.parametrize(
    "arm", ["paper", "paper_overlapping", "three_link_on_world", "iiwa", "iiwa_in_chunks"]
)
def test_scene_bounds_are_those_of_the_pose_by_pose_loop(run, three_link_run, arm, tmp_path,
                                                         monkeypatch):  # fmt: skip
    # The replay's own plant and poses (the real _scene_bounds, watched), against the loop
    # above on the same arguments: the same box, bit for bit.
    calls = []
    batched = replay._scene_bounds

    def watched(*args):
        calls.append((args, batched(*args)))
        return calls[-1][1]

    monkeypatch.setattr(replay, "_scene_bounds", watched)
    if arm == "iiwa_in_chunks":  # the poses taken a few samples at a time
        monkeypatch.setattr(replay, "_BOUNDS_POINTS", 500)
    if arm.startswith("iiwa"):
        robot, inputs = _iiwa_run(run["t"])
        options = {}
    elif arm == "three_link_on_world":
        robot, inputs, options = _three_link_robot(on_world=True), three_link_run, {}
    else:
        robot, inputs = None, run
        options = {"spacing": 0.0} if arm == "paper_overlapping" else {}
    WriteReplayHtml(tmp_path / "replay.html", robot=robot, legend=False, **inputs, **options)
    ((args, box),) = calls
    expected = _bounds_pose_by_pose(*args)
    assert np.array(box).tobytes() == np.array(expected).tobytes(), (box, expected)
    # A box of some size around the arms (all of them drawn), finite.
    low, high = np.array(box[0::2]), np.array(box[1::2])
    assert np.all(high - low > 0.1) and np.all(np.isfinite(box))


def test_legend_is_ascii_with_the_names_as_written(run, tmp_path):
    # Non-ASCII names (and the legend's arrow) as character references: the page stays ASCII.
    arms = {
        "NMPC θ₁ dt=0.01": run["arms"]["NMPC dt=0.01"],
        "PID dt=0.01": run["arms"]["PID dt=0.01"],
    }
    colors = {"NMPC θ₁ dt=0.01": NMPC_COLOR, "PID dt=0.01": PID_COLOR}
    path = WriteReplayHtml(tmp_path / "names.html", t=run["t"], arms=arms, colors=colors)
    raw = path.read_bytes()
    assert raw.isascii()
    legend = html.unescape(re.search(r'<div id="drake-arm-legend".*?</div></div>', raw.decode(),
                                     re.DOTALL).group(0))  # fmt: skip
    assert "NMPC θ₁ dt=0.01" in legend and "PID dt=0.01" in legend
    assert "Open Controls → Animations" in legend
