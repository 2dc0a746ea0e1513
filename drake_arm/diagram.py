"""The closed loop as a Drake diagram: arm + controller + reference + loggers.

:func:`BuildClosedLoop` adds one closed loop to a ``DiagramBuilder`` and
returns handles to its parts, so a script can wire more around it;
:func:`SimulateClosedLoop` builds one, runs it for the scenario's duration
and returns the logs as arrays (:class:`RunResult`).

Sampling and logging. Both controllers are zero-order holds: at each sample
t_k = k·dt their periodic update computes u_k from x(t_k), and the output
holds u_k on [t_k, t_{k+1}). All loggers publish every dt. Drake's simulator
runs a step's publish events *before* the discrete updates at the same time
(Simulator::AdvanceTo: updates at t_n, integrate to t_{n+1}, publish at
t_{n+1}), so the torque logged at t_{k+1} is u_k, the torque that acted on
[t_k, t_{k+1}); the sample at t_0 is the controller's initial (unused) hold.
:class:`RunResult` shifts the torque and solver statistics back by one
sample, so that row k of every array belongs to the instant t_k:
x(t_k), x_ref(t_k), and the u_k (with its solve's statistics) applied from t_k.
"""

from __future__ import annotations

import dataclasses
import functools
import math
import time
from collections.abc import Callable

import numpy as np
from pydrake.geometry import Meshcat, MeshcatVisualizer, SceneGraph
from pydrake.multibody.plant import MultibodyPlant
from pydrake.systems.analysis import (
    ApplySimulatorConfig,
    Simulator,
    SimulatorStatus,
)
from pydrake.systems.framework import (
    Diagram,
    DiagramBuilder,
    EventStatus,
    InputPort,
    LeafSystem,
    OutputPort,
    TriggerType,
)
from pydrake.systems.primitives import (
    Demultiplexer,
    LogVectorOutput,
    Multiplexer,
    VectorLogSink,
)
from pydrake.systems.rendering import MultibodyPositionToGeometryPose

from drake_arm.arm_model import ArmModel
from drake_arm.faults import MeasurementNoise, SensorDropout, TorqueDisturbance
from drake_arm.plant import TwoLinkArm
from drake_arm.references import JointReference, ReferenceSource
from drake_arm.scenario import (
    NmpcSpec,
    PidSpec,
    Scenario,
    check_reference_abort_angle,
    check_scenario,
)

# How a run that did not reach its duration stopped (RunResult.stopped_by): the arm's own
# behaviour ("abort_angle", "not_finite"), the user ("interrupted"), or the simulation's
# rules for a run that cannot progress ("wall_time", "min_step") and failures ("failed").
STOP_CAUSES = ("abort_angle", "not_finite", "interrupted", "wall_time", "min_step", "failed")
# Drake's message when error control wants a step below the integrator's minimum.
_MIN_STEP_MESSAGE = "Error control wants to select step smaller than minimum allowed"


class DrakeAssertionError(RuntimeError):
    """A check inside Drake failed (pydrake raises those as SystemExit, which would end the
    calling program): raised instead, with Drake's message."""


def _no_system_exit(function):
    """``function`` with Drake's failed asserts (SystemExit "Failure at ...") raised as a
    :class:`DrakeAssertionError`; any other SystemExit (sys.exit) passes through."""

    @functools.wraps(function)
    def wrapper(*args, **kwargs):
        try:
            return function(*args, **kwargs)
        except SystemExit as error:
            if not _is_drake_assertion(error):
                raise
            raise DrakeAssertionError(
                f"{function.__name__}: a check inside Drake failed: {error}"
            ) from None

    return wrapper


def _is_drake_assertion(error: SystemExit) -> bool:
    return isinstance(error.code, str) and error.code.startswith("Failure at ")


def pid_stat_names(num_joints: int) -> tuple[str, ...]:
    """The PID's `saturated` output, one per joint (1.0 = clipped): saturated_1, ..."""
    return tuple(f"saturated_{i + 1}" for i in range(num_joints))


@dataclasses.dataclass
class ClosedLoop:
    """Handles to one closed loop added to a builder by :func:`BuildClosedLoop`."""

    scenario: Scenario
    plant: LeafSystem  # the MultibodyPlant (or the paper arm's TwoLinkArm)
    scene_graph: SceneGraph | None  # the multibody plant's (or the visual one's), else None
    controller: LeafSystem  # NmpcController or PidController
    reference_source: ReferenceSource
    state_output_port: OutputPort  # x = [q; v] (2n), rad and rad/s
    torque_input_port: InputPort  # u = τ (n), N·m
    state_logger: VectorLogSink  # x at every sample
    reference_logger: VectorLogSink  # x_ref = [q_ref; v_ref] at every sample
    torque_logger: VectorLogSink  # the controller's output (see the module docstring)
    statistics_logger: VectorLogSink  # NMPC solver_statistics, or PID saturated + fault
    statistics_names: tuple[str, ...]  # the columns of statistics_logger
    # Fault systems of scenario.faults, None where that fault is off.
    torque_disturbance: TorqueDisturbance | None = None  # controller → plant torque
    measurement_noise: MeasurementNoise | None = None  # plant state → controller
    sensor_dropout: SensorDropout | None = None  # after the noise, → controller
    measured_state_port: OutputPort | None = None  # what the sensors give (after faults)
    # The scenario's estimator (between the sensors and the controller) and its loggers.
    estimator: LeafSystem | None = None  # ExtendedKalmanFilter
    estimate_logger: VectorLogSink | None = None  # x̂ (2n) at every sample
    disturbance_logger: VectorLogSink | None = None  # d̂ (n) at every sample
    variance_logger: VectorLogSink | None = None  # diag P (2n or 3n) at every sample
    mass_logger: VectorLogSink | None = None  # m̂ (1, kg) at every sample

    @property
    def controller_kind(self) -> str:
        """``"nmpc"`` or ``"pid"``."""
        return self.scenario.controller.kind

    def SetInitialState(self, root_context, x0) -> None:
        """Set the arm's state x0 = [q; v] in the diagram's context."""
        x0 = np.asarray(x0, dtype=float)
        plant_context = self.plant.GetMyMutableContextFromRoot(root_context)
        if isinstance(self.plant, MultibodyPlant):
            self.plant.SetPositionsAndVelocities(plant_context, x0)
        else:
            plant_context.SetContinuousState(x0)


