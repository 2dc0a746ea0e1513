"""Joint-space references and the Drake system that publishes them.

A reference gives, at any time t, the desired joint angles q_ref(t) (rad),
velocities v_ref(t) (rad/s) and accelerations v̇_ref(t) (rad/s²); the
accelerations feed the NMPC's inverse-dynamics torque reference.
:class:`ReferenceSource` publishes ``desired_state`` = [q_ref; v_ref] for
controllers such as the PID, and a ``preview`` of the reference at the N + 1
prediction nodes t + k·h for the NMPC.
"""

from __future__ import annotations

import dataclasses
import math
import numbers
from collections.abc import Sequence
from pathlib import Path

import numpy as np
from pydrake.systems.framework import BasicVector, LeafSystem
from pydrake.trajectories import PiecewisePolynomial, Trajectory


def preview_width(num_joints: int) -> int:
    """Entries per preview node for ``num_joints`` joints: q_ref, v_ref, v̇_ref (n each)."""
    if isinstance(num_joints, bool) or not isinstance(num_joints, (int, np.integer)):
        raise ValueError(f"num_joints = {num_joints!r} is not allowed: it must be an integer >= 1")
    if num_joints < 1:
        raise ValueError(f"num_joints = {num_joints!r} is not allowed: it must be an integer >= 1")
    return 3 * int(num_joints)


def _bounds(num_joints: int, limit, lower, upper) -> tuple[np.ndarray, np.ndarray, bool]:
    """(lower, upper, symmetric) per joint from ``limit`` (|q| <= limit) or ``lower``/``upper``."""
    if limit is not None:
        if lower is not None or upper is not None:
            raise ValueError("check_within: give either limit or lower and upper, not both")
        if isinstance(limit, bool) or not isinstance(limit, numbers.Real) or not limit > 0:
            raise ValueError(
                f"check_within: limit = {limit!r} is not allowed: it must be a number > 0 (rad)"
            )
        bound = np.full(num_joints, float(limit))
        return -bound, bound, True
    if lower is None or upper is None:
        raise ValueError("check_within: give limit, or both lower and upper (rad, one per joint)")
    arrays = []
    for name, value in (("lower", lower), ("upper", upper)):
        try:
            array = np.asarray(value, dtype=float)
        except (TypeError, ValueError):
            array = None
        if array is not None and array.ndim == 0:
            array = np.full(num_joints, float(array))
        if array is None or array.shape != (num_joints,) or np.any(np.isnan(array)):
            raise ValueError(
                f"check_within: {name} = {value!r} is not allowed: give one number or one per "
                f"joint ({num_joints}), none NaN (rad)"
            )
        arrays.append(array)
    lo, hi = arrays
    for joint in range(num_joints):
        if not lo[joint] < hi[joint]:
            raise ValueError(
                f"check_within: joint {joint + 1} has lower = {float(lo[joint])!r} >= "
                f"upper = {float(hi[joint])!r}: each lower bound must be below its upper bound"
            )
    return lo, hi, False


def _allowed(lower: float, upper: float, symmetric: bool) -> str:
    if symmetric:
        return f"allowed |q_ref| <= {upper:.4g} rad"
    return f"allowed [{lower:.4g}, {upper:.4g}] rad"


