"""Output safety: --out checked before anything runs, files written atomically, the folder
complete or marked incomplete, a previous run's files never mixed in, the input never
overwritten (issue 15, class 4). Real runs of the CLI into temporary folders."""

import pytest

from drake_arm.cli import main
from drake_arm.outputs import INCOMPLETE_MARKER, OutputFolder, atomic_path, check_out_dir

PID_SCENARIO = "controller: !PidSpec {dt: 0.01}\nduration: 0.2\n"
NMPC_SCENARIO = "duration: 0.3\n"


def _run(tmp_path, text, out, name="scenario.yaml"):
    scenario = tmp_path / name
    scenario.write_text(text)
    return main(["run", "--scenario", str(scenario), "--out", str(out), "--quiet"])


def _one_line_error(capsys, *words):
    err = capsys.readouterr().err.strip()
    assert len(err.splitlines()) == 1 and "Traceback" not in err, err
    for word in words:
        assert word in err, err


def test_out_holding_the_input_scenario_is_refused_and_the_input_kept(tmp_path, capsys):
    text = "# my comments\n" + PID_SCENARIO
    assert _run(tmp_path, text, tmp_path) == 2
    _one_line_error(capsys, "--out", "overwrite", "scenario.yaml")
    assert (tmp_path / "scenario.yaml").read_text() == text  # untouched, comments and all
    assert not (tmp_path / "metrics.json").exists()  # nothing ran


@pytest.mark.parametrize("kind", ["file", "under a file", "empty"])
def test_bad_out_is_refused_before_simulating(tmp_path, capsys, kind):
    blocker = tmp_path / "blocker"
    blocker.write_text("not a folder")
    out = {"file": blocker, "under a file": blocker / "out", "empty": ""}[kind]
    assert _run(tmp_path, PID_SCENARIO, out) == 2
    _one_line_error(capsys, "--out")
    assert blocker.read_text() == "not a folder"


def test_a_finished_run_leaves_no_marker_and_no_partial_file(tmp_path):
    out = tmp_path / "out"
    assert _run(tmp_path, NMPC_SCENARIO, out) == 0
    names = {path.name for path in out.iterdir()}
    assert {"metrics.json", "logs.csv", "timing.csv", "replay.html"} <= names
    assert INCOMPLETE_MARKER not in names
    assert not [name for name in names if ".partial-" in name]


def test_a_rerun_does_not_mix_an_old_runs_files_with_its_own(tmp_path):
    """The NMPC writes timing.csv, the PID does not: after a PID run into the NMPC's folder,
    no timing.csv of the old run is left beside the new logs."""
    out = tmp_path / "out"
    assert _run(tmp_path, NMPC_SCENARIO, out, "nmpc.yaml") == 0
    assert (out / "timing.csv").exists()
    (out / "notes.txt").write_text("mine")  # a user's own file stays
    assert _run(tmp_path, PID_SCENARIO, out, "pid.yaml") == 0
    assert not (out / "timing.csv").exists()
    assert "saturated_1" in (out / "logs.csv").read_text().splitlines()[0]
    assert (out / "notes.txt").read_text() == "mine"


def test_a_folder_whose_writing_fails_stays_marked_incomplete(tmp_path):
    out = tmp_path / "out"
    with pytest.raises(RuntimeError, match="disk full"), OutputFolder(out):
        (out / "metrics.json").write_text("{}")
        raise RuntimeError("disk full")  # e.g. an interrupt between two files
    assert (out / INCOMPLETE_MARKER).exists()
    with OutputFolder(out):  # the next run clears the old files, then finishes
        pass
    assert not (out / INCOMPLETE_MARKER).exists() and not (out / "metrics.json").exists()


def test_an_interrupted_file_write_leaves_the_old_file_whole(tmp_path):
    target = tmp_path / "metrics.json"
    target.write_text('{"old": true}')
    with pytest.raises(KeyboardInterrupt), atomic_path(target) as temporary:
        temporary.write_text('{"new": tr')  # half written when the interrupt lands
        raise KeyboardInterrupt
    assert target.read_text() == '{"old": true}'
    assert [path.name for path in tmp_path.iterdir()] == ["metrics.json"]


def test_check_out_dir_names_an_unwritable_folder(tmp_path):
    with pytest.raises(ValueError, match="--out /proc/drake_arm_out: cannot write there"):
        check_out_dir("/proc/drake_arm_out")
