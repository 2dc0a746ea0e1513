"""The compiled NMPC backend: one CasADi-generated C function per control step.

The OCP is the shared multiple-shooting
:class:`~drake_arm.controllers.transcription.Transcription` (same w, p, cost,
RK4 defects and bounds as the IPOPT backend). One Gauss-Newton SQP iteration
is written out in CasADi and exported to C as a whole:

1. linearise the RK4 model at every node of the current plan (x_k, u_k):
   A_k, B_k and the defect r_k = F(x_k, u_k) − x_{k+1} (CasADi's exact Jacobians);
2. condense: x_0 = x̂ is fixed, so the state steps are affine in the input steps,
   Δx = c + G·Δu (forward recursion Δx_{k+1} = A_k Δx_k + B_k Δu_k + r_k), and the QP
   is dense in Δu alone (nN variables): H = 2(GᵀQ̄G + R̄), the state bounds of
   nodes 1..N as 2nN general rows G·Δu, the torque bounds as simple bounds;
3. solve it with a dense active-set QP solver (``daqp``, statically linked into
   the library, or CasADi's own ``qrqp``);
4. expand: X ← X + [x̂ − x_0; c + G·Δu], U ← U + Δu.

``mode="rti"`` takes one such step per control sample from the shifted previous
plan (real-time iteration; the first sample, with no plan, is converged by
IPOPT). ``mode="converged"`` repeats it until the error left in the plan is
below ``config.tolerance`` (the step max |Δw| itself, or with
``stopping="contraction"``, the default, its estimate from the iteration's
contraction rate), at most ``config.max_iter`` times, inside the same C call:
iteration k + 1 runs only if iteration k has not converged (nested CasADi
conditionals, so a solve that converges in 3 steps costs 3 QPs). The C function
also returns the plan's largest RK4 defect and its cost.

The function is generated once per problem, compiled with the system C
compiler (``-O3``) into a shared library that is cached on disk under the
hash of its C source, compiler and flags (so repeated runs, processes and the
test suite compile once), loaded with ``ca.external`` and called through
``Function.buffer()`` on preallocated arrays.

Measured on the paper's OCP (N = 5, one run of ``benchmarks/vs_acados.py`` on a
loaded 2-core VM): p50 per solve 17.8 µs converged (2.6 QPs) and 6.9 µs RTI,
against acados' 46.5 and 19.0 µs (SQP and SQP_RTI, full condensing + qpOASES) in the
same run, with IPOPT's closed loop to 3e-10 rad. Building: about 3 s of C
compilation per problem at N = 5 (0.6 MB of C), then about 0.1 s to load from the
cache; at N = 10, 1.3 MB, 136 s to compile and 57 µs per solve: the dense condensing
is for short horizons (it needs ``prediction_method = "rk4"``).

``CompiledOptions.structure = "riccati"`` (the default, "auto", picks it for more than
CONDENSED_MAX_VARIABLES QP variables or the implicit midpoint rule) writes the same
Gauss-Newton step stage by stage, for n-DOF arms and long horizons
(:func:`riccati_step_functions`): one SX Function per interval linearises the NLP's own
defect (RK4, or the implicit midpoint rule with its Jacobians solved through a Schur
complement, :func:`stage_linearisation`), a Riccati recursion (backward) and the
feedback (forward) solve the QP without its bounds, each ``map``/``mapaccum``-ed over
the N intervals, so the C code is a loop over one generated stage and its arithmetic
does not grow with N. A step that would cross a bound is redone in the same call as the
bounded QP, condensed in Δu and solved by ``qpsol`` (:func:`bounded_qp_step`), so the
steps are those of the condensed structure. On the KUKA iiwa (7 DOF, implicit midpoint,
N = 10; see README, "The NMPC at 3 and 7 DOF"): about 0.5 ms per converged solve (3
steps) on an unloaded core, 1.3 MB of C compiled in 40-75 s (then cached); the 3-DOF
arm at N = 10: 0.08-0.12 ms.

The NmpcController's usual sample is one C call too (:meth:`CompiledBackend.lean_step`,
:func:`lean_step_function`): its reference check, parameters, warm-start shift, this
step and the checks below, generated into a small second library that links this one
(so the step is compiled once); the controller takes every other sample the general
way, through :meth:`CompiledBackend.solve`, with the same results bit for bit.

Safety, as in :mod:`~drake_arm.controllers.fast_backend`: a fast plan is used
only if it converged (``"converged"``), is finite, within the bounds up to
``bound_tolerance``, and its largest defect is below ``bound_tolerance``
(``"converged"``) or ``rti_defect_limit`` (``"rti"``). Else the same problem is
solved by IPOPT on the same Transcription in the same call (``fallback``), and
the :class:`~drake_arm.controllers.fast_backend.SqpSolution` says why. The
returned u_0 is always clipped into the torque bounds.
"""

from __future__ import annotations

import dataclasses
import hashlib
import math
import os
import shutil
import subprocess
import tempfile
import time
from pathlib import Path

import casadi as ca
import numpy as np

from drake_arm.arm_model import ArmModel
from drake_arm.controllers import ocp
from drake_arm.controllers.casadi_backend import CasadiBackend
from drake_arm.controllers.fast_backend import (
    HOLD_SOLVERS,
    HOLD_STATUS,
    RTI_STATUS,
    SqpOptions,
    _as_sqp_solution,
    _BufferedStep,
    _HoldSqp,
    fast_answer,
    prepared_hold,
    solve_hold,
)
from drake_arm.controllers.ocp import NmpcConfig, OcpProblem, OcpSolution, replace_plan
from drake_arm.controllers.transcription import Multipliers, TranscribedBackend, Transcription

COMPILED_MODES = ("converged", "rti")
COMPILED_QP_SOLVERS = ("daqp", "qrqp")
# How a step's QP is built and solved (see CompiledOptions.structure).
STRUCTURES = ("auto", "condensed", "riccati")
# "auto" condenses up to this many QP variables (nu·N; the paper's arm at N = 5 has 10).
CONDENSED_MAX_VARIABLES = 10
# How the converged mode decides it has converged (see control_step_function).
STOPPING_RULES = ("contraction", "step")
# Environment variable naming the folder of compiled libraries (default: the user's cache).
CACHE_ENV = "DRAKE_ARM_CACHE_DIR"

# The layout of the C function's "info" output.
INFO_NAMES = ("iterations", "converged", "step_norm", "max_defect", "cost")
_INFO = {name: i for i, name in enumerate(INFO_NAMES)}


def _check_choice(name: str, value, choices) -> None:
    if value not in choices:
        raise ValueError(
            f"CompiledOptions.{name} = {value!r} is not allowed: choose one of {tuple(choices)}"
        )


