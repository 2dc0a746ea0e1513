"""The NMPC's OCP transcribed once by direct multiple shooting, shared by the backends.

A :class:`Transcription` is built once per (config, model, ``linearize_about``)
and holds the parametric NLP in CasADi SX, with everything a solver backend
needs around it:

- decision variables w = [vec(X); vec(U)] (X is 2n × (N + 1), U is n × N,
  stored node by node: w = [x_0; ...; x_N; u_0; ...; u_{N-1}]);
- parameters p = [x̂; vec(X_ref); vec(U_ref)] (the payload's mass m after d with
  ``config.payload_input``; and the input disturbance d with
  ``config.disturbance_input``: the defects then take u + d);
- cost Σ_{k<N} |x_k − x_ref,k|²_Q + |u_k − u_ref,k|²_R + |x_N − x_ref,N|²_{Q_N} (eq. (18));
- constraints g = [x_0 − x̂; d_0; ...; d_{N-1}] = 0 with the defects
  d_k = x_{k+1} − F(x_k, u_k) (eq. (20), :func:`~drake_arm.controllers.ocp.prediction_defect`,
  or the linearised model's);
- bounds on w: x_0 free (pinned by x_0 = x̂, so a measurement outside the
  state bounds stays feasible), x_1..x_N and U bounded.

The backends use it through its public attributes only:
:class:`~drake_arm.controllers.casadi_backend.CasadiBackend` (IPOPT on
``nlp``), :class:`~drake_arm.controllers.fast_backend.SqpBackend` and
``FatropBackend`` (``oracle``, the bounds, ``step_function``; their IPOPT
fallback is a CasadiBackend on the same Transcription) and
:class:`~drake_arm.controllers.drake_backend.DrakeBackend` (``defect_function``,
``terminal_weight``). The model's graph is built once here; every Function
below is taken from the same SX expressions.
"""

from __future__ import annotations

import dataclasses

import casadi as ca
import numpy as np

from drake_arm.arm_model import ArmModel, PayloadArmModel
from drake_arm.controllers.ocp import (
    HOLD_PENALTY,
    HOLD_VELOCITY_MARGIN,
    NmpcConfig,
    OcpBackend,
    OcpProblem,
    OcpSolution,
    checked_model,
    linearize_rk4,
    prediction_defect,
    prediction_function,
    rest_point,
    shift_solution,
    terminal_weight,
)


@dataclasses.dataclass(frozen=True, eq=False)
class Multipliers:
    """An NLP solver's multipliers in CasADi's layout: ``lam_x`` (like w) and ``lam_g`` (like g).

    The warm-start payload of the CasADi backends (``OcpSolution.warm_start_data``);
    read-only arrays, shared by value.
    """

    lam_x: np.ndarray
    lam_g: np.ndarray
    # The terminal hold's own multipliers (of its extra variables and constraints,
    # Transcription.hold_nlp), after a sample solved with it; None otherwise.
    hold_x: np.ndarray | None = None
    hold_g: np.ndarray | None = None

    def __post_init__(self):
        for array in (self.lam_x, self.lam_g, self.hold_x, self.hold_g):
            if array is not None:
                array.setflags(write=False)  # shared by value, never modified


