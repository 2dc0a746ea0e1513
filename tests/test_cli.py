"""End-to-end runs of `drake-arm compare`, `drake-arm run` and the diagrams/ scripts."""

import csv
import importlib.util
import json
import math
import re
from pathlib import Path
from types import SimpleNamespace

import numpy as np
import pytest

from drake_arm.cli import main
from drake_arm.plotting import FIGURE_FILES

ROOT = Path(__file__).resolve().parent.parent
RUN_KEYS = {
    "name", "controller", "backend", "dt", "duration", "error", "torque_abs_max",
    "torque_limit", "torque_violations", "solve_time", "solver_failures", "wall_time",
}  # fmt: skip


def _numbers(value):
    """Every number in a JSON document."""
    if isinstance(value, bool):
        return
    if isinstance(value, int | float):
        yield value
    elif isinstance(value, dict):
        for item in value.values():
            yield from _numbers(item)
    elif isinstance(value, list):
        for item in value:
            yield from _numbers(item)


def _check_common_outputs(out: Path, runs: int, figures: bool = True):
    for name in [
        "metrics.json",
        "table.md",
        "replay.html",
        *(FIGURE_FILES.values() if figures else []),
    ]:
        assert (out / name).is_file(), name
        assert (out / name).stat().st_size > 0, name
    assert (out / "diagram.svg").is_file() or (out / "diagram.dot").is_file()
    page = (out / "replay.html").read_text()
    assert not re.search(r"<script[^>]+src=[\"']?https?:", page)  # self-contained
    assert not re.search(r"<link[^>]+href=[\"']?https?:", page)
    document = json.loads((out / "metrics.json").read_text())
    assert len(document["runs"]) == runs
    for run in document["runs"]:
        assert RUN_KEYS <= set(run), RUN_KEYS - set(run)
        for stat in ("mean", "max", "rms"):
            assert len(run["error"][stat]) == 2
        assert len(run["torque_abs_max"]) == 2
        assert all(math.isfinite(v) for v in _numbers(run)), run
        if run["controller"] == "nmpc":
            assert run["backend"] in ("casadi", "drake")
            assert set(run["solve_time"]) == {"mean", "p50", "p99", "max"}
        else:
            assert run["backend"] is None and run["solve_time"] is None
    return document


def test_compare_writes_every_output(tmp_path, capsys):
    out = tmp_path / "cmp"
    assert main(["compare", "--duration", "1", "--out", str(out)]) == 0
    document = _check_common_outputs(out, runs=4)
    names = [run["name"] for run in document["runs"]]
    assert names == ["nmpc_dt0.01", "pid_dt0.01", "nmpc_dt0.1", "pid_dt0.1"]
    assert [run["dt"] for run in document["runs"]] == [0.01, 0.01, 0.1, 0.1]
    table = (out / "table.md").read_text()
    assert table.count("improvement (%)") == 2 + 2  # ours and the paper's, per dt
    printed = capsys.readouterr().out
    assert "J1 mean" in printed and "improvement (%)" in printed


def test_run_writes_logs_too(tmp_path):
    scenario = tmp_path / "pid.yaml"
    scenario.write_text("name: pid_short\ncontroller: !PidSpec {dt: 0.01}\nduration: 0.5\n")
    out = tmp_path / "run"
    assert main(["run", "--scenario", str(scenario), "--out", str(out), "--quiet"]) == 0
    _check_common_outputs(out, runs=1)
    logs = np.load(out / "logs.npz")
    assert logs["t"].shape == (50,) and logs["x"].shape == (50, 4)
    assert logs["x_ref"].shape == (50, 4) and logs["u"].shape == (50, 2)
    assert logs["stats"].shape[0] == 50 and len(logs["stat_names"]) == logs["stats"].shape[1]
    with open(out / "logs.csv", newline="") as f:
        rows = list(csv.reader(f))
    assert rows[0][:3] == ["t", "theta1", "theta2"] and len(rows) == 51
    np.testing.assert_allclose([float(v) for v in rows[1:][10][9:11]], logs["u"][10], rtol=1e-8)


