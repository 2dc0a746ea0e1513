"""Sweeps (drake_arm/sweep.py): the expansion of a sweep file, its errors, and real runs on
a real Dask LocalCluster of two worker processes (no mock): the results equal serial runs of
the same scenarios, a run that raises and a run that kills its worker are recorded while the
others finish, and a sweep stopped by Ctrl-C or kill -9 resumes with no run lost or repeated.
"""

import json
import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pytest

from drake_arm.cli import main
from drake_arm.diagram import SimulateClosedLoop
from drake_arm.metrics import metrics_from_run
from drake_arm.scenario import load_scenario
from drake_arm.sweep import (
    TEST_HOOK_ENV,
    SweepError,
    flatten,
    load_sweep,
    local_cluster,
    parse_sweep,
    read_results,
    run_sweep,
)

ROOT = Path(__file__).resolve().parents[1]
WALL_CLOCK = ("wall_time", "solve_time")  # machine-dependent entries of a run's metrics

# Tiny runs: the PID of Table 2 (0.3 s), and the NMPC with N = 3 at dt = 0.1 s (0.5 s).
PID_SWEEP = """
scenario:
  controller: !PidSpec {dt: 0.01}
  duration: 0.3
grid:
  controller.kp.1: [300.0, 400.0, 500.0]
zip:
  controller.kd.2: [10.0, 20.0]
  controller.ki.2: [50.0, 100.0]
seeds: 2
"""


def write(path: Path, text: str) -> Path:
    path.write_text(text)
    return path


def deterministic(record: dict) -> dict:
    return {key: value for key, value in record.items() if key not in WALL_CLOCK}


def serial_metrics(scenario) -> dict:
    """The reference: the run made in this process, as `drake-arm run` makes it."""
    return json.loads(json.dumps(metrics_from_run(SimulateClosedLoop(scenario))))


# -- the sweep file ---------------------------------------------------------------------


def test_grid_zip_and_seeds_expand_into_every_combination(tmp_path):
    sweep = load_sweep(write(tmp_path / "s.yaml", PID_SWEEP))
    assert len(sweep.runs) == 3 * 2 * 2
    assert sweep.axes == ("controller.kp.1", "controller.kd.2", "controller.ki.2", "seed")
    expected = [
        (kp, kd, ki, seed)
        for kp in (300.0, 400.0, 500.0)
        for kd, ki in ((10.0, 50.0), (20.0, 100.0))
        for seed in (0, 1)
    ]
    for run, (kp, kd, ki, seed) in zip(sweep.runs, expected, strict=True):
        spec = run.scenario.controller
        assert spec.kind == "pid" and run.scenario.duration == 0.3
        assert (spec.kp, spec.kd, spec.ki) == ([kp, 400.0], [20.0, kd], [100.0, ki])
        assert run.scenario.seed == seed
        assert run.params == {
            "controller.kp.1": kp, "controller.kd.2": kd, "controller.ki.2": ki, "seed": seed
        }  # fmt: skip
        assert run.scenario.name == f"default-{run.run_id}"
    ids = [run.run_id for run in sweep.runs]
    assert len(set(ids)) == len(ids)
    assert [r.run_id for r in load_sweep(tmp_path / "s.yaml").runs] == ids  # stable ids


def test_a_run_has_the_same_id_in_any_sweep_that_makes_it(tmp_path):
    # The id hashes the run's scenario: the same run by another way of writing the sweep.
    a = load_sweep(write(tmp_path / "a.yaml", PID_SWEEP))
    b = parse_sweep(
        {
            "scenario": {"controller": {"_tag": "!PidSpec", "dt": 0.01, "kd": [20.0, 10.0]}},
            "set": {"duration": 0.3, "controller.ki.2": 50.0, "seed": 1},
            "grid": {"controller.kp.1": [500.0, 400.0]},
        }
    )
    by_params = {tuple(r.params.values()): r.run_id for r in a.runs}
    assert [r.run_id for r in b.runs] == [
        by_params[(500.0, 10.0, 50.0, 1)],
        by_params[(400.0, 10.0, 50.0, 1)],
    ]


