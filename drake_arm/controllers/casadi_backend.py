"""The NMPC's OCP as a parametric CasADi NLP solved by IPOPT.

The NLP is built once per controller: decision variables w = [vec(X); vec(U)]
(X is 2n × (N + 1), U is n × N, stored node by node), parameters
p = [x̂; vec(X_ref); vec(U_ref)], constraints g = [x_0 − x̂; x_{k+1} − RK4(x_k, u_k, h)],
with CasADi's exact derivatives (the SX graph of the arm model's forward dynamics).
IPOPT runs with its output silenced and, when a warm start with multipliers is
given, from that primal-dual point (``warm_start_init_point = yes`` with the
push and fraction options at 1e-9, so IPOPT does not move the guess back into
the interior; a small initial barrier parameter for the same reason). Without
multipliers (the first sample, or ``warm_start=False``) a second solver instance
with IPOPT's default initialisation starts from the reference (X = X_ref with
x_0 = x̂, U = U_ref), or from the given primal plan.
"""

from __future__ import annotations

import dataclasses

import casadi as ca
import numpy as np

from drake_arm.arm_model import ArmModel
from drake_arm.controllers.ocp import (
    NmpcConfig,
    OcpBackend,
    OcpProblem,
    OcpSolution,
    linearize_rk4,
    prediction_defect,
    prediction_function,
    rest_point,
    shift_solution,
    terminal_weight,
)

# IPOPT options for every solve: silent, exact Hessian (IPOPT's default when
# CasADi provides it, stated for the reader).
_IPOPT_OPTIONS = {
    "print_level": 0,
    "sb": "yes",  # no banner
    "hessian_approximation": "exact",
    # IPOPT relaxes every bound by 1e-8·max(1, |bound|) by default, which lets the
    # torque reach 20 + 2e-7 N·m; 0 keeps the iterates inside the true bounds (same
    # iteration counts, measured). The applied u_0 is clipped as well.
    "bound_relax_factor": 0.0,
}
# Warm start from the shifted primal-dual solution. The defaults (push 1e-2,
# frac 1e-2, mu_init 0.1) move a good guess back to the barrier's centre and
# cost iterations; these keep it. Measured, mean iterations over the default 5 s
# loop at dt = 0.01 / 0.1 s: cold 5.3 / 5.5; warm with mu_init 0.1: 3.9 / 5.1;
# 1e-4: 3.0 / 3.1; 1e-6: 2.1 / 3.1; 1e-8: 2.2 / 3.1.
_WARM_START_OPTIONS = {
    "warm_start_init_point": "yes",
    "warm_start_bound_push": 1e-9,
    "warm_start_bound_frac": 1e-9,
    "warm_start_slack_bound_push": 1e-9,
    "warm_start_slack_bound_frac": 1e-9,
    "warm_start_mult_bound_push": 1e-9,
    "mu_init": 1e-6,
}


@dataclasses.dataclass(frozen=True, eq=False)
class _Multipliers:
    """IPOPT's multipliers in CasADi's layout: lam_x (like w) and lam_g (like g)."""

    lam_x: np.ndarray
    lam_g: np.ndarray

    def __post_init__(self):
        for array in (self.lam_x, self.lam_g):
            array.setflags(write=False)  # shared by value, never modified