def _add_plant(builder: DiagramBuilder, scenario: Scenario):
    if scenario.plant == "multibody":
        # The controller's model may differ (faults.plant_arm, faults.plant_payloads).
        plant, scene_graph, instance = scenario.plant_robot.AddToBuilder(builder)
        plant.set_name("arm")
        return (
            plant,
            scene_graph,
            plant.get_state_output_port(instance),
            plant.get_actuation_input_port(instance),
        )
    plant = builder.AddSystem(TwoLinkArm(scenario.plant_params, coriolis=scenario.plant))
    plant.set_name("arm")
    return plant, None, plant.get_output_port_state(), plant.get_input_port_torque()


def _add_visual_arm(builder: DiagramBuilder, state_output_port: OutputPort, robot) -> SceneGraph:
    """Geometry for a hand-written (Lagrangian) arm: the model's shapes posed from its state."""
    scene_graph = builder.AddSystem(SceneGraph())
    scene_graph.set_name("scene_graph")
    visual_plant = MultibodyPlant(0.0)
    visual_plant.RegisterAsSourceForSceneGraph(scene_graph)
    robot.AddToPlant(visual_plant)
    visual_plant.Finalize()
    to_pose = builder.AddSystem(
        MultibodyPositionToGeometryPose(visual_plant, input_multibody_state=True)
    )
    to_pose.set_name("state_to_pose")
    builder.Connect(state_output_port, to_pose.get_input_port())
    builder.Connect(
        to_pose.get_output_port(), scene_graph.get_source_pose_port(visual_plant.get_source_id())
    )
    return scene_graph


def _add_controller(
    builder: DiagramBuilder,
    scenario: Scenario,
    reference: JointReference,
    model: ArmModel | None,
    controller: LeafSystem | None,
):
    """The controller (the scenario's, or ``controller``) and the reference source that
    feeds it, both added to builder."""
    from drake_arm.controllers.nmpc import STAT_NAMES, NmpcController
    from drake_arm.controllers.pid import FAULT_NAMES, PidController

    spec = scenario.controller
    if controller is None:
        config = scenario.controller_config()
        if isinstance(spec, NmpcSpec):
            model = scenario.controller_model() if model is None else model
            # An end-effector cost (EndEffectorPath tracking: cost) reads its targets p*(t).
            target = reference.target_positions if config.tracks_end_effector else None
            controller = NmpcController(config, model, end_effector_target=target)
        elif isinstance(spec, PidSpec):
            controller = PidController(config)
        else:  # Scenario.__post_init__ rules this out
            raise TypeError(f"unknown controller spec {type(spec).__name__}")
    else:
        _check_given_controller(controller, scenario)
    builder.AddSystem(controller)
    if isinstance(controller, NmpcController):
        config = controller.config
        source = builder.AddSystem(
            ReferenceSource(reference, horizon_steps=config.horizon, step=config.h)
        )
        builder.Connect(
            source.get_output_port_preview(), controller.GetInputPort("reference_preview")
        )
        statistics_port = controller.GetOutputPort("solver_statistics")
        names = tuple(STAT_NAMES)
    else:
        source = builder.AddSystem(ReferenceSource(reference))
        builder.Connect(
            source.get_output_port_desired_state(), controller.GetInputPort("desired_state")
        )
        saturated = pid_stat_names(scenario.num_joints)
        # One statistics vector: [saturated (n), fault (FAULT_NAMES)].
        mux = builder.AddSystem(Multiplexer([len(saturated), len(FAULT_NAMES)]))
        mux.set_name("pid_statistics")
        builder.Connect(controller.GetOutputPort("saturated"), mux.get_input_port(0))
        builder.Connect(controller.GetOutputPort("fault"), mux.get_input_port(1))
        statistics_port = mux.get_output_port(0)
        names = (*saturated, *FAULT_NAMES)
    controller.set_name(f"{spec.kind}_controller")
    source.set_name("reference")
    return controller, source, statistics_port, names


def _check_given_controller(controller, scenario: Scenario) -> None:
    """A controller handed to BuildClosedLoop must be the scenario's kind, rate and size."""
    from drake_arm.controllers.nmpc import NmpcController
    from drake_arm.controllers.pid import PidController

    kind = {NmpcController: "nmpc", PidController: "pid"}.get(type(controller))
    if kind is None:
        raise TypeError(
            f"controller must be an NmpcController or a PidController, got "
            f"{type(controller).__name__}"
        )
    config = controller.config
    if kind != scenario.controller.kind or config.dt != scenario.dt:
        raise ValueError(
            f"controller is a {kind} at dt = {config.dt!r} s; the scenario's controller is a "
            f"{scenario.controller.kind} at dt = {scenario.dt!r} s (its loggers sample at dt)"
        )
    if config.num_joints != scenario.num_joints:
        raise ValueError(
            f"controller has {config.num_joints} joints; the model ({scenario.model_label}) "
            f"has {scenario.num_joints}"
        )


