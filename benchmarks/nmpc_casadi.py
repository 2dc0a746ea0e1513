"""Time the CasADi/IPOPT NMPC in closed loop with the Lagrangian arm.

Runs the default NMPC (or the literal paper variant with --literal) on the
default sinusoid for --duration seconds at each control period in --dt, and
prints, per period: the solver's wall time per solve (IPOPT's t_wall_total),
the wall time of the whole control step (the controller's update: reading the
inputs, building the problem, shifting the warm start, solving, storing),
IPOPT iterations (mean, p50, p99, max each), failures and the mean tracking
error. Example:

    PYTHONPATH=. python benchmarks/nmpc_casadi.py --duration 50 --dt 0.01 0.1
"""

from __future__ import annotations

import argparse
import time

import numpy as np
from pydrake.systems.analysis import Simulator
from pydrake.systems.framework import DiagramBuilder
from pydrake.systems.primitives import VectorLogSink

from drake_arm.controllers.nmpc import STAT_INDEX, NmpcController
from drake_arm.controllers.ocp import NmpcConfig
from drake_arm.plant import TwoLinkArm
from drake_arm.references import ReferenceSource, Sinusoid


def run(config: NmpcConfig, duration: float):
    """Closed loop for ``duration`` s; returns (per-update stats rows, q error, wall s)."""
    builder = DiagramBuilder()
    arm = builder.AddSystem(TwoLinkArm())
    controller = builder.AddSystem(NmpcController(config))
    source = builder.AddSystem(
        ReferenceSource(Sinusoid(), horizon_steps=config.horizon, step=config.h)
    )
    builder.Connect(arm.get_output_port(0), controller.get_input_port_estimated_state())
    builder.Connect(source.get_output_port_preview(), controller.get_input_port_reference_preview())
    builder.Connect(controller.get_output_port_control(), arm.get_input_port(0))
    stats_log = builder.AddSystem(VectorLogSink(len(STAT_INDEX), config.dt))
    builder.Connect(controller.get_output_port_solver_statistics(), stats_log.get_input_port())
    x_log = builder.AddSystem(VectorLogSink(4, 0.01))
    builder.Connect(arm.get_output_port(0), x_log.get_input_port())
    ref_log = builder.AddSystem(VectorLogSink(4, 0.01))
    builder.Connect(source.get_output_port_desired_state(), ref_log.get_input_port())
    diagram = builder.Build()
    simulator = Simulator(diagram)
    start = time.perf_counter()
    simulator.AdvanceTo(duration)
    wall = time.perf_counter() - start
    context = simulator.get_context()
    # The log at k·dt holds the statistics of the update at (k-1)·dt: drop row 0.
    stats = stats_log.FindLog(context).data().T[1:]
    error = x_log.FindLog(context).data()[:2] - ref_log.FindLog(context).data()[:2]
    return stats, np.abs(error), wall


def summary(values: np.ndarray, scale: float = 1.0) -> str:
    values = np.asarray(values) * scale
    return (
        f"mean {np.mean(values):8.3f}  p50 {np.percentile(values, 50):8.3f}  "
        f"p99 {np.percentile(values, 99):8.3f}  max {np.max(values):8.3f}"
    )


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--duration", type=float, default=50.0, help="simulated time, s")
    parser.add_argument("--dt", type=float, nargs="+", default=[0.01, 0.1], help="periods, s")
    parser.add_argument(
        "--literal",
        action="store_true",
        help='the literal paper cost: terminal_cost="stage", torque_reference="zero"',
    )
    parser.add_argument("--cold", action="store_true", help="disable the warm start")
    args = parser.parse_args()
    for dt in args.dt:
        options = dict(dt=dt, warm_start=not args.cold)
        if args.literal:
            options.update(terminal_cost="stage", torque_reference="zero")
        config = NmpcConfig(**options)
        stats, error, wall = run(config, args.duration)
        samples = stats.shape[0]
        print(
            f"dt = {dt} s, h = {config.h} s, N = {config.horizon}, {samples} samples, "
            f"terminal_cost = {config.terminal_cost}, torque_reference = "
            f"{config.torque_reference}, warm_start = {config.warm_start}"
        )
        print(f"  solve time (ms)   {summary(stats[:, STAT_INDEX['solve_time']], 1e3)}")
        print(f"  control step (ms) {summary(stats[:, STAT_INDEX['step_time']], 1e3)}")
        print(f"  iterations        {summary(stats[:, STAT_INDEX['iterations']])}")
        print(
            f"  failures {int(stats[-1, STAT_INDEX['failures']])}, "
            f"mean |q - q_ref| (rad) {np.round(error.mean(axis=1), 5)}, "
            f"max {np.round(error.max(axis=1), 5)}, "
            f"simulator wall time per sample {1e3 * wall / samples:.3f} ms"
        )
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
