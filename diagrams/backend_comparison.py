"""Backend comparison: the same NMPC solved by CasADi/IPOPT, the fast SQP and Drake.

Runs the default scenario with each NMPC backend ("casadi": IPOPT; "fast":
CasADi's SQP with its IPOPT fallback; "drake": MathematicalProgram with
SNOPT), prints the tracking errors, the solve time (mean, p50, p99, max), its
ratio to IPOPT's in the same run, and how far each torque sequence is from
IPOPT's; writes backend_comparison.json and .md into --out.
"""

import argparse
import json
import sys
from pathlib import Path

import numpy as np

from drake_arm.diagram import SimulateClosedLoop
from drake_arm.metrics import metrics_from_run
from drake_arm.scenario import NmpcSpec, Scenario

BACKENDS = ("casadi", "fast", "drake")  # every NMPC backend, in the order printed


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
    reference_u = results["casadi"].u[:count]
    gaps = {b: float(np.max(np.abs(r.u[:count] - reference_u))) for b, r in results.items()}
    ipopt_mean = rows[0]["solve_time"]["mean"]
    lines = [
        "| backend | J1 mean | J1 max | J2 mean | J2 max (rad) | solve mean | p50 | p99 | max (s) "
        "| mean / IPOPT's | failures | max \\|u − u_casadi\\| (N·m) |",
        "| --- " * 12 + "|",
    ]
    for row in rows:
        e, s = row["error"], row["solve_time"]
        lines.append(
            f"| {row['backend']} | {e['mean'][0]:.5f} | {e['max'][0]:.5f} | {e['mean'][1]:.5f} "
            f"| {e['max'][1]:.5f} | {s['mean']:.2e} | {s['p50']:.2e} | {s['p99']:.2e} "
            f"| {s['max']:.2e} | {s['mean'] / ipopt_mean:.2f} | {row['solver_failures']} "
            f"| {gaps[row['backend']]:.2g} |"
        )
    table = "\n".join(lines) + "\n"
    print(table)
    args.out.mkdir(parents=True, exist_ok=True)
    document = {"runs": rows, "torque_difference_to_casadi": gaps}
    (args.out / "backend_comparison.json").write_text(json.dumps(document, indent=2) + "\n")
    (args.out / "backend_comparison.md").write_text(
        f"# Backend comparison, dt = {args.dt:g} s, {args.duration:g} s\n\n" + table
    )
    return 0


if __name__ == "__main__":
    sys.exit(main())