class JointReference:
    """Base class: a joint-space reference for ``num_joints`` joints, evaluated at a time t (s)."""

    @property
    def num_joints(self) -> int:
        """n, the number of joints (entries of q_ref, v_ref and v̇_ref)."""
        raise NotImplementedError

    def evaluate(self, t: float) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """Return (q_ref, v_ref, v̇_ref) at time t, each of size n."""
        raise NotImplementedError

    def evaluate_many(self, times: np.ndarray) -> np.ndarray:
        """Rows [q_ref, v_ref, v̇_ref] (3n) at each of ``times``: shape (len(times), 3n)."""
        rows = [np.concatenate(self.evaluate(float(t))) for t in times]
        return np.array(rows).reshape(len(rows), preview_width(self.num_joints))

    def evaluate_into(self, times: np.ndarray, out: np.ndarray) -> None:
        """``evaluate_many(times)`` written into ``out``, a (len(times), 3n) array (or a
        view of one): what :class:`ReferenceSource` calls for its preview every sample."""
        out[...] = self.evaluate_many(times)

    def preview_evaluator(self, offsets: np.ndarray):
        """A callable (t, output) that writes ``evaluate_many(t + offsets)`` into ``output``,
        the flat (len(offsets)·3n) preview: a BasicVector (what :class:`ReferenceSource`
        gives every sample) or an array. This one calls ``evaluate_into``; a subclass may
        make it faster."""
        offsets = np.array(offsets, dtype=float)
        shape = (offsets.size, preview_width(self.num_joints))

        def evaluate(t: float, output) -> None:
            out = output if isinstance(output, np.ndarray) else output.get_mutable_value()
            self.evaluate_into(t + offsets, out.reshape(shape))

        return evaluate

    def desired_state_into(self, t: float, out: np.ndarray) -> None:
        """[q_ref(t); v_ref(t)] (2n) written into ``out``."""
        q, v, _ = self.evaluate(t)
        n = self.num_joints
        out[:n] = q
        out[n:] = v

    def check_within(
        self, limit=None, t_end=None, samples: int = 2001, *, lower=None, upper=None
    ) -> None:
        """Raise ValueError if q_ref(t) leaves the position bounds for t in [0, t_end].

        Either ``lower`` and ``upper`` (rad, one number or one per joint:
        lower_i <= q_ref,i(t) <= upper_i), or ``limit`` (rad, the symmetric
        |q_ref,i(t)| <= limit of every joint). The error names the joint
        (0-based), the value, the time and the allowed range. This sampled check
        looks at ``samples`` times evenly spread over [0, t_end].
        """
        lo, hi, symmetric = _bounds(self.num_joints, limit, lower, upper)
        if t_end is None:
            raise ValueError("check_within: give t_end (s), the end of the checked interval")
        for t in np.linspace(0.0, t_end, samples):
            q, _, _ = self.evaluate(float(t))
            outside = np.flatnonzero((q < lo) | (q > hi))
            if outside.size:
                joint = int(outside[0])
                value = abs(q[joint]) if symmetric else q[joint]
                name = "|q_ref|" if symmetric else "q_ref"
                allowed = _allowed(lo[joint], hi[joint], symmetric)
                raise ValueError(
                    f"reference leaves the angle bounds: {name} = {value:.4g} rad at "
                    f"t = {t:.4g} s on joint {joint + 1}; {allowed}"
                )


def _per_joint_fields(owner: str, values: dict) -> dict[str, tuple[float, ...]]:
    """Per-joint tuples of one common length n from scalars and sequences.

    The sequences fix n (they must agree); a scalar broadcasts to it.
    """
    arrays, lengths = {}, {}
    for name, value in values.items():
        try:
            array = np.asarray(value, dtype=float)
        except (TypeError, ValueError):
            raise ValueError(
                f"{owner}.{name} = {value!r}: give one number or one per joint"
            ) from None
        if array.ndim > 1 or (array.ndim == 1 and array.size == 0):
            raise ValueError(
                f"{owner}.{name} = {value!r}: give one number or one per joint (a flat sequence"
                " of at least 1 number)"
            )
        if not np.all(np.isfinite(array)):
            raise ValueError(f"{owner}.{name} = {value!r}: every entry must be finite")
        arrays[name] = array
        if array.ndim == 1:
            lengths[name] = array.size
    if not lengths:
        raise ValueError(
            f"{owner}: every field is one number, so the number of joints is not fixed; give "
            f"at least one of {', '.join(values)} as one number per joint"
        )
    first, n = next(iter(lengths.items()))
    for name, length in lengths.items():
        if length != n:
            given = ", ".join(f"{key} {size}" for key, size in lengths.items())
            raise ValueError(
                f"{owner}.{name} = {values[name]!r}: give one number or one per joint ({n}, as "
                f"{first} has); the sequences have lengths {given} (the defaults are the "
                "2-joint reference: for another n give every field, or a scalar)"
            )
    return {name: tuple(float(v) for v in np.broadcast_to(a, (n,))) for name, a in arrays.items()}


