"""Meshcat replays of closed-loop runs as one self-contained HTML file, and diagram pictures.

:func:`WriteReplayHtml` loads the URDF arm once per run into a
visualisation-only diagram (MultibodyPlant + SceneGraph + MeshcatVisualizer,
no dynamics), recolours each copy, records the logged joint angles into a
Meshcat animation and saves ``Meshcat.StaticHtml()``: the page carries
Meshcat's JavaScript and every scene command inline (``data:`` URIs), so it
plays offline in any WebGL browser. Drake's own Meshcat is used (a local
server on ``localhost``); the separate meshcat-python package is not needed.

:func:`WriteDiagramPicture` draws a Diagram's ``GetGraphvizString()`` with
Graphviz's ``dot`` when installed, else saves the ``.dot`` text.
"""

from __future__ import annotations

import html
import math
import re
import shutil
import subprocess
from collections.abc import Mapping, Sequence
from pathlib import Path

import numpy as np
from matplotlib.colors import to_rgba
from pydrake.geometry import (
    IllustrationProperties,
    Meshcat,
    MeshcatAnimation,
    MeshcatParams,
    MeshcatVisualizer,
    MeshcatVisualizerParams,
    Rgba,
    Role,
    RoleAssign,
)
from pydrake.math import RigidTransform
from pydrake.multibody.parsing import Parser
from pydrake.multibody.plant import AddMultibodyPlant, MultibodyPlantConfig
from pydrake.systems.framework import DiagramBuilder

from drake_arm import dynamics
from drake_arm.params import ArmParams, check_positive_finite
from drake_arm.plant import URDF_PATH
from drake_arm.plotting import Trace, trace_colors

# Meshcat path under which the replay's geometry lives (/drake/<prefix>/...).
REPLAY_PREFIX = "drake_arm_replay"
# The translucent arm that shows the reference θ_ref(t).
REFERENCE_COLOR = Rgba(0.55, 0.55, 0.55, 0.3)
_REFERENCE_MODEL = "reference"
_ARM_BODIES = ("link1", "link2")  # recoloured; the base keeps its URDF grey
# m along +y (away from the camera) between arms drawn at one place: more than a
# link's radius (no z-fighting), little enough to hide the parallax in the front view.
_DEPTH_STEP = 0.07
_CAMERA_FOV = 20.0  # degrees, vertical; narrow, so the view is nearly orthographic
_MIN_ASPECT = 4.0 / 3.0  # the scene is framed to fit windows at least this wide
_MAX_LOOP_REPETITIONS = 1_000_000  # "loop forever" for the animation player


def _as_rgba(name: str, color) -> Rgba:
    if isinstance(color, Rgba):
        return color
    values = [float(c) for c in color]
    if len(values) == 3:
        values.append(1.0)
    if len(values) != 4 or not all(0.0 <= c <= 1.0 for c in values):
        raise ValueError(
            f"colors[{name!r}] = {color!r} is not allowed: give an Rgba or 3-4 numbers in [0, 1]"
        )
    return Rgba(*values)


def _angles(name: str, states, num_samples: int) -> np.ndarray:
    states = np.asarray(states, dtype=float)
    if states.ndim != 2 or states.shape[0] != num_samples or states.shape[1] not in (2, 4):
        raise ValueError(
            f"{name} has shape {states.shape}; expected ({num_samples}, 4) states "
            f"(or ({num_samples}, 2) angles), one row per entry of t"
        )
    if not np.all(np.isfinite(states[:, :2])):
        raise ValueError(f"{name} holds non-finite joint angles")
    return states[:, :2]


def _slug(name: str) -> str:
    """A Meshcat- and model-name-safe version of an arm's display name."""
    return re.sub(r"[^A-Za-z0-9_]+", "_", name).strip("_") or "arm"


