"""The NMPC's prediction model: CasADi expressions generated from Drake's parse of an arm.

:class:`CasadiDynamics` reads a finalized, continuous ``MultibodyPlant`` that holds
one fixed-base, fully actuated arm (revolute and prismatic joints in a tree; welds
merged into their parents) and writes its equations of motion

    M(q) v̇ + C(q, v) − τ_g(q) = B u − d ⊙ v,      M = M_bodies + diag(J_refl)

as CasADi SX graphs: forward dynamics by the articulated-body algorithm (ABA) and
inverse dynamics by the recursive Newton-Euler algorithm (RNEA), both from
Featherstone, *Rigid Body Dynamics Algorithms* (2008), ch. 5 and 7. Everything is
read from Drake's parse, not from the model file: joint types and axes, the fixed
poses X_PF and X_BM of each joint's frames, the bodies' spatial inertias, joint
damping d (Drake applies −d·v), the actuators' reflected inertia
J_refl = rotor inertia · gear ratio² (Drake adds it to the diagonal of M), gravity
and the actuation matrix B. Effort limits are *not* modelled: Drake clips u to
them, this model is smooth in u (the NMPC bounds u itself; see ``effort_limits``).

Spatial algebra (Featherstone's, in Drake's [rotational; translational] order):

* motion vectors m = [ω; v], force vectors f = [n; f], both expressed in a body
  frame and taken about its origin; the spatial inertia about the origin is
  I = [[Ī_o, m c×], [m c×ᵀ, m 1]] (Drake's ``SpatialInertia.CopyToFullMatrix6``).
* a pose X_AB = (R_AB, p_AB) of frame B in frame A gives the motion transform
  from A to B coordinates  ᴮX_A = [[E, 0], [−E r×, E]]  with E = R_ABᵀ, r = p_AB,
  and forces go back from B to A with ᴮX_Aᵀ. Cross products: m₁ ×ₘ m₂ =
  [ω₁×ω₂; ω₁×v₂ + v₁×ω₂], m ×f f = [ω×n + v×f; ω×f].
* each moving joint i is a node of the tree whose frame is the joint's child frame
  M_i; its parent is the node λ(i) (or the world). The joint's motion subspace in
  M_i is S_i = [a; 0] (revolute about unit axis a) or [0; a] (prismatic), and
  X_{λ,i}(q) = X_{λ,F} · X_FM(q), with X_{λ,F} the welds from node λ to the
  joint's parent body composed with X_PF. Gravity enters as a fictitious base
  acceleration a₀ = [0; −g].

ABA (joint i's rate q̇_i = v_i, body i's spatial velocity V_i, X_i = ⁱX_λ(i)):
outwards V_i = X_i V_λ + S_i q̇_i, c_i = V_i ×ₘ S_i q̇_i, I_iᴬ = I_i,
p_iᴬ = V_i ×f I_i V_i; inwards U_i = I_iᴬ S_i, D_i = S_iᵀ U_i + J_refl,i,
u_i = τ_i − d_i q̇_i − S_iᵀ p_iᴬ, Iᵃ = I_iᴬ − U_i U_iᵀ/D_i, and the parent gets
I_λᴬ += X_iᵀ Iᵃ X_i, p_λᴬ += X_iᵀ (p_iᴬ + Iᵃ c_i + U_i u_i/D_i); outwards again
a'_i = X_i a_λ + c_i, q̈_i = (u_i − U_iᵀ a'_i)/D_i, a_i = a'_i + S_i q̈_i. The
reflected inertia enters D_i because it is a diagonal term of M that acts on the
joint's own acceleration only. RNEA: a_i = X_i a_λ + S_i q̈_i + V_i ×ₘ S_i q̇_i,
f_i = I_i a_i + V_i ×f I_i V_i, τ_i = S_iᵀ f_i + J_refl,i q̈_i + d_i q̇_i,
f_λ += X_iᵀ f_i; then u = B⁻¹ τ = Bᵀ τ (B is a permutation when every joint has
its own actuator).

Fixed-pose entries (rotations, axes) within 1e-9 of 0 or ±1 and translations
within 1e-9 of 0 are rounded to exact values, and rotations about ±x, ±y, ±z are
written out, so that CasADi drops the products with 0 and 1. SX nodes of the
forward dynamics ``f`` (``n_nodes()``; rounding off in brackets), as measured on
the models of ``tests/test_casadi_dynamics.py``:

====  ===========================================================  =============
DOF   model                                                        nodes
====  ===========================================================  =============
2     the paper's arm (point masses, parallel y axes)              49 (49)
3     a tree of three revolute joints                              307 (307)
3     spatial arm: skew axis, prismatic joint, general rotations   867 (880)
7     iiwa14 kinematics (all axes z, twists of ±90° and 180°)      1 776 (2 580)
7     arm with general rotations, a skew axis, a prismatic joint   2 938 (3 343)
====  ===========================================================  =============

The node count grows with how far the joint frames are from axis-aligned, not
only with the DOF. Errors against Drake's ``CalcTimeDerivatives``: ≤ 3e-15
relative on all of them.
"""