@_no_system_exit
def BuildClosedLoop(
    *,
    scenario: Scenario,
    builder: DiagramBuilder,
    meshcat: Meshcat | None = None,
    reference: JointReference | None = None,
    controller_model: ArmModel | None = None,
    controller: LeafSystem | None = None,
) -> ClosedLoop:
    """Add the scenario's arm, controller, reference and loggers to ``builder``.

    ``controller`` replaces the controller the scenario describes by one built
    by hand (an ``NmpcController`` or ``PidController`` of the scenario's kind,
    dt and number of joints; e.g. with a backend of your own): the builder adds
    and wires it like the scenario's.

    ``reference`` replaces the scenario's sinusoids by any
    :class:`~drake_arm.references.JointReference` (e.g. a
    ``TrajectoryReference`` of a ``PiecewisePolynomial``); it must stay inside
    the position bounds over the scenario's duration. ``controller_model``
    replaces the NMPC's prediction model (default: the scenario's, generated
    from its model file). With ``meshcat``, the arm is drawn there as it
    moves (for the Lagrangian plant through the URDF's geometry posed from
    its state). All loggers publish every ``dt``.
    """
    if not isinstance(scenario, Scenario):
        raise TypeError(f"scenario must be a Scenario, got {type(scenario).__name__}")
    check_scenario(scenario)  # again: it may have been changed since it was built
    limits = scenario.limits
    if reference is None:
        reference = scenario.joint_reference()
    else:
        if reference.num_joints != scenario.num_joints:
            raise ValueError(
                f"reference has {reference.num_joints} joints; the model "
                f"({scenario.model_label}) has {scenario.num_joints}"
            )
        reference.check_within(
            t_end=scenario.duration, lower=limits.position_lower, upper=limits.position_upper
        )
        check_reference_abort_angle(
            reference, scenario.abort_angle, scenario.duration, "BuildClosedLoop's reference"
        )
    plant, scene_graph, state_port, torque_port = _add_plant(builder, scenario)
    controller, source, statistics_port, names = _add_controller(
        builder, scenario, reference, controller_model, controller
    )
    faults = _add_faults(builder, scenario, state_port, controller.GetOutputPort("control"))
    estimated = faults["measured_state_port"]
    estimator = _add_estimator(builder, scenario, estimated, controller.GetOutputPort("control"))
    if estimator is not None:
        estimated = estimator.get_output_port_estimated_state()
        if getattr(controller.config, "disturbance_input", False):  # offset-free NMPC
            builder.Connect(
                estimator.get_output_port_disturbance(), controller.GetInputPort("disturbance")
            )
        if getattr(controller.config, "payload_input", False):  # adaptive NMPC
            builder.Connect(
                estimator.get_output_port_payload_mass(), controller.GetInputPort("payload_mass")
            )
    builder.Connect(estimated, controller.GetInputPort("estimated_state"))
    builder.Connect(faults.pop("applied_torque_port"), torque_port)

    if meshcat is not None:
        if scene_graph is None:
            scene_graph = _add_visual_arm(builder, state_port, scenario.plant_robot)
        MeshcatVisualizer.AddToBuilder(builder, scene_graph, meshcat)

    dt = scenario.dt

    def log(port, name):
        logger = LogVectorOutput(port, builder, publish_period=dt)
        logger.set_name(name)
        return logger

    return ClosedLoop(
        scenario=scenario,
        plant=plant,
        scene_graph=scene_graph,
        controller=controller,
        reference_source=source,
        state_output_port=state_port,
        torque_input_port=torque_port,
        state_logger=log(state_port, "state_logger"),
        reference_logger=log(source.get_output_port_desired_state(), "reference_logger"),
        torque_logger=log(controller.GetOutputPort("control"), "torque_logger"),
        statistics_logger=log(statistics_port, "statistics_logger"),
        statistics_names=names,
        estimator=estimator,
        estimate_logger=None if estimator is None else log(estimated, "estimate_logger"),
        disturbance_logger=None
        if estimator is None
        else log(estimator.get_output_port_disturbance(), "disturbance_logger"),
        variance_logger=None
        if estimator is None
        else log(estimator.get_output_port_variance(), "variance_logger"),
        mass_logger=None
        if estimator is None
        else log(estimator.get_output_port_payload_mass(), "mass_logger"),
        **faults,
    )


def _add_estimator(builder: DiagramBuilder, scenario: Scenario, measured_port, control_port):
    """The scenario's ExtendedKalmanFilter on the sensors' port (None without one)."""
    config = scenario.estimator_config()
    if config is None:
        return None
    from drake_arm.arm_model import PayloadArmModel
    from drake_arm.estimators import ExtendedKalmanFilter

    payload_model = scenario.estimator.payload_model(scenario.robot)
    model = scenario.controller_model()
    if isinstance(model, PayloadArmModel):  # the adaptive NMPC's: the filter's base arm
        model = model.base
    estimator = builder.AddSystem(ExtendedKalmanFilter(config, model, payload_model))
    estimator.set_name("estimator")
    if config.measurement == "position":  # encoders: q of the measured [q; v]
        n = scenario.num_joints
        split = builder.AddSystem(Demultiplexer([n, n]))
        split.set_name("encoders")
        builder.Connect(measured_port, split.get_input_port(0))
        measured_port = split.get_output_port(0)
    builder.Connect(measured_port, estimator.get_input_port_measurement())
    builder.Connect(control_port, estimator.get_input_port_control())
    return estimator


