"""Faults as scenario options, end to end: wiring, determinism, clean stops, CLI, study.

Oracles: runs that must agree exactly (same scenario twice; the same run
before a pulse starts), two independent plant models of the same mismatched
arm, the controllers' own fault counters against the configured faults, and
the outputs of the CLI and the fault-study script.
"""

import dataclasses
import importlib.util
import json
import math
from pathlib import Path

import numpy as np
import pytest
from pydrake.systems.framework import DiagramBuilder

from drake_arm import metrics
from drake_arm.cli import main
from drake_arm.diagram import BuildClosedLoop, SimulateClosedLoop
from drake_arm.faults import MeasurementNoise, SensorDropout, TorqueDisturbance
from drake_arm.scenario import (
    ArmSpec,
    FaultSpec,
    NmpcSpec,
    PidSpec,
    Scenario,
    TorquePulseSpec,
    check_scenario,
    load_scenario,
    save_scenario,
)

ROOT = Path(__file__).resolve().parent.parent
PID = PidSpec.from_preset("table2_dt0.01")
NMPC = NmpcSpec(dt=0.1)
# Columns of the NMPC statistics that are wall-clock times, not results of the run.
TIMING = ("solve_time", "step_time")

ALL_FAULTS = FaultSpec(
    plant_arm=ArmSpec(M2=1.5),
    torque_pulses=[TorquePulseSpec(start=0.35, duration=0.1, torque=[3.0, -2.0])],
    noise_std=[0.002, 0.002, 0.02, 0.02],
    sensor_dropouts=[[0.6, 0.05]],
)


def scenario(controller=PID, **changes):
    base = Scenario(name="robust", controller=controller, duration=1.0)
    return dataclasses.replace(base, **changes)


def test_every_fault_is_wired_into_the_loop():
    builder = DiagramBuilder()
    loop = BuildClosedLoop(scenario=scenario(faults=ALL_FAULTS, seed=4), builder=builder)
    assert isinstance(loop.torque_disturbance, TorqueDisturbance)
    assert isinstance(loop.measurement_noise, MeasurementNoise)
    assert isinstance(loop.sensor_dropout, SensorDropout)
    assert loop.measurement_noise.seed == 4 and loop.measurement_noise.period == PID.dt
    assert loop.measured_state_port is loop.sensor_dropout.get_output_port_estimated_state()
    # Model mismatch: the plant's end mass is 1.5 kg.
    assert loop.plant.GetBodyByName("link2").default_mass() == 1.5
    diagram = builder.Build()
    assert "torque_disturbance" in diagram.GetGraphvizString()
    # Without faults nothing is inserted.
    plain = BuildClosedLoop(scenario=scenario(), builder=DiagramBuilder())
    assert plain.torque_disturbance is plain.measurement_noise is plain.sensor_dropout is None
    assert plain.measured_state_port is plain.state_output_port


def test_nmpc_keeps_its_own_model_under_model_mismatch():
    builder = DiagramBuilder()
    faults = FaultSpec(plant_arm=ArmSpec(M2=1.5))
    loop = BuildClosedLoop(scenario=scenario(NMPC, faults=faults), builder=builder)
    # The controller's model: generated from the URDF with the scenario's arm (M2 = 1 kg),
    # so its gravity torque at the horizontal pose is the nominal one; the plant's is heavier.
    horizontal = [np.pi / 2, 0.0]
    assert loop.controller.model.gravity_torque(horizontal)[1] == pytest.approx(-9.81)
    assert loop.plant.GetBodyByName("link2").default_mass() == 1.5  # the arm


def test_mismatched_multibody_and_lagrangian_plants_agree():
    # Two independent models of the 1.5 kg arm: the rewritten URDF and the equations.
    faults = FaultSpec(plant_arm=ArmSpec(M2=1.5, L2=0.9))
    runs = [SimulateClosedLoop(scenario(faults=faults, plant=p)) for p in ("multibody", "lagrange")]
    np.testing.assert_allclose(runs[0].x, runs[1].x, atol=1e-5)
    nominal = SimulateClosedLoop(scenario(plant="lagrange"))
    assert np.max(np.abs(nominal.x - runs[1].x)) > 1e-3  # the mismatch matters


