"""The allowed range of every number a user gives, in one table, with the reason for each.

Every numeric field of the scenario (YAML or Python) and of the controllers'
configs is checked against :data:`LIMITS` when it is built, with one message
naming the field, the value, the range and why::

    NmpcSpec.dt = 1e-09 is not allowed: it must be a number in [0.0001, 10] s (a control
    period below 0.1 ms is faster than any solve ...)

The ranges are wide enough for any real arm and study (every default, shipped
scenario, study, diagram and benchmark is well inside them; tests/test_bounds.py
checks that), and narrow enough that a run built from them ends: values beyond
them hang the simulator or the OCP's construction, overflow in the plots, or
describe no physical arm. Products of fields are bounded too: a run has at
most :data:`MAX_SAMPLES` control samples (duration / dt), and an OCP at most
:data:`MAX_RK4_STEPS` RK4 steps (horizon × prediction_substeps).
"""

from __future__ import annotations

import dataclasses
import math
import numbers


@dataclasses.dataclass(frozen=True)
class Limit:
    """A closed range [low, high] (``low_open``: (low, high]), its unit and its reason."""

    low: float
    high: float
    unit: str
    why: str
    low_open: bool = False  # the low end itself is not allowed (e.g. a period of 0 s)
    integer: bool = False  # an integer (bools are not)

    def contains(self, value: float) -> bool:
        above = value > self.low if self.low_open else value >= self.low
        return above and value <= self.high

    def describe(self) -> str:
        """E.g. "a number in (0, 1e6] N·m"."""
        what = "an integer" if self.integer else "a number"
        left = "(" if self.low_open else "["
        unit = f" {self.unit}" if self.unit else ""
        return f"{what} in {left}{_number(self.low)}, {_number(self.high)}]{unit}"


def _number(value: float) -> str:
    """A bound as written by hand: 0.0001, 10, 1e6, 1e-12, inf."""
    if math.isinf(value):
        return "inf" if value > 0 else "-inf"
    if value == int(value) and abs(value) < 1e5:
        return str(int(value))
    text = f"{value:g}"
    return text.replace("e+0", "e").replace("e-0", "e-").replace("e+", "e")


_PERIOD_WHY = (
    "a period below 0.1 ms is faster than any solve or sensor and makes millions of samples; "
    "above 10 s the controller no longer acts on the arm's dynamics"
)

