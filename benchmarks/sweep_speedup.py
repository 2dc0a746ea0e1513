"""Sweep speed-up: 200 closed loops of 2 s as a plain loop, and as `drake-arm sweep` on an
embedded Dask cluster of 1 and of 2 worker processes, in one process run after another.

The runs: the default scenario's NMPC (N = 5, dt = h = 0.1 s, IPOPT) with measurement noise,
Q's first entry over 20 values x 10 noise seeds, 2 s each. Prints, per way of running, the
wall time (the sweep's includes starting its cluster and writing results.jsonl, csv and
plots), runs per second, the per-run time measured inside the run (mean, p50, p99, max), the
speed-up of 2 workers over 1, and the per-run overhead of the 1-worker sweep over the plain
loop; and the machine's load average (os.getloadavg) before and after, since other jobs on
the machine change every number. The sweep's results are checked to equal the loop's
(but for the wall-clock entries).

With ``--interrupts K`` it also measures how fast Ctrl-C stops ``drake-arm sweep``: K times
it starts the CLI on the same sweep in its own process group, sends SIGINT to the whole group
(as a terminal does) once the first run is recorded, and times the exit (status 130).

    python benchmarks/sweep_speedup.py [--runs 200] [--duration 2] [--workers 1 2]
                                       [--interrupts 10]
"""

import argparse
import os
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

from drake_arm.diagram import SimulateClosedLoop
from drake_arm.metrics import metrics_from_run
from drake_arm.sweep import parse_sweep, run_sweep

WALL_CLOCK = ("wall_time", "solve_time")


def sweep_data(runs: int, duration: float) -> dict:
    seeds = 10 if runs % 10 == 0 else 1
    values = np.geomspace(10.0, 1000.0, runs // seeds).round(6).tolist()
    return {
        "scenario": {"duration": duration, "faults": {"noise_std": [0.002, 0.002, 0.02, 0.02]}},
        "grid": {"controller.Q.1": values},
        **({"seeds": seeds} if seeds > 1 else {}),
    }


def stats(values) -> str:
    values = np.asarray(values, dtype=float)
    return (
        f"mean {1e3 * values.mean():7.1f}  p50 {1e3 * np.percentile(values, 50):7.1f}  "
        f"p99 {1e3 * np.percentile(values, 99):7.1f}  max {1e3 * values.max():7.1f} ms"
    )


def strip(record: dict) -> dict:
    return {key: value for key, value in record.items() if key not in WALL_CLOCK}


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--runs", type=int, default=200)
    parser.add_argument("--duration", type=float, default=2.0, help="s per run")
    parser.add_argument("--workers", type=int, nargs="+", default=[1, 2])
    parser.add_argument("--interrupts", type=int, default=0, help="Ctrl-C latency tries")
    args = parser.parse_args(argv)
    load_before = os.getloadavg()
    start = time.perf_counter()
    sweep = parse_sweep(sweep_data(args.runs, args.duration))
    validate = time.perf_counter() - start
    print(
        f"{len(sweep.runs)} runs of {args.duration:g} s; expanded and validated on the driver "
        f"in {validate:.2f} s ({1e3 * validate / len(sweep.runs):.1f} ms per run); "
        f"{os.cpu_count()} cores"
    )

    import json

    loop_times, loop_records = [], []
    start = time.perf_counter()
    for run in sweep.runs:
        t = time.perf_counter()
        record = metrics_from_run(SimulateClosedLoop(run.scenario))
        loop_times.append(time.perf_counter() - t)
        loop_records.append(json.loads(json.dumps(record)))
    loop_wall = time.perf_counter() - start
    rows = [("plain loop", loop_wall, loop_times)]

    walls = {}
    with tempfile.TemporaryDirectory() as folder:
        for workers in args.workers:
            out = Path(folder) / f"w{workers}"
            start = time.perf_counter()
            summary = run_sweep(sweep, out, workers=workers, progress=False)
            walls[workers] = time.perf_counter() - start
            assert summary.count("ok") == len(sweep.runs), "a run failed"
            for record, reference in zip(summary.records, loop_records, strict=True):
                assert strip(record["metrics"]) == strip(reference), "differs from the loop"
            elapsed = [record["elapsed"] for record in summary.records]
            rows.append((f"sweep, {workers} worker(s)", walls[workers], elapsed))
    load_after = os.getloadavg()

    print(f"{'':22s} {'wall (s)':>9s} {'runs/s':>7s}   per run, measured inside the run")
    for label, wall, times in rows:
        print(f"{label:22s} {wall:9.2f} {len(times) / wall:7.1f}   {stats(times)}")
    if 1 in walls:
        overhead = (walls[1] - loop_wall) / len(sweep.runs)
        print(
            f"per-run overhead of the 1-worker sweep over the plain loop: {1e3 * overhead:.1f} ms "
            f"(cluster start, transfer, results written; ratio {walls[1] / loop_wall:.2f}x)"
        )
    if 1 in walls and 2 in walls:
        print(f"speed-up, 2 workers over 1: {walls[1] / walls[2]:.2f}x")
        print(f"speed-up, 2 workers over the plain loop: {loop_wall / walls[2]:.2f}x")
    print(
        "load average (1, 5, 15 min) before: "
        + ", ".join(f"{v:.2f}" for v in load_before)
        + "; after: "
        + ", ".join(f"{v:.2f}" for v in load_after)
        + f" (on {os.cpu_count()} cores; an idle machine is near 0)"
    )
    print("results equal the plain loop's (but for wall-clock entries): yes")
    if args.interrupts:
        latencies = interrupt_latencies(sweep_data(args.runs, args.duration), args.interrupts)
        print(f"Ctrl-C to exit of drake-arm sweep, {len(latencies)} tries: {stats(latencies)}")
    return 0


def interrupt_latencies(data: dict, tries: int) -> list[float]:
    import signal
    import subprocess

    import yaml

    latencies = []
    with tempfile.TemporaryDirectory() as folder:
        sweep_file = Path(folder) / "sweep.yaml"
        sweep_file.write_text(yaml.safe_dump(data))
        for i in range(tries):
            out = Path(folder) / f"out{i}"
            results = out / "results.jsonl"
            argv = [sys.executable, "-m", "drake_arm.cli", "sweep", str(sweep_file)]
            process = subprocess.Popen(
                [*argv, "--out", str(out), "--quiet"],
                start_new_session=True,
                stderr=subprocess.DEVNULL,
            )
            while process.poll() is None and not (results.exists() and results.read_text()):
                time.sleep(0.005)
            sent = time.perf_counter()
            os.killpg(process.pid, signal.SIGINT)
            status = process.wait(timeout=60)
            latencies.append(time.perf_counter() - sent)
            assert status == 130, f"exit status {status}"
    return latencies


if __name__ == "__main__":
    sys.exit(main())
