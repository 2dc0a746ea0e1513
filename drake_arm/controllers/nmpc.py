"""The NMPC as a Drake LeafSystem: solve the OCP every dt, hold u_0 in between."""

from __future__ import annotations

import dataclasses
import math
import time
import warnings

import numpy as np
from pydrake.common.value import AbstractValue
from pydrake.systems.framework import BasicVector, LeafSystem

from drake_arm.arm_model import ArmModel
from drake_arm.controllers.ocp import (
    CheckedProblemMaker,
    NmpcConfig,
    OcpBackend,
    OcpSolution,
    checked_model,
    make_backend,
    replace_plan,
)
from drake_arm.controllers.transcription import Multipliers

# Layout of the ``solver_statistics`` output, one entry per name. Deterministic: the same
# inputs give the same values; the wall-clock times are in TimingRecord, not here.
STAT_NAMES = (
    "iterations",  # solver iterations at the last sample
    "status",  # index of the solver's status string in STATUSES, -1 if unknown
    "cost",  # optimal cost at the last sample (NaN if the solver failed)
    "success",  # 1.0 if the last solve converged to a finite solution, else 0.0
    "fallback",  # 1.0 if the last torque came from the fallback, else 0.0
    "failures",  # failed samples so far
    "samples",  # updates so far (one per control sample, solved or not)
    # Faults.
    "consecutive_failures",  # failed samples in a row, up to and including the last one
    "measurement_fault",  # 1.0 if the last estimated_state was non-finite (no solve)
    "reference_fault",  # 1.0 if the last reference preview was non-finite (no solve)
    "reference_clipped",  # 1.0 if the last reference left the state bounds and was clipped
    "torque_reference_excess",  # N·m, how far the reference's torque exceeds the limit (>= 0)
    "time_overrun",  # 1.0 if the last solve reached config.max_solve_time (a failure)
    "infeasible",  # 1.0 if the solver reported the last problem infeasible
    "backend_fallbacks",  # samples so far whose plan came from the backend's fallback solver
)
STAT_INDEX = {name: i for i, name in enumerate(STAT_NAMES)}
(
    _ITERATIONS, _STATUS, _COST, _SUCCESS, _FALLBACK, _FAILURES, _SAMPLES,
    _CONSECUTIVE_FAILURES, _MEASUREMENT_FAULT, _REFERENCE_FAULT, _REFERENCE_CLIPPED,
    _TORQUE_REFERENCE_EXCESS, _TIME_OVERRUN, _INFEASIBLE, _BACKEND_FALLBACKS,
) = range(len(STAT_NAMES))  # fmt: skip

# The columns of TimingRecord.array() after the time: wall-clock seconds, machine-dependent.
TIMING_NAMES = (
    "solve_time",  # s, the solver's wall time at the sample (0 if it did not run)
    "step_time",  # s, wall time of the whole update (problem set-up, solve, bookkeeping)
)


class TimingRecord:
    """The wall-clock times of an NmpcController's updates, one row per update.

    Kept out of the Context on purpose: the Context holds what the controller
    needs for its next step, so two runs of the same diagram give identical
    Contexts and logs; how long a solve took is a measurement of the machine.
    Rows are (t, solve_time, step_time) in s, in the order the updates ran;
    :func:`~drake_arm.diagram.SimulateClosedLoop` clears the record before each
    run (clear it yourself between runs of a hand-built diagram).
    """

    def __init__(self):
        self._rows: list[tuple[float, float, float]] = []

    def append(self, t: float, solve_time: float, step_time: float) -> None:
        self._rows.append((float(t), float(solve_time), float(step_time)))

    def clear(self) -> None:
        self._rows.clear()

    def __len__(self) -> int:
        return len(self._rows)

    def array(self) -> np.ndarray:
        """(K, 3): t, solve_time, step_time (s)."""
        return np.array(self._rows, dtype=float).reshape(-1, 3)