@dataclasses.dataclass(frozen=True)
class Sinusoid(JointReference):
    """Per-joint sinusoids q_ref,i(t) = a_i + A_i·sin(ω_i·t + φ_i), exact derivatives.

    Each field is one number per joint (any common length n) or one number
    broadcast to the n the other fields fix. The default is the project's
    default reference: two sinusoids of different frequencies around the
    upright pose that the 20 N·m limit can hold (n = 2); for another n give
    every field (or a scalar).
    """

    offset: float | tuple[float, ...] = (0.0, 0.0)  # a_i, rad
    amplitude: float | tuple[float, ...] = (0.4, 0.3)  # A_i, rad
    frequency: float | tuple[float, ...] = (0.8, 1.3)  # ω_i, rad/s
    phase: float | tuple[float, ...] = (0.0, 0.0)  # φ_i, rad

    def __post_init__(self):
        names = [field.name for field in dataclasses.fields(self)]
        checked = _per_joint_fields("Sinusoid", {name: getattr(self, name) for name in names})
        for name, value in checked.items():
            object.__setattr__(self, name, value)
        # The fields as arrays, and the derivatives' factors A·ω and −A·ω², made once: the
        # same numbers (and products in the same order) as evaluate made per call.
        a, A = np.array(self.offset), np.array(self.amplitude)
        w, phi = np.array(self.frequency), np.array(self.phase)
        object.__setattr__(self, "_arrays", (a, A, w, phi, A * w, -A * w**2))

    @property
    def num_joints(self) -> int:
        return len(self.offset)

    def evaluate(self, t: float):
        a, A, w, phi, Aw, mAw2 = self._arrays
        s, c = np.sin(w * t + phi), np.cos(w * t + phi)
        return a + A * s, Aw * c, mAw2 * s

    def evaluate_many(self, times: np.ndarray) -> np.ndarray:
        # Vectorised over the times: the NMPC's preview asks for N + 1 of them per sample.
        q, v, vdot = self.evaluate(np.asarray(times, dtype=float)[:, np.newaxis])
        return np.hstack([q, v, vdot])

    def evaluate_into(self, times: np.ndarray, out: np.ndarray) -> None:
        # evaluate's arithmetic, written into out's column blocks (no temporaries stacked).
        a, A, w, phi, Aw, mAw2 = self._arrays
        n = a.size
        angle = w * times[:, np.newaxis]
        angle += phi
        s = np.sin(angle)
        q = out[:, :n]
        np.multiply(A, s, out=q)
        np.add(a, q, out=q)
        np.multiply(Aw, np.cos(angle, out=angle), out=out[:, n : 2 * n])
        np.multiply(mAw2, s, out=out[:, 2 * n :])

    def preview_evaluator(self, offsets: np.ndarray):
        """``evaluate_into`` at the times t + offsets as one buffered CasADi call: the
        same operations on the same numbers (w·t_k + φ, sin and cos, A·s + a, Aω·cos and
        −Aω²·s, the fields as the Function's inputs so that nothing is folded), so the
        same preview bit for bit where CasADi's sin and cos are numpy's (the C library's;
        tests/test_control_step.py checks it)."""
        return _SinusoidPreview(self._arrays, offsets)

    def desired_state_into(self, t: float, out: np.ndarray) -> None:
        a, A, w, phi, Aw, _ = self._arrays
        n = a.size
        angle = w * t + phi
        q = out[:n]
        np.multiply(A, np.sin(angle), out=q)
        np.add(a, q, out=q)
        np.multiply(Aw, np.cos(angle, out=angle), out=out[n:])

    def max_angle(self) -> float:
        """max_i (|a_i| + |A_i|) over the joints, rad: a bound on |q_ref,i(t)|."""
        return max(abs(a) + abs(A) for a, A in zip(self.offset, self.amplitude, strict=True))

    def _extreme(self, joint: int, sign: float) -> tuple[float, float]:
        """(value, first time t >= 0) of the max (sign = 1) or min (sign = -1) of q_ref,joint."""
        a, A = self.offset[joint], self.amplitude[joint]
        w, phi = self.frequency[joint], self.phase[joint]
        if w == 0.0 or A == 0.0:  # constant
            return a + A * math.sin(phi), 0.0
        target = math.copysign(math.pi / 2, sign * A)  # sin(target) = sign·sign(A)
        period = 2 * math.pi / abs(w)
        return a + sign * abs(A), ((target - phi) / w) % period

    def check_within(
        self, limit=None, t_end=None, samples: int = 0, *, lower=None, upper=None
    ) -> None:
        """Exact over all t >= 0 (``t_end`` and ``samples`` are not needed): see the base class."""
        lo, hi, symmetric = _bounds(self.num_joints, limit, lower, upper)
        for joint in range(self.num_joints):
            for sign, bound in ((1.0, hi[joint]), (-1.0, lo[joint])):
                value, t = self._extreme(joint, sign)
                if sign * value <= sign * bound:
                    continue
                swept = self.frequency[joint] != 0.0 and self.amplitude[joint] != 0.0
                if symmetric and swept:
                    what = (
                        f"|offset| + |amplitude| = {abs(value):.4g} rad; allowed <= "
                        f"{hi[joint]:.4g} rad (q_ref = {value:.4g} rad first at t = {t:.4g} s)"
                    )
                else:
                    name, shown = ("|q_ref|", abs(value)) if symmetric else ("q_ref", value)
                    what = (
                        f"{name} = {shown:.4g} rad at t = {t:.4g} s; "
                        f"{_allowed(lo[joint], hi[joint], symmetric)}"
                    )
                raise ValueError(f"reference leaves the angle bounds on joint {joint + 1}: {what}")


