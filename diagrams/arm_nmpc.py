"""An arm from a URDF tracking sinusoids with the NMPC, wired by hand with Drake's DiagramBuilder.

MultibodyPlant + SceneGraph (RobotModel.AddToBuilder) <- NmpcController <- ReferenceSource,
loggers for state, reference and torque, MeshcatVisualizer recording into a self-contained
replay.html; tracking_errors.png and logs.npz next to it, a summary on stdout. Any fixed-base,
fully actuated arm (--model FILE.urdf; joint limits from the URDF). The default 3-DOF arm runs
5 s in about 5 s with --backend casadi; "fast" is the SQP (2-5x faster per step; it compiles
its solver only for arms of at most 2 joints), "drake" is SNOPT (slowest per step).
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

from drake_arm.controllers.nmpc import NmpcController
from drake_arm.controllers.ocp import BACKENDS, nmpc_config_for
from drake_arm.references import ReferenceSource, Sinusoid
from drake_arm.robot_model import LoadRobotModel, ModelError

BACKEND = "casadi"  # the NMPC's solver: "casadi" (IPOPT), "fast" (SQP, JIT) or "drake" (SNOPT)


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(description=__doc__)
    parser.add_argument("--model", default="package://drake_arm/three_link_arm.urdf")
    parser.add_argument("--backend", choices=BACKENDS, default=BACKEND)
    parser.add_argument("--duration", type=float, default=5.0, help="simulated s (default 5)")
    parser.add_argument("--out", type=Path, default=Path("out/arm_nmpc"))
    args = parser.parse_args(argv)
    try:
        robot = LoadRobotModel(args.model)
        model = robot.arm_model()  # the controller's CasADi model, generated from the parse
        limits = model.limits
    except ModelError as error:
        print(f"arm_nmpc: error: {error}", file=sys.stderr)
        return 2
    n = robot.num_joints
    # One cosine per joint (phase π/2: it starts at rest) about a bent pose, a quarter of
    # the way from the middle of each joint's range to its upper limit.
    lower, upper = np.array(limits.position_lower), np.array(limits.position_upper)
    pose = (lower + upper) / 2 + (upper - lower) / 8
    amplitude = np.minimum(0.3, (upper - lower) / 16)
    reference = Sinusoid(pose, amplitude, 0.5 + 0.1 * np.arange(n), np.pi / 2)
    # Stiff joint damping (e.g. the iiwa's) needs the A-stable implicit midpoint rule.
    method = "rk4" if model.damping_rate(pose) * 0.05 < 1.0 else "implicit_midpoint"
    config = nmpc_config_for(
        model,
        Q=[100.0] * n + [1.0] * n,
        R=[1e-3] * n,
        horizon=10,
        dt=0.05,
        prediction_method=method,
        terminal_pose=pose,
        backend=args.backend,
    )

    builder = DiagramBuilder()
    plant, scene_graph, arm = robot.AddToBuilder(builder)
    nmpc = builder.AddSystem(NmpcController(config, model))
    source = builder.AddSystem(
        ReferenceSource(reference, horizon_steps=config.horizon, step=config.h)
    )
    builder.Connect(source.get_output_port_preview(), nmpc.get_input_port_reference_preview())
    builder.Connect(plant.get_state_output_port(arm), nmpc.get_input_port_estimated_state())
    builder.Connect(nmpc.get_output_port_control(), plant.get_actuation_input_port(arm))
    state_log = LogVectorOutput(plant.get_state_output_port(arm), builder, config.dt)
    reference_log = LogVectorOutput(source.get_output_port_desired_state(), builder, config.dt)
    torque_log = LogVectorOutput(nmpc.get_output_port_control(), builder, config.dt)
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
        axes.plot(t, error[:, i])
        axes.set_ylabel(f"{robot.joint_names[i]} (rad)", fontsize=8)
    axes.set_xlabel("t (s)")
    figure.suptitle(f"NMPC ({config.backend}) tracking error θ − θ_ref, {robot.name}")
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