@pytest.mark.parametrize(
    "argv, words",
    [
        (["run", "--scenario", "missing.yaml"], ["missing.yaml", "does not exist"]),
        (["run", "--scenario", "BAD"], ["unknown key", "colour"]),
        (["compare", "--dt", "-0.1"], ["--dt", "-0.1"]),
        (["compare", "--backend", "acados"], ["acados"]),
        (["compare", "--dt", "0.1", "0.1"], ["--dt 0.1 0.1", "once"]),
        (["fly"], ["fly"]),
        ([], ["command"]),
        (["run", "--scenario", "FLOATING"], ["floating.urdf", "floating", "weld"]),
        (["run", "--scenario", "NO_ARM"], ["model file not found", "none.urdf"]),
        (["run", "--scenario", "WRONG_Q"], ["NmpcSpec.Q", "3 joints", "give 6"]),
    ],
)
def test_bad_input_is_one_clean_line(argv, words, tmp_path, capsys):
    bad = tmp_path / "bad.yaml"
    bad.write_text("colour: red\n")
    # An arm whose base is not welded to the world, a missing model, a Q of the wrong size.
    (tmp_path / "floating.urdf").write_text(
        '<robot name="f"><link name="a"><inertial><mass value="1"/><inertia ixx="1" ixy="0" '
        'ixz="0" iyy="1" iyz="0" izz="1"/></inertial></link></robot>'
    )
    files = {
        "FLOATING": "model: floating.urdf\n",
        "NO_ARM": "model: none.urdf\n",
        "WRONG_Q": "model: package://drake_arm/three_link_arm.urdf\ncontroller: {R: 0.001}\n"
        "reference: {offset: [0, 0.4, 0.6], amplitude: 0.1, frequency: 1.0, phase: 0.0}\n",
    }
    for name, text in files.items():
        (tmp_path / f"{name}.yaml").write_text(text)
    argv = [str(tmp_path / f"{a}.yaml") if a in files else a for a in argv]
    argv = [str(bad) if a == "BAD" else a for a in argv]
    assert main([*argv, "--out", str(tmp_path / "o")] if argv else argv) == 2
    err = capsys.readouterr().err.strip()
    assert "Traceback" not in err
    assert len(err.splitlines()) == 1, err
    for word in words:
        assert word in err, err


def _load_script(name):
    spec = importlib.util.spec_from_file_location(name, ROOT / "diagrams" / f"{name}.py")
    module = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(module)
    return module


def test_horizon_study_script(tmp_path, capsys):
    script = _load_script("horizon_study")
    assert script.main(["--duration", "0.5", "--horizons", "3", "5", "--out", str(tmp_path)]) == 0
    rows = json.loads((tmp_path / "horizon_study.json").read_text())["runs"]
    assert [row["horizon"] for row in rows] == [3, 5]
    assert all(math.isfinite(row["solve_time"]["mean"]) for row in rows)
    assert "| 5 |" in capsys.readouterr().out


def test_backend_comparison_script(tmp_path):
    script = _load_script("backend_comparison")
    assert script.main(["--duration", "0.5", "--out", str(tmp_path)]) == 0
    document = json.loads((tmp_path / "backend_comparison.json").read_text())
    assert [run["backend"] for run in document["runs"]] == ["casadi", "fast", "drake"]
    # Same problems, three solvers: the torques agree to the solvers' tolerances.
    gaps = document["torque_difference_to_casadi"]
    assert gaps["casadi"] == 0.0
    assert gaps["fast"] < 1e-3 and gaps["drake"] < 1e-3, gaps


def test_paper_comparison_script(tmp_path):
    script = _load_script("paper_comparison")
    assert script.main(["--duration", "0.3", "--dt", "0.1", "--out", str(tmp_path)]) == 0
    _check_common_outputs(tmp_path, runs=2)


