"""Sweeps: many closed loops of one base scenario, run on Dask, results never lost.

A sweep file (YAML) says which runs to make::

    base: default.yaml            # a scenario file, relative to this file
    # scenario: {...}             # or the base scenario inline (one of the two)
    set:                          # changes for every run
      duration: 2.0
    grid:                         # axes crossed with each other
      controller.horizon: [3, 5, 8, 10]
    zip:                          # paired axes: the i-th values go together
      controller.Q.1: [55.0, 500.0]
      controller.R.1: [1.0e-3, 1.0e-4]
    random:                       # axes drawn at random, seeded
      samples: 20
      seed: 0
      axes:
        faults.plant_arm.M2: {uniform: [0.5, 1.5]}   # also loguniform, normal, integer, choice
    seeds: 10                     # every run repeated with scenario seeds 0..9

Paths are dotted paths into the scenario (the keys of a scenario file); a number
picks an entry of a list, counted from 1 (``controller.Q.1`` is Q's first entry,
as the columns of ``results.csv`` are named). The runs are every combination of
grid values x zip rows x random samples x seeds. Each run's scenario is built and
loaded through :func:`drake_arm.scenario.loads_scenario` on the driver before
anything is submitted, so a bad path or value is one line naming the sweep file,
the section and the path (a :class:`SweepError`; exit 2 on the CLI).

A run's id is a hash of its scenario (every parameter, resolved): the same run
has the same id in any sweep, and rerunning a sweep into the same folder skips the
runs already recorded. :func:`run_sweep` runs the others on Dask: an embedded
``LocalCluster`` (one single-threaded worker process per core) or a cluster at an
address. Each run is :func:`~drake_arm.diagram.SimulateClosedLoop` and
:func:`~drake_arm.metrics.metrics_from_run`, as ``drake-arm run`` does.

How the Dask pitfalls are handled:

- the scheduler unpickles the task graph: a task is ``pickle.loads`` of bytes
  whose unpickling runs the batch (:class:`PickledCall`), so the scheduler needs
  nothing of drake_arm (the workers do: install drake-arm there);
- tasks are keyed by their first run's id and a per-sweep token, with
  ``pure=False``, so identical tasks are never merged;
- each future is released as soon as its results are written, and at most two
  tasks per worker are in flight (memory stays flat for any sweep size);
- ``threads_per_worker=1``: CasADi's JIT build changes the working folder of the
  whole process, and Drake and IPOPT runs gain nothing from threads;
- tiny runs are batched: tasks of about :data:`TARGET_TASK_SECONDS`, from the
  runs' measured times;
- the fast backend's JIT compiles per configuration; it is not shared between
  runs here (each run builds its own), so a sweep of JIT runs pays the build per
  run: use the default IPOPT backend or the fast backend without JIT in sweeps.

What is written into the output folder:

- ``results.jsonl``: one JSON line per finished run, appended and flushed
  (run_id, index, params, status ``ok`` / ``error`` / ``crashed``, metrics as in
  ``metrics.json``, error, traceback, worker, elapsed, version). ``ok`` means the
  run was simulated: an arm that fell is ``ok`` with ``metrics.completed`` false.
  ``error``: the run raised; ``crashed``: the worker running it died while it ran
  alone (a dead worker fails all its tasks: their runs are run again, one at a time);
- ``failed/<run_id>.yaml``: the scenario of every run that raised or crashed
  (``drake-arm run --scenario`` reproduces it);
- at the end, ``results.csv`` (one row per run of the sweep, flat columns such
  as ``controller.kp.1``, ``error.rms.2``) and plots (:mod:`drake_arm.sweep_plots`).

Ctrl-C stops within a second: the running tasks are cancelled, nothing more is
written, the folder stays resumable (rerun the command), and
KeyboardInterrupt is raised (the CLI exits 130). The embedded cluster's workers
ignore SIGINT, so a Ctrl-C at the terminal (sent to every process of the
group) cannot end a run half-way and have it recorded.
"""

from __future__ import annotations

import contextlib
import copy
import dataclasses
import hashlib
import itertools
import json
import math
import os
import pickle
import sys
import time
import traceback
import uuid
from collections import deque
from collections.abc import Sequence
from pathlib import Path

import numpy as np

from drake_arm.scenario import Scenario, ScenarioError, load_scenario, loads_scenario

