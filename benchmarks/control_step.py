"""The NMPC's whole control step against its solve, in the paper's runs, per backend.

For each backend, the paper's comparison runs (``drake-arm compare``: NMPC at dt = 0.01
and 0.1 s, Table 2's weights, h = 0.1 s, N = 5, the MultibodyPlant arm, 50 s each; PID
runs left out) are simulated in this process, and the NmpcController's own timing
record gives, per control sample:

  solve  the backend's solve time (for the compiled and fast backends: their C call
         or ``sqpmethod`` call through ``Function.buffer()``; IPOPT: t_wall_total);
  step   the whole periodic update: reading the ports (which evaluates the reference
         preview), the reference check and feed-forward torque, the shifted warm start,
         the solve, the torque and the statistics.

It prints mean, p50, p99 and max of each (µs), the ratio step / solve (p50 and mean),
and the wall time of each run's simulation. For the compiled and fast backends it times
both of the NmpcController's paths, ``--rounds`` runs each in turn: the lean path (the
usual sample in one C call for "compiled": ``solve`` is then that call, reference check,
parameters and warm start included; for "fast" three buffered calls, ``solve`` the
``sqpmethod`` call alone) and the general one (``lean=False``), and their ratio;
``--rti`` runs both backends in RTI mode; ``--parts`` also splits the lean path's step
(p50 per sample) into the two port reads (their ``Eval``, timed by a wrapper around each
port, which adds about 0.3 µs to each), the solve, and the rest (the step less those: the
memory read, Drake's state handles, the copies and the writes). With
``--compare`` it also times the CLI end to end, ``drake-arm compare --backend B --jobs
J`` (simulation, plots, replay, metrics) in a subprocess per call, after a first untimed
call that fills the compiled backend's cache: ``--rounds`` rounds, each J of ``--jobs``
in turn (round robin), with the machine's load average before each round (the machine
may be shared).

    python benchmarks/control_step.py [--duration 50] [--backends compiled fast] [--compare]
        [--jobs 1 2] [--rounds 2] [--no-steps] [--rti] [--parts]
"""

from __future__ import annotations

import argparse
import functools
import os
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

from drake_arm.controllers.nmpc import NmpcController  # noqa: E402
from drake_arm.controllers.ocp import BACKENDS  # noqa: E402
from drake_arm.diagram import SimulateClosedLoop  # noqa: E402
from drake_arm.studies.paper_2020 import paper_scenarios  # noqa: E402


def summary_us(times) -> np.ndarray:
    times = np.asarray(times, dtype=float)
    return 1e6 * np.array([times.mean(), *np.percentile(times, [50, 99]), times.max()])


class _TimedPort:
    """An NmpcController's input port whose ``Eval`` is timed into ``times`` (s)."""

    def __init__(self, port, times: list):
        self._port, self._times = port, times

    def Eval(self, context):
        start = time.perf_counter()
        value = self._port.Eval(context)
        self._times.append(time.perf_counter() - start)
        return value


def _timed_ports(controller: NmpcController) -> tuple[list, list]:
    """The controller's state and preview ports read through :class:`_TimedPort`: their
    per-update times (s), one per update each."""
    state, preview = [], []
    controller._estimated_state = _TimedPort(controller._estimated_state, state)
    controller._reference_preview = _TimedPort(controller._reference_preview, preview)
    return state, preview


def _controller(scenario, lean: bool, rti: bool = False) -> NmpcController:
    config, model = scenario.controller_config(), scenario.controller_model()
    backend = None
    if rti:  # the backend's real-time iteration (one SQP step per sample)
        if config.backend == "fast":
            from drake_arm.controllers.fast_backend import SqpBackend, SqpOptions

            backend = SqpBackend(config, model, options=SqpOptions(mode="rti"))
        else:
            from drake_arm.controllers.compiled_backend import CompiledBackend, CompiledOptions

            backend = CompiledBackend(config, model, options=CompiledOptions(mode="rti"))
    return NmpcController(config, model, backend=backend, lean=lean)