# Status strings with a stable code for the statistics vector. IPOPT's (through
# CasADi) first, then Drake's SolutionResult names, then this module's own.
STATUSES = (
    "Solve_Succeeded",
    "Solved_To_Acceptable_Level",
    "Maximum_Iterations_Exceeded",
    "Infeasible_Problem_Detected",
    "Restoration_Failed",
    "Error_In_Step_Computation",
    "Search_Direction_Becomes_Too_Small",
    "Diverging_Iterates",
    "User_Requested_Stop",
    "Feasible_Point_Found",
    "Maximum_CpuTime_Exceeded",
    "Maximum_WallTime_Exceeded",
    "Not_Enough_Degrees_Of_Freedom",
    "Invalid_Number_Detected",
    "Invalid_Problem_Definition",
    "Invalid_Option",
    "Internal_Error",
    "NonFinite_Solution",
    "kSolutionFound",
    "kInvalidInput",
    "kInfeasibleConstraints",
    "kUnbounded",
    "kSolverSpecificError",
    "kInfeasibleOrUnbounded",
    "kIterationLimit",
    "kDualInfeasible",
    "kSolutionResultNotSet",
    "NonFinite_Measurement",  # the estimated state had a NaN: no solve, fallback
    "NonFinite_Reference",  # the reference preview had a NaN: no solve, fallback
    "Solve_Time_Exceeded",  # the solve converged but after config.max_solve_time
    "RTI_Step_Taken",  # the fast backend's real-time iteration: one SQP step, accepted
)
# Solver statuses that mean "this problem has no feasible point" (a failure, flagged).
INFEASIBLE_STATUSES = (
    "Infeasible_Problem_Detected",
    "kInfeasibleConstraints",
    "kInfeasibleOrUnbounded",
)
# Statuses of a solve stopped by its time cap.
TIME_CAP_STATUSES = ("Maximum_WallTime_Exceeded", "Maximum_CpuTime_Exceeded", "Solve_Time_Exceeded")


_STATUS_CODES = {status: code for code, status in enumerate(STATUSES)}


def status_code(status: str) -> int:
    """The code of ``status`` in :data:`STATUSES`, or -1 for an unknown string."""
    try:
        return _STATUS_CODES.get(status, -1)
    except TypeError:  # unhashable: not a status string
        return -1


@dataclasses.dataclass(frozen=True, eq=False)
class _Memory:
    """The controller's abstract state: the last good plan and its age in samples."""

    plan: OcpSolution | None = None  # last successful solution (not shifted)
    age: int = 0  # samples since ``plan`` was computed
    last_solution: OcpSolution | None = None  # what the solver returned last (may have failed)

    # The lean path's packed plan (read-only; compiled: [w; u_0], fast: [w; u_0; lam_x;
    # lam_g], w = [vec(X); vec(U)]), or None.
    plan_array = None

    def __deepcopy__(self, memo):
        # Drake clones abstract state by deepcopy; this value is immutable (frozen
        # dataclasses of read-only arrays, never modified in place), so sharing it is a
        # correct copy and saves ~0.1 ms per clone.
        return self


class _LeanMemory:
    """A :class:`_Memory` made by the lean path (NmpcController's compiled sample): the
    accepted plan kept packed ([w; u_0] as the C function gave it), its OcpSolution (the
    CompiledBackend's SqpSolution, field for field) built only when asked for (the
    general path's warm start or fallback, ``get_last_solution``). Immutable as _Memory."""

    __slots__ = ("plan_array", "_numbers", "_solution")
    age = 0

    def __init__(self, plan_array: np.ndarray, numbers: tuple):
        self.plan_array = plan_array  # [w; u_0], read-only
        # (SqpSolution, num_w, unpack, cost, status, iterations, solve_time)
        self._numbers = numbers
        self._solution = None

    @property
    def plan(self) -> OcpSolution:
        if self._solution is None:
            solution_class, num_w, unpack, cost, status, iterations, solve_time = self._numbers
            cost, iterations = float(cost), int(iterations)  # as CompiledBackend.solve's
            X, U = unpack(self.plan_array[:num_w])
            self._solution = solution_class(
                u0=self.plan_array[num_w:], U=U, X=X, cost=cost, success=True, status=status,
                iterations=iterations, solve_time=solve_time, fast_status=status,
                fast_iterations=iterations, fast_solve_time=solve_time,
            )  # fmt: skip
        return self._solution

    last_solution = plan

    def __deepcopy__(self, memo):
        return self