def test_a_torque_pulse_changes_the_run_exactly_from_its_start():
    pulse = TorquePulseSpec(start=0.5, duration=0.1, torque=[5.0, 0.0])
    nominal = SimulateClosedLoop(scenario())
    pushed = SimulateClosedLoop(scenario(faults=FaultSpec(torque_pulses=[pulse])))
    before = nominal.t <= 0.5
    np.testing.assert_array_equal(nominal.x[before], pushed.x[before])
    np.testing.assert_array_equal(nominal.u[before], pushed.u[before])
    assert np.max(np.abs(nominal.x[~before] - pushed.x[~before])) > 1e-3


@pytest.mark.parametrize("controller", [PID, NMPC], ids=["pid", "nmpc"])
def test_same_scenario_twice_gives_identical_logs(controller, tmp_path):
    first = SimulateClosedLoop(scenario(controller, faults=ALL_FAULTS, seed=3))
    second = SimulateClosedLoop(scenario(controller, faults=ALL_FAULTS, seed=3))
    for name in ("t", "x", "x_ref", "u"):
        assert np.array_equal(getattr(first, name), getattr(second, name)), name
    # Every statistic (the wall-clock times are kept apart, in result.timing); equal_nan:
    # the cost of a failed sample is NaN in both runs.
    assert not set(TIMING) & set(first.stat_names)
    assert np.array_equal(first.stats, second.stats, equal_nan=True)
    # ... so the written logs are the same bytes.
    for result, folder in ((first, tmp_path / "a"), (second, tmp_path / "b")):
        folder.mkdir()
        result.save_csv(folder / "logs.csv")
    assert (tmp_path / "a" / "logs.csv").read_bytes() == (tmp_path / "b" / "logs.csv").read_bytes()
    if controller is NMPC:
        assert first.timing.shape == (len(first.t), 2) and np.all(first.timing[:, 1] > 0)
    other_seed = SimulateClosedLoop(scenario(controller, faults=ALL_FAULTS, seed=5))
    assert not np.array_equal(first.u, other_seed.u)  # the seed is used


def test_sensor_dropout_is_detected_and_handled_by_both_controllers():
    faults = FaultSpec(sensor_dropouts=[[0.5, 0.2]])
    for controller, handled in ((PID, "held_samples"), (NMPC, "fallback_samples")):
        result = SimulateClosedLoop(scenario(controller, faults=faults))
        assert result.completed, result.stopped_reason
        assert np.all(np.isfinite(result.u)) and np.max(np.abs(result.u)) <= 20.0
        record = metrics.metrics_from_run(result)
        expected = round(0.2 / controller.dt)  # samples at 0.5, 0.5 + dt, ... < 0.7
        assert record["faults"]["measurement_faults"] == expected, record["faults"]
        assert record["faults"][handled] == expected
        if controller is NMPC:
            # Skipped samples are faults, not solver failures, and no solve time.
            solved = result.stat("measurement_fault") < 0.5
            assert np.count_nonzero(~solved) == expected
            assert record["solver_failures"] == 0
            assert record["solve_time"]["mean"] == pytest.approx(
                np.mean(result.stat("solve_time")[solved])
            )
            assert np.all(result.stat("solve_time")[solved] > 0.0)


def test_destabilising_pid_ends_cleanly_and_says_when_the_state_left_its_bounds():
    """Kp = 500 sampled at 0.1 s: spectral radius 24.8 about upright (see pid.py).

    Measured: the state first leaves its bounds at t ≈ 0.72 s (|θ̇2| > 10 rad/s);
    the run stops at t = 5.6 s, when |θ| passes the 2π abort angle.
    """
    unstable = PidSpec(kp=[500.0, 500.0], ki=[100.0, 100.0], kd=[20.0, 20.0], dt=0.1)
    result = SimulateClosedLoop(scenario(unstable, duration=20.0))
    assert not result.completed
    assert "abort angle" in result.stopped_reason
    assert "left its bounds first at t = " in result.stopped_reason
    assert 0.0 < result.left_bounds_time < result.final_time < 20.0
    assert np.all(np.isfinite(result.x)) and np.max(np.abs(result.u)) <= 20.0
    record = metrics.metrics_from_run(result)
    assert record["faults"]["left_bounds_time"] == result.left_bounds_time
    assert record["completed"] is False