RESULTS_NAME = "results.jsonl"
CSV_NAME = "results.csv"
FAILED_FOLDER = "failed"
LOCK_NAME = ".sweep.lock"
SWEEP_KEYS = ("base", "scenario", "set", "grid", "zip", "random", "seeds")
RANDOM_KEYS = ("samples", "seed", "axes")
DISTRIBUTIONS = ("uniform", "loguniform", "normal", "integer", "choice")
STATUSES = ("ok", "error", "crashed")
TARGET_TASK_SECONDS = 1.0  # s, the wall time a batch of tiny runs is sized to
MAX_BATCH = 64  # runs per task at most
TASKS_PER_WORKER = 2  # tasks in flight per worker thread
# Test hook (not a user option): a JSON mapping {"raise": [run ids], "exit": [run ids]} in
# this environment variable makes those runs raise, or kill their worker (os._exit).
TEST_HOOK_ENV = "DRAKE_ARM_SWEEP_TEST_HOOK"
# Run in each worker of the embedded cluster as it starts (Dask's preload, as code).
_WORKER_PRELOAD = "import signal\nsignal.signal(signal.SIGINT, signal.SIG_IGN)\n"


class SweepError(ScenarioError):
    """A sweep file, value or output folder that cannot be used; says which and why."""


@dataclasses.dataclass(frozen=True)
class SweepRun:
    """One run of a sweep: its id, its place in the sweep, its parameters, its scenario."""

    run_id: str  # hash of the run's resolved scenario
    index: int  # 0-based position in the expansion
    params: dict  # path -> value of the run's axes (and "seed" with seeds:), in file order
    scenario: Scenario


@dataclasses.dataclass
class Sweep:
    """A sweep file expanded into validated runs."""

    runs: list[SweepRun]
    grid: tuple[str, ...] = ()  # the grid's paths
    zip: tuple[str, ...] = ()  # the zip's paths
    random: tuple[str, ...] = ()  # the random axes' paths
    seeds: int = 0  # K of seeds: (0: not given)
    label: str = "sweep"  # the file, for messages

    @property
    def axes(self) -> tuple[str, ...]:
        """Every swept path, in file order (grid, zip, random), then "seed" with seeds:."""
        return (*self.grid, *self.zip, *self.random, *(("seed",) if self.seeds else ()))


# -- the sweep file --------------------------------------------------------------------


def load_sweep(filename) -> Sweep:
    """Load a sweep file and expand and validate every run (:class:`SweepError` otherwise)."""
    path = Path(filename)
    raw = read_checked_yaml(path, "sweep file")
    return parse_sweep(raw, folder=path.resolve().parent, label=str(path))


def _drake_style(node):
    """The data with each tagged mapping as Drake's yaml_load gives it (a plain mapping
    with its tag under "_tag"), which the sweep's expansion writes back as YAML."""
    from drake_arm.yaml_input import TaggedMapping

    if isinstance(node, TaggedMapping):
        return {"_tag": node.tag, **{k: _drake_style(v) for k, v in node.items()}}
    if isinstance(node, dict):
        return {k: _drake_style(v) for k, v in node.items()}
    if isinstance(node, list):
        return [_drake_style(item) for item in node]
    return node


def read_checked_yaml(path: Path, what: str):
    """The data of a sweep or tune file, read with the scenario files' limits
    (drake_arm/yaml_input.py: size, nesting, aliases, duplicate keys); a SweepError
    names the file and the problem."""
    import yaml

    from drake_arm.yaml_input import describe_yaml_error, parse_yaml, read_yaml_file

    try:
        text = read_yaml_file(path)
    except ValueError as error:
        raise SweepError(str(error).replace("scenario file", what)) from None
    try:
        return _drake_style(parse_yaml(text))
    except yaml.YAMLError as error:
        raise SweepError(f"{path}: {describe_yaml_error(error, text)}") from None
    except ValueError as error:
        message = str(error).replace("a scenario file", f"a {what}")
        raise SweepError(f"{path}: {message}") from None


