"""Tuning: Optuna searches declared parameter ranges of a scenario for the best objective.

A tune file (YAML)::

    base: ../default.yaml          # or scenario: {...} inline, as in a sweep file
    set: {duration: 10.0}          # changes for every trial
    params:                        # the search space: path -> distribution
      controller.Q.1: {loguniform: [1.0, 1.0e4]}
      controller.R.1: {loguniform: [1.0e-5, 1.0e-1]}
    objective:
      error: rms                   # mean | max | rms: the run's error (rad), averaged over joints
      penalties:                   # metric path -> weight: adds weight x value (a list: its mean)
        solve_time.mean: 0.0
      fall: 1000.0                 # a run that stops early (falls) or fails (see below)
    seeds: 1                       # each trial: the mean objective over scenario seeds 0..K-1
    trials: 40                     # trials in the study, in all (a rerun goes on to this)
    sampler: tpe                   # tpe (default) or cmaes
    seed: 0                        # the sampler's seed

Paths and distributions are a sweep file's (:mod:`drake_arm.sweep`; ``normal`` is
not a range and is not allowed here). The objective of one run is ``error + Σ
weight·metric``; a run that stops early scores ``fall · (2 − t_reached / duration)``
(worse the earlier it falls, so the search is led towards runs that last), a run
that raises or crashes ``2 · fall``. Every run is SimulateClosedLoop and
metrics_from_run, on the same Dask engine as ``drake-arm sweep`` (``--address``
or an embedded cluster); one trial per worker is in flight at a time.

The study is stored in ``DIR/study.db`` (SQLite): rerunning the command resumes
it (the trials a stopped run left running are tried again with the same
parameters); ``--restart`` starts over. At the end ``DIR/trials.csv`` has one row
per trial (parameters, objective, the runs' errors), ``DIR/best.yaml`` the best
trial's scenario (``drake-arm run --scenario DIR/best.yaml`` runs it) and
``DIR/tune_history.png`` the objective per trial with the best so far. With
several trials in flight the sampler's choices depend on the order in which
trials finish, so two studies with the same seed agree only when run on one worker.
"""

from __future__ import annotations

import copy
import dataclasses
import math
import pickle
import sys
import time
import uuid
from collections.abc import Sequence
from pathlib import Path

from drake_arm.scenario import Scenario, ScenarioError, loads_scenario
from drake_arm.sweep import (
    DISTRIBUTIONS,
    PickledCall,
    SweepError,
    connect,
    first_line,
    flatten,
    json_safe,
    load_base_scenario,
    locked_folder,
    path_mapping,
    read_checked_yaml,
    run_batch,
    set_path,
)

TUNE_KEYS = ("base", "scenario", "set", "params", "objective", "seeds", "trials", "sampler", "seed")
OBJECTIVE_KEYS = ("error", "penalties", "fall")
ERRORS = ("mean", "max", "rms")
SAMPLERS = ("tpe", "cmaes")
STUDY_NAME = "drake-arm-tune"
DB_NAME = "study.db"
WRITTEN = (DB_NAME, "trials.csv", "best.yaml", "tune_history.png")


@dataclasses.dataclass
class Objective:
    """What a run scores (module docstring); lower is better."""

    error: str = "rms"
    penalties: dict = dataclasses.field(default_factory=dict)  # metric path -> weight
    fall: float = 1000.0

    def __call__(self, record: dict) -> float:
        """The objective of one run's record (as in results.jsonl)."""
        metrics = record.get("metrics")
        if record["status"] != "ok" or not metrics:
            return 2.0 * self.fall
        if not metrics["completed"]:
            duration = record.get("duration") or metrics["duration"]
            reached = min(max(metrics["duration"] / duration, 0.0), 1.0) if duration else 0.0
            return self.fall * (2.0 - reached)
        value = _mean(metrics["error"][self.error])
        flat = flatten(metrics)
        for path, weight in self.penalties.items():
            entries = [v for k, v in flat.items() if k == path or k.startswith(path + ".")]
            value += weight * _mean(entries)
        return value if math.isfinite(value) else 2.0 * self.fall


def _mean(values) -> float:
    values = values if isinstance(values, list) else [values]
    numbers = [float(v) for v in values if isinstance(v, int | float) and not isinstance(v, bool)]
    return sum(numbers) / len(numbers) if numbers else math.inf