def test_fault_summary_counts_equal_hand_computation():
    names = ("success", "fallback", "consecutive_failures", "torque_reference_excess", "infeasible")
    stats = np.array(
        [
            [1, 0, 0, 0.0, 0],
            [0, 1, 1, 2.5, 1],
            [0, 1, 2, 0.0, 0],
            [1, 0, 0, 1.0, 0],
        ]
    )
    summary = metrics.fault_summary(stats, names, left_bounds_time=None)
    assert summary == {
        "fallback_samples": 2,
        "infeasible": 1,
        "max_consecutive_failures": 2,
        "torque_reference_excess_max": 2.5,
        "unfollowable_reference_samples": 2,
        "left_bounds_time": None,
    }


# --- the CLI ----------------------------------------------------------------------------


def test_faulty_scenario_round_trips_through_yaml(tmp_path):
    original = scenario(NMPC, faults=ALL_FAULTS, seed=9)
    save_scenario(original, tmp_path / "faulty.yaml")
    assert load_scenario(tmp_path / "faulty.yaml") == original


def test_cli_run_with_faults_writes_their_counts(tmp_path, capsys):
    path = tmp_path / "dropout.yaml"
    path.write_text(
        "name: dropout\ncontroller: !PidSpec {dt: 0.01}\nduration: 0.5\n"
        "faults: {sensor_dropouts: [[0.2, 0.05]], noise_std: [0.001, 0.001, 0.0, 0.0]}\n"
    )
    out = tmp_path / "out"
    assert main(["run", "--scenario", str(path), "--out", str(out), "--quiet"]) == 0
    (run,) = json.loads((out / "metrics.json").read_text())["runs"]
    assert run["faults"]["held_samples"] == 5 and run["completed"]
    assert (out / "logs.npz").is_file()


def test_cli_run_that_stops_part_way_keeps_its_logs_and_says_why(tmp_path, capsys):
    path = tmp_path / "unstable.yaml"
    path.write_text(
        "name: unstable\ncontroller: !PidSpec {kp: [500, 500], ki: [100, 100], kd: [20, 20],"
        " dt: 0.1}\nduration: 20\n"
    )
    out = tmp_path / "out"
    assert main(["run", "--scenario", str(path), "--out", str(out)]) == 0
    printed = capsys.readouterr().out
    assert "unstable stopped early: |θ|" in printed and "left its bounds first" in printed
    logs = np.load(out / "logs.npz")
    assert 0 < logs["t"].size < 200 and np.all(np.isfinite(logs["x"]))
    assert "left its bounds first" in (out / "table.md").read_text()


def test_a_run_whose_controller_raises_part_way_keeps_its_logs_and_says_where(
    tmp_path, capsys, monkeypatch
):
    from drake_arm.controllers.pid import PidController

    original = PidController._update

    def failing_update(self, context, discrete_state):
        if context.get_time() >= 0.5:
            raise RuntimeError("encoder bus timeout\nsecond line")
        return original(self, context, discrete_state)

    monkeypatch.setattr(PidController, "_update", failing_update)
    result = SimulateClosedLoop(scenario())
    assert not result.completed
    assert result.stopped_reason == ("the simulation failed at t = 0.5 s: encoder bus timeout"), (
        result.stopped_reason
    )
    np.testing.assert_allclose(result.t, 0.01 * np.arange(50), atol=1e-12)  # up to 0.49 s
    assert np.all(np.isfinite(result.x))
    # The CLI writes what was logged and says where and why it stopped.
    path = tmp_path / "fails.yaml"
    save_scenario(scenario(name="fails"), path)
    out = tmp_path / "out"
    assert main(["run", "--scenario", str(path), "--out", str(out)]) == 0
    assert "fails stopped early: the simulation failed at t = 0.5 s" in capsys.readouterr().out
    assert np.load(out / "logs.npz")["t"].size == 50
    (run,) = json.loads((out / "metrics.json").read_text())["runs"]
    assert run["completed"] is False and run["duration"] == pytest.approx(0.5)