def _add_faults(builder: DiagramBuilder, scenario: Scenario, state_port, control_port) -> dict:
    """The fault systems of ``scenario.faults`` on the loop's two wires.

    Returns the ports to close the loop with (``measured_state_port`` for the
    controller, ``applied_torque_port`` for the plant) and the systems added.
    With no faults both ports are the originals and nothing is added.
    """
    spec = scenario.faults
    n = scenario.num_joints
    added = dict(torque_disturbance=None, measurement_noise=None, sensor_dropout=None)
    measured = state_port
    if any(spec.noise_std):
        period = scenario.dt if spec.noise_period is None else spec.noise_period
        std = spec.noise_std * (2 * n) if len(spec.noise_std) == 1 else spec.noise_std
        noise = builder.AddSystem(MeasurementNoise(tuple(std), seed=scenario.seed, period=period))
        noise.set_name("measurement_noise")
        builder.Connect(measured, noise.get_input_port_state())
        measured = noise.get_output_port_estimated_state()
        added["measurement_noise"] = noise
    if spec.sensor_dropouts:
        dropout = builder.AddSystem(
            SensorDropout(
                [tuple(interval) for interval in spec.sensor_dropouts],
                num_states=state_port.size(),
            )
        )
        dropout.set_name("sensor_dropout")
        builder.Connect(measured, dropout.get_input_port_state())
        measured = dropout.get_output_port_estimated_state()
        added["sensor_dropout"] = dropout
    applied = control_port
    if spec.torque_pulses:
        disturbance = builder.AddSystem(
            TorqueDisturbance([pulse.to_pulse(n) for pulse in spec.torque_pulses], num_joints=n)
        )
        disturbance.set_name("torque_disturbance")
        builder.Connect(control_port, disturbance.get_input_port_control())
        applied = disturbance.get_output_port_torque()
        added["torque_disturbance"] = disturbance
    return dict(measured_state_port=measured, applied_torque_port=applied, **added)


@dataclasses.dataclass(eq=False)
class RunResult:
    """The logs of one closed-loop run, row k at the sample t_k = k·dt.

    ``u[k]`` is the torque held on [t_k, t_{k+1}) and ``stats[k]`` the
    statistics of the solve that produced it (module docstring). A run that
    stopped early has fewer rows and says why in ``stopped_reason``.
    """

    scenario: Scenario
    t: np.ndarray  # (K,), s
    x: np.ndarray  # (K, 2n), rad and rad/s
    x_ref: np.ndarray  # (K, 2n), rad and rad/s
    u: np.ndarray  # (K, n), N·m
    stats: np.ndarray  # (K, len(stat_names)), deterministic
    stat_names: tuple[str, ...]
    wall_time: float  # s, Simulator.Initialize + AdvanceTo
    final_time: float  # s, the simulated time reached
    stopped_reason: str | None  # None when the run reached its duration
    diagram: Diagram | None = None
    # s, the first time the state was outside the controller's bounds (|θ_i| <= angle_limit,
    # |θ̇_i| <= velocity_limit), to the integrator's step; None if it never was.
    left_bounds_time: float | None = None
    left_bounds: str | None = None  # which bound, e.g. "|θ1| = 3.2 rad > 3.142 rad"
    # s, the NMPC's wall-clock times per sample (K, len(timing_names)): solve_time, step_time
    # (nmpc.TIMING_NAMES); machine-dependent, so kept apart from the deterministic logs.
    timing: np.ndarray = dataclasses.field(default_factory=lambda: np.zeros((0, 0)))
    timing_names: tuple[str, ...] = ()
    # The estimator's logs (K rows; 0 columns without an estimator): x̂ (2n), the
    # disturbance d̂ (n, N·m) and the diagonal of its covariance P (2n or 3n).
    x_hat: np.ndarray = dataclasses.field(default_factory=lambda: np.zeros((0, 0)))
    d_hat: np.ndarray = dataclasses.field(default_factory=lambda: np.zeros((0, 0)))
    variance: np.ndarray = dataclasses.field(default_factory=lambda: np.zeros((0, 0)))
    mass_hat: np.ndarray = dataclasses.field(default_factory=lambda: np.zeros(0))  # kg (K,)
    # Why it stopped early, one of STOP_CAUSES ("wall_time", "min_step", ...); None if it
    # reached its duration.
    stopped_by: str | None = None
    # The reference the run tracked (the scenario's, or the one given to SimulateClosedLoop).
    reference: JointReference | None = None

    @property
    def has_estimator(self) -> bool:
        return self.x_hat.size > 0

    @property
    def name(self) -> str:
        return self.scenario.name

    @property
    def controller(self) -> str:
        """``"nmpc"`` or ``"pid"``."""
        return self.scenario.controller.kind

    @property
    def dt(self) -> float:
        return self.scenario.dt

    @property
    def completed(self) -> bool:
        return self.stopped_reason is None

    def stat(self, name: str) -> np.ndarray:
        """One column of ``stats`` or of ``timing`` by its name (e.g. ``"solve_time"``)."""
        if name in self.stat_names:
            return self.stats[:, self.stat_names.index(name)]
        if name in self.timing_names:
            return self.timing[:, self.timing_names.index(name)]
        have = ", ".join((*self.stat_names, *self.timing_names))
        raise KeyError(f"no statistic {name!r}; have {have}")

    def save_timing_csv(self, path) -> None:
        """Write the wall-clock times per sample (t, solve_time, step_time) as CSV."""
        columns = ["t", *self.timing_names]
        table = np.column_stack([self.t, self.timing])
        _save_table(path, table, columns)

    def save_npz(self, path) -> None:
        """Write the time series (t, x, x_ref, u, stats, stat_names; with an estimator
        also x_hat, d_hat, variance) to a .npz file."""
        from drake_arm.outputs import atomic_path

        estimates = (
            dict(x_hat=self.x_hat, d_hat=self.d_hat, variance=self.variance, mass_hat=self.mass_hat)
            if self.has_estimator
            else {}
        )
        with atomic_path(path) as temporary, open(temporary, "wb") as file:
            np.savez(
                file,
                t=self.t,
                x=self.x,
                x_ref=self.x_ref,
                u=self.u,
                stats=self.stats,
                stat_names=np.array(self.stat_names),
                **estimates,
            )

    def save_csv(self, path) -> None:
        """Write the time series as CSV, one row per sample, with a header line."""
        joints = range(1, self.u.shape[1] + 1)
        state = [f"theta{i}" for i in joints] + [f"theta{i}_dot" for i in joints]
        columns = (
            ["t"]
            + state
            + [f"{name}_ref" for name in state]
            + [f"tau{i}" for i in joints]
            + list(self.stat_names)
        )
        blocks = [self.t, self.x, self.x_ref, self.u, self.stats]
        if self.has_estimator:
            n = self.u.shape[1]
            columns += [f"{name}_hat" for name in state] + [f"d{i}_hat" for i in joints]
            columns += [f"var_{entry}" for entry in range(self.variance.shape[1])]
            columns.append("payload_mass_hat")
            blocks += [self.x_hat, self.d_hat.reshape(-1, n), self.variance, self.mass_hat]
        _save_table(path, np.column_stack(blocks), columns)


