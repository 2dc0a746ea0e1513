"""drake-arm: run the paper's NMPC-vs-PID comparison, or one scenario, and write the results.

    drake-arm compare [--duration S] [--dt 0.01 0.1] [--backend casadi|fast|drake] [--out DIR]
                      [--jobs J]
    drake-arm run --scenario FILE.yaml [--out DIR] [--meshcat [--realtime-rate R]]
    drake-arm sweep SWEEP.yaml --out DIR [--address tcp://HOST:PORT] [--workers K] [--restart]
    drake-arm tune TUNE.yaml --out DIR [--address tcp://HOST:PORT] [--workers K] [--restart]

Both write into DIR: metrics.json, table.md, the PNG plots, replay.html (a
self-contained Meshcat animation) and the diagram picture; ``run`` also
writes the logged time series as logs.npz and logs.csv. ``sweep`` runs every run
of a sweep file on Dask into DIR (results.jsonl, results.csv, plots; rerun to
resume; see drake_arm/sweep.py); ``tune`` searches a tune file's parameter
ranges with Optuna on the same engine (study.db, trials.csv, best.yaml; see
drake_arm/tune.py). See the README, "Outputs".
"""

from __future__ import annotations

import argparse
import dataclasses
import functools
import gc
import importlib
import math
import os
import sys
import time
from collections.abc import Sequence
from pathlib import Path

import numpy as np

from drake_arm import metrics
from drake_arm.controllers.ocp import BACKENDS
from drake_arm.outputs import OutputFolder, check_out_dir, write_text_atomic
from drake_arm.scenario import (
    PLANTS,
    Scenario,
    ScenarioError,
    check_scenario,
    load_scenario,
    save_scenario,
)
from drake_arm.studies.paper_2020 import (
    PAPER_DT_VALUES,
    PAPER_DURATION,
    READING_NOTE,
    paper_scenarios,
    paper_table2_markdown,
)

DEFAULT_OUT = Path("out")


class CliError(Exception):
    """A user-facing error: printed as one line, exit status 2."""


class ProgressBar:
    """A text progress bar on a stream (stderr); one line per run where it is no terminal."""

    def __init__(self, label: str, stream=None, width: int = 30):
        self._label = label
        self._stream = sys.stderr if stream is None else stream
        self._width = width
        self._interactive = bool(getattr(self._stream, "isatty", lambda: False)())
        self._start = time.perf_counter()
        self._last_percent = -1

    def __call__(self, t: float, duration: float) -> None:
        if not self._interactive:
            return
        fraction = min(max(t / duration, 0.0), 1.0) if duration > 0 else 1.0
        percent = int(100 * fraction)
        if percent == self._last_percent:
            return
        self._last_percent = percent
        filled = int(self._width * fraction)
        bar = "#" * filled + "." * (self._width - filled)
        elapsed = time.perf_counter() - self._start
        self._stream.write(
            f"\r{self._label} [{bar}] {percent:3d}% t={t:6.2f}/{duration:g} s {elapsed:6.1f} s"
        )
        self._stream.flush()

    def close(self, message: str = "") -> None:
        elapsed = time.perf_counter() - self._start
        line = f"{self._label} done in {elapsed:.1f} s{(': ' + message) if message else ''}"
        self._stream.write(("\r\033[K" if self._interactive else "") + line + "\n")
        self._stream.flush()


def _simulate_in_worker(scenario: Scenario, graphviz: bool, stop):
    """One run in a worker process: its result without the Diagram (which stays in the
    worker), and with ``graphviz`` the Diagram's Graphviz text in its place."""
    from drake_arm.diagram import SimulateClosedLoop

    result = SimulateClosedLoop(scenario, stop=stop)
    text = result.diagram.GetGraphvizString() if graphviz else None
    return dataclasses.replace(result, diagram=text)


def _prepare_workers(backend: str) -> None:
    """What the forked workers must share: the fast backend's JIT folder, made (and
    removed at exit) by this process rather than by each worker."""
    if backend == "fast":
        from drake_arm.controllers import fast_backend

        fast_backend._jit_directory_path()