class TrajectoryReference(JointReference):
    """Any Drake ``Trajectory`` with n rows and 1 column (e.g. a ``PiecewisePolynomial``), rad.

    Velocities and accelerations are the trajectory's own derivatives; before
    its start and after its end the trajectory is held (zero velocity). With a
    ``period`` (s) it repeats instead: q_ref(t) = q(start + (t − start) mod period),
    for a trajectory whose end joins its start smoothly (a periodic spline).
    """

    def __init__(self, trajectory: Trajectory, *, period: float | None = None):
        if trajectory.rows() < 1 or trajectory.cols() != 1:
            raise ValueError(
                f"trajectory has shape ({trajectory.rows()}, {trajectory.cols()}); expected "
                "(n, 1) with n >= 1 joints"
            )
        if period is not None and not (
            isinstance(period, int | float) and math.isfinite(period) and period > 0
        ):
            raise ValueError(f"period = {period!r} is not allowed: a finite number > 0 (s)")
        self._trajectory = trajectory
        self._velocity = trajectory.MakeDerivative(1)
        self._acceleration = trajectory.MakeDerivative(2)
        self._period = None if period is None else float(period)

    @property
    def num_joints(self) -> int:
        return self._trajectory.rows()

    @property
    def trajectory(self) -> Trajectory:
        return self._trajectory

    @property
    def period(self) -> float | None:
        """s, or None for a trajectory held after its end."""
        return self._period

    def _times(self, times: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """(the times mapped into the trajectory's span, held: True where outside it)."""
        start, end = self._trajectory.start_time(), self._trajectory.end_time()
        times = np.asarray(times, dtype=float)
        if self._period is not None:
            return start + np.mod(times - start, self._period), np.zeros(times.shape, bool)
        return np.clip(times, start, end), (times < start) | (times > end)

    def evaluate(self, t: float):
        rows = self.evaluate_many(np.array([float(t)]))[0]
        n = self.num_joints
        return rows[:n], rows[n : 2 * n], rows[2 * n :]

    def evaluate_many(self, times: np.ndarray) -> np.ndarray:
        mapped, held = self._times(np.atleast_1d(times))
        points = list(mapped)
        q = np.asarray(self._trajectory.vector_values(points)).T
        v = np.asarray(self._velocity.vector_values(points)).T
        vdot = np.asarray(self._acceleration.vector_values(points)).T
        v[held] = 0.0
        vdot[held] = 0.0
        return np.hstack([q, v, vdot]).reshape(len(points), preview_width(self.num_joints))

    def check_within(
        self, limit=None, t_end=None, samples: int = 2001, *, lower=None, upper=None
    ) -> None:
        """The base class's sampled check; ``t_end`` defaults to the trajectory's end."""
        end = self._trajectory.end_time() if t_end is None else t_end
        super().check_within(limit, end, samples, lower=lower, upper=upper)


class _SinusoidPreview:
    """:meth:`Sinusoid.preview_evaluator`: the preview rows [q, v, v̇] at t + o_k written by
    one buffered CasADi SX Function of (t, o, a, A, ω, φ, Aω, −Aω²), the operations of
    ``Sinusoid.evaluate_into`` in its order."""

    def __init__(self, arrays, offsets):
        import casadi as ca

        a, A, w, phi, Aw, mAw2 = arrays
        n, count = a.size, len(offsets)
        t, o = ca.SX.sym("t"), ca.SX.sym("o", count)
        fields = [ca.SX.sym(name, n) for name in ("a", "A", "w", "phi", "Aw", "mAw2")]
        sa, sA, sw, sphi, sAw, smAw2 = fields
        rows = []
        for k in range(count):
            time_k = t + o[k]  # numpy: t + offsets
            angle = [sw[i] * time_k + sphi[i] for i in range(n)]  # w·t, then += φ
            s = [ca.sin(x) for x in angle]
            q = [sa[i] + sA[i] * s[i] for i in range(n)]  # A·s, then a + (A·s)
            v = [sAw[i] * ca.cos(angle[i]) for i in range(n)]
            vdot = [smAw2[i] * s[i] for i in range(n)]
            rows += q + v + vdot
        self._function = ca.Function("sinusoid_preview", [t, o, *fields], [ca.vertcat(*rows)])
        self._time = np.zeros(1)
        self._inputs = [self._time, np.array(offsets, dtype=float)]
        self._inputs += [np.array(x, dtype=float) for x in arrays]
        self._output = np.zeros(count * 3 * n)
        self._buffer, self._evaluate = self._function.buffer()
        for i, array in enumerate(self._inputs):
            self._buffer.set_arg(i, memoryview(array))
        self._buffer.set_res(0, memoryview(self._output))

    def __call__(self, t: float, output) -> None:
        """Write the preview at t into ``output``, a BasicVector (its set_value) or an
        array."""
        self._time[0] = t
        self._evaluate()
        if isinstance(output, np.ndarray):
            output[:] = self._output
        else:
            output.set_value(self._output)


class ReferenceSource(LeafSystem):
    """Publishes a :class:`JointReference` of n joints to controllers.

    .. pydrake_system::

        name: ReferenceSource
        output_ports:
        - desired_state
        - preview

    ``desired_state`` (2n) is [q_ref(t); v_ref(t)] in rad and rad/s.
    ``preview`` (3n·(N + 1), see :func:`preview_width`) stacks, for k = 0..N,
    [q_ref; v_ref; v̇_ref] at t + k·h: what an NMPC with horizon N and
    prediction step h needs. With ``horizon_steps = 0`` the preview is the
    current sample only. n is ``reference.num_joints``.
    """

    def __init__(self, reference: JointReference, *, horizon_steps: int = 0, step: float = 0.1):
        super().__init__()
        if not isinstance(reference, JointReference):
            raise TypeError(f"reference must be a JointReference, got {type(reference).__name__}")
        if not isinstance(horizon_steps, int) or horizon_steps < 0:
            raise ValueError(f"horizon_steps = {horizon_steps!r}: must be an integer >= 0")
        if not (math.isfinite(step) and step > 0):
            raise ValueError(f"step = {step!r}: must be a finite number > 0 (s)")
        self._reference = reference
        self._horizon_steps = horizon_steps
        self._step = step
        n = reference.num_joints
        self._offsets = step * np.arange(horizon_steps + 1)
        self._shape = (horizon_steps + 1, preview_width(n))
        # The preview at t + offsets, written in place (a Sinusoid's: one CasADi call).
        self._preview_into = reference.preview_evaluator(self._offsets)
        self._desired_state = self.DeclareVectorOutputPort(
            "desired_state", 2 * n, self._calc_desired_state, {self.time_ticket()}
        )
        self._preview = self.DeclareVectorOutputPort(
            "preview",
            BasicVector(preview_width(n) * (horizon_steps + 1)),
            self._calc_preview,
            {self.time_ticket()},
        )

    @property
    def reference(self) -> JointReference:
        return self._reference

    @property
    def num_joints(self) -> int:
        """n, the reference's number of joints."""
        return self._reference.num_joints

    def get_output_port_desired_state(self):
        return self._desired_state

    def get_output_port_preview(self):
        return self._preview

    def _calc_desired_state(self, context, output):
        self._reference.desired_state_into(context.get_time(), output.get_mutable_value())

    def _calc_preview(self, context, output):
        # The node times t + k·h as before (the offsets k·h made once, the same numbers),
        # evaluated into the output vector in place.
        self._preview_into(context.get_time(), output)


def unpack_preview(
    preview: np.ndarray, num_joints: int
) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Split a ``preview`` of ``num_joints`` joints into q_ref, v_ref, v̇_ref, each (N + 1, n)."""
    n = num_joints
    width = preview_width(n)
    preview = np.asarray(preview, dtype=float)
    if preview.size == 0 or preview.size % width:
        raise ValueError(
            f"preview has {preview.size} entries: for num_joints = {n} it must be a positive "
            f"multiple of 3·n = {width} (one [q_ref; v_ref; v̇_ref] per node)"
        )
    nodes = preview.reshape(-1, width)
    return nodes[:, 0:n], nodes[:, n : 2 * n], nodes[:, 2 * n : 3 * n]


# --- recorded trajectories: CSV files -------------------------------------------------


def read_csv_table(path, widths: Sequence[int], names: Sequence[str]) -> tuple[np.ndarray, list]:
    """The numbers of a CSV file (rows, one of ``widths`` columns) and each row's line number.

    Lines that are empty or start with ``#`` are skipped, and so is a first line
    whose first cell is not a number (a header). Every row must have the same
    count of columns, one of ``widths``; ``names`` names the columns in messages
    (the widest layout's). A cell that is not a finite number, a wrong count of
    columns and times (column 1) that do not increase strictly are each a
    ValueError naming the file, the row (line) and the column.
    """
    path = Path(path)
    try:
        lines = path.read_text().splitlines()
    except OSError as error:
        raise ValueError(f"{path}: cannot be read ({error.strerror or error})") from None
    except UnicodeDecodeError:
        raise ValueError(f"{path}: not a text (CSV) file") from None
    rows, line_numbers, width = [], [], None
    for number, line in enumerate(lines, start=1):
        text = line.strip()
        if not text or text.startswith("#"):
            continue
        cells = [cell.strip() for cell in text.split(",")]
        if not rows and width is None and not _is_number_text(cells[0]):
            width = -1  # the header: skipped, but the column count comes from the data
            continue
        if len(cells) not in widths:
            allowed = " or ".join(str(w) for w in widths)
            raise ValueError(
                f"{path}: row {number} has {len(cells)} columns; expected {allowed} "
                f"({', '.join(names)})"
            )
        if rows and len(cells) != len(rows[0]):
            raise ValueError(
                f"{path}: row {number} has {len(cells)} columns; the rows before have "
                f"{len(rows[0])}"
            )
        values = []
        for column, cell in enumerate(cells):
            try:
                value = float(cell)
            except ValueError:
                value = math.nan
            if not math.isfinite(value):
                raise ValueError(
                    f"{path}: row {number}, column {column + 1} ({names[column]}) = {cell!r} is "
                    "not allowed: a finite number"
                )
            values.append(value)
        if rows and not values[0] > rows[-1][0]:
            kind = "repeats" if values[0] == rows[-1][0] else "goes back from"
            raise ValueError(
                f"{path}: row {number}, column 1 ({names[0]}) = {cells[0]} {kind} the time "
                f"before ({rows[-1][0]:g} s, row {line_numbers[-1]}): times must increase "
                "strictly"
            )
        rows.append(values)
        line_numbers.append(number)
    if len(rows) < 2:
        raise ValueError(f"{path}: it has {len(rows)} data rows; give at least 2")
    return np.array(rows), line_numbers


def _is_number_text(text: str) -> bool:
    try:
        float(text)
    except ValueError:
        return False
    return True


def joint_trajectory_columns(num_joints: int) -> tuple[str, ...]:
    """The columns of a joint-trajectory CSV: t, q1..qn, then (optional) v1..vn."""
    joints = range(1, num_joints + 1)
    return ("t", *(f"q{i}" for i in joints), *(f"v{i}" for i in joints))


def LoadJointTrajectoryCsv(
    path, num_joints: int, *, lower=None, upper=None, velocity_limit=None
) -> TrajectoryReference:
    """A recorded joint trajectory: CSV rows t (s), q_1..q_n (rad) [, v_1..v_n (rad/s)].

    Positions only: a cubic spline with continuous second derivatives through
    the rows, at rest at the first and last time (clamped end conditions, v = 0).
    With velocities: the cubic Hermite spline through the positions and
    velocities of every row (its accelerations are piecewise linear and may
    jump at the rows). Held after the last row, and before the first one.
    ``lower``/``upper`` (rad, n) and ``velocity_limit`` (rad/s, n): a row
    outside them is a ValueError naming the file, the row and the column, as
    are the bad files of :func:`read_csv_table`.
    """
    n = num_joints
    names = joint_trajectory_columns(n)
    table, line_numbers = read_csv_table(path, (1 + n, 1 + 2 * n), names)
    checks = []
    if lower is not None and upper is not None:
        lo, hi = np.asarray(lower, dtype=float), np.asarray(upper, dtype=float)
        checks += [(1 + j, lo[j], hi[j], "rad") for j in range(n)]
    if velocity_limit is not None and table.shape[1] == 1 + 2 * n:
        limit = np.asarray(velocity_limit, dtype=float)
        checks += [(1 + n + j, -limit[j], limit[j], "rad/s") for j in range(n)]
    for column, lo_j, hi_j, unit in checks:
        outside = np.flatnonzero((table[:, column] < lo_j) | (table[:, column] > hi_j))
        if outside.size:
            row = int(outside[0])
            raise ValueError(
                f"{path}: row {line_numbers[row]}, column {column + 1} ({names[column]}) = "
                f"{table[row, column]:.6g} {unit} is outside the bounds [{lo_j:.4g}, "
                f"{hi_j:.4g}] {unit}"
            )
    times, q = table[:, 0], table[:, 1 : 1 + n].T
    if table.shape[1] == 1 + 2 * n:
        trajectory = PiecewisePolynomial.CubicHermite(times, q, table[:, 1 + n :].T)
    else:
        zero = np.zeros((n, 1))
        trajectory = PiecewisePolynomial.CubicWithContinuousSecondDerivatives(times, q, zero, zero)
    return TrajectoryReference(trajectory)


def SaveJointTrajectoryCsv(path, times, q, v=None) -> Path:
    """Write rows t, q (and v) as a CSV that :func:`LoadJointTrajectoryCsv` reads back exactly
    (17 significant digits), with a header line; atomically."""
    from drake_arm.outputs import write_text_atomic

    q = np.atleast_2d(np.asarray(q, dtype=float))
    columns = [np.asarray(times, dtype=float)[:, None], q]
    if v is not None:
        columns.append(np.atleast_2d(np.asarray(v, dtype=float)))
    table = np.hstack(columns)
    names = joint_trajectory_columns(q.shape[1])[: table.shape[1]]
    lines = [",".join(names)] + [",".join(f"{value:.17g}" for value in row) for row in table]
    return write_text_atomic(Path(path), "\n".join(lines) + "\n")
