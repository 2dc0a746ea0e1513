"""A fast NMPC backend: CasADi's SQP method on the same NLP as the IPOPT backend.

The NLP is the shared multiple-shooting
:class:`~drake_arm.controllers.transcription.Transcription` (same variables
w = [vec(X); vec(U)], parameters, constraints and bounds as
:mod:`drake_arm.controllers.casadi_backend`): :class:`SqpBackend` solves its
``oracle`` with ``nlpsol("sqpmethod")`` first, and holds a
:class:`~drake_arm.controllers.casadi_backend.CasadiBackend` on the same
Transcription as its IPOPT fallback.

What makes it fast, each measured on the default OCP (N = 5, dt = h = 0.1 s,
2-core machine; ``benchmarks/fast_nmpc.py`` prints the numbers):

- Gauss-Newton Hessian. The cost is a sum of squares of w − w_ref, so its
  Hessian H = blkdiag(2Q, ..., 2Q_N, 2R, ...) is constant; Gauss-Newton
  drops the constraints' curvature and passes H (always convex, no
  convexification) as ``hess_lag``. The fixed point is still the NLP's
  KKT point, so converged SQP-GN reproduces IPOPT's solution. Measured
  against the exact Hessian in one process: as fast with JIT (0.113 vs
  0.116 ms per solve; 2.6 vs 2.0 iterations), 1.8x faster without JIT, 3x
  quicker to build; the exact Hessian converges in fewer iterations on hard
  cold starts (6 vs 27) and is an option.
- ``qrqp``, CasADi's own active-set QP solver on the QP's sparse KKT system
  (no condensing, so its cost grows linearly with N): the fastest of the QP
  solvers in the wheel on this 34-variable QP (daqp close, osqp and qpOASES
  about 3× slower), and at every horizon measured up to N = 100, warm-started
  by the previous iterate's active set (1-2 iterations per QP). Structure-
  exploiting alternatives, measured by ``benchmarks/horizons.py``: HPIPM
  (``qpsol="hpipm"``, a Riccati-based interior-point QP on the stage-wise
  layout of :func:`mapped_nlp`, x_0 = x̂ as stage 0's general constraint)
  stays 1.2-1.5x slower than qrqp per step from N = 5 to 100 (about 10
  interior-point iterations per QP, with the wheel's generic-C BLASFEO);
  daqp, a dense QP, grows ~N³ (1.7x qrqp at N = 10, 50x at N = 50);
  :class:`FatropBackend`, an interior-point NLP solver on the same
  permutation, is about 5x slower than SQP.
- ``Function.buffer()``: the solver is called through preallocated numpy
  arrays, which removes the ~0.1 ms that a Python call into a CasADi
  Function costs (argument conversion, DM outputs).
- JIT: the NLP's derivative functions are compiled to C by the system's C
  compiler (about 1 s per backend at -O1 and N = 5, cached per process),
  which halves the solve time at N = 5. Compiled from the Transcription's
  inline SX graph, the build time grows quickly with N (7 s at N = 20, 90 s
  at N = 100) and with the arm's size (at N = 10: 19 s for 2.7x at 3 DOF, 47
  s for 1.4x on the 7-DOF iiwa), so ``jit="auto"`` compiles the inline NLP
  only for N <= 10 and at most 2 joints, and only when a compiler works (else
  CasADi's virtual machine, with a warning). From N = 11 on (``oracle="auto"``,
  ``mapped_min_horizon``) the NLP is rebuilt by :func:`mapped_nlp` from one
  interval's defect mapped over the N intervals: its compiled code is one
  interval's RK4 and its derivatives whatever N (N = 100 builds in about 8 s),
  and a control step costs 2-4x less than with the uncompiled inline NLP from
  N = 15 to 100; N = 100 costs about 6x N = 5 per control step in CPU time.

Two modes. ``"converged"`` iterates SQP to the config's tolerance (about 2.6
Gauss-Newton iterations per sample from the shifted warm start; the closed
loop equals IPOPT's to 3e-10 rad). ``"rti"`` (real-time iteration) takes one
full SQP step per control period from the shifted previous solution (the
first sample of a run, with no warm start, is solved to convergence by
IPOPT): about half the solve time, and a closed-loop tracking cost within
0.03 % of the converged mode's on the default sinusoid, a faster one and a
start 1 rad off the reference, at dt = 0.1 and 0.01 s.

Safety. An SQP step can return torques far beyond the bounds when its QP
fails (seen: 2,000 N·m in a closed loop, 1e11 N·m on cold starts), and SQP
loses the arm on references where IPOPT recovers. So every fast answer is
checked (converged, for ``"converged"``; for both modes: finite and within
the bounds up to ``bound_tolerance``; for ``"rti"`` also x_0 = x̂ and
dynamics defects below ``rti_defect_limit``); a failed check solves the same
problem with IPOPT in the same call, and the returned :class:`SqpSolution`
says so (``fallback``, ``fast_status``). The returned
u_0 is always clipped into the torque bounds.
"""

from __future__ import annotations

import atexit
import dataclasses
import hashlib
import math
import os
import shutil
import tempfile
import time
import warnings
from pathlib import Path

import casadi as ca
import numpy as np

from drake_arm.arm_model import ArmModel
from drake_arm.controllers.casadi_backend import CasadiBackend
from drake_arm.controllers.ocp import (
    HOLD_PENALTY,
    NmpcConfig,
    OcpProblem,
    OcpSolution,
    shift_solution,
)
from drake_arm.controllers.transcription import Multipliers, TranscribedBackend, Transcription

MODES = ("converged", "rti")
HESSIANS = ("gauss-newton", "exact")
# "hpipm": HPIPM's Riccati-based interior-point QP on the OCP's stage structure (needs the
# "mapped" oracle, whose variables and constraints come stage by stage).
QP_SOLVERS = ("qrqp", "daqp", "osqp", "qpoases", "hpipm")
JIT_CHOICES = ("auto", "on", "off")
# How the NLP's functions are built: "inline", the Transcription's SX graph (every interval's
# RK4 written out, so the JIT's C code grows with N); "mapped", one interval's defect as a
# Function mapped over the N intervals (C code of one interval, whatever N); "auto": mapped
# for N >= SqpOptions.mapped_min_horizon.
ORACLES = ("auto", "inline", "mapped")
HOLD_SOLVERS = ("sqp", "ipopt")  # SqpOptions.hold_solver
# SqpSolution.fast_status of a terminal-hold sample's accepted answer (the hold SQP's or,
# with hold_solver "ipopt", IPOPT's); its status is the solver's own.
HOLD_STATUS = "Terminal_Hold"
ACTIVE_TOLERANCE = 1e-6  # how close to a bound a warm start counts as on it (lam_x kept)
# Curvature (per unit of the cost) given to the hold's extra variables (slacks, holding
# torque) in its Gauss-Newton Hessian, whose cost is linear in them: it keeps each QP's
# KKT system regular and does not move the SQP's fixed point (the NLP's KKT point).
HOLD_REGULARIZATION = 1e-3
HOLD_MAX_ITER = 40  # SQP iterations of a hold solve (then IPOPT's hold, counted)
HOLD_QP_MAX_ITER = 200  # qrqp iterations per QP of a hold solve

# Status of an accepted real-time iteration (one SQP step; not a convergence claim).
RTI_STATUS = "RTI_Step_Taken"


def _check_choice(name: str, value, choices) -> None:
    if value not in choices:
        raise ValueError(
            f"SqpOptions.{name} = {value!r} is not allowed: choose one of {tuple(choices)}"
        )


