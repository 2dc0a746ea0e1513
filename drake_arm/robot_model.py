"""Any fixed-base arm from a URDF or SDF: parsed once by Drake, the source of everything else.

:class:`RobotModel` parses a model file with Drake's ``Parser`` into a
continuous ``MultibodyPlant`` and reads from that parse what the rest of the
package needs: the joints (names, order, type), their limits (URDF
``<limit lower upper velocity effort>``), damping, actuation and gravity.
The simulation plant (:meth:`RobotModel.AddToBuilder`) and the controllers'
CasADi model (:meth:`RobotModel.arm_model`, a :class:`GeneratedArmModel`)
are both derived from it, with the same payloads.

What it accepts: a fixed-base tree of revolute, prismatic and continuous
joints, every one actuated (a ``<transmission>`` per joint in URDF; without
one Drake creates no actuator). Welds are fine (merged into their parents by
the generated dynamics). A floating base, another joint type, an unactuated
joint, a mimic joint (a coupler constraint) or a file that does not parse is
a :class:`ModelError` naming the file and the joint.

A payload (:class:`Payload`) is a point mass welded to a named body at a
position in its frame: the plant and the controller's model can each carry
their own (model mismatch without rewriting XML).
"""

from __future__ import annotations

import collections
import dataclasses
import functools
import math
from pathlib import Path

import numpy as np
from pydrake.multibody.parsing import Parser
from pydrake.multibody.plant import AddMultibodyPlant, MultibodyPlant, MultibodyPlantConfig
from pydrake.multibody.tree import (
    JointIndex,
    RotationalInertia,
    SpatialInertia,
)
from pydrake.systems.framework import DiagramBuilder

from drake_arm.arm_model import ArmModel, JointLimits

SUPPORTED_JOINTS = ("revolute", "prismatic")  # Drake's type names; URDF continuous is revolute
# A continuous joint has no stop; the controllers bound it to one turn either way, as the
# paper bounds its arm's continuous joints (|θ| <= π, Sect. 4.1).
CONTINUOUS_POSITION_BOUND = math.pi  # rad


class ModelError(ValueError):
    """A model file that cannot be used; the message names the file and the joint or body."""


@dataclasses.dataclass(frozen=True)
class Payload:
    """A point mass fixed to a body of the arm (e.g. a tool or a carried load)."""

    body: str  # the body (URDF link) it is fixed to
    mass: float  # kg, > 0
    position: tuple[float, float, float] = (0.0, 0.0, 0.0)  # m, in the body's frame

    def __post_init__(self):
        if not isinstance(self.body, str) or not self.body:
            raise ValueError(f"Payload.body = {self.body!r} is not allowed: a body's name")
        if not (isinstance(self.mass, int | float) and math.isfinite(self.mass) and self.mass > 0):
            raise ValueError(f"Payload.mass = {self.mass!r} is not allowed: a number > 0 (kg)")
        position = tuple(float(p) for p in self.position)
        if len(position) != 3 or not all(math.isfinite(p) for p in position):
            raise ValueError(
                f"Payload.position = {self.position!r} is not allowed: 3 finite numbers (m)"
            )
        object.__setattr__(self, "position", position)


def _package_name(package_xml: Path) -> str | None:
    import xml.etree.ElementTree as ElementTree

    try:
        name = ElementTree.parse(package_xml).getroot().findtext("name")
    except (OSError, ElementTree.ParseError):
        return None
    return name.strip() if name else None


def _package_map_setup(parser: Parser, model_path: Path | None) -> None:
    """Packages for ``package://`` URIs (meshes, included files): drake_arm's own, every
    ``package.xml`` in the model file's folder and the folders above it (where a ROS
    package keeps it: ``my_arm/package.xml`` with ``my_arm/urdf/my_arm.urdf``), and
    ROS_PACKAGE_PATH."""
    from drake_arm.resources import AddDrakeArmPackage

    package_map = parser.package_map()
    AddDrakeArmPackage(package_map)
    if model_path is not None:
        for folder in Path(model_path).resolve().parents:
            package_xml = folder / "package.xml"
            if package_xml.is_file():
                name = _package_name(package_xml)
                if name and not package_map.Contains(name):
                    package_map.AddPackageXml(str(package_xml))
    package_map.PopulateFromRosPackagePath()


