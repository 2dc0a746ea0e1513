"""The NMPC's OCP as a Drake ``MathematicalProgram``, solved by SNOPT (default) or IPOPT.

The program is built once per backend, with the same transcription as
:mod:`drake_arm.controllers.casadi_backend` (direct multiple shooting,
decision variables X (N + 1) × 2n and U N × n; the terminal weight and the
defects' CasADi Function come from the shared
:class:`~drake_arm.controllers.transcription.Transcription`):

- cost (eq. (18)): one ``QuadraticCost`` per node, (x_k − x_ref,k)ᵀ Q
  (x_k − x_ref,k) for k < N, with Q_N at k = N, and (u_k − u_ref,k)ᵀ R
  (u_k − u_ref,k). The Hessians 2Q, 2Q_N, 2R are fixed; per solve only the
  linear and constant terms follow the reference, via ``UpdateCoefficients``.
  (Small bindings: Drake differentiates each with AutoDiffXd over its own
  variables, so one cost over all 34 variables was slower.)
- x_0 = x̂: a ``BoundingBoxConstraint`` with lb = ub = x̂, updated per solve
  with ``set_bounds``;
- |θ|, |θ̇| bounds on x_1..x_N and |τ| bounds on U: fixed ``BoundingBoxConstraint`` s;
- RK4 defects x_{k+1} − RK4(x_k, u_k, h) = 0 (eq. (20)), from
  the arm model's ``rk4_step``, in one of three forms (``gradients``):

  ``"casadi"`` (default): one Python constraint on all of X and U. Value and
  exact Jacobian come from a CasADi ``Function`` of the N defects
  (``Transcription.defect_function()``: the NLP's own SX graph of the shared
  dynamics, with common subexpressions), evaluated on
  floats through a ``FunctionBuffer``; the AutoDiffXd answer is
  ``InitializeAutoDiff(g, J @ ExtractGradient(w))``. One Python call per
  solver evaluation, about 80 µs of the about 200 µs an evaluation costs.

  ``"autodiff"``: one Python constraint per interval that runs the shared
  dynamics on Drake's AutoDiffXd (no CasADi involved), about 1 ms per evaluation.

  ``"symbolic"``: the four RK4 slopes of every interval are extra decision
  variables (16 per interval), with the small symbolic constraints
  k_i = f(x_k + c_i·h·k_{i−1}, u_k) and a linear one x_{k+1} = x_k + h/6
  (k1 + 2k2 + 2k3 + k4). (One Expression for a whole RK4 step makes
  ``AddConstraint`` hang for minutes.) Drake evaluates the Expressions with
  AutoDiffXd, without common subexpressions.

Per solve, only x̂, the costs' linear terms and the initial guess change (the
shifted previous plan, or the reference with x_0 = x̂ when cold; SNOPT and
Drake's IPOPT take no multipliers).

Choice of the default, SNOPT with ``gradients="casadi"``, measured with
``benchmarks/backends.py`` (2 cores, N = 5, mean per solve; closed loops of
10 s on the default sinusoid, warm started; 50 random cold problems):

=====================  ==========  =========  ==========  =========
backend                loop 0.01   loop 0.1   cold 0.01   cold 0.1
=====================  ==========  =========  ==========  =========
CasADi/IPOPT             1.6 ms      1.3 ms     2.8 ms      2.9 ms
SNOPT, casadi            5.4 ms      7.1 ms     2.2 ms      4.7 ms
SNOPT, autodiff         34.5 ms     34.1 ms    12.3 ms     23.5 ms
SNOPT, symbolic         15.3 ms     36.1 ms     8.9 ms     35.3 ms
IPOPT, casadi           13.2 ms     76.2 ms*   11.9 ms     48.8 ms*
=====================  ==========  =========  ==========  =========

(* with failures at the default ``max_iter`` = 100.) SNOPT's SQP needs
about 12-36 evaluations per solve; Drake's ``IpoptSolver`` always uses a
limited-memory Hessian and a primal-only start, and needs hundreds of
iterations at h = 0.1 s. All variants find the same optimum
(tests/test_drake_backend.py). SNOPT runs with ``Scale option`` 2 (also
scale the nonlinear constraints), which halved the evaluations. Against
CasADi/IPOPT, which warm starts primal-dual with an exact Hessian (2-4
iterations in the loop), SNOPT must rebuild its quasi-Newton Hessian at
every solve, so the shifted plan helps it little.

Selecting: ``DrakeBackend(config, solver="ipopt", gradients="symbolic")``;
``NmpcConfig(backend="drake")`` builds the default, and
``NmpcController(config, backend=DrakeBackend(config, solver="ipopt"))``
uses another. Tolerances: ``config.tolerance`` is SNOPT's major optimality
and major feasibility tolerance (IPOPT's ``tol`` and ``constr_viol_tol``),
``config.max_iter`` SNOPT's major iteration limit (IPOPT's ``max_iter``).
SNOPT's optimality tolerance is relative to the multipliers: at h = 0.01 s,
where the torques barely move the states within a step, 1e-8 left u0 up to
3e-4 N·m from CasADi's on random problems, 1e-9 within 1e-5.

Statistics (as the CasADi backend): ``status`` is the name of Drake's
``SolutionResult`` (``"kSolutionFound"``, ``"kIterationLimit"``,
``"kInfeasibleConstraints"``, ``"kSolverSpecificError"``, ...), or
``"NonFinite_Solution"``; ``success`` is ``is_success()`` with a finite plan
(Drake counts SNOPT's exit 3, "requested accuracy could not be achieved", as
found: a few warm solves at h = 0.01 s end so, their plans agree with CasADi's);
``u0`` is U[0] clipped into the torque bounds (NaN replaced by 0);
``solve_time`` the wall time of ``Solve``. Drake exposes neither SNOPT's nor
IPOPT's iteration count, so ``iterations`` is the number of evaluations of
the dynamics constraint (0 for ``"symbolic"``, which has no callback to count).
"""