def _run_all_in_workers(
    scenarios: Sequence[Scenario], *, progress: bool, jobs: int, graphviz: int = 0
):
    """:func:`_run_all` with the runs in ``jobs`` worker processes (the same results, in
    the same order); a line per finished run. Result ``graphviz``'s ``diagram`` is its
    Diagram's Graphviz text, the others' None."""
    from drake_arm.parallel import run_in_workers

    start = time.perf_counter()
    imported = []
    done = []

    def report(index, result):
        done.append(index)
        # Once a worker has no run left to start, this process imports the plotting on
        # the core it frees (earlier, the import would slow the runs that are left).
        idle = len(done) > len(scenarios) - jobs
        if idle and not imported and result.stopped_by != "interrupted":
            imported.append(importlib.import_module("drake_arm.plotting"))
        if progress:
            reason = result.stopped_reason
            sys.stderr.write(
                f"[{index + 1}/{len(scenarios)}] {result.name} done in "
                f"{time.perf_counter() - start:.1f} s (simulated in {result.wall_time:.1f} s)"
                f"{': stopped early: ' + reason if reason else ''}\n"
            )

    tasks = [
        functools.partial(_simulate_in_worker, scenario, index == graphviz)
        for index, scenario in enumerate(scenarios)
    ]
    results = run_in_workers(
        tasks, jobs, names=[s.name for s in scenarios], on_value=report
    )
    if any(result.stopped_by == "interrupted" for result in results):
        raise KeyboardInterrupt
    return results


def _run_all(
    scenarios: Sequence[Scenario], *, progress: bool, meshcat=None, realtime_rate=None
):
    """Every scenario's run. Ctrl-C stops the current run at its next check (see
    SimulateClosedLoop; never inside a solver) and raises KeyboardInterrupt: no outputs are written.
    With ``meshcat`` each run is drawn there live (``realtime_rate``: see
    SimulateClosedLoop)."""
    from drake_arm.diagram import SimulateClosedLoop
    from drake_arm.interrupts import CatchInterrupt

    results = []
    with CatchInterrupt() as stop:
        for index, scenario in enumerate(scenarios, start=1):
            label = f"[{index}/{len(scenarios)}] {scenario.name}"
            bar = ProgressBar(label) if progress else None
            result = SimulateClosedLoop(
                scenario, progress=bar, stop=stop, meshcat=meshcat, realtime_rate=realtime_rate
            )
            if stop.requested:
                raise KeyboardInterrupt
            if bar is not None:
                reason = result.stopped_reason
                bar.close(f"stopped early: {reason}" if reason else "")
            results.append(result)
    return results


def _trace(result):
    from drake_arm.plotting import Trace

    return Trace.FromRun(result)


def _end_effector(scenario) -> dict:
    """The end effector drawn for ``scenario``'s simulated arm: an end-effector task's point,
    else the paper's arm's point mass at the end of link2 (L2 along it), else the origin of
    the model's last body."""
    from drake_arm.scenario import EndEffectorPath

    if isinstance(scenario.reference, EndEffectorPath):
        reference = scenario.joint_reference()
        return {"body": reference.frame, "offset": reference.offset}
    if scenario.is_paper_arm:
        return {"body": "link2", "offset": (0.0, 0.0, scenario.plant_params.L2)}
    return {}


def _target(results):
    """The first run's end-effector target path p*(t_k) (K, 3), m, or None."""
    reference = getattr(results[0], "reference", None)
    if not hasattr(reference, "target_positions"):
        return None
    return reference.target_positions(results[0].t)