def measure(
    backend: str, duration: float, rounds: int, rti: bool = False, parts: bool = False
) -> None:
    """Per scenario: for "compiled" and "fast" the lean path (the usual sample in one C
    call, or three buffered calls for "fast") and the general path (lean=False),
    ``rounds`` runs each, alternating in one process; the samples of all rounds pooled."""
    scenarios = [s for s in paper_scenarios(duration=duration, backend=backend)
                 if s.controller.kind == "nmpc"]  # fmt: skip
    paths = ("lean", "general") if backend in ("compiled", "fast") else ("",)
    for scenario in scenarios:
        pooled = {path: ([], [], 0.0, 0, 0) for path in paths}
        for path in paths:  # builds (and for "compiled" loads) once, untimed
            controller = _controller(scenario, path != "general", rti)
            SimulateClosedLoop(scenario, controller=controller)
        split = {"state": [], "preview": [], "solve": [], "step": []}
        for _ in range(rounds):
            for path in paths:
                controller = _controller(scenario, path != "general", rti)
                timed = _timed_ports(controller) if parts and path == "lean" else None
                start = time.perf_counter()
                result = SimulateClosedLoop(scenario, controller=controller)
                wall = time.perf_counter() - start
                if timed is not None:  # one per update, as the timing record's rows
                    rows = len(result.stat("step_time"))  # the record, cut to the logs
                    split["state"].extend(timed[0][1:rows])
                    split["preview"].extend(timed[1][1:rows])
                    split["solve"].extend(result.stat("solve_time")[1:])
                    split["step"].extend(result.stat("step_time")[1:])
                solve, step, walls, lean, fallbacks = pooled[path]
                solve.extend(result.stat("solve_time")[1:])
                step.extend(result.stat("step_time")[1:])
                fallbacks += int(result.stat("backend_fallbacks")[-1])
                pooled[path] = (solve, step, walls + wall, lean + controller.lean_samples,
                                fallbacks)  # fmt: skip
        for path in paths:
            solve, step, wall, lean, fallbacks = pooled[path]
            s, t = summary_us(solve), summary_us(step)
            name = f"{backend}{' rti' if rti else ''} {path}".strip()
            print(f"{name:16s} {scenario.name:11s} {len(step) + rounds:6d} samples "
                  f"({lean:5d} lean), run {wall / rounds:5.2f} s | "
                  f"solve {s[0]:6.1f} {s[1]:6.1f} {s[2]:6.1f} {s[3]:7.1f} | "
                  f"step {t[0]:6.1f} {t[1]:6.1f} {t[2]:6.1f} {t[3]:7.1f} | "
                  f"step/solve p50 {t[1] / s[1]:5.2f} mean {t[0] / s[0]:5.2f} | "
                  f"fallbacks {fallbacks}")  # fmt: skip
        if split["step"]:
            state, preview, solve, step = (1e6 * np.asarray(split[k]) for k in split)
            rest = step - solve - state - preview
            print(f"{'':16s} {scenario.name:11s} lean step parts p50 µs: state port "
                  f"{np.median(state):.1f}, preview port {np.median(preview):.1f}, solve "
                  f"{np.median(solve):.1f}, the rest {np.median(rest):.1f} (step "
                  f"{np.median(step):.1f})")  # fmt: skip
        if len(paths) == 2:
            lean_step, general_step = (np.median(pooled[p][1]) for p in paths)
            print(f"{'':16s} {scenario.name:11s} lean / general step p50 "
                  f"{lean_step / general_step:.3f}")


def time_compare(backend: str, jobs: list[int], rounds: int) -> dict[int, list[float]]:
    """Wall times (s) of ``drake-arm compare --backend backend --jobs J``, per J."""
    command = [sys.executable, "-m", "drake_arm.cli", "compare", "--backend", backend, "--quiet"]
    times: dict[int, list[float]] = {j: [] for j in jobs}
    # Run from this checkout (python -m puts the working folder first on the path).
    run = functools.partial(subprocess.run, check=True, capture_output=True, cwd=ROOT)
    with tempfile.TemporaryDirectory() as folder:
        run([*command, "--out", folder])  # fills the compiled backend's cache
        for _ in range(rounds):
            load = os.getloadavg()[0]
            for j in jobs:
                start = time.perf_counter()
                run([*command, "--jobs", str(j), "--out", folder])
                times[j].append(time.perf_counter() - start)
                took = times[j][-1]
                print(f"  --backend {backend:9s} --jobs {j}: {took:6.2f} s (load {load:.1f})")
    return times


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--duration", type=float, default=50.0, help="s per run (50: compare)")
    parser.add_argument(
        "--backends", nargs="+", default=["compiled", "fast", "casadi"], choices=BACKENDS
    )
    parser.add_argument("--compare", action="store_true", help="also time drake-arm compare")
    parser.add_argument("--jobs", type=int, nargs="+", default=[1, 2], help="with --compare")
    parser.add_argument("--rounds", type=int, default=2, help="runs per path and with --compare")
    parser.add_argument("--no-steps", action="store_true", help="only --compare")
    parser.add_argument(
        "--parts", action="store_true", help="split the lean step into ports, solve, rest"
    )
    parser.add_argument(
        "--rti", action="store_true", help="fast and compiled in RTI mode (one SQP step)"
    )
    args = parser.parse_args(argv)
    if not args.duration > 0 or args.rounds < 1 or min(args.jobs) < 1:
        print("control_step.py: --duration must be > 0, --rounds and --jobs >= 1", file=sys.stderr)
        return 2
    print(f"load average {os.getloadavg()[0]:.2f} on {os.cpu_count()} CPUs")
    if not args.no_steps:
        print("per control sample, µs: mean p50 p99 max (first sample of each run dropped)")
        for backend in args.backends:
            if args.rti and backend not in ("fast", "compiled"):
                continue
            measure(backend, args.duration, args.rounds, args.rti, args.parts)
    if args.compare:
        print("\ndrake-arm compare (4 runs of 50 s, every output), wall time of the CLI:")
        for backend in args.backends:
            times = time_compare(backend, args.jobs, args.rounds)
            summary = ", ".join(
                f"--jobs {j}: mean {np.mean(t):.2f} s, min {np.min(t):.2f} s"
                for j, t in times.items()
            )
            print(f"  --backend {backend:9s} {summary}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