@dataclasses.dataclass
class TuneSpec:
    """A tune file, checked: the base scenario's data, the search space, the objective."""

    base_data: dict
    base_name: str
    folder: Path
    params: dict  # path -> {distribution: args}
    objective: Objective
    seeds: int = 1
    trials: int = 40
    sampler: str = "tpe"
    seed: int = 0
    label: str = "tune"

    def distributions(self) -> dict:
        """The search space as Optuna distributions."""
        import optuna

        space = {}
        for path, spec in self.params.items():
            ((name, args),) = spec.items()
            if name == "choice":
                space[path] = optuna.distributions.CategoricalDistribution(args)
            elif name == "integer":
                space[path] = optuna.distributions.IntDistribution(args[0], args[1])
            else:
                low, high = (float(a) for a in args)
                space[path] = optuna.distributions.FloatDistribution(
                    low, high, log=name == "loguniform"
                )
        return space

    def scenarios(self, values: dict, *, where: str) -> list[Scenario]:
        """The trial's runs: the base with ``values`` set, for each of the seeds."""
        runs = []
        for seed in range(self.seeds):
            data = copy.deepcopy(self.base_data)
            for path, value in values.items():
                set_path(data, path, value, f"{self.label}: params.{path}")
            data["seed"] = seed
            data["name"] = f"{self.base_name}-{where.replace(' ', '')}-seed{seed}"
            from pydrake.common.yaml import yaml_dump

            try:
                scenario = loads_scenario(
                    yaml_dump(data), folder=self.folder, label=f"{self.label}: {where}"
                )
            except ScenarioError as error:
                raise SweepError(str(error)) from None
            runs.append(scenario)
        return runs


def load_tune(filename) -> TuneSpec:
    """Load and check a tune file; the ends of every range are tried on the base scenario
    (a SweepError names the path of a value the scenario rejects)."""
    path = Path(filename)
    raw = read_checked_yaml(path, "tune file")
    return parse_tune(raw, folder=path.resolve().parent, label=str(path))


def _integer(raw: dict, key: str, default: int, minimum: int, label: str) -> int:
    value = raw.get(key, default)
    if isinstance(value, bool) or not isinstance(value, int) or value < minimum:
        raise SweepError(f"{label}: {key} = {value!r} is not allowed: an integer >= {minimum}")
    return value


def parse_tune(raw, *, folder=None, label: str = "tune") -> TuneSpec:
    """A tune file given as data (see :func:`load_tune`)."""
    from pydrake.common.yaml import yaml_load

    from drake_arm.scenario import save_scenario
    from drake_arm.sweep import draw

    folder = Path.cwd() if folder is None else Path(folder)
    if not isinstance(raw, dict):
        raise SweepError(f"{label}: the document = {raw!r} is not allowed: expected a mapping")
    for key in raw:
        if key not in TUNE_KEYS:
            allowed = ", ".join(TUNE_KEYS)
            raise SweepError(f"{label}: unknown key {key!r}: allowed keys are {allowed}")
    base = load_base_scenario(raw, folder, label)
    base_data = yaml_load(data=save_scenario(base))
    for path, value in path_mapping(raw.get("set", {}), "set", label).items():
        set_path(base_data, path, value, f"{label}: set.{path}")
    params = path_mapping(raw.get("params", {}), "params", label)
    if not params:
        raise SweepError(f"{label}: params is empty: give the paths to tune and their ranges")
    import numpy as np

    for path, spec in params.items():
        where = f"{label}: params.{path}"
        draw(np.random.default_rng(0), spec, 1, where)  # the distribution's own checks
        ((name, args),) = spec.items()
        if name == "normal":
            raise SweepError(
                f"{where}: normal is not a range: use one of "
                + ", ".join(d for d in DISTRIBUTIONS if d != "normal")
            )
        if name == "choice" and not all(isinstance(a, str | int | float | bool) for a in args):
            raise SweepError(f"{where}.choice = {args!r}: the choices must be numbers or strings")
    objective = _objective(raw.get("objective", {}), label)
    spec = TuneSpec(
        base_data=base_data,
        base_name=base.name,
        folder=folder,
        params=params,
        objective=objective,
        seeds=_integer(raw, "seeds", 1, 1, label),
        trials=_integer(raw, "trials", 40, 1, label),
        sampler=raw.get("sampler", "tpe"),
        seed=_integer(raw, "seed", 0, 0, label),
        label=label,
    )
    if spec.sampler not in SAMPLERS:
        allowed = ", ".join(SAMPLERS)
        raise SweepError(f"{label}: sampler = {spec.sampler!r} is not allowed: choose {allowed}")
    # The ends of every range on the base: a path or value the scenario rejects is named now.
    for end in (0, -1):
        values = {path: list(s.values())[0][end] for path, s in params.items()}
        spec.scenarios(values, where=f"params at the {'low' if end == 0 else 'high'} ends")
    return spec