@dataclasses.dataclass(frozen=True)
class SqpOptions:
    """How :class:`SqpBackend` solves; the defaults are the measured best safe choice."""

    mode: str = "converged"  # "converged": SQP to config.tolerance; "rti": one step per sample
    hessian: str = "gauss-newton"  # "gauss-newton" (constant cost Hessian) or "exact"
    qpsol: str = "qrqp"  # QP solver inside the SQP, one of QP_SOLVERS
    oracle: str = "auto"  # the NLP's functions: "auto", "inline" or "mapped" (see ORACLES)
    # "auto" maps the intervals from this horizon on (when the JIT compiles). Measured
    # (benchmarks/horizons.py): both are as fast per step where both are compiled (N <= 10,
    # "mapped" builds 2-4x quicker); above, "inline" runs without JIT (its build grows ~N²)
    # and "mapped", compiled, is 2-4x faster per control step.
    mapped_min_horizon: int = 11
    jit: str = "auto"  # compile the NLP's functions to C: "auto", "on" or "off"
    jit_flags: tuple[str, ...] = ("-O1",)  # C compiler flags; -O1: 1 s to build, as fast as -O2
    # "auto" compiles the inline NLP only for N <= this (its build grows ~N²), a mapped one
    # at any N ...
    jit_max_horizon: int = 10
    # ... and only for arms of at most this many joints. Measured at N = 10 (gcc -O1,
    # benchmarks/arm_nmpc.py): 3 DOF builds in 19 s for 2.7x faster solves, the 7-DOF iiwa
    # in 47 s for 1.4x; the paper's 2-DOF arm at N = 5 in about 1 s for 2x.
    jit_max_joints: int = 2
    fallback: bool = True  # a failed fast solve is redone by IPOPT in the same call
    # The terminal hold's samples (NmpcConfig.terminal_hold): "sqp", this SQP on the hold's
    # NLP (Gauss-Newton, qrqp, the same checks and IPOPT fallback), or "ipopt" for all.
    hold_solver: str = "sqp"
    bound_tolerance: float = 1e-6  # N·m, rad, rad/s: allowed bound violation of a fast plan
    rti_defect_limit: float = 0.05  # rad, rad/s: largest dynamics defect an RTI plan may have

    def __post_init__(self):
        _check_choice("mode", self.mode, MODES)
        _check_choice("hessian", self.hessian, HESSIANS)
        _check_choice("qpsol", self.qpsol, QP_SOLVERS)
        _check_choice("oracle", self.oracle, ORACLES)
        if self.qpsol == "hpipm" and self.oracle == "inline":
            raise ValueError(
                "SqpOptions.oracle = 'inline' is not allowed with qpsol = 'hpipm': HPIPM "
                "needs the stage-by-stage layout of oracle 'mapped' (or 'auto')"
            )
        _check_choice("jit", self.jit, JIT_CHOICES)
        _check_choice("hold_solver", self.hold_solver, HOLD_SOLVERS)
        flags = self.jit_flags
        if isinstance(flags, str) or not all(isinstance(flag, str) for flag in flags):
            raise ValueError(
                f"SqpOptions.jit_flags = {flags!r} is not allowed: give a tuple of strings"
            )
        object.__setattr__(self, "jit_flags", tuple(flags))
        if not isinstance(self.fallback, bool):
            raise ValueError(
                f"SqpOptions.fallback = {self.fallback!r} is not allowed: give True or False"
            )
        for name in ("jit_max_horizon", "jit_max_joints", "mapped_min_horizon"):
            value = getattr(self, name)
            if isinstance(value, bool) or not isinstance(value, int) or value < 0:
                raise ValueError(
                    f"SqpOptions.{name} = {value!r} is not allowed: it must be an integer >= 0"
                )
        for name in ("bound_tolerance", "rti_defect_limit"):
            value = getattr(self, name)
            if not (isinstance(value, int | float) and math.isfinite(value) and value > 0):
                raise ValueError(
                    f"SqpOptions.{name} = {value!r} is not allowed: it must be finite and > 0"
                )


@dataclasses.dataclass(frozen=True, eq=False)
class SqpSolution(OcpSolution):
    """An :class:`OcpSolution` that also tells how the fast solve went.

    ``fallback`` (an :class:`OcpSolution` field) is True when the fast solve
    was rejected and the plan is IPOPT's; then ``status``, ``success`` and
    ``iterations`` are IPOPT's, and
    ``solve_time`` is the whole call (fast attempt + IPOPT). ``fast_status``
    is the fast solver's status, or the reason it was rejected
    ("Out_Of_Bounds", "NonFinite_Solution", "RTI_Defect", ...).
    """

    fast_status: str = ""
    fast_iterations: int = 0
    fast_solve_time: float = 0.0  # s, wall time of the fast solver call alone

    # ocp.replace_plan may skip __init__: __post_init__ only makes the arrays read-only.
    _replace_plan_skips_init = True

    def __post_init__(self):
        # A value: its arrays are read-only, so copies may share them. The
        # NmpcController keeps solutions in an abstract state, which Drake copies
        # (deepcopy) twice per update; sharing saves ~0.1 ms per control step.
        arrays = [self.u0, self.U, self.X]
        if isinstance(self.warm_start_data, Multipliers):
            arrays += [self.warm_start_data.lam_x, self.warm_start_data.lam_g]
        for array in arrays:
            if isinstance(array, np.ndarray):
                array.setflags(write=False)

    def __deepcopy__(self, memo):
        return self


# Compiled solvers by (config, model key, linearize_about, options): JIT costs about
# a second, and a process (tests, benchmarks) builds many backends for one config. A
# JIT-compiled solver is also saved on disk with its binary (_cached_solver_path), so the
# next process loads it in ~0.1 s instead of compiling it again.
_SOLVER_CACHE: dict[tuple, tuple] = {}
_SOLVER_CACHE_SIZE = 32


_jit_directory: str | None = None


def _jit_directory_path() -> str:
    """A private folder for the JIT's C sources and libraries, removed at exit.

    CasADi 3.8 writes an nlpsol's JIT source to the working folder whatever
    the compiler's ``directory`` (and then fails to remove it), so the build
    runs with this folder as the working folder; CasADi's own clean-up is off
    and this folder is removed as a whole when the interpreter exits (a loaded
    library needs no file on Linux or macOS).
    """
    global _jit_directory
    if _jit_directory is None:
        _jit_directory = tempfile.mkdtemp(prefix="drake_arm_jit_")
        atexit.register(shutil.rmtree, _jit_directory, ignore_errors=True)
    return _jit_directory


def _cached_solver_path(oracle: ca.Function, hessian, options: dict) -> Path | None:
    """Where the JIT-compiled solver of this NLP and these options is kept on disk (the
    compiled backend's cache folder, :func:`~drake_arm.controllers.compiled_backend.
    cache_folder`): ``nmpc_sqp_<key>.casadi``, its library in the folder
    ``nmpc_sqp_<key>/`` beside it; None when there is no usable folder. The key is a hash
    of the NLP's and the Hessian's serialized graphs, the options, the compiler and the
    CasADi version: a changed problem or flag gives a new file, never a stale solver."""
    from drake_arm.controllers.compiled_backend import cache_folder

    try:
        folder = cache_folder()
    except (OSError, RuntimeError):  # no home folder
        return None
    parts = [oracle.serialize(), "" if hessian is None else hessian.serialize()]
    # The options but the Hessian (serialized above) and the JIT's folder.
    keyed = {name: value for name, value in options.items() if name != "hess_lag"}
    if "jit_options" in keyed:
        keyed["jit_options"] = {
            name: value for name, value in keyed["jit_options"].items() if name != "directory"
        }
    parts += [repr(sorted(keyed.items())), ca.__version__]
    key = hashlib.sha256("\n".join(parts).encode()).hexdigest()[:24]
    return folder / f"nmpc_sqp_{key}.casadi"


def _load_cached_solver(path: Path | None) -> ca.Function | None:
    """The solver saved at ``path``, or None (no file, or one that does not load: e.g.
    its library gone). Loading writes nothing but an empty ``jit_tmp*.c`` of CasADi's
    into the library's folder, removed here."""
    if path is None or not path.is_file():
        return None
    folder = path.with_suffix("")
    before = set(folder.glob("jit_tmp*.c"))
    try:
        return ca.Function.load(str(path))
    except RuntimeError:  # truncated, from an incompatible build, its library gone
        return None
    finally:
        for stray in set(folder.glob("jit_tmp*.c")) - before:
            stray.unlink(missing_ok=True)


def _save_cached_solver(solver: ca.Function, path: Path) -> None:
    """Save ``solver`` (which links its library by path) at ``path``, atomically, once the
    library is complete; a folder that cannot be written only costs the next process
    the build."""
    try:
        with tempfile.NamedTemporaryFile(dir=path.parent, prefix=".sqp_", delete=False) as f:
            temporary = Path(f.name)
        try:
            solver.save(str(temporary))
            os.replace(temporary, path)
        finally:
            temporary.unlink(missing_ok=True)
    except (OSError, RuntimeError):
        pass


def _bound_buffer(solver: ca.Function):
    """(inputs, outputs, buffer, evaluate) of ``solver`` called through
    ``Function.buffer()``: one zero numpy array per named input and output, bound."""
    inputs = {name: np.zeros(solver.size1_in(i)) for i, name in enumerate(solver.name_in())}
    outputs = {name: np.zeros(solver.size1_out(i)) for i, name in enumerate(solver.name_out())}
    buffer, evaluate = solver.buffer()
    for i, name in enumerate(solver.name_in()):
        buffer.set_arg(i, memoryview(inputs[name]))
    for i, name in enumerate(solver.name_out()):
        buffer.set_res(i, memoryview(outputs[name]))
    return inputs, outputs, buffer, evaluate


