"""The 7-DOF KUKA iiwa14: NMPC against PID on one sinusoid per joint, with their replay.

The settings are those of scenarios/iiwa14.yaml (NMPC: N = 10, dt = h = 0.05 s, implicit
midpoint prediction, fast SQP backend) and scenarios/iiwa14_pid.yaml (PID at dt = 2 ms),
written here as Scenario objects and run by SimulateClosedLoop, the NMPC with a controller
built here on the fast backend (so that its SqpOptions can be chosen). Writes into --out:
metrics.json and table.md (drake_arm.metrics), the comparison plots (drake_arm.plotting),
replay.html (the two arms side by side beside the translucent reference, one offline
Meshcat page) and the diagram picture; prints per-joint errors, torques and solve times.

Time (2-core machine, default 10 s): about 15 s in all (~8-11 ms per solve); --jit compiles
the fast backend's solver to C first (about 50 s at 7 DOF, then ~6 ms per solve);
--backend casadi is IPOPT (~30-45 ms per solve).
"""

import argparse
import dataclasses
import math
import sys
from pathlib import Path

from drake_arm import metrics
from drake_arm.controllers.fast_backend import SqpBackend, SqpOptions
from drake_arm.controllers.nmpc import NmpcController
from drake_arm.controllers.ocp import BACKENDS
from drake_arm.diagram import RunResult, SimulateClosedLoop
from drake_arm.plotting import Trace, write_comparison_plots
from drake_arm.replay import WriteDiagramPicture, WriteTraceReplayHtml
from drake_arm.scenario import NmpcSpec, PidSpec, Scenario, SinusoidSpec

IIWA = "package://drake_arm/iiwa14.urdf"
# The task of scenarios/iiwa14.yaml: one cosine per joint about a bent pose.
REFERENCE = dict(
    offset=[0.0, 0.5, 0.0, -1.2, 0.0, 0.6, 0.0],
    amplitude=[0.4, 0.3, 0.4, 0.3, 0.5, 0.4, 0.6],
    frequency=[0.5, 0.7, 0.6, 0.8, 0.9, 1.0, 1.1],
    phase=[math.pi / 2],
)
NMPC = NmpcSpec(
    horizon=10,
    dt=0.05,
    Q=[100.0] * 7 + [1.0] * 7,
    R=[1e-4],
    prediction_method="implicit_midpoint",
    backend="fast",
)
PID = PidSpec(
    kp=[800.0, 800.0, 400.0, 400.0, 100.0, 100.0, 10.0],
    ki=[50.0, 50.0, 25.0, 25.0, 5.0, 5.0, 1.0],
    kd=[60.0, 60.0, 30.0, 30.0, 3.0, 3.0, 0.1],
    dt=0.002,
)


def simulate(scenario: Scenario, jit: str) -> RunResult:
    """The scenario's closed loop; the NMPC on the fast backend built with ``jit`` (the
    Scenario API builds it with the default options), wired by BuildClosedLoop."""
    if scenario.controller.kind == "nmpc" and scenario.controller.backend == "fast":
        config, model = scenario.controller_config(), scenario.controller_model()
        backend = SqpBackend(config, model, options=SqpOptions(jit=jit))
        return SimulateClosedLoop(
            scenario, controller=NmpcController(config, model, backend=backend)
        )
    return SimulateClosedLoop(scenario)


def trace(result: RunResult) -> Trace:
    return Trace.FromRun(result, name=result.name)


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(description=__doc__)
    parser.add_argument("--backend", choices=BACKENDS, default=NMPC.backend, help="NMPC solver")
    parser.add_argument(
        "--jit", action="store_true", help="fast backend: compile its solver to C (~50 s)"
    )
    parser.add_argument("--duration", type=float, default=10.0, help="simulated s (default 10)")
    parser.add_argument("--out", type=Path, default=Path("out/iiwa_nmpc_vs_pid"))
    args = parser.parse_args(argv)
    if not (math.isfinite(args.duration) and args.duration > 0):
        parser.error(f"--duration {args.duration!r}: give a number of seconds > 0")
    reference, nmpc_spec = (
        SinusoidSpec(**REFERENCE),
        dataclasses.replace(NMPC, backend=args.backend),
    )
    scenarios = [
        Scenario(
            name="NMPC",
            model=IIWA,
            controller=nmpc_spec,
            reference=reference,
            duration=args.duration,
        ),
        Scenario(
            name="PID", model=IIWA, controller=PID, reference=reference, duration=args.duration
        ),
    ]
    results = []
    for scenario in scenarios:
        print(f"running {scenario.name} ({args.duration:g} s) ...", file=sys.stderr)
        results.append(simulate(scenario, jit="on" if args.jit else "auto"))

    args.out.mkdir(parents=True, exist_ok=True)
    records = [metrics.metrics_from_run(result) for result in results]
    metrics.write_metrics_json(args.out / "metrics.json", records)
    (args.out / "table.md").write_text(
        f"# KUKA iiwa14: NMPC vs PID, {args.duration:g} s\n\n" + metrics.table2_markdown(records)
    )
    robot = scenarios[0].plant_robot
    write_comparison_plots(args.out, [trace(result) for result in results], robot)
    WriteTraceReplayHtml(
        args.out / "replay.html", [trace(result) for result in results], robot=robot
    )
    WriteDiagramPicture(results[0].diagram, args.out / "diagram.svg")

    nmpc, pid = records
    print(
        f"{'joint':>13} | NMPC max |e| | PID max |e| (rad) "
        "| NMPC max |τ| | PID max |τ| / limit (N·m)"
    )
    for j, name in enumerate(robot.joint_names):
        print(
            f"{name:>13} | {nmpc['error']['max'][j]:12.2e} | {pid['error']['max'][j]:17.2e} | "
            f"{nmpc['torque_abs_max'][j]:12.2f} | {pid['torque_abs_max'][j]:11.2f} / "
            f"{nmpc['torque_limit'][j]:g}"
        )
    timing = nmpc["solve_time"]
    print(
        f"NMPC ({args.backend}{', JIT' if args.jit else ''}) solve time: mean "
        f"{1e3 * timing['mean']:.2f} ms, p99 {1e3 * timing['p99']:.2f} ms; "
        f"{nmpc['solver_failures']} failed solves"
    )
    print(f"wrote metrics.json, table.md, the plots, replay.html and the diagram into {args.out}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