@dataclasses.dataclass(frozen=True)
class CompiledOptions:
    """How :class:`CompiledBackend` builds and checks its compiled step."""

    mode: str = "converged"  # "converged": SQP steps until max|Δw| <= tolerance; "rti": one
    qpsol: str = "daqp"  # the dense QP solver inside the C function, one of COMPILED_QP_SOLVERS
    # "contraction": stop when the estimated error left is <= tolerance; "step": when the
    # last step is (one more QP per solve; see control_step_function).
    stopping: str = "contraction"
    # "condensed": the dense QP in Δu with every bound, solved by qpsol, the whole step
    # written out (C code and build time grow fast with N and n); "riccati": stage by
    # stage, the QP's bounds checked after a Riccati recursion (a step that would need
    # them goes to the fallback); "auto": "condensed" for RK4 with at most
    # CONDENSED_MAX_VARIABLES QP variables, else "riccati".
    structure: str = "auto"
    flags: tuple[str, ...] = ("-O3",)  # C compiler flags
    fallback: bool = True  # a rejected fast plan is redone by IPOPT in the same call
    bound_tolerance: float = 1e-6  # N·m, rad, rad/s: allowed bound violation (and defect)
    rti_defect_limit: float = 0.05  # rad, rad/s: largest dynamics defect an RTI plan may have
    # The folder of cached libraries; None: $DRAKE_ARM_CACHE_DIR, else ~/.cache/drake_arm.
    cache_dir: str | None = None
    # The terminal hold's samples (NmpcConfig.terminal_hold): "sqp", the fast backend's
    # hold SQP (fast_backend._HoldSqp, with the same checks and IPOPT fallback), or "ipopt".
    hold_solver: str = "sqp"

    def __post_init__(self):
        _check_choice("mode", self.mode, COMPILED_MODES)
        _check_choice("qpsol", self.qpsol, COMPILED_QP_SOLVERS)
        _check_choice("stopping", self.stopping, STOPPING_RULES)
        _check_choice("structure", self.structure, STRUCTURES)
        _check_choice("hold_solver", self.hold_solver, HOLD_SOLVERS)
        flags = self.flags
        if isinstance(flags, str) or not all(isinstance(flag, str) for flag in flags):
            raise ValueError(
                f"CompiledOptions.flags = {flags!r} is not allowed: give a tuple of strings"
            )
        object.__setattr__(self, "flags", tuple(flags))
        if not isinstance(self.fallback, bool):
            raise ValueError(
                f"CompiledOptions.fallback = {self.fallback!r} is not allowed: give True or False"
            )
        for name in ("bound_tolerance", "rti_defect_limit"):
            value = getattr(self, name)
            if isinstance(value, bool) or not (
                isinstance(value, int | float) and math.isfinite(value) and value > 0
            ):
                raise ValueError(
                    f"CompiledOptions.{name} = {value!r} is not allowed: it must be finite and > 0"
                )
        if self.cache_dir is not None and (
            not isinstance(self.cache_dir, str | os.PathLike) or not str(self.cache_dir).strip()
        ):
            raise ValueError(
                f"CompiledOptions.cache_dir = {self.cache_dir!r} is not allowed: give a folder "
                "path or None"
            )


def structure_for(config: NmpcConfig, options: CompiledOptions) -> str:
    """The step's structure for ``config``: ``options.structure``, with "auto" resolved
    ("condensed" for the RK4 prediction with nu·N <= CONDENSED_MAX_VARIABLES, else
    "riccati")."""
    if options.structure != "auto":
        return options.structure
    small = config.nu * config.horizon <= CONDENSED_MAX_VARIABLES
    return "condensed" if small and config.prediction_method == "rk4" else "riccati"


def cache_folder(options: CompiledOptions = CompiledOptions()) -> Path:
    """Where compiled steps are kept: ``options.cache_dir``, $DRAKE_ARM_CACHE_DIR, or
    $XDG_CACHE_HOME/drake_arm/compiled (default ~/.cache/drake_arm/compiled)."""
    if options.cache_dir is not None:
        return Path(options.cache_dir).expanduser()
    if os.environ.get(CACHE_ENV):
        return Path(os.environ[CACHE_ENV]).expanduser()
    base = os.environ.get("XDG_CACHE_HOME") or os.path.join(Path.home(), ".cache")
    return Path(base) / "drake_arm" / "compiled"


def _c_compiler() -> str:
    for name in ("cc", "gcc", "clang"):
        path = shutil.which(name)
        if path is not None:
            return path
    raise RuntimeError("CompiledBackend needs a C compiler (cc, gcc or clang); none was found")


def _casadi_folder() -> Path:
    return Path(ca.__file__).resolve().parent


# --- The step as CasADi Functions -------------------------------------------------------


def _qp_options(qpsol: str) -> dict:
    """The options of the dense QP solver ``qpsol`` inside the C function."""
    options = {"error_on_fail": False}
    if qpsol == "daqp":
        # DAQP's default primal tolerance (1e-6) is the bound check's own: well inside it.
        options["daqp"] = {"primal_tol": 1e-9}
    else:
        options.update(print_iter=False, print_header=False, print_info=False)
    return options


def step_functions(
    transcription: Transcription, qpsol: str = "daqp", bound_tolerance: float = 1e-6
) -> dict[str, ca.Function]:
    """The pieces of one Gauss-Newton SQP step on ``transcription``'s NLP (module docstring).

    "prep" (w, p) -> (H, g, A, lba, uba, lbx, ubx, c, G): the condensed QP in Δu and the
    affine state steps Δx = c + G·Δu; "qp" the CasADi conic on it; "expand"
    (w, p, Δu, c, G) -> (w⁺, max|Δw|, 1 if w⁺ is within the bounds up to
    ``bound_tolerance`` else 0); "check" (w, p) -> (largest |RK4 defect|, cost);
    "step" (w, p) -> (w⁺, max|Δw|, inside), the composition (MX).
    """
    config = transcription.config
    if transcription.linearization is None and config.prediction_method != "rk4":
        raise ValueError(
            f"NmpcConfig.prediction_method = {config.prediction_method!r} is not allowed with "
            "the compiled backend's condensed step (written for the explicit 'rk4' "
            "prediction): use CompiledOptions.structure = 'riccati' or 'auto'"
        )
    N, nx, nu = config.horizon, config.nx, config.nu
    num_x, num_w, num_p = transcription.num_x, transcription.num_w, transcription.num_p
    F = transcription.step_function  # an SX Function (RK4 or the linear model)

    xs, us = ca.SX.sym("x", nx), ca.SX.sym("u", nu)
    x_next = F(xs, us)
    linearise = ca.Function(
        "linearise", [xs, us], [x_next, ca.jacobian(x_next, xs), ca.jacobian(x_next, us)]
    )

    w, p, du = ca.SX.sym("w", num_w), ca.SX.sym("p", num_p), ca.SX.sym("du", nu * N)
    X = ca.reshape(w[:num_x], nx, N + 1)
    U = ca.reshape(w[num_x:], nu, N)
    x_hat = p[:nx]
    X_ref = ca.reshape(p[nx : nx + num_x], nx, N + 1)
    U_ref = ca.reshape(p[nx + num_x :], nu, N)

    dx0 = x_hat - X[:, 0]
    dx, steps, defects = dx0, [], []
    for k in range(N):
        F_k, A_k, B_k = linearise(X[:, k], U[:, k])
        r_k = F_k - X[:, k + 1]
        defects.append(r_k)
        dx = A_k @ dx + B_k @ du[k * nu : (k + 1) * nu] + r_k
        steps.append(dx)
    Dx = ca.vertcat(*steps)  # the steps of x_1..x_N, affine in du
    G = ca.densify(ca.jacobian(Dx, du))
    c = ca.substitute(Dx, du, ca.DM.zeros(nu * N))

    Q = np.diag(config.Q)
    Q_bar = ca.DM(np.kron(np.eye(N), Q))
    Q_bar[(N - 1) * nx :, (N - 1) * nx :] = transcription.terminal_weight
    R_bar = ca.DM(np.kron(np.eye(N), np.diag(config.R)))
    X_next = ca.vec(X[:, 1:])
    e_x = X_next + c - ca.vec(X_ref[:, 1:])
    e_u = ca.vec(U) - ca.vec(U_ref)
    H = ca.densify(2 * (G.T @ Q_bar @ G) + 2 * R_bar)
    H = 0.5 * (H + H.T)
    g = 2 * (G.T @ (Q_bar @ e_x)) + 2 * (R_bar @ e_u)
    x_min, x_max = config.state_bounds()
    u_min, u_max = config.torque_bounds()
    lba = ca.DM(np.tile(x_min, N)) - (X_next + c)
    uba = ca.DM(np.tile(x_max, N)) - (X_next + c)
    lbx = ca.DM(np.tile(u_min, N)) - ca.vec(U)
    ubx = ca.DM(np.tile(u_max, N)) - ca.vec(U)
    prep = ca.Function(
        "prep", [w, p], [H, g, G, lba, uba, lbx, ubx, c, G],
        ["w", "p"], ["h", "g", "a", "lba", "uba", "lbx", "ubx", "c", "G"],
    )  # fmt: skip

    c_in = ca.SX.sym("c", nx * N)
    G_in = ca.SX.sym("G", nx * N, nu * N)
    dX = c_in + G_in @ du
    w_next = ca.vertcat(x_hat, X_next + dX, ca.vec(U) + du)
    step_norm = ca.mmax(ca.fabs(ca.vertcat(dx0, dX, du)))
    # A solved QP keeps the new plan within the bounds (its constraints are the bounds of
    # the linearised plan); a plan outside them (or NaN: every comparison is false)
    # means the QP failed. Written as comparisons, not fmax, which would skip a NaN.
    lower = ca.DM(transcription.lower) - bound_tolerance
    upper = ca.DM(transcription.upper) + bound_tolerance
    outside = ca.sum1(ca.logic_not(w_next >= lower) + ca.logic_not(w_next <= upper))
    inside = outside == 0
    expand = ca.Function("expand", [w, p, du, c_in, G_in], [w_next, step_norm, inside])

    cost, _ = transcription.oracle(w, p)
    max_defect = ca.mmax(ca.fabs(ca.vertcat(*defects)))
    check = ca.Function("check", [w, p], [max_defect, cost])

    qp = ca.conic("step_qp", qpsol, {"h": H.sparsity(), "a": G.sparsity()}, _qp_options(qpsol))
    wm, pm = ca.MX.sym("w", num_w), ca.MX.sym("p", num_p)
    data = prep(w=wm, p=pm)
    solution = qp(
        h=data["h"], g=data["g"], a=data["a"], lba=data["lba"], uba=data["uba"],
        lbx=data["lbx"], ubx=data["ubx"],
    )  # fmt: skip
    w_plus, norm, inside = expand(wm, pm, solution["x"], data["c"], data["G"])
    step = ca.Function("step", [wm, pm], [w_plus, norm, inside])
    return {"prep": prep, "qp": qp, "expand": expand, "check": check, "step": step}