def _at_bound(guess: np.ndarray, lower: np.ndarray, upper: np.ndarray) -> np.ndarray:
    """Where ``guess`` is at one of its bounds (to ACTIVE_TOLERANCE): there a warm start's
    lam_x is kept. qrqp guesses its initial active set from the signs of lam_x, and
    IPOPT's multipliers (after a cold start or a fallback) are nonzero at every bound,
    which made one RTI step at N = 50 take 0.6 s."""
    return (np.abs(guess - lower) <= ACTIVE_TOLERANCE) | (np.abs(guess - upper) <= ACTIVE_TOLERANCE)


def _rejected(stats: dict | None, w: np.ndarray, w_min, w_max) -> str | None:
    """The first reason a fast plan w must not be used: the solver's failure, then a
    non-finite or out-of-bounds entry (NaN fails the bound test too); None if neither."""
    if stats is not None and not stats["success"]:
        return str(stats["return_status"])
    if not np.all((w >= w_min) & (w <= w_max)):
        return "NonFinite_Solution" if not np.all(np.isfinite(w)) else "Out_Of_Bounds"
    return None


def _c_compiler() -> str | None:
    for name in ("gcc", "cc", "clang"):
        path = shutil.which(name)
        if path is not None:
            return path
    return None


@dataclasses.dataclass(frozen=True, eq=False)
class MappedNlp:
    """The Transcription's NLP rebuilt from one interval's defect, mapped over N intervals.

    ``oracle`` is an MX Function (x, p) -> (f, g) with the same f and g as
    ``transcription.oracle`` (the cost is the Transcription's own SX cost; the
    defects d_k = defect(x_k, u_k, x_{k+1}) come from one SX Function of one
    interval, called through ``Function.map``), so that the derivatives
    sqpmethod builds from it, and the C code the JIT compiles, hold one
    interval's RK4 whatever N. ``stagewise`` orders it for HPIPM: variables
    z = [x_0; u_0; x_1; ...; u_{N-1}; x_N], constraints [d_0; x_0 − x̂; d_1;
    ...; d_{N-1}] (x_0 = x̂ as stage 0's general constraint); then
    z = w[w_order] and g_stagewise = g[g_order] (else both orders are None).
    """

    oracle: ca.Function
    w_order: np.ndarray | None
    g_order: np.ndarray | None


def _stagewise_order(config: NmpcConfig, num_x: int) -> np.ndarray:
    """order[i] = the index in w = [vec(X); vec(U)] of the i-th variable of
    z = [x_0; u_0; x_1; ...; u_{N-1}; x_N]."""
    N, NX, NU = config.horizon, config.nx, config.nu
    order = []
    for k in range(N + 1):
        order += range(NX * k, NX * (k + 1))
        if k < N:
            order += range(num_x + NU * k, num_x + NU * (k + 1))
    return np.array(order)


def mapped_nlp(transcription: Transcription, *, stagewise: bool = False) -> MappedNlp:
    """The :class:`MappedNlp` of ``transcription``, checked against its oracle.

    The interval's defect is read off the Transcription's own constraint
    expressions (d_0 as a function of x_0, u_0, x_1 and the parameters it
    depends on: the disturbance and the payload's mass, the same at every
    interval), and the mapped oracle is compared with the Transcription's at
    a fixed point: a model whose intervals differ raises RuntimeError.
    """
    config = transcription.config
    N, NX, NU = config.horizon, config.nx, config.nu
    num_x, num_w, num_p = transcription.num_x, transcription.num_w, transcription.num_p
    oracle = transcription.oracle

    x, u, x_next = ca.SX.sym("x", NX), ca.SX.sym("u", NU), ca.SX.sym("x_next", NX)
    p = ca.SX.sym("p", num_p)
    w = ca.SX.zeros(num_w)
    w[0:NX], w[NX : 2 * NX], w[num_x : num_x + NU] = x, x_next, u
    defect_0 = oracle(w, p)[1][NX : 2 * NX]
    used = [i for i, flag in enumerate(ca.which_depends(defect_0, p, 1, False)) if flag]
    inputs = [x, u, x_next]
    if used:  # an empty input would make CasADi 3.8 generate invalid C for the map
        p_used = ca.SX.sym("p_used", len(used))
        defect_0 = ca.substitute(defect_0, ca.vertcat(*[p[i] for i in used]), p_used)
        inputs.append(p_used)
    defect = ca.Function("interval_defect", inputs, [defect_0])
    defects = defect.map(N, "serial")

    w_sx, p_sx = ca.SX.sym("w", num_w), ca.SX.sym("p", num_p)
    cost = ca.Function("cost", [w_sx, p_sx], [oracle(w_sx, p_sx)[0]])
    W, P = ca.MX.sym("w", num_w), ca.MX.sym("p", num_p)
    if stagewise:
        stages = ca.reshape(W[: N * (NX + NU)], NX + NU, N)
        X = ca.horzcat(stages[:NX, :], W[N * (NX + NU) :])
        U = stages[NX:, :]
    else:
        X = ca.reshape(W[:num_x], NX, N + 1)
        U = ca.reshape(W[num_x:], NU, N)
    arguments = [X[:, :N], U, X[:, 1:]]
    if used:
        arguments.append(ca.vertcat(*[P[i] for i in used]))  # broadcast to every interval
    D = defects(*arguments)
    x0_constraint = X[:, 0] - P[:NX]
    w_order = g_order = None
    if stagewise:
        g = ca.vertcat(D[:, 0], x0_constraint, ca.vec(D[:, 1:]))
        f = cost(ca.vertcat(ca.vec(X), ca.vec(U)), P)
        w_order = _stagewise_order(config, num_x)
        # g = [x_0 − x̂; d_0; d_1; ...] becomes [d_0; x_0 − x̂; d_1; ...].
        g_order = np.r_[
            np.arange(NX, 2 * NX), np.arange(NX), np.arange(2 * NX, transcription.num_g)
        ]
    else:
        g = ca.vertcat(x0_constraint, ca.vec(D))
        f = cost(W, P)
    mapped = ca.Function("nlp", [W, P], [f, g], ["x", "p"], ["f", "g"])

    # The same f and g as the Transcription's at a fixed, generic point (p >= 0: a
    # payload's mass is one of the parameters).
    generator = np.random.default_rng(0)
    w_test = generator.uniform(-1.0, 1.0, num_w)
    p_test = generator.uniform(0.0, 1.0, num_p)
    expected = np.concatenate([np.asarray(v, dtype=float).ravel() for v in oracle(w_test, p_test)])
    z_test = w_test if w_order is None else w_test[w_order]
    got = np.concatenate([np.asarray(v, dtype=float).ravel() for v in mapped(z_test, p_test)])
    if g_order is not None:
        expected[1:] = expected[1:][g_order]
    tolerance = 1e-12 * (1.0 + np.max(np.abs(expected)))
    if not (np.all(np.isfinite(expected)) and np.max(np.abs(got - expected)) <= tolerance):
        raise RuntimeError(
            "mapped_nlp: the mapped NLP differs from the Transcription's (are its intervals "
            "not all the same function?)"
        )

    return MappedNlp(mapped, w_order, g_order)


def _sqp_solver_options(config: NmpcConfig, options: SqpOptions, hessian) -> dict:
    """``nlpsol("sqpmethod")``'s options for ``config`` and ``options`` (``hessian``: the
    ``hess_lag`` Function, or None for the exact Hessian)."""
    N, NX, NU = config.horizon, config.nx, config.nu
    qpsol_options = {
        "qrqp": {"print_iter": False, "print_header": False, "print_info": False},
        "daqp": {},
        "osqp": {"osqp": {"verbose": False, "eps_abs": 1e-10, "eps_rel": 1e-10}},
        "qpoases": {"printLevel": "none"},
        # The stage structure of mapped_nlp(stagewise=True): N + 1 stages of 2n states,
        # n inputs (none at the last), and x_0 = x̂ as stage 0's n general constraints.
        "hpipm": {"N": N, "nx": [NX] * (N + 1), "nu": [NU] * N + [0], "ng": [NX] + [0] * N},
    }[options.qpsol]
    solver_options = {
        "qpsol": options.qpsol,
        "qpsol_options": {**qpsol_options, "error_on_fail": False},
        "print_time": False,
        "print_header": False,
        "print_iteration": False,
        "print_status": False,
        "record_time": True,
        "error_on_fail": False,
        # NaNs met far from the optimum are failures the checks handle; not stderr noise.
        "show_eval_warnings": False,
        "tol_pr": config.tolerance,
        "tol_du": config.tolerance,
        "max_iter": config.max_iter,
    }
    if options.mode == "rti":
        # One full step: no line search, which could shorten the step and
        # leave x_0 ≠ x̂ (the QP satisfies the linear constraint x_0 = x̂).
        solver_options.update(max_iter=1, max_iter_ls=0)
    # The exact Hessian goes to the QP without convexification: measured,
    # "regularize" stops SQP from converging within 100 iterations on this
    # OCP, and "eigen-clip" crashes CasADi 3.8's status report. An indefinite
    # QP that qrqp cannot solve is caught by the checks and the fallback.
    if hessian is not None:
        solver_options["hess_lag"] = hessian
    return solver_options