def _write_replay(path: Path, results, robot) -> Path | None:
    """replay.html with the arms of ``results`` (one dt) beside the reference.

    Arms in the plots' colours; a run that stopped early ends the replay there. For an
    end-effector task, the target path and each arm's trace of the tracked point too.
    """
    from drake_arm.replay import WriteTraceReplayHtml

    traces = [_trace(result) for result in results if len(result.t) > 1]
    if not traces:
        return None
    target = _target(results)
    if target is None:
        return WriteTraceReplayHtml(path, traces, robot=robot)
    point = _end_effector(results[0].scenario)
    return WriteTraceReplayHtml(
        path, traces, robot=robot, end_effector=(point["body"], point["offset"]), target=target
    )


def _replay_runs(results):
    """The NMPC and PID runs of one dt: the smallest dt at which both completed, if any."""
    by_dt: dict[float, list] = {}
    for result in results:
        by_dt.setdefault(result.dt, []).append(result)
    complete = [dt for dt, group in by_dt.items() if all(r.completed for r in group)]
    dt = min(complete) if complete else min(by_dt)
    return by_dt[dt]


def write_outputs(
    out_dir: Path, results, *, title: str, jobs: int = 1
) -> tuple[list[dict], list[Path]]:
    """Write metrics.json, table.md, plots, replay.html and diagram picture of ``results``.
    The first result's ``diagram`` is its Diagram or that Diagram's Graphviz text.

    ``jobs`` > 1: the figures, the replay and the diagram picture, independent of each other,
    are drawn in that many forked worker processes (drake_arm.parallel); the same files, in
    the same order.
    """
    from drake_arm.parallel import run_in_workers
    from drake_arm.plotting import comparison_figure_writers
    from drake_arm.replay import WriteDiagramPicture

    out_dir.mkdir(parents=True, exist_ok=True)
    # The figures and the replay draw the simulated arm (faults and payloads included).
    robot = results[0].scenario.plant_robot
    end_effector = _end_effector(results[0].scenario)
    records = [metrics.metrics_from_run(result) for result in results]
    files = [metrics.write_metrics_json(out_dir / "metrics.json", records)]
    table = metrics.table2_markdown(records)
    text = f"# {title}\n\n{table}\n"
    if any("end_effector_error" in record for record in records):
        text += (
            "EE: the position error ‖p − p*‖ of the tracked point against its target path, "
            "in mm (metrics.json: end_effector_error, in m).\n\n"
        )
    if all(result.scenario.is_paper_arm for result in results) and not any(
        "end_effector_error" in record for record in records
    ):
        # The paper's own numbers beside ours only where the arm is the paper's.
        text += f"{READING_NOTE}\n## The paper's Table 2\n\n" + paper_table2_markdown()
    else:
        names = ", ".join(results[0].scenario.joint_names)
        text += f"Errors are |θ − θ_ref| in rad per joint ({names}); solve times in s.\n"
    stopped = [r for r in records if not r["completed"]]
    if stopped:
        text += "\n## Runs that stopped early\n\n"
        text += "".join(f"- {r['name']}: {r['stopped_reason']}\n" for r in stopped)
        text += "\nThe figures in this folder leave them out; stopped_runs/ has every run.\n"
    write_text_atomic(out_dir / "table.md", text)
    files.append(out_dir / "table.md")
    # A run that fell swings through radians and would hide the others' errors
    # of milliradians: the main figures show the completed runs, and the
    # figures of every run go into stopped_runs/.
    plotted = [r for r in results if len(r.t) > 1]
    completed = [r for r in plotted if r.completed]
    writers = []
    if completed:
        writers += comparison_figure_writers(
            out_dir, [_trace(r) for r in completed], robot, target=_target(completed),
            **end_effector,
        )  # fmt: skip
    if len(completed) < len(plotted):
        writers += comparison_figure_writers(
            out_dir / "stopped_runs", [_trace(r) for r in plotted], robot,
            target=_target(plotted), **end_effector,
        )  # fmt: skip
    # The replay first: the longest piece (0.4 s against 0.15-0.3 s a figure), so that
    # with workers it does not end up last on one of them.
    replay = functools.partial(_write_replay, out_dir / "replay.html", _replay_runs(results),
                               robot)  # fmt: skip
    picture = functools.partial(WriteDiagramPicture, results[0].diagram, out_dir / "diagram.svg")
    drawn = run_in_workers([_ignore_stop(write) for write in (replay, *writers, picture)], jobs)
    files += drawn[1:-1] + [drawn[0]] * (drawn[0] is not None)  # no replay without a trace
    files.append(drawn[-1])
    return records, files