def _midpoint_linearisation(config: NmpcConfig, model: ArmModel) -> ca.Function:
    """The Function "linearise" (x_k, u_k, x_{k+1}) -> (A_k, B_k, r_k, d_k) of the implicit
    midpoint defect d = x⁺ − x − h·f((x + x⁺)/2, u)
    (:func:`~drake_arm.controllers.ocp.prediction_defect`).

    Its linearisation d + D_x Δx + D_u Δu + E Δx⁺ = 0 with E = I − (h/2)·f_x solved for
    Δx⁺ = A Δx + B Δu + r: A = E⁻¹(I + (h/2)·f_x), B = E⁻¹·h·f_u, r = −E⁻¹·d. With
    f = [v; a(q, v, u)], E = [[I, −(h/2)·I], [−(h/2)·a_q, I − (h/2)·a_v]] is solved through
    its Schur complement S = I − (h/2)·a_v − (h²/4)·a_q (n × n): E [y₁; y₂] = [b₁; b₂] is
    y₂ = S⁻¹(b₂ + (h/2)·a_q b₁), y₁ = b₁ + (h/2)·y₂. One evaluation of f and its
    Jacobians per interval (CasADi's exact ones).
    """
    nx, nu, h = config.nx, config.nu, config.h
    n = nx // 2
    xm, um = ca.SX.sym("xm", nx), ca.SX.sym("um", nu)
    f_m = model.forward_dynamics(xm, um)
    at_midpoint = ca.Function(
        "midpoint_dynamics", [xm, um], [f_m, ca.jacobian(f_m, xm), ca.jacobian(f_m, um)]
    )
    x, u, x_next = ca.SX.sym("x", nx), ca.SX.sym("u", nu), ca.SX.sym("x_next", nx)
    f, f_x, f_u = at_midpoint(0.5 * (x + x_next), u)
    defect = x_next - x - h * f
    a_q, a_v = f_x[n:, :n], f_x[n:, n:]
    schur = ca.SX.eye(n) - (h / 2) * a_v - (h * h / 4) * a_q
    rhs = ca.horzcat(ca.SX.eye(nx) + (h / 2) * f_x, h * f_u, -defect)
    b1, b2 = rhs[:n, :], rhs[n:, :]
    y2 = ca.solve(schur, b2 + (h / 2) * (a_q @ b1))
    y = ca.vertcat(b1 + (h / 2) * y2, y2)
    return ca.Function(
        "linearise",
        [x, u, x_next],
        [y[:, :nx], y[:, nx : nx + nu], y[:, nx + nu], defect],
        ["x", "u", "x_next"],
        ["A", "B", "r", "d"],
    )


def _explicit_linearisation(step: ca.Function, nx: int, nu: int) -> ca.Function:
    """The Function "linearise" (x_k, u_k, x_{k+1}) -> (A_k, B_k, r_k, d_k) of an explicit model
    x⁺ = F(x, u) (RK4, or the linear model): A = F_x, B = F_u, d = x⁺ − F, r = −d."""
    x, u, x_next = ca.SX.sym("x", nx), ca.SX.sym("u", nu), ca.SX.sym("x_next", nx)
    F = step(x, u)
    defect = x_next - F
    return ca.Function(
        "linearise",
        [x, u, x_next],
        [ca.jacobian(F, x), ca.jacobian(F, u), -defect, defect],
        ["x", "u", "x_next"],
        ["A", "B", "r", "d"],
    )


def stage_linearisation(transcription: Transcription) -> ca.Function:
    """The interval's linearised dynamics as an SX Function "linearise"
    (x_k, u_k, x_{k+1}) -> (A_k, B_k, r_k, d_k): the SQP's state step over the interval is
    Δx_{k+1} = A_k Δx_k + B_k Δu_k + r_k (the NLP's defect d_k linearised and solved for
    Δx_{k+1}; the same QP as the NLP's linearised constraints), d_k the defect itself."""
    config = transcription.config
    if transcription.linearization is None and config.prediction_method == "implicit_midpoint":
        return _midpoint_linearisation(config, transcription.model)
    return _explicit_linearisation(transcription.step_function, config.nx, config.nu)


def _symmetric_product(A, B):
    """AᵀB for a product known to be symmetric (e.g. AᵀPA with PA = B): the upper
    triangle computed, the lower one mirrored (SX)."""
    n = A.size2()
    C = ca.SX.zeros(n, n)
    for i in range(n):
        for j in range(i, n):
            C[i, j] = ca.dot(A[:, i], B[:, j])
            C[j, i] = C[i, j]
    return C


def _cholesky(H):
    """The lower-triangular L with LLᵀ = H (SX, symmetric positive definite H)."""
    n = H.size1()
    L = ca.SX.zeros(n, n)
    for j in range(n):
        diagonal = H[j, j] - sum((L[j, k] * L[j, k] for k in range(j)), ca.SX(0))
        L[j, j] = ca.sqrt(diagonal)
        for i in range(j + 1, n):
            row = H[i, j] - sum((L[i, k] * L[j, k] for k in range(j)), ca.SX(0))
            L[i, j] = row / L[j, j]
    return L


def _forward_substitution(L, B):
    """L⁻¹B for lower-triangular L (SX)."""
    n = L.size1()
    rows = []
    for i in range(n):
        row = B[i, :]
        for k in range(i):
            row = row - L[i, k] * rows[k]
        rows.append(row / L[i, i])
    return ca.vertcat(*rows)


def _backward_substitution(L, B):
    """L⁻ᵀB for lower-triangular L (SX)."""
    n = L.size1()
    rows = [None] * n
    for i in reversed(range(n)):
        row = B[i, :]
        for k in range(i + 1, n):
            row = row - L[k, i] * rows[k]
        rows[i] = row / L[i, i]
    return ca.vertcat(*rows)


# The bounded QP's G is built block by block up to this horizon, by a sweep beyond it.
BLOCKWISE_MAX_HORIZON = 20


def _condensed_blockwise(A_all, B_all, r_all, dx0, N: int, nx: int, nu: int):
    """(G, c) of the condensed state steps c + G·Δu, block by block: G's block (k, i) =
    A_k···A_{i+1}·B_i for i <= k, a structurally block lower-triangular MX whose products
    skip the zeros (O(N²) MX products in the C code, no inlined arithmetic; measured
    1.6x faster than the sweep at the iiwa's N = 10)."""
    A = [A_all[:, k * nx : (k + 1) * nx] for k in range(N)]
    B = [B_all[:, k * nu : (k + 1) * nu] for k in range(N)]
    c, offsets = dx0, []
    for k in range(N):
        c = A[k] @ c + r_all[:, k]
        offsets.append(c)
    columns = []
    for i in range(N):
        block, blocks = B[i], [ca.MX(nx * i, nu)]
        for k in range(i, N):
            if k > i:
                block = A[k] @ block
            blocks.append(block)
        columns.append(ca.vertcat(*blocks))
    return ca.horzcat(*columns), ca.vertcat(*offsets)