class _FastLeanMemory:
    """A :class:`_Memory` made by the fast backend's lean path: the accepted plan packed
    ([w; u_0; lam_x; lam_g]), its SqpSolution (SqpBackend.solve's, field for field) built
    only when asked for. Immutable as _Memory."""

    __slots__ = ("plan_array", "_lean", "_numbers", "_solution")
    age = 0

    def __init__(self, plan_array: np.ndarray, lean, numbers: tuple):
        self.plan_array = plan_array  # read-only
        self._lean = lean  # FastLeanStep: the layout
        self._numbers = numbers  # (cost, iterations, solve_time)
        self._solution = None

    @property
    def plan(self) -> OcpSolution:
        if self._solution is None:
            self._solution = self._lean.plan_solution(self.plan_array, self._numbers)
        return self._solution

    last_solution = plan

    def __deepcopy__(self, memo):
        return self


class NmpcController(LeafSystem):
    """Nonlinear MPC with a zero-order hold: the paper's controller (sections 3.1-3.5).

    .. pydrake_system::

        name: NmpcController
        input_ports:
        - estimated_state
        - reference_preview
        output_ports:
        - control
        - solver_statistics

    For an arm of n joints (``model.num_joints``): ``estimated_state`` (2n) is
    x̂ = [q; v] (rad, rad/s). ``reference_preview`` (3n·(N + 1)) is, for
    k = 0..N, [q_ref; v_ref; v̇_ref] at t + k·h: connect
    ``ReferenceSource(ref, horizon_steps=config.horizon,
    step=config.h).get_output_port_preview()``. ``control`` (n, N·m) is the
    held torque, ``solver_statistics`` the vector laid out by :data:`STAT_NAMES`.

    Every ``config.dt`` seconds from t = 0, a periodic unrestricted update
    reads both inputs, solves the OCP of :mod:`drake_arm.controllers.ocp`
    (cost eq. (18), RK4 model eq. (20), hard bounds) from the shifted
    previous solution, and stores u_0; the outputs only read state, so the
    torque is constant on [k·dt, (k+1)·dt). Before the first update (a
    Context not yet advanced by a Simulator) the torque is zero.

    Faults are detected, handled and reported in ``solver_statistics``:

    - a failed solve (not converged, infeasible, non-finite, or past
      ``config.max_solve_time``), a non-finite measurement or a non-finite
      reference (no solve for either): the torque is the previous good
      plan's input for the current time (the shifted plan), or, when that
      plan is used up, the last torque. The failure is counted (``failures``
      and ``consecutive_failures``) and its cause flagged;
    - a reference outside the state bounds is clipped into them before the
      solve (``reference_clipped``); one whose inverse-dynamics torque exceeds
      the limit (so no admissible torque can follow it) is solved as usual
      and reported by ``torque_reference_excess``.

    The torque is always finite and within ±torque_limit.

    All memory (held torque, plan and multipliers, statistics) lives in the
    Context. ``model`` is the prediction model (an
    :class:`~drake_arm.arm_model.ArmModel`; default: the paper's equations,
    ``EquationsArmModel()``). The ``backend`` keyword swaps in a prebuilt
    :class:`OcpBackend` for the same config (e.g. for tests); by default
    ``config.backend`` is built for ``model``. ``lean`` (default True) lets the
    compiled backend finish its usual samples in one C call, and the fast one in
    three buffered calls around its ``sqpmethod`` (see ``uses_lean_path``; the
    same Context bit for bit); False runs the general path every sample.
    """

    def __init__(
        self,
        config: NmpcConfig = NmpcConfig(),
        model: ArmModel | None = None,
        *,
        backend: OcpBackend | None = None,
        end_effector_target=None,
        lean: bool = True,
    ):
        super().__init__()
        # An end-effector cost (config.end_effector_weight > 0) needs its targets p*(t)
        # ((K,) s -> (K, 3) m): a fixed function of time, like the config.
        if config.tracks_end_effector != (end_effector_target is not None):
            raise ValueError(
                "end_effector_target: give it (times -> (K, 3) m) exactly when "
                "config.end_effector_weight > 0"
            )
        self._end_effector_target = end_effector_target
        if model is None and backend is not None:
            model = backend.model
        model = checked_model(config, model)  # None: the paper's equations
        if backend is not None and backend.model.key != model.key:
            # The feed-forward torque (model) and the prediction (backend.model) must agree.
            raise ValueError(
                "model and backend.model differ: give the backend built for this model, or "
                "leave model out (it is then the backend's)"
            )
        self._config = config
        self._model = model
        self._backend = make_backend(config, model) if backend is None else backend
        if self._backend.config.horizon != config.horizon:
            raise ValueError(
                f"backend horizon {self._backend.config.horizon} != config.horizon {config.horizon}"
            )
        self._estimated_state = self.DeclareVectorInputPort("estimated_state", config.nx)
        self._reference_preview = self.DeclareVectorInputPort(
            "reference_preview", config.preview_size
        )
        # The input disturbance d (n, N·m) of config.disturbance_input, e.g. an estimator's.
        self._disturbance = (
            self.DeclareVectorInputPort("disturbance", config.nu)
            if config.disturbance_input
            else None
        )
        # The payload's mass m (1, kg) of config.payload_input, e.g. an estimator's.
        self._payload_mass = (
            self.DeclareVectorInputPort("payload_mass", 1) if config.payload_input else None
        )
        self._torque_index = self.DeclareDiscreteState(config.nu)
        initial_stats = np.zeros(len(STAT_NAMES))
        initial_stats[STAT_INDEX["cost"]] = math.nan
        initial_stats[STAT_INDEX["status"]] = -1
        self._stats_index = self.DeclareDiscreteState(BasicVector(initial_stats))
        self._memory_index = self.DeclareAbstractState(AbstractValue.Make(_Memory()))
        self._control = self.DeclareStateOutputPort("control", self._torque_index)
        self._solver_statistics = self.DeclareStateOutputPort(
            "solver_statistics", self._stats_index
        )
        # Plain ints from here on: pybind converts an int faster than Drake's index types.
        self._torque_index, self._stats_index = int(self._torque_index), int(self._stats_index)
        self._memory_index = int(self._memory_index)
        self.DeclarePeriodicUnrestrictedUpdateEvent(config.dt, 0.0, self._update)
        self._timing = TimingRecord()
        # Made once: the per-sample constants of _update.
        self._make_problem = CheckedProblemMaker(config, model)
        self._limit = np.array(config.torque_limit)
        self._minus_limit = -self._limit
        self._zero_state = np.zeros(config.nx)
        self._node_times = config.h * np.arange(config.horizon + 1)
        if not isinstance(lean, bool):
            raise ValueError(f"lean = {lean!r} is not allowed: give True or False")
        self._fast_lean = False  # the lean path is the fast backend's (FastLeanStep)
        self._lean = self._lean_step(end_effector_target) if lean else None
        self.lean_samples = 0  # samples the lean path finished (not in the Context)
        self._lean_attempt = 0.0  # s, this sample's lean solve that the general path redid

    def _lean_step(self, end_effector_target):
        """The lean path's compiled call (CompiledBackend.lean_step) or the fast backend's
        buffered calls (SqpBackend.lean_step, FastLeanStep: then ``_fast_lean`` is set),
        or None where the general path must run every sample.

        The lean path is the usual sample of the compiled backend as one C call: a
        parsed arm (the reference check a CasADi Function), no disturbance, payload or
        end-effector input, a warm start, no solve-time cap. It finishes only the
        samples that follow an accepted plan (age 0) and whose reference and solve pass
        every check; any other sample (hold, failure, rejection, non-finite input, the
        first one) runs the general path, so both give the same Context bit for bit.
        """
        from drake_arm.controllers.compiled_backend import CompiledBackend
        from drake_arm.controllers.fast_backend import RTI_STATUS, SqpBackend, SqpSolution

        config, fused = self._config, self._make_problem._fused
        backend = self._backend
        fast = type(backend) is SqpBackend and backend._w_order is None
        if (
            not (type(backend) is CompiledBackend or fast)
            # The lean call decides the guards (governor, hold) by the backend's config:
            # only where that is the controller's own, as the general path decides them.
            or backend.config != config
            or fused is None
            or config.disturbance_input
            or config.payload_input
            or end_effector_target is not None
            or config.solve_time_cap is not None
            or not config.warm_start
        ):
            return None
        # The warm start's shifts after one sample (as _warm_start counts them, age 0).
        shifts = min(round(config.dt / config.h), config.horizon + 1)
        mode = backend.options.mode
        status = RTI_STATUS if mode == "rti" else "Solve_Succeeded"
        code = float(status_code(status))

        def statistics(info, previous):
            # The statistics of an accepted sample, as _general_update writes them (its
            # counters' += 0.0 left out: they are never -0.0). The torque reference's
            # excess is the report's max(excess, 0.0), which keeps -0.0 (c ? x : 0 in the
            # C code, as Python's max).
            import casadi as ca

            values = [ca.MX(0.0)] * len(STAT_NAMES)
            values[_ITERATIONS], values[_STATUS] = info["iterations"], ca.MX(code)
            values[_COST], values[_SUCCESS] = info["cost"], ca.MX(1.0)
            values[_FAILURES] = previous[_FAILURES]
            values[_SAMPLES] = previous[_SAMPLES] + 1.0
            values[_REFERENCE_CLIPPED] = info["clipped"]
            excess = info["excess"]
            values[_TORQUE_REFERENCE_EXCESS] = ca.if_else(excess >= 0, excess, 0)
            values[_BACKEND_FALLBACKS] = previous[_BACKEND_FALLBACKS]
            return ca.vertcat(*values)

        try:
            if fast:
                lean = backend.lean_step(fused.function, shifts, statistics, len(STAT_NAMES))
                self._fast_lean = True
                return lean
            lean = backend.lean_step(
                fused.function, shifts, statistics, len(STAT_NAMES), (STAT_NAMES, code)
            )
        except (RuntimeError, ValueError, OSError) as error:  # e.g. a read-only cache
            warnings.warn(
                f"NmpcController: no lean path ({error}); every sample takes the general "
                "path (the same results, slower)",
                RuntimeWarning,
                stacklevel=3,
            )
            return None
        transcription = self._backend.transcription
        self._lean_constants = (
            transcription.num_x, transcription.num_w, SqpSolution, transcription.unpack, status
        )  # fmt: skip
        return lean

    @property
    def uses_lean_path(self) -> bool:
        """True if this controller finishes its usual samples on the lean path (the
        compiled backend's one C call, or the fast backend's three buffered calls)."""
        return self._lean is not None

    @property
    def config(self) -> NmpcConfig:
        return self._config

    @property
    def backend(self) -> OcpBackend:
        return self._backend

    @property
    def model(self) -> ArmModel:
        """The prediction model."""
        return self._model

    @property
    def timing_record(self) -> TimingRecord:
        """The wall-clock times of the updates (not in the Context; see TimingRecord)."""
        return self._timing

    def get_input_port_estimated_state(self):
        return self._estimated_state

    def get_input_port_reference_preview(self):
        return self._reference_preview

    def get_input_port_payload_mass(self):
        """The ``payload_mass`` input port (1, kg), with ``config.payload_input`` only."""
        if self._payload_mass is None:
            raise RuntimeError("this NmpcController has no payload_mass input (payload_input)")
        return self._payload_mass

    def get_input_port_disturbance(self):
        """The ``disturbance`` input port (n, N·m), with ``config.disturbance_input`` only."""
        if self._disturbance is None:
            raise RuntimeError("this NmpcController has no disturbance input (disturbance_input)")
        return self._disturbance

    def get_output_port_control(self):
        return self._control

    def get_output_port_solver_statistics(self):
        return self._solver_statistics

    def get_last_solution(self, context) -> OcpSolution | None:
        """The solver's last answer (plan, status, ...) stored in ``context``, or None."""
        return context.get_abstract_state(self._memory_index).get_value().last_solution

    def _warm_start(self, memory: _Memory, x_hat: np.ndarray) -> OcpSolution | None:
        """The last good plan advanced to the current time, with X_0 = x̂."""
        if memory.plan is None:
            return None
        # One node per h of elapsed time (the nearest node); with dt = h (the default)
        # exactly one per sample.
        elapsed = (memory.age + 1) * self._config.dt
        shifts = min(round(elapsed / self._config.h), self._config.horizon + 1)
        warm = memory.plan
        for _ in range(shifts):
            warm = self._backend.shift(warm, x_hat)
        if shifts == 0:
            X = warm.X.copy()
            X[0] = x_hat
            warm = replace_plan(warm, X=X)
        return warm

    def _fallback_torque(self, memory: _Memory, held: np.ndarray, problem) -> np.ndarray:
        """The previous good plan's input for the current time, else the held torque.

        Before any good plan (failures from the first sample on) the held torque
        is zero, which lets the upright arm fall: then the reference's torque
        u_ref,0 (the feed-forward, within the limits) is applied when the
        reference is finite.
        """
        if memory.plan is not None:
            # The interval of the old plan that contains the current time (floor);
            # the warm start instead starts from the nearest node (round).
            node = math.floor((memory.age + 1) * self._config.dt / self._config.h + 1e-9)
            if node < self._config.horizon:
                return memory.plan.U[node]
            return held
        return problem.u_ref[0] if problem is not None else held

    def _update(self, context, state):
        start = time.perf_counter()
        memory = context.get_abstract_state(self._memory_index).get_value()
        x_hat = self._estimated_state.Eval(context)  # a new float array
        preview = self._reference_preview.Eval(context)
        lean = self._lean
        self._lean_attempt = 0.0  # s, a lean solve the general path then redoes
        if lean is not None and memory.age == 0 and (
            memory.plan_array is not None or memory.plan is not None
        ):
            if self._lean_update(context, state, memory, x_hat, preview, start):
                return
        self._general_update(context, state, memory, x_hat, preview, start)

    def _lean_update(self, context, state, memory, x_hat, preview, start) -> bool:
        """The usual sample in one compiled call (see _lean_step); False, with nothing
        written, where the general path must take it."""
        if self._fast_lean:
            return self._fast_lean_update(context, state, memory, x_hat, preview, start)
        lean = self._lean
        num_x, num_w, solution_class, unpack, status = self._lean_constants
        plan_array = memory.plan_array
        if plan_array is None:  # a plan of the general path
            plan = memory.plan
            lean.w_prev[:num_x] = plan.X.ravel()
            lean.w_prev[num_x:] = plan.U.ravel()
        else:
            lean.plan_prev[:] = plan_array
        lean.x_hat[:] = x_hat
        lean.preview[:] = preview
        # What the writes need, fetched before the call (Drake's handles; the time).
        values = state.get_mutable_discrete_state()
        stats = values.get_mutable_value(self._stats_index)
        lean.statistics_prev[:] = stats
        memory_value = state.get_mutable_abstract_state(self._memory_index)
        t = context.get_time()
        # LeanStep.__call__, inlined, without its return-code call (~1 µs): "accepted" is
        # written only after the solve returned, so a call that stopped early reads 0.
        info = lean.info
        info[0] = 0.0
        call_start = time.perf_counter()
        lean.evaluate()
        solve_time = time.perf_counter() - call_start
        if info[0] != 1.0:
            self._lean_attempt = solve_time
            return False
        plan_array = lean.plan.copy()  # [w; u_0]
        plan_array.setflags(write=False)
        new_stats = lean.statistics
        stats[:] = new_stats
        values.set_value(self._torque_index, lean.u0)
        numbers = (solution_class, num_w, unpack, new_stats[_COST], status,
                   new_stats[_ITERATIONS], solve_time)  # fmt: skip
        memory_value.set_value(_LeanMemory(plan_array, numbers))
        self.lean_samples += 1
        self._timing._rows.append((t, solve_time, time.perf_counter() - start))  # floats
        return True

    def _fast_lean_update(self, context, state, memory, x_hat, preview, start) -> bool:
        """The fast backend's usual sample (FastLeanStep: prepare, sqpmethod, finish); False,
        with nothing written to the state, where the general path must take it."""
        lean = self._lean
        plan_array = memory.plan_array
        if plan_array is None:  # a plan of the general path (e.g. IPOPT's after a fallback)
            plan = memory.plan
            data = plan.warm_start_data
            if not isinstance(data, Multipliers):
                return False
            num_w, nu = lean.num_w, lean.nu
            prev = lean.plan_prev
            num_x = plan.X.size
            prev[:num_x] = plan.X.ravel()
            prev[num_x:num_w] = plan.U.ravel()
            prev[num_w + nu : 2 * num_w + nu] = data.lam_x
            prev[2 * num_w + nu :] = data.lam_g
        else:
            lean.plan_prev[:] = plan_array
        lean.x_hat[:] = x_hat
        lean.preview[:] = preview
        flags = lean.flags
        flags[0] = 0.0  # written only by a call that ran to the end
        lean.prepare()
        if flags[0] != 1.0:
            return False
        values = state.get_mutable_discrete_state()
        stats = values.get_mutable_value(self._stats_index)
        memory_value = state.get_mutable_abstract_state(self._memory_index)
        t = context.get_time()
        call_start = time.perf_counter()
        lean.solve()
        solve_time = time.perf_counter() - call_start
        self._lean_attempt = solve_time  # until the sample is accepted below
        if lean.rti:  # one step by construction; finish's checks judge it
            iterations = 1
        else:
            try:
                solver_stats = lean.solver_buffer.stats()
            except RuntimeError:  # as SqpBackend.solve: a failure, the general path's
                return False
            if not solver_stats["success"] or solver_stats["return_status"] != "Solve_Succeeded":
                return False
            iterations = solver_stats["iter_count"]
        numbers = lean.numbers
        numbers[0], numbers[1], numbers[2] = iterations, flags[1], flags[2]
        lean.statistics_prev[:] = stats
        inside = lean.inside
        inside[0] = 0.0
        lean.finish()
        if inside[0] != 1.0:
            return False
        plan_array = lean.plan.copy()  # [w; u_0; lam_x; lam_g]
        plan_array.setflags(write=False)
        new_stats = lean.statistics
        stats[:] = new_stats
        values.set_value(self._torque_index, lean.u0)
        memory_value.set_value(
            _FastLeanMemory(plan_array, lean, (new_stats[_COST], iterations, solve_time))
        )
        self.lean_samples += 1
        self._timing._rows.append((t, solve_time, time.perf_counter() - start))  # floats
        return True

    def _general_update(self, context, state, memory, x_hat, preview, start):
        config = self._config
        # The update's state starts as a copy of the context's: the statistics are
        # updated in place there (the held torque is read only for a fallback).
        stats = state.get_mutable_discrete_state(self._stats_index).get_mutable_value()

        measurement_ok = bool(np.isfinite(x_hat).all())
        disturbance = None
        if self._disturbance is not None:
            disturbance = np.array(self._disturbance.Eval(context), dtype=float)
            # An estimator without an estimate (NaN: reset) gives NaN x̂ as well.
            measurement_ok = measurement_ok and bool(np.isfinite(disturbance).all())
        model = None  # the controller's own (CheckedProblemMaker's)
        mass = None
        if self._payload_mass is not None:
            mass = float(self._payload_mass.Eval(context)[0])
            measurement_ok = measurement_ok and math.isfinite(mass)
            if measurement_ok:  # the feed-forward of the arm carrying m̂
                model = self._model.with_mass(mass)
        # The reference is checked (and reported) whatever the measurement; a NaN
        # measurement only stands in for x0 here, the problem is then not solved.
        problem, reference = self._make_problem(
            x_hat if measurement_ok else self._zero_state,
            preview,
            disturbance if measurement_ok else None,
            model=model,
        )
        if problem is not None and mass is not None and measurement_ok:
            problem = dataclasses.replace(problem, payload_mass=mass)
        if problem is not None and self._end_effector_target is not None:
            times = context.get_time() + self._node_times
            p_ref = np.asarray(self._end_effector_target(times), dtype=float)
            if np.all(np.isfinite(p_ref)):
                problem = problem.with_p_ref(p_ref)
            else:  # an unusable reference, reported as a non-finite one
                problem, reference = None, dataclasses.replace(reference, finite=False)
        solution, status = None, None
        cap = config.solve_time_cap
        if not measurement_ok:
            status = "NonFinite_Measurement"
        elif problem is None:
            status = "NonFinite_Reference"
        else:
            warm = self._warm_start(memory, x_hat) if config.warm_start else None
            solution = self._backend.solve(problem, warm)
            if solution.success and cap is not None and solution.solve_time > cap:
                # Converged, but too late for a real-time loop: a failure like any other.
                solution = dataclasses.replace(
                    solution, success=False, status="Solve_Time_Exceeded"
                )
            status = solution.status
        success = solution is not None and solution.success and solution.is_finite()

        if success:
            torque = solution.u0
            new_memory = _Memory(plan=solution, age=0, last_solution=solution)
        else:
            held = context.get_discrete_state(self._torque_index).get_value()
            torque = self._fallback_torque(memory, held, problem)
            new_memory = _Memory(plan=memory.plan, age=memory.age + 1, last_solution=solution)
        torque = np.asarray(torque, dtype=float)
        if not np.isfinite(torque).all():
            torque = np.nan_to_num(torque, nan=0.0)
        torque = torque.clip(self._minus_limit, self._limit)

        stats[_ITERATIONS] = solution.iterations if solution is not None else 0
        stats[_STATUS] = status_code(status)
        stats[_COST] = solution.cost if success else math.nan
        stats[_SUCCESS] = float(success)
        stats[_FALLBACK] = float(not success)
        stats[_FAILURES] += float(not success)
        stats[_SAMPLES] += 1.0
        stats[_CONSECUTIVE_FAILURES] = 0.0 if success else stats[_CONSECUTIVE_FAILURES] + 1.0
        stats[_MEASUREMENT_FAULT] = float(not measurement_ok)
        stats[_REFERENCE_FAULT] = float(measurement_ok and not reference.finite)
        stats[_REFERENCE_CLIPPED] = float(reference.clipped)
        stats[_TORQUE_REFERENCE_EXCESS] = reference.torque_excess
        # A backend may report its own stop for the cap (IPOPT) or a generic failure
        # (Drake's kSolverSpecificError for IPOPT's): any solve that reached it counts.
        overrun = status in TIME_CAP_STATUSES or (
            cap is not None and solution is not None and solution.solve_time >= cap
        )
        stats[_TIME_OVERRUN] = float(overrun)
        stats[_INFEASIBLE] = float(status in INFEASIBLE_STATUSES)
        stats[_BACKEND_FALLBACKS] += float(solution is not None and solution.fallback)
        state.get_mutable_discrete_state(self._torque_index).SetFromVector(torque)
        state.get_mutable_abstract_state(self._memory_index).set_value(new_memory)
        solve_time = solution.solve_time if solution is not None else 0.0
        # A lean attempt at this sample that the general path redid counts too.
        solve_time += self._lean_attempt
        self._timing.append(context.get_time(), solve_time, time.perf_counter() - start)