def test_random_axes_are_drawn_from_their_seed(tmp_path):
    text = """
scenario: {duration: 0.5}
random:
  samples: 5
  seed: 7
  axes:
    faults.plant_arm.M2: {uniform: [0.5, 1.5]}
    controller.R.1: {loguniform: [1.0e-4, 1.0e-2]}
    controller.horizon: {integer: [3, 6]}
seeds: 2
"""
    sweep = load_sweep(write(tmp_path / "r.yaml", text))
    assert len(sweep.runs) == 10
    # Independent reference: numpy's generator of that seed, one draw per axis in file order.
    rng = np.random.default_rng(7)
    mass = rng.uniform(0.5, 1.5, size=5)
    r1 = np.exp(rng.uniform(np.log(1e-4), np.log(1e-2), size=5))
    horizon = rng.integers(3, 7, size=5)
    for i, run in enumerate(sweep.runs):
        k = i // 2
        assert run.scenario.faults.plant_arm.M2 == mass[k]
        assert run.scenario.faults.plant_arm.M1 == 1.0  # the rest of plant_arm: defaults
        assert run.scenario.arm.M2 == 1.0  # the controller's model is unchanged
        assert run.scenario.controller.R == [r1[k], 1e-3]
        assert run.scenario.controller.horizon == horizon[k]
        assert run.scenario.seed == i % 2
    again = load_sweep(tmp_path / "r.yaml")
    assert [r.run_id for r in again.runs] == [r.run_id for r in sweep.runs]
    other = load_sweep(write(tmp_path / "r2.yaml", text.replace("seed: 7", "seed: 8")))
    assert other.runs[0].scenario.faults.plant_arm.M2 != mass[0]


def test_base_file_is_relative_to_the_sweep_file(tmp_path):
    (tmp_path / "sub").mkdir()
    write(tmp_path / "sub" / "pid.yaml", "controller: !PidSpec {kp: 350.0}\nduration: 0.3\n")
    sweep = load_sweep(write(tmp_path / "sweep.yaml", "base: sub/pid.yaml\nseeds: 2\n"))
    assert [run.scenario.controller.kp for run in sweep.runs] == [[350.0]] * 2  # every joint


BAD_SWEEPS = [
    ("scenario: {}\ngrid: {controller.horizn: [3, 5]}\n", ["controller.horizn", "NmpcSpec"]),
    ("scenario: {}\ngrid: {controller.horizon: [3, 0]}\n", ["controller.horizon = 0", "run 2"]),
    ("scenario: {}\ngrid: {controller.horizon: [3, 3]}\n", ["grid.controller.horizon", "twice"]),
    ("scenario: {}\ngrid: {controller.horizon: []}\n", ["grid.controller.horizon", "non-empty"]),
    ("scenario: {}\ngrid: {controller.Q.5: [1.0]}\n", ["controller.Q", "4 entries", "'5'"]),
    ("scenario: {}\nzip: {controller.horizon: [3, 5], duration: [1.0]}\n", ["zip", "one length"]),
    ("scenario: {}\nseeds: 0\n", ["seeds = 0"]),
    ("scenario: {}\nseeds: 2\nset: {seed: 3}\n", ["seeds", "set"]),
    ("scenario: {}\ngrids: {}\n", ["unknown key 'grids'"]),
    ("grid: {duration: [1.0]}\n", ["base: FILE or scenario:"]),
    ("base: missing.yaml\n", ["base", "missing.yaml", "does not exist"]),
    ("scenario: {controller: {horizon: 0}}\n", ["scenario", "horizon = 0"]),
    ("scenario: {}\nset: {controller.torque_limit.1: 5.0}\n", ["controller.torque_limit", "whole"]),
    ("scenario: {}\nrandom: {samples: 3, axes: {duration: {uniform: [2.0, 1.0]}}}\n",
     ["random.axes.duration.uniform", "low < high"]),
    ("scenario: {}\nrandom: {samples: 3, axes: {duration: {beta: [1, 2]}}}\n", ["'beta'"]),
    ("scenario: {}\nrandom: {samples: 0, axes: {duration: {uniform: [1, 2]}}}\n", ["samples = 0"]),
    ("scenario: {}\ngrid: {name: [a, b]}\n", ["grid.name"]),
    ("scenario: {}\ngrid: {controller.horizon: [3, 5]}\nzip: {controller.horizon: [8]}\n",
     ["controller.horizon is in both grid and zip"]),
    # Read with the scenario files' limits (drake_arm/yaml_input.py):
    ("scenario: {}\ngrid: {duration: [1.0]}\ngrid: {duration: [2.0]}\n",
     ["duplicate key 'grid' at line 3 (first at line 2)"]),
    ("a: &a [1, 1]\nb: &b [*a, *a]\nc: &c [*b, *b]\nd: &d [*c, *c]\ne: [*d, *d, *d, *d, *d]\n"
     * 1 + "f: [*e]\n", ["line 6"]),
    ("scenario: {}\ngrid: {duration: [1.0\n", ["not valid YAML at line"]),
]  # fmt: skip