from __future__ import annotations

import dataclasses
import time

import casadi as ca
import numpy as np
from pydrake.autodiffutils import ExtractGradient, ExtractValue, InitializeAutoDiff
from pydrake.math import eq
from pydrake.solvers import (
    IpoptSolver,
    MathematicalProgram,
    SnoptSolver,
    SolverOptions,
)

from drake_arm.arm_model import ArmModel
from drake_arm.controllers.ocp import NmpcConfig, OcpBackend, OcpProblem, OcpSolution
from drake_arm.controllers.transcription import (
    TranscribedBackend,
    Transcription,
    transcription_for,
)

SOLVERS = ("snopt", "ipopt")
GRADIENTS = ("casadi", "autodiff", "symbolic")
_RK4_NODES = (0.0, 0.5, 0.5, 1.0)  # c_i: slope k_i is taken at x_k + c_i·h·k_{i−1}


class _DefectCallback:
    """The RK4 defects of the whole horizon, as a Drake constraint callback.

    Called with floats (value only) or AutoDiffXd (value and gradient). The
    CasADi Function is evaluated through a ``FunctionBuffer`` bound to
    preallocated arrays (about 15 µs, against about 60 µs for a plain call
    that converts DMs). Counts its calls so the backend can report the work.
    """

    def __init__(self, function: ca.Function):
        self._function = function  # keeps the Function alive for the buffer
        num_w, num_g = function.size1_in(0), function.size1_out(0)
        self._w = np.zeros(num_w)
        self._g = np.zeros(num_g)
        # CasADi writes the dense Jacobian column-major: a C-ordered (num_w, num_g)
        # array is that layout, and its transpose is J.
        self._J_transposed = np.zeros((num_w, num_g))
        self._buffer, self._evaluate = function.buffer()
        self._buffer.set_arg(0, memoryview(self._w))
        self._buffer.set_res(0, memoryview(self._g))
        self._buffer.set_res(1, memoryview(self._J_transposed))
        self.calls = 0

    def __call__(self, w):
        self.calls += 1
        if w.dtype != object:
            self._w[:] = w
            self._evaluate()
            return self._g.copy()
        self._w[:] = ExtractValue(w).ravel()
        self._evaluate()
        jacobian = self._J_transposed.T @ ExtractGradient(w)
        return InitializeAutoDiff(self._g, jacobian).ravel()


