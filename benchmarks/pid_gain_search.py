"""Is there a decentralised PID at dt = 0.1 s that holds the arm on the default sinusoid?

Grid over per-joint Kp and Kd (Ki = (5, 2), "clamp" anti-windup, 20 N·m
limit): keep the gain sets whose sampled PD loop, linearised upright, has
spectral radius < 0.95, simulate a seeded random sample of them for 10 s on
``Sinusoid()`` from rest, and print how many hold the arm (|θ| ≤ π) and the
best ones. README, "Results", quotes this run.
"""

import argparse
import itertools
import sys
from pathlib import Path

import numpy as np
from pydrake.systems.analysis import DiscreteTimeApproximation
from pydrake.systems.primitives import Linearize

sys.path.insert(0, str(Path(__file__).resolve().parent))
from pid_presets import simulate_pid  # noqa: E402  (the sibling benchmark's loop)

from drake_arm import TwoLinkArm  # noqa: E402
from drake_arm.controllers.pid import PidConfig  # noqa: E402
from drake_arm.references import Sinusoid  # noqa: E402


def stable_pd_gains(dt: float, radius: float):
    """(ρ, Kp, Kd) for grid gains whose sampled PD loop about upright has ρ < radius."""
    arm = TwoLinkArm()
    context = arm.CreateDefaultContext()
    arm.get_input_port_torque().FixValue(context, [0.0, 0.0])
    plant = DiscreteTimeApproximation(Linearize(arm, context), dt)
    A, B = plant.A(), plant.B()
    found = []
    grid = itertools.product(
        np.arange(35, 120, 5), np.arange(5, 60, 5), np.arange(2, 30, 2), np.arange(0.5, 10, 1.0)
    )
    for kp1, kp2, kd1, kd2 in grid:
        K = np.hstack([np.diag([kp1, kp2]), np.diag([kd1, kd2])])
        rho = max(abs(np.linalg.eigvals(A - B @ K)))
        if rho < radius:
            found.append((rho, (float(kp1), float(kp2)), (float(kd1), float(kd2))))
    return found


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__)
    parser.add_argument("--samples", type=int, default=300, help="gain sets to simulate")
    parser.add_argument("--duration", type=float, default=10.0, help="s per simulation")
    args = parser.parse_args()
    dt = 0.1
    candidates = stable_pd_gains(dt, 0.95)
    rng = np.random.default_rng(0)
    picks = rng.choice(len(candidates), size=min(args.samples, len(candidates)), replace=False)
    held = []
    for i in picks:
        rho, kp, kd = candidates[i]
        config = PidConfig(kp=kp, ki=(5.0, 2.0), kd=kd, dt=dt, anti_windup="clamp")
        run = simulate_pid(config, reference=Sinusoid(), duration=args.duration)
        if not run.diverged:
            held.append((run.abs_error.mean(axis=0).sum(), rho, kp, kd))
    print(
        f"dt = {dt} s: {len(candidates)} linearly stable PD gain sets (ρ < 0.95); "
        f"simulated {len(picks)}; {len(held)} held the arm for {args.duration:g} s"
    )
    for total, rho, kp, kd in sorted(held)[:10]:
        print(f"  Kp={kp} Kd={kd} ρ={rho:.3f}: mean |e| summed over joints {total:.4f} rad")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
