"""Backend comparison: the same NMPC solved by CasADi/IPOPT and by Drake's MathematicalProgram.

Runs the default scenario with each backend, prints the tracking errors, the
solve time (mean, p50, p99, max) and how far apart the two torque sequences
are, and writes backend_comparison.json and .md into --out.
"""

import argparse
import json
import sys
from pathlib import Path

import numpy as np

from drake_arm.diagram import SimulateClosedLoop
from drake_arm.metrics import metrics_from_run
from drake_arm.scenario import NmpcSpec, Scenario

BACKENDS = ("casadi", "drake")


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(description=__doc__)
    parser.add_argument("--duration", type=float, default=10.0, help="s per run (default 10)")
    parser.add_argument("--dt", type=float, default=0.1, help="control period, s")
    parser.add_argument("--out", type=Path, default=Path("out/backend_comparison"))
    args = parser.parse_args(argv)

    results, rows = {}, []
    for backend in BACKENDS:
        spec = NmpcSpec(dt=args.dt, prediction_step=0.1, backend=backend)
        scenario = Scenario(name=f"nmpc_{backend}", controller=spec, duration=args.duration)
        results[backend] = SimulateClosedLoop(scenario)
        rows.append(metrics_from_run(results[backend]))
        print(f"{backend} done", file=sys.stderr)

    count = min(len(r.u) for r in results.values())
    gap = float(np.max(np.abs(results["casadi"].u[:count] - results["drake"].u[:count])))
    lines = [
        "| backend | J1 mean | J1 max | J2 mean | J2 max (rad) | solve mean | p50 | p99 | max (s) "
        "| failures |",
        "| --- " * 10 + "|",
    ]
    for row in rows:
        e, s = row["error"], row["solve_time"]
        lines.append(
            f"| {row['backend']} | {e['mean'][0]:.5f} | {e['max'][0]:.5f} | {e['mean'][1]:.5f} "
            f"| {e['max'][1]:.5f} | {s['mean']:.4f} | {s['p50']:.4f} | {s['p99']:.4f} "
            f"| {s['max']:.4f} | {row['solver_failures']} |"
        )
    table = "\n".join(lines) + f"\n\nmax |u_casadi − u_drake| = {gap:.3g} N·m\n"
    print(table)
    args.out.mkdir(parents=True, exist_ok=True)
    document = {"runs": rows, "torque_max_difference": gap}
    (args.out / "backend_comparison.json").write_text(json.dumps(document, indent=2) + "\n")
    (args.out / "backend_comparison.md").write_text(
        f"# Backend comparison, dt = {args.dt:g} s, {args.duration:g} s\n\n" + table
    )
    return 0


if __name__ == "__main__":
    sys.exit(main())