class _AutoDiffDefect:
    """d = x⁺ − RK4(x, u, h) for z = [x; u; x⁺], on floats or AutoDiffXd (one interval)."""

    def __init__(self, h: float, model: ArmModel, substeps: int = 1):
        self._h, self._model, self._substeps = h, model, substeps
        self._nx, self._nu = 2 * model.num_joints, model.num_joints
        self.calls = 0

    def __call__(self, z):
        self.calls += 1
        NX, NU = self._nx, self._nu
        x, u, x_next = z[:NX], z[NX : NX + NU], z[NX + NU :]
        return x_next - np.asarray(self._model.rk4_step(x, u, self._h, self._substeps)).reshape(NX)


class DrakeBackend(OcpBackend):
    """Multiple-shooting OCP as a Drake MathematicalProgram; see the module docstring.

    ``solver``: ``"snopt"`` (default) or ``"ipopt"``. ``gradients``:
    ``"casadi"`` (default, a Python constraint with CasADi's exact Jacobian)
    or ``"symbolic"`` (RK4 slopes as decision variables, symbolic constraints);
    ``"autodiff"`` and ``"symbolic"`` need a model whose dynamics run on Drake's
    scalars (``model.supports_drake_scalars``: the paper's equations).
    ``transcription``: a shared
    :class:`~drake_arm.controllers.transcription.Transcription` of (config,
    model) without ``linearize_about`` (default: a new one).
    """

    def __init__(
        self,
        config: NmpcConfig,
        model: ArmModel | None = None,
        *,
        solver: str = "snopt",
        gradients: str = "casadi",
        transcription: Transcription | None = None,
    ):
        if transcription is not None and model is None:
            model = transcription.model
        super().__init__(config, model)
        if config.disturbance_input:
            # Its defects are built from the decision variables alone (no parameters).
            raise ValueError(
                "NmpcConfig.disturbance_input = True is not allowed with backend 'drake': use "
                "backend 'casadi' or 'fast'"
            )
        if solver not in SOLVERS:
            raise ValueError(f"DrakeBackend solver = {solver!r}: choose one of {SOLVERS}")
        if gradients not in GRADIENTS:
            raise ValueError(f"DrakeBackend gradients = {gradients!r}: choose one of {GRADIENTS}")
        if gradients != "casadi" and not self._model.supports_drake_scalars:
            raise ValueError(
                f"DrakeBackend gradients = {gradients!r} needs a model that runs on Drake's "
                f"AutoDiffXd and Expression; {type(self._model).__name__} runs on CasADi only: "
                "use gradients = 'casadi'"
            )
        if gradients != "casadi" and (
            config.prediction_substeps != 1 or config.prediction_method != "rk4"
        ):
            raise ValueError(
                f"DrakeBackend gradients = {gradients!r} takes one RK4 step per interval; "
                f"NmpcConfig.prediction_method = {config.prediction_method!r} with "
                f"prediction_substeps = {config.prediction_substeps}: use gradients = 'casadi'"
            )
        self._solver_name, self._gradients = solver, gradients
        if transcription is not None and transcription.linearize_about is not None:
            raise ValueError("DrakeBackend takes a transcription without linearize_about")
        # The shared NLP: its terminal weight and, for "casadi", its defects' Function.
        self._transcription = transcription_for(config, self._model, transcription=transcription)
        self._ipopt = None  # _ipopt_backend's: the terminal hold's IPOPT, on first need
        N = config.horizon
        NX, NU = config.nx, config.nu
        self._Q_N = self._transcription.terminal_weight

        prog = MathematicalProgram()
        self._X = prog.NewContinuousVariables(N + 1, NX, "x")
        self._U = prog.NewContinuousVariables(N, NU, "u")
        self._num_x = NX * (N + 1)

        # eq. (18), one QuadraticCost per node so that Drake differentiates small
        # bindings: (x_k − x_ref,k)ᵀ W (x_k − x_ref,k) = xᵀ W x − 2 (W x_ref)ᵀ x + const,
        # Hessian 2W fixed; per solve only the linear and constant terms change.
        self._weights = [np.diag(config.Q)] * N + [self._Q_N] + [np.diag(config.R)] * N
        node_variables = list(self._X) + list(self._U)
        self._costs = [
            prog.AddQuadraticCost(2.0 * W, np.zeros(W.shape[0]), 0.0, v, is_convex=True).evaluator()
            for W, v in zip(self._weights, node_variables, strict=True)
        ]
        self._x0_bounds = prog.AddBoundingBoxConstraint(
            np.zeros(NX), np.zeros(NX), self._X[0]
        ).evaluator()
        x_min, x_max = config.state_bounds()
        u_min, u_max = config.torque_bounds()
        prog.AddBoundingBoxConstraint(np.tile(x_min, N), np.tile(x_max, N), self._X[1:].ravel())
        prog.AddBoundingBoxConstraint(np.tile(u_min, N), np.tile(u_max, N), self._U.ravel())

        self._callback = None
        self._K = None
        if gradients == "casadi":
            # One constraint for all N defects: one Python call per solver evaluation
            # (N calls of a per-interval constraint measured slower, see docstring).
            function, sparsity = self._transcription.defect_function()
            self._callback = _DefectCallback(function)
            binding = prog.AddConstraint(
                self._callback,
                np.zeros(NX * N),
                np.zeros(NX * N),
                np.concatenate([self._X.ravel(), self._U.ravel()]),
                description="rk4_defects",
            )
            binding.evaluator().SetGradientSparsityPattern(sparsity)
        elif gradients == "autodiff":
            # One constraint per interval on (x_k, u_k, x_{k+1}), evaluated by the
            # shared dynamics on whatever scalar Drake passes (float or AutoDiffXd).
            self._callback = _AutoDiffDefect(config.h, self._model, config.prediction_substeps)
            for k in range(N):
                prog.AddConstraint(
                    self._callback,
                    np.zeros(NX),
                    np.zeros(NX),
                    np.concatenate([self._X[k], self._U[k], self._X[k + 1]]),
                    description=f"rk4_defect_{k}",
                )
        else:
            self._K = self._add_symbolic_defects(prog)
        self._prog = prog

        if solver == "snopt":
            self._solver = SnoptSolver()
            options = SolverOptions()
            sid = SnoptSolver.id()
            options.SetOption(sid, "Major optimality tolerance", config.tolerance)
            options.SetOption(sid, "Major feasibility tolerance", config.tolerance)
            options.SetOption(sid, "Major iterations limit", config.max_iter)
            # Scale option 2 also scales the nonlinear constraints (the default 1
            # only the linear ones): about half the evaluations on this problem.
            options.SetOption(sid, "Scale option", 2)
        else:
            self._solver = IpoptSolver()
            options = SolverOptions()
            sid = IpoptSolver.id()
            options.SetOption(sid, "tol", config.tolerance)
            options.SetOption(sid, "constr_viol_tol", config.tolerance)
            options.SetOption(sid, "max_iter", config.max_iter)
            options.SetOption(sid, "print_level", 0)
            if config.solve_time_cap is not None:  # else judged after the fact (nmpc.py)
                options.SetOption(sid, "max_wall_time", config.solve_time_cap)
        self._options = options

    @property
    def transcription(self) -> Transcription:
        """The shared NLP transcription (terminal weight, defects' Function)."""
        return self._transcription

    def model_step(self, x: np.ndarray, u: np.ndarray) -> np.ndarray:
        """The prediction model x_{k+1} = F(x_k, u_k) in floats (the transcription's)."""
        return self._transcription.model_step(x, u)

    @property
    def program(self) -> MathematicalProgram:
        """The MathematicalProgram (built once; solve() only updates its data)."""
        return self._prog

    def _add_symbolic_defects(self, prog: MathematicalProgram) -> np.ndarray:
        """RK4 with the slopes k1..k4 of every interval as variables K (N, 4, 4)."""
        N, h, NX = self._config.horizon, self._config.h, self._config.nx
        model = self._model
        K = prog.NewContinuousVariables(N * 4, NX, "k").reshape(N, 4, NX)
        # numpy's object loops report a floating-point "invalid" flag that Drake's
        # symbolic arithmetic leaves set; the Expressions themselves are exact.
        with np.errstate(invalid="ignore"):
            for k in range(N):
                x, u = self._X[k], self._U[k]
                for i, c in enumerate(_RK4_NODES):
                    stage = x if i == 0 else x + (c * h) * K[k, i - 1]
                    f = np.asarray(model.forward_dynamics(stage, u))
                    prog.AddConstraint(eq(K[k, i], f))
                k1, k2, k3, k4 = K[k]
                prog.AddLinearEqualityConstraint(
                    eq(self._X[k + 1], x + (h / 6) * (k1 + 2 * k2 + 2 * k3 + k4))
                )
        return K

    def _slopes(self, X: np.ndarray, U: np.ndarray) -> np.ndarray:
        """The RK4 slopes (N, 4, 4) of the guess (X, U), as the guess for K."""
        N, h, NX = self._config.horizon, self._config.h, self._config.nx
        model = self._model
        K = np.empty((N, 4, NX))
        for k in range(N):
            for i, c in enumerate(_RK4_NODES):
                stage = X[k] if i == 0 else X[k] + (c * h) * K[k, i - 1]
                K[k, i] = np.asarray(model.forward_dynamics(stage, U[k]))
        return K

    def _update_costs(self, problem: OcpProblem) -> None:
        """Point the cost terms at this problem's reference (x_ref, u_ref)."""
        references = list(problem.x_ref) + list(problem.u_ref)
        for cost, W, reference in zip(self._costs, self._weights, references, strict=True):
            W_reference = W @ reference
            cost.UpdateCoefficients(
                2.0 * W, -2.0 * W_reference, reference @ W_reference, is_convex=True
            )

    # IPOPT on this backend's transcription, built on first need (the transcribed
    # backends' own: it reads only self._transcription and self._ipopt).
    _ipopt_backend = TranscribedBackend._ipopt_backend

    def solve(self, problem: OcpProblem, warm_start: OcpSolution | None = None) -> OcpSolution:
        N = self._config.horizon
        if problem.horizon != N:
            raise ValueError(
                f"problem has horizon {problem.horizon}; this backend was built for {N}"
            )
        if problem.hold:  # NmpcConfig.terminal_hold: IPOPT's own NLP, not this program
            return self._ipopt_backend().solve(problem, warm_start)
        self._update_costs(problem)
        self._x0_bounds.set_bounds(problem.x0, problem.x0)

        X_guess, U_guess = self.initial_guess(problem, warm_start)
        guess = np.zeros(self._prog.num_vars())
        self._prog.SetDecisionVariableValueInVector(self._X, X_guess, guess)
        self._prog.SetDecisionVariableValueInVector(self._U, U_guess, guess)
        if self._K is not None:
            self._prog.SetDecisionVariableValueInVector(
                self._K.reshape(-1, self._config.nx),
                self._slopes(X_guess, U_guess).reshape(-1, self._config.nx),
                guess,
            )

        calls_before = self._callback.calls if self._callback is not None else 0
        start = time.perf_counter()
        result = self._solver.Solve(self._prog, guess, self._options)
        solve_time = time.perf_counter() - start
        evaluations = 0
        if self._callback is not None:
            # The per-interval form is called N times per evaluation of the constraints.
            calls = self._callback.calls - calls_before
            evaluations = calls // N if self._gradients == "autodiff" else calls

        X = np.asarray(result.GetSolution(self._X), dtype=float).reshape(N + 1, self._config.nx)
        U = np.asarray(result.GetSolution(self._U), dtype=float).reshape(N, self._config.nu)
        u_min, u_max = self._config.torque_bounds()
        u0 = np.clip(np.nan_to_num(U[0], nan=0.0), u_min, u_max)
        status = result.get_solution_result().name
        solution = OcpSolution(
            u0=u0,
            U=U,
            X=X,
            cost=float(result.get_optimal_cost()),
            success=bool(result.is_success()),
            status=status,
            iterations=int(evaluations),
            solve_time=solve_time,
        )
        if solution.success and not solution.is_finite():
            solution = dataclasses.replace(solution, success=False, status="NonFinite_Solution")
        return solution