class RobotModel:
    """A fixed-base arm parsed by Drake; see the module docstring.

    ``source`` is a file path or a ``package://drake_arm/...`` URI; or give
    ``text`` (URDF/SDF contents, ``file_type`` "urdf" or "sdf") with
    ``source`` naming it in messages. ``gravity`` (m/s², along −z) replaces
    Drake's default 9.81. Use :func:`LoadRobotModel` to share one parse
    between callers.
    """

    def __init__(
        self,
        source: str | Path,
        *,
        text: str | None = None,
        file_type: str = "urdf",
        payloads: tuple[Payload, ...] = (),
        gravity: float | None = None,
    ):
        if gravity is not None and not (
            isinstance(gravity, int | float) and math.isfinite(gravity)
        ):
            raise ValueError(f"gravity = {gravity!r} is not allowed: a finite number (m/s²)")
        self._gravity_override = None if gravity is None else float(gravity)
        self._source = str(source)
        self._text = text
        self._file_type = file_type
        self._payloads = tuple(payloads)
        for payload in self._payloads:
            if not isinstance(payload, Payload):
                raise TypeError(f"payloads must be Payloads, got {type(payload).__name__}")
        if text is None:
            from drake_arm.resources import ResolveModelPath

            try:
                self._path = ResolveModelPath(self._source)
            except (FileNotFoundError, ValueError) as error:
                raise ModelError(str(error)) from None
        else:
            self._path = None
        self._plant = MultibodyPlant(0.0)
        self._positions_cache: collections.OrderedDict = collections.OrderedDict()
        self._instance = self._parse_into(self._plant)
        self._plant.Finalize()
        self._describe()

    # -- parsing ---------------------------------------------------------------------------

    def _parse_into(self, plant: MultibodyPlant, model_name: str | None = None):
        """Parse the file into ``plant`` (not finalized) with payloads; the model instance."""
        parser = Parser(plant, model_name) if model_name else Parser(plant)
        _package_map_setup(parser, self._path)
        try:
            if self._text is None:
                instances = parser.AddModels(str(self._path))
            else:
                instances = parser.AddModelsFromString(self._text, self._file_type)
        except Exception as error:  # Drake raises RuntimeError with the parser's message
            first = " ".join(str(error).split())[:300]
            raise ModelError(f"{self._source}: Drake cannot parse it: {first}") from None
        if len(instances) != 1:
            raise ModelError(
                f"{self._source}: it holds {len(instances)} models; give one arm per file"
            )
        (instance,) = instances
        if self._gravity_override is not None:
            plant.mutable_gravity_field().set_gravity_vector([0.0, 0.0, -self._gravity_override])
        for i, payload in enumerate(self._payloads):
            if not plant.HasBodyNamed(payload.body, instance):
                names = [plant.get_body(b).name() for b in plant.GetBodyIndices(instance)]
                raise ModelError(
                    f"{self._source}: payloads[{i}].body = {payload.body!r} is not a body of "
                    f"the model; its bodies are {', '.join(names)}"
                )
            parent = plant.GetBodyByName(payload.body, instance)
            body = plant.AddRigidBody(
                f"payload_{i}_on_{payload.body}",
                instance,
                # A point mass: zero rotational inertia about its centre of mass.
                SpatialInertia.MakeFromCentralInertia(
                    payload.mass, np.array(payload.position), RotationalInertia(0.0, 0.0, 0.0)
                ),
            )
            plant.WeldFrames(parent.body_frame(), body.body_frame())
        # The URDF's effort limit is the motors' rating, which the controllers enforce and
        # the metrics audit; Drake would also clip the actuation to it silently, hiding a
        # controller's violation or a disturbance added on top: the plant applies what it
        # is given. (Before Finalize, GetJointActuatorIndices(instance) is empty: walk all;
        # the indices, not range(num_actuators()), as another arm's may have been removed.)
        self._effort_limits = {}
        for a in plant.GetJointActuatorIndices():
            actuator = plant.get_mutable_joint_actuator(a)
            if actuator.model_instance() == instance:
                self._effort_limits[actuator.joint().name()] = actuator.effort_limit()
                actuator.set_effort_limit(math.inf)
        return instance

    def _describe(self) -> None:
        plant, instance = self._plant, self._instance
        if plant.num_constraints() > 0:
            raise ModelError(
                f"{self._source}: it has {plant.num_constraints()} constraint(s) (a mimic joint "
                "becomes a coupler constraint), which continuous-time dynamics cannot take"
            )
        floating = plant.GetFloatingBaseBodies()
        if floating:
            names = ", ".join(plant.get_body(b).name() for b in sorted(floating))
            raise ModelError(
                f"{self._source}: body {names} is floating (not welded to the world); drake-arm "
                "takes fixed-base arms: weld the base link to 'world'"
            )
        joints = []
        for j in range(plant.num_joints()):
            joint = plant.get_joint(JointIndex(j))
            if joint.num_velocities() == 0:
                continue  # a weld
            if joint.type_name() not in SUPPORTED_JOINTS or joint.num_velocities() != 1:
                raise ModelError(
                    f"{self._source}: joint {joint.name()!r} is a {joint.type_name()} joint; "
                    "drake-arm takes revolute, continuous and prismatic joints"
                )
            joints.append(joint)
        joints.sort(key=lambda joint: joint.velocity_start())
        if not joints:
            raise ModelError(f"{self._source}: it has no movable joint")
        actuated = {}
        for a in plant.GetJointActuatorIndices(instance):
            actuator = plant.get_joint_actuator(a)
            actuated[actuator.joint().name()] = actuator
        for joint in joints:
            if joint.name() not in actuated:
                raise ModelError(
                    f"{self._source}: joint {joint.name()!r} has no actuator (in URDF, give it "
                    "a <transmission>); drake-arm takes fully actuated arms"
                )
        self._joints = tuple(joints)
        self._joint_names = tuple(joint.name() for joint in joints)
        self._continuous = tuple(
            joint.type_name() == "revolute"
            and np.isinf(joint.position_lower_limits()[0])
            and np.isinf(joint.position_upper_limits()[0])
            for joint in joints
        )
        lower = np.array([joint.position_lower_limits()[0] for joint in joints])
        upper = np.array([joint.position_upper_limits()[0] for joint in joints])
        velocity = np.array(
            [
                min(-joint.velocity_lower_limits()[0], joint.velocity_upper_limits()[0])
                for joint in joints
            ]
        )
        effort = np.array([self._effort_limits[joint.name()] for joint in joints])
        self._urdf_limits = (lower, upper, velocity, effort)
        self._damping = np.array([joint.default_damping_vector()[0] for joint in joints])
        self._gravity = np.array(plant.gravity_field().gravity_vector())
        # The actuation order (what the plant's actuation port takes) must be the joints'
        # order (q, v): u_i drives joint i. Drake numbers actuators in declaration order.
        B = plant.MakeActuationMatrix()
        if not np.array_equal(B, np.eye(len(joints))):
            order = [
                plant.get_joint_actuator(a).joint().name()
                for a in plant.GetJointActuatorIndices(instance)
            ]
            raise ModelError(
                f"{self._source}: its actuators ({', '.join(order)}) are not declared in the "
                f"order of the joints ({', '.join(self._joint_names)}); reorder the "
                "<transmission> elements"
            )

    # -- description -----------------------------------------------------------------------

    @property
    def source(self) -> str:
        """The model as given (a path or a package:// URI, or the name of a text)."""
        return self._source

    @property
    def path(self) -> Path | None:
        """The resolved model file, or None for a model parsed from text."""
        return self._path

    @property
    def name(self) -> str:
        """The model's name (the URDF ``robot name``)."""
        return self._plant.GetModelInstanceName(self._instance)

    @property
    def payloads(self) -> tuple[Payload, ...]:
        return self._payloads

    @property
    def plant(self) -> MultibodyPlant:
        """The parse: a finalized continuous MultibodyPlant holding only this arm."""
        return self._plant

    @property
    def model_instance(self):
        return self._instance

    @property
    def joint_names(self) -> tuple[str, ...]:
        """The joints, in the order of q, v and u."""
        return self._joint_names

    @property
    def num_joints(self) -> int:
        return len(self._joint_names)

    @property
    def continuous_joints(self) -> tuple[bool, ...]:
        """Per joint: True for a revolute joint without position limits (URDF continuous)."""
        return self._continuous

    @property
    def damping(self) -> np.ndarray:
        """Joint damping d_i (N·m·s/rad or N·s/m): Drake applies −d_i·v_i."""
        return self._damping.copy()

    @property
    def gravity(self) -> np.ndarray:
        """The gravity vector in the world frame, m/s²."""
        return self._gravity.copy()

    @property
    def urdf_limits(self) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
        """(lower, upper, velocity, effort) as written in the file (inf where none)."""
        return tuple(a.copy() for a in self._urdf_limits)

    @property
    def limits(self) -> JointLimits:
        """The controllers' default limits: the file's, with ±π for continuous joints.

        Raises a :class:`ModelError` naming the joint when a velocity or effort
        limit is missing (a controller needs both; give them in the scenario).
        """
        lower, upper, velocity, effort = self.urdf_limits
        for name, values, tag in (("velocity", velocity, "velocity"), ("effort", effort, "effort")):
            for joint, value in zip(self._joint_names, values, strict=True):
                if not (math.isfinite(value) and value > 0):
                    raise ModelError(
                        f"{self._source}: joint {joint!r} has no {name} limit (URDF <limit "
                        f"{tag}=...>); give controller.{_LIMIT_FIELDS[name]} in the scenario"
                    )
        bound = CONTINUOUS_POSITION_BOUND
        lower = np.where(self._continuous, -bound, lower)
        upper = np.where(self._continuous, bound, upper)
        return JointLimits(tuple(lower), tuple(upper), tuple(velocity), tuple(effort))

    def body_names(self) -> tuple[str, ...]:
        """The arm's bodies (URDF links), world excluded."""
        return tuple(
            self._plant.get_body(b).name() for b in self._plant.GetBodyIndices(self._instance)
        )

    @property
    def end_effector_body(self) -> str:
        """The body moved by the last joint (the default frame of end-effector plots)."""
        return self._joints[-1].child_body().name()

    @property
    def key(self) -> tuple:
        """Equal for models with the same file contents and payloads (compiled-code caches)."""
        import hashlib

        if self._text is not None:
            contents = self._text.encode()
        else:
            contents = self._path.read_bytes()
        digest = hashlib.sha256(contents).hexdigest()
        return ("robot", digest, self._payloads, self._gravity_override)

    # -- derived systems -------------------------------------------------------------------

    def AddToPlant(self, plant: MultibodyPlant, model_name: str | None = None):
        """Parse this arm (with its payloads) into ``plant`` (not finalized); the instance."""
        return self._parse_into(plant, model_name)

    def AddToBuilder(
        self,
        builder: DiagramBuilder,
        *,
        time_step: float = 0.0,
        model_name: str | None = None,
    ):
        """Add this arm as a finalized MultibodyPlant with a SceneGraph; (plant, scene_graph,
        model instance). Continuous (``time_step = 0``) by default; the actuators apply any
        torque (the URDF's effort limit is the controllers' to enforce)."""
        if not (isinstance(time_step, int | float) and math.isfinite(time_step) and time_step >= 0):
            raise ValueError(f"time_step = {time_step!r} is not allowed: finite and >= 0 (s)")
        plant, scene_graph = AddMultibodyPlant(MultibodyPlantConfig(time_step=time_step), builder)
        instance = self._parse_into(plant, model_name)
        plant.Finalize()
        return plant, scene_graph, instance

    def with_payloads(self, payloads) -> RobotModel:
        """The same file with other payloads (a new parse)."""
        return RobotModel(
            self._source,
            text=self._text,
            file_type=self._file_type,
            payloads=tuple(payloads),
            gravity=self._gravity_override,
        )

    def arm_model(self) -> GeneratedArmModel:
        """The controllers' model of this arm, generated as CasADi expressions (cached)."""
        if getattr(self, "_arm_model", None) is None:
            self._arm_model = GeneratedArmModel(self)
        return self._arm_model

    def end_effector_positions(self, q: np.ndarray, body: str | None = None, offset=(0, 0, 0)):
        """World positions (K, 3) of a point fixed in ``body`` (a body or a frame; default:
        the end-effector body) for joint positions q (K, n), m.

        Drake's ``CalcPointsPositions`` at each row of q. The answers for the last few
        (body, offset, q) asked are kept (by the exact bytes of q): the figures of one
        comparison and its replay ask for the same runs' paths again; a repeat gets a
        copy of the same numbers without the kinematics.
        """
        frame_name = body or self.end_effector_body
        q = np.ascontiguousarray(np.atleast_2d(np.asarray(q, dtype=float)))
        offset = np.asarray(offset, dtype=float).reshape(3, 1)
        key = (frame_name, offset.tobytes(), q.shape, q.tobytes())
        cached = self._positions_cache.get(key)
        if cached is not None:
            self._positions_cache.move_to_end(key)
            return cached.copy()
        plant = self._plant
        context = plant.CreateDefaultContext()
        frame = plant.GetFrameByName(frame_name, self._instance)
        world = plant.world_frame()
        points = np.empty((q.shape[0], 3))
        # The parse holds this arm alone: its positions are the plant's, set in one call.
        if q.shape[1] == plant.num_positions():
            set_positions = functools.partial(plant.SetPositions, context)
        else:  # the wrong width: Drake's message names the model instance
            set_positions = functools.partial(plant.SetPositions, context, self._instance)
        for k, q_k in enumerate(q):
            set_positions(q_k)
            points[k] = plant.CalcPointsPositions(context, frame, offset, world).ravel()
        self._positions_cache[key] = points.copy()
        while len(self._positions_cache) > _POSITIONS_CACHE_SIZE:
            self._positions_cache.popitem(last=False)
        return points

    def __repr__(self) -> str:
        return f"RobotModel({self._source!r}, joints={self._joint_names})"


