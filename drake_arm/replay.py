"""Meshcat replays of closed-loop runs of any arm as one self-contained HTML file, and diagrams.

:func:`WriteReplayHtml` parses the arm (a
:class:`~drake_arm.robot_model.RobotModel`; the paper's arm by default) once
per run into one visualisation-only diagram (MultibodyPlant + SceneGraph +
MeshcatVisualizer, no dynamics), each copy under its own model name, moves
each copy's base to its place, recolours its links, records the logged joint
positions into a Meshcat animation and saves ``Meshcat.StaticHtml()``: the page carries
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
    Box,
    Capsule,
    Convex,
    Cylinder,
    Ellipsoid,
    IllustrationProperties,
    Mesh,
    Meshcat,
    MeshcatAnimation,
    MeshcatParams,
    MeshcatVisualizer,
    MeshcatVisualizerParams,
    Rgba,
    Role,
    RoleAssign,
    Sphere,
)
from pydrake.math import RigidTransform
from pydrake.multibody.plant import AddMultibodyPlant, MultibodyPlantConfig
from pydrake.systems.framework import DiagramBuilder

from drake_arm.outputs import atomic_path, write_text_atomic
from drake_arm.params import check_positive_finite
from drake_arm.plotting import Trace, arm_reach, moving_bodies, trace_colors
from drake_arm.robot_model import LoadRobotModel, RobotModel

# Meshcat path under which the replay's geometry lives (/drake/<prefix>/...).
REPLAY_PREFIX = "drake_arm_replay"
# The translucent arm that shows the reference θ_ref(t).
REFERENCE_COLOR = Rgba(0.55, 0.55, 0.55, 0.3)
_REFERENCE_MODEL = "reference"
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


def _angles(name: str, states, num_samples: int, n: int) -> np.ndarray:
    states = np.asarray(states, dtype=float)
    if states.ndim != 2 or states.shape[0] != num_samples or states.shape[1] not in (n, 2 * n):
        raise ValueError(
            f"{name} has shape {states.shape}; expected ({num_samples}, {2 * n}) states "
            f"(or ({num_samples}, {n}) positions) of the arm's {n} joints, one row per entry of t"
        )
    if not np.all(np.isfinite(states[:, :n])):
        raise ValueError(f"{name} holds non-finite joint positions")
    return states[:, :n]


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


def _move_base(plant, robot: RobotModel, model, X_WB: RigidTransform) -> None:
    """Move the joints by which ``model`` (a copy of ``robot``) hangs from the world by X_WB.

    A weld to the world (the usual URDF ``world`` link and fixed joint) is
    removed and the child welded anew at X_WB times its pose in ``robot``; a
    revolute or prismatic joint on the world is rebuilt on a world frame moved
    by X_WB.
    """
    from pydrake.multibody.tree import FixedOffsetFrame, PrismaticJoint, RevoluteJoint

    original = robot.plant
    context = original.CreateDefaultContext()
    world = plant.world_body().index()
    on_world = [
        plant.get_joint(j)
        for j in plant.GetJointIndices(model)
        if plant.get_joint(j).parent_body().index() == world
    ]
    for joint in on_world:
        name = joint.name()
        source = original.GetJointByName(name, robot.model_instance)
        if joint.num_velocities() == 0:
            child = joint.child_body()
            X_WC = source.child_body().EvalPoseInWorld(context)
            plant.RemoveJoint(joint)
            plant.WeldFrames(plant.world_frame(), child.body_frame(), X_WB @ X_WC)
            continue
        X_WF = source.frame_on_parent().CalcPoseInWorld(context)
        frame_on_child = joint.frame_on_child()
        damping = joint.default_damping_vector()[0]
        if isinstance(source, RevoluteJoint):
            axis = source.revolute_axis()
        elif isinstance(source, PrismaticJoint):
            axis = source.translation_axis()
        else:
            raise ValueError(
                f"{robot.source}: joint {name!r} ({joint.type_name()}) holds the arm to the "
                "world; the replay can move only welds, revolute and prismatic joints"
            )
        # Its actuator goes first (Drake refuses to remove an actuated joint); the
        # replay applies no force, and sets the positions of the rebuilt joint by name.
        for index in plant.GetJointActuatorIndices():
            actuator = plant.get_joint_actuator(index)
            if actuator.joint().index() == joint.index():
                plant.RemoveJointActuator(actuator)
        plant.RemoveJoint(joint)
        parent = plant.AddFrame(
            FixedOffsetFrame(f"{name}_replay_parent", plant.world_frame(), X_WB @ X_WF, model)
        )
        kind = RevoluteJoint if isinstance(source, RevoluteJoint) else PrismaticJoint
        plant.AddJoint(kind(name, parent, frame_on_child, axis, damping))


def _add_arms(plant, scene_graph, robot: RobotModel, copies) -> list:
    """Parse ``robot`` into ``plant`` once per (model name, X_WB, colour, bodies) of
    ``copies``, each base moved to its X_WB and its ``bodies`` recoloured; the instances."""
    models = [robot.AddToPlant(plant, name) for name, *_ in copies]
    # Moved only once every copy is parsed: a parse walks the plant's actuator indices,
    # which a removed actuator (of a joint on the world, _move_base) would leave with a gap.
    for model, (_, X_WB, color, bodies) in zip(models, copies, strict=True):
        _move_base(plant, robot, model, X_WB)
        _recolor(plant, scene_graph, model, color, bodies)
    return models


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
    fragment = (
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
    # Non-ASCII characters as character references: Meshcat's page is ASCII, and one "→"
    # would make Python hold (and copy, and encode) its megabytes as 2-byte characters.
    return fragment.encode("ascii", "xmlcharrefreplace").decode("ascii")


def _half_extents(shape) -> np.ndarray | None:
    """(3,) half sizes of a box around ``shape`` in its frame, or None (then its vertices)."""
    if isinstance(shape, Box):
        return np.array([shape.width(), shape.depth(), shape.height()]) / 2
    if isinstance(shape, Sphere):
        return np.full(3, shape.radius())
    if isinstance(shape, Cylinder):
        return np.array([shape.radius(), shape.radius(), shape.length() / 2])
    if isinstance(shape, Capsule):
        return np.array([shape.radius(), shape.radius(), shape.length() / 2 + shape.radius()])
    if isinstance(shape, Ellipsoid):
        return np.array([shape.a(), shape.b(), shape.c()])
    return None


def _shape_points(shape) -> np.ndarray:
    """(m, 3) points in the shape's frame whose hull holds the shape (its box's corners, a
    mesh's convex hull); the origin alone for a shape of unknown size."""
    half = _half_extents(shape)
    if half is not None:
        signs = np.array([[sx, sy, sz] for sx in (-1, 1) for sy in (-1, 1) for sz in (-1, 1)])
        return signs * half
    if isinstance(shape, Mesh | Convex):
        try:
            hull = shape.GetConvexHull()
            return np.array([hull.vertex(i) for i in range(hull.num_vertices())])
        except Exception:  # an unreadable mesh file: Meshcat will not draw it either
            pass
    return np.zeros((1, 3))