def replay_frames(t: np.ndarray, frames_per_second: float) -> tuple[np.ndarray, np.ndarray]:
    """Which samples of ``t`` the replay shows, and the animation frame of each.

    Returns (indices, frames): for each frame time t[0] + k / frames_per_second,
    the nearest sample (ties to the earlier one), plus the first and last
    samples; each kept sample i goes to frame round((t_i - t[0]) · fps), and
    of samples that land on one frame only the first is kept. A shown pose is
    thus off in time by at most half a frame. Logs sampled more slowly than
    the frame rate keep every sample; the player interpolates between them.
    """
    t = np.asarray(t, dtype=float)
    if t.size == 1:
        return np.zeros(1, dtype=int), np.zeros(1, dtype=int)
    frame_times = np.arange(t[0], t[-1], 1.0 / frames_per_second)
    right = np.clip(np.searchsorted(t, frame_times), 1, t.size - 1)
    left = right - 1
    nearest = np.where(frame_times - t[left] <= t[right] - frame_times, left, right)
    indices = np.unique(np.concatenate([[0], nearest, [t.size - 1]]))
    frames = np.round((t[indices] - t[0]) * frames_per_second).astype(int)
    first_on_frame = np.diff(frames, prepend=-1) > 0
    return indices[first_on_frame], frames[first_on_frame]


def resample_states(t_from, x_from, t_to) -> np.ndarray:
    """States ``x_from`` (T, n) sampled at ``t_from`` (T,), linearly interpolated at ``t_to``.

    For putting runs logged at different rates (dt = 0.01 s and 0.1 s) on the
    common time base that :func:`WriteReplayHtml` takes; values outside
    ``t_from`` are held at the ends.
    """
    t_from = np.asarray(t_from, dtype=float)
    x_from = np.asarray(x_from, dtype=float)
    return np.column_stack([np.interp(t_to, t_from, x_from[:, j]) for j in range(x_from.shape[1])])


def _recolor(plant, scene_graph, model, color: Rgba, body_names: Sequence[str]) -> None:
    """Give every visual geometry of ``model``'s ``body_names`` the diffuse ``color``."""
    inspector = scene_graph.model_inspector()
    source_id = plant.get_source_id()
    for body_name in body_names:
        body = plant.GetBodyByName(body_name, model)
        for geometry_id in plant.GetVisualGeometriesForBody(body):
            # Copy: the inspector's reference dangles once the role is removed.
            properties = IllustrationProperties(inspector.GetIllustrationProperties(geometry_id))
            properties.UpdateProperty("phong", "diffuse", color)
            # Remove + assign anew (not kReplace, which warns about visualizers
            # that might already have loaded the old colour; none has here).
            scene_graph.RemoveRole(source_id, geometry_id, Role.kIllustration)
            scene_graph.AssignRole(source_id, geometry_id, properties, RoleAssign.kNew)


def _add_arm(plant, scene_graph, model_name: str, X_WB: RigidTransform, color: Rgba, bodies):
    (model,) = Parser(plant, model_name).AddModels(str(URDF_PATH))
    # The URDF welds its base to the world at the origin; move the weld.
    plant.RemoveJoint(plant.GetJointByName("base_weld", model))
    plant.WeldFrames(plant.world_frame(), plant.GetFrameByName("base", model), X_WB)
    _recolor(plant, scene_graph, model, color, bodies)
    return model


def _check_lengths(params: ArmParams) -> None:
    # The replay draws the URDF arm, whose links are 1 m; other lengths would be drawn wrong.
    for name in ("L1", "L2"):
        if not math.isclose(getattr(params, name), getattr(ArmParams(), name)):
            raise ValueError(
                f"params.{name} = {getattr(params, name)!r} is not allowed: the replay draws "
                f"the URDF arm of drake_arm/models, whose {name} is "
                f"{getattr(ArmParams(), name)!r} m"
            )


def _legend_html(entries: Sequence[tuple[str, Rgba]], duration: float, overlap: bool) -> str:
    rows = []
    for name, color in entries:
        css = (
            f"rgba({round(255 * color.r())}, {round(255 * color.g())}, "
            f"{round(255 * color.b())}, {max(color.a(), 0.3):.2f})"
        )
        rows.append(
            '<div style="display:flex;align-items:center;gap:6px;margin:2px 0">'
            f'<span style="display:inline-block;width:22px;height:6px;background:{css};'
            f'border:1px solid #444"></span><span>{html.escape(name)}</span></div>'
        )
    return (
        '\n<div id="drake-arm-legend" style="position:fixed;top:8px;left:8px;z-index:10;'
        "background:rgba(255,255,255,0.85);border:1px solid #bbb;border-radius:4px;"
        'padding:6px 10px;font:13px sans-serif;color:#222;pointer-events:none">'
        f'<div style="font-weight:bold;margin-bottom:3px">drake-arm replay, {duration:g} s'
        "</div>"
        + "".join(rows)
        + '<div style="margin-top:3px;color:#666">'
        + ("overlapping, the first in front" if overlap else "left to right")
        + "; Open Controls → Animations to pause or scrub</div></div>\n"
    )