def _ignore_stop(write):
    """A task of drake_arm.parallel (it takes the stop request) from a writer that doesn't:
    a figure takes a fraction of a second."""
    return lambda stop: write()


def run_comparison(
    out_dir=DEFAULT_OUT,
    *,
    dt_values: Sequence[float] = PAPER_DT_VALUES,
    duration: float = PAPER_DURATION,
    backend: str = "casadi",
    plant: str = "multibody",
    progress: bool = True,
    jobs: int | None = 1,
) -> tuple[list[dict], list[Path]]:
    """The paper's comparison: NMPC and PID at each dt; writes every output into out_dir
    (checked before anything runs; marked incomplete until every file is written).
    ``jobs`` > 1: the runs in that many worker processes (the same results and files as
    ``jobs`` = 1, which runs everything in this process); None: :func:`default_jobs`."""
    try:  # the options' bounds (e.g. --dt 1e-9), before the output folder is made
        scenarios = paper_scenarios(dt_values, duration, backend=backend, plant=plant)
    except ValueError as error:
        options = f"--dt {' '.join(f'{dt:g}' for dt in dt_values)} --duration {duration:g}"
        raise CliError(f"{options}: {error}") from None
    if jobs is None:
        jobs = default_jobs(len(scenarios))
    out_dir = _checked_out(out_dir)
    start = time.perf_counter()
    if jobs > 1:
        _prepare_workers(backend)
        # The longest runs first (the NMPC's, then the small dt): they share the workers.
        order = sorted(
            range(len(scenarios)),
            key=lambda i: (scenarios[i].controller.kind != "nmpc", scenarios[i].dt),
        )
        ordered = _run_all_in_workers(
            [scenarios[i] for i in order], progress=progress, jobs=jobs,
            graphviz=order.index(0),
        )  # fmt: skip
        results = [ordered[order.index(i)] for i in range(len(scenarios))]
    else:
        results = _run_all(scenarios, progress=progress)
    with OutputFolder(out_dir):
        records, files = write_outputs(
            out_dir, results, title="NMPC vs PID (paper's Table 2)", jobs=jobs
        )
    if progress:
        sys.stderr.write(f"compare: total wall time {time.perf_counter() - start:.1f} s\n")
    return records, files


def run_scenario(
    scenario: Scenario,
    out_dir=DEFAULT_OUT,
    *,
    progress: bool = True,
    inputs=(),
    meshcat: bool = False,
    realtime_rate: float | None = None,
):
    """One closed loop: the outputs of :func:`write_outputs` plus logs.npz, logs.csv, the YAML
    (``out_dir`` checked before anything runs; marked incomplete until every file is
    written). ``inputs``: files the run must not overwrite (the scenario file). ``meshcat``:
    serve a live Meshcat view of the run (its URL printed on stderr) at ``realtime_rate``
    times real time (None: as fast as it goes)."""
    check_scenario(scenario)  # again, before the folder: it may have changed since it was built
    out_dir = _checked_out(out_dir, [*inputs, *_reference_files(scenario)])
    live = _live_view(scenario) if meshcat else None
    (result,) = _run_all([scenario], progress=progress, meshcat=live, realtime_rate=realtime_rate)
    with OutputFolder(out_dir):
        records, files = write_outputs(out_dir, [result], title=f"Scenario {scenario.name}")
        result.save_npz(out_dir / "logs.npz")
        result.save_csv(out_dir / "logs.csv")
        save_scenario(scenario, out_dir / "scenario.yaml")
        files += [out_dir / "logs.npz", out_dir / "logs.csv", out_dir / "scenario.yaml"]
        if result.timing_names:  # the NMPC's wall-clock times, apart from the deterministic logs
            result.save_timing_csv(out_dir / "timing.csv")
            files.append(out_dir / "timing.csv")
        if result.has_estimator:  # the estimate against the plant's state, ±2σ
            from drake_arm.studies.estimation_study import estimate_figure, save_png

            files.append(save_png(estimate_figure(result), out_dir / "estimation.png"))
    return records, files