def _condensed_sweep(A_all, B_all, r_all, dx0, N: int, nx: int, nu: int):
    """(G, c) as :func:`_condensed_blockwise`, by one forward sweep over the stages (a
    ``mapaccum``: C code independent of N) of G's block rows G_{k+1} = A_k G_k + B_k S_k,
    S_k = [0 .. I .. 0] selecting Δu_k, and c_{k+1} = A_k c_k + r_k, c_0 = Δx_0. Dense:
    the zeros above the diagonal are multiplied too."""
    G_row, A_k, B_k = ca.MX.sym("G", nx, nu * N), ca.MX.sym("A", nx, nx), ca.MX.sym("B", nx, nu)
    S_k, c_k, r_k = ca.MX.sym("S", nu, nu * N), ca.MX.sym("c", nx), ca.MX.sym("r", nx)
    condense = ca.Function(
        "condense", [G_row, c_k, A_k, B_k, r_k, S_k],
        [A_k @ G_row + B_k @ S_k, A_k @ c_k + r_k],
    )  # fmt: skip
    selectors = ca.horzcat(
        *[ca.sparsify(ca.DM(np.eye(nu * N)[k * nu : (k + 1) * nu, :])) for k in range(N)]
    )
    rows, offsets = condense.mapaccum("condense_sweep", N, 2, {})(
        ca.MX(nx, nu * N), dx0, A_all, B_all, r_all, selectors
    )
    return ca.vertcat(*ca.horzsplit(rows, nu * N)), ca.vec(offsets)


def bounded_qp_step(
    transcription: Transcription,
    names,
    sparsities,
    qpsol: str = "daqp",
    blockwise: bool | None = None,
) -> ca.Function:
    """The SQP step's QP with its bounds, from the stage data of
    :func:`riccati_step_functions` ("bounded" (w, p, A, B, r, w_free) -> w⁺; w_free unused).

    Condensed as in :func:`step_functions`: with Δx_0 = x̂ − x_0 fixed, the state steps
    of nodes 1..N are c + G·Δu (c_{k+1} = A_k c_k + r_k from c_0 = Δx_0; G's block (k, i)
    = A_k···A_{i+1}·B_i for i <= k; ``blockwise``: built block by block, else by a sweep;
    None: blockwise up to N = BLOCKWISE_MAX_HORIZON), the dense QP in Δu (nu·N variables)
    has the torque bounds as simple bounds and the state bounds of nodes 1..N as rows
    G·Δu, and ``qpsol`` solves it.
    """
    config = transcription.config
    N, nx, nu = config.horizon, config.nx, config.nu
    num_x = transcription.num_x
    w, p, A_all, B_all, r_all, w_free = (
        ca.MX.sym(name, sparsity) for name, sparsity in zip(names, sparsities, strict=True)
    )
    X = ca.reshape(w[:num_x], nx, N + 1)
    U = ca.reshape(w[num_x:], nu, N)
    x_hat = p[:nx]
    X_ref = ca.reshape(p[nx : nx + num_x], nx, N + 1)
    U_ref = ca.reshape(p[nx + num_x : nx + num_x + nu * N], nu, N)
    dx0 = x_hat - X[:, 0]
    if blockwise is None:
        blockwise = N <= BLOCKWISE_MAX_HORIZON
    if blockwise:
        G, c = _condensed_blockwise(A_all, B_all, r_all, dx0, N, nx, nu)
    else:
        G, c = _condensed_sweep(A_all, B_all, r_all, dx0, N, nx, nu)
    Q_N = ca.DM(transcription.terminal_weight)
    Q_bar = ca.diagcat(*([ca.diag(ca.DM(config.Q))] * (N - 1)), Q_N)
    R_bar = ca.diag(ca.DM(np.tile(config.R, N)))
    X_next = ca.vec(X[:, 1:])
    e_x = X_next + c - ca.vec(X_ref[:, 1:])
    QG = Q_bar @ G
    H = ca.densify(2 * (G.T @ QG) + 2 * R_bar)
    H = 0.5 * (H + H.T)
    g = 2 * (QG.T @ e_x) + 2 * (R_bar @ (ca.vec(U) - ca.vec(U_ref)))
    x_min, x_max = config.state_bounds()
    u_min, u_max = config.torque_bounds()
    qp = ca.conic("bounded_qp", qpsol, {"h": H.sparsity(), "a": G.sparsity()}, _qp_options(qpsol))
    du = qp(
        h=H, g=g, a=G,
        lba=ca.DM(np.tile(x_min, N)) - (X_next + c), uba=ca.DM(np.tile(x_max, N)) - (X_next + c),
        lbx=ca.DM(np.tile(u_min, N)) - ca.vec(U), ubx=ca.DM(np.tile(u_max, N)) - ca.vec(U),
    )["x"]  # fmt: skip
    w_next = ca.vertcat(x_hat, X_next + c + G @ du, ca.vec(U) + du)
    return ca.Function("bounded", [w, p, A_all, B_all, r_all, w_free], [w_next], names, ["w_next"])