class CasadiBackend(OcpBackend):
    """Multiple-shooting NLP in CasADi, solved by IPOPT; see the module docstring.

    ``linearize_about`` (a rest configuration q*, rad) is for analysis and
    tests: it replaces the RK4 model by its linearisation about the rest state
    [q*, 0] with holding torque G(q*), and takes the LQR terminal weight there,
    so that the unconstrained OCP is exactly a finite-horizon LQR problem.
    """

    def __init__(
        self,
        config: NmpcConfig,
        model: ArmModel | None = None,
        *,
        linearize_about=None,
    ):
        super().__init__(config, model)
        model = self._model
        N = config.horizon
        NX, NU = config.nx, config.nu
        if linearize_about is None:
            self._linear = None
            self._Q_N = terminal_weight(config, model)
        else:
            x_rest, u_rest = rest_point(linearize_about, model)
            A, B = linearize_rk4(config, model, x_rest, u_rest)
            self._linear = (A, B, x_rest, u_rest)
            self._Q_N = terminal_weight(config, model, q_rest=linearize_about)

        X = ca.SX.sym("X", NX, N + 1)
        U = ca.SX.sym("U", NU, N)
        x_hat = ca.SX.sym("x_hat", NX)
        X_ref = ca.SX.sym("X_ref", NX, N + 1)
        U_ref = ca.SX.sym("U_ref", NU, N)
        Q, R, Q_N = (ca.DM(W) for W in (np.diag(config.Q), np.diag(config.R), self._Q_N))

        cost = 0
        constraints = [X[:, 0] - x_hat]
        for k in range(N):
            dx, du = X[:, k] - X_ref[:, k], U[:, k] - U_ref[:, k]
            cost += ca.dot(dx, Q @ dx) + ca.dot(du, R @ du)  # eq. (18)
            constraints.append(self._defect(X[:, k], U[:, k], X[:, k + 1]))  # eq. (20)
        dx_N = X[:, N] - X_ref[:, N]
        cost += ca.dot(dx_N, Q_N @ dx_N)

        # The model as a CasADi Function (fast from Python), for the warm start's last node.
        self._step_function = self._transition_function()

        nlp = {
            "x": ca.vertcat(ca.vec(X), ca.vec(U)),
            "p": ca.vertcat(x_hat, ca.vec(X_ref), ca.vec(U_ref)),
            "f": cost,
            "g": ca.vertcat(*constraints),
        }
        ipopt = {**_IPOPT_OPTIONS, "tol": config.tolerance, "max_iter": config.max_iter}
        if config.solve_time_cap is not None:
            # IPOPT >= 3.14 stops with Maximum_WallTime_Exceeded (the controller's fallback).
            ipopt["max_wall_time"] = config.solve_time_cap
        common = {"print_time": False, "record_time": True}
        self._cold_solver = ca.nlpsol("nmpc_cold", "ipopt", nlp, {**common, "ipopt": ipopt})
        self._warm_solver = ca.nlpsol(
            "nmpc_warm", "ipopt", nlp, {**common, "ipopt": {**ipopt, **_WARM_START_OPTIONS}}
        )

        # Bounds: x_0 is free (pinned by the constraint x_0 = x̂), x_1..x_N and U bounded.
        x_min, x_max = config.state_bounds()
        u_min, u_max = config.torque_bounds()
        # Constant inputs as DM once: converting a numpy array costs ~16 µs per call.
        self._lbw = ca.DM(
            np.concatenate([np.full(NX, -np.inf), np.tile(x_min, N), np.tile(u_min, N)])
        )
        self._ubw = ca.DM(
            np.concatenate([np.full(NX, np.inf), np.tile(x_max, N), np.tile(u_max, N)])
        )
        self._g_zero = ca.DM.zeros(NX * (N + 1))
        self._num_x = NX * (N + 1)

    def _defect(self, x, u, x_next):
        """The interval's dynamics constraint (ocp.prediction_defect, or the linear model's)."""
        if self._linear is None:
            return prediction_defect(self._config, self._model, x, u, x_next)
        return x_next - self._linear_step(x, u)

    def _linear_step(self, x, u):
        A, B, x_rest, u_rest = self._linear
        return x_rest + ca.DM(A) @ (x - x_rest) + ca.DM(B) @ (u - u_rest)

    def _transition_function(self) -> ca.Function:
        """x⁺ = F(x, u) of the NLP's model as a CasADi Function (x, u) -> x⁺."""
        if self._linear is None:
            return prediction_function(self._config, self._model)
        x, u = ca.SX.sym("x", self._config.nx), ca.SX.sym("u", self._config.nu)
        return ca.Function("model_step", [x, u], [self._linear_step(x, u)])

    def model_step(self, x: np.ndarray, u: np.ndarray) -> np.ndarray:
        """The NLP's own model x_{k+1} = F(x_k, u_k) in floats (RK4, or its linearisation)."""
        return np.asarray(self._step_function(x, u)).ravel()

    def solve(self, problem: OcpProblem, warm_start: OcpSolution | None = None) -> OcpSolution:
        N = self._config.horizon
        if problem.horizon != N:
            raise ValueError(
                f"problem has horizon {problem.horizon}; this backend was built for {N}"
            )
        p = np.concatenate([problem.x0, problem.x_ref.ravel(), problem.u_ref.ravel()])
        X_guess, U_guess = self.initial_guess(problem, warm_start)
        multipliers = None
        if warm_start is not None and self._config.warm_start:
            if isinstance(warm_start.warm_start_data, _Multipliers):
                multipliers = warm_start.warm_start_data
        w_guess = np.concatenate([X_guess.ravel(), U_guess.ravel()])
        if multipliers is None:
            solver = self._cold_solver
            lam_x, lam_g = 0.0, 0.0
        else:
            solver = self._warm_solver
            lam_x, lam_g = multipliers.lam_x, multipliers.lam_g
        result = solver(
            x0=w_guess,
            p=p,
            lbx=self._lbw,
            ubx=self._ubw,
            lbg=self._g_zero,
            ubg=self._g_zero,
            lam_x0=lam_x,
            lam_g0=lam_g,
        )
        stats = solver.stats()
        w = np.asarray(result["x"]).ravel()
        X = w[: self._num_x].reshape(N + 1, self._config.nx)
        U = w[self._num_x :].reshape(N, self._config.nu)
        cost = float(result["f"])
        u_min, u_max = self._config.torque_bounds()
        u0 = np.clip(U[0], u_min, u_max)
        solution = OcpSolution(
            u0=u0,
            U=U,
            X=X,
            cost=cost,
            success=bool(stats["success"]),
            status=str(stats["return_status"]),
            iterations=int(stats["iter_count"]),
            solve_time=float(stats["t_wall_total"]),
            warm_start_data=_Multipliers(
                np.asarray(result["lam_x"]).ravel(), np.asarray(result["lam_g"]).ravel()
            ),
        )
        if solution.success and not solution.is_finite():
            solution = dataclasses.replace(solution, success=False, status="NonFinite_Solution")
        return solution

    def shift(self, solution: OcpSolution, x0: np.ndarray | None = None) -> OcpSolution:
        """Shift the primal plan and IPOPT's multipliers by one node."""
        shifted = shift_solution(solution, x0=x0, step=self.model_step)
        data = solution.warm_start_data
        if not isinstance(data, _Multipliers):
            return shifted
        N, NX, NU = self._config.horizon, self._config.nx, self._config.nu
        lam_X = _shift_columns(data.lam_x[: self._num_x].reshape(N + 1, NX))
        lam_X[0] = 0.0  # x_0 has no bounds
        lam_U = _shift_columns(data.lam_x[self._num_x :].reshape(N, NU))
        # lam_g block j is the costate of node j (x_0 = x̂ for j = 0, else defect j-1).
        lam_g = _shift_columns(data.lam_g.reshape(N + 1, NX))
        lam_x = np.concatenate([lam_X.ravel(), lam_U.ravel()])
        return dataclasses.replace(shifted, warm_start_data=_Multipliers(lam_x, lam_g.ravel()))


def _shift_columns(rows: np.ndarray) -> np.ndarray:
    """[r_1, ..., r_last, r_last]: node-wise values advanced by one node."""
    return np.vstack([rows[1:], rows[-1:]])
