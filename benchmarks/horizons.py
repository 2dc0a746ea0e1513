"""Long horizons: the fast backend's structure choices against the horizon N, in one run.

Every solver runs the same closed loop at each N (the default NMPC, dt = h = 0.1 s, on
the default sinusoid, x0 = 0, the plant being the prediction model: one RK4 step per
sample), driven as the NmpcController drives a backend (OCP from the preview, shifted
warm start, solve), ``--repeats`` times round robin; the first, cold sample of each run
is dropped. Per control step it prints mean, p50, p99 and max (ms), the solve's p50, the
build time, fallbacks and failures and the closed loop's distance to IPOPT's, then each
solver's p50 and p99 at every N divided by its own at the smallest N (same run), and
where the structures cross:

  inline qrqp    the Transcription's SX NLP (every interval's RK4 written out), qrqp,
                 JIT "auto" (compiled for N <= 10 only: the build grows ~N²)
  mapped qrqp    one interval's defect mapped over the N intervals, JIT at any N, qrqp
                 (CasADi's active-set QP on the sparse KKT system)
  mapped hpipm   the same NLP stage by stage, HPIPM (Riccati-based interior point)
  mapped daqp    the same as mapped qrqp with daqp, a dense active-set QP (dense
                 factorisations of the whole QP: the N³ growth of condensed QPs;
                 up to --dense-max-horizon, 50)
  fast (auto)    SqpBackend's defaults, what ``backend: fast`` gives: inline below
                 SqpOptions.mapped_min_horizon, mapped qrqp from it on
  fast rti       the same in RTI mode (one SQP step per sample)
  ipopt          the casadi backend: the reference closed loop

    .venv/bin/python benchmarks/horizons.py                      # N = 5 10 15 25 50 100
    .venv/bin/python benchmarks/horizons.py --horizons 5 100 --repeats 5
"""

from __future__ import annotations

import argparse
import dataclasses
import os
import sys
import time
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))
sys.path.insert(0, str(Path(__file__).resolve().parent))

from fast_nmpc import previews, summary  # noqa: E402

from drake_arm.controllers import ocp  # noqa: E402
from drake_arm.controllers.casadi_backend import CasadiBackend  # noqa: E402
from drake_arm.controllers.fast_backend import SqpBackend, SqpOptions  # noqa: E402
from drake_arm.controllers.ocp import NmpcConfig  # noqa: E402
from drake_arm.references import Sinusoid  # noqa: E402

HORIZONS = (5, 10, 15, 25, 50, 100)
REFERENCE = "ipopt"
SOLVERS = {
    "inline qrqp": SqpOptions(oracle="inline"),
    "mapped qrqp": SqpOptions(oracle="mapped"),
    "mapped hpipm": SqpOptions(qpsol="hpipm"),
    "mapped daqp": SqpOptions(oracle="mapped", qpsol="daqp"),
    "fast (auto)": SqpOptions(),
    "fast rti": SqpOptions(mode="rti"),
    REFERENCE: None,
}
# The dense QP's time grows ~N³ (0.9 s per step at N = 100): run only up to this N.
DENSE = "mapped daqp"
# Pairs (a, b): from which N on b is faster than a (p50 per step).
CROSSINGS = (
    ("inline qrqp", "mapped qrqp"),
    ("mapped qrqp", "mapped hpipm"),
    ("mapped daqp", "mapped qrqp"),
)


@dataclasses.dataclass
class Run:
    """Per-step wall and CPU times (s) and the closed loop of one solver."""

    step: np.ndarray  # wall time of the whole step (OCP, shift, solve)
    cpu: np.ndarray  # this process's CPU time for the same (what the machine's load adds less to)
    solve: np.ndarray  # wall time of the solve call alone
    x: np.ndarray  # (steps + 1, 4)
    fallbacks: int = 0
    failures: int = 0
    build_time: float = 0.0