def _sqp_nlpsol(name: str, oracle: ca.Function, hessian, solver_options: dict, jit: str, flags):
    """(sqpmethod ``name`` of ``oracle``, JIT on, loaded from the disk cache); ``jit``
    "auto", "on" or "off", ``flags`` the C compiler's."""
    compiler = _c_compiler()
    if jit != "off" and compiler is not None:
        jit_options = {
            "jit": True,
            "jit_cleanup": False,
            "compiler": "shell",
            # A saved solver refers to its library by path (nothing written on loading).
            "jit_serialize": "link",
            "jit_options": {"compiler": compiler, "flags": list(flags), "verbose": False,
                            "cleanup": False},
        }  # fmt: skip
        cached = _cached_solver_path(oracle, hessian, {**solver_options, **jit_options})
        solver = _load_cached_solver(cached)
        if solver is not None:
            return solver, True, True
        # The library goes into the cache (a folder of its own beside the saved solver,
        # kept), else into this process's temporary folder (removed at exit).
        directory = None
        if cached is not None:
            try:
                cached.with_suffix("").mkdir(parents=True, exist_ok=True)
                directory = str(cached.with_suffix(""))
            except OSError:  # a cache that cannot be written: this process's build only
                cached = None
        if directory is None:
            directory = _jit_directory_path()
        jit_options["jit_options"]["directory"] = directory + os.sep
        working_folder = os.getcwd()
        try:
            os.chdir(directory)
            solver = ca.nlpsol(name, "sqpmethod", oracle, {**solver_options, **jit_options})
            if cached is not None:
                _save_cached_solver(solver, cached)
            return solver, True, False
        except RuntimeError as error:
            if jit == "on":
                raise
            warnings.warn(
                f"SqpBackend: JIT compilation failed ({str(error).splitlines()[-1]}); "
                "running without JIT, about 2x slower",
                RuntimeWarning,
                stacklevel=3,
            )
        finally:
            os.chdir(working_folder)
    elif jit == "on":
        raise RuntimeError("SqpOptions.jit = 'on' but no C compiler (gcc, cc, clang) found")
    return ca.nlpsol(name, "sqpmethod", oracle, solver_options), False, False


def _oracle_and_jit(config: NmpcConfig, options: SqpOptions) -> tuple[str, str]:
    """The oracle ("inline" or "mapped") and the JIT choice (``options.jit``, or "off")
    that ``options`` pick for ``config``.

    "auto" maps the intervals from ``mapped_min_horizon`` on when the JIT compiles (the
    point of mapping: compiled code of one interval whatever N), and always for HPIPM
    (its stage layout). The JIT's "auto" compiles an inline NLP up to ``jit_max_horizon``,
    a mapped one at any N; either only for arms of at most ``jit_max_joints`` joints.
    """
    compiles = (
        options.jit != "off"
        and config.num_joints <= options.jit_max_joints
        and _c_compiler() is not None
    )
    oracle = options.oracle
    if oracle == "auto":
        long_horizon = config.horizon >= options.mapped_min_horizon
        oracle = "mapped" if options.qpsol == "hpipm" or (long_horizon and compiles) else "inline"
    jit = options.jit  # "auto" stays "auto": a failed build then warns instead of raising
    if jit == "auto" and not (
        config.num_joints <= options.jit_max_joints
        and (oracle == "mapped" or config.horizon <= options.jit_max_horizon)
    ):
        jit = "off"
    return oracle, jit


def _gauss_newton_hessian(transcription: Transcription, w_order: np.ndarray | None):
    """The Transcription's constant Gauss-Newton ``hess_lag`` with its rows and columns in
    the solver's variable order (w_order, or w's own if None)."""
    hessian = transcription.gauss_newton_hessian()
    if w_order is None:
        return hessian
    H = hessian(0, 0, 1, 0)[w_order.tolist(), w_order.tolist()]  # σ·∇²f at σ = 1
    z, p = ca.SX.sym("x", transcription.num_w), ca.SX.sym("p", transcription.num_p)
    lam_f, lam_g = ca.SX.sym("lam_f"), ca.SX.sym("lam_g", transcription.num_g)
    return ca.Function(
        "hess_gauss_newton",
        [z, p, lam_f, lam_g],
        [lam_f * H],
        ["x", "p", "lam_f", "lam_g"],
        ["hess_gamma_x_x"],
    )