from __future__ import annotations

import dataclasses
from collections.abc import Sequence

import casadi as ca
import numpy as np
from pydrake.math import RigidTransform
from pydrake.multibody.plant import MultibodyPlant
from pydrake.multibody.tree import BodyIndex, FrameIndex, JointIndex, ModelInstanceIndex
from pydrake.systems.framework import Context

Column = ca.SX | ca.MX | ca.DM | np.ndarray | Sequence[float]
"""A column vector: symbolic (SX, MX) or numeric; the result has CasADi's matching type."""

_SNAP = 1e-9
_MOVING = ("revolute", "prismatic")
_FLOATING = ("quaternion_floating", "rpy_floating")


def _snap(values: np.ndarray, units: bool) -> np.ndarray:
    """Round entries within 1e-9 of 0 (and of ±1 if ``units``) to exact values."""
    values = np.array(values, dtype=float)
    values[np.abs(values) < _SNAP] = 0.0
    if units:
        near_unit = np.abs(np.abs(values) - 1.0) < _SNAP
        values[near_unit] = np.sign(values[near_unit])
    return values


def _skew(a) -> ca.SX | np.ndarray:
    if isinstance(a, np.ndarray):
        return np.array([[0.0, -a[2], a[1]], [a[2], 0.0, -a[0]], [-a[1], a[0], 0.0]])
    return ca.skew(a)


def _rotation(axis: np.ndarray, angle) -> ca.SX:
    """R(a, θ) = 1 + sin θ [a]× + (1 − cos θ) [a]×², written out exactly for ±x, ±y, ±z."""
    c, s = ca.cos(angle), ca.sin(angle)
    if np.count_nonzero(axis) != 1:  # a general axis: Rodrigues' formula
        K = _skew(axis)
        return ca.DM.eye(3) + s * ca.DM(K) + (1 - c) * ca.DM(K @ K)
    k = int(np.flatnonzero(axis)[0])
    s = s * axis[k]  # a rotation about −e_k by θ is one about e_k by −θ
    i, j = (k + 1) % 3, (k + 2) % 3
    R = ca.SX.eye(3)
    R[i, i], R[j, j], R[i, j], R[j, i] = c, c, -s, s
    return R


def _symmetric(M):
    """M from its upper triangle: CasADi then never builds the lower one."""
    upper = ca.triu(M)
    return upper + ca.triu(M, False).T


# --- spatial algebra on (E, r) pairs: E = R_ABᵀ (3×3), r = p_AB (3), ᴮX_A ----------


def _motion(E, r, m):
    """ᴮX_A m: a motion vector from A to B coordinates."""
    w, v = m[:3], m[3:]
    return ca.vertcat(E @ w, E @ (v - ca.cross(r, w)))