def closed_loop(backend, all_previews, build_time: float) -> Run:
    """The backend driven as the NmpcController drives it, from x0 = 0; the first,
    cold sample's times dropped."""
    config = backend.config
    steps = len(all_previews)
    x = np.zeros(4)
    states, wall, cpu, solve = [x], np.zeros(steps), np.zeros(steps), np.zeros(steps)
    plan, fallbacks, failures = None, 0, 0
    for k in range(steps):
        start, start_cpu = time.perf_counter(), time.process_time()
        problem = ocp.make_problem(x, all_previews[k], config)
        warm = backend.shift(plan, x) if plan is not None else None
        solve_start = time.perf_counter()
        solution = backend.solve(problem, warm)
        solve[k] = time.perf_counter() - solve_start
        if solution.success:
            plan, torque = solution, solution.u0
        else:
            failures += 1
            torque = solution.u0  # clipped into the limits by every backend
        wall[k], cpu[k] = time.perf_counter() - start, time.process_time() - start_cpu
        fallbacks += int(getattr(solution, "fallback", False))
        x = np.asarray(backend.model.rk4_step(x, torque, config.dt), dtype=float)
        states.append(x)
    return Run(wall[1:], cpu[1:], solve[1:], np.array(states), fallbacks, failures, build_time)


def pool(runs: list[Run]) -> Run:
    """Repeated runs' timings pooled; the first run's closed loop and build time."""
    first = runs[0]
    return Run(
        *(np.concatenate([getattr(r, name) for r in runs]) for name in ("step", "cpu", "solve")),
        first.x,
        sum(r.fallbacks for r in runs),
        sum(r.failures for r in runs),
        first.build_time,
    )


def make(name: str, config: NmpcConfig):
    options = SOLVERS[name]
    if options is None:
        return CasadiBackend(config)
    return SqpBackend(config, options=options)


def describe(backend) -> str:
    if not isinstance(backend, SqpBackend):
        return "IPOPT"
    options = backend.options
    jit = "JIT" if backend.jit_enabled else "no JIT"
    return f"{backend.oracle} {options.qpsol} {options.mode}, {jit}"


def run_horizon(
    N: int, names, steps: int, repeats: int, dense_max_horizon: int
) -> dict[str, tuple[Run, str]]:
    """Every solver in ``names`` at horizon N: pooled runs and a description."""
    config = dataclasses.replace(NmpcConfig(), horizon=N)
    all_previews = previews(config, Sinusoid(), steps)
    backends = {}
    for name in names:
        if name == DENSE and N > dense_max_horizon:
            continue
        start = time.perf_counter()
        backend = make(name, config)
        backends[name] = (backend, time.perf_counter() - start, describe(backend))
    runs = {name: [] for name in backends}
    for _ in range(repeats):  # round robin: a slow spell of the machine is shared
        for name, (backend, build_time, _) in backends.items():
            runs[name].append(closed_loop(backend, all_previews, build_time))
    return {name: (pool(runs[name]), backends[name][2]) for name in backends}


def print_horizon(N: int, results: dict[str, tuple[Run, str]]) -> None:
    reference = results[REFERENCE][0] if REFERENCE in results else None
    print(f"\nN = {N}: per-step wall time, ms (OCP + shift + solve), and its CPU time", flush=True)
    print(
        f"  {'solver':13s} {'what':30s} {'mean':>7s} {'p50':>7s} {'p99':>7s} {'max':>7s}"
        f" {'cpu p50':>7s} {'solve p50':>9s} {'build s':>7s} {'fallb.':>6s} {'fail':>4s}"
        f" {'|q - q_ipopt|':>13s}"
    )
    for name, (run, what) in results.items():
        stats = summary(run.step)
        solve_p50 = 1e3 * np.percentile(run.solve, 50)
        cpu_p50 = 1e3 * np.percentile(run.cpu, 50)
        deviation = (
            "" if reference is None else f"{np.max(np.abs(run.x[:, :2] - reference.x[:, :2])):.1e}"
        )
        print(
            f"  {name:13s} {what:30s} "
            + " ".join(f"{v:7.3f}" for v in stats)
            + f" {cpu_p50:7.3f} {solve_p50:9.3f} {run.build_time:7.2f}"
            + f" {run.fallbacks:6d} {run.failures:4d} {deviation:>13s}"
        )