# The table of limits: key -> Limit. Fields share a key where they are the same quantity.
LIMITS: dict[str, Limit] = {
    # -- time --------------------------------------------------------------------------
    "control_period": Limit(1e-4, 10.0, "s", _PERIOD_WHY),
    "prediction_step": Limit(1e-4, 10.0, "s", _PERIOD_WHY),
    "noise_period": Limit(
        1e-4,
        1e3,
        "s",
        "a fresh noise draw more often than every 0.1 ms "
        "is an event storm; a period over 1000 s is constant noise",
    ),
    "duration": Limit(
        0.0,
        1e6,
        "s",
        "a million seconds (11.6 days) of simulated time; "
        "longer runs do not end in any reasonable wall time",
        low_open=True,
    ),
    "event_time": Limit(
        0.0, 1e6, "s", "the start of an event within the longest run allowed, 1e6 s"
    ),
    "event_duration": Limit(
        0.0, 1e6, "s", "a positive length within the longest run allowed, 1e6 s", low_open=True
    ),
    # -- the NMPC's problem --------------------------------------------------------------
    "horizon": Limit(
        1,
        1000,
        "",
        "the OCP grows with N; at N = 10,000 building it takes "
        "minutes and gigabytes, and N = 1e30 cannot be allocated",
        integer=True,
    ),
    "prediction_substeps": Limit(
        1,
        1000,
        "",
        "RK4 steps per prediction interval; more make the OCP's graph too large to build",
        integer=True,
    ),
    "max_iter": Limit(
        1,
        100_000,
        "",
        "solver iterations per sample; beyond 1e5 a solve never ends in a control period",
        integer=True,
    ),
    "tolerance": Limit(
        1e-14,
        1.0,
        "",
        "IPOPT's convergence tolerance: below 1e-14 it is under "
        "double precision and never met; above 1 nothing is solved",
    ),
    "max_solve_time": Limit(
        0.0, math.inf, "s", "a cap on one solve's wall time; inf: no cap", low_open=True
    ),
    "torque_fraction": Limit(
        0.0,
        1.0,
        "",
        "a share of the torque limit (the NMPC's guards): 0 leaves no torque to hold the "
        "arm, and beyond 1 the actuators cannot give it",
        low_open=True,
    ),
    "state_weight": Limit(
        0.0, 1e12, "", "a weight beyond 1e12 makes the OCP so ill-conditioned that the solvers fail"
    ),
    "torque_weight": Limit(
        1e-12,
        1e12,
        "1/(N·m)²",
        "R must be positive definite: below 1e-12 "
        "or beyond 1e12 the OCP is too ill-conditioned to solve",
    ),
    # -- joints ------------------------------------------------------------------------
    "angle_limit": Limit(
        0.0,
        1e3,
        "rad",
        "a bound beyond 1000 rad bounds nothing: the run's abort_angle stops it first",
        low_open=True,
    ),
    "angle": Limit(-1e3, 1e3, "rad", "an angle beyond ±1000 rad, 159 turns, is no arm's pose"),
    "velocity_limit": Limit(
        0.0, 1e4, "rad/s", "a bound beyond 10,000 rad/s, 95,000 rpm, bounds nothing", low_open=True
    ),
    "torque_limit": Limit(
        0.0,
        1e6,
        "N·m",
        "1e6 N·m is over 100x any industrial arm's joint "
        "torque; larger bounds overflow the OCP's scaling and the plots",
        low_open=True,
    ),
    "torque": Limit(
        -1e6,
        1e6,
        "N·m",
        "at most the largest torque_limit allowed; a 1e308 N·m "
        "push makes the integrator spin forever",
    ),
    "gain": Limit(
        0.0,
        1e9,
        "",
        "a PID gain beyond 1e9, in N·m per rad, rad·s or rad/s, only "
        "saturates the torque at every sample",
    ),
    "frequency": Limit(
        -1e4,
        1e4,
        "rad/s",
        "beyond 10,000 rad/s no controller sampled at "
        "0.1 ms or slower can follow: its Nyquist rate is 31,416 rad/s",
    ),
    "phase": Limit(-1e4, 1e4, "rad", "sin(ω·t + φ) loses its digits for |φ| beyond 1e4 rad"),
    "noise_std": Limit(0.0, 1e3, "", "rad or rad/s; noise beyond 1000 is no sensor"),
    "abort_angle": Limit(
        0.0,
        1e3,
        "rad",
        "the run's stop rule; beyond 1000 rad it never stops an arm that falls",
        low_open=True,
    ),
    # -- the arm -----------------------------------------------------------------------
    "mass": Limit(
        1e-3,
        1e4,
        "kg",
        "from 1 g to 10 t: a lighter mass makes the dynamics too "
        "stiff to integrate and 1e-300 kg divides by ~0; a heavier one no arm lifts",
    ),
    "payload_mass": Limit(0.0, 1e4, "kg", "up to 10 t, more than any arm lifts", low_open=True),
    "length": Limit(1e-3, 1e2, "m", "from 1 mm to 100 m"),
    "position": Limit(-1e2, 1e2, "m", "within 100 m of its body"),
    "gravity": Limit(0.0, 100.0, "m/s²", "up to ~10 g; Jupiter's is 24.8 m/s²", low_open=True),
    # -- the simulator -----------------------------------------------------------------
    "max_step_size": Limit(
        1e-5,
        10.0,
        "s",
        "below 10 µs a run takes over 100,000 integrator "
        "steps per simulated second, and 1e-300 s never advances time",
    ),
    "min_step_size": Limit(
        1e-15,
        1e-3,
        "s",
        "the integrator's minimum step: a step the error control wants below it stops the run",
    ),
    "accuracy": Limit(
        1e-10,
        1.0,
        "",
        "relative accuracy of the error-controlled integrator; "
        "below 1e-10 its steps shrink without end",
    ),
    "max_wall_time": Limit(1e-3, math.inf, "s", "the run's wall-clock budget; inf: none"),
    "seed": Limit(
        0,
        10**18,
        "",
        "numpy's generators take seeds >= 0; the noise is drawn from (seed, k)",
        integer=True,
    ),
}