class SqpBackend(TranscribedBackend):
    """The OCP solved by CasADi's ``sqpmethod`` with IPOPT as the safety net.

    Same NLP (a :class:`~drake_arm.controllers.transcription.Transcription`,
    built here or given as ``transcription``, see :class:`CasadiBackend`),
    bounds, warm start (primal plan and multipliers, shifted) and
    ``linearize_about`` as :class:`CasadiBackend`; see the module docstring
    for the method, the checks and the fallback. ``jit_enabled`` tells
    whether the solver runs compiled code; ``ipopt`` is the
    :class:`CasadiBackend` on the same Transcription that solves the
    rejected samples (and RTI's first one).
    """

    def __init__(
        self,
        config: NmpcConfig,
        model: ArmModel | None = None,
        *,
        options: SqpOptions = SqpOptions(),
        linearize_about=None,
        transcription: Transcription | None = None,
    ):
        super().__init__(
            config, model, linearize_about=linearize_about, transcription=transcription
        )
        transcription = self._transcription
        if not isinstance(options, SqpOptions):
            raise TypeError(f"options must be an SqpOptions, got {type(options).__name__}")
        if options.mode == "rti" and not config.warm_start:
            raise ValueError(
                "SqpOptions.mode = 'rti' needs NmpcConfig.warm_start = True: a real-time "
                "iteration refines the previous sample's plan"
            )
        self._options = options
        # IPOPT on the same NLP, built now when a run can need it (the fallback, and
        # RTI's cold first sample): building it inside a control step would stall
        # that step (about 40 ms at N = 5, 1 s at N = 100). Else built on first use.
        if options.fallback or options.mode == "rti":
            self._ipopt_backend()
        # The NLP's bounds on w as numpy vectors.
        self._lower, self._upper = transcription.lower, transcription.upper
        # w_min <= w <= w_max is every bound at once (x_0 free); NaN fails it too.
        self._w_min = self._lower - options.bound_tolerance
        self._w_max = self._upper + options.bound_tolerance
        self._active_tolerance = ACTIVE_TOLERANCE
        rest = transcription.linearize_about
        # Only the options that shape the solver; fallback and the checks do not.
        self._oracle_choice, jit = _oracle_and_jit(config, options)
        self._jit_choice = jit
        solver_choice = (options.mode, options.hessian, options.qpsol, self._oracle_choice, jit)
        key = (config, self._model.key, rest, solver_choice, options.jit_flags)
        if key not in _SOLVER_CACHE:
            if len(_SOLVER_CACHE) >= _SOLVER_CACHE_SIZE:
                _SOLVER_CACHE.pop(next(iter(_SOLVER_CACHE)))
            _SOLVER_CACHE[key] = self._build_solver()
        self._solver, self._jit_enabled, w_order, g_order, self._jit_loaded = _SOLVER_CACHE[key]
        # The solver's layout: w's and g's own (orders None), or HPIPM's stage by stage,
        # z = w[w_order], g_z = g[g_order]; the arrays are permuted on the way in and out.
        self._w_order, self._g_order = w_order, g_order
        if w_order is not None:
            self._w_inverse, self._g_inverse = np.argsort(w_order), np.argsort(g_order)

        # Preallocated in/out arrays for Function.buffer(); every input that
        # changes is overwritten at each solve, so nothing carries over.
        self._inputs, self._outputs, self._buffer, self._evaluate = _bound_buffer(self._solver)
        if w_order is None:
            self._inputs["lbx"][:] = self._lower
            self._inputs["ubx"][:] = self._upper
            self._guess = self._inputs["x0"]  # the guess is written in place
        else:
            self._inputs["lbx"][:] = self._lower[w_order]
            self._inputs["ubx"][:] = self._upper[w_order]
            self._guess = np.zeros(transcription.num_w)
        # lbg = ubg = 0: every constraint is an equality (x_0 = x̂, the defects).

        # The RK4 model for shifting warm starts, as a buffered CasADi Function:
        # ~3 µs a call against ~30 µs for the numpy evaluation of dynamics.py.
        self._step = _BufferedStep(transcription.step_function, config.nx, config.nu)
        # The terminal hold's SQP (and IPOPT's hold, its fallback), built now when the OCP
        # has the hold: building them inside the first hold sample would stall it (~1 s).
        self._hold: _HoldSqp | None = None
        if config.terminal_hold is not None:
            if options.hold_solver == "sqp":
                self._hold = prepared_hold(self, options, options.fallback)
            else:  # IPOPT's hold answers every hold sample
                self._ipopt_backend()._hold()

    def model_step(self, x: np.ndarray, u: np.ndarray) -> np.ndarray:
        """x_{k+1} = RK4(x_k, u_k, h) (or the linear model), from the compiled expression."""
        return self._step(x, u)

    def shift(self, solution: OcpSolution, x0: np.ndarray | None = None) -> OcpSolution:
        """Shift the primal plan and the multipliers (SQP's or IPOPT's) by one node."""
        return self._transcription.shift_warm_start(solution, x0, step=self.model_step)

    @property
    def ipopt(self) -> CasadiBackend:
        """The IPOPT backend on the same Transcription (the fallback; built on first use
        when ``options`` never needs it)."""
        return self._ipopt_backend()

    @property
    def options(self) -> SqpOptions:
        return self._options

    @property
    def variable_bounds(self) -> tuple[np.ndarray, np.ndarray]:
        """(lower, upper) bounds on w = [vec(X); vec(U)], as numpy vectors."""
        return self._lower, self._upper

    @property
    def solver(self):
        """The CasADi ``sqpmethod`` Function (nlpsol inputs and outputs; with
        ``qpsol="hpipm"`` in the stage-wise order of :func:`mapped_nlp`)."""
        return self._solver

    @property
    def jit_loaded(self) -> bool:
        """Whether the compiled solver was loaded from the on-disk cache (a process that
        built it before saved it there) rather than compiled now."""
        return self._jit_loaded

    @property
    def jit_enabled(self) -> bool:
        """True if the solver's functions run as compiled C code."""
        return self._jit_enabled

    @property
    def oracle(self) -> str:
        """How the solver's NLP functions are built: "inline" or "mapped" (see ORACLES)."""
        return self._oracle_choice

    def _build_solver(self) -> tuple[ca.Function, bool, np.ndarray | None, np.ndarray | None, bool]:
        """(sqpmethod Function, JIT on, w_order, g_order, loaded from the disk cache) for
        this backend's choices."""
        transcription = self._transcription
        gauss_newton = self._options.hessian == "gauss-newton"
        w_order = g_order = None
        if self._oracle_choice == "inline":
            oracle = transcription.oracle
            hessian = transcription.gauss_newton_hessian() if gauss_newton else None
        else:
            mapped = mapped_nlp(transcription, stagewise=self._options.qpsol == "hpipm")
            oracle, w_order, g_order = mapped.oracle, mapped.w_order, mapped.g_order
            hessian = _gauss_newton_hessian(transcription, w_order) if gauss_newton else None
        solver_options = _sqp_solver_options(self._config, self._options, hessian)
        solver, jit_enabled, loaded = _sqp_nlpsol(
            "nmpc_sqp", oracle, hessian, solver_options, self._jit_choice, self._options.jit_flags
        )
        return solver, jit_enabled, w_order, g_order, loaded

    def solve(self, problem: OcpProblem, warm_start: OcpSolution | None = None) -> OcpSolution:
        N, options = self._config.horizon, self._options
        if problem.horizon != N:
            raise ValueError(
                f"problem has horizon {problem.horizon}; this backend was built for {N}"
            )
        cold = warm_start is None or not self._config.warm_start
        if problem.hold:
            # The terminal hold (NmpcConfig.terminal_hold): its own NLP.
            if options.hold_solver == "sqp":
                return self._solve_hold(problem, warm_start)
            return _as_sqp_solution(
                self._ipopt_backend().solve(problem, warm_start),
                fallback=False,
                fast_status=HOLD_STATUS,
            )
        if cold and options.mode == "rti":
            # No plan to refine (the first sample of a run): converge once with IPOPT.
            return _as_sqp_solution(
                self._ipopt_backend().solve(problem, None),
                fallback=False,
                fast_status="RTI_Cold_Start",
            )
        X_guess, U_guess = self.initial_guess(problem, warm_start)
        data = None if cold else warm_start.warm_start_data
        multipliers = data if isinstance(data, Multipliers) else None

        inputs, outputs = self._inputs, self._outputs
        transcription = self._transcription
        num_x = transcription.num_x
        guess = self._guess  # inputs["x0"] itself in w's layout
        guess[:num_x] = X_guess.ravel()
        guess[num_x:] = U_guess.ravel()
        transcription.parameters(problem, out=inputs["p"])
        if multipliers is None:
            inputs["lam_x0"][:] = 0.0
            inputs["lam_g0"][:] = 0.0
        else:
            # lam_x only where the guess is at its bound (see _at_bound).
            at_bound = _at_bound(guess, self._lower, self._upper)
            if self._w_order is None:
                np.multiply(multipliers.lam_x, at_bound, out=inputs["lam_x0"])
                inputs["lam_g0"][:] = multipliers.lam_g
            else:
                inputs["lam_x0"][:] = (multipliers.lam_x * at_bound)[self._w_order]
                inputs["lam_g0"][:] = multipliers.lam_g[self._g_order]
        if self._w_order is not None:
            inputs["x0"][:] = guess[self._w_order]

        start = time.perf_counter()
        self._evaluate()
        fast_time = time.perf_counter() - start
        if options.mode == "rti":
            stats, iterations = None, 1  # one step by construction; the checks judge it
        else:
            try:
                stats = self._buffer.stats()
            except RuntimeError:  # seen in CasADi 3.8 when a QP fails in some paths
                stats = {"success": False, "iter_count": 0, "return_status": "Unknown_Status"}
            iterations = int(stats["iter_count"])

        w, lam_x, lam_g, g = self._solution_arrays()
        X, U = transcription.unpack(w)
        reject = self._reject_reason(stats, w, g)
        status = RTI_STATUS if stats is None else str(stats["return_status"])
        cost = float(outputs["f"][0])
        return fast_answer(self, self._options.fallback, problem, warm_start, reject, status,
                           iterations, fast_time, X, U, cost,
                           lambda: Multipliers(lam_x, lam_g))  # fmt: skip

    def lean_step(self, reference: ca.Function, shifts: int, statistics,
                  statistics_size: int) -> FastLeanStep:  # fmt: skip
        """The NmpcController's usual sample in three buffered calls (:class:`FastLeanStep`,
        sharing this backend's solver buffers); in w's own layout only (ValueError for
        HPIPM's stage-wise one)."""
        if self._w_order is not None:
            raise ValueError(
                "SqpBackend.lean_step: only in w's own layout, not qpsol = 'hpipm''s "
                f"stage-wise one (oracle {self._oracle_choice!r})"
            )
        return FastLeanStep(self, reference, shifts, statistics, statistics_size)

    def _hold_sqp(self) -> _HoldSqp:
        """The SQP on the terminal hold's NLP (built in __init__ when the OCP has the hold)."""
        if self._hold is None:
            self._hold = _HoldSqp(self._transcription, self._options)
        return self._hold

    def _solve_hold(self, problem: OcpProblem, warm_start: OcpSolution | None) -> SqpSolution:
        return solve_hold(self, self._hold_sqp(), problem, warm_start, self._options.fallback)

    def _solution_arrays(self) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
        """The solver's (x, lam_x, lam_g, g) in w's and g's layouts, as new arrays (g: a view
        when the layouts are the same)."""
        outputs = self._outputs
        if self._w_order is None:
            return (
                outputs["x"].copy(),
                outputs["lam_x"].copy(),
                outputs["lam_g"].copy(),
                outputs["g"],
            )
        w_inverse, g_inverse = self._w_inverse, self._g_inverse
        return (
            outputs["x"][w_inverse],
            outputs["lam_x"][w_inverse],
            outputs["lam_g"][g_inverse],
            outputs["g"][g_inverse],
        )

    def _reject_reason(self, stats: dict | None, w: np.ndarray, g: np.ndarray) -> str | None:
        """Why the fast plan w = [vec(X); vec(U)] (constraints g) must not be used, or None."""
        reason = _rejected(stats, w, self._w_min, self._w_max)
        if reason is not None:
            return reason
        if self._options.mode == "rti":
            # A solved QP meets its linear constraints exactly: x_0 = x̂ and the
            # linearised dynamics; the nonlinear defects are second order in the step.
            NX = self._config.nx
            # "not <=": a NaN residual fails too (NaN > tol is False).
            if not np.max(np.abs(g[:NX])) <= self._options.bound_tolerance:
                return "RTI_QP_Failed"
            if not np.max(np.abs(g[NX:])) <= self._options.rti_defect_limit:
                return "RTI_Defect"
        return None