def _save_table(path, table: np.ndarray, columns) -> None:
    """A CSV with a header line, written atomically."""
    from drake_arm.outputs import atomic_path

    with atomic_path(path) as temporary:
        np.savetxt(
            temporary, table, delimiter=",", header=",".join(columns), comments="", fmt="%.10g"
        )


def _aligned(closed_loop: ClosedLoop, context, until: float | None = None) -> dict[str, np.ndarray]:
    """The loggers' data as rows per sample, torque and statistics shifted (docstring);
    ``until``: the samples at times <= until only (a run the monitor would have stopped at
    ``until``: every logger publishes at the same sample times)."""
    state = closed_loop.state_logger.FindLog(context)
    count = state.num_samples()
    if until is not None:
        count = int(np.searchsorted(state.sample_times(), until, side="right"))
    count = max(count - 1, 0)  # the last sample's torque is not logged yet

    def rows(logger, start):
        data = logger.FindLog(context).data().T
        return np.array(data[start : start + count], dtype=float)

    t = np.array(state.sample_times()[:count], dtype=float)
    logs = dict(
        t=t,
        x=rows(closed_loop.state_logger, 0),
        x_ref=rows(closed_loop.reference_logger, 0),
        u=rows(closed_loop.torque_logger, 1),
        stats=rows(closed_loop.statistics_logger, 1),
    )
    if closed_loop.estimator is not None:  # the posterior of t_k, logged after its update
        logs.update(
            x_hat=rows(closed_loop.estimate_logger, 0),
            d_hat=rows(closed_loop.disturbance_logger, 0),
            variance=rows(closed_loop.variance_logger, 0),
            mass_hat=rows(closed_loop.mass_logger, 0)[:, 0],
        )
    return logs


def _bounds_exit(x, limits) -> str | None:
    """Which bound x = [q; v] violates first (by name), or None inside the bounds."""
    n = limits.num_joints
    for i in range(2 * n):
        joint = i % n + 1
        name, unit = (f"θ{joint}", "rad") if i < n else (f"θ̇{joint}", "rad/s")
        if i < n:
            lower, upper = limits.position_lower[i], limits.position_upper[i]
        else:
            lower, upper = -limits.velocity[i - n], limits.velocity[i - n]
        value = float(x[i])
        if lower <= value <= upper:
            continue
        if lower == -upper:  # symmetric: the paper's |θ| <= π
            return f"|{name}| = {abs(value):.6g} {unit} > {upper:.6g} {unit}"
        if value > upper:
            return f"{name} = {value:.6g} {unit} > {upper:.6g} {unit}"
        return f"{name} = {value:.6g} {unit} < {lower:.6g} {unit}"
    return None