def riccati_step_functions(
    transcription: Transcription, bound_tolerance: float = 1e-6, qpsol: str = "daqp"
) -> dict[str, ca.Function]:
    """One Gauss-Newton SQP step on ``transcription``'s NLP, stage by stage (O(N) work, and
    C code of a size independent of N: each stage Function is generated once and called
    in a loop).

    The QP of the step, in Δw with Δx_0 = x̂ − x_0 fixed,

        min Σ_k |x_k + Δx_k − x_ref,k|²_Q + |u_k + Δu_k − u_ref,k|²_R + |x_N + Δx_N − x_ref,N|²_Q_N
        s.t. Δx_{k+1} = A_k Δx_k + B_k Δu_k + r_k, the bounds on x_1..x_N and u,

    is solved without its bounds by a Riccati recursion (backward: the cost-to-go
    ½Δxᵀ P_k Δx + p_kᵀ Δx and the feedback Δu_k = K_k Δx_k + k_k; forward: the steps).
    If that step keeps the new plan within the bounds (up to ``bound_tolerance``), it is
    the bounded QP's solution too (a convex QP); else the bounded QP is condensed from the
    same stage data and solved by ``qpsol`` in the same call (:func:`bounded_qp_step`),
    so every step is the QP's solution, as in :func:`step_functions`. "step" (w, p) ->
    (w⁺, max|Δw|, 1 if w⁺ is within the bounds up to ``bound_tolerance`` else 0: a failed
    QP); "check" (w, p) -> (largest |defect|, cost); "linearise" and "riccati" the stage
    Functions (:func:`stage_linearisation`).
    """
    config = transcription.config
    N, nx, nu = config.horizon, config.nx, config.nu
    num_x, num_w, num_p = transcription.num_x, transcription.num_w, transcription.num_p
    linearise = stage_linearisation(transcription)
    Q2, R2 = ca.DM(np.diag(2.0 * np.asarray(config.Q))), ca.DM(np.diag(2.0 * np.asarray(config.R)))
    Q_N2 = ca.DM(2.0 * np.asarray(transcription.terminal_weight))

    # Backward: (P_{k+1}, p_{k+1}) and stage k's data -> (P_k, p_k, K_k, k_k).
    P, pv = ca.SX.sym("P", nx, nx), ca.SX.sym("p", nx)
    A, B, r = ca.SX.sym("A", nx, nx), ca.SX.sym("B", nx, nu), ca.SX.sym("r", nx)
    e_x, e_u = ca.SX.sym("e_x", nx), ca.SX.sym("e_u", nu)  # x_k − x_ref,k and u_k − u_ref,k
    PA, PB = P @ A, P @ B
    Pr = P @ r + pv
    H_u = R2 + _symmetric_product(B, PB)  # Bᵀ P B
    H_ux = PB.T @ A
    g_u = R2 @ e_u + B.T @ Pr
    # H_u = LLᵀ; M = L⁻¹[H_ux, g_u]: K = −L⁻ᵀM_x, k = −L⁻ᵀm_g, and
    # P_k = 2Q + AᵀPA − M_xᵀM_x, p_k = 2Q e_x + Aᵀ(P r + p) − M_xᵀm_g.
    L = _cholesky(H_u)
    M = _forward_substitution(L, ca.horzcat(H_ux, g_u))
    solution = -_backward_substitution(L, M)
    K, k_ff = solution[:, :nx], solution[:, nx]
    M_x, m_g = M[:, :nx], M[:, nx]
    P_k = Q2 + _symmetric_product(A, PA) - _symmetric_product(M_x, M_x)
    p_k = Q2 @ e_x + A.T @ Pr - M_x.T @ m_g
    riccati = ca.Function("riccati", [P, pv, A, B, r, e_x, e_u], [P_k, p_k, K, k_ff])
    # Forward: Δx_k and stage k's feedback and model -> (Δx_{k+1}, Δu_k).
    dx = ca.SX.sym("dx", nx)
    K_in, k_in = ca.SX.sym("K", nu, nx), ca.SX.sym("k", nu)
    du = K_in @ dx + k_in
    forward = ca.Function("forward", [dx, K_in, k_in, A, B, r], [A @ dx + B @ du + r, du])
    x, u, x_next = ca.SX.sym("x", nx), ca.SX.sym("u", nu), ca.SX.sym("x_next", nx)
    defect_only = ca.Function("defect", [x, u, x_next], [linearise(x, u, x_next)[3]])

    backward_sweep = riccati.mapaccum("backward", N, 2, {})
    forward_sweep = forward.mapaccum("forward_sweep", N, 1, {})
    stages = linearise.map("stages", "serial", N, [], [])
    defects = defect_only.map("defects", "serial", N, [], [])

    w, p = ca.MX.sym("w", num_w), ca.MX.sym("p", num_p)
    X = ca.reshape(w[:num_x], nx, N + 1)
    U = ca.reshape(w[num_x:], nu, N)
    x_hat = p[:nx]
    X_ref = ca.reshape(p[nx : nx + num_x], nx, N + 1)
    U_ref = ca.reshape(p[nx + num_x : nx + num_x + nu * N], nu, N)
    reverse = list(range(N - 1, -1, -1))
    A_all, B_all, r_all, _ = stages(X[:, :N], U, X[:, 1:])
    # The backward sweep takes the stages last to first.
    blocks = lambda M, width: ca.horzcat(*[M[:, k * width : (k + 1) * width] for k in reverse])  # noqa: E731
    E_x = X[:, :N] - X_ref[:, :N]
    E_u = U - U_ref
    P_N = Q_N2
    p_N = Q_N2 @ (X[:, N] - X_ref[:, N])
    _, _, K_rev, k_rev = backward_sweep(
        P_N, p_N, blocks(A_all, nx), blocks(B_all, nu), r_all[:, reverse],
        E_x[:, reverse], E_u[:, reverse],
    )  # fmt: skip
    dx0 = x_hat - X[:, 0]
    dX, dU = forward_sweep(dx0, blocks(K_rev, nx), k_rev[:, reverse], A_all, B_all, r_all)
    w_free = ca.vertcat(x_hat, ca.vec(X[:, 1:] + dX), ca.vec(U + dU))
    lower = ca.DM(transcription.lower) - bound_tolerance
    upper = ca.DM(transcription.upper) + bound_tolerance

    def within_bounds(w_new):
        # Comparisons, not fmax, which would skip a NaN (every comparison with NaN is false).
        return ca.sum1(ca.logic_not(w_new >= lower) + ca.logic_not(w_new <= upper)) == 0

    # A step that would leave the bounds is redone as the bounded QP, condensed in Δu and
    # solved by daqp (bounded_qp_step), in the same call; only then.
    data = [w, p, A_all, B_all, r_all, w_free]
    names = ["w", "p", "A", "B", "r", "w_free"]
    symbols = [ca.MX.sym(name, d.sparsity()) for name, d in zip(names, data, strict=True)]
    keep = ca.Function("unbounded", symbols, [symbols[-1]], names, ["w_next"])
    bounded = bounded_qp_step(transcription, names, [d.sparsity() for d in data], qpsol)
    choose = ca.Function.conditional("bounded_if_needed", [keep], bounded)
    w_next = choose(ca.logic_not(within_bounds(w_free)), *data)
    step_norm = ca.mmax(ca.fabs(w_next - w))
    step = ca.Function("step", [w, p], [w_next, step_norm, within_bounds(w_next)])

    max_defect = ca.mmax(ca.fabs(defects(X[:, :N], U, X[:, 1:])))
    Q_col = ca.DM(np.asarray(config.Q, dtype=float))
    R_col = ca.DM(np.asarray(config.R, dtype=float))
    e_N = X[:, N] - X_ref[:, N]
    cost = (
        ca.sum1(ca.vec(Q_col.T @ (E_x * E_x)))
        + ca.sum1(ca.vec(R_col.T @ (E_u * E_u)))
        + ca.dot(e_N, ca.DM(transcription.terminal_weight) @ e_N)
    )
    check = ca.Function("check", [w, p], [max_defect, cost])
    return {"linearise": linearise, "riccati": riccati, "step": step, "check": check}


def control_step_function(
    transcription: Transcription,
    mode: str,
    qpsol: str = "daqp",
    bound_tolerance: float = 1e-6,
    name: str = "nmpc_step",
    stopping: str = "contraction",
    structure: str = "condensed",
) -> ca.Function:
    """The whole control step (w_guess, p) -> (w, info) as one CasADi Function.

    ``info`` is laid out by :data:`INFO_NAMES`: SQP iterations taken, 1.0 if the
    iteration converged, the last step's size max|Δw|, the plan's largest RK4 defect and
    its cost. ``"rti"`` takes one step; ``"converged"`` up to ``config.max_iter``, each
    after the first only if the iteration has not converged: ``stopping="step"`` when
    the last step max|Δw_k| <= tolerance; ``"contraction"`` also when the error left
    after it, estimated from the contraction θ = |Δw_k| / |Δw_{k−1}| < 1 of the
    (linearly converging) Gauss-Newton iteration as θ/(1 − θ)·|Δw_k|, is <= tolerance
    (the stopping rule of simplified Newton iterations, Hairer & Wanner, Solving ODEs
    II, IV.8), which saves the last, confirming QP.
    """
    if stopping not in STOPPING_RULES:
        raise ValueError(f"stopping = {stopping!r}: choose one of {STOPPING_RULES}")
    _check_choice("structure", structure, ("condensed", "riccati"))
    config = transcription.config
    if structure == "riccati":
        parts = riccati_step_functions(transcription, bound_tolerance, qpsol)
    else:
        parts = step_functions(transcription, qpsol, bound_tolerance)
    step, check = parts["step"], parts["check"]
    num_w, num_p = transcription.num_w, transcription.num_p
    w, p = ca.MX.sym("w", num_w), ca.MX.sym("p", num_p)
    it, s, converged = ca.MX.sym("it"), ca.MX.sym("s"), ca.MX.sym("converged")
    tolerance = config.tolerance
    depth = 1 if mode == "rti" else config.max_iter
    identity = ca.Function("done", [w, p, it, s, converged], [w, it, s, converged])
    # From the innermost (last) iteration out: level k takes a step, then hands its
    # result to level k + 1 unless the iteration has converged or failed.
    level = None
    for k in range(depth, 0, -1):
        w_next, s_next, inside = step(w, p)
        # A failed QP (a plan outside the bounds) ends the iteration as not converged: the
        # next QP would be built on a diverging plan, possibly with NaN data.
        s_next = ca.if_else(inside, s_next, ca.inf)
        done = s_next <= tolerance
        if stopping == "contraction":
            theta = s_next / s  # s: the previous step (inf before the first one)
            estimate = ca.logic_and(s < ca.inf, theta < 1)
            small = theta * s_next <= tolerance * (1 - theta)
            done = ca.logic_or(done, ca.logic_and(estimate, small))
        done = ca.logic_and(done, inside)
        if level is None:
            outputs = [w_next, it + 1, s_next, done]
        else:
            follow = ca.Function.conditional(f"follow_{k}", [level], identity)
            stop = ca.logic_or(done, s_next == ca.inf)
            outputs = follow(stop, w_next, p, it + 1, s_next, done)
        level = ca.Function(f"iteration_{k}", [w, p, it, s, converged], outputs)
    w_final, iterations, last_norm, final_converged = level(w, p, 0, ca.inf, 0)
    max_defect, cost = check(w_final, p)
    info = ca.vertcat(iterations, final_converged, last_norm, max_defect, cost)
    return ca.Function(name, [w, p], [w_final, info], ["w_guess", "p"], ["w", "info"])