def print_scaling(all_results: dict[int, dict[str, tuple[Run, str]]]) -> None:
    horizons = sorted(all_results)
    base = 5 if 5 in horizons else horizons[0]  # issue 13's target is against N = 5
    names = list(all_results[base])
    print(f"\nper-step p50 / p99 (ms) against N, and p50 / p99 at N over the same at N = {base}")
    print(f"  {'solver':13s} " + " ".join(f"{'N = ' + str(N):>22s}" for N in horizons))
    for name in names:
        cells = []
        first = summary(all_results[base][name][0].step)
        for N in horizons:
            if name not in all_results[N]:
                cells.append("-")
                continue
            stats = summary(all_results[N][name][0].step)
            ratio = stats / first
            cells.append(f"{stats[1]:5.2f}/{stats[2]:5.2f} ({ratio[1]:4.1f}x/{ratio[2]:4.1f}x)")
        print(f"  {name:13s} " + " ".join(f"{cell:>22s}" for cell in cells))
    largest = horizons[-1]
    print(f"\nper-step CPU time p50 (ms) against N, and over the same at N = {base}")
    print(f"  {'solver':13s} " + " ".join(f"{'N = ' + str(N):>15s}" for N in horizons))
    for name in names:
        first = np.percentile(all_results[base][name][0].cpu, 50)
        cells = []
        for N in horizons:
            if name not in all_results[N]:
                cells.append("-")
                continue
            p50 = np.percentile(all_results[N][name][0].cpu, 50)
            cells.append(f"{1e3 * p50:6.2f} ({p50 / first:4.1f}x)")
        print(f"  {name:13s} " + " ".join(f"{cell:>15s}" for cell in cells))
    largest = horizons[-1]
    if "fast (auto)" in names and largest > base:
        run, first = all_results[largest]["fast (auto)"][0], all_results[base]["fast (auto)"][0]
        ratio = np.percentile(run.step, 50) / np.percentile(first.step, 50)
        cpu_ratio = np.percentile(run.cpu, 50) / np.percentile(first.cpu, 50)
        verdict = "meets" if ratio <= 10 else "misses"
        print(
            f"\n  fast (auto), converged: N = {largest} at {ratio:.1f}x N = {base} (p50 per step,"
            f" wall; CPU {cpu_ratio:.1f}x); issue 13's target, at most 10x: {verdict} it"
        )
    for slower, faster in CROSSINGS:
        if slower not in names or faster not in names:
            continue
        p50 = {
            N: [np.percentile(all_results[N][name][0].step, 50) for name in (slower, faster)]
            for N in horizons
            if slower in all_results[N] and faster in all_results[N]
        }
        wins = [N for N in p50 if p50[N][1] < p50[N][0]]
        ratios = ", ".join(f"N = {N}: {p50[N][1] / p50[N][0]:.2f}" for N in p50)
        if not wins:
            crossing = f"never for N <= {max(p50)}"
        elif all(p50[N][1] < p50[N][0] for N in p50 if N >= wins[0]):
            crossing = f"from N = {wins[0]} on"
        else:
            crossing = f"at N = {', '.join(map(str, wins))} (no clean crossing)"
        print(f"  {faster} faster than {slower}: {crossing} (p50 ratio {ratios})")


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(
        description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter
    )
    parser.add_argument("--horizons", type=int, nargs="+", default=list(HORIZONS))
    parser.add_argument("--steps", type=int, default=40, help="control steps per closed loop")
    parser.add_argument("--repeats", type=int, default=3, help="closed loops per solver, pooled")
    parser.add_argument(
        "--solvers", nargs="+", choices=list(SOLVERS), default=list(SOLVERS), help="a subset"
    )
    parser.add_argument(
        "--dense-max-horizon", type=int, default=50, help=f"run {DENSE!r} only up to this N"
    )
    parser.add_argument("--smoke", action="store_true", help="a few steps at N = 3, 12 (tests)")
    args = parser.parse_args(argv)
    if args.smoke:
        args.horizons, args.steps, args.repeats = [3, 12], 4, 1
    load = os.getloadavg()[0] if hasattr(os, "getloadavg") else float("nan")
    print(
        f"horizons {args.horizons}, {args.steps} steps x {args.repeats} runs per solver;"
        f" load average {load:.2f} on {os.cpu_count()} cores"
    )
    all_results = {}
    for N in sorted(args.horizons):
        all_results[N] = run_horizon(
            N, args.solvers, args.steps, args.repeats, args.dense_max_horizon
        )
        print_horizon(N, all_results[N])
    print_scaling(all_results)
    load = os.getloadavg()[0] if hasattr(os, "getloadavg") else float("nan")
    print(f"\nload average at the end {load:.2f}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