def parse_sweep(raw, *, folder=None, label: str = "sweep") -> Sweep:
    """Expand the sweep given as data (the YAML's mapping); ``base:`` and a relative
    ``model`` of ``scenario:`` are relative to ``folder`` (None: the working folder)."""
    folder = Path.cwd() if folder is None else Path(folder)
    if not isinstance(raw, dict):
        raise SweepError(f"{label}: the document = {raw!r} is not allowed: expected a mapping")
    for key in raw:
        if key not in SWEEP_KEYS:
            raise SweepError(
                f"{label}: unknown key {key!r}: allowed keys are {', '.join(SWEEP_KEYS)}"
            )
    base = load_base_scenario(raw, folder, label)
    set_items = path_mapping(raw.get("set", {}), "set", label)
    grid = _axes(raw.get("grid", {}), "grid", label)
    zipped = _axes(raw.get("zip", {}), "zip", label)
    lengths = {len(values) for values in zipped.values()}
    if len(lengths) > 1:
        sizes = ", ".join(f"{path}: {len(values)}" for path, values in zipped.items())
        raise SweepError(f"{label}: zip: the lists must have one length; they have {sizes}")
    random_axes, random_rows = _random(raw.get("random"), label)
    seeds = raw.get("seeds", 0)
    if "seeds" in raw and (isinstance(seeds, bool) or not isinstance(seeds, int) or seeds < 1):
        raise SweepError(f"{label}: seeds = {seeds!r} is not allowed: an integer >= 1")
    sections = [("set", set_items), ("grid", grid), ("zip", zipped), ("random", random_axes)]
    owner: dict[str, str] = {}
    for section, items in sections:
        for path in items:
            if path in owner:
                raise SweepError(f"{label}: {path} is in both {owner[path]} and {section}")
            owner[path] = section
    if seeds and "seed" in owner:
        raise SweepError(f"{label}: seeds: sets the scenario's seed; {owner['seed']} sets it too")

    from pydrake.common.yaml import yaml_dump, yaml_load

    from drake_arm.scenario import save_scenario

    base_raw = yaml_load(data=save_scenario(base))
    for path, value in set_items.items():
        set_path(base_raw, path, value, f"{label}: set.{path}")
    grid_rows = [dict(zip(grid, row, strict=True)) for row in itertools.product(*grid.values())]
    zip_rows = [{}]
    if zipped:
        rows = zip(*zipped.values(), strict=True)
        zip_rows = [dict(zip(zipped, row, strict=True)) for row in rows]
    seed_rows = [{"seed": seed} for seed in range(seeds)] if seeds else [{}]
    runs: list[SweepRun] = []
    seen: dict[str, int] = {}
    combos = itertools.product(grid_rows, zip_rows, random_rows or [{}], seed_rows)
    for index, parts in enumerate(combos):
        params = {key: value for part in parts for key, value in part.items()}
        where = f"{label}: run {index + 1} ({_describe_params(params)})"
        data = copy.deepcopy(base_raw)
        for path, value in params.items():
            section = owner.get(path, "seeds")
            set_path(data, path, value, f"{label}: {section}.{path}")
        # The id: a hash of the run's whole scenario data (canonical JSON, which is faster
        # than YAML; the loader then reads the same data).
        text = json.dumps(data, sort_keys=True, separators=(",", ":"))
        run_id = hashlib.sha256(text.encode()).hexdigest()[:16]
        if run_id in seen:
            raise SweepError(
                f"{where}: the same scenario as run {seen[run_id] + 1}: give each value once"
            )
        seen[run_id] = index
        data["name"] = f"{base.name}-{run_id}"
        try:
            scenario = loads_scenario(yaml_dump(data), folder=folder, label=where)
        except ScenarioError as error:
            raise SweepError(str(error)) from None
        runs.append(SweepRun(run_id=run_id, index=index, params=params, scenario=scenario))
    return Sweep(
        runs=runs,
        grid=tuple(grid),
        zip=tuple(zipped),
        random=tuple(random_axes),
        seeds=seeds,
        label=label,
    )


def load_base_scenario(raw: dict, folder: Path, label: str) -> Scenario:
    if ("base" in raw) == ("scenario" in raw):
        raise SweepError(
            f"{label}: give the base scenario as base: FILE or scenario: {{...}} (one of the two)"
        )
    if "base" in raw:
        base = raw["base"]
        if not isinstance(base, str) or not base:
            raise SweepError(f"{label}: base = {base!r} is not allowed: a scenario file's path")
        try:
            return load_scenario(folder / base)
        except ScenarioError as error:
            raise SweepError(f"{label}: base: {error}") from None
    inline = raw["scenario"]
    if not isinstance(inline, dict):
        raise SweepError(f"{label}: scenario = {inline!r} is not allowed: expected a mapping")
    from pydrake.common.yaml import yaml_dump

    try:
        return loads_scenario(yaml_dump(inline), folder=folder, label=f"{label}: scenario")
    except ScenarioError as error:
        raise SweepError(str(error)) from None


def _check_path(path, section: str, label: str) -> str:
    if not isinstance(path, str) or not path or any(not part for part in path.split(".")):
        raise SweepError(
            f"{label}: {section}: the path {path!r} is not allowed: a dotted path into the "
            "scenario such as controller.horizon"
        )
    if path.split(".")[0] == "name":
        raise SweepError(f"{label}: {section}.{path}: the runs' names are their ids")
    return path