# --- Compilation and the on-disk cache --------------------------------------------------


def _compile(
    source: str, library: Path, flags: tuple[str, ...], qpsol: str, link: tuple[Path, ...] = ()
) -> None:
    """Compile C ``source`` into the shared library ``library`` (written atomically), linked
    against the shared libraries ``link`` (by absolute path)."""
    library.parent.mkdir(parents=True, exist_ok=True)
    casadi_folder = _casadi_folder()
    with tempfile.TemporaryDirectory(prefix="build_", dir=library.parent) as build:
        c_file = Path(build) / (library.stem + ".c")
        c_file.write_text(source)
        target = Path(build) / library.name
        command = [_c_compiler(), *flags, "-fPIC", "-shared", str(c_file), "-o", str(target)]
        command += ["-I", str(casadi_folder / "include")]
        if qpsol == "daqp":
            command.append(str(casadi_folder / "libdaqpstat.a"))
        command += [str(Path(path).resolve()) for path in link]
        command.append("-lm")
        result = subprocess.run(command, capture_output=True, text=True, check=False)
        if result.returncode != 0:
            raise RuntimeError(
                f"CompiledBackend: compiling {c_file.name} failed ({' '.join(command)}): "
                f"{result.stderr.strip()[-2000:]}"
            )
        os.replace(target, library)  # atomic: a reader sees no library or a whole one


def compiled_function(
    function: ca.Function, options: CompiledOptions, link: tuple[Path, ...] = ()
) -> tuple[ca.Function, Path]:
    """``function`` generated to C, compiled (or found in the cache) and loaded.

    The library's name is the hash of its C source, the compiler, the flags and the
    libraries it links (``link``: those of the ``ca.external`` Functions it calls, by
    path), so a changed problem, CasADi version or flag gives a new library and never a
    stale one.
    """
    generator = ca.CodeGenerator(function.name() + ".c", {"with_header": False})
    generator.add(function)
    source = generator.dump()
    compiler = _c_compiler()
    linked = [str(Path(path).resolve()) for path in link]
    key = hashlib.sha256(
        "\n".join([source, compiler, *options.flags, options.qpsol, ca.__version__, *linked])
        .encode()
    ).hexdigest()[:24]
    folder = cache_folder(options)
    library = folder / f"{function.name()}_{key}.so"
    if not library.exists():
        try:
            folder.mkdir(parents=True, exist_ok=True)
            probe = tempfile.NamedTemporaryFile(dir=folder, prefix=".probe_")
        except OSError as error:
            raise ValueError(
                f"the compiled backend's cache folder {str(folder)!r} is not a writable "
                f"folder ({error.strerror or error}): set CompiledOptions.cache_dir or "
                f"${CACHE_ENV} to one"
            ) from None
        probe.close()
        _compile(source, library, options.flags, options.qpsol, link)
    return ca.external(function.name(), str(library)), library


def model_step_function(transcription: Transcription) -> ca.Function:
    """x⁺ = F(x, u) of the NLP's model as a Function "model_step" that generates C: the
    transcription's own ``step_function`` when it is explicit (RK4, the linear model);
    for the implicit midpoint rule, Newton's method on its defect from x⁺ = x, as
    :func:`~drake_arm.controllers.ocp.prediction_function` (CasADi's codegen-able
    ``fast_newton``, the same absolute tolerance 1e-12 and at most 50 iterations)."""
    config = transcription.config
    if transcription.linearization is not None or config.prediction_method != "implicit_midpoint":
        return transcription.step_function
    nx, nu = config.nx, config.nu
    x, u, x_next = ca.SX.sym("x", nx), ca.SX.sym("u", nu), ca.SX.sym("x_next", nx)
    residual = ca.Function(
        "defect",
        [x_next, ca.vertcat(x, u)],
        [ocp.prediction_defect(config, transcription.model, x, u, x_next)],
    )
    solver = ca.rootfinder("midpoint", "fast_newton", residual, {"abstol": 1e-12, "max_iter": 50})
    xm, um = ca.MX.sym("x", config.nx), ca.MX.sym("u", config.nu)
    return ca.Function("model_step", [xm, um], [solver(xm, ca.vertcat(xm, um))])


# The layout of the lean step's "info" output (lean_step_function).
LEAN_INFO_NAMES = ("accepted", "iterations", "cost", "clipped", "excess")
LEAN_INFO = {name: i for i, name in enumerate(LEAN_INFO_NAMES)}


def _all_finite(x):
    """1 if every entry of the MX x is finite, else 0 (NaN and ±inf fail |x| < inf)."""
    return ca.sum1(ca.logic_not(ca.fabs(ca.vec(x)) < ca.inf)) == 0


