"""Energy drift of the two Coriolis variants with τ = 0 (README, "Energy drift").

From 20 random states (|θ| ≤ π, |θ̇| ≤ 2 rad/s, fixed seed) the Lagrangian arm
is integrated for 10 s by Drake's RK5 at accuracy 1e-12; the relative change
of T + V (scaled by max(|E0|, 1 J)) is printed per variant.
"""

import argparse

import numpy as np
from pydrake.systems.analysis import ResetIntegratorFromFlags, Simulator

from drake_arm import TwoLinkArm
from drake_arm import dynamics as d


def energy_drift(coriolis: str, x0: np.ndarray, duration: float, accuracy: float) -> float:
    """Relative change of T + V over ``duration`` from ``x0`` with zero torque."""
    arm = TwoLinkArm(coriolis=coriolis)
    simulator = Simulator(arm)
    context = simulator.get_mutable_context()
    arm.get_input_port_torque().FixValue(context, [0.0, 0.0])
    context.SetContinuousState(x0)
    ResetIntegratorFromFlags(simulator, "runge_kutta5", 0.01).set_target_accuracy(accuracy)

    def energy():
        x = context.get_continuous_state_vector().CopyToVector()
        return d.kinetic_energy(x) + d.potential_energy(x)

    e0 = energy()
    simulator.AdvanceTo(duration)
    return abs(energy() - e0) / max(abs(e0), 1.0)


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__)
    parser.add_argument("--duration", type=float, default=10.0, help="seconds (default 10)")
    parser.add_argument("--states", type=int, default=20, help="initial states (default 20)")
    args = parser.parse_args()
    rng = np.random.default_rng(20261214)
    lo = np.array([-np.pi, -np.pi, -2.0, -2.0])
    states = rng.uniform(lo, -lo, size=(args.states, 4))
    print("| variant | median | max | min |")
    print("| --- | --- | --- | --- |")
    for coriolis in d.CORIOLIS_VARIANTS:
        drifts = np.array([energy_drift(coriolis, x0, args.duration, 1e-12) for x0 in states])
        print(
            f"| `{coriolis}` | {np.median(drifts):.2e} | {drifts.max():.2e} | {drifts.min():.2e} |"
        )
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