def _reference_files(scenario: Scenario) -> list[Path]:
    """The reference's input files (a recorded trajectory, waypoints): never overwritten."""
    file = getattr(scenario.reference, "file", "")
    return [Path(file)] if file else []


def _live_view(scenario: Scenario):
    """A Meshcat for watching the run live, its URL on stderr; an end-effector task's target
    path drawn in it."""
    from pydrake.geometry import Meshcat, Rgba

    meshcat = Meshcat()
    sys.stderr.write(f"drake-arm: Meshcat live view at {meshcat.web_url()} (open it now)\n")
    reference = scenario.joint_reference()
    if hasattr(reference, "target_positions"):
        path = reference.path
        times = np.linspace(0.0, min(path.end_time, scenario.duration), 400)
        points = reference.target_positions(times)
        meshcat.SetLine("/drake/drake_arm_paths/target", points.T, 2.0, Rgba(0, 0, 0, 1))
    return meshcat


def _checked_out(out_dir, inputs=()) -> Path:
    """``out_dir`` checked and created before anything runs; a CliError (exit 2) names it."""
    try:
        return check_out_dir(out_dir, inputs=inputs)
    except ValueError as error:
        raise CliError(str(error)) from None


def _positive_float(text: str) -> float:
    try:
        value = float(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"{text!r} is not a number") from None
    if not (math.isfinite(value) and value > 0):
        raise argparse.ArgumentTypeError(f"{text!r} must be a finite number > 0")
    return value


def _out_dir(text: str) -> Path:
    if not text.strip():  # Path("") would be the working folder
        raise argparse.ArgumentTypeError("'' is not allowed: give a folder")
    return Path(text)


def _scenario_file(text: str) -> Path:
    if not text.strip():  # Path("") would be the working folder
        raise argparse.ArgumentTypeError("'' is not allowed: give a scenario YAML file")
    return Path(text)


class _Parser(argparse.ArgumentParser):
    """argparse that raises instead of exiting, so main() can return the status."""

    def error(self, message):
        raise CliError(f"{self.prog}: {message}")


