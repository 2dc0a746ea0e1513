"""The least tracking error any controller within the limits can reach: a lower bound.

:func:`best_tracking` solves one optimal control problem over the whole run, with the
future reference known and the arm's model exact: minimise Σ_k |q_k − q_ref(t_k)|² over
the torques, held for h each (RK4 steps of the model), within the torque, velocity and
angle bounds, from the run's initial state. Every causal controller on that arm with
those limits (an NMPC with any horizon, weights or estimator, a PID) has at least this
summed squared error, so its RMS per joint is a floor: what a target such as "at most
5 mrad" is up against. (Per joint the floor is the optimum's own RMS split, not a
per-joint minimum: weighting the joints differently moves error between them.)

    python diagrams/tracking_bound.py --m2 1.5 --duration 10
"""

from __future__ import annotations

import dataclasses
import time

import casadi as ca
import numpy as np

from drake_arm.arm_model import ArmModel
from drake_arm.controllers.ocp import NmpcConfig
from drake_arm.references import JointReference


@dataclasses.dataclass(frozen=True)
class TrackingBound:
    """The optimum of :func:`best_tracking`."""

    rms: tuple[float, ...]  # rad per joint, over the K + 1 nodes
    max: tuple[float, ...]  # rad per joint
    t: np.ndarray  # (K + 1,) s
    q: np.ndarray  # (K + 1, n) rad, the optimal trajectory
    u: np.ndarray  # (K, n) N·m
    solve_time: float  # s
    status: str  # IPOPT's


def best_tracking(
    model: ArmModel,
    reference: JointReference,
    config: NmpcConfig,
    *,
    duration: float,
    h: float = 0.01,
    x0=None,
) -> TrackingBound:
    """The least Σ|q − q_ref|² of any torque sequence (held for ``h``) within ``config``'s
    torque, velocity and angle bounds, over ``duration`` s from ``x0`` (default: at rest
    at q_ref(0), as the runs start); see the module docstring."""
    n = model.num_joints
    if not (h > 0 and duration >= h):
        raise ValueError(
            f"best_tracking: h = {h!r} s and duration = {duration!r} s: need 0 < h <= duration"
        )
    K = int(round(duration / h))
    t = h * np.arange(K + 1)
    q_ref = reference.evaluate_many(t)[:, :n]
    x0 = np.concatenate([q_ref[0], np.zeros(n)]) if x0 is None else np.asarray(x0, float)
    x, u = ca.SX.sym("x", 2 * n), ca.SX.sym("u", n)
    step = ca.Function("step", [x, u], [model.rk4_step(x, u, h)]).map(K)
    opti = ca.Opti()
    X, U = opti.variable(2 * n, K + 1), opti.variable(n, K)
    opti.subject_to(X[:, 0] == x0)
    opti.subject_to(X[:, 1:] == step(X[:, :-1], U))
    limit = np.array(config.torque_limit)
    opti.subject_to(opti.bounded(-limit, U, limit))
    velocity = np.array(config.velocity_limit)
    opti.subject_to(opti.bounded(-velocity, X[n:, 1:], velocity))
    lower, upper = (np.array(b) for b in (config.position_lower, config.position_upper))
    finite = np.isfinite(lower) & np.isfinite(upper)
    for i in np.flatnonzero(finite):
        opti.subject_to(opti.bounded(lower[i], X[i, 1:], upper[i]))
    error = X[:n, :] - q_ref.T
    opti.minimize(ca.sumsqr(error))
    opti.set_initial(X[:n, :], q_ref.T)
    options = {"print_level": 0, "sb": "yes", "max_iter": 3000, "tol": 1e-10}
    opti.solver("ipopt", {"print_time": False}, options)
    start = time.perf_counter()
    solution = opti.solve_limited()
    elapsed = time.perf_counter() - start
    E = np.atleast_2d(solution.value(error))
    return TrackingBound(
        rms=tuple(np.sqrt(np.mean(E**2, axis=1)).tolist()),
        max=tuple(np.abs(E).max(axis=1).tolist()),
        t=t,
        q=np.atleast_2d(solution.value(X[:n, :])).T,
        u=np.atleast_2d(solution.value(U)).T,
        solve_time=elapsed,
        status=str(opti.stats()["return_status"]),
    )