def _body_points(plant, scene_graph, model) -> list[tuple[object, np.ndarray]]:
    """(body, (m, 3) points in its frame) covering each body's visual geometry and origin."""
    inspector = scene_graph.model_inspector()
    out = []
    for b in plant.GetBodyIndices(model):
        body = plant.get_body(b)
        points = [np.zeros((1, 3))]
        for geometry_id in plant.GetVisualGeometriesForBody(body):
            X_BG = inspector.GetPoseInFrame(geometry_id)
            local = _shape_points(inspector.GetShape(geometry_id))
            points.append((X_BG.rotation().matrix() @ local.T).T + X_BG.translation())
        out.append((body, np.vstack(points)))
    return out


def _scene_bounds(plant, scene_graph, plant_context, models, position_indices, kept):
    """(xmin, xmax, ymin, ymax, zmin, zmax) in m of every drawn geometry at the kept samples.

    The points of a body at a pose X_WB = [R | t] are R @ points.T + t, as one matrix
    product per pose; the poses of every kept sample are gathered first and the products
    taken as one stack (numpy's matmul makes the same BLAS call per pose as a single
    R @ points.T: each R keeps the column-major layout of RotationMatrix.matrix()), then
    reduced at once. A body that no joint moves has one pose, taken once.
    """
    geometry = [pair for model, _ in models for pair in _body_points(plant, scene_graph, model)]
    movable = [j for j in plant.GetJointIndices() if plant.get_joint(j).num_velocities() > 0]
    moved = set(plant.GetBodiesKinematicallyAffectedBy(movable)) if movable else set()
    moving = [(body, points) for body, points in geometry if body.index() in moved]
    still = [(body, points) for body, points in geometry if body.index() not in moved]
    low, high = np.full(3, np.inf), np.full(3, -np.inf)
    for body, points in still:
        X_WB = plant.EvalBodyPoseInWorld(plant_context, body)
        world = (X_WB.rotation().matrix() @ points.T).T + X_WB.translation()
        low = np.minimum(low, world.min(axis=0))
        high = np.maximum(high, world.max(axis=0))
    if not moving:
        return low[0], high[0], low[1], high[1], low[2], high[2]
    # poses[b, i] = [R | t].T of moving body b at kept sample i: rows 0-2 are R's columns
    # (so poses[b, :, :3].transpose(0, 2, 1) is each R, column-major), row 3 is t.
    poses = np.empty((len(moving), len(kept), 4, 3))
    q_full = plant.GetPositions(plant_context).copy()
    bodies = [body for body, _ in moving]
    for i, k in enumerate(kept):
        for indices, (_, q) in zip(position_indices, models, strict=True):
            q_full[indices] = q[k]
        plant.SetPositions(plant_context, q_full)
        for b, body in enumerate(bodies):
            poses[b, i] = plant.EvalBodyPoseInWorld(plant_context, body).GetAsMatrix34().T
    for b, (_, points) in enumerate(moving):
        step = max(1, _BOUNDS_POINTS // len(points))  # samples at a time: bounded memory
        for start in range(0, len(kept), step):
            some = poses[b, start : start + step]
            rotations = some[:, :3].transpose(0, 2, 1)  # (K, 3, 3)
            world = rotations @ points.T + some[:, 3, :, np.newaxis]  # (K, 3, m)
            low = np.minimum(low, world.min(axis=(0, 2)))
            high = np.maximum(high, world.max(axis=(0, 2)))
    return low[0], high[0], low[1], high[1], low[2], high[2]


_BOUNDS_POINTS = 1 << 20  # points moved at once by _scene_bounds (24 MB)


def WriteReplayHtml(
    path,
    *,
    t,
    arms: Mapping[str, np.ndarray],
    colors: Mapping[str, object],
    reference: np.ndarray | None = None,
    robot: RobotModel | None = None,
    meshcat: Meshcat | None = None,
    spacing: float | None = None,
    frames_per_second: float = 30.0,
    reference_color: Rgba = REFERENCE_COLOR,
    loop: bool = True,
    legend: bool = True,
    end_effector: tuple | None = None,
    target: np.ndarray | None = None,
) -> Path:
    """Record the arms' motion in Meshcat and save it as one self-contained HTML file.

    Args:
        path: the ``.html`` file to write (its folder is created).
        t: (T,) s, increasing sample times shared by every arm (put runs
            logged at other rates on it with :func:`resample_states`).
            The animation's time is ``t - t[0]``.
        arms: display name -> (T, 2n) states [q; v] (or (T, n) joint
            positions) of ``robot``'s n joints, one copy of the arm each, in
            the given order.
        colors: display name -> colour (``Rgba`` or 3-4 numbers in [0, 1])
            for every arm. The bodies its joints move take it; the bodies
            welded to the world (the base) keep the model's colours.
        reference: (T, 2n) desired states, drawn as a translucent arm in
            ``reference_color`` (alpha ~0.3) behind each arm; None for none.
        robot: the arm to draw (a :class:`~drake_arm.robot_model.RobotModel`,
            parsed once per copy, payloads included); None is the paper's arm.
        meshcat: a Meshcat to record into; None starts a private one on
            localhost. A given Meshcat keeps its other content (it goes into
            the HTML too), but its camera, background and recording are
            changed, and ``/drake/drake_arm_replay`` is replaced.
        spacing: m between the bases of neighbouring arms along x; None
            means side by side with room for a stretched arm,
            1.25 · :func:`~drake_arm.plotting.arm_reach` (2.5 m for the
            paper's arm). 0 overlaps all arms (the first nearest to the
            camera, one reference arm behind them all).
        frames_per_second: the animation's frame rate; longer logs are
            downsampled to at most one sample per frame.
        loop: replay the animation over and over (else play once and hold).
        legend: overlay a legend naming each arm's colour (plain HTML).
        end_effector: (body or frame, offset m) of a tracked point: each arm's
            trace of it over the whole run is drawn as a line in the arm's colour.
        target: (K, 3) m, an end-effector task's target path, drawn as a black
            line beside every arm (at its base's offset).

    Each copy is the model instance ``<arm name made safe>::<robot name>``
    (Meshcat path ``/drake/drake_arm_replay/<arm>/<robot>/<body>``); the
    reference copies are ``reference_<k>``. The camera looks at the x-z plane
    from -y (x to the right, z up), the paper's arm's plane, and frames every
    drawn geometry at every shown pose, for windows at least 4:3 wide; a
    spatial arm is seen from the front (drag to turn the view). The animation
    starts playing when the page is loaded; Meshcat's "Open Controls" panel
    holds the player (pause, scrub, speed).

    Returns:
        ``path`` as a Path.
    """
    path = Path(path)
    if robot is None:
        from drake_arm.resources import PAPER_ARM_URL

        robot = LoadRobotModel(PAPER_ARM_URL)
    elif not isinstance(robot, RobotModel):
        raise TypeError(f"robot must be a RobotModel or None, got {type(robot).__name__}")
    n = robot.num_joints
    t = np.asarray(t, dtype=float)
    if t.ndim != 1 or t.size < 1 or not np.all(np.isfinite(t)) or np.any(np.diff(t) <= 0):
        raise ValueError(
            f"t (shape {t.shape}) is not allowed: it must be a 1-D, finite, strictly "
            "increasing array of sample times in s"
        )
    if not arms:
        raise ValueError("arms is empty: give at least one arm to replay")
    angles = {name: _angles(f"arms[{name!r}]", x, t.size, n) for name, x in arms.items()}
    missing = [name for name in angles if name not in colors]
    if missing:
        raise ValueError(f"colors has no entry for the arms {missing}")
    arm_colors = {name: _as_rgba(name, colors[name]) for name in angles}
    reference_color = _as_rgba("reference", reference_color)
    reference_angles = None if reference is None else _angles("reference", reference, t.size, n)
    check_positive_finite("WriteReplayHtml", "frames_per_second", frames_per_second)
    if spacing is None:
        spacing = 1.25 * arm_reach(robot)
    if not math.isfinite(spacing) or spacing < 0:
        raise ValueError(f"spacing = {spacing!r} is not allowed: it must be finite and >= 0 m")

    builder = DiagramBuilder()
    plant, scene_graph = AddMultibodyPlant(MultibodyPlantConfig(time_step=0.0), builder)
    overlap = spacing == 0.0
    arm_bodies = moving_bodies(robot)  # recoloured; the base keeps the model's colours
    copies = []  # (model name, X_WB, colour, recoloured bodies) of every arm drawn
    positions = []  # (T, n) joint positions of each copy
    offsets = []  # x offset (m) of every arm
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
        copies.append((slug, RigidTransform([offset, depth, 0.0]), arm_colors[name], arm_bodies))
        positions.append(q)
        offsets.append(offset)
    if reference_angles is not None:
        ghost_offsets = [0.0] if overlap else list(offsets)
        behind = (len(angles) if overlap else 1) * _DEPTH_STEP
        for k, offset in enumerate(ghost_offsets):
            X_WB = RigidTransform([offset, behind, 0.0])
            copies.append((f"{_REFERENCE_MODEL}_{k}", X_WB, reference_color, robot.body_names()))
            positions.append(reference_angles)
    models = list(zip(_add_arms(plant, scene_graph, robot, copies), positions, strict=True))
    plant.Finalize()
    # Where each copy's joints sit in the plant's q, in the order of robot.joint_names.
    position_indices = [
        np.array([plant.GetJointByName(name, model).position_start() for name in robot.joint_names])
        for model, _ in models
    ]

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
    kept, kept_frames = replay_frames(t, frames_per_second)

    lines = []  # (name, (K, 3) points, colour) drawn still, beside each arm
    if end_effector is not None:
        body, point = end_effector
        for (name, q), offset in zip(angles.items(), offsets, strict=True):
            trace = robot.end_effector_positions(q, body, point) + [offset, 0.0, 0.0]
            lines.append((f"{_slug(name)}_trace", trace, arm_colors[name]))
    if target is not None:
        target = np.asarray(target, dtype=float).reshape(-1, 3)
        for k, offset in enumerate(sorted(set(offsets))):
            lines.append((f"target_{k}", target + [offset, 0.0, 0.0], _TARGET_COLOR))
    bounds = _scene_bounds(plant, scene_graph, plant_context, models, position_indices, kept)
    if lines:  # the camera frames the lines too
        points = np.vstack([line for _, line, _ in lines])
        low = np.minimum(np.array(bounds[0::2]), points.min(axis=0))
        high = np.maximum(np.array(bounds[1::2]), points.max(axis=0))
        bounds = (low[0], high[0], low[1], high[1], low[2], high[2])
    _frame_camera(meshcat, bounds)
    meshcat.SetProperty("/Background", "visible", False)  # white: the arms' true colours
    meshcat.SetProperty("/Axes", "visible", False)
    meshcat.SetProperty("/Grid", "visible", False)  # seen edge-on, it is only clutter

    # Publish the first pose live (it is the still scene of the HTML), then
    # record every kept sample without sending it to a browser.
    q_full = plant.GetPositions(plant_context).copy()

    def publish(k: int, frame: int) -> None:
        # Meshcat files a publish at time s under frame floor(s · fps): publish
        # mid-frame so that rounding cannot move a sample to a neighbour frame.
        context.SetTime((frame + 0.5) / frames_per_second)
        for indices, (_, q) in zip(position_indices, models, strict=True):
            q_full[indices] = q[k]
        plant.SetPositions(plant_context, q_full)
        diagram.ForcedPublish(context)

    publish(0, 0)
    meshcat.StartRecording(
        frames_per_second=frames_per_second, set_visualizations_while_recording=False
    )
    for k, frame in zip(kept, kept_frames, strict=True):
        publish(int(k), int(frame))
    meshcat.StopRecording()
    animation: MeshcatAnimation = meshcat.get_mutable_recording()
    animation.set_autoplay(True)
    animation.set_loop_mode(MeshcatAnimation.LoopMode.kLoopRepeat)
    animation.set_repetitions(_MAX_LOOP_REPETITIONS if loop else 1)
    meshcat.PublishRecording()

    meshcat.Delete(_PATHS)
    for name, points, color in lines:
        meshcat.SetLine(f"{_PATHS}/{name}", points.T, 2.0, color)

    page = meshcat.StaticHtml()
    if legend:
        entries = list(arm_colors.items())
        if reference_angles is not None:
            entries.append(("reference (translucent)", reference_color))
        if target is not None:
            entries.append(("target path (line)", _TARGET_COLOR))
        page = _insert_before_body_end(page, _legend_html(entries, float(t[-1] - t[0]), overlap))
    path.parent.mkdir(parents=True, exist_ok=True)
    return write_text_atomic(path, page)


_PATHS = "/drake/drake_arm_paths"  # Meshcat path of the still lines (traces, target)
_TARGET_COLOR = Rgba(0.0, 0.0, 0.0, 1.0)


def _insert_before_body_end(page: str, fragment: str) -> str:
    end = page.rfind("</body>")
    if end < 0:
        return page + fragment
    return page[:end] + fragment + page[end:]


def _frame_camera(meshcat: Meshcat, bounds) -> None:
    """Look along +y at the box ``bounds`` (x, y and z ranges) so all of it is in view."""
    xmin, xmax, ymin, ymax, zmin, zmax = bounds
    center = np.array([(xmin + xmax) / 2, (ymin + ymax) / 2, (zmin + zmax) / 2])
    half_height = 1.08 * max((zmax - zmin) / 2, (xmax - xmin) / 2 / _MIN_ASPECT)  # 8% margin
    # From the box's near face (y = ymin), which must fill no more than the view.
    distance = half_height / math.tan(math.radians(_CAMERA_FOV) / 2) + (ymax - ymin) / 2
    camera = Meshcat.PerspectiveCamera(
        fov=_CAMERA_FOV, aspect=_MIN_ASPECT, near=0.1, far=distance + 20.0 + (ymax - ymin), zoom=1.0
    )
    meshcat.SetCamera(camera)
    meshcat.SetCameraPose(center - [0.0, distance, 0.0], center)


def WriteTraceReplayHtml(
    path,
    traces: Sequence[Trace],
    *,
    robot: RobotModel | None = None,
    meshcat: Meshcat | None = None,
    **options,
) -> Path:
    """:func:`WriteReplayHtml` for :class:`~drake_arm.plotting.Trace` runs, in the plots' colours.

    ``robot`` is the arm of the traces (None: the paper's arm). Runs logged at
    different rates share one time base: the samples of the trace with the
    most samples, within the span every trace covers; the others are linearly
    interpolated onto it (:func:`resample_states`). The translucent reference
    arm follows that densest trace's ``x_ref``. Each arm is named by its
    trace and coloured as in :mod:`drake_arm.plotting`'s figures.
    ``options`` go to :func:`WriteReplayHtml` (``spacing``,
    ``frames_per_second``, ``loop``, ``legend``, ``reference_color``,
    ``end_effector``, ``target``).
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
        robot=robot,
        meshcat=meshcat,
        **options,
    )


# Where Drake's Graphviz text names a system by its id N (nowhere else: label lines such
# as "name=top s99" keep their text): the graph "digraph _N {", its clusters
# "subgraph clusterNdiagram {" / "subgraph clustersNin {", its nodes "sN [" / "sNin [",
# and the two ends of an edge "sN:y0:e -> sM:u0:w".
_GRAPH_LINE = re.compile(r"^(digraph _)(\d+)( \{\s*)$")
_CLUSTER_LINE = re.compile(r"^(subgraph clusters?)(\d+)([a-z]+ \{\s*)$")
_NODE_LINE = re.compile(r"^(s)(\d+)((?:in|out)? \[.*)$", re.DOTALL)
_EDGE_LINE = re.compile(r"^(s)(\d+)((?:in|out)?:\S* -> s)(\d+)((?:in|out)?:.*)$", re.DOTALL)


def _canonical_graphviz(text: str) -> str:
    """Graphviz text that depends on the diagram only. Drake names each system by its id,
    a count of the systems made so far in the process, and lists the connections in the
    order of the systems' addresses in memory: both differ between processes (a worker's
    picture and this process's, one run and the next). Here the ids are renumbered from 0
    in the order they first appear, where the text uses them as names only, and each
    block of consecutive edge lines ("a -> b") is sorted."""
    ids: dict[str, str] = {}

    def new(old: str) -> str:
        return ids.setdefault(old, str(len(ids)))

    lines = []
    for line in text.splitlines(keepends=True):
        for pattern in (_GRAPH_LINE, _CLUSTER_LINE, _NODE_LINE):
            match = pattern.match(line)
            if match:
                line = match.group(1) + new(match.group(2)) + match.group(3)
                break
        else:
            match = _EDGE_LINE.match(line)
            if match:
                head, tail = new(match.group(2)), new(match.group(4))
                line = "".join(
                    (match.group(1), head, match.group(3), tail, match.group(5))
                )
        lines.append(line)
    out, block = [], []
    for line in [*lines, ""]:
        if " -> " in line:
            block.append(line)
            continue
        out += sorted(block)
        block = []
        out.append(line)
    return "".join(out)


def WriteDiagramPicture(diagram, path, *, max_depth: int | None = None) -> Path:
    """Draw ``diagram.GetGraphvizString(max_depth)`` into ``path``, return the file written
    (``diagram`` may also be that Graphviz text, e.g. from a worker process).

    With Graphviz's ``dot`` on the PATH, ``path``'s suffix picks the format
    (``.svg`` or ``.png``; anything else gets ``.svg``) and that file is
    written. Without ``dot`` (or if it fails) the Graphviz text is saved as
    ``path`` with the suffix ``.dot`` instead, and that path is returned:
    render it later with ``dot -Tsvg file.dot -o file.svg``.
    """
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    text = diagram if isinstance(diagram, str) else diagram.GetGraphvizString(max_depth=max_depth)
    text = _canonical_graphviz(text)
    dot = shutil.which("dot")
    if dot is not None:
        if path.suffix not in (".svg", ".png"):
            path = path.with_suffix(".svg")
        try:
            with atomic_path(path) as temporary:
                result = subprocess.run(
                    [dot, f"-T{path.suffix[1:]}", "-o", str(temporary)],
                    input=text.encode(),
                    capture_output=True,
                    timeout=60,
                    check=False,
                )
                if result.returncode != 0 or not temporary.exists():
                    raise OSError(f"dot failed ({result.returncode})")  # the .dot text, below
            return path
        except OSError:
            pass
    return write_text_atomic(path.with_suffix(".dot"), text)


__all__ = [
    "REFERENCE_COLOR",
    "REPLAY_PREFIX",
    "WriteDiagramPicture",
    "WriteReplayHtml",
    "WriteTraceReplayHtml",
    "replay_frames",
    "resample_states",
]