def _parser() -> argparse.ArgumentParser:
    parser = _Parser(prog="drake-arm", description=__doc__.split("\n\n")[0])
    commands = parser.add_subparsers(dest="command", required=True, parser_class=_Parser)
    compare = commands.add_parser(
        "compare", help="NMPC vs PID at each dt (the paper's Table 2)", description=__doc__
    )
    compare.add_argument(
        "--duration", type=_positive_float, default=PAPER_DURATION, help="s (default 50)"
    )
    compare.add_argument(
        "--dt", type=_positive_float, nargs="+", default=list(PAPER_DT_VALUES),
        help="sampling periods, s (default 0.01 0.1)",
    )  # fmt: skip
    compare.add_argument("--backend", choices=BACKENDS, default="casadi")
    compare.add_argument("--plant", choices=PLANTS, default="multibody")
    compare.add_argument("--out", type=_out_dir, default=DEFAULT_OUT, help="output folder")
    compare.add_argument(
        "--quiet", action="store_true", help="no progress or table on the terminal"
    )
    compare.add_argument(
        "--jobs", type=_positive_int, metavar="J", default=None,
        help="worker processes for the runs and the figures (default: the CPUs this process "
        "may use, at most the number of runs; 1: all in this process); the results and "
        "files are the same",
    )  # fmt: skip
    run = commands.add_parser(
        "run", help="one closed loop from a YAML scenario", description=__doc__
    )
    run.add_argument("--scenario", type=_scenario_file, required=True, help="scenario YAML file")
    run.add_argument("--duration", type=_positive_float, help="override the scenario's duration, s")
    run.add_argument("--out", type=_out_dir, default=DEFAULT_OUT, help="output folder")
    run.add_argument("--quiet", action="store_true", help="no progress or table on the terminal")
    run.add_argument(
        "--meshcat", action="store_true", help="watch the run live in Meshcat (prints the URL)"
    )
    run.add_argument(
        "--realtime-rate", type=_positive_float, metavar="R",
        help="with --meshcat: run at R times real time (default: as fast as it goes)",
    )  # fmt: skip
    sweep = commands.add_parser(
        "sweep", help="many runs of a sweep file, on Dask (resumable)", description=__doc__
    )
    sweep.add_argument("sweep_file", type=Path, metavar="SWEEP.yaml", help="sweep file")
    sweep.add_argument("--out", type=_out_dir, required=True, help="output folder")
    sweep.add_argument(
        "--address", help="a Dask scheduler, tcp://HOST:PORT (default: an embedded cluster)"
    )
    sweep.add_argument(
        "--workers", type=_positive_int, help="embedded cluster's worker processes (default: cores)"
    )
    sweep.add_argument("--restart", action="store_true", help="forget the runs already recorded")
    sweep.add_argument("--quiet", action="store_true", help="no progress bar or summary")
    tune = commands.add_parser(
        "tune", help="search parameter ranges for the best objective (Optuna, resumable)",
        description=__doc__,
    )  # fmt: skip
    tune.add_argument("tune_file", type=Path, metavar="TUNE.yaml", help="tune file")
    tune.add_argument("--out", type=_out_dir, required=True, help="output folder")
    tune.add_argument("--address", help="a Dask scheduler (default: an embedded cluster)")
    tune.add_argument("--workers", type=_positive_int, help="embedded cluster's worker processes")
    tune.add_argument("--restart", action="store_true", help="start a new study")
    tune.add_argument("--quiet", action="store_true", help="no progress bar or summary")
    return parser


def default_jobs(runs: int) -> int:
    """``compare``'s worker processes without ``--jobs``: the CPUs this process may use (its
    affinity where the system has one), at most ``runs``."""
    try:
        cpus = len(os.sched_getaffinity(0))
    except AttributeError:  # no affinity on this system (macOS, Windows)
        cpus = os.cpu_count() or 1
    return max(1, min(cpus, runs))


def _positive_int(text: str) -> int:
    try:
        value = int(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"{text!r} is not an integer") from None
    if value < 1:
        raise argparse.ArgumentTypeError(f"{text!r} must be an integer >= 1")
    return value


def _tune(args) -> int:
    from drake_arm.tune import load_tune, run_tune

    spec = load_tune(args.tune_file)
    summary = run_tune(
        spec,
        args.out,
        address=args.address,
        workers=args.workers,
        restart=args.restart,
        progress=not args.quiet,
        inputs=[args.tune_file],
    )
    if not args.quiet:
        params = ", ".join(f"{k} = {v:.6g}" if isinstance(v, float) else f"{k} = {v}"
                           for k, v in summary.best_params.items())  # fmt: skip
        print(
            f"tune: {summary.trials} trials ({summary.new_trials} now); best objective "
            f"{summary.best_value:.6g} at {params}; wrote {len(summary.files)} files into "
            f"{args.out} (best.yaml: drake-arm run --scenario {args.out}/best.yaml)"
        )
    return 0


def _sweep(args) -> int:
    from drake_arm.sweep import load_sweep, run_sweep

    sweep = load_sweep(args.sweep_file)
    summary = run_sweep(
        sweep,
        args.out,
        address=args.address,
        workers=args.workers,
        restart=args.restart,
        progress=not args.quiet,
        inputs=[args.sweep_file],
    )
    if not args.quiet:
        fell = sum(
            1 for r in summary.records if r["status"] == "ok" and not r["metrics"]["completed"]
        )
        print(
            f"sweep: {len(summary.records)} runs ({summary.skipped} recorded before): "
            f"{summary.count('ok')} ok ({fell} stopped early), {summary.count('error')} raised, "
            f"{summary.count('crashed')} crashed; wrote {len(summary.files)} files into {args.out}"
        )
    return 0


