"""The NMPC's OCP as a parametric CasADi NLP solved by IPOPT.

The NLP is the shared multiple-shooting transcription
(:class:`~drake_arm.controllers.transcription.Transcription`, built once per
controller): decision variables w = [vec(X); vec(U)] (X is 2n × (N + 1), U is
n × N, stored node by node), parameters p = [x̂; vec(X_ref); vec(U_ref)],
constraints g = [x_0 − x̂; x_{k+1} − RK4(x_k, u_k, h)], with CasADi's exact
derivatives (the SX graph of the arm model's forward dynamics).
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
from drake_arm.controllers.ocp import NmpcConfig, OcpProblem, OcpSolution
from drake_arm.controllers.transcription import Multipliers, TranscribedBackend, Transcription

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


class CasadiBackend(TranscribedBackend):
    """The shared multiple-shooting NLP solved by IPOPT; see the module docstring.

    The NLP is a :class:`~drake_arm.controllers.transcription.Transcription`
    of (config, model, ``linearize_about``), built here or given as
    ``transcription`` (then config must be its config; model and
    ``linearize_about``, if given, must match it). ``linearize_about`` (a
    rest configuration q*, rad) is for analysis and tests: it replaces the
    RK4 model by its linearisation about the rest state [q*, 0] with holding
    torque G(q*), and takes the LQR terminal weight there, so that the
    unconstrained OCP is exactly a finite-horizon LQR problem.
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
        ipopt = {**_IPOPT_OPTIONS, "tol": config.tolerance, "max_iter": config.max_iter}
        if config.solve_time_cap is not None:
            # IPOPT >= 3.14 stops with Maximum_WallTime_Exceeded (the controller's fallback).
            ipopt["max_wall_time"] = config.solve_time_cap
        common = {"print_time": False, "record_time": True}
        if config.ipopt_hessian == "gauss-newton":
            # The cost's constant Hessian only: the same KKT point, much cheaper iterations
            # at 7 DOF (benchmarks/arm_nmpc.py), slower convergence far from the optimum.
            common["hess_lag"] = transcription.gauss_newton_hessian(upper_triangle=True)
        nlp = transcription.nlp
        self._cold_solver = ca.nlpsol("nmpc_cold", "ipopt", nlp, {**common, "ipopt": ipopt})
        self._warm_solver = ca.nlpsol(
            "nmpc_warm", "ipopt", nlp, {**common, "ipopt": {**ipopt, **_WARM_START_OPTIONS}}
        )
        self._ipopt_options = ipopt
        self._hold_solvers = None  # (HoldNlp, cold, warm) of the hold, built on first need

    def _hold(self):
        """(HoldNlp, cold solver, warm solver) of the terminal hold (built once)."""
        if self._hold_solvers is None:
            hold = self._transcription.hold_nlp()
            # The exact Hessian: the hold's constraints are curved (the holding torque).
            common = {"print_time": False, "record_time": True}
            ipopt = self._ipopt_options
            cold = ca.nlpsol("nmpc_hold_cold", "ipopt", hold.nlp, {**common, "ipopt": ipopt})
            warm = ca.nlpsol(
                "nmpc_hold_warm",
                "ipopt",
                hold.nlp,
                {**common, "ipopt": {**ipopt, **_WARM_START_OPTIONS}},
            )
            self._hold_solvers = (hold, cold, warm)
        return self._hold_solvers

    def solve(self, problem: OcpProblem, warm_start: OcpSolution | None = None) -> OcpSolution:
        N = self._config.horizon
        if problem.horizon != N:
            raise ValueError(
                f"problem has horizon {problem.horizon}; this backend was built for {N}"
            )
        transcription = self._transcription
        p = transcription.parameters(problem)
        X_guess, U_guess = self.initial_guess(problem, warm_start)
        multipliers = None
        if warm_start is not None and self._config.warm_start:
            if isinstance(warm_start.warm_start_data, Multipliers):
                multipliers = warm_start.warm_start_data
        w_guess = transcription.pack(X_guess, U_guess)
        if problem.hold:
            if self._config.terminal_hold is None:
                raise ValueError("OcpProblem.hold needs NmpcConfig.terminal_hold")
            hold, cold, warm = self._hold()
            # The plan and its multipliers carry over (w', g' extend w, g); the slacks
            # start at 0, the holding torque at the plan's last input, their multipliers at 0.
            extra = np.concatenate([np.zeros(2 * self._config.nu), U_guess[-1]])
            w_guess = np.concatenate([w_guess, extra])
            bounds = dict(lbx=hold.lower, ubx=hold.upper, lbg=hold.lower_g, ubg=hold.upper_g)
            if multipliers is None:
                solver, lam_x, lam_g = cold, 0.0, 0.0
            else:
                solver = warm
                hold_x, hold_g = multipliers.hold_x, multipliers.hold_g
                if hold_x is None:  # the previous sample had no hold
                    hold_x, hold_g = np.zeros(hold.num_extra_w), np.zeros(hold.num_extra_g)
                lam_x = np.concatenate([multipliers.lam_x, hold_x])
                lam_g = np.concatenate([multipliers.lam_g, hold_g])
        else:
            bounds = dict(
                lbx=transcription.lower_dm,
                ubx=transcription.upper_dm,
                lbg=transcription.g_zero,
                ubg=transcription.g_zero,
            )
            if multipliers is None:
                solver = self._cold_solver
                lam_x, lam_g = 0.0, 0.0
            else:
                solver = self._warm_solver
                lam_x, lam_g = multipliers.lam_x, multipliers.lam_g
        result = solver(x0=w_guess, p=p, lam_x0=lam_x, lam_g0=lam_g, **bounds)
        stats = solver.stats()
        num_w, num_g = transcription.num_w, transcription.num_g
        X, U = transcription.unpack(np.asarray(result["x"]).ravel()[:num_w])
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
            # In the NLP's layout, a hold's own multipliers apart (Multipliers.hold_x,
            # hold_g): the next sample's warm start, whichever NLP it solves.
            warm_start_data=_multipliers(result, num_w, num_g, problem.hold),
        )
        if solution.success and not solution.is_finite():
            solution = dataclasses.replace(solution, success=False, status="NonFinite_Solution")
        return solution

    def shift(self, solution: OcpSolution, x0: np.ndarray | None = None) -> OcpSolution:
        """Shift the primal plan and IPOPT's multipliers by one node."""
        return self._transcription.shift_warm_start(solution, x0, step=self.model_step)


def _multipliers(result: dict, num_w: int, num_g: int, hold: bool) -> Multipliers:
    """IPOPT's multipliers in the NLP's layout, with the hold's own apart (a hold sample)."""
    lam_x = np.asarray(result["lam_x"]).ravel()
    lam_g = np.asarray(result["lam_g"]).ravel()
    if not hold:
        return Multipliers(lam_x, lam_g)
    return Multipliers(
        lam_x[:num_w].copy(), lam_g[:num_g].copy(), lam_x[num_w:].copy(), lam_g[num_g:].copy()
    )