@pytest.mark.parametrize(
    "text, words",
    [
        ("faults: {payload: 1}\n", ["faults.payload", "allowed keys", "plant_arm"]),
        ("faults: {noise_std: [0.1, 0.1]}\n", ["noise_std", "[0.1, 0.1]", "4 numbers"]),
        ("faults: {noise_std: [0.1, 0.1, -1, 0]}\n", ["noise_std[2]", "-1", ">= 0"]),
        ("faults: {torque_pulses: [{start: 1, duration: 0}]}\n", ["duration", "0", "(0, 1e6] s"]),
        ("faults: {plant_arm: {M2: -1}}\n", ["ArmParams.M2", "-1", "> 0"]),
        ("faults: {sensor_dropouts: [[1.0]]}\n", ["sensor_dropouts[0]", "[1.0]", "2 numbers"]),
        ("initial_state: [0, 4, 0, 0]\n", ["initial_state", "[0.0, 4.0, 0.0, 0.0]", "3.142"]),
        ("initial_state: [0, 0, 0, 11]\n", ["initial_state", "11", "10 rad/s"]),
        ("duration: soon\n", ["duration", "'soon'", "a number"]),
        ("controller: {Q: [0, 0, 0, 0]}\n", ["terminal_cost", "'lqr'", "'stage'"]),
        ("controller: !PidSpec {anti_windup: back}\n", ["anti_windup", "'back'", "clamp"]),
        ("plant: rigid\n", ["plant", "'rigid'", "multibody"]),
        ("controller: {max_solve_time: -1}\n", ["max_solve_time", "-1", "(0, inf] s"]),
        ("seed: 1.5\n", ["seed", "1.5", "integer"]),
    ],
)
def test_cli_bad_scenario_is_one_line_and_a_nonzero_exit(text, words, tmp_path, capsys):
    path = tmp_path / "bad.yaml"
    path.write_text(text)
    status = main(["run", "--scenario", str(path), "--out", str(tmp_path / "o"), "--quiet"])
    err = capsys.readouterr().err.strip()
    assert status != 0
    assert "Traceback" not in err and len(err.splitlines()) == 1, err
    for word in words:
        assert word in err, err


# --- the fault study --------------------------------------------------------------------


def test_fault_study_script_writes_its_table_and_plot(tmp_path, capsys):
    spec = importlib.util.spec_from_file_location("fault_study", ROOT / "diagrams/fault_study.py")
    script = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(script)
    out = tmp_path / "study"
    argv = ["--duration", "0.6", "--dt", "0.1", "--plant", "lagrange", "--out", str(out)]
    assert script.main([*argv, "--cases", "none", "sensor dropout", "mass +50 %"]) == 0
    table = (out / "fault_study.md").read_text()
    rows = [line for line in table.splitlines() if line.startswith("| ") and "---" not in line]
    assert len(rows) == 1 + 3 * 2  # header, then NMPC and PID per case
    assert "sensor dropout | NMPC" in table and "NaN x̂" in table
    assert (out / "fault_study_errors.png").stat().st_size > 0
    document = json.loads((out / "fault_study.json").read_text())
    assert [run["fault"] for run in document["runs"]][::2] == [
        "none",
        "sensor dropout",
        "mass +50 %",
    ]
    assert all(math.isfinite(run["error"]["rms"][0]) for run in document["runs"])
    assert "sensor dropout" in capsys.readouterr().out


# --- the fall study ---------------------------------------------------------------------


def test_fall_study_script_writes_its_table_and_plot(tmp_path, capsys):
    """Each case unguarded then guarded; the guarded run has the guards, the unguarded
    none; the record of the guarded 1.5 rad run counts the samples beyond τ_max."""
    from drake_arm.studies.fall_study import FALL_CASES, fall_study_scenarios

    runs = fall_study_scenarios(0.1, 1.0)
    assert [(case, guard) for case, guard, _ in runs] == [
        (case, guard) for case in FALL_CASES for guard in ("unguarded", "guarded")
    ]
    for _, guard, scenario in runs:
        config = scenario.controller_config()
        expected = (None, None) if guard == "unguarded" else (0.9, 0.9)
        assert (config.reference_governor, config.terminal_hold) == expected
        check_scenario(scenario)
    with pytest.raises(ValueError, match="unknown fall case"):
        fall_study_scenarios(cases=["paper 2 rad"])

    spec = importlib.util.spec_from_file_location("fall_study", ROOT / "diagrams/fall_study.py")
    script = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(script)
    out = tmp_path / "study"
    argv = ["--duration", "0.8", "--dt", "0.1", "--cases", "paper 1.5 rad", "--out", str(out)]
    assert script.main(argv) == 0
    document = json.loads((out / "fall_study.json").read_text())
    records = document["runs"]
    assert [r["guard"] for r in records] == ["unguarded", "guarded"]
    assert records[1]["faults"]["unfollowable_reference_samples"] > 0
    assert (out / "fall_study_angles.png").stat().st_size > 0
    assert "paper 1.5 rad | guarded" in (out / "fall_study.md").read_text()
    assert "paper 1.5 rad" in capsys.readouterr().out