def path_mapping(node, section: str, label: str) -> dict:
    if not isinstance(node, dict):
        raise SweepError(
            f"{label}: {section} = {node!r} is not allowed: expected a mapping of paths"
        )
    return {_check_path(path, section, label): value for path, value in node.items()}


def _axes(node, section: str, label: str) -> dict[str, list]:
    axes = path_mapping(node, section, label)
    for path, values in axes.items():
        if not isinstance(values, list) or not values:
            raise SweepError(
                f"{label}: {section}.{path} = {values!r} is not allowed: a non-empty list of values"
            )
        texts = [json.dumps(value, sort_keys=True) for value in values]
        for i, text in enumerate(texts):
            if text in texts[:i]:
                raise SweepError(
                    f"{label}: {section}.{path} lists {values[i]!r} twice: give each value once"
                )
    return axes


def _random(node, label: str) -> tuple[dict, list[dict]]:
    """The random axes (path -> distribution) and the drawn rows (seeded)."""
    if node is None:
        return {}, []
    if not isinstance(node, dict):
        raise SweepError(
            f"{label}: random = {node!r} is not allowed: a mapping {{samples, seed, axes}}"
        )
    for key in node:
        if key not in RANDOM_KEYS:
            raise SweepError(
                f"{label}: unknown key 'random.{key}': allowed keys are {', '.join(RANDOM_KEYS)}"
            )
    samples, seed = node.get("samples"), node.get("seed", 0)
    if isinstance(samples, bool) or not isinstance(samples, int) or samples < 1:
        raise SweepError(f"{label}: random.samples = {samples!r} is not allowed: an integer >= 1")
    if isinstance(seed, bool) or not isinstance(seed, int) or seed < 0:
        raise SweepError(f"{label}: random.seed = {seed!r} is not allowed: an integer >= 0")
    axes = path_mapping(node.get("axes", {}), "random.axes", label)
    if not axes:
        raise SweepError(f"{label}: random.axes is empty: give at least one path")
    rng = np.random.default_rng(seed)
    columns = {}
    for path, spec in axes.items():
        columns[path] = draw(rng, spec, samples, f"{label}: random.axes.{path}")
    rows = [{path: columns[path][i] for path in axes} for i in range(samples)]
    return axes, rows


def draw(rng, spec, size: int, where: str) -> list:
    """``size`` values of the distribution ``{name: args}`` (module docstring), as Python
    numbers, drawn in one call per axis (so a file's draws depend only on its seed)."""
    if not isinstance(spec, dict) or len(spec) != 1:
        raise SweepError(
            f"{where} = {spec!r} is not allowed: one distribution such as {{uniform: [0.5, 1.5]}} "
            f"({', '.join(DISTRIBUTIONS)})"
        )
    ((name, args),) = spec.items()
    if name not in DISTRIBUTIONS:
        raise SweepError(
            f"{where}: the distribution {name!r} is not allowed: choose one of "
            + ", ".join(DISTRIBUTIONS)
        )
    if name == "choice":
        if not isinstance(args, list) or not args:
            raise SweepError(f"{where}.choice = {args!r} is not allowed: a non-empty list")
        return [copy.deepcopy(args[i]) for i in rng.integers(0, len(args), size=size)]
    if isinstance(args, list):  # YAML 1.1 reads 1.0e5 (no sign) as text, as the scenarios do
        args = [_yaml_number(a) for a in args]
    numbers = isinstance(args, list) and len(args) == 2
    numbers = numbers and all(
        isinstance(a, int | float) and not isinstance(a, bool) and math.isfinite(a) for a in args
    )
    if not numbers:
        raise SweepError(f"{where}.{name} = {args!r} is not allowed: give two finite numbers")
    a, b = args
    if name == "normal":
        if not b > 0:
            raise SweepError(f"{where}.normal = {args!r} is not allowed: [mean, std] with std > 0")
        return [float(v) for v in rng.normal(a, b, size=size)]
    if name == "integer":
        if not (isinstance(a, int) and isinstance(b, int) and a <= b):
            raise SweepError(
                f"{where}.integer = {args!r} is not allowed: [low, high], integers, low <= high"
            )
        return [int(v) for v in rng.integers(a, b + 1, size=size)]
    if not a < b or (name == "loguniform" and not a > 0):
        bound = "0 < low < high" if name == "loguniform" else "low < high"
        raise SweepError(f"{where}.{name} = {args!r} is not allowed: [low, high] with {bound}")
    if name == "loguniform":
        return [float(v) for v in np.exp(rng.uniform(math.log(a), math.log(b), size=size))]
    return [float(v) for v in rng.uniform(a, b, size=size)]