class _Watch:
    """The run's checks: ``monitor`` after every integrator step (the Simulator's monitor), or
    ``check_steps`` on the states logged at every step of a chunk of samples (no Python call
    per step), with ``between_chunks`` for what the monitor does besides (Ctrl-C, the
    wall-clock budget, progress). Both record the same first exit from the bounds."""

    def __init__(self, closed_loop: ClosedLoop, diagram, outcome: dict, progress, duration, stop):
        scenario = closed_loop.scenario
        self._abort_angle = scenario.abort_angle
        self._limits = limits = scenario.limits
        self._n = limits.num_joints
        self._plant = closed_loop.plant
        self._port = closed_loop.state_output_port
        self._diagram = diagram
        self._outcome = outcome
        self._progress = progress
        self._duration = duration
        self._stop = stop
        self._next_report = 0.0
        self._t_now = 0.0
        # The bounds of _bounds_exit as (lower, upper) per entry of x, for the common step
        # (finite, inside them); inside them the abort angle is not reached either when it
        # is at least every angle bound.
        self._bounds = list(
            zip(
                (*limits.position_lower, *(-v for v in limits.velocity)),
                (*limits.position_upper, *limits.velocity),
                strict=True,
            )
        )
        self._lower = np.array([lower for lower, _ in self._bounds]).reshape(-1, 1)
        self._upper = np.array([upper for _, upper in self._bounds]).reshape(-1, 1)
        self._abort_implied = self._abort_angle >= max(
            max(abs(v) for v in limits.position_lower), max(abs(v) for v in limits.position_upper)
        )
        self._succeeded = EventStatus.Succeeded()

    def _stop_run(self, reason: str, cause: str) -> None:
        outcome = self._outcome
        outcome["stopped_by"] = cause
        if outcome["left_bounds"] is not None and outcome["left_bounds_time"] < self._t_now:
            reason += (
                f"; the state left its bounds first at t = {outcome['left_bounds_time']:.4g} s "
                f"({outcome['left_bounds']})"
            )
        outcome["reason"] = reason

    def _report(self, t: float) -> None:
        if self._progress is not None and t >= self._next_report:
            self._progress(t, self._duration)
            self._next_report = t + 0.01 * self._duration

    def _interrupted_or_late(self, t: float) -> bool:
        """Stop the run (True) on a Ctrl-C or past the wall-clock budget."""
        if self._stop is not None and self._stop.requested:
            self._outcome["interrupted"] = True
            self._stop_run(f"interrupted at t = {t:.4g} s", "interrupted")
            return True
        if time.perf_counter() > self._outcome["deadline"]:
            self._stop_run(
                f"the wall-clock budget of {self._outcome['budget']:.4g} s "
                f"(SimulatorSpec.max_wall_time) was exceeded at t = {t:.4g} s",
                "wall_time",
            )
            return True
        return False

    def monitor(self, root_context):
        """The Simulator's monitor, called after every integrator step."""
        t = self._t_now = root_context.get_time()
        if self._interrupted_or_late(t):
            return EventStatus.ReachedTermination(self._diagram, self._outcome["reason"])
        x = self._port.Eval(self._plant.GetMyContextFromRoot(root_context))
        # The common step first: every entry inside its bounds (NaN is not): then the checks
        # below find nothing, and only the progress report is left.
        for value, (lower, upper) in zip(x.tolist(), self._bounds):  # noqa: B905 - sizes agree
            if not lower <= value <= upper:
                break
        else:
            if self._abort_implied or float(np.max(np.abs(x[: self._n]))) <= self._abort_angle:
                self._report(t)
                return self._succeeded
        reason = self._check_state(t, x)
        if reason is not None:
            return EventStatus.ReachedTermination(self._diagram, reason)
        self._report(t)
        return EventStatus.Succeeded()

    def _check_state(self, t: float, x) -> str | None:
        """The checks of a state outside the common case: the stop reason, or None."""
        outcome = self._outcome
        if not np.all(np.isfinite(x)):
            self._stop_run(f"the state is not finite at t = {t:.4g} s: {x}", "not_finite")
            return outcome["reason"]
        if outcome["left_bounds"] is None:
            # The first integration step that ends outside the controller's bounds
            # (steps are at most SimulatorSpec.max_step_size long).
            exit = _bounds_exit(x, self._limits)
            if exit is not None:
                outcome["left_bounds"], outcome["left_bounds_time"] = exit, t
        worst = float(np.max(np.abs(x[: self._n])))
        if worst > self._abort_angle:
            self._stop_run(
                f"|θ| = {worst:.4g} rad exceeds the abort angle {self._abort_angle:.4g} rad "
                f"at t = {t:.4g} s",
                "abort_angle",
            )
            return outcome["reason"]
        return None

    def check_steps(self, data) -> int | None:
        """The first column of ``data`` (2n, m: the states after m integrator steps) that is
        not ordinary (outside the bounds, not finite, or past the abort angle), or None."""
        inside = np.logical_and(data >= self._lower, data <= self._upper).all(axis=0)
        if not self._abort_implied:
            inside &= np.abs(data[: self._n]).max(axis=0) <= self._abort_angle
        if inside.all():
            return None
        return int(np.argmin(inside))

    def first_stop(self, data) -> int | None:
        """The first column of ``data`` (2n, m) that ends the run (not finite, or past the
        abort angle), or None."""
        with np.errstate(invalid="ignore"):
            stops = ~np.isfinite(data).all(axis=0)
            stops |= np.abs(data[: self._n]).max(axis=0, initial=0.0) > self._abort_angle
        return int(np.argmax(stops)) if stops.any() else None

    def leaves_bounds(self, t: float, x) -> bool:
        """Record ``x`` at ``t``, the first state that is not ordinary, as the monitor would;
        True if the run could go on (the state left the bounds only), False where it must
        stop there (not finite, or the abort angle)."""
        self._t_now = t
        return self._check_state(t, np.asarray(x, dtype=float)) is None

    def between_chunks(self, t: float) -> bool:
        """After a chunk of samples (unmonitored): False, with the reason recorded, where the
        run must stop (Ctrl-C, the budget); else the progress report and True."""
        self._t_now = t
        if self._interrupted_or_late(t):
            return False
        self._report(t)
        return True


def _payload_steps(closed_loop: ClosedLoop, root_context) -> list:
    """The scenario's payload steps: each payload body's mass set to 0 in the plant's
    context now, and (time, a function that gives it its mass) to call at its time."""
    steps = closed_loop.scenario.payload_step_bodies()
    if not steps:
        return []
    plant = closed_loop.plant
    plant_context = plant.GetMyMutableContextFromRoot(root_context)
    result = []
    for step_time, name, mass in steps:
        body = plant.GetBodyByName(name)
        body.SetMass(plant_context, 0.0)
        result.append((step_time, lambda body=body, mass=mass: body.SetMass(plant_context, mass)))
    return result


def _record_failure(outcome: dict, error: BaseException, t: float, min_step: float) -> None:
    """The stop reason of a simulation that raised: the minimum-step rule, or a failure."""
    text = str(error).strip()
    message = text.splitlines()[0] if text else type(error).__name__
    if _MIN_STEP_MESSAGE in message:
        outcome["stopped_by"] = "min_step"
        outcome["reason"] = (
            f"the integrator's step fell below SimulatorSpec.min_step_size = {min_step:g} s at "
            f"t = {t:.4g} s (the dynamics blow up or are too stiff to integrate)"
        )
    else:
        outcome["stopped_by"] = "failed"
        outcome["reason"] = f"the simulation failed at t = {t:.4g} s: {message}"