@pytest.mark.parametrize("name", ["paper_comparison", "horizon_study", "backend_comparison"])
def test_scripts_describe_themselves(name, capsys):
    script = _load_script(name)
    with pytest.raises(SystemExit) as info:
        script.main(["--help"])
    assert info.value.code == 0
    # The module docstring is the argparse description (first words, as argparse rewraps).
    first_words = " ".join(script.__doc__.split()[:4])
    assert first_words in " ".join(capsys.readouterr().out.split())


def test_a_run_that_falls_still_writes_its_outputs(tmp_path, capsys):
    # Table 2's dt = 0.1 s PID gains cannot hold this arm (see controllers/pid.py).
    scenario = tmp_path / "falls.yaml"
    scenario.write_text(
        "name: falls\ncontroller: !PidSpec {kp: [30, 30], ki: [15, 15], kd: [1.2, 1.2], dt: 0.1}\n"
        "duration: 30\nabort_angle: 1.0\n"
    )
    out = tmp_path / "falls"
    assert main(["run", "--scenario", str(scenario), "--out", str(out)]) == 0
    document = _check_common_outputs(out, runs=1, figures=False)
    (run,) = document["runs"]
    assert run["completed"] is False and "abort angle" in run["stopped_reason"]
    assert run["duration"] < 30
    assert "stopped early" in capsys.readouterr().out
    assert "falls: |θ|" in (out / "table.md").read_text()
    # Its figures go to stopped_runs/ (the main ones show completed runs only).
    for name in FIGURE_FILES.values():
        assert (out / "stopped_runs" / name).is_file(), name


def test_run_duration_override(tmp_path):
    out = tmp_path / "short"
    scenario = ROOT / "scenarios" / "pid_dt0.01.yaml"
    argv = ["run", "--scenario", str(scenario), "--duration", "0.2", "--out", str(out), "--quiet"]
    assert main(argv) == 0
    assert np.load(out / "logs.npz")["t"].shape == (20,)


def test_progress_bar_draws_on_a_terminal():
    import io

    from drake_arm.cli import ProgressBar

    class Terminal(io.StringIO):
        def isatty(self):
            return True

    stream = Terminal()
    bar = ProgressBar("run", stream=stream, width=10)
    bar(2.5, 10.0)
    bar(2.5, 10.0)  # unchanged percentage: not redrawn
    bar(10.0, 10.0)
    bar.close()
    text = stream.getvalue()
    assert text.count("\r") == 3  # two draws and the final line
    assert "[##........]  25%" in text and "[##########] 100%" in text
    assert text.endswith("\n") and "run done in" in text
    quiet = io.StringIO()  # not a terminal: only the final line
    ProgressBar("run", stream=quiet)(5.0, 10.0)
    assert quiet.getvalue() == ""


def test_replay_shows_the_smallest_dt_at_which_both_runs_completed():
    from drake_arm.cli import _replay_runs

    def run(dt, completed):
        return SimpleNamespace(dt=dt, completed=completed)

    runs = [run(0.01, True), run(0.01, False), run(0.1, True), run(0.1, True)]
    assert _replay_runs(runs) == runs[2:]
    assert _replay_runs(runs[:2]) == runs[:2]  # none complete: the smallest dt


def test_the_console_script_is_main_then_a_frozen_exit(tmp_path):
    # In a process of its own (gc.freeze would keep this one's garbage): the command's
    # exit status and message are main's, and the collector's objects are frozen after.
    import subprocess
    import sys
    from importlib.metadata import entry_points

    (script,) = entry_points(group="console_scripts", name="drake-arm")
    assert script.value == "drake_arm.cli:command"
    code = (
        "import gc, sys\n"
        "from drake_arm.cli import command\n"
        "status = command(['compare', '--duration', '-1', '--out', sys.argv[1]])\n"
        "print(status, gc.get_freeze_count() > 0)\n"
    )
    done = subprocess.run(
        [sys.executable, "-c", code, str(tmp_path / "out")],
        capture_output=True, text=True, cwd=tmp_path, check=True,
    )  # fmt: skip
    assert done.stdout.split() == [str(main(["compare", "--duration", "-1"])), "True"]
    assert "argument --duration: '-1' must be a finite number > 0" in done.stderr
    assert not (tmp_path / "out").exists()
