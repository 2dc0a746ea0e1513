"""Closed-loop tracking of the paper's PID presets on the Lagrangian arm.

Each preset of ``drake_arm.controllers.pid.PID_PRESETS`` runs at its own dt,
closed around ``TwoLinkArm()`` on the default ``Sinusoid()`` reference, from
rest at q_ref(0), for --duration seconds (paper-style 20 N·m limit, the
preset's anti-windup). Prints per joint the mean / p50 / p99 / max / RMS of
|θ − θ_ref| (sampled every 1 ms), max |τ| and the fraction of samples in
saturation. It then runs Table 1's Kp = 500 at dt = 0.1 s, which does not
hold the arm: a run is stopped and reported as diverged as soon as the state
leaves |θ_i| <= π or stops being finite. Each run also prints the spectral
radius of the sampled PID on the arm linearized upright (ZOH at dt, no
saturation): above 1 the sampled loop is unstable near θ = 0.

Run from the repository root: ``python benchmarks/pid_presets.py`` (with the
package installed, or ``PYTHONPATH=.``).
"""

from __future__ import annotations

import argparse
import dataclasses
import math
import sys

import numpy as np
from pydrake.systems.analysis import DiscreteTimeApproximation, Simulator
from pydrake.systems.framework import DiagramBuilder, EventStatus
from pydrake.systems.primitives import Linearize, LogVectorOutput

from drake_arm import TwoLinkArm
from drake_arm.controllers.pid import PID_PRESETS, PidConfig, PidController, pid_preset
from drake_arm.references import JointReference, ReferenceSource, Sinusoid

ERROR_SAMPLE_PERIOD = 1e-3  # s, grid on which |θ − θ_ref| is measured


@dataclasses.dataclass
class PidRun:
    """What one closed-loop run measured."""

    config: PidConfig
    duration: float  # s, requested
    end_time: float  # s, reached
    diverged: str  # "" if the run held the arm, else why and when it stopped
    abs_error: np.ndarray  # (n, 2) |θ − θ_ref| on the 1 ms grid, rad
    torque: np.ndarray  # (m, 2) held torques, one row per sample, N·m
    saturated: np.ndarray  # (m, 2) saturation flags, one row per sample


def simulate_pid(
    config: PidConfig, *, reference: JointReference, duration: float, angle_limit: float = math.pi
) -> PidRun:
    """Close ``config``'s PID around the arm on ``reference`` and run for ``duration`` s."""
    builder = DiagramBuilder()
    arm = builder.AddSystem(TwoLinkArm())
    pid = builder.AddSystem(PidController(config))
    source = builder.AddSystem(ReferenceSource(reference))
    builder.Connect(arm.get_output_port_state(), pid.get_input_port_estimated_state())
    builder.Connect(source.get_output_port_desired_state(), pid.get_input_port_desired_state())
    builder.Connect(pid.get_output_port_control(), arm.get_input_port_torque())
    state_log = LogVectorOutput(arm.get_output_port_state(), builder, ERROR_SAMPLE_PERIOD)
    ref_log = LogVectorOutput(source.get_output_port_desired_state(), builder, ERROR_SAMPLE_PERIOD)
    # A publish at k·dt sees the torque held since sample k − 1: Drake handles
    # publishes at the end of a step, before the next step's discrete update.
    torque_log = LogVectorOutput(pid.get_output_port_control(), builder, config.dt)
    saturated_log = LogVectorOutput(pid.get_output_port_saturated(), builder, config.dt)
    diagram = builder.Build()

    simulator = Simulator(diagram)
    context = simulator.get_mutable_context()
    q0, _, _ = reference.evaluate(0.0)
    arm.GetMyMutableContextFromRoot(context).SetContinuousState(np.concatenate([q0, [0, 0]]))
    simulator.get_mutable_integrator().set_target_accuracy(1e-6)

    def monitor(root_context):
        x = arm.get_output_port_state().Eval(arm.GetMyContextFromRoot(root_context))
        if not np.all(np.isfinite(x)):
            return EventStatus.ReachedTermination(diagram, f"state not finite: {x}")
        if np.max(np.abs(x[:2])) > angle_limit:
            return EventStatus.ReachedTermination(
                diagram, f"left |θ| <= {angle_limit:.4g} rad: θ = {np.round(x[:2], 3)}"
            )
        return EventStatus.Succeeded()

    simulator.set_monitor(monitor)
    diverged = ""
    try:
        status = simulator.AdvanceTo(duration)
        if status.reason() == status.ReturnReason.kReachedTerminationCondition:
            diverged = f"{status.message()} at t = {context.get_time():.3f} s"
    except RuntimeError as err:  # e.g. the integrator giving up on a blown-up state
        diverged = f"simulation failed at t = {context.get_time():.3f} s: {err}"

    def data(log):
        return log.FindLog(context).data().T

    x, x_ref = data(state_log), data(ref_log)
    n = min(len(x), len(x_ref))
    # Drop the publish at t = 0 (before the first sample): row k is sample k − 1.
    return PidRun(
        config=config,
        duration=duration,
        end_time=context.get_time(),
        diverged=diverged,
        abs_error=np.abs(x[:n, :2] - x_ref[:n, :2]),
        torque=data(torque_log)[1:],
        saturated=data(saturated_log)[1:],
    )