@_no_system_exit
def SimulateClosedLoop(
    scenario: Scenario,
    *,
    progress: Callable[[float, float], None] | None = None,
    reference: JointReference | None = None,
    meshcat: Meshcat | None = None,
    controller_model: ArmModel | None = None,
    controller: LeafSystem | None = None,
    stop=None,
    realtime_rate: float | None = None,
) -> RunResult:
    """Build the scenario's closed loop, simulate it for its duration, return the logs.

    With ``meshcat`` the arm is drawn there live as it moves (and recorded);
    ``realtime_rate`` (> 0) slows the simulation to that multiple of real time
    (Drake's ``Simulator.set_target_realtime_rate``; None: as fast as it goes), for
    watching.

    ``progress(t, duration)`` is called about every 1 % of the run. The run
    stops early, cleanly, when the state is not finite, |θ_i| exceeds
    ``scenario.abort_angle``, or the simulation raises; the result then holds
    what was logged and ``stopped_reason`` says why.
    ``stop`` (a :class:`~drake_arm.interrupts.StopRequest`) ends the run at the
    end of its current chunk of samples (about 0.1 s of wall time; the next integrator
    step once the state has left its bounds) once it is requested (Ctrl-C under
    ``CatchInterrupt``), with ``stopped_reason`` "interrupted at t = ...".

    The run goes in chunks of samples, each sized by the wall-clock time of the one before
    (about 0.1 s; at most 50 samples, or 1 % of the run), with no Python call per
    integrator step: the state after every step is logged (in C++) and
    checked after each chunk, as Drake's monitor would check it after each step. Once
    the state has left its bounds the monitor does check every step; a run that stops
    inside a chunk (the abort angle, a state that is not finite) ends at the step the
    monitor stops it at, its logs cut there (every logger publishes at the samples, the
    same to the last bit as the monitored run's up to that step). With ``meshcat``,
    ``realtime_rate`` or a ``controller`` of the caller's (whose state may live outside the
    Context), the monitor checks every step from the start.

    Two rules end a run that cannot progress (``scenario.simulator``): the
    integrator's error control wanting a step below ``min_step_size``, and the
    wall-clock budget ``max_wall_time`` (checked after every chunk, and at every
    integrator step once the state has left its bounds). Either
    stops the run there with the reason ("the integrator's step fell below 1e-12 s
    at t = 0.2 s ...", "the wall-clock budget of 1100 s ... was exceeded at t = ..."),
    ``stopped_by`` "min_step" or "wall_time" (:data:`STOP_CAUSES`). The scenario
    is checked again first (a field changed after it was built raises a
    ScenarioError naming it), and a check failing inside Drake raises a
    :class:`DrakeAssertionError`, never a SystemExit.
    """
    # In chunks of samples, with no Python call per integrator step, where all the run's
    # state is in its Context (the scenario's own systems): its logs can be cut at a step.
    chunked = meshcat is None and realtime_rate is None and controller is None
    return _simulate(
        scenario,
        every_step=not chunked,
        progress=progress,
        reference=reference,
        meshcat=meshcat,
        controller_model=controller_model,
        controller=controller,
        stop=stop,
        realtime_rate=realtime_rate,
    )


# The most samples in one AdvanceTo of a chunked run; with 1 % of the run, how often Ctrl-C
# and the wall-clock budget are looked at there.
_CHUNK_SAMPLES = 50
# s, the wall-clock time a chunk aims at: a chunk that takes longer is halved for the next
# one, one that takes less than half of it doubled (from one sample, up to _CHUNK_SAMPLES):
# Ctrl-C and the budget are looked at about this often, also in a slow run.
_CHUNK_WALL_TIME = 0.1