def _yaml_number(value):
    """A number written as YAML 1.1 reads it as text (1.0e5) is that number."""
    if isinstance(value, str):
        try:
            return float(value)
        except ValueError:
            return value
    return value


def set_path(data: dict, path: str, value, where: str) -> None:
    """Set ``path`` (dotted; numbers index lists from 1) in the scenario's YAML data.

    A mapping left out (e.g. ``faults.plant_arm``) is created, with its defaults; the
    scenario's loader then checks the keys and the value."""
    parts = path.split(".")
    node = data
    for depth, part in enumerate(parts):
        prefix = ".".join(parts[:depth]) or "the scenario"
        if isinstance(node, list):
            if not part.isdigit() or not 1 <= int(part) <= len(node):
                raise SweepError(
                    f"{where}: {prefix} has {len(node)} entries: {part!r} is not an index from "
                    f"1 to {len(node)}"
                )
            key = int(part) - 1
        elif isinstance(node, dict):
            key = part
        else:
            raise SweepError(f"{where}: {prefix} = {node!r} has no entry {part!r}")
        if depth == len(parts) - 1:
            node[key] = copy.deepcopy(value)
            return
        child = node.get(key) if isinstance(node, dict) else node[key]
        if child is None:
            if parts[depth + 1].isdigit():
                whole = ".".join(parts[: depth + 1])
                raise SweepError(
                    f"{where}: {whole} is not set in the base scenario (the model's): set the "
                    f"whole list ({whole}: [...]) in the base or in set:"
                )
            child = node[key] = {}
        node = child


def _describe_params(params: dict) -> str:
    if not params:
        return "the base scenario"
    return ", ".join(f"{path} = {value!r}" for path, value in params.items())


def first_line(error: Exception) -> str:
    text = str(error).strip()
    return text.splitlines()[0] if text else type(error).__name__


# -- the runs, on a worker ---------------------------------------------------------------


class PickledCall:
    """Pickled, a call: unpickling it (``pickle.loads`` on a worker) runs ``fn(*args)``.

    Dask's scheduler unpickles the task graph; a task ``pickle.loads(bytes)`` holds
    nothing it must import, so the scheduler needs no drake_arm."""

    def __init__(self, fn, *args):
        self.fn, self.args = fn, args

    def __reduce__(self):
        return (self.fn, self.args)


def _worker_label() -> str:
    try:
        from distributed import get_worker

        return get_worker().address
    except (ImportError, ValueError):
        return f"local pid {os.getpid()}"


def run_batch(items: Sequence[tuple[str, Scenario]]) -> list[dict]:
    """Run ``(run_id, scenario)`` pairs one after the other; one record each (status ok or
    error, metrics, error text, worker, elapsed, version). What a task does on a worker."""
    from drake_arm import __version__, metrics
    from drake_arm.diagram import SimulateClosedLoop

    hook = json.loads(os.environ.get(TEST_HOOK_ENV) or "{}")
    worker = _worker_label()
    records = []
    for run_id, scenario in items:
        start = time.perf_counter()
        if run_id in hook.get("exit", ()):
            os._exit(70)  # the test of a worker that dies (as a segfault would kill it)
        record = {"run_id": run_id, "status": "ok", "metrics": None, "error": None}
        try:
            if run_id in hook.get("raise", ()):
                raise RuntimeError("the sweep's test hook made this run raise")
            record["metrics"] = json_safe(metrics.metrics_from_run(SimulateClosedLoop(scenario)))
        except Exception as error:
            record.update(
                status="error",
                error=f"{type(error).__name__}: {first_line(error)}",
                traceback=traceback.format_exc(),
            )
        record.update(worker=worker, elapsed=time.perf_counter() - start, version=__version__)
        records.append(record)
    return records


def json_safe(value):
    """NaN and inf as None, tuples and numpy numbers as lists and floats (for JSON)."""
    if isinstance(value, dict):
        return {key: json_safe(item) for key, item in value.items()}
    if isinstance(value, list | tuple):
        return [json_safe(item) for item in value]
    if isinstance(value, np.generic):
        value = value.item()
    if isinstance(value, float) and not math.isfinite(value):
        return None
    return value


# -- the results folder ------------------------------------------------------------------