# A run logs every control sample and solves an OCP at each: 1e6 samples are about a
# million solves and ~100 MB of logs.
MAX_SAMPLES = 1_000_000
# horizon × prediction_substeps: the RK4 steps in one OCP's graph.
MAX_RK4_STEPS = 10_000


def _is_number(value) -> bool:
    return isinstance(value, numbers.Real) and not isinstance(value, bool)


def _reason(key: str) -> str:
    limit = LIMITS[key]
    return f"it must be {limit.describe()} ({limit.why})"


def check_number(owner: str, name: str, value, key: str) -> float | int:
    """``value`` checked against ``LIMITS[key]``: a float (an int for integer limits), or a
    ValueError "owner.name = value is not allowed: it must be ... (why)"."""
    limit = LIMITS[key]
    ok = _is_number(value) and not math.isnan(value)
    if ok and limit.integer:
        ok = isinstance(value, numbers.Integral)
    if not (ok and limit.contains(value)):
        raise ValueError(f"{owner}.{name} = {value!r} is not allowed: {_reason(key)}")
    return int(value) if limit.integer else float(value)


def check_numbers(owner: str, name: str, values, key: str, *, allow_inf: bool = False) -> None:
    """Each entry of ``values`` (already a sequence of numbers) checked against
    ``LIMITS[key]``, naming the entry; ``allow_inf``: ±inf entries are allowed too (a
    continuous joint's position bound)."""
    for i, value in enumerate(values):
        if allow_inf and _is_number(value) and math.isinf(value):
            continue
        if not (_is_number(value) and not math.isnan(value) and LIMITS[key].contains(value)):
            extra = " or ±inf" if allow_inf else ""
            limit = LIMITS[key]
            raise ValueError(
                f"{owner}.{name} = {_shown(values)} is not allowed: entry {i} is {value!r}; "
                f"each must be {limit.describe()}{extra} ({limit.why})"
            )


def _shown(values):
    return list(values) if isinstance(values, list) else values


def check_samples(owner: str, duration: float, dt: float, what: str = "control samples") -> None:
    """duration / dt at most MAX_SAMPLES."""
    samples = duration / dt
    if samples > MAX_SAMPLES:
        raise ValueError(
            f"{owner}.duration = {duration!r} s is not allowed with dt = {dt!r} s: that is "
            f"{samples:.3g} {what}, more than {MAX_SAMPLES:,} (each is logged, and for the "
            "NMPC solved); shorten the run or lengthen dt"
        )


def limits_table() -> str:
    """The table of limits as markdown (for the README)."""
    rows = ["| quantity | allowed | why |", "| --- | --- | --- |"]
    for key, limit in LIMITS.items():
        rows.append(f"| {key} | {limit.describe()} | {limit.why} |")
    return "\n".join(rows)


def check_rk4_steps(owner: str, horizon: int, substeps: int) -> None:
    """horizon × prediction_substeps at most MAX_RK4_STEPS."""
    if horizon * substeps > MAX_RK4_STEPS:
        raise ValueError(
            f"{owner}.horizon = {horizon!r} is not allowed with prediction_substeps = "
            f"{substeps!r}: the OCP would have {horizon * substeps:,} RK4 steps, more than "
            f"{MAX_RK4_STEPS:,} (its graph would take minutes and gigabytes to build)"
        )