@pytest.mark.parametrize(("text", "words"), BAD_SWEEPS)
def test_bad_sweep_files_name_the_field(tmp_path, text, words):
    path = write(tmp_path / "bad.yaml", text)
    with pytest.raises(SweepError) as error:
        load_sweep(path)
    message = str(error.value)
    assert "\n" not in message and message.startswith(str(path)), message
    for word in words:
        assert word in message, message


def test_a_directory_or_fifo_as_sweep_file_is_said_to_be_one(tmp_path):
    with pytest.raises(SweepError, match="sweep file .* is a directory"):
        load_sweep(tmp_path)
    fifo = tmp_path / "pipe.yaml"
    os.mkfifo(fifo)
    with pytest.raises(SweepError, match="sweep file .* is not a regular file"):
        load_sweep(fifo)


def test_bad_sweep_on_the_cli_is_one_line_and_exit_2(tmp_path, capsys):
    path = write(tmp_path / "bad.yaml", BAD_SWEEPS[1][0])
    assert main(["sweep", str(path), "--out", str(tmp_path / "out")]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and "controller.horizon = 0" in err[0], err
    assert not (tmp_path / "out").exists()  # nothing ran, nothing written
    good = write(tmp_path / "good.yaml", PID_SWEEP)
    assert main(["sweep", str(good), "--out", str(tmp_path / "o"), "--workers", "0"]) == 2
    assert main(["sweep", str(good), "--out", str(good)]) == 2  # a file, not a folder
    assert "is a file" in capsys.readouterr().err


def test_flat_columns_count_list_entries_from_one():
    assert flatten({"error": {"rms": [1.0, 2.0]}, "controller.kp.1": 3.0, "x": None}) == {
        "error.rms.1": 1.0,
        "error.rms.2": 2.0,
        "controller.kp.1": 3.0,
        "x": None,
    }


# -- real runs on a real cluster --------------------------------------------------------

FAILING_SWEEP = """
scenario:
  controller: !PidSpec {dt: 0.01}
  duration: 0.2  # not a run of the other sweeps (the same run has the same id)
grid:
  controller.kp.1: [300.0, 350.0, 400.0, 450.0, 500.0, 550.0]
"""
NMPC_SWEEP = """
scenario:
  controller: {horizon: 3, dt: 0.1}
  duration: 0.5
grid:
  controller.Q.1: [55.0, 500.0]
"""


@pytest.fixture(scope="module")
def failing(tmp_path_factory):
    """The failing sweep's runs 2 and 5 raise and kill their worker (the test hook)."""
    folder = tmp_path_factory.mktemp("failing")
    return load_sweep(write(folder / "failing.yaml", FAILING_SWEEP))


@pytest.fixture(scope="module")
def cluster(failing):
    """A real LocalCluster of 2 worker processes (the embedded engine's), whose workers
    see the test hook (set before they start)."""
    hook = {"raise": [failing.runs[1].run_id], "exit": [failing.runs[4].run_id]}
    old = os.environ.get(TEST_HOOK_ENV)
    os.environ[TEST_HOOK_ENV] = json.dumps(hook)
    engine = local_cluster(2)
    try:
        yield engine
    finally:
        engine.close()
        if old is None:
            del os.environ[TEST_HOOK_ENV]
        else:
            os.environ[TEST_HOOK_ENV] = old


@pytest.mark.slow
def test_distributed_results_equal_serial_runs(tmp_path, cluster):
    pid = load_sweep(write(tmp_path / "pid.yaml", PID_SWEEP))
    nmpc = load_sweep(write(tmp_path / "nmpc.yaml", NMPC_SWEEP))
    for sweep, out in ((pid, tmp_path / "pid"), (nmpc, tmp_path / "nmpc")):
        summary = run_sweep(sweep, out, address=cluster.scheduler_address, progress=False)
        assert [r["run_id"] for r in summary.records] == [r.run_id for r in sweep.runs]
        assert summary.count("ok") == len(sweep.runs)
        for run, record in zip(sweep.runs, summary.records, strict=True):
            assert deterministic(record["metrics"]) == deterministic(serial_metrics(run.scenario))
            assert record["params"] == run.params and record["worker"].startswith("tcp://")
        lines = (out / "results.csv").read_text().splitlines()
        assert len(lines) == 1 + len(sweep.runs)
        header = lines[0].split(",")
        assert {"run_id", "status", "error.rms.1", "error.rms.2"} <= set(header)
        row = dict(zip(header, lines[1].split(","), strict=True))
        first = summary.records[0]
        assert float(row["error.rms.2"]) == first["metrics"]["error"]["rms"][1]
    assert summary.records[1]["metrics"]["solve_time"]["mean"] > 0  # the NMPC's solves


@pytest.mark.slow
def test_a_raising_run_and_a_killed_worker_are_recorded_while_the_others_finish(
    tmp_path, cluster, failing
):
    out = tmp_path / "out"
    summary = run_sweep(failing, out, address=cluster.scheduler_address, progress=False)
    statuses = [record["status"] for record in summary.records]
    assert statuses == ["ok", "error", "ok", "ok", "crashed", "ok"]
    raised, crashed = summary.records[1], summary.records[4]
    assert "test hook" in raised["error"] and "Traceback" in raised["traceback"]
    assert "KilledWorker" in crashed["error"] and crashed["metrics"] is None
    for run in (failing.runs[1], failing.runs[4]):  # reproducible with drake-arm run
        assert load_scenario(out / "failed" / f"{run.run_id}.yaml") == run.scenario
    assert sorted(p.name for p in (out / "failed").iterdir()) == sorted(
        f"{failing.runs[i].run_id}.yaml" for i in (1, 4)
    )
    for run, record in zip(failing.runs, summary.records, strict=True):
        if record["status"] == "ok":
            assert deterministic(record["metrics"]) == deterministic(serial_metrics(run.scenario))
    # The cluster lives on (the nanny restarted the worker): the next sweep runs.
    again = run_sweep(failing, out, address=cluster.scheduler_address, progress=False)
    assert again.skipped == 6 and len(read_results(out / "results.jsonl")) == 6


@pytest.mark.slow
def test_resume_runs_only_what_is_missing(tmp_path, cluster):
    address = cluster.scheduler_address
    out = tmp_path / "out"
    part = load_sweep(write(tmp_path / "part.yaml", PID_SWEEP.replace("400.0, ", "")))
    whole = load_sweep(write(tmp_path / "whole.yaml", PID_SWEEP))
    run_sweep(part, out, address=address, progress=False)
    assert len(read_results(out / "results.jsonl")) == 8
    with (out / "results.jsonl").open("a") as stream:  # a driver killed in mid-line
        stream.write('{"run_id": "deadbeef", "status": "o')
    summary = run_sweep(whole, out, address=address, progress=False)
    assert summary.skipped == 8 and summary.count("ok") == 12
    ids = [record["run_id"] for record in read_results(out / "results.jsonl")]
    assert sorted(ids) == sorted(run.run_id for run in whole.runs)  # none lost, none twice
    restarted = run_sweep(part, out, address=address, restart=True, progress=False)
    assert restarted.skipped == 0 and len(read_results(out / "results.jsonl")) == 8


RESUME_SWEEP = """
scenario:
  controller: !PidSpec {dt: 0.002}
  duration: 0.5
grid:
  controller.kp.1: [300.0, 350.0, 400.0, 450.0, 500.0]
seeds: 4
"""


def _start(sweep_file, out):
    env = {**os.environ, "PYTHONPATH": str(ROOT)}
    env.pop(TEST_HOOK_ENV, None)
    argv = [sys.executable, "-m", "drake_arm.cli", "sweep", str(sweep_file), "--out", str(out)]
    return subprocess.Popen(
        [*argv, "--quiet"], stderr=subprocess.PIPE, env=env, start_new_session=True
    )


def _wait_for_lines(process, path: Path, count: int) -> int:
    deadline = time.monotonic() + 120
    while time.monotonic() < deadline and process.poll() is None:
        if path.exists() and path.read_text().count("\n") >= count:
            return path.read_text().count("\n")
        time.sleep(0.01)
    raise AssertionError(f"the sweep ended or stalled before {count} runs were recorded")


@pytest.mark.slow
def test_ctrl_c_and_kill_9_leave_a_folder_that_resumes(tmp_path):
    psutil = pytest.importorskip("psutil")  # installed with dask[distributed]
    sweep_file = write(tmp_path / "s.yaml", RESUME_SWEEP)
    total = len(load_sweep(sweep_file).runs)
    out, results = tmp_path / "out", tmp_path / "out" / "results.jsonl"
    # Ctrl-C at a terminal: SIGINT to the whole process group (driver and workers).
    process = _start(sweep_file, out)
    _wait_for_lines(process, results, 1)
    os.killpg(process.pid, signal.SIGINT)  # (how fast it stops: benchmarks/sweep_speedup.py)
    _, err = process.communicate(timeout=60)
    assert process.returncode == 130, err.decode()
    assert "drake-arm: interrupted" in err.decode().splitlines()
    first = read_results(results)
    assert 1 <= len(first) < total and all(r["status"] == "ok" for r in first)
    assert not (out / "results.csv").exists()
    # kill -9 of the driver alone: its workers go with it, the records stay.
    process = _start(sweep_file, out)
    _wait_for_lines(process, results, len(first) + 1)
    workers = psutil.Process(process.pid).children(recursive=True)
    process.kill()
    process.wait(timeout=30)
    _, alive = psutil.wait_procs(workers, timeout=30)
    assert not alive, alive  # no process left behind
    second = read_results(results)
    assert len(first) < len(second) < total
    # The third run finishes what is left: every run once, the earlier records kept.
    process = _start(sweep_file, out)
    _, err = process.communicate(timeout=300)
    assert process.returncode == 0, err.decode()
    records = read_results(results)
    assert records[: len(second)] == second
    assert sorted(r["run_id"] for r in records) == sorted(
        run.run_id for run in load_sweep(sweep_file).runs
    )
    assert len((out / "results.csv").read_text().splitlines()) == 1 + total


# -- plots -------------------------------------------------------------------------------


def _record(params, rms, *, solve=None, completed=True, status="ok"):
    metrics = {"completed": completed, "error": {"rms": rms}, "joint_names": ["a", "b"]}
    metrics["solve_time"] = None if solve is None else {"mean": solve}
    return {"run_id": str(params), "params": params, "status": status, "metrics": metrics}


def test_heatmap_cells_are_medians_and_the_pareto_front_is_the_non_dominated_runs():
    from drake_arm.sweep_plots import heatmap, pareto

    records = [
        _record({"N": 3, "dt": 0.1, "seed": 0}, [1.0, 3.0], solve=1e-3),  # mean error 2
        _record({"N": 3, "dt": 0.1, "seed": 1}, [3.0, 5.0], solve=1e-3),  # 4
        _record({"N": 3, "dt": 0.1, "seed": 2}, [5.0, 7.0], solve=1e-3),  # 6 -> median 4
        _record({"N": 3, "dt": 0.01, "seed": 0}, [1.0, 1.0], solve=2e-3),  # 1
        _record({"N": 5, "dt": 0.1, "seed": 0}, [0.5, 0.5], solve=4e-3),  # 0.5
        _record({"N": 5, "dt": 0.01, "seed": 0}, [9.0, 9.0], completed=False),  # fell
    ]
    figure = heatmap(records, "N", "dt")
    cells = figure.axes[0].images[0].get_array()
    assert cells[0, 0] == 4.0 and cells[0, 1] == 1.0 and cells[1, 0] == 0.5
    assert np.ma.is_masked(cells[1, 1])  # the only run of the cell fell
    texts = [text.get_text() for text in figure.axes[0].texts]
    assert "-\n1 fell/failed" in texts
    # Pareto (solve time, error): (1 ms, 2), (1, 4), (1, 6), (2, 1), (4, 0.5): no run is both
    # faster and better than (1, 2), (2, 1), (4, 0.5).
    front = pareto(records, "N").axes[0].lines[0].get_xydata()
    assert front.tolist() == [[1.0, 2.0], [2.0, 1.0], [4.0, 0.5]]


# -- tuning -------------------------------------------------------------------------------

TUNE = """
scenario:
  controller: !PidSpec {dt: 0.01}
  duration: 0.3
params:
  controller.kp.1: {loguniform: [100.0, 1000.0]}
objective:
  error: rms
  penalties: {torque_abs_max: 1.0e-4}
trials: 4
seed: 3
"""


def test_objective_scores_falls_by_how_early_they_come():
    from drake_arm.tune import Objective

    objective = Objective(error="rms", penalties={"torque_abs_max": 0.01}, fall=100.0)
    ok = {"completed": True, "duration": 2.0, "error": {"rms": [0.1, 0.3]},
          "torque_abs_max": [10.0, 30.0]}  # fmt: skip
    assert objective({"status": "ok", "metrics": ok}) == pytest.approx(0.2 + 0.01 * 20.0)
    fell = {**ok, "completed": False, "duration": 0.5}  # fell at 0.5 s of 2 s
    assert objective({"status": "ok", "metrics": fell, "duration": 2.0}) == 175.0
    assert objective({"status": "crashed", "metrics": None}) == 200.0


@pytest.mark.parametrize(
    ("change", "words"),
    [
        (("trials: 4", "trials: 0"), ["trials = 0"]),
        (("seed: 3", "sampler: sgd"), ["sampler = 'sgd'"]),
        (("error: rms", "error: rmse"), ["objective.error = 'rmse'"]),
        (("error: rms", "errors: rms"), ["objective.errors"]),
        (("{loguniform: [100.0, 1000.0]}", "{normal: [100.0, 10.0]}"), ["normal is not a range"]),
        (("controller.kp.1: {loguniform", "controller.kp.3: {loguniform"), ["controller.kp"]),
        (("{loguniform: [100.0, 1000.0]}", "{uniform: [-100.0, 1000.0]}"), ["low ends", "kp"]),
    ],
)
def test_bad_tune_files_name_the_field(tmp_path, change, words):
    from drake_arm.tune import load_tune

    path = write(tmp_path / "bad.yaml", TUNE.replace(*change))
    with pytest.raises(SweepError) as error:
        load_tune(path)
    message = str(error.value)
    assert "\n" not in message and message.startswith(str(path)), message
    for word in words:
        assert word in message, message


@pytest.mark.slow
def test_tune_scores_trials_as_serial_runs_and_resumes(tmp_path, cluster):
    import optuna

    from drake_arm.tune import STUDY_NAME, load_tune, run_tune

    out = tmp_path / "out"
    spec = load_tune(write(tmp_path / "tune.yaml", TUNE))
    # A trial a killed session left running: asked again with its value, then finished.
    storage = f"sqlite:///{out / 'study.db'}"
    out.mkdir()
    study = optuna.create_study(storage=storage, study_name=STUDY_NAME, direction="minimize")
    kp = optuna.distributions.FloatDistribution(100.0, 1000.0, log=True)
    left = study.ask({"controller.kp.1": kp})
    first = run_tune(spec, out, address=cluster.scheduler_address, progress=False)
    assert (first.trials, first.new_trials) == (4, 4)
    spec.trials = 6
    second = run_tune(spec, out, address=cluster.scheduler_address, progress=False)
    assert (second.trials, second.new_trials) == (6, 2)
    study = optuna.load_study(storage=storage, study_name=STUDY_NAME)
    complete = [t for t in study.trials if t.state.name == "COMPLETE"]
    assert len(complete) == 6 and study.trials[left.number].state.name == "FAIL"
    assert left.params in [t.params for t in complete]  # its value was run after all
    for trial in complete:  # the objective of the same run made here
        (scenario,) = spec.scenarios(trial.params, where="check")
        metrics = serial_metrics(scenario)
        rms, torque = metrics["error"]["rms"], metrics["torque_abs_max"]
        assert trial.value == pytest.approx(np.mean(rms) + 1e-4 * np.mean(torque), rel=1e-12)
    best = min(complete, key=lambda t: t.value)
    assert second.best_value == best.value and second.best_params == best.params
    assert load_scenario(out / "best.yaml").controller.kp[0] == best.params["controller.kp.1"]
    assert len((out / "trials.csv").read_text().splitlines()) == 1 + 6


BLOCK_DRAKE_ARM = "import sys; sys.modules['drake_arm'] = None; "  # importing it then fails


@pytest.mark.slow
def test_a_scheduler_without_drake_arm_runs_the_sweep(tmp_path):
    """The scheduler unpickles task graphs: the sweep's tasks are bytes, so a scheduler on
    which drake_arm cannot be imported runs them (the workers have it)."""
    env = {**os.environ, "PYTHONPATH": str(ROOT)}
    env.pop(TEST_HOOK_ENV, None)
    scheduler_file = tmp_path / "scheduler.json"
    code = (
        BLOCK_DRAKE_ARM + "from distributed.cli.dask_scheduler import main; "
        f"sys.argv = ['dask-scheduler', '--host', '127.0.0.1', '--port', '0', "
        f"'--dashboard-address', ':0', '--scheduler-file', {str(scheduler_file)!r}]; main()"
    )
    scheduler = subprocess.Popen([sys.executable, "-c", code], env=env, stderr=subprocess.DEVNULL)
    worker = None
    try:
        deadline = time.monotonic() + 60
        while not scheduler_file.exists() and time.monotonic() < deadline:
            time.sleep(0.05)
        address = json.loads(scheduler_file.read_text())["address"]
        worker = subprocess.Popen(
            [sys.executable, "-m", "distributed.cli.dask_worker", address, "--nthreads", "1",
             "--no-dashboard"],
            env=env, stderr=subprocess.DEVNULL,
        )  # fmt: skip
        sweep = load_sweep(write(tmp_path / "s.yaml", PID_SWEEP.replace("seeds: 2", "")))
        summary = run_sweep(sweep, tmp_path / "out", address=address, progress=False)
        assert summary.count("ok") == len(sweep.runs) == 6
        for run, record in zip(sweep.runs, summary.records, strict=True):
            assert deterministic(record["metrics"]) == deterministic(serial_metrics(run.scenario))
    finally:
        for process in (worker, scheduler):
            if process is not None:
                process.terminate()
                process.wait(timeout=30)