def _scene_bounds(layout: Sequence[tuple[float, np.ndarray]], params: ArmParams):
    """(xmin, xmax, zmin, zmax) in m of everything the arms reach, base included."""
    xs, zs = [-0.2], [-0.25]  # the base box
    for offset, q in layout:
        elbow, tip = dynamics.forward_kinematics(q.T, params)
        xs += [offset + np.min(elbow[0]), offset + np.max(elbow[0])]
        xs += [offset + np.min(tip[0]), offset + np.max(tip[0]), offset - 0.2, offset + 0.2]
        zs += [np.min(elbow[1]), np.max(elbow[1]), np.min(tip[1]), np.max(tip[1])]
    radius = 0.1  # m, the spheres at the elbow and the tip
    return min(xs) - radius, max(xs) + radius, min(zs) - radius, max(zs) + radius


def WriteReplayHtml(
    path,
    *,
    t,
    arms: Mapping[str, np.ndarray],
    colors: Mapping[str, object],
    reference: np.ndarray | None = None,
    params: ArmParams = ArmParams(),
    meshcat: Meshcat | None = None,
    spacing: float | None = None,
    frames_per_second: float = 30.0,
    reference_color: Rgba = REFERENCE_COLOR,
    loop: bool = True,
    legend: bool = True,
) -> Path:
    """Record the arms' motion in Meshcat and save it as one self-contained HTML file.

    Args:
        path: the ``.html`` file to write (its folder is created).
        t: (T,) s, increasing sample times shared by every arm (put runs
            logged at other rates on it with :func:`resample_states`).
            The animation's time is ``t - t[0]``.
        arms: display name -> (T, 4) states [θ1, θ2, θ̇1, θ̇2] (or (T, 2)
            angles), one URDF arm each, in the given order.
        colors: display name -> colour (``Rgba`` or 3-4 numbers in [0, 1])
            for every arm. The links and joints take it; the base stays grey.
        reference: (T, 4) desired states, drawn as a translucent arm in
            ``reference_color`` (alpha ~0.3) behind each arm; None for none.
        params: the arm's parameters; its lengths must be the URDF's (1 m).
        meshcat: a Meshcat to record into; None starts a private one on
            localhost. A given Meshcat keeps its other content (it goes into
            the HTML too), but its camera, background and recording are
            changed, and ``/drake/drake_arm_replay`` is replaced.
        spacing: m between the shoulders of neighbouring arms along x; None
            means side by side with room for a stretched arm,
            1.25·(L1 + L2). 0 overlaps all arms (the first nearest to the
            camera, one reference arm behind them all).
        frames_per_second: the animation's frame rate; longer logs are
            downsampled to at most one sample per frame.
        loop: replay the animation over and over (else play once and hold).
        legend: overlay a legend naming each arm's colour (plain HTML).

    The camera looks at the arms' x-z plane from -y (x to the right, z up)
    and frames every position they reach, for windows at least 4:3 wide.
    The animation starts playing when the page is loaded; Meshcat's
    "Open Controls" panel holds the player (pause, scrub, speed).

    Returns:
        ``path`` as a Path.
    """
    path = Path(path)
    t = np.asarray(t, dtype=float)
    if t.ndim != 1 or t.size < 1 or not np.all(np.isfinite(t)) or np.any(np.diff(t) <= 0):
        raise ValueError(
            f"t (shape {t.shape}) is not allowed: it must be a 1-D, finite, strictly "
            "increasing array of sample times in s"
        )
    if not arms:
        raise ValueError("arms is empty: give at least one arm to replay")
    angles = {name: _angles(f"arms[{name!r}]", x, t.size) for name, x in arms.items()}
    missing = [name for name in angles if name not in colors]
    if missing:
        raise ValueError(f"colors has no entry for the arms {missing}")
    arm_colors = {name: _as_rgba(name, colors[name]) for name in angles}
    reference_color = _as_rgba("reference", reference_color)
    reference_angles = None if reference is None else _angles("reference", reference, t.size)
    check_positive_finite("WriteReplayHtml", "frames_per_second", frames_per_second)
    _check_lengths(params)
    if spacing is None:
        spacing = 1.25 * (params.L1 + params.L2)
    if not math.isfinite(spacing) or spacing < 0:
        raise ValueError(f"spacing = {spacing!r} is not allowed: it must be finite and >= 0 m")

    builder = DiagramBuilder()
    plant, scene_graph = AddMultibodyPlant(MultibodyPlantConfig(time_step=0.0), builder)
    overlap = spacing == 0.0
    models = []  # (model instance, (T, 2) angles)
    layout = []  # (x offset m, angles) of every arm drawn, for framing
    # Model names (and Meshcat paths): the arms' names made safe, and unique
    # among themselves and the reference arms.
    slugs = {f"{_REFERENCE_MODEL}_{k}" for k in range(len(angles))}
    for i, (name, q) in enumerate(angles.items()):
        slug = _slug(name)
        while slug in slugs:
            slug = f"{slug}_{i}"
        slugs.add(slug)
        offset = 0.0 if overlap else i * spacing
        # Overlapping arms sit one behind the other so they do not z-fight.
        depth = i * _DEPTH_STEP if overlap else 0.0
        X_WB = RigidTransform([offset, depth, 0.0])
        models.append((_add_arm(plant, scene_graph, slug, X_WB, arm_colors[name], _ARM_BODIES), q))
        layout.append((offset, q))
    if reference_angles is not None:
        ghost_offsets = [0.0] if overlap else [offset for offset, _ in layout]
        behind = (len(angles) if overlap else 1) * _DEPTH_STEP
        for k, offset in enumerate(ghost_offsets):
            X_WB = RigidTransform([offset, behind, 0.0])
            ghost_bodies = ("base", *_ARM_BODIES)
            model = _add_arm(
                plant, scene_graph, f"{_REFERENCE_MODEL}_{k}", X_WB, reference_color, ghost_bodies
            )
            models.append((model, reference_angles))
            layout.append((offset, reference_angles))
    plant.Finalize()

    if meshcat is None:
        meshcat = Meshcat(MeshcatParams(host="localhost"))
    meshcat.Delete(f"/drake/{REPLAY_PREFIX}")
    meshcat.DeleteRecording()
    MeshcatVisualizer.AddToBuilder(
        builder, scene_graph, meshcat, MeshcatVisualizerParams(prefix=REPLAY_PREFIX)
    )
    diagram = builder.Build()
    context = diagram.CreateDefaultContext()
    plant_context = plant.GetMyContextFromRoot(context)

    _frame_camera(meshcat, _scene_bounds(layout, params))
    meshcat.SetProperty("/Background", "visible", False)  # white: the arms' true colours
    meshcat.SetProperty("/Axes", "visible", False)
    meshcat.SetProperty("/Grid", "visible", False)  # seen edge-on, it is only clutter

    # Publish the first pose live (it is the still scene of the HTML), then
    # record every kept sample without sending it to a browser.
    def publish(k: int, frame: int) -> None:
        # Meshcat files a publish at time s under frame floor(s · fps): publish
        # mid-frame so that rounding cannot move a sample to a neighbour frame.
        context.SetTime((frame + 0.5) / frames_per_second)
        for model, q in models:
            plant.SetPositions(plant_context, model, q[k])
        diagram.ForcedPublish(context)

    publish(0, 0)
    meshcat.StartRecording(
        frames_per_second=frames_per_second, set_visualizations_while_recording=False
    )
    for k, frame in zip(*replay_frames(t, frames_per_second), strict=True):
        publish(int(k), int(frame))
    meshcat.StopRecording()
    animation: MeshcatAnimation = meshcat.get_mutable_recording()
    animation.set_autoplay(True)
    animation.set_loop_mode(MeshcatAnimation.LoopMode.kLoopRepeat)
    animation.set_repetitions(_MAX_LOOP_REPETITIONS if loop else 1)
    meshcat.PublishRecording()

    page = meshcat.StaticHtml()
    if legend:
        entries = list(arm_colors.items())
        if reference_angles is not None:
            entries.append(("reference (translucent)", reference_color))
        page = _insert_before_body_end(page, _legend_html(entries, float(t[-1] - t[0]), overlap))
    path.parent.mkdir(parents=True, exist_ok=True)
    path.write_text(page, encoding="utf-8")
    return path