def read_results(path) -> list[dict]:
    """The records of ``results.jsonl`` (none if it does not exist). A last line cut short
    (the driver killed while writing it) is left out; any other bad line is an error."""
    path = Path(path)
    if not path.exists():
        return []
    text = path.read_text(encoding="utf-8")
    lines = text.split("\n")
    records = []
    for number, line in enumerate(lines, start=1):
        if not line.strip():
            continue
        try:
            record = json.loads(line)
        except json.JSONDecodeError:
            if number == len(lines):  # no newline after it: cut short
                continue
            raise SweepError(f"{path}: line {number} is not a JSON record") from None
        if not isinstance(record, dict) or "run_id" not in record:
            raise SweepError(f"{path}: line {number} is not a run's record")
        records.append(record)
    return records


def _open_results(path: Path):
    """``results.jsonl`` opened for appending, after cutting off a last line cut short."""
    if path.exists():
        data = path.read_bytes()
        if data and not data.endswith(b"\n"):
            with path.open("r+b") as stream:
                stream.truncate(data.rfind(b"\n") + 1)
    return path.open("a", encoding="utf-8")


def _written_names() -> tuple[str, ...]:
    from drake_arm.sweep_plots import PLOT_NAMES

    return (RESULTS_NAME, CSV_NAME, *PLOT_NAMES)


def check_sweep_out(out_dir, inputs: Sequence = ()) -> Path:
    """``out_dir`` checked and created (as for ``run``) and holding none of ``inputs`` under
    a name the sweep writes; a SweepError names ``--out``."""
    from drake_arm.outputs import check_out_dir

    try:
        path = check_out_dir(out_dir)
    except ValueError as error:
        raise SweepError(str(error)) from None
    written = {(path / name).resolve() for name in _written_names()}
    failed = (path / FAILED_FOLDER).resolve()
    for item in inputs:
        item = Path(item).resolve()
        if item in written or item.parent == failed:
            raise SweepError(
                f"--out {out_dir} holds the input {item}, which the sweep would overwrite: "
                "choose another folder"
            )
    return path


@contextlib.contextmanager
def locked_folder(out: Path):
    """One sweep at a time writes a folder (two would record runs twice)."""
    import fcntl

    with (out / LOCK_NAME).open("w") as lock:
        try:
            fcntl.flock(lock, fcntl.LOCK_EX | fcntl.LOCK_NB)
        except OSError:
            raise SweepError(
                f"--out {out}: another drake-arm sweep is writing this folder"
            ) from None
        yield


def _clear(out: Path) -> None:
    """--restart: the files a sweep wrote there (nothing else)."""
    for name in _written_names():
        with contextlib.suppress(FileNotFoundError):
            (out / name).unlink()
    failed = out / FAILED_FOLDER
    if failed.is_dir():
        for child in failed.glob("*.yaml"):
            child.unlink()
        with contextlib.suppress(OSError):
            failed.rmdir()


# -- the driver --------------------------------------------------------------------------


@dataclasses.dataclass
class SweepSummary:
    """What a finished sweep holds: one record per run of the sweep, and its files."""

    records: list[dict]  # in the sweep's order, the last record of each run
    skipped: int  # runs already recorded before this call (resumed)
    files: list[Path]

    def count(self, status: str) -> int:
        return sum(1 for record in self.records if record["status"] == status)


class _Engine:
    """A Dask client, and the embedded cluster it runs on (None for ``--address``)."""

    def __init__(self, client, cluster=None):
        self.client, self.cluster = client, cluster
        self.stopped = False

    def stop_now(self) -> None:
        """End the embedded cluster's workers at once (SIGTERM), runs and all; closing it
        otherwise waits seconds for the runs in progress."""
        if self.cluster is None:
            return
        self.stopped = True
        import logging

        logging.getLogger("distributed").setLevel(logging.CRITICAL)  # the closed connections
        for nanny in list(self.cluster.workers.values()):
            nanny.auto_restart = False  # the nanny would start the worker again
            with contextlib.suppress(Exception):
                nanny.process.process.terminate()


def local_cluster(workers: int | None = None):
    """The embedded cluster: ``workers`` (default: the cores) single-threaded worker
    processes that ignore SIGINT."""
    import logging

    import dask
    from distributed import LocalCluster

    # The driver gives a run whose worker died one more try on its own (_drive), and each
    # worker is handed only the task it runs (saturation 1), so a worker that dies takes
    # no queued, innocent task with it.
    config = {
        "distributed.scheduler.allowed-failures": 0,
        "distributed.scheduler.worker-saturation": 1.0,
    }
    with dask.config.set(config):
        return LocalCluster(
            n_workers=workers or os.cpu_count() or 1,
            threads_per_worker=1,
            processes=True,
            dashboard_address=None,
            preload=[_WORKER_PRELOAD],
            silence_logs=logging.CRITICAL,
        )