class _HoldSqp:
    """The SQP of an :class:`SqpBackend` on its transcription's terminal-hold NLP
    (:meth:`~drake_arm.controllers.transcription.Transcription.hold_nlp`), called through
    ``Function.buffer()``.

    Always converged (an RTI backend too: the hold is the guard that keeps the arm
    up) and always Gauss-Newton: the cost's constant Hessian, with
    :data:`HOLD_REGULARIZATION` on the extra variables, in which the cost is linear. The
    exact Hessian of the hold's Lagrangian is indefinite (the holding-torque condition's
    curvature times multipliers of ~400): measured, its SQP did not converge in 100
    iterations where Gauss-Newton converges in 14-19 from a cold start. qrqp solves the
    QPs (HPIPM's stage-wise layout has no place for the extra variables). The JIT as the
    backend's, for the inline NLP only (above ``mapped_min_horizon`` it runs uncompiled).
    """

    def __init__(self, transcription: Transcription, options: SqpOptions = SqpOptions()):
        config = transcription.config
        self.hold = hold = transcription.hold_nlp()
        self.num_w = transcription.num_w
        nlp = hold.nlp
        oracle = ca.Function("nlp_hold", [nlp["x"], nlp["p"]], [nlp["f"], nlp["g"]],
                             ["x", "p"], ["f", "g"])  # fmt: skip
        w = ca.SX.sym("w", oracle.size1_in(0))
        p = ca.SX.sym("p", oracle.size1_in(1))
        lam_f, lam_g = ca.SX.sym("lam_f"), ca.SX.sym("lam_g", oracle.size1_out(1))
        H = ca.DM(ca.evalf(ca.hessian(oracle(w, p)[0], w)[0]))
        extra = np.concatenate([np.zeros(self.num_w), np.full(hold.num_extra_w, 1.0)])
        H = H + ca.diag(ca.DM(HOLD_REGULARIZATION * extra))
        hessian = ca.Function("hess_hold_gauss_newton", [w, p, lam_f, lam_g], [lam_f * H],
                              ["x", "p", "lam_f", "lam_g"], ["hess_gamma_x_x"])  # fmt: skip
        oracle_choice, jit = _oracle_and_jit(config, options)
        if oracle_choice == "mapped":  # the inline hold NLP's build grows ~N²
            jit = "off"
        options = dataclasses.replace(
            options,
            mode="converged",
            qpsol="qrqp" if options.qpsol == "hpipm" else options.qpsol,
        )
        solver_options = _sqp_solver_options(config, options, hessian)
        # Bounded work before IPOPT takes over (measured in the fall study's closed loops:
        # 99 % of the accepted hold solves take at most 33 SQP iterations).
        solver_options["max_iter"] = min(solver_options["max_iter"], HOLD_MAX_ITER)
        # The hold's multipliers are of the order of its penalty (1e3: ~430 measured), and
        # sqpmethod's dual test is absolute: the tolerance scaled alike (IPOPT scales its
        # own by the multipliers' size). Unscaled, converged plans (primal 1e-14, dual 1e-6
        # at a cost of 1.7e3) stopped as Search_Direction_Becomes_Too_Small.
        solver_options["tol_du"] = solver_options["tol_du"] * HOLD_PENALTY
        if options.qpsol == "qrqp":
            solver_options["qpsol_options"] = {
                **solver_options["qpsol_options"],
                "max_iter": HOLD_QP_MAX_ITER,
            }
        self.solver, self.jit_enabled, _ = _sqp_nlpsol(
            "nmpc_hold_sqp", oracle, hessian, solver_options, jit, options.jit_flags
        )
        self.inputs, self.outputs, self._buffer, self._evaluate = _bound_buffer(self.solver)
        self.lower = np.asarray(hold.lower).ravel()
        self.upper = np.asarray(hold.upper).ravel()
        self.inputs["lbx"][:] = self.lower
        self.inputs["ubx"][:] = self.upper
        self.inputs["lbg"][:] = np.asarray(hold.lower_g).ravel()
        self.inputs["ubg"][:] = np.asarray(hold.upper_g).ravel()
        tolerance = options.bound_tolerance
        self._w_min, self._w_max = self.lower - tolerance, self.upper + tolerance
        self._g_min = self.inputs["lbg"] - tolerance
        self._g_max = self.inputs["ubg"] + tolerance
        self._transcription = transcription

    def solve(self, problem, X_guess, U_guess, multipliers: Multipliers | None):
        """(wall time, stats, w', lam_x', lam_g') of the hold from the guess: the slacks at
        0, the holding torque at the plan's last input (as IPOPT's hold)."""
        inputs, num_w = self.inputs, self.num_w
        guess = inputs["x0"]
        nu = U_guess.shape[1]
        num_x = self._transcription.num_x
        guess[:num_x] = X_guess.ravel()
        guess[num_x:num_w] = U_guess.ravel()
        guess[num_w : num_w + 2 * nu] = 0.0
        guess[num_w + 2 * nu :] = U_guess[-1]
        self._transcription.parameters(problem, out=inputs["p"])
        if multipliers is None:
            inputs["lam_x0"][:] = 0.0
            inputs["lam_g0"][:] = 0.0
        else:  # as the plan's solve: lam_x kept only where the guess is at its bound
            at_bound = _at_bound(guess[:num_w], self.lower[:num_w], self.upper[:num_w])
            np.multiply(multipliers.lam_x, at_bound, out=inputs["lam_x0"][:num_w])
            num_g = multipliers.lam_g.size
            inputs["lam_g0"][:num_g] = multipliers.lam_g
            if multipliers.hold_x is None:  # the previous sample had no hold
                inputs["lam_x0"][num_w:] = 0.0
                inputs["lam_g0"][num_g:] = 0.0
            else:
                inputs["lam_x0"][num_w:] = multipliers.hold_x
                inputs["lam_g0"][num_g:] = multipliers.hold_g
        start = time.perf_counter()
        self._evaluate()
        elapsed = time.perf_counter() - start
        try:
            stats = self._buffer.stats()
        except RuntimeError:  # as the plan's solve
            stats = {"success": False, "iter_count": 0, "return_status": "Unknown_Status"}
        outputs = self.outputs
        return (
            elapsed,
            stats,
            outputs["x"].copy(),
            outputs["lam_x"].copy(),
            outputs["lam_g"].copy(),
        )

    def reject_reason(self, stats: dict, w: np.ndarray) -> str | None:
        """Why the hold's answer w' must not be used, or None (as the plan's checks: the
        solver's success, every bound, and here the hold's inequalities too)."""
        reason = _rejected(stats, w, self._w_min, self._w_max)
        if reason is not None:
            return reason
        g = self.outputs["g"]
        if not np.all((g >= self._g_min) & (g <= self._g_max)):
            return "Hold_Infeasible"
        return None


def fast_answer(
    backend, fallback: bool, problem, warm_start, reject, status, iterations, fast_time, X, U,
    cost, multipliers, label: str | None = None,
) -> SqpSolution:  # fmt: skip
    """A fast solver's plan (X, U) as the solution when accepted (``reject`` None) or kept
    because ``fallback`` is off (then ``reject`` is its status); else the IPOPT answer of
    ``backend`` (a TranscribedBackend) to the same problem from the same warm start (the
    previous good plan), flagged. ``multipliers()`` gives the accepted plan's warm start;
    ``label`` its ``fast_status`` (default: ``status``)."""
    accepted = reject is None
    if not accepted:
        status = reject
    fast_status = label if accepted and label is not None else status
    if accepted or not fallback:
        # An accepted plan is finite and within the bounds; a rejected one (kept because
        # the fallback is off) may not be, hence nan_to_num before the clip.
        return SqpSolution(
            u0=np.clip(np.nan_to_num(U[0], nan=0.0), *backend.config.torque_bounds()),
            U=U,
            X=X,
            cost=cost,
            success=accepted,
            status=status,
            iterations=iterations,
            solve_time=fast_time,
            warm_start_data=multipliers() if accepted else None,
            fast_status=fast_status,
            fast_iterations=iterations,
            fast_solve_time=fast_time,
        )
    reference = backend._ipopt_backend().solve(problem, warm_start)
    return _as_sqp_solution(
        reference,
        fallback=True,
        fast_status=status,
        fast_iterations=iterations,
        fast_solve_time=fast_time,
        solve_time=fast_time + reference.solve_time,
    )


