"""An arm from a URDF tracking sinusoids with the sampled PID, wired by hand with DiagramBuilder.

MultibodyPlant + SceneGraph (RobotModel.AddToBuilder) <- PidController (dt = 5 ms, saturated
at the URDF's effort limits) <- ReferenceSource, loggers for state, reference and torque,
MeshcatVisualizer recording into a self-contained replay.html; tracking_errors.png and
logs.npz next to it, a summary on stdout. The default gains are the 3-DOF arm's
(scenarios/three_link_arm_pid.yaml); for another --model give --kp/--ki/--kd (one number
for every joint, or one per joint). 5 s of the default arm take about 3 s.
"""

import argparse
import json
import sys
from pathlib import Path

import numpy as np
from matplotlib.figure import Figure  # drawn with Agg into a PNG: no window, no plt.show()
from pydrake.geometry import Meshcat, MeshcatVisualizer
from pydrake.systems.analysis import ApplySimulatorConfig, Simulator, SimulatorConfig
from pydrake.systems.framework import DiagramBuilder
from pydrake.systems.primitives import LogVectorOutput

from drake_arm.controllers.pid import PidConfig, PidController
from drake_arm.references import ReferenceSource, Sinusoid
from drake_arm.robot_model import LoadRobotModel, ModelError

KP, KI, KD = [150.0, 300.0, 100.0], [20.0, 50.0, 20.0], [10.0, 20.0, 5.0]  # per joint
DT = 0.005  # s, the PID's sampling period


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(description=__doc__)
    parser.add_argument("--model", default="package://drake_arm/three_link_arm.urdf")
    parser.add_argument("--kp", type=float, nargs="+", default=KP, help="N·m/rad")
    parser.add_argument("--ki", type=float, nargs="+", default=KI, help="N·m/(rad·s)")
    parser.add_argument("--kd", type=float, nargs="+", default=KD, help="N·m·s/rad")
    parser.add_argument("--duration", type=float, default=5.0, help="simulated s (default 5)")
    parser.add_argument("--out", type=Path, default=Path("out/arm_pid"))
    args = parser.parse_args(argv)
    try:
        robot = LoadRobotModel(args.model)
        limits = robot.limits  # the URDF's, ±π for a continuous joint
        if any(len(g) not in (1, robot.num_joints) for g in (args.kp, args.ki, args.kd)):
            raise ValueError(f"give 1 number or {robot.num_joints} to each of --kp, --ki, --kd")
        gains = [g[0] if len(g) == 1 else tuple(g) for g in (args.kp, args.ki, args.kd)]
        config = PidConfig(
            *gains,
            dt=DT,
            torque_limit=limits.effort,
            position_lower=limits.position_lower,
            position_upper=limits.position_upper,
            velocity_limit=limits.velocity,
        )
    except (ModelError, ValueError) as error:  # a bad model, or gains not one per joint
        print(f"arm_pid: error: {error}", file=sys.stderr)
        return 2
    n = robot.num_joints
    # One cosine per joint (phase π/2: it starts at rest) about a bent pose, a quarter of
    # the way from the middle of each joint's range to its upper limit.
    lower, upper = np.array(limits.position_lower), np.array(limits.position_upper)
    pose = (lower + upper) / 2 + (upper - lower) / 8
    amplitude = np.minimum(0.3, (upper - lower) / 16)
    reference = Sinusoid(pose, amplitude, 0.5 + 0.1 * np.arange(n), np.pi / 2)

    builder = DiagramBuilder()
    plant, scene_graph, arm = robot.AddToBuilder(builder)
    pid = builder.AddSystem(PidController(config))
    source = builder.AddSystem(ReferenceSource(reference))
    builder.Connect(source.get_output_port_desired_state(), pid.get_input_port_desired_state())
    builder.Connect(plant.get_state_output_port(arm), pid.get_input_port_estimated_state())
    builder.Connect(pid.get_output_port_control(), plant.get_actuation_input_port(arm))
    state_log = LogVectorOutput(plant.get_state_output_port(arm), builder, DT)
    reference_log = LogVectorOutput(source.get_output_port_desired_state(), builder, DT)
    torque_log = LogVectorOutput(pid.get_output_port_control(), builder, DT)
    meshcat = Meshcat()
    MeshcatVisualizer.AddToBuilder(builder, scene_graph, meshcat)
    diagram = builder.Build()

    simulator = Simulator(diagram)
    ApplySimulatorConfig(SimulatorConfig(accuracy=1e-6, max_step_size=0.01), simulator)
    context = simulator.get_mutable_context()
    q0, _, _ = reference.evaluate(0.0)  # cosines: the reference starts at rest, so does the arm
    plant.SetPositions(plant.GetMyMutableContextFromRoot(context), arm, q0)
    meshcat.StartRecording()
    simulator.AdvanceTo(args.duration)
    meshcat.StopRecording()
    meshcat.PublishRecording()

    args.out.mkdir(parents=True, exist_ok=True)
    (args.out / "replay.html").write_text(meshcat.StaticHtml(), encoding="utf-8")
    t = state_log.FindLog(context).sample_times()
    x = state_log.FindLog(context).data().T
    x_ref = reference_log.FindLog(context).data().T
    u = torque_log.FindLog(context).data().T  # row k: the torque held on [t_k-1, t_k)
    np.savez(args.out / "logs.npz", t=t, x=x, x_ref=x_ref, u=u)
    error = x[:, :n] - x_ref[:, :n]
    figure = Figure(figsize=(8, 1.6 * n + 1), layout="constrained")
    for i, axes in enumerate(figure.subplots(n, 1, sharex=True, squeeze=False)[:, 0]):
        axes.plot(t, error[:, i], color="tab:red")
        axes.set_ylabel(f"{robot.joint_names[i]} (rad)", fontsize=8)
    axes.set_xlabel("t (s)")
    figure.suptitle(f"PID (dt = {DT:g} s) tracking error θ − θ_ref, {robot.name}")
    figure.savefig(args.out / "tracking_errors.png", dpi=110)

    summary = {
        "joints": robot.joint_names,
        "max_error": np.abs(error).max(0).tolist(),
        "max_torque": np.abs(u).max(0).tolist(),
        "torque_limit": config.torque_limit,
    }
    (args.out / "summary.json").write_text(json.dumps(summary, indent=2))
    for joint, e, tau, limit in zip(*summary.values(), strict=True):
        print(f"{joint:>14}: max |e| = {e:.2e} rad, max |τ| = {tau:7.2f} / {limit:g} N·m")
    print(f"wrote replay.html, tracking_errors.png, logs.npz and summary.json into {args.out}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