def _insert_before_body_end(page: str, fragment: str) -> str:
    end = page.rfind("</body>")
    if end < 0:
        return page + fragment
    return page[:end] + fragment + page[end:]


def _frame_camera(meshcat: Meshcat, bounds) -> None:
    """Look along +y at the box ``bounds`` (xmin, xmax, zmin, zmax) so all of it is in view."""
    xmin, xmax, zmin, zmax = bounds
    center = np.array([(xmin + xmax) / 2, 0.0, (zmin + zmax) / 2])
    half_height = 1.08 * max((zmax - zmin) / 2, (xmax - xmin) / 2 / _MIN_ASPECT)  # 8% margin
    distance = half_height / math.tan(math.radians(_CAMERA_FOV) / 2)
    camera = Meshcat.PerspectiveCamera(
        fov=_CAMERA_FOV, aspect=_MIN_ASPECT, near=0.1, far=distance + 20.0, zoom=1.0
    )
    meshcat.SetCamera(camera)
    meshcat.SetCameraPose(center - [0.0, distance, 0.0], center)


def WriteTraceReplayHtml(
    path,
    traces: Sequence[Trace],
    *,
    params: ArmParams = ArmParams(),
    meshcat: Meshcat | None = None,
    **options,
) -> Path:
    """:func:`WriteReplayHtml` for :class:`~drake_arm.plotting.Trace` runs, in the plots' colours.

    Runs logged at different rates share one time base: the samples of the
    trace with the most samples, within the span every trace covers; the
    others are linearly interpolated onto it (:func:`resample_states`). The
    translucent reference arm follows that densest trace's ``x_ref``. Each
    arm is named by its trace and coloured as in :mod:`drake_arm.plotting`'s
    figures. ``options`` go to :func:`WriteReplayHtml` (``spacing``,
    ``frames_per_second``, ``loop``, ``legend``, ``reference_color``).
    """
    traces = list(traces)
    colors = trace_colors(traces)  # also checks the traces (non-empty, unique names)
    densest = max(traces, key=lambda trace: trace.t.size)
    start = max(trace.t[0] for trace in traces)
    stop = min(trace.t[-1] for trace in traces)
    t = densest.t[(densest.t >= start) & (densest.t <= stop)]
    if t.size == 0:
        raise ValueError("the traces share no time span to replay")
    arms = {trace.name: resample_states(trace.t, trace.x, t) for trace in traces}
    return WriteReplayHtml(
        path,
        t=t,
        arms=arms,
        colors={name: to_rgba(color) for name, color in colors.items()},
        reference=resample_states(densest.t, densest.x_ref, t),
        params=params,
        meshcat=meshcat,
        **options,
    )