def linearized_spectral_radius(config: PidConfig) -> float:
    """Spectral radius of the sampled PID closed around the arm linearized upright."""
    arm = TwoLinkArm()
    context = arm.CreateDefaultContext()
    arm.get_input_port_torque().FixValue(context, [0.0, 0.0])  # G(0) = 0: an equilibrium
    plant = DiscreteTimeApproximation(Linearize(arm, context), config.dt)  # zero-order hold
    kp, ki, kd = (np.diag(gain) for gain in (config.kp, config.ki, config.kd))
    # z = [θ, θ̇, I] with θ_ref = 0: u = −Kp θ − Kd θ̇ + Ki I, I⁺ = I − θ·dt.
    closed = np.zeros((6, 6))
    closed[:4, :4] = plant.A()
    closed[:4, :] += plant.B() @ np.hstack([-kp, -kd, ki])
    closed[4:, :2] = -config.dt * np.eye(2)
    closed[4:, 4:] = np.eye(2)
    return float(max(abs(np.linalg.eigvals(closed))))


def format_run(label: str, run: PidRun) -> str:
    """One block of text: error statistics per joint, torque and saturation."""
    c = run.config
    lines = [
        f"{label}: Kp={c.kp} Ki={c.ki} Kd={c.kd} dt={c.dt:g} s, "
        f"limit {c.torque_limit[0]:g} N·m, anti_windup={c.anti_windup}; linearized "
        f"spectral radius {linearized_spectral_radius(c):.4g}"
    ]
    if run.diverged:
        lines.append(f"  DIVERGED: {run.diverged}")
    e = run.abs_error
    for joint in range(2):
        ej = e[:, joint]
        lines.append(
            f"  joint {joint + 1} |θ−θ_ref| rad: mean {ej.mean():.4f}  p50 "
            f"{np.percentile(ej, 50):.4f}  p99 {np.percentile(ej, 99):.4f}  max "
            f"{ej.max():.4f}  RMS {math.sqrt(np.mean(ej**2)):.4f}"
        )
    if len(run.torque):
        max_torque = np.max(np.abs(run.torque), axis=0)
        fraction = run.saturated.mean(axis=0)
        any_fraction = np.any(run.saturated > 0.5, axis=1).mean()
        lines.append(
            f"  max |τ| N·m: {max_torque[0]:.2f}, {max_torque[1]:.2f};  saturated samples: "
            f"joint 1 {fraction[0]:.1%}, joint 2 {fraction[1]:.1%}, either {any_fraction:.1%}"
            f"  ({len(run.torque)} samples over {run.end_time:.2f} s)"
        )
    return "\n".join(lines)


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(description=__doc__)
    parser.add_argument("--duration", type=float, default=20.0, help="simulated seconds")
    parser.add_argument(
        "--anti-windup",
        choices=("preset", "clamp", "none"),
        default="preset",
        help="override the presets' anti-windup mode",
    )
    args = parser.parse_args(argv)
    reference = Sinusoid()
    changes = {} if args.anti_windup == "preset" else {"anti_windup": args.anti_windup}
    print(f"reference: {reference}; start at rest at q_ref(0); {args.duration:g} s\n")
    for name in PID_PRESETS:
        config = pid_preset(name, **changes)
        print(format_run(name, simulate_pid(config, reference=reference, duration=args.duration)))
    for mode in ("none", "clamp"):
        config = pid_preset("table1", dt=0.1, anti_windup=mode)
        run = simulate_pid(config, reference=reference, duration=args.duration)
        print(format_run("table1 gains at dt=0.1 (Kp=500)", run))
    return 0


if __name__ == "__main__":
    sys.exit(main())