def _force_back(E, r, f):
    """ᴮX_Aᵀ f: a force vector from B back to A coordinates."""
    Et = E.T
    ft = Et @ f[3:]
    return ca.vertcat(Et @ f[:3] + ca.cross(r, ft), ft)


def _inertia_back(E, r, inertia):
    """ᴮX_Aᵀ I ᴮX_A: an (articulated) inertia from B back to A coordinates."""
    Et = E.T
    A = Et @ inertia[:3, :3] @ E
    Bm = Et @ inertia[:3, 3:] @ E
    C = Et @ inertia[3:, 3:] @ E
    rx = _skew(r)
    top_right = Bm + rx @ C
    top_left = A + rx @ Bm.T - top_right @ rx
    return _symmetric(ca.vertcat(ca.horzcat(top_left, top_right), ca.horzcat(top_right.T, C)))


def _cross_motion(v, m):
    w, vl = v[:3], v[3:]
    return ca.vertcat(ca.cross(w, m[:3]), ca.cross(w, m[3:]) + ca.cross(vl, m[:3]))


def _cross_force(v, f):
    w, vl = v[:3], v[3:]
    return ca.vertcat(ca.cross(w, f[:3]) + ca.cross(vl, f[3:]), ca.cross(w, f[3:]))


@dataclasses.dataclass
class _Node:
    """One moving joint with the (composite) body it carries, in the joint's frame M."""

    name: str
    revolute: bool
    parent: int  # index of the parent node; -1 is the world
    axis: np.ndarray  # unit axis, in F and in M
    R_parent_F: np.ndarray  # pose of the joint's frame F in the parent node's frame
    p_parent_F: np.ndarray
    inertia: np.ndarray  # 6×6 spatial inertia about M's origin, expressed in M
    damping: float
    q_index: int  # into this model's q (and v)
    velocity_start: int  # into the plant's v
    reflected_inertia: float = 0.0  # set from the joint's actuator

    def subspace(self) -> ca.DM:
        """S: the joint's motion subspace in M, [a; 0] (revolute) or [0; a] (prismatic)."""
        zero = np.zeros(3)
        return ca.DM(np.concatenate([self.axis, zero] if self.revolute else [zero, self.axis]))

    def transform(self, q) -> tuple[ca.SX, ca.SX]:
        """(E, r) of ᴹX_λ(q), the motion transform from the parent node to this one."""
        R_pF, p_pF = self.R_parent_F, self.p_parent_F
        if self.revolute:  # X_FM = (R(a, q), 0)
            return _rotation(self.axis, q).T @ ca.DM(R_pF.T), ca.SX(ca.DM(p_pF))
        # X_FM = (1, a q)
        return ca.SX(ca.DM(R_pF.T)), ca.DM(p_pF) + ca.DM(R_pF @ self.axis) * q