def WriteDiagramPicture(diagram, path, *, max_depth: int | None = None) -> Path:
    """Draw ``diagram.GetGraphvizString(max_depth)`` into ``path``, return the file written.

    With Graphviz's ``dot`` on the PATH, ``path``'s suffix picks the format
    (``.svg`` or ``.png``; anything else gets ``.svg``) and that file is
    written. Without ``dot`` (or if it fails) the Graphviz text is saved as
    ``path`` with the suffix ``.dot`` instead, and that path is returned:
    render it later with ``dot -Tsvg file.dot -o file.svg``.
    """
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    text = diagram.GetGraphvizString(max_depth=max_depth)
    dot = shutil.which("dot")
    if dot is not None:
        if path.suffix not in (".svg", ".png"):
            path = path.with_suffix(".svg")
        result = subprocess.run(
            [dot, f"-T{path.suffix[1:]}", "-o", str(path)],
            input=text.encode(),
            capture_output=True,
            timeout=60,
            check=False,
        )
        if result.returncode == 0 and path.exists():
            return path
    dot_path = path.with_suffix(".dot")
    dot_path.write_text(text, encoding="utf-8")
    return dot_path


__all__ = [
    "REFERENCE_COLOR",
    "REPLAY_PREFIX",
    "WriteDiagramPicture",
    "WriteReplayHtml",
    "WriteTraceReplayHtml",
    "replay_frames",
    "resample_states",
]