class Transcription:
    """The multiple-shooting NLP of one (config, model, linearize_about); see the module docstring.

    ``linearize_about`` (a rest configuration q*, rad) is for analysis and
    tests: it replaces the prediction model by its linearisation about the
    rest state [q*, 0] with holding torque G(q*), and takes the LQR terminal
    weight there, so that the unconstrained OCP is exactly a finite-horizon
    LQR problem.

    Attributes (all read-only by convention):

    ``config``, ``model``
        The :class:`NmpcConfig` and the prediction model (default: the paper's equations).
    ``linearize_about``
        q* as a tuple (``tuple(np.ravel(q).tolist())``), or None.
    ``linearization``
        (A, B, x*, u*) of the linear model, or None.
    ``terminal_weight``
        Q_N (2n × 2n) of the cost.
    ``nlp``
        The NLP for ``ca.nlpsol``: {"x": w, "p": p, "f": cost, "g": g} (SX).
    ``oracle``
        The same NLP as a Function "nlp" (x, p) -> (f, g), exactly the oracle
        ``nlpsol`` builds from ``nlp`` (for solvers built from a Function).
    ``num_x``, ``num_u``, ``num_w``, ``num_p``, ``num_g``
        Sizes: the state block of w (2n(N + 1)), the input block (nN), w, p
        and g (2n(N + 1): x_0 = x̂, then one block per defect).
    ``lower``, ``upper``
        Bounds on w as read-only numpy vectors (±inf on x_0), and as DM in
        ``lower_dm``, ``upper_dm`` (converting a numpy array per call costs
        ~16 µs).
    ``g_zero``
        The DM zero vector of g's size: lbg = ubg (every constraint is an equality).
    ``step_function``
        x⁺ = F(x, u) of the NLP's model as a CasADi Function "model_step"
        (RK4, the implicit midpoint rule, or the linearisation).
    """

    def __init__(
        self,
        config: NmpcConfig,
        model: ArmModel | None = None,
        *,
        linearize_about=None,
    ):
        model = checked_model(config, model)
        self.config = config
        self.model = model
        N = config.horizon
        NX, NU = config.nx, config.nu
        if linearize_about is None:
            self.linearize_about = None
            self.linearization = None
            self.terminal_weight = terminal_weight(config, model)
        else:
            self.linearize_about = tuple(np.ravel(linearize_about).tolist())
            x_rest, u_rest = rest_point(linearize_about, model)
            A, B = linearize_rk4(config, model, x_rest, u_rest)
            self.linearization = (A, B, x_rest, u_rest)
            self.terminal_weight = terminal_weight(config, model, q_rest=linearize_about)

        X = ca.SX.sym("X", NX, N + 1)
        U = ca.SX.sym("U", NU, N)
        x_hat = ca.SX.sym("x_hat", NX)
        X_ref = ca.SX.sym("X_ref", NX, N + 1)
        U_ref = ca.SX.sym("U_ref", NU, N)
        # The input disturbance (config.disturbance_input): x⁺ = F(x, u + d).
        d = ca.SX.sym("d", NU) if config.disturbance_input else None
        # The payload's mass (config.payload_input): the model carries m (a parameter).
        mass = ca.SX.sym("m") if config.payload_input else None
        if mass is not None:
            if not isinstance(model, PayloadArmModel):
                raise ValueError(
                    "NmpcConfig.payload_input = True needs a PayloadArmModel (the arm with "
                    f"and without 1 kg at the payload's point), got {type(model).__name__}"
                )
            self._predict_model = model.with_mass(mass)
        else:
            self._predict_model = model
        Q, R, Q_N = (ca.DM(W) for W in (np.diag(config.Q), np.diag(config.R), self.terminal_weight))

        cost = 0
        constraints = [X[:, 0] - x_hat]
        for k in range(N):
            dx, du = X[:, k] - X_ref[:, k], U[:, k] - U_ref[:, k]
            cost += ca.dot(dx, Q @ dx) + ca.dot(du, R @ du)  # eq. (18)
            torque = U[:, k] if d is None else U[:, k] + d
            constraints.append(self._defect(X[:, k], torque, X[:, k + 1]))  # eq. (20)
        dx_N = X[:, N] - X_ref[:, N]
        cost += ca.dot(dx_N, Q_N @ dx_N)
        parameters = [x_hat, ca.vec(X_ref), ca.vec(U_ref)]
        if d is not None:
            parameters.append(d)
        if mass is not None:
            parameters.append(mass)
        if config.tracks_end_effector:  # the end-effector term (NmpcConfig), nodes 1..N
            P_ref = ca.SX.sym("P_ref", 3, N + 1)
            position = _end_effector_position(config, model)
            for k in range(1, N + 1):
                dp = position(X[:NU, k]) - P_ref[:, k]
                cost += config.end_effector_weight * ca.dot(dp, dp)
            parameters.append(ca.vec(P_ref))

        # The model as a CasADi Function (fast from Python), for the warm start's last node.
        self.step_function = self._transition_function()

        w = ca.vertcat(ca.vec(X), ca.vec(U))
        p = ca.vertcat(*parameters)
        g = ca.vertcat(*constraints)
        self.nlp = {"x": w, "p": p, "f": cost, "g": g}
        self.oracle = ca.Function("nlp", [w, p], [cost, g], ["x", "p"], ["f", "g"])
        self._defects = ca.vertcat(*constraints[1:])
        self._defect_function = None

        self.num_x = NX * (N + 1)
        self.num_u = NU * N
        self.num_w = self.num_x + self.num_u
        self.num_p = p.size1()
        self.num_g = g.size1()

        # Bounds: x_0 is free (pinned by the constraint x_0 = x̂), x_1..x_N and U bounded.
        x_min, x_max = config.state_bounds()
        u_min, u_max = config.torque_bounds()
        self.lower_dm = ca.DM(
            np.concatenate([np.full(NX, -np.inf), np.tile(x_min, N), np.tile(u_min, N)])
        )
        self.upper_dm = ca.DM(
            np.concatenate([np.full(NX, np.inf), np.tile(x_max, N), np.tile(u_max, N)])
        )
        self.lower = np.asarray(self.lower_dm, dtype=float).ravel()
        self.upper = np.asarray(self.upper_dm, dtype=float).ravel()
        for array in (self.lower, self.upper):
            array.setflags(write=False)
        self.g_zero = ca.DM.zeros(self.num_g)
        self._terminal_node = X[:, N]
        self._disturbance = d
        self._hold_nlp = None

    # --- The model ------------------------------------------------------------------------

    def _defect(self, x, u, x_next):
        """The interval's dynamics constraint (ocp.prediction_defect, or the linear model's)."""
        if self.linearization is None:
            return prediction_defect(self.config, self._predict_model, x, u, x_next)
        return x_next - self._linear_step(x, u)

    def _linear_step(self, x, u):
        A, B, x_rest, u_rest = self.linearization
        return x_rest + ca.DM(A) @ (x - x_rest) + ca.DM(B) @ (u - u_rest)

    def _transition_function(self) -> ca.Function:
        """x⁺ = F(x, u) of the NLP's model as a CasADi Function (x, u) -> x⁺."""
        if self.linearization is None:
            return prediction_function(self.config, self.model)
        x, u = ca.SX.sym("x", self.config.nx), ca.SX.sym("u", self.config.nu)
        return ca.Function("model_step", [x, u], [self._linear_step(x, u)])

    def gauss_newton_hessian(self, *, upper_triangle: bool = False) -> ca.Function:
        """hess_lag(w, p, σ, λ) = σ·∇²f: the Hessian of the Lagrangian without the
        constraints' curvature, constant since the cost is a fixed quadratic in w.

        Both CasADi solvers take it as ``hess_lag``: sqpmethod the full matrix, IPOPT its
        upper triangle (``upper_triangle=True``). The fixed point is the NLP's own KKT point.
        """
        oracle = self.oracle
        w = ca.SX.sym("w", oracle.size1_in(0))
        p = ca.SX.sym("p", oracle.size1_in(1))
        lam_f = ca.SX.sym("lam_f")
        lam_g = ca.SX.sym("lam_g", oracle.size1_out(1))
        cost, _ = oracle(w, p)
        hessian = ca.hessian(cost, w)[0]
        assert not ca.depends_on(hessian, ca.vertcat(w, p)), "cost is not a fixed quadratic"
        H = ca.DM(ca.evalf(hessian))
        if upper_triangle:
            H = ca.triu(H)
        return ca.Function(
            "hess_gauss_newton",
            [w, p, lam_f, lam_g],
            [lam_f * H],
            ["x", "p", "lam_f", "lam_g"],
            ["hess_gamma_x_x"],
        )

    def defect_function(self) -> tuple[ca.Function, list[tuple[int, int]]]:
        """CasADi w ↦ (d, ∂d/∂w) for the N defects d = g[2n:], and ∂d/∂w's non-zeros.

        The Function "rk4_defects" has one input, w = [vec(X); vec(U)] node by
        node (a row-major numpy X (N + 1, 2n) ravels to the same order), and
        two outputs: the defects (2nN) and their Jacobian as a dense
        2nN × num_w matrix (CasADi writes it column-major). The list holds the
        Jacobian's structural non-zeros (row, column), e.g. for SNOPT. Built
        on first call from the NLP's own defect expressions, then cached.
        """
        if self._defect_function is None:
            w, g = self.nlp["x"], self._defects
            jacobian = ca.jacobian(g, w)
            rows, columns = jacobian.sparsity().get_triplet()
            function = ca.Function("rk4_defects", [w], [g, ca.densify(jacobian)])
            self._defect_function = (function, list(zip(rows, columns, strict=True)))
        return self._defect_function

    # --- The terminal hold ----------------------------------------------------------------

    def hold_nlp(self) -> HoldNlp:
        """The NLP with the terminal hold of ``config.terminal_hold`` (built on first call).

        It extends the NLP: w' = [w; s_v; s_τ; u_h] (n each) and g' = [g; a(q_N, u_h + d);
        v_N − s_v; −v_N − s_v; u_h − s_τ; −u_h − s_τ], with a the model's joint
        accelerations at rest, so u_h is the torque that holds the terminal pose (less the
        disturbance d), s_v, s_τ ≥ 0 the slacks of v_N = 0 and |u_h| ≤ β·τ_max, and the
        cost f + HOLD_PENALTY·Σ(s_v + s_τ) (an exact penalty). The plan's velocity bounds
        are scaled by HOLD_VELOCITY_MARGIN. w' and g' begin with w and g, so a plan and
        its multipliers carry over between the two NLPs by truncation and zero padding.
        """
        if self._hold_nlp is None:
            self._hold_nlp = _build_hold_nlp(self)
        return self._hold_nlp

    # --- Packing --------------------------------------------------------------------------

    def parameters(self, problem: OcpProblem, out: np.ndarray | None = None) -> np.ndarray:
        """p = [x̂; vec(X_ref); vec(U_ref)] of ``problem``, with ``config.disturbance_input``
        also its disturbance d (zero if None), and for an end-effector cost vec(P_ref) last;
        written into ``out`` if given."""
        blocks = [problem.x0, problem.x_ref.ravel(), problem.u_ref.ravel()]
        if self.config.disturbance_input:
            d = problem.disturbance
            blocks.append(np.zeros(self.config.nu) if d is None else d)
        if self.config.payload_input:
            m = problem.payload_mass
            blocks.append(np.array([0.0 if m is None else float(m)]))
        if self.config.tracks_end_effector:
            if problem.p_ref is None:
                raise ValueError("the OCP has an end-effector cost: give OcpProblem.p_ref")
            blocks.append(problem.p_ref.ravel())
        if out is None:
            return np.concatenate(blocks)
        start = 0
        for block in blocks:
            out[start : start + block.size] = block
            start += block.size
        return out

    def pack(self, X, U) -> np.ndarray:
        """w = [vec(X); vec(U)] from X (N + 1, 2n) and U (N, n)."""
        return np.concatenate([np.asarray(X).ravel(), np.asarray(U).ravel()])

    def unpack(self, w: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """(X (N + 1, 2n), U (N, n)) from w (views into w)."""
        N = self.config.horizon
        return (
            w[: self.num_x].reshape(N + 1, self.config.nx),
            w[self.num_x :].reshape(N, self.config.nu),
        )

    # --- Multipliers ----------------------------------------------------------------------

    def shift_multipliers(self, multipliers: Multipliers) -> Multipliers:
        """The multipliers advanced by one node, as the next sample's warm start.

        lam_x: node-wise like w (x_0's entries 0: it has no bounds); lam_g:
        block j is the costate of node j (x_0 = x̂ for j = 0, else defect
        j − 1). Each block moves one node forward, the last one repeated.
        """
        N, NX, NU = self.config.horizon, self.config.nx, self.config.nu
        lam_X = _shift_rows(multipliers.lam_x[: self.num_x].reshape(N + 1, NX))
        lam_X[0] = 0.0  # x_0 has no bounds
        lam_U = _shift_rows(multipliers.lam_x[self.num_x :].reshape(N, NU))
        lam_g = _shift_rows(multipliers.lam_g.reshape(N + 1, NX))
        lam_x = np.concatenate([lam_X.ravel(), lam_U.ravel()])
        # The hold's multipliers are of the terminal node's conditions: kept as they are.
        return Multipliers(lam_x, lam_g.ravel(), multipliers.hold_x, multipliers.hold_g)

    def shift_warm_start(
        self, solution: OcpSolution, x0: np.ndarray | None = None, *, step=None
    ) -> OcpSolution:
        """``solution`` shifted by one node: the primal plan (its last node by ``step``,
        default ``step_function``; see :func:`~drake_arm.controllers.ocp.shift_solution`)
        and, if ``warm_start_data`` holds :class:`Multipliers`, those too."""
        if step is None:
            step = self.model_step
        shifted = shift_solution(solution, x0=x0, step=step)
        data = solution.warm_start_data
        if not isinstance(data, Multipliers):
            return shifted
        return dataclasses.replace(shifted, warm_start_data=self.shift_multipliers(data))

    def model_step(self, x: np.ndarray, u: np.ndarray) -> np.ndarray:
        """x_{k+1} = F(x_k, u_k) of the NLP's model, in floats (a plain Function call)."""
        return np.asarray(self.step_function(x, u)).ravel()

    def matches(self, config: NmpcConfig, model: ArmModel | None, linearize_about) -> bool:
        """True if this transcription is the one of (config, model, linearize_about);
        None for ``model`` or ``linearize_about`` means "this transcription's"."""
        if config != self.config:
            return False
        if model is not None and model is not self.model and model.key != self.model.key:
            return False
        if linearize_about is None:
            return True
        return self.linearize_about == tuple(np.ravel(linearize_about).tolist())


@dataclasses.dataclass(frozen=True, eq=False)
class HoldNlp:
    """The terminal-hold NLP of :meth:`Transcription.hold_nlp` and its bounds (CasADi DM)."""

    nlp: dict
    lower: ca.DM
    upper: ca.DM
    lower_g: ca.DM
    upper_g: ca.DM
    num_extra_w: int  # the slacks and the holding torque, after w
    num_extra_g: int  # the hold's constraints, after g


def _build_hold_nlp(transcription: Transcription) -> HoldNlp:
    config, nlp = transcription.config, transcription.nlp
    n, N, NX = config.num_joints, config.horizon, config.nx
    beta = config.terminal_hold
    if beta is None:
        raise ValueError("NmpcConfig.terminal_hold is None: this OCP has no terminal hold")
    if transcription.linearization is not None:
        raise ValueError("the terminal hold needs the nonlinear model (no linearize_about)")
    extra = ca.SX.sym("hold", 3 * n)
    s_v, s_tau, u_hold = extra[:n], extra[n : 2 * n], extra[2 * n :]
    q_N, v_N = transcription._terminal_node[:n], transcription._terminal_node[n:]
    d = transcription._disturbance
    torque = u_hold if d is None else u_hold + d
    rest = ca.vertcat(q_N, ca.SX.zeros(n))
    accel = transcription._predict_model.forward_dynamics(rest, torque)[n:]
    g_hold = ca.vertcat(accel, v_N - s_v, -v_N - s_v, u_hold - s_tau, -u_hold - s_tau)
    cost = nlp["f"] + HOLD_PENALTY * ca.sum1(ca.vertcat(s_v, s_tau))
    hold_nlp = {
        "x": ca.vertcat(nlp["x"], extra),
        "p": nlp["p"],
        "f": cost,
        "g": ca.vertcat(nlp["g"], g_hold),
    }
    lower, upper = transcription.lower.copy(), transcription.upper.copy()
    velocities = np.zeros(transcription.num_w, dtype=bool)
    for k in range(1, N + 1):  # x_1..x_N's velocities (x_0 is free)
        velocities[k * NX + n : (k + 1) * NX] = True
    lower[velocities] *= HOLD_VELOCITY_MARGIN
    upper[velocities] *= HOLD_VELOCITY_MARGIN
    limit = beta * np.asarray(config.torque_limit, dtype=float)
    inf = np.full(n, np.inf)
    return HoldNlp(
        nlp=hold_nlp,
        lower=ca.DM(np.concatenate([lower, np.zeros(2 * n), -inf])),
        upper=ca.DM(np.concatenate([upper, inf, inf, inf])),
        lower_g=ca.DM(np.concatenate([np.zeros(transcription.num_g + n), -inf, -inf, -inf, -inf])),
        upper_g=ca.DM(
            np.concatenate([np.zeros(transcription.num_g + n), np.zeros(2 * n), limit, limit])
        ),
        num_extra_w=3 * n,
        num_extra_g=5 * n,
    )


def transcription_for(
    config: NmpcConfig,
    model: ArmModel | None = None,
    *,
    linearize_about=None,
    transcription: Transcription | None = None,
) -> Transcription:
    """``transcription`` if given (checked against the other arguments), else a new one."""
    if transcription is None:
        return Transcription(config, model, linearize_about=linearize_about)
    if not isinstance(transcription, Transcription):
        raise TypeError(
            f"transcription must be a Transcription, got {type(transcription).__name__}"
        )
    if not transcription.matches(config, model, linearize_about):
        raise ValueError(
            "the transcription was built for another config, model or linearize_about "
            f"(linearize_about = {transcription.linearize_about})"
        )
    return transcription


class TranscribedBackend(OcpBackend):
    """An :class:`~drake_arm.controllers.ocp.OcpBackend` that solves a :class:`Transcription`:
    built here from (config, model, ``linearize_about``), or given as ``transcription``
    (then the other arguments must match it) to share one NLP between backends."""

    def __init__(
        self,
        config: NmpcConfig,
        model: ArmModel | None = None,
        *,
        linearize_about=None,
        transcription: Transcription | None = None,
    ):
        transcription = transcription_for(
            config, model, linearize_about=linearize_about, transcription=transcription
        )
        super().__init__(config, transcription.model)
        self._transcription = transcription
        self._Q_N = transcription.terminal_weight
        self._ipopt = None  # _ipopt_backend's, built on first need

    def _ipopt_backend(self):
        """IPOPT (a CasadiBackend) on this backend's transcription, built once on first need:
        the fast backends' fallback and the solver of NmpcConfig.terminal_hold's samples."""
        if self._ipopt is None:
            from drake_arm.controllers.casadi_backend import CasadiBackend

            transcription = self._transcription
            self._ipopt = CasadiBackend(
                transcription.config, transcription.model, transcription=transcription
            )
        return self._ipopt

    @property
    def transcription(self) -> Transcription:
        """The NLP this backend solves (shareable with other backends)."""
        return self._transcription

    def model_step(self, x: np.ndarray, u: np.ndarray) -> np.ndarray:
        """The NLP's own model x_{k+1} = F(x_k, u_k) in floats (RK4, or its linearisation)."""
        return self._transcription.model_step(x, u)


def _end_effector_position(config: NmpcConfig, model: ArmModel):
    """q ↦ p(q), the world position of the config's end-effector point (CasADi kinematics of
    the model's parse; a model without it is a ValueError)."""
    dynamics = getattr(model, "dynamics", None)
    if not hasattr(dynamics, "frame_position"):
        raise ValueError(
            "NmpcConfig.end_effector_weight > 0 needs a model generated from a parse "
            f"(GeneratedArmModel), not {type(model).__name__}"
        )
    frame, offset = config.end_effector_frame, config.end_effector_offset
    return lambda q: dynamics.frame_position(q, frame, offset)


def _shift_rows(rows: np.ndarray) -> np.ndarray:
    """[r_1, ..., r_last, r_last]: node-wise values advanced by one node."""
    return np.vstack([rows[1:], rows[-1:]])
