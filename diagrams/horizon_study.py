"""Horizon study (the paper's Sect. 4.3.2): NMPC tracking RMS error and solve time per N.

Runs the default reference with the NMPC at N in {3, 5, 8, 10} (dt = h = 0.1 s
unless told otherwise), prints per N the RMS error of each joint, the mean,
p50, p99 and max solve time, and writes horizon_study.json and .md into --out.
"""

import argparse
import json
import sys
from pathlib import Path

from drake_arm.controllers.ocp import BACKENDS
from drake_arm.diagram import SimulateClosedLoop
from drake_arm.metrics import metrics_from_run
from drake_arm.scenario import NmpcSpec, Scenario


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(description=__doc__)
    parser.add_argument("--horizons", type=int, nargs="+", default=[3, 5, 8, 10])
    parser.add_argument("--duration", type=float, default=50.0, help="s per run (default 50)")
    parser.add_argument("--dt", type=float, default=0.1, help="control period, s")
    parser.add_argument("--prediction-step", type=float, default=0.1, help="h, s")
    parser.add_argument("--backend", choices=BACKENDS, default="casadi")
    parser.add_argument("--out", type=Path, default=Path("out/horizon_study"))
    args = parser.parse_args(argv)

    rows = []
    for horizon in args.horizons:
        spec = NmpcSpec(
            horizon=horizon, dt=args.dt, prediction_step=args.prediction_step, backend=args.backend
        )
        scenario = Scenario(name=f"nmpc_N{horizon}", controller=spec, duration=args.duration)
        record = metrics_from_run(SimulateClosedLoop(scenario))
        rows.append({"horizon": horizon, **record})
        print(f"N = {horizon:2d} done", file=sys.stderr)

    base = next((row for row in rows if row["horizon"] == 5), rows[0])
    lines = [
        "| N | J1 RMS (rad) | J2 RMS (rad) | solve mean (s) | p50 | p99 | max | solve mean / N=5 |",
        "| --- " * 8 + "|",
    ]
    for row in rows:
        rms, timing = row["error"]["rms"], row["solve_time"]
        ratio = timing["mean"] / base["solve_time"]["mean"]
        lines.append(
            f"| {row['horizon']} | {rms[0]:.5f} | {rms[1]:.5f} | {timing['mean']:.4f} "
            f"| {timing['p50']:.4f} | {timing['p99']:.4f} | {timing['max']:.4f} | {ratio:.2f} |"
        )
    table = "\n".join(lines) + "\n"
    print(table)
    args.out.mkdir(parents=True, exist_ok=True)
    (args.out / "horizon_study.json").write_text(json.dumps({"runs": rows}, indent=2) + "\n")
    (args.out / "horizon_study.md").write_text(
        f"# Horizon study, dt = {args.dt:g} s, h = {args.prediction_step:g} s, "
        f"{args.duration:g} s per run\n\n" + table
    )
    return 0


if __name__ == "__main__":
    sys.exit(main())