def _objective(node, label: str) -> Objective:
    if not isinstance(node, dict):
        raise SweepError(f"{label}: objective = {node!r} is not allowed: expected a mapping")
    for key in node:
        if key not in OBJECTIVE_KEYS:
            raise SweepError(
                f"{label}: unknown key 'objective.{key}': allowed keys are "
                + ", ".join(OBJECTIVE_KEYS)
            )
    error = node.get("error", "rms")
    if error not in ERRORS:
        allowed = ", ".join(ERRORS)
        raise SweepError(f"{label}: objective.error = {error!r} is not allowed: choose {allowed}")
    penalties = node.get("penalties", {})
    if not isinstance(penalties, dict):
        raise SweepError(f"{label}: objective.penalties = {penalties!r}: a mapping path -> weight")
    for path, weight in penalties.items():
        if isinstance(weight, bool) or not isinstance(weight, int | float) or weight < 0:
            raise SweepError(
                f"{label}: objective.penalties.{path} = {weight!r} is not allowed: a weight >= 0"
            )
    fall = node.get("fall", 1000.0)
    if isinstance(fall, bool) or not isinstance(fall, int | float) or not fall > 0:
        raise SweepError(f"{label}: objective.fall = {fall!r} is not allowed: a number > 0")
    return Objective(error=error, penalties=dict(penalties), fall=float(fall))


# -- the study ---------------------------------------------------------------------------


@dataclasses.dataclass
class TuneSummary:
    """The finished study: its best trial and the files written."""

    best_value: float
    best_params: dict
    trials: int  # complete trials in the study
    new_trials: int  # of which run by this call
    files: list[Path]


def _sampler(spec: TuneSpec, done: int):
    import optuna

    # The seed moves on with the trials already in the study: a resumed study does not
    # draw its first session's random start again.
    seed = spec.seed + done
    if spec.sampler == "cmaes":
        return optuna.samplers.CmaEsSampler(seed=seed, warn_independent_sampling=False)
    return optuna.samplers.TPESampler(seed=seed)


def run_tune(
    spec: TuneSpec,
    out_dir,
    *,
    address: str | None = None,
    workers: int | None = None,
    restart: bool = False,
    progress: bool = True,
    inputs: Sequence = (),
) -> TuneSummary:
    """Run the study's remaining trials on the engine, then write trials.csv, best.yaml and
    tune_history.png (module docstring). Ctrl-C: KeyboardInterrupt, the study resumable."""
    import logging

    import optuna
    from optuna.trial import TrialState

    from drake_arm.outputs import check_out_dir

    if workers is not None and address is not None:
        raise SweepError("--workers is the embedded cluster's; with --address the cluster's own")
    try:
        out = check_out_dir(out_dir)
    except ValueError as error:
        raise SweepError(str(error)) from None
    for item in inputs:
        if Path(item).resolve() in {(out / name).resolve() for name in WRITTEN}:
            raise SweepError(f"--out {out_dir} holds the input {item}: choose another folder")
    optuna.logging.set_verbosity(logging.WARNING)
    with locked_folder(out):
        if restart:
            for name in WRITTEN:
                (out / name).unlink(missing_ok=True)
        storage = f"sqlite:///{(out / DB_NAME).resolve()}"
        existing = optuna.create_study(
            storage=storage, study_name=STUDY_NAME, direction="minimize", load_if_exists=True
        )
        # Trials a stopped session left running: failed, and asked again with their values.
        for trial in existing.get_trials(deepcopy=False, states=(TrialState.RUNNING,)):
            if trial.params:
                existing.enqueue_trial(trial.params)
            existing.tell(trial.number, state=TrialState.FAIL)
        done = len(existing.get_trials(deepcopy=False, states=(TrialState.COMPLETE,)))
        study = optuna.create_study(
            storage=storage,
            study_name=STUDY_NAME,
            direction="minimize",
            load_if_exists=True,
            sampler=_sampler(spec, done),
        )
        new = 0
        if done < spec.trials:
            new = _drive(spec, study, spec.trials - done, address, workers, progress)
        files = _write_outputs(spec, study, out)
        best = study.best_trial
        return TuneSummary(
            best_value=float(best.value),
            best_params=dict(best.params),
            trials=done + new,
            new_trials=new,
            files=[out / DB_NAME, *files],
        )