def prepared_hold(backend, options: SqpOptions, fallback: bool) -> _HoldSqp:
    """The hold SQP of ``backend`` (a TranscribedBackend) for its transcription, with
    IPOPT's hold built too when ``fallback`` (so that no hold sample builds either)."""
    hold = _HoldSqp(backend.transcription, options)
    if fallback:
        backend._ipopt_backend()._hold()
    return hold


def solve_hold(backend, hold: _HoldSqp, problem, warm_start, fallback: bool) -> SqpSolution:
    """A terminal-hold sample of ``backend`` (a TranscribedBackend) by ``hold``, from the
    backend's initial guess and the warm start's multipliers, checked; IPOPT's hold if
    rejected and ``fallback``."""
    cold = warm_start is None or not backend.config.warm_start
    X_guess, U_guess = backend.initial_guess(problem, warm_start)
    data = None if cold else warm_start.warm_start_data
    multipliers = data if isinstance(data, Multipliers) else None
    fast_time, stats, w, lam_x, lam_g = hold.solve(problem, X_guess, U_guess, multipliers)
    transcription = backend.transcription
    num_w, num_g = transcription.num_w, transcription.num_g
    X, U = transcription.unpack(w[:num_w])
    return fast_answer(
        backend, fallback, problem, warm_start, hold.reject_reason(stats, w),
        str(stats["return_status"]), int(stats["iter_count"]), fast_time, X, U,
        float(hold.outputs["f"][0]),
        # The plan's multipliers, and the hold's own apart (as IPOPT's hold).
        lambda: Multipliers(lam_x[:num_w], lam_g[:num_g], lam_x[num_w:], lam_g[num_g:]),
        label=HOLD_STATUS,
    )  # fmt: skip


class _BufferedStep:
    """x⁺ = F(x, u) through a ``FunctionBuffer`` bound to preallocated arrays."""

    def __init__(self, function: ca.Function, nx: int, nu: int):
        self._function = function  # keeps the Function alive for the buffer
        self._io = np.zeros(nx), np.zeros(nu), np.zeros(nx)
        self._buffer, self._evaluate = function.buffer()
        for i, array in enumerate(self._io[:2]):
            self._buffer.set_arg(i, memoryview(array))
        self._buffer.set_res(0, memoryview(self._io[2]))

    def __call__(self, x: np.ndarray, u: np.ndarray) -> np.ndarray:
        x_in, u_in, x_next = self._io
        x_in[:] = x
        u_in[:] = u
        self._evaluate()
        return x_next.copy()


def _as_sqp_solution(solution: OcpSolution, **fields) -> SqpSolution:
    """``solution`` (e.g. IPOPT's) as an :class:`SqpSolution` with ``fields`` set."""
    values = {f.name: getattr(solution, f.name) for f in dataclasses.fields(OcpSolution)}
    values.update(fields)
    return SqpSolution(**values)


class FatropBackend(TranscribedBackend):
    """The same NLP solved by fatrop, CasADi's structure-exploiting interior-point solver.

    For measurement (``benchmarks/fast_nmpc.py``): fatrop needs the variables
    stage by stage (x_0, u_0, x_1, ..., x_N), so the shared
    :class:`~drake_arm.controllers.transcription.Transcription` (built here or
    given as ``transcription``) is composed with that permutation. Primal warm
    start only (fatrop through CasADi takes no multiplier warm start), no
    fallback: a failed solve is reported with ``success=False`` and a clipped
    u_0, as :class:`CasadiBackend` does.
    """

    def __init__(
        self,
        config: NmpcConfig,
        model: ArmModel | None = None,
        *,
        linearize_about=None,
        transcription: Transcription | None = None,
    ):
        super().__init__(
            config, model, linearize_about=linearize_about, transcription=transcription
        )
        transcription = self._transcription
        NX, NU = config.nx, config.nu
        N = config.horizon
        # order[i] = index in w of the i-th stage-wise variable z_i.
        order = []
        for k in range(N + 1):
            order += range(NX * k, NX * (k + 1))
            if k < N:
                start = transcription.num_x + NU * k
                order += range(start, start + NU)
        self._order = np.array(order)
        oracle = transcription.oracle
        z = ca.SX.sym("z", oracle.size1_in(0))
        p = ca.SX.sym("p", oracle.size1_in(1))
        w = ca.SX.zeros(oracle.size1_in(0))
        w[self._order.tolist()] = z
        cost, constraints = oracle(w, p)
        stagewise = ca.Function("nlp", [z, p], [cost, constraints], ["x", "p"], ["f", "g"])
        self._solver = ca.nlpsol(
            "nmpc_fatrop",
            "fatrop",
            stagewise,
            {
                "structure_detection": "auto",
                "equality": [True] * constraints.size1(),  # x_0 = x̂ and the defects
                "expand": True,
                "print_time": False,
                "record_time": True,
                "error_on_fail": False,
                "fatrop": {"print_level": 0, "tol": config.tolerance, "max_iter": config.max_iter},
            },
        )
        lower = transcription.lower[self._order]
        upper = transcription.upper[self._order]
        self._inputs, self._outputs, self._buffer, self._evaluate = _bound_buffer(self._solver)
        self._inputs["lbx"][:] = lower
        self._inputs["ubx"][:] = upper

    def solve(self, problem: OcpProblem, warm_start: OcpSolution | None = None) -> OcpSolution:
        N = self._config.horizon
        if problem.horizon != N:
            raise ValueError(
                f"problem has horizon {problem.horizon}; this backend was built for {N}"
            )
        if problem.hold:  # the terminal hold (NmpcConfig.terminal_hold) is IPOPT's NLP
            return self._ipopt_backend().solve(problem, warm_start)
        transcription = self._transcription
        X_guess, U_guess = self.initial_guess(problem, warm_start)
        w_guess = transcription.pack(X_guess, U_guess)
        self._inputs["x0"][:] = w_guess[self._order]
        self._inputs["p"][:] = transcription.parameters(problem)
        start = time.perf_counter()
        self._evaluate()
        solve_time = time.perf_counter() - start
        stats = self._buffer.stats()
        w = np.empty_like(w_guess)
        w[self._order] = self._outputs["x"]
        X, U = transcription.unpack(w)
        success = bool(stats["success"]) and bool(np.all(np.isfinite(w)))
        limit = np.array(self._config.torque_limit)
        return OcpSolution(
            u0=np.clip(np.nan_to_num(U[0], nan=0.0), -limit, limit),
            U=U,
            X=X,
            cost=float(self._outputs["f"][0]),
            success=success,
            # fatrop reports an integer code (0: converged) through CasADi.
            status="Solve_Succeeded" if success else f"Fatrop_Status_{stats.get('return_status')}",
            iterations=int(stats.get("iter_count", -1)),
            solve_time=solve_time,
        )

    def shift(self, solution: OcpSolution, x0: np.ndarray | None = None) -> OcpSolution:
        """The primal plan shifted (fatrop takes no multipliers)."""
        return shift_solution(solution, x0=x0, step=self.model_step)


def _all_finite(x):
    """1 if every entry of the MX x is finite, else 0 (NaN and ±inf fail |x| < inf)."""
    return ca.sum1(ca.logic_not(ca.fabs(ca.vec(x)) < ca.inf)) == 0


