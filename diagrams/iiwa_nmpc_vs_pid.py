"""The 7-DOF KUKA iiwa14: NMPC against PID on one sinusoid per joint, each loop wired by hand.

The settings are those of scenarios/iiwa14.yaml (NMPC: N = 10, dt = h = 0.05 s, implicit
midpoint prediction, fast SQP backend) and scenarios/iiwa14_pid.yaml (PID at dt = 2 ms),
written here as Scenario objects; each closed loop is built with DiagramBuilder (so that the
fast backend's SqpOptions can be chosen, which the Scenario API cannot). Writes into --out:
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
import time
from pathlib import Path

from pydrake.systems.analysis import ApplySimulatorConfig, Simulator
from pydrake.systems.framework import DiagramBuilder
from pydrake.systems.primitives import LogVectorOutput

from drake_arm import metrics
from drake_arm.controllers.fast_backend import SqpBackend, SqpOptions
from drake_arm.controllers.nmpc import STAT_NAMES, TIMING_NAMES, NmpcController
from drake_arm.controllers.ocp import BACKENDS
from drake_arm.controllers.pid import PidController
from drake_arm.diagram import RunResult, pid_stat_names
from drake_arm.plotting import Trace, write_comparison_plots
from drake_arm.references import ReferenceSource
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
    """Build the scenario's closed loop by hand, run it, return its logs aligned per sample."""
    config, n = scenario.controller_config(), scenario.num_joints
    builder = DiagramBuilder()
    plant, _, arm = scenario.plant_robot.AddToBuilder(builder)
    reference = scenario.joint_reference()
    if scenario.controller.kind == "nmpc":
        model = scenario.controller_model()
        backend = (
            SqpBackend(config, model, options=SqpOptions(jit=jit))
            if config.backend == "fast"
            else None  # the NmpcController builds config.backend itself
        )
        controller = builder.AddSystem(NmpcController(config, model, backend=backend))
        source = builder.AddSystem(
            ReferenceSource(reference, horizon_steps=config.horizon, step=config.h)
        )
        builder.Connect(
            source.get_output_port_preview(), controller.get_input_port_reference_preview()
        )
        statistics, names = controller.get_output_port_solver_statistics(), STAT_NAMES
    else:
        controller = builder.AddSystem(PidController(config))
        source = builder.AddSystem(ReferenceSource(reference))
        builder.Connect(
            source.get_output_port_desired_state(), controller.get_input_port_desired_state()
        )
        statistics, names = controller.get_output_port_saturated(), pid_stat_names(n)
    builder.Connect(plant.get_state_output_port(arm), controller.get_input_port_estimated_state())
    builder.Connect(controller.get_output_port_control(), plant.get_actuation_input_port(arm))
    ports = (
        plant.get_state_output_port(arm),
        source.get_output_port_desired_state(),
        controller.get_output_port_control(),
        statistics,
    )
    loggers = [LogVectorOutput(port, builder, config.dt) for port in ports]
    diagram = builder.Build()
    simulator = Simulator(diagram)
    ApplySimulatorConfig(scenario.simulator.to_config(), simulator)
    context = simulator.get_mutable_context()
    plant.SetPositionsAndVelocities(plant.GetMyMutableContextFromRoot(context), scenario.x0)
    start = time.perf_counter()
    simulator.AdvanceTo(scenario.duration)
    wall_time = time.perf_counter() - start
    logs = [logger.FindLog(context) for logger in loggers]
    # A logger publishes before the controller's update at the same time: the torque (and
    # statistics) logged at t_k+1 are those computed at t_k. Shift them back by one sample.
    count = logs[0].num_samples() - 1
    x, x_ref, u, stats = (
        log.data().T[shift : shift + count] for log, shift in zip(logs, (0, 0, 1, 1), strict=True)
    )
    return RunResult(
        scenario=scenario,
        t=logs[0].sample_times()[:count],
        x=x,
        x_ref=x_ref,
        u=u,
        stats=stats,
        stat_names=tuple(names),
        wall_time=wall_time,
        final_time=float(context.get_time()),
        stopped_reason=None,
        diagram=diagram,
        # The NMPC's wall-clock times are kept out of the Context, in its TimingRecord.
        **(
            dict(timing=controller.timing_record.array()[:count, 1:], timing_names=TIMING_NAMES)
            if scenario.controller.kind == "nmpc"
            else {}
        ),
    )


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