def _drive(spec: TuneSpec, study, count: int, address, workers, progress) -> int:
    from tqdm import tqdm

    from drake_arm.interrupts import CatchInterrupt

    space = spec.distributions()
    token = uuid.uuid4().hex[:8]  # this session's task keys
    pending: dict = {}  # future -> (trial, scenarios)
    asked = finished = 0
    best = math.inf

    def tell(trial, value, attrs):
        nonlocal finished, best
        for key, item in attrs.items():
            trial.set_user_attr(key, json_safe(item))
        study.tell(trial, value)
        finished += 1
        best = min(best, value)
        bar.update(1)
        bar.set_postfix({"best": f"{best:.4g}"}, refresh=False)

    with (
        CatchInterrupt() as stop,
        tqdm(total=count, unit="trial", disable=not progress, file=sys.stderr,
             dynamic_ncols=True, desc="tune") as bar,
        connect(address, workers) as engine,
    ):  # fmt: skip
        client = engine.client
        threads = sum(client.nthreads().values()) or 1
        while (asked < count or pending) and not stop.requested:
            while asked < count and len(pending) < threads:
                trial = study.ask(space)
                asked += 1
                values = {path: trial.params[path] for path in spec.params}
                try:
                    scenarios = spec.scenarios(values, where=f"trial {trial.number}")
                except SweepError as error:  # a combination the scenario rejects
                    tell(trial, 2.0 * spec.objective.fall, {"invalid": str(error)})
                    continue
                items = [(f"t{trial.number}s{i}", s) for i, s in enumerate(scenarios)]
                payload = pickle.dumps(PickledCall(run_batch, items))
                key = f"drake-arm-tune-{token}-{trial.number}"
                future = client.submit(pickle.loads, payload, key=key, pure=False)
                pending[future] = (trial, scenarios)
            ready = [future for future in pending if future.done()]
            if not ready:
                time.sleep(0.02)
                continue
            for future in ready:
                trial, scenarios = pending.pop(future)
                try:
                    records = future.result()
                except Exception as error:  # the worker died
                    records = [
                        {"status": "crashed", "metrics": None, "error": first_line(error)}
                        for _ in scenarios
                    ]
                finally:
                    future.release()
                if stop.requested:
                    break
                for record, scenario in zip(records, scenarios, strict=True):
                    record["duration"] = scenario.duration
                scores = [spec.objective(record) for record in records]
                value = sum(scores) / len(scores)
                tell(trial, value, _trial_attrs(records, scores))
        if stop.requested:
            client.cancel(list(pending))
            engine.stop_now()
    if stop.requested:
        raise KeyboardInterrupt
    return finished


def _trial_attrs(records, scores) -> dict:
    attrs = {"scores": scores, "statuses": [r["status"] for r in records]}
    metrics = [r.get("metrics") or {} for r in records]
    attrs["completed"] = [bool(m.get("completed")) for m in metrics]
    attrs["error_rms"] = [(m.get("error") or {}).get("rms") for m in metrics]
    attrs["solve_time_mean"] = [(m.get("solve_time") or {}).get("mean") for m in metrics]
    errors = [r.get("error") for r in records if r.get("error")]
    if errors:
        attrs["errors"] = errors
    return attrs


def _write_outputs(spec: TuneSpec, study, out: Path) -> list[Path]:
    import csv
    import io

    from optuna.trial import TrialState

    from drake_arm.outputs import write_text_atomic
    from drake_arm.scenario import save_scenario

    trials = study.get_trials(deepcopy=False, states=(TrialState.COMPLETE,))
    rows = []
    for trial in trials:
        row = {"number": trial.number, "value": trial.value}
        row.update({path: trial.params.get(path) for path in spec.params})
        flatten({k: v for k, v in trial.user_attrs.items()}, "", row)
        rows.append(row)
    columns: dict[str, None] = {}
    for row in rows:
        columns.update(dict.fromkeys(row))
    buffer = io.StringIO()
    writer = csv.DictWriter(buffer, fieldnames=list(columns), lineterminator="\n")
    writer.writeheader()
    writer.writerows(rows)
    files = [write_text_atomic(out / "trials.csv", buffer.getvalue())]
    best = study.best_trial
    scenario = spec.scenarios(
        {path: best.params[path] for path in spec.params}, where=f"trial {best.number}"
    )[0]  # seed 0
    save_scenario(scenario, out / "best.yaml")
    files.append(out / "best.yaml")
    files.append(_history_plot(trials, out / "tune_history.png"))
    return files


def _history_plot(trials, path: Path) -> Path:
    import numpy as np
    from matplotlib.backends.backend_agg import FigureCanvasAgg
    from matplotlib.figure import Figure

    from drake_arm.outputs import atomic_path

    numbers = np.array([t.number for t in trials])
    values = np.array([t.value for t in trials])
    figure = Figure(figsize=(7.0, 4.0))
    FigureCanvasAgg(figure)
    axes = figure.add_subplot()
    axes.scatter(numbers, values, s=12, color="0.5", label="trial")
    order = np.argsort(numbers)
    axes.step(numbers[order], np.minimum.accumulate(values[order]), where="post", color="C3",
              label="best so far")  # fmt: skip
    if values.size and values.min() > 0:
        axes.set_yscale("log")
    axes.set_xlabel("trial")
    axes.set_ylabel("objective")
    axes.grid(True, which="both", alpha=0.3)
    axes.legend(fontsize=8)
    figure.tight_layout()
    with atomic_path(path) as temporary:
        figure.savefig(temporary, format="png", dpi=120)
    return path


__all__ = ["Objective", "TuneSpec", "TuneSummary", "load_tune", "parse_tune", "run_tune"]