def _chunk_ends(scenario: Scenario, payload_times, clock=time.perf_counter):
    """The times at which a chunked run returns to Python, one at a time (the time between
    two is the chunk's wall-clock time, which sizes the next): multiples of dt (sample
    times, at which the integrator ends a step anyway, so the run is the same to the last
    bit as one AdvanceTo), every payload step, and the end."""
    dt, duration = scenario.dt, scenario.duration
    most = max(1, min(_CHUNK_SAMPLES, int(0.01 * duration / dt)))
    pending = sorted({t for t in payload_times if t < duration})
    size, k, now, i = 1, 0, 0.0, 0
    while now < duration:
        while (k + 1) * dt <= now:  # k·dt: the last sample time reached
            k += 1
        while i < len(pending) and pending[i] < now:  # a step at t = now is one end more
            i += 1
        sample = (k + size) * dt  # = Drake's periodic event time, offset 0.0 + k·period
        end = min(sample, duration, *pending[i : i + 1])
        start = clock()
        yield end
        took = clock() - start
        now = end
        if i < len(pending) and pending[i] == end:
            i += 1
        if took > _CHUNK_WALL_TIME:
            size = max(1, size // 2)
        elif took < 0.5 * _CHUNK_WALL_TIME:
            size = min(most, 2 * size)


def _check_chunk(watch: _Watch, step_log) -> bool | float:
    """The states logged at the steps of a chunk, checked as the monitor checks each (then
    cleared): False if none left the bounds, True if one did (recorded: the monitor's from
    the next step on), or the time of the step at which the monitor would have stopped the
    run (recorded; the run's logs end there: ``_aligned(until=...)``)."""
    data = step_log.data()
    first = watch.check_steps(data)
    if first is None:
        step_log.Clear()
        return False
    times = step_log.sample_times()
    if not watch.leaves_bounds(float(times[first]), data[:, first]):
        return float(times[first])
    later = watch.first_stop(data[:, first + 1 :])
    if later is None:
        return True
    stop = first + 1 + later
    stops_here = not watch.leaves_bounds(float(times[stop]), data[:, stop])
    assert stops_here  # first_stop's state: not finite, or past the abort angle
    return float(times[stop])


def _simulate(
    scenario: Scenario,
    *,
    every_step: bool,
    progress,
    reference,
    meshcat,
    controller_model,
    controller,
    stop,
    realtime_rate,
) -> RunResult:
    """SimulateClosedLoop's run: ``every_step``, the monitor after every integrator step;
    else in chunks of samples, the states of every step logged and checked after each chunk
    (the monitor from the first state out of the bounds on, x0 included)."""
    builder = DiagramBuilder()
    closed_loop = BuildClosedLoop(
        scenario=scenario,
        builder=builder,
        meshcat=meshcat,
        reference=reference,
        controller_model=controller_model,
        controller=controller,
    )
    step_logger = None
    if not every_step:  # the state after every integrator step, logged in C++
        step_logger = LogVectorOutput(
            closed_loop.state_output_port, builder, publish_triggers={TriggerType.kPerStep}
        )
        step_logger.set_name("step_state_logger")
    diagram = builder.Build()
    diagram.set_name(f"closed_loop_{scenario.name}")
    simulator = Simulator(diagram)
    spec = scenario.simulator
    ApplySimulatorConfig(spec.to_config(), simulator)
    integrator = simulator.get_mutable_integrator()
    # Error control that wants a shorter step than this raises (caught below); a step cut
    # short by an event (a sample time) is not counted.
    integrator.set_requested_minimum_step_size(spec.min_step_size)
    integrator.set_throw_on_minimum_step_size_violation(True)
    if realtime_rate is not None:
        if isinstance(realtime_rate, bool) or not (
            isinstance(realtime_rate, int | float) and 0 < realtime_rate < math.inf
        ):
            raise ValueError(
                f"realtime_rate = {realtime_rate!r} is not allowed: a finite number > 0"
            )
        simulator.set_target_realtime_rate(float(realtime_rate))
    context = simulator.get_mutable_context()
    closed_loop.SetInitialState(context, scenario.x0)
    budget = spec.wall_time_budget(scenario.duration / scenario.dt)
    if realtime_rate is not None:  # a run slowed down for watching takes that much longer
        budget += scenario.duration / float(realtime_rate)
    outcome: dict = {
        "reason": None,
        "stopped_by": None,
        "left_bounds": None,
        "left_bounds_time": None,
        "budget": budget,
        "deadline": math.inf,
    }
    watch = _Watch(closed_loop, diagram, outcome, progress, scenario.duration, stop)
    monitored = every_step
    if not every_step:
        step_log = step_logger.FindMutableLog(context)
        x0 = closed_loop.state_output_port.Eval(closed_loop.plant.GetMyContextFromRoot(context))
        # An x0 the monitor would act on at Initialize: the monitor from there on.
        monitored = watch.check_steps(np.reshape(x0, (-1, 1))) is not None
    if monitored:
        simulator.set_monitor(watch.monitor)
    if meshcat is not None:
        meshcat.StartRecording()
    record = getattr(closed_loop.controller, "timing_record", None)
    if record is not None:
        record.clear()  # this run's updates only
    start = time.perf_counter()
    outcome["deadline"] = start + budget
    steps: dict[float, list] = {}  # {time: [set a payload's mass]}
    for step_time, pick_up in _payload_steps(closed_loop, context):
        steps.setdefault(step_time, []).append(pick_up)
    if every_step:
        ends = sorted({*(t for t in steps if t < scenario.duration), scenario.duration})
    else:
        ends = _chunk_ends(scenario, steps)
    stop_time = None  # where the monitor would have stopped a chunked run
    try:
        simulator.Initialize()
        if not monitored:
            watch.between_chunks(0.0)  # the progress report at t = 0, as the monitor's
        for end in ends:
            status = simulator.AdvanceTo(end)
            if status.reason() != SimulatorStatus.ReturnReason.kReachedBoundaryTime:
                outcome["reason"] = outcome["reason"] or status.FormatMessage()
                break
            if not monitored:
                checked = _check_chunk(watch, step_log)
                if not isinstance(checked, bool):  # it stops within this chunk, there
                    stop_time = checked
                    break
                if checked:  # out of its bounds, it may stop at any step: the monitor now
                    simulator.set_monitor(watch.monitor)
                    monitored = True
                elif not watch.between_chunks(end):
                    break
            elif step_logger is not None:
                step_log.Clear()  # not read any more: a long run's steps would pile up
            if end < scenario.duration:
                for pick_up in steps.get(end, ()):
                    pick_up()
    except (Exception, SystemExit) as e:  # a controller or the integrator gave up: keep the logs
        if isinstance(e, SystemExit) and not _is_drake_assertion(e):
            raise
        checked = False if monitored else _check_chunk(watch, step_log)
        if isinstance(checked, bool):
            _record_failure(outcome, e, context.get_time(), spec.min_step_size)
        else:  # the monitor would have stopped it before
            stop_time = checked
    final_time = float(context.get_time()) if stop_time is None else stop_time
    wall_time = time.perf_counter() - start
    if meshcat is not None:
        meshcat.StopRecording()
        meshcat.PublishRecording()
    if progress is not None:
        progress(final_time, scenario.duration)
    logs = _aligned(closed_loop, context, until=stop_time)
    timing, timing_names = np.zeros((len(logs["t"]), 0)), ()
    if record is not None:
        from drake_arm.controllers.nmpc import TIMING_NAMES

        # One update per sample from t_0 = 0 on, as row k of the logs: the first K.
        rows = record.array()[: len(logs["t"])]
        timing, timing_names = rows[:, 1:], TIMING_NAMES
    return RunResult(
        timing=timing,
        timing_names=timing_names,
        scenario=scenario,
        stat_names=closed_loop.statistics_names,
        wall_time=wall_time,
        final_time=final_time,
        stopped_reason=outcome["reason"],
        stopped_by=outcome["stopped_by"] or (None if outcome["reason"] is None else "failed"),
        diagram=diagram,
        left_bounds_time=outcome["left_bounds_time"],
        left_bounds=outcome["left_bounds"],
        reference=closed_loop.reference_source.reference,
        **logs,
    )


__all__ = [
    "BuildClosedLoop",
    "ClosedLoop",
    "DrakeAssertionError",
    "STOP_CAUSES",
    "pid_stat_names",
    "RunResult",
    "SimulateClosedLoop",
]