@contextlib.contextmanager
def connect(address: str | None, workers: int | None):
    """The client of the cluster at ``address``, or of an embedded :func:`local_cluster`."""
    from distributed import Client

    if address is not None:
        try:
            client = Client(address, timeout="20s")
        except (OSError, TimeoutError) as error:
            reason = first_line(error)
            raise SweepError(f"--address {address}: cannot connect ({reason})") from None
        with contextlib.closing(client):
            yield _Engine(client)
        return
    cluster = local_cluster(workers)
    engine = None
    try:
        with Client(cluster) as client:
            engine = _Engine(client, cluster)
            yield engine
    finally:
        # Every result is written by now: a slow shutdown (Dask's nannies can take seconds to
        # see a worker that was ended) must not fail the sweep, nor delay a Ctrl-C.
        stopped = engine is not None and engine.stopped
        with contextlib.suppress(TimeoutError, OSError):
            cluster.close(timeout=1 if stopped else 10)


def _batch_size(elapsed: deque) -> int:
    if not elapsed:
        return 1
    mean = sum(elapsed) / len(elapsed)
    return int(min(MAX_BATCH, max(1, TARGET_TASK_SECONDS // max(mean, 1e-3))))


def run_sweep(
    sweep: Sweep,
    out_dir,
    *,
    address: str | None = None,
    workers: int | None = None,
    restart: bool = False,
    progress: bool = True,
    inputs: Sequence = (),
) -> SweepSummary:
    """Run the sweep's runs not yet recorded in ``out_dir`` (all of them with ``restart``),
    then write results.csv and the plots (module docstring). Ctrl-C: KeyboardInterrupt,
    with every run finished until then recorded."""
    if workers is not None and (isinstance(workers, bool) or workers < 1):
        raise SweepError(f"--workers {workers!r} is not allowed: an integer >= 1")
    if workers is not None and address is not None:
        raise SweepError("--workers is the embedded cluster's; with --address the cluster's own")
    out = check_sweep_out(out_dir, inputs)
    with locked_folder(out):
        if restart:
            _clear(out)
        results = out / RESULTS_NAME
        done = {record["run_id"] for record in read_results(results)}
        todo = [run for run in sweep.runs if run.run_id not in done]
        skipped = len(sweep.runs) - len(todo)
        if todo:
            _drive(sweep, todo, out, address=address, workers=workers, progress=progress)
        latest = {record["run_id"]: record for record in read_results(results)}
        records = [_with_index(latest[run.run_id], run) for run in sweep.runs]
        from drake_arm.sweep_plots import write_sweep_plots

        files = [results, write_results_csv(out / CSV_NAME, records)]
        files += write_sweep_plots(out, sweep, records)
        return SweepSummary(records=records, skipped=skipped, files=files)


def _with_index(record: dict, run: SweepRun) -> dict:
    # A record of an earlier sweep of the same run: this sweep's place and parameters.
    return {**record, "index": run.index, "params": run.params}


def _drive(sweep, todo, out: Path, *, address, workers, progress) -> None:
    from distributed import KilledWorker
    from tqdm import tqdm

    from drake_arm import __version__
    from drake_arm.interrupts import CatchInterrupt
    from drake_arm.scenario import save_scenario

    token = uuid.uuid4().hex[:8]
    # A dead worker fails every task it held, not only the killer's: the runs of a dead
    # task become suspects, and each suspect runs alone on the cluster (nothing else in
    # flight), so that a death then is its own.
    queue, suspects = deque(todo), deque()
    pending: dict = {}  # future -> the runs of its task
    elapsed: deque = deque(maxlen=50)  # s, the last runs' times (batch sizes)
    counts = dict.fromkeys(STATUSES, 0)
    alone: set = set()  # the futures of suspects running alone

    def submit(client, runs):
        payload = pickle.dumps(PickledCall(run_batch, [(r.run_id, r.scenario) for r in runs]))
        key = f"drake-arm-sweep-{token}-{runs[0].run_id}-{len(runs)}"
        future = client.submit(pickle.loads, payload, key=key, pure=False)
        pending[future] = runs
        return future

    def record(stream, run, entry):
        if entry["status"] != "ok":  # its scenario first: a line in results.jsonl has its file
            (out / FAILED_FOLDER).mkdir(exist_ok=True)
            save_scenario(run.scenario, out / FAILED_FOLDER / f"{run.run_id}.yaml")
        line = {"run_id": run.run_id, "index": run.index, "params": run.params, **entry}
        stream.write(json.dumps(json_safe(line), allow_nan=False) + "\n")
        stream.flush()
        counts[entry["status"]] += 1
        bar.update(1)
        bar.set_postfix({k: v for k, v in counts.items() if v}, refresh=False)

    total, finished = len(sweep.runs), len(sweep.runs) - len(todo)
    with (
        CatchInterrupt() as stop,
        tqdm(total=total, initial=finished, unit="run", disable=not progress, file=sys.stderr,
             dynamic_ncols=True, desc="sweep") as bar,
        connect(address, workers) as engine,
        _open_results(out / RESULTS_NAME) as stream,
    ):  # fmt: skip
        client = engine.client
        threads = sum(client.nthreads().values()) or 1
        while (queue or suspects or pending) and not stop.requested:
            if suspects:
                if not pending:
                    alone.add(submit(client, [suspects.popleft()]))
            else:
                while len(pending) < TASKS_PER_WORKER * threads and queue:
                    size = _batch_size(elapsed)
                    submit(client, [queue.popleft() for _ in range(min(size, len(queue)))])
            ready = [future for future in pending if future.done()]
            if not ready:
                time.sleep(0.02)
                continue
            for future in ready:
                runs = pending.pop(future)
                try:
                    entries = future.result()
                except Exception as error:  # the worker died (KilledWorker), or the task
                    if stop.requested:
                        break
                    died = isinstance(error, KilledWorker)
                    if len(runs) > 1 or (died and future not in alone):  # each, alone
                        suspects.extend(runs)
                        continue
                    entries = [
                        {
                            "status": "crashed" if died else "error",
                            "metrics": None,
                            "error": f"{type(error).__name__}: {first_line(error)}"
                            + (": the worker running this run died" if died else ""),
                            "worker": None,
                            "elapsed": None,
                            "version": __version__,
                        }
                    ]
                finally:
                    alone.discard(future)
                    future.release()
                if stop.requested:
                    break
                for run, entry in zip(runs, entries, strict=True):
                    record(stream, run, entry)
                    if entry["status"] == "ok" and entry.get("elapsed") is not None:
                        elapsed.append(entry["elapsed"])
        if stop.requested:
            client.cancel(list(pending))
            pending.clear()
            engine.stop_now()
    if stop.requested:
        raise KeyboardInterrupt


# -- results.csv ------------------------------------------------------------------------


def flatten(value, prefix: str = "", out: dict | None = None) -> dict:
    """Flat columns of nested data: ``{"error": {"rms": [a, b]}}`` ->
    ``{"error.rms.1": a, "error.rms.2": b}`` (list entries counted from 1)."""
    out = {} if out is None else out
    if isinstance(value, dict):
        for key, item in value.items():
            flatten(item, f"{prefix}.{key}" if prefix else str(key), out)
    elif isinstance(value, list | tuple):
        for i, item in enumerate(value, start=1):
            flatten(item, f"{prefix}.{i}", out)
    else:
        out[prefix] = value
    return out


def write_results_csv(path, records: Sequence[dict]) -> Path:
    """One row per record: run_id, index, status, the parameters, the metrics, then the error,
    worker, elapsed and version (written atomically)."""
    import csv
    import io

    rows = []
    for record in records:
        row = {"run_id": record["run_id"], "index": record.get("index"), "status": record["status"]}
        flatten(record.get("params") or {}, "", row)
        metrics = dict(record.get("metrics") or {})
        metrics.pop("joint_names", None)
        flatten(metrics, "", row)
        for key in ("error", "worker", "elapsed", "version"):
            row[f"run.{key}"] = record.get(key)
        rows.append(row)
    columns: dict[str, None] = {}
    for row in rows:
        columns.update(dict.fromkeys(row))
    buffer = io.StringIO()
    writer = csv.DictWriter(buffer, fieldnames=list(columns), lineterminator="\n")
    writer.writeheader()
    writer.writerows(rows)
    from drake_arm.outputs import write_text_atomic

    return write_text_atomic(path, buffer.getvalue())


__all__ = [
    "Sweep",
    "SweepError",
    "SweepRun",
    "SweepSummary",
    "flatten",
    "load_sweep",
    "parse_sweep",
    "read_results",
    "run_batch",
    "run_sweep",
    "write_results_csv",
]