def _main(argv) -> int:
    try:
        args = _parser().parse_args(argv)
    except SystemExit as e:  # --help
        return int(e.code or 0)
    progress = not args.quiet
    if args.command == "sweep":
        return _sweep(args)
    if args.command == "tune":
        return _tune(args)
    if args.command == "compare":
        if len(set(args.dt)) != len(args.dt):
            raise CliError(f"--dt {' '.join(f'{dt:g}' for dt in args.dt)}: give each dt once")
        records, files = run_comparison(
            args.out,
            dt_values=args.dt,
            duration=args.duration,
            backend=args.backend,
            plant=args.plant,
            progress=progress,
            jobs=args.jobs,
        )
    else:
        scenario = load_scenario(args.scenario)
        if args.duration is not None:
            try:
                scenario = dataclasses.replace(scenario, duration=args.duration)
            except ValueError as e:
                raise CliError(str(e)) from None
        if args.realtime_rate is not None and not args.meshcat:
            raise CliError("--realtime-rate is for watching: give --meshcat too")
        records, files = run_scenario(
            scenario,
            args.out,
            progress=progress,
            inputs=[args.scenario],
            meshcat=args.meshcat,
            realtime_rate=args.realtime_rate,
        )
    if progress:
        print(metrics.print_table(records))
        stopped = [r for r in records if not r["completed"]]
        for record in stopped:
            print(f"{record['name']} stopped early: {record['stopped_reason']}")
        for record in records:
            left = record.get("faults", {}).get("left_bounds_time")
            if record["completed"] and left is not None:
                print(
                    f"{record['name']} left the controller's bounds at t = {left:.4g} s "
                    f"({record['faults']['left_bounds']})"
                )
        print(f"wrote {len(files)} files into {args.out}")
    # Exit 3: a run could not progress and was stopped by the simulation's rules (its
    # wall-clock budget or minimum step); its outputs are written, marked not completed.
    if any(record.get("stopped_by") in UNFINISHED for record in records):
        return 3
    return 0


# RunResult.stopped_by of a run the simulation's rules stopped (exit status 3).
UNFINISHED = ("wall_time", "min_step")


def main(argv: Sequence[str] | None = None) -> int:
    """The ``drake-arm`` command; returns the exit status (0 ok, also when a run stopped
    early by itself, e.g. past its abort angle; 2 bad input; 3 a run stopped by its
    wall-clock budget or minimum step, outputs written; 1 failure; 130 interrupted)."""
    try:
        return _main(argv)
    except (CliError, ScenarioError) as e:
        print(f"drake-arm: error: {e}", file=sys.stderr)
        return 2
    except (OSError, ValueError, ImportError) as e:
        print(f"drake-arm: error: {e}", file=sys.stderr)
        return 1
    except KeyboardInterrupt:
        print("drake-arm: interrupted", file=sys.stderr)
        return 130


def command(argv: Sequence[str] | None = None) -> int:
    """The ``drake-arm`` console script (and ``python -m drake_arm.cli``): :func:`main`,
    then every object of the process frozen for the garbage collector (``gc.freeze``), as
    the process is about to exit. The interpreter's exit then releases the objects as
    before (reference counts, atexit handlers, finalizers) but its last collections no
    longer walk through pydrake's, CasADi's and matplotlib's objects: the exit of the paper
    comparison took 0.22-0.29 s, now 0.07-0.08 s (with the interpreter's start). Not in
    :func:`main`, which a Python program may call and go on."""
    status = main(argv)
    gc.freeze()
    return status


if __name__ == "__main__":
    sys.exit(command())