_LIMIT_FIELDS = {"velocity": "velocity_limit", "effort": "torque_limit"}
# Answers of RobotModel.end_effector_positions kept per model (each some 100 kB for a run
# of 5000 samples): a comparison's figures and replay ask for fewer paths than this.
_POSITIONS_CACHE_SIZE = 16


@functools.lru_cache(maxsize=32)
def _cached_model(source: str, mtime: float, payloads: tuple, gravity) -> RobotModel:
    return RobotModel(source, payloads=payloads, gravity=gravity)


def LoadRobotModel(source: str | Path, *, payloads=(), gravity: float | None = None) -> RobotModel:
    """A :class:`RobotModel` of ``source`` (a path or ``package://drake_arm/...``), shared by
    callers: parsed once per file (and modification time), payloads and gravity."""
    from drake_arm.resources import ResolveModelPath

    try:
        path = ResolveModelPath(str(source))
    except (FileNotFoundError, ValueError) as error:
        raise ModelError(str(error)) from None
    return _cached_model(str(source), path.stat().st_mtime, tuple(payloads), gravity)


class GeneratedArmModel(ArmModel):
    """An :class:`~drake_arm.arm_model.ArmModel` generated from a :class:`RobotModel`'s parse.

    Forward dynamics (joint damping and reflected inertia included) and inverse
    dynamics as CasADi expressions (:mod:`drake_arm.casadi_dynamics`), the same
    numbers as Drake's MultibodyPlant.
    """

    def __init__(self, robot: RobotModel):
        import casadi as ca

        from drake_arm.casadi_dynamics import CasadiDynamics

        self._robot = robot
        self._dynamics = CasadiDynamics(robot.plant, robot.model_instance)
        n = robot.num_joints
        q, v, a = (ca.SX.sym(name, n) for name in ("q", "v", "a"))
        tau = self._dynamics.inverse_dynamics(q, v, a)
        self._inverse = ca.Function("inverse_dynamics", [q, v, a], [tau])
        self._inverse_maps: dict[int, _BufferedRows] = {}
        self._limits = None

    @property
    def robot(self) -> RobotModel:
        return self._robot

    @property
    def dynamics(self):
        """The :class:`~drake_arm.casadi_dynamics.CasadiDynamics` expressions."""
        return self._dynamics

    @property
    def joint_names(self) -> tuple[str, ...]:
        return self._robot.joint_names

    @property
    def limits(self) -> JointLimits:
        if self._limits is None:
            self._limits = self._robot.limits
        return self._limits

    @property
    def key(self) -> tuple:
        return ("generated", *self._robot.key)

    def forward_dynamics(self, x, u):
        return self._dynamics.forward_dynamics(x, u)

    def damping_rate(self, q) -> float:
        damping = self._robot.damping
        if not np.any(damping):
            return 0.0
        M = np.array(self._dynamics.mass_matrix_function(np.asarray(q, dtype=float)))
        return float(np.max(np.abs(np.linalg.eigvals(np.linalg.solve(M, np.diag(damping))))))

    @property
    def inverse_dynamics_function(self):
        """τ = ID(q, v, v̇) (n each) as the CasADi Function that ``inverse_dynamics`` maps
        over its rows (the NMPC's control step calls it inside its own Function)."""
        return self._inverse

    def inverse_dynamics(self, q, v, vdot) -> np.ndarray:
        q, v, vdot = (np.atleast_2d(np.asarray(a, dtype=float)) for a in (q, v, vdot))
        count = q.shape[0]
        evaluate = self._inverse_maps.get(count)
        if evaluate is None:
            evaluate = self._inverse_maps[count] = _BufferedRows(self._inverse.map(count))
        return evaluate(q, v, vdot)


class _BufferedRows:
    """A CasADi Function of (n × K) matrices called on (K, n) row arrays through
    ``Function.buffer()``: a row-major (K, n) array is the column-major (n, K) matrix, so
    the rows are copied into preallocated inputs and the output read back as rows, without
    the ~50 µs of converting numpy arrays to DM and back per call. Same Function, same
    numbers as calling it."""

    def __init__(self, function):
        self._function = function  # keeps the Function alive for the buffer
        self._inputs = [
            np.zeros((function.size2_in(i), function.size1_in(i))) for i in range(function.n_in())
        ]
        self._output = np.zeros((function.size2_out(0), function.size1_out(0)))
        self._buffer, self._evaluate = function.buffer()
        for i, array in enumerate(self._inputs):
            self._buffer.set_arg(i, memoryview(array))
        self._buffer.set_res(0, memoryview(self._output))

    def __call__(self, *rows) -> np.ndarray:
        for array, value in zip(self._inputs, rows, strict=True):
            array[...] = value
        self._evaluate()
        if self._buffer.ret() != 0:  # never seen for these SX maps; never read a stale answer
            raise RuntimeError(f"{self._function.name()} failed to evaluate")
        return self._output.copy()