class CasadiDynamics:
    """The arm's equations of motion as CasADi functions, generated from a MultibodyPlant.

    x = [q; v] holds the model's positions and velocities in Drake's order (those of
    ``plant.GetPositionsAndVelocities(context[, model_instance])``) and u its actuation
    in the order of ``plant.get_actuation_input_port([model_instance])``. Numbers are
    the plant's defaults, or those of ``context`` (e.g. a payload set there with
    ``body.SetMass`` / ``SetSpatialInertiaInBodyFrame``, damping, rotor inertias)
    when one is given; they are read once, here.

    The graphs are built once, as ``ca.Function`` objects: ``forward_dynamics_function``
    (``"f"``: x, u → xdot), ``inverse_dynamics_function`` (q, v, vdot → u),
    ``gravity_function`` (q → u) and ``mass_matrix_function`` (q → M); the methods call
    them, so they take SX, MX or numbers. ``forward_dynamics_batch`` evaluates many
    nodes at once through ``f.map``.

    Raises ValueError, naming the joint or body, for a plant that is not finalized or
    discrete, has constraints (mimic/coupler, ...), a free body, a joint other than
    revolute/prismatic/weld, a joint without (or with two) actuators, or an actuator
    with PD gains.
    """

    def __init__(
        self,
        plant: MultibodyPlant,
        model_instance: ModelInstanceIndex | None = None,
        context: Context | None = None,
    ):
        if not plant.is_finalized():
            raise ValueError("the MultibodyPlant must be finalized")
        if plant.time_step() > 0:
            raise ValueError(
                f"the MultibodyPlant is discrete (time_step = {plant.time_step()}): "
                "only a continuous plant (time_step = 0) has these dynamics"
            )
        if plant.num_constraints() > 0:
            raise ValueError(
                f"the MultibodyPlant has {plant.num_constraints()} constraint(s) "
                "(mimic/coupler, ball, distance or weld): not a free tree, not supported"
            )
        if context is not None:
            plant.ValidateContext(context)
        self._plant = plant
        self._instance = model_instance
        self._nodes, self._bodies = self._parse_tree(plant, model_instance, context)
        n = len(self._nodes)
        self.num_positions: int = n
        self._B = self._actuation(plant, model_instance, context)
        self._gravity = np.asarray(plant.gravity_field().gravity_vector(), dtype=float)

        x = ca.SX.sym("x", 2 * n)
        u = ca.SX.sym("u", n)
        q, v, vdot = x[:n], x[n:], ca.SX.sym("vdot", n)
        tau = ca.DM(self._B) @ u
        self.forward_dynamics_function = ca.Function(
            "f", [x, u], [ca.vertcat(v, self._aba(q, v, tau))], ["x", "u"], ["xdot"]
        )
        u_id = ca.DM(self._B.T) @ self._rnea(q, v, vdot)  # B is a permutation: B⁻¹ = Bᵀ
        self.inverse_dynamics_function = ca.Function(
            "inverse_dynamics", [q, v, vdot], [u_id], ["q", "v", "vdot"], ["u"]
        )
        zero = ca.SX.zeros(n)
        self.gravity_function = ca.Function(
            "gravity_torque", [q], [ca.DM(self._B.T) @ self._rnea(q, zero, zero)], ["q"], ["u"]
        )
        # The RNEA is linear in v̇ at v = 0, g = 0: its Jacobian is M(q) (with J_refl).
        tau_inertial = self._rnea(q, zero, vdot, gravity=False)
        self.mass_matrix_function = ca.Function(
            "mass_matrix", [q], [ca.jacobian(tau_inertial, vdot)], ["q"], ["M"]
        )
        self._maps: dict[int, ca.Function] = {}
        self._frame_functions: dict[tuple, ca.Function] = {}

    # --- reading the plant ------------------------------------------------------------

    @staticmethod
    def _parse_tree(plant, instance, context):
        """Walk the joints out from the world; merge welded bodies into their parent node."""
        if instance is None:
            positions = np.arange(plant.num_positions())
        else:
            positions = plant.GetPositionsFromArray(instance, np.arange(plant.num_positions()))
        local_q = {int(round(k)): i for i, k in enumerate(positions)}
        children: dict[int, list] = {}
        for j in range(plant.num_joints()):
            joint = plant.get_joint(JointIndex(j))
            children.setdefault(int(joint.parent_body().index()), []).append(joint)

        def inertia_of(body):
            if context is None:
                return body.default_spatial_inertia()
            return body.CalcSpatialInertiaInBodyFrame(context)

        nodes: list[_Node] = []
        # Drake body index -> (node or -1 for the world or None for another model, X_NB).
        bodies: dict[int, tuple[int | None, RigidTransform | None]] = {0: (-1, RigidTransform())}
        stack = [int(plant.world_body().index())]
        while stack:
            parent_index = stack.pop()
            node, X_NP = bodies[parent_index]
            for joint in children.get(parent_index, []):
                child = joint.child_body()
                ours = instance is None or child.model_instance() == instance
                kind = joint.type_name()
                X_PF = joint.frame_on_parent().GetFixedPoseInBodyFrame()
                X_BM = joint.frame_on_child().GetFixedPoseInBodyFrame()
                if kind == "weld":  # rigidly part of the parent node, whichever model it is in
                    X_NC = None if node is None else X_NP @ X_PF @ joint.X_FM() @ X_BM.inverse()
                    bodies[int(child.index())] = (node, X_NC)
                elif not ours:  # another model's joint: fine unless it rides on this arm
                    if node is not None and node >= 0:
                        raise ValueError(
                            f"joint '{joint.name()}' of another model instance moves on this "
                            f"arm's body '{joint.parent_body().name()}': not supported"
                        )
                    bodies[int(child.index())] = (None, None)
                elif kind in _FLOATING:
                    raise ValueError(
                        f"body '{child.name()}' is free (floating joint '{joint.name()}'): "
                        "only a fixed-base arm is supported; weld its base to the world"
                    )
                elif kind not in _MOVING:
                    raise ValueError(
                        f"joint '{joint.name()}' has type '{kind}': only revolute, prismatic "
                        "and weld joints are supported"
                    )
                elif node is None:
                    raise ValueError(
                        f"joint '{joint.name()}' hangs from body '{joint.parent_body().name()}' "
                        "of another model instance that moves: not a fixed-base arm"
                    )
                else:
                    axis = joint.revolute_axis() if kind == "revolute" else joint.translation_axis()
                    X_nF = X_NP @ X_PF
                    damping = (
                        joint.default_damping()
                        if context is None
                        else joint.GetDampingVector(context)[0]
                    )
                    nodes.append(
                        _Node(
                            name=joint.name(),
                            revolute=kind == "revolute",
                            parent=node,
                            axis=_snap(np.asarray(axis) / np.linalg.norm(axis), units=True),
                            R_parent_F=_snap(X_nF.rotation().matrix(), units=True),
                            p_parent_F=_snap(X_nF.translation(), units=False),
                            damping=float(damping),
                            q_index=local_q[joint.position_start()],
                            velocity_start=joint.velocity_start(),
                            inertia=np.zeros((6, 6)),  # summed below
                        )
                    )
                    bodies[int(child.index())] = (len(nodes) - 1, X_BM.inverse())
                stack.append(int(child.index()))

        # Composite spatial inertias: each body's, shifted to its node's frame M.
        for body_index, (node, X_NB) in bodies.items():
            if node is None or node < 0:
                continue  # the world, welds to it, and other models carry nothing here
            body = plant.get_body(BodyIndex(body_index))
            M_B = inertia_of(body).ReExpress(X_NB.rotation()).Shift(-X_NB.translation())
            nodes[node].inertia += M_B.CopyToFullMatrix6()  # about the same point: they add
        return nodes, bodies

    def _actuation(self, plant, instance, context) -> np.ndarray:
        """B (n × n) with τ = B u in this model's velocity and actuation orders.

        Also reads each actuator's reflected inertia into its joint's node."""
        by_velocity = {node.velocity_start: node for node in self._nodes}
        indices = plant.GetJointActuatorIndices(*([] if instance is None else [instance]))
        actuators = [plant.get_joint_actuator(i) for i in indices]
        B = np.zeros((self.num_positions, len(actuators)))
        full = plant.MakeActuationMatrix()
        for k, actuator in enumerate(actuators):
            joint = actuator.joint()
            if actuator.has_controller():
                raise ValueError(
                    f"actuator '{actuator.name()}' of joint '{joint.name()}' has PD "
                    "controller gains: its input is not a torque, not supported"
                )
            node = by_velocity.get(joint.velocity_start())
            if node is None:
                raise ValueError(f"actuator '{actuator.name()}' drives no joint of this model")
            if np.any(B[node.q_index]):
                raise ValueError(f"joint '{joint.name()}' has more than one actuator")
            node.reflected_inertia = float(
                actuator.default_reflected_inertia()
                if context is None
                else actuator.calc_reflected_inertia(context)
            )
            B[node.q_index, k] = full[node.velocity_start, actuator.input_start()]
        for node in self._nodes:
            if not np.any(B[node.q_index]):
                raise ValueError(
                    f"joint '{node.name}' has no actuator: only fully actuated arms are supported"
                )
        # Drake clips u to these; the generated model does not (it stays smooth in u).
        self.effort_limits: np.ndarray = np.array([a.effort_limit() for a in actuators])
        return B

    # --- the algorithms ---------------------------------------------------------------

    def _aba(self, q, v, tau):
        nodes = self._nodes
        n = len(nodes)
        X, S, vel, c, IA, pA = (
            [None] * n,
            [None] * n,
            [None] * n,
            [None] * n,
            [None] * n,
            [None] * n,
        )
        for i, node in enumerate(nodes):  # parents come before children
            k = node.q_index
            X[i] = node.transform(q[k])
            S[i] = node.subspace()
            vJ = S[i] * v[k]
            inertia = ca.DM(node.inertia)
            vel[i] = vJ if node.parent < 0 else _motion(*X[i], vel[node.parent]) + vJ
            c[i] = _cross_motion(vel[i], vJ) if node.parent >= 0 else ca.SX.zeros(6)
            IA[i] = ca.SX(inertia)
            pA[i] = _cross_force(vel[i], inertia @ vel[i])
        U, D, uu = [None] * n, [None] * n, [None] * n
        for i in reversed(range(n)):
            node, k = nodes[i], nodes[i].q_index
            U[i] = IA[i] @ S[i]
            D[i] = S[i].T @ U[i] + node.reflected_inertia
            uu[i] = tau[k] - node.damping * v[k] - S[i].T @ pA[i]
            if node.parent >= 0:
                Ia = _symmetric(IA[i] - (U[i] / D[i]) @ U[i].T)
                pa = pA[i] + Ia @ c[i] + U[i] * (uu[i] / D[i])
                IA[node.parent] = IA[node.parent] + _inertia_back(*X[i], Ia)
                pA[node.parent] = pA[node.parent] + _force_back(*X[i], pa)
        a0 = ca.DM(np.concatenate([np.zeros(3), -self._gravity]))
        acc, vdot = [None] * n, [None] * n
        for i, node in enumerate(nodes):
            parent_acc = a0 if node.parent < 0 else acc[node.parent]
            a_prime = _motion(*X[i], parent_acc) + c[i]
            vdot[node.q_index] = (uu[i] - U[i].T @ a_prime) / D[i]
            acc[i] = a_prime + S[i] * vdot[node.q_index]
        return ca.vertcat(*vdot)

    def _rnea(self, q, v, vdot, gravity: bool = True):
        nodes = self._nodes
        n = len(nodes)
        X, S, force = [None] * n, [None] * n, [None] * n
        vel, acc = [None] * n, [None] * n
        a0 = ca.DM(np.concatenate([np.zeros(3), -self._gravity if gravity else np.zeros(3)]))
        for i, node in enumerate(nodes):
            k = node.q_index
            X[i] = node.transform(q[k])
            S[i] = node.subspace()
            vJ = S[i] * v[k]
            if node.parent < 0:
                vel[i] = vJ
                acc[i] = _motion(*X[i], a0) + S[i] * vdot[k]
            else:
                vel[i] = _motion(*X[i], vel[node.parent]) + vJ
                acc[i] = (
                    _motion(*X[i], acc[node.parent]) + S[i] * vdot[k] + _cross_motion(vel[i], vJ)
                )
            inertia = ca.DM(node.inertia)
            force[i] = inertia @ acc[i] + _cross_force(vel[i], inertia @ vel[i])
        tau = [None] * n
        for i in reversed(range(n)):
            node, k = nodes[i], nodes[i].q_index
            tau[k] = S[i].T @ force[i] + node.reflected_inertia * vdot[k] + node.damping * v[k]
            if node.parent >= 0:
                force[node.parent] = force[node.parent] + _force_back(*X[i], force[i])
        return ca.vertcat(*tau)

    # --- the public maths -------------------------------------------------------------

    def forward_dynamics(self, x: Column, u: Column) -> ca.SX | ca.MX | ca.DM:
        """ẋ = [v; v̇] for x = [q; v] (2n) and u (n, actuation order); SX, MX or numbers."""
        return self.forward_dynamics_function(x, u)

    def inverse_dynamics(self, q: Column, v: Column, vdot: Column) -> ca.SX | ca.MX | ca.DM:
        """The u (n, actuation order) for which ``forward_dynamics([q; v], u) = [v; vdot]``."""
        return self.inverse_dynamics_function(q, v, vdot)

    def gravity_torque(self, q: Column) -> ca.SX | ca.MX | ca.DM:
        """The u that holds the arm still at q: ``inverse_dynamics(q, 0, 0)``."""
        return self.gravity_function(q)

    def mass_matrix(self, q: Column) -> ca.SX | ca.MX | ca.DM:
        """M(q) (n × n, velocity order), with the actuators' reflected inertia on its diagonal."""
        return self.mass_matrix_function(q)

    def frame_position(
        self, q: Column, body_name: str, offset: Sequence[float] = (0.0, 0.0, 0.0)
    ) -> ca.SX | ca.MX | ca.DM:
        """World position (3) of the point at ``offset`` (m, in that frame) of a body, or of a
        frame fixed to one (e.g. a URDF ``<frame>``) when no body has the name."""
        key = (body_name, tuple(float(a) for a in offset))
        if key not in self._frame_functions:
            self._frame_functions[key] = self._frame_function(body_name, np.array(key[1]))
        return self._frame_functions[key](q)

    def _frame_function(self, body_name: str, offset: np.ndarray) -> ca.Function:
        plant = self._plant
        if self._instance is None:
            found = [
                plant.get_body(BodyIndex(i))
                for i in range(plant.num_bodies())
                if plant.get_body(BodyIndex(i)).name() == body_name
            ]
        else:
            found = (
                [plant.GetBodyByName(body_name, self._instance)]
                if plant.HasBodyNamed(body_name, self._instance)
                else []
            )
        X_BF = RigidTransform()
        if not found:  # a frame fixed to a body: the point is offset in that frame
            frames = [
                plant.get_frame(FrameIndex(i))
                for i in range(plant.num_frames())
                if plant.get_frame(FrameIndex(i)).name() == body_name
                and (self._instance is None or plant.get_frame(FrameIndex(i)).model_instance()
                     == self._instance)
            ]  # fmt: skip
            if len(frames) == 1:
                found, X_BF = [frames[0].body()], frames[0].GetFixedPoseInBodyFrame()
        if len(found) != 1:
            raise ValueError(
                f"body '{body_name}': {'no' if not found else 'more than one'} body of that name"
            )
        node_index, X_NB = self._bodies[int(found[0].index())]
        if node_index is None:
            raise ValueError(f"body '{body_name}' is not part of this model")
        X_NB = X_NB @ X_BF
        q = ca.SX.sym("q", self.num_positions)
        point = X_NB.translation() + X_NB.rotation().matrix() @ offset  # in the node's frame
        position = ca.DM(point)
        while node_index >= 0:  # up to the world: p_λ = p_λ,i + R_λ,i p_i
            node = self._nodes[node_index]
            E, r = node.transform(q[node.q_index])
            position = r + E.T @ position
            node_index = node.parent
        return ca.Function("frame_position", [q], [position], ["q"], ["p_W"])

    def forward_dynamics_batch(self, x: np.ndarray, u: np.ndarray) -> np.ndarray:
        """ẋ for many nodes at once: x (2n, N) and u (n, N) as numpy, one ``f.map(N)`` call."""
        x = np.asarray(x, dtype=float)
        u = np.asarray(u, dtype=float)
        if x.ndim == 1:
            return np.asarray(self.forward_dynamics_function(x, u)).ravel()
        count = x.shape[1]
        if count not in self._maps:
            self._maps[count] = self.forward_dynamics_function.map(count)
        return np.asarray(self._maps[count](x, u))