def lean_step_function(
    transcription: Transcription,
    step: ca.Function,
    reference: ca.Function,
    options: CompiledOptions,
    shifts: int,
    statistics=None,
    statistics_size: int = 0,
) -> ca.Function:
    """The NmpcController's usual sample as one Function "lean_step"
    (x̂, preview, w_prev, statistics_prev) -> (w, u_0, info, statistics), ``info`` laid
    out by :data:`LEAN_INFO_NAMES`; ``statistics(info, previous)`` (None: an empty
    output) gives the caller's new statistics vector (MX) from the entries of ``info``
    (MX scalars, by name) and its previous one (``statistics_size`` entries).

    What the controller's general path does on such a sample, the same operations on the
    same numbers: ``reference`` (the :class:`~drake_arm.controllers.ocp._FusedReference`
    Function: the preview nodes clipped into the state bounds, their inverse-dynamics
    torque, its clip to the limit, the report's excess and clip flag, the governor's test),
    the parameters p = [x̂; vec(X_ref); vec(U_ref)] (``Transcription.parameters``), the
    previous plan w_prev shifted ``shifts`` nodes with the NLP's model and X_0 = x̂
    (``CompiledBackend.shift``, the controller's warm start), ``step`` (the backend's
    compiled control step) and ``CompiledBackend._reject_reason``'s checks, u_0 = U_0
    clipped to the torque bounds.

    ``accepted`` is 1 only when the general path would take this plan without a
    fallback: x̂ and the preview finite, the torque reference finite, the governor
    (``reference_governor``) leaving the preview alone, no terminal hold
    (``terminal_hold`` with a positive excess), every shifted tail node finite and the
    step's plan accepted by the bound, convergence, defect and cost checks. When a test
    before the solve fails, the solve is skipped (a conditional) and the outputs are 0.
    """
    config = transcription.config
    N, nx, nu = config.horizon, config.nx, config.nu
    num_x, num_w = transcription.num_x, transcription.num_w
    width = config.preview_size // (N + 1)
    x_hat = ca.MX.sym("x_hat", nx)
    preview = ca.MX.sym("preview", config.preview_size)
    w_prev = ca.MX.sym("w_prev", num_w)
    statistics_prev = ca.MX.sym("statistics_prev", statistics_size)
    checked, torque, u_ref, flags = reference(ca.reshape(preview, width, N + 1))
    excess, clipped, governed = flags[0], flags[1], flags[2]
    ready = ca.logic_and(_all_finite(x_hat), _all_finite(preview))
    ready = ca.logic_and(ready, _all_finite(torque))
    if config.reference_governor is not None:  # the governor scales this preview: general
        ready = ca.logic_and(ready, governed <= 0)
    if config.terminal_hold is not None:  # an unfollowable reference: IPOPT's hold
        ready = ca.logic_and(ready, ca.logic_not(excess > 0))
    if config.torque_reference == "zero":
        u_ref = ca.MX.zeros(nu, N)
    p = ca.vertcat(x_hat, ca.vec(checked), ca.vec(u_ref))
    # The warm start: the plan shifted node by node (the tail by the model), X_0 = x̂.
    model_step = model_step_function(transcription)
    X = ca.reshape(w_prev[:num_x], nx, N + 1)
    U = ca.reshape(w_prev[num_x:], nu, N)
    for _ in range(shifts):
        tail = model_step(X[:, N], U[:, N - 1])
        ready = ca.logic_and(ready, _all_finite(tail))  # else the shift holds X_N: general
        X = ca.horzcat(X[:, 1:], tail)
        U = ca.horzcat(U[:, 1:], U[:, N - 1])
    w_guess = ca.vertcat(x_hat, ca.vec(X[:, 1:]), ca.vec(U))

    # The solve and its checks, run only when the tests above passed.
    w_in, p_in = ca.MX.sym("w_guess", num_w), ca.MX.sym("p", p.numel())
    w, info = step(w_in, p_in)
    lower = ca.DM(transcription.lower - options.bound_tolerance)  # the backend's _w_min
    upper = ca.DM(transcription.upper + options.bound_tolerance)
    inside = ca.sum1(ca.logic_not(w >= lower) + ca.logic_not(w <= upper)) == 0
    if options.mode == "converged":
        good = ca.logic_and(info[_INFO["converged"]] == 1, info[_INFO["max_defect"]]
                            <= options.bound_tolerance)  # fmt: skip
    else:
        good = info[_INFO["max_defect"]] <= options.rti_defect_limit
    cost = info[_INFO["cost"]]
    accepted = ca.logic_and(ca.logic_and(inside, good), ca.fabs(cost) < ca.inf)
    u_min, u_max = config.torque_bounds()
    u0 = ca.fmin(ca.fmax(w[num_x : num_x + nu], ca.DM(u_min)), ca.DM(u_max))
    solve = ca.Function(
        "lean_solve", [w_in, p_in], [w, u0, accepted, info[_INFO["iterations"]], cost]
    )
    zeros = [ca.MX.zeros(num_w), ca.MX.zeros(nu), ca.MX(0), ca.MX(0), ca.MX(0)]
    skip = ca.Function("lean_skip", [w_in, p_in], zeros)
    w_out, u0_out, accepted, iterations, cost = ca.Function.conditional(
        "lean_solve_if_ready", [skip], solve
    )(ready, w_guess, p)
    info = dict(accepted=accepted, iterations=iterations, cost=cost, clipped=clipped != 0,
                excess=excess)  # fmt: skip
    info_out = ca.vertcat(*(info[name] for name in LEAN_INFO_NAMES))
    stats_out = ca.MX(0, 1) if statistics is None else statistics(info, statistics_prev)
    return ca.Function(
        "lean_step", [x_hat, preview, w_prev, statistics_prev],
        [w_out, u0_out, info_out, stats_out],
        ["x_hat", "preview", "w_prev", "statistics_prev"], ["w", "u0", "info", "statistics"],
    )  # fmt: skip


class LeanStep:
    """:func:`lean_step_function`, compiled, behind preallocated buffers: write ``x_hat``,
    ``preview``, ``w_prev`` (or ``plan_prev``, [w_prev; anything]) and
    ``statistics_prev``, :meth:`__call__`, read ``w`` and ``u0`` (views of ``plan`` =
    [w; u_0]), ``info`` and ``statistics``."""

    def __init__(self, function: ca.Function, library: Path, config: NmpcConfig, num_w: int):
        self.function, self.library = function, library
        self.x_hat = np.zeros(config.nx)
        self.preview = np.zeros(config.preview_size)
        self.plan_prev = np.zeros(num_w + config.nu)  # w_prev and room for a u_0
        self.w_prev = self.plan_prev[:num_w]
        self.statistics_prev = np.zeros(function.numel_in(3))
        # w and u_0 side by side in one array (one copy takes both).
        self.plan = np.zeros(num_w + config.nu)
        self.w, self.u0 = self.plan[:num_w], self.plan[num_w:]
        self.info = np.zeros(len(LEAN_INFO_NAMES))
        self.statistics = np.zeros(function.numel_out(3))
        # evaluate(): one call on the buffers, unchecked (see __call__).
        self._buffer, self.evaluate = function.buffer()
        for i, array in enumerate((self.x_hat, self.preview, self.w_prev, self.statistics_prev)):
            self._buffer.set_arg(i, memoryview(array))
        for i, array in enumerate((self.w, self.u0, self.info, self.statistics)):
            self._buffer.set_res(i, memoryview(array))

    def __call__(self) -> tuple[bool, float]:
        """Run the function on the buffers: (True if it ran to the end and accepted its
        plan, the wall time of the call, s). ``accepted`` is zeroed first: a C function
        that stops early (a failed QP set-up) returns a nonzero code before it writes it
        (it is computed from the solve's outputs), and that reads as not accepted too."""
        info = self.info
        info[0] = 0.0
        start = time.perf_counter()
        self.evaluate()
        elapsed = time.perf_counter() - start
        return info[0] == 1.0 and self._buffer.ret() == 0, elapsed


# Loaded functions by (config, model key, linearize_about, options' solver choice, folder):
# building the graph and hashing its source costs about as much as a cache look-up.
_LOADED: dict[tuple, tuple[ca.Function, Path]] = {}
_LOADED_SIZE = 32


