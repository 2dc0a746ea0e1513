"""The least tracking error any controller within the torque limits can reach on the
paper's arm (the default sinusoid, from rest), with its forearm's end mass M2 known
exactly: one optimal control problem over the whole run with the future known (see
drake_arm/studies/tracking_bound.py). Prints, per M2, that floor's RMS and max error per
joint in mrad.
"""

import argparse
import sys

from drake_arm.arm_model import EquationsArmModel
from drake_arm.controllers.ocp import nmpc_preset
from drake_arm.params import ArmParams
from drake_arm.scenario import default_reference
from drake_arm.studies.tracking_bound import best_tracking


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(description=__doc__)
    parser.add_argument(
        "--m2", type=float, nargs="+", default=[1.0, 1.5], help="kg (default 1 1.5)"
    )
    parser.add_argument("--duration", type=float, default=10.0, help="s (default 10)")
    parser.add_argument("--h", type=float, default=0.01, help="s, the torque's hold (default 0.01)")
    args = parser.parse_args(argv)
    config = nmpc_preset("table2_dt0.01")
    reference = default_reference().to_reference(2)
    models = []
    for m2 in args.m2:  # every value checked before the first solve, by ArmParams' bounds
        try:
            models.append(EquationsArmModel(ArmParams(M2=m2)))
        except ValueError as error:
            parser.error(f"--m2 {m2!r}: {error}")
    print("| M2 (kg) | floor RMS θ1 / θ2 (mrad) | max θ1 / θ2 (mrad) | IPOPT | solve (s) |")
    print("| --- | --- | --- | --- | --- |")
    for m2, model in zip(args.m2, models, strict=True):
        bound = best_tracking(model, reference, config, duration=args.duration, h=args.h)
        rms = " / ".join(f"{1e3 * v:.2f}" for v in bound.rms)
        peak = " / ".join(f"{1e3 * v:.2f}" for v in bound.max)
        print(f"| {m2:g} | {rms} | {peak} | {bound.status} | {bound.solve_time:.1f} |")
    return 0


if __name__ == "__main__":
    sys.exit(main())
