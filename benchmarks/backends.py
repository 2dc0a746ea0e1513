"""Per-solve time of the NMPC backends side by side: CasADi/IPOPT and the Drake variants.

Two workloads, each run with every backend in the same process:

- closed loop: the default NMPC (N = 5, h = dt) on the Lagrangian arm tracking
  the default sinusoid for ``--duration`` s, at dt = 0.01 s and 0.1 s, warm
  started from the shifted previous plan (what the controller does);
- random problems: ``--problems`` cold solves (initial guess = reference) from
  random states inside the bounds, with the default sinusoid's preview at a
  random time.

For each it prints the per-solve time (solver wall time, ms) mean, p50, p99,
max, the mean "iter" (IPOPT iterations for CasADi; for Drake, which exposes
no iteration count, evaluations of the dynamics constraint, "-" for the
symbolic form), failed solves, and the ratio of mean times Drake/CasADi.
Drake variants are named solver/gradients (see drake_backend.py).

    PYTHONPATH=. python benchmarks/backends.py              # all variants, ~6 min
    PYTHONPATH=. python benchmarks/backends.py --drake snopt/casadi --duration 2
"""

from __future__ import annotations

import argparse
import logging
import sys
import time

import numpy as np
from pydrake.systems.analysis import Simulator
from pydrake.systems.framework import DiagramBuilder
from pydrake.systems.primitives import VectorLogSink

from drake_arm.controllers.casadi_backend import CasadiBackend
from drake_arm.controllers.drake_backend import GRADIENTS, SOLVERS, DrakeBackend
from drake_arm.controllers.nmpc import STAT_INDEX, NmpcController
from drake_arm.controllers.ocp import NmpcConfig, make_problem
from drake_arm.plant import TwoLinkArm
from drake_arm.references import ReferenceSource, Sinusoid

DRAKE_VARIANTS = tuple(f"{s}/{g}" for s in SOLVERS for g in GRADIENTS)


def make(name: str, config: NmpcConfig):
    """The backend called ``name``: "casadi" or "drake:<solver>/<gradients>"."""
    if name == "casadi":
        return CasadiBackend(config)
    solver, gradients = name.removeprefix("drake:").split("/")
    return DrakeBackend(config, solver=solver, gradients=gradients)


def closed_loop_times(backend, config: NmpcConfig, duration: float):
    """(solve times s, iterations, failures) of one closed loop with ``backend``."""
    builder = DiagramBuilder()
    arm = builder.AddSystem(TwoLinkArm())
    controller = builder.AddSystem(NmpcController(config, backend=backend))
    source = builder.AddSystem(
        ReferenceSource(Sinusoid(), horizon_steps=config.horizon, step=config.h)
    )
    builder.Connect(arm.get_output_port(0), controller.get_input_port_estimated_state())
    builder.Connect(source.get_output_port_preview(), controller.get_input_port_reference_preview())
    builder.Connect(controller.get_output_port_control(), arm.get_input_port(0))
    stats_port = controller.get_output_port_solver_statistics()
    logger = builder.AddSystem(VectorLogSink(stats_port.size(), config.dt))
    builder.Connect(stats_port, logger.get_input_port())
    diagram = builder.Build()
    simulator = Simulator(diagram)
    simulator.AdvanceTo(duration)
    stats = logger.FindLog(simulator.get_context()).data().T[1:]  # row k: update (k-1)·dt
    timing = controller.timing_record.array()[: len(stats)]  # t, solve_time, step_time
    return (
        timing[:, 1],
        stats[:, STAT_INDEX["iterations"]],
        int(stats[-1, STAT_INDEX["failures"]]),
    )


def random_problems(config: NmpcConfig, count: int, seed: int):
    rng = np.random.default_rng(seed)
    source = ReferenceSource(Sinusoid(), horizon_steps=config.horizon, step=config.h)
    context = source.CreateDefaultContext()
    problems = []
    for _ in range(count):
        context.SetTime(rng.uniform(0.0, 10.0))
        preview = source.get_output_port_preview().Eval(context)
        x0 = np.concatenate([rng.uniform(-1.5, 1.5, 2), rng.uniform(-3.0, 3.0, 2)])
        problems.append(make_problem(x0, preview, config))
    return problems


def random_times(backend, problems):
    times, iterations, failures = [], [], 0
    for problem in problems:
        solution = backend.solve(problem)
        times.append(solution.solve_time)
        iterations.append(solution.iterations)
        failures += not solution.success
    return np.array(times), np.array(iterations), failures


def print_table(title: str, rows: dict):
    print(f"\n{title}")
    print(
        f"{'backend':<24}{'solves':>7}{'mean ms':>9}{'p50':>8}{'p99':>8}{'max':>8}"
        f"{'iter':>7}{'fail':>6}{'ratio':>7}"
    )
    reference = np.mean(rows["casadi"][0]) if "casadi" in rows else None
    for name, (times, iterations, failures) in rows.items():
        ms = 1e3 * np.asarray(times)
        ratio = f"{np.mean(times) / reference:7.2f}" if reference else ""
        iters = "-" if name.endswith("symbolic") else f"{np.mean(iterations):.1f}"
        print(
            f"{name:<24}{ms.size:>7}{ms.mean():>9.2f}{np.percentile(ms, 50):>8.2f}"
            f"{np.percentile(ms, 99):>8.2f}{ms.max():>8.2f}{iters:>7}"
            f"{failures:>6}{ratio}"
        )


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--duration", type=float, default=10.0, help="closed-loop length, s")
    parser.add_argument("--problems", type=int, default=50, help="random cold problems")
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument(
        "--drake",
        nargs="*",
        default=list(DRAKE_VARIANTS),
        choices=DRAKE_VARIANTS,
        help="Drake variants solver/gradients (default: all)",
    )
    parser.add_argument("--dt", type=float, nargs="*", default=[0.01, 0.1])
    args = parser.parse_args(argv)
    # Drake's IPOPT logs a warning at every iteration-limit stop; the table counts them.
    logging.getLogger("drake").setLevel(logging.ERROR)
    names = ["casadi"] + [f"drake:{v}" for v in args.drake]

    for dt in args.dt:
        config = NmpcConfig(dt=dt)
        rows = {}
        for name in names:
            start = time.perf_counter()
            rows[name] = closed_loop_times(make(name, config), config, args.duration)
            print(f"  {name}: closed loop dt {dt} in {time.perf_counter() - start:.1f} s")
        print_table(f"closed loop, dt = {dt} s, {args.duration} s, N = {config.horizon}", rows)

        problems = random_problems(config, args.problems, args.seed)
        rows = {name: random_times(make(name, config), problems) for name in names}
        print_table(f"{args.problems} random cold problems, dt = h = {dt} s", rows)
    return 0


if __name__ == "__main__":
    sys.exit(main())