class CompiledBackend(TranscribedBackend):
    """The OCP solved by one compiled C call per control step, with IPOPT as the safety net.

    Same NLP (a :class:`~drake_arm.controllers.transcription.Transcription`, built here
    or given as ``transcription``), bounds, primal warm start and ``linearize_about`` as
    :class:`~drake_arm.controllers.casadi_backend.CasadiBackend`; see the module
    docstring for the method, the cache and the checks. ``library`` is the path of the
    loaded shared library; ``ipopt`` the fallback backend.
    """

    def __init__(
        self,
        config: NmpcConfig,
        model: ArmModel | None = None,
        *,
        options: CompiledOptions = CompiledOptions(),
        linearize_about=None,
        transcription: Transcription | None = None,
    ):
        super().__init__(
            config, model, linearize_about=linearize_about, transcription=transcription
        )
        if not isinstance(options, CompiledOptions):
            raise TypeError(f"options must be a CompiledOptions, got {type(options).__name__}")
        if options.mode == "rti" and not config.warm_start:
            raise ValueError(
                "CompiledOptions.mode = 'rti' needs NmpcConfig.warm_start = True: a real-time "
                "iteration refines the previous sample's plan"
            )
        transcription = self._transcription
        self._options = options
        self._structure = structure_for(config, options)
        # The terminal hold's SQP (and IPOPT's hold), built now when the OCP has the hold
        # (fast_backend.prepared_hold): not inside the first hold sample.
        self._hold: _HoldSqp | None = None
        if config.terminal_hold is not None:
            if options.hold_solver == "sqp":
                sqp_options = SqpOptions(bound_tolerance=options.bound_tolerance)
                self._hold = prepared_hold(self, sqp_options, options.fallback)
            else:  # IPOPT's hold answers every hold sample
                self._ipopt_backend()._hold()
        if options.fallback or options.mode == "rti":
            self._ipopt_backend()
        key = (
            config,
            self._model.key,
            transcription.linearize_about,
            options.mode,
            options.qpsol,
            options.stopping,
            options.flags,
            options.bound_tolerance,
            self._structure,
            str(cache_folder(options)),
        )
        if key not in _LOADED:
            if len(_LOADED) >= _LOADED_SIZE:
                _LOADED.pop(next(iter(_LOADED)))  # the oldest; its backends keep it alive
            function = control_step_function(
                transcription,
                options.mode,
                options.qpsol,
                options.bound_tolerance,
                stopping=options.stopping,
                structure=self._structure,
            )
            _LOADED[key] = compiled_function(function, options)
        self._function, self._library = _LOADED[key]
        self._key = key

        self._w = np.zeros(transcription.num_w)
        self._p = np.zeros(transcription.num_p)
        self._w_out = np.zeros(transcription.num_w)
        self._info = np.zeros(len(INFO_NAMES))
        self._buffer, self._evaluate = self._function.buffer()
        self._buffer.set_arg(0, memoryview(self._w))
        self._buffer.set_arg(1, memoryview(self._p))
        self._buffer.set_res(0, memoryview(self._w_out))
        self._buffer.set_res(1, memoryview(self._info))
        self._u_min, self._u_max = config.torque_bounds()
        self._w_min = transcription.lower - options.bound_tolerance
        self._w_max = transcription.upper + options.bound_tolerance
        step = model_step_function(transcription)
        if step is not transcription.step_function:  # the implicit rule's Newton solve, in C
            step_key = ("model_step", config, self._model.key, options.flags, key[-1])
            if step_key not in _LOADED:
                _LOADED[step_key] = compiled_function(step, options)
            step = _LOADED[step_key][0]
        self._step = _BufferedStep(step, config.nx, config.nu)

    def lean_step(
        self,
        reference: ca.Function,
        shifts: int,
        statistics=None,
        statistics_size: int = 0,
        statistics_key=None,
    ) -> LeanStep:
        """The NmpcController's usual sample as one compiled call (:func:`lean_step_function`,
        ``reference`` the controller's :class:`~drake_arm.controllers.ocp._FusedReference`
        Function for this config and model, ``statistics`` its statistics vector, named by
        ``statistics_key``), linked against this backend's library and cached like it."""
        key = ("lean", shifts, statistics_size, statistics_key, *self._key)
        if key not in _LOADED:
            if len(_LOADED) >= _LOADED_SIZE:
                _LOADED.pop(next(iter(_LOADED)))
            function = lean_step_function(
                self._transcription, self._function, reference, self._options, shifts,
                statistics, statistics_size,
            )  # fmt: skip
            _LOADED[key] = compiled_function(function, self._options, link=(self._library,))
        function, library = _LOADED[key]
        return LeanStep(function, library, self._config, self._transcription.num_w)

    @property
    def options(self) -> CompiledOptions:
        return self._options

    @property
    def structure(self) -> str:
        """How the step's QP is built and solved: "condensed" or "riccati"
        (:func:`structure_for`)."""
        return self._structure

    @property
    def library(self) -> Path:
        """The shared library the step runs from."""
        return self._library

    @property
    def function(self) -> ca.Function:
        """The loaded C function (w_guess, p) -> (w, info)."""
        return self._function

    @property
    def ipopt(self) -> CasadiBackend:
        """The IPOPT backend on the same Transcription (the fallback)."""
        return self._ipopt_backend()

    def model_step(self, x: np.ndarray, u: np.ndarray) -> np.ndarray:
        """x_{k+1} = F(x_k, u_k) of the NLP's model, through a buffered Function."""
        return self._step(x, u)

    def shift(self, solution: OcpSolution, x0: np.ndarray | None = None) -> OcpSolution:
        """The primal plan shifted by one node (the compiled step takes no multipliers; a
        hold sample's are shifted for the next hold sample):
        :func:`~drake_arm.controllers.ocp.shift_solution` with the NLP's model, written
        with slices instead of stacking."""
        X, U = solution.X, solution.U
        X_next, U_next = np.empty_like(X), np.empty_like(U)
        X_next[:-1] = X[1:]
        X_next[-1] = self._step(X[-1], U[-1])
        if not np.isfinite(X_next[-1]).all():  # a failed Newton solve: hold the last node
            X_next[-1] = X[-1]
        U_next[:-1] = U[1:]
        U_next[-1] = U[-1]
        if x0 is not None:
            X_next[0] = x0
        # A terminal-hold sample's multipliers go on, shifted, to the next one (the hold
        # SQP's warm start: 4-5 iterations instead of 9-17 from zero on the 3-DOF arm).
        data = solution.warm_start_data
        if isinstance(data, Multipliers) and data.hold_x is not None:
            data = self._transcription.shift_multipliers(data)
        else:
            data = None
        return replace_plan(solution, u0=U_next[0].copy(), U=U_next, X=X_next, warm_start_data=data)

    def evaluate(self, w_guess: np.ndarray, p: np.ndarray) -> tuple[np.ndarray, np.ndarray, int]:
        """One call of the compiled step: (w, info, return code) for the guess w and
        parameters p (copies; ``info`` laid out by :data:`INFO_NAMES`; a nonzero code: the
        C function stopped early, then w and info are NaN). No checks: see ``solve``."""
        self._w[:] = w_guess
        self._p[:] = p
        code, _ = self._call()
        return self._w_out.copy(), self._info.copy(), code

    def _call(self) -> tuple[int, float]:
        """Run the C function on the buffers: (its return code, 0 if it ran to the end;
        the wall time of the call alone, s).

        A C function that stops early (CasADi's daqp code returns 1 when DAQP's setup
        fails) writes nothing, and the buffers would still hold the previous call's
        answer: they are filled with NaN first, and the code is returned.
        """
        self._w_out.fill(math.nan)
        self._info.fill(math.nan)
        start = time.perf_counter()
        self._evaluate()
        elapsed = time.perf_counter() - start
        return self._buffer.ret(), elapsed

    def solve(self, problem: OcpProblem, warm_start: OcpSolution | None = None) -> OcpSolution:
        config, options = self._config, self._options
        if problem.horizon != config.horizon:
            raise ValueError(
                f"problem has horizon {problem.horizon}; this backend was built for "
                f"{config.horizon}"
            )
        cold = warm_start is None or not config.warm_start
        if problem.hold:
            # The terminal hold (NmpcConfig.terminal_hold): its own NLP, by the fast
            # backend's hold SQP (CompiledOptions.hold_solver "sqp") or by IPOPT.
            if self._hold is not None:  # hold_solver "sqp" (built in __init__)
                return solve_hold(self, self._hold, problem, warm_start, options.fallback)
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
        transcription = self._transcription
        X_guess, U_guess = self.initial_guess(problem, warm_start)
        num_x = transcription.num_x
        self._w[:num_x] = X_guess.ravel()
        self._w[num_x:] = U_guess.ravel()
        transcription.parameters(problem, out=self._p)
        code, fast_time = self._call()
        w, info = self._w_out.copy(), self._info
        iterations = info[_INFO["iterations"]]
        iterations = int(iterations) if iterations == iterations else 0  # NaN: did not run
        reject = "QP_Failed" if code != 0 else self._reject_reason(w, info)
        status = RTI_STATUS if options.mode == "rti" else "Solve_Succeeded"
        X, U = transcription.unpack(w)
        # The compiled step takes no multipliers: an accepted plan carries none.
        return fast_answer(self, options.fallback, problem, warm_start, reject, status,
                           iterations, fast_time, X, U, float(info[_INFO["cost"]]),
                           lambda: None)  # fmt: skip

    def _reject_reason(self, w: np.ndarray, info: np.ndarray) -> str | None:
        """Why the compiled plan w must not be used, or None if it may."""
        if not ((w >= self._w_min) & (w <= self._w_max)).all():
            return "NonFinite_Solution" if not np.all(np.isfinite(w)) else "Out_Of_Bounds"
        if self._options.mode == "converged":
            if info[_INFO["converged"]] != 1.0:
                return "Maximum_Iterations_Exceeded"
            if not info[_INFO["max_defect"]] <= self._options.bound_tolerance:
                return "Defect_Too_Large"
        elif not info[_INFO["max_defect"]] <= self._options.rti_defect_limit:
            return "RTI_Defect"
        if not math.isfinite(info[_INFO["cost"]]):
            return "NonFinite_Solution"
        return None