class FastLeanStep:
    """The NmpcController's usual sample of a converged :class:`SqpBackend` (w's own layout)
    in three buffered calls on preallocated arrays: ``prepare``, the backend's sqpmethod
    (its own buffers) and ``finish``, with the solver's ``stats()`` read in between.

    ``prepare`` (one MX Function, x̂, preview, plan_prev -> the solver's x0, p, lam_x0,
    lam_g0 written straight into its input buffers, and [ready, clipped, excess]) is what
    the general path does before the solve, the same operations on the same numbers:
    ``reference`` (the controller's ``_FusedReference`` Function) and its tests, the
    parameters (``Transcription.parameters``), the previous plan and its multipliers
    shifted ``shifts`` nodes (``Transcription.shift_warm_start`` with the NLP's model,
    X_0 = x̂) and lam_x kept only where the guess is at its bound (``SqpBackend.solve``).
    ``plan_prev`` is packed as [w; u_0; lam_x; lam_g] (``plan``'s layout).

    ``finish`` (x, f, lam_x, lam_g, [iterations], statistics_prev -> plan, [inside],
    statistics) packs the answer, u_0 = U_0 clipped to the torque bounds, checks the plan
    (``SqpBackend._reject_reason``'s bounds, and every entry and the cost finite, as the
    controller's ``is_finite``) and, through ``statistics(info, previous)``, writes the
    controller's statistics of an accepted sample.
    """

    def __init__(self, backend: SqpBackend, reference: ca.Function, shifts: int,
                 statistics, statistics_size: int):  # fmt: skip
        transcription = backend.transcription
        config = transcription.config
        N, nx, nu = config.horizon, config.nx, config.nu
        num_x, num_w, num_g = transcription.num_x, transcription.num_w, transcription.num_g
        self.num_w, self.num_g, self.nu = num_w, num_g, nu
        width = config.preview_size // (N + 1)
        x_hat = ca.MX.sym("x_hat", nx)
        preview = ca.MX.sym("preview", config.preview_size)
        size = 2 * num_w + nu + num_g
        plan_prev = ca.MX.sym("plan_prev", size)
        checked, torque, u_ref, flags = reference(ca.reshape(preview, width, N + 1))
        excess, clipped, governed = flags[0], flags[1], flags[2]
        ready = ca.logic_and(_all_finite(x_hat), _all_finite(preview))
        ready = ca.logic_and(ready, _all_finite(torque))
        if config.reference_governor is not None:  # the governor scales this preview
            ready = ca.logic_and(ready, governed <= 0)
        if config.terminal_hold is not None:  # a hold sample: the hold SQP's
            ready = ca.logic_and(ready, ca.logic_not(excess > 0))
        if config.torque_reference == "zero":
            u_ref = ca.MX.zeros(nu, N)
        p = ca.vertcat(x_hat, ca.vec(checked), ca.vec(u_ref))
        # The warm start, shift by shift as Transcription.shift_warm_start (shift_solution:
        # the tail by the model, X_0 = x̂; shift_multipliers: lam of x_0 zeroed).
        step = transcription.step_function
        X = ca.reshape(plan_prev[:num_x], nx, N + 1)
        U = ca.reshape(plan_prev[num_x:num_w], nu, N)
        start = num_w + nu
        lam_X = ca.reshape(plan_prev[start : start + num_x], nx, N + 1)
        lam_U = ca.reshape(plan_prev[start + num_x : start + num_w], nu, N)
        lam_G = ca.reshape(plan_prev[start + num_w :], nx, N + 1)
        zero_node = ca.MX.zeros(nx, 1)
        for _ in range(shifts):
            tail = step(X[:, N], U[:, N - 1])
            ready = ca.logic_and(ready, _all_finite(tail))  # else the general path's guess
            X = ca.horzcat(X[:, 1:], tail)
            U = ca.horzcat(U[:, 1:], U[:, N - 1])
            lam_X = ca.horzcat(zero_node, lam_X[:, 2:], lam_X[:, N])
            lam_U = ca.horzcat(lam_U[:, 1:], lam_U[:, N - 1])
            lam_G = ca.horzcat(lam_G[:, 1:], lam_G[:, N])
        guess = ca.vertcat(x_hat, ca.vec(X[:, 1:]), ca.vec(U))
        lower, upper = ca.DM(backend._lower), ca.DM(backend._upper)
        tolerance = backend._active_tolerance
        at_bound = ca.logic_or(ca.fabs(guess - lower) <= tolerance,
                               ca.fabs(guess - upper) <= tolerance)  # fmt: skip
        lam_x0 = ca.vertcat(ca.vec(lam_X), ca.vec(lam_U)) * at_bound
        self.prepare_function = ca.Function(
            "fast_lean_prepare", [x_hat, preview, plan_prev],
            [guess, p, lam_x0, ca.vec(lam_G), ca.vertcat(ready, clipped != 0, excess)],
            ["x_hat", "preview", "plan_prev"], ["x0", "p", "lam_x0", "lam_g0", "flags"],
        ).expand()  # fmt: skip

        w, f, g = ca.MX.sym("x", num_w), ca.MX.sym("f"), ca.MX.sym("g", num_g)
        lam_x, lam_g = ca.MX.sym("lam_x", num_w), ca.MX.sym("lam_g", num_g)
        numbers = ca.MX.sym("numbers", 3)  # iterations, clipped, excess
        statistics_prev = ca.MX.sym("statistics_prev", statistics_size)
        w_min, w_max = ca.DM(backend._w_min), ca.DM(backend._w_max)
        inside = ca.sum1(ca.logic_not(w >= w_min) + ca.logic_not(w <= w_max)) == 0
        inside = ca.logic_and(ca.logic_and(inside, _all_finite(w)), ca.fabs(f) < ca.inf)
        options = backend.options
        self.rti = options.mode == "rti"
        if self.rti:  # _reject_reason's QP and defect tests (g finite here: else general)
            inside = ca.logic_and(inside, _all_finite(g))
            qp_solved = ca.logic_not(ca.mmax(ca.fabs(g[:nx])) > options.bound_tolerance)
            small_defects = ca.logic_not(ca.mmax(ca.fabs(g[nx:])) > options.rti_defect_limit)
            inside = ca.logic_and(inside, ca.logic_and(qp_solved, small_defects))
        self.status = RTI_STATUS if self.rti else "Solve_Succeeded"
        u_min, u_max = config.torque_bounds()
        u0 = ca.fmin(ca.fmax(w[num_x : num_x + nu], ca.DM(u_min)), ca.DM(u_max))
        info = dict(iterations=numbers[0], cost=f, clipped=numbers[1], excess=numbers[2])
        self.finish_function = ca.Function(
            "fast_lean_finish", [w, f, g, lam_x, lam_g, numbers, statistics_prev],
            [ca.vertcat(w, u0, lam_x, lam_g), inside, statistics(info, statistics_prev)],
            ["x", "f", "g", "lam_x", "lam_g", "numbers", "statistics_prev"],
            ["plan", "inside", "statistics"],
        ).expand()  # fmt: skip

        self.x_hat = np.zeros(nx)
        self.preview = np.zeros(config.preview_size)
        self.plan_prev = np.zeros(size)  # [w; u_0; lam_x; lam_g]
        self.flags = np.zeros(3)
        inputs, outputs = backend._inputs, backend._outputs
        self._prepare_buffer, self.prepare = self.prepare_function.buffer()
        for i, array in enumerate((self.x_hat, self.preview, self.plan_prev)):
            self._prepare_buffer.set_arg(i, memoryview(array))
        results = (inputs["x0"], inputs["p"], inputs["lam_x0"], inputs["lam_g0"], self.flags)
        for i, array in enumerate(results):
            self._prepare_buffer.set_res(i, memoryview(array))
        self.solver_buffer, self.solve = backend._buffer, backend._evaluate
        self.numbers = np.zeros(3)
        self.statistics_prev = np.zeros(statistics_size)
        self.plan = np.zeros(size)
        self.u0 = self.plan[num_w : num_w + nu]
        self.inside = np.zeros(1)
        self.statistics = np.zeros(statistics_size)
        self._finish_buffer, self.finish = self.finish_function.buffer()
        arguments = (outputs["x"], outputs["f"], outputs["g"], outputs["lam_x"],
                     outputs["lam_g"], self.numbers, self.statistics_prev)  # fmt: skip
        for i, array in enumerate(arguments):
            self._finish_buffer.set_arg(i, memoryview(array))
        for i, array in enumerate((self.plan, self.inside, self.statistics)):
            self._finish_buffer.set_res(i, memoryview(array))
        self._backend = backend  # keeps the solver (and its buffers) alive

    def plan_solution(self, plan: np.ndarray, numbers: tuple) -> SqpSolution:
        """The SqpSolution of a packed accepted ``plan`` (read-only), field for field as
        SqpBackend.solve's: ``numbers`` = (cost, iterations, solve_time)."""
        num_w, nu = self.num_w, self.nu
        cost, iterations, solve_time = numbers
        X, U = self._backend.transcription.unpack(plan[:num_w])
        lam = plan[num_w + nu :]
        status = self.status
        return SqpSolution(
            u0=plan[num_w : num_w + nu], U=U, X=X, cost=float(cost), success=True,
            status=status, iterations=int(iterations), solve_time=solve_time,
            warm_start_data=Multipliers(lam[:num_w], lam[num_w:]), fast_status=status,
            fast_iterations=int(iterations), fast_solve_time=solve_time,
        )  # fmt: skip
