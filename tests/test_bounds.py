"""Issue 15, classes 2, 5 and 7: every number has bounds (with the reason), products of fields
too, the simulation ends (a minimum step and a wall-clock budget, each saying why), a Scenario
changed after it was built is checked again, and no SystemExit leaves the package.

Each bound is checked with the field named, the value as given and the range from
drake_arm/bounds.py's table; the simulation's stop rules with real runs made cheap (a large
but allowed torque pulse, a tiny budget), not mocks.
"""

import json
import math
import sys
from pathlib import Path

import numpy as np
import pytest
from pydrake.systems.analysis import Simulator
from pydrake.systems.primitives import ConstantVectorSource

from drake_arm import metrics
from drake_arm.bounds import (
    LIMITS,
    MAX_RK4_STEPS,
    MAX_SAMPLES,
    Limit,
    check_number,
    limits_table,
)
from drake_arm.cli import main, run_scenario
from drake_arm.controllers.ocp import NmpcConfig, nmpc_preset
from drake_arm.controllers.pid import PidConfig, pid_preset
from drake_arm.diagram import DrakeAssertionError, SimulateClosedLoop, _no_system_exit
from drake_arm.faults import MeasurementNoise, SensorDropout, TorquePulse
from drake_arm.params import ArmParams
from drake_arm.scenario import (
    FaultSpec,
    NmpcSpec,
    PidSpec,
    ScenarioError,
    SimulatorSpec,
    TorquePulseSpec,
    check_scenario,
    default_scenario,
    load_scenario,
    loads_scenario,
)
from drake_arm.studies.estimation_study import estimation_study_scenarios
from drake_arm.studies.fault_study import fault_study_scenarios
from drake_arm.studies.paper_2020 import paper_scenarios


def test_a_limit_says_its_range_unit_and_reason():
    limit = Limit(0.0, 1e6, "N·m", "why not", low_open=True)
    assert limit.describe() == "a number in (0, 1e6] N·m"
    assert limit.contains(1e6) and not limit.contains(0.0) and not limit.contains(1.000001e6)
    assert Limit(1e-4, 10, "s", "").describe() == "a number in [0.0001, 10] s"
    with pytest.raises(ValueError) as error:
        check_number("NmpcSpec", "dt", 1e-9, "control_period")
    assert str(error.value).startswith(
        "NmpcSpec.dt = 1e-09 is not allowed: it must be a number in [0.0001, 10] s (a period "
        "below 0.1 ms"
    )
    for bad in (True, "1", math.nan, None):
        with pytest.raises(ValueError, match="NmpcSpec.dt"):
            check_number("NmpcSpec", "dt", bad, "control_period")
    assert check_number("NmpcConfig", "horizon", np.int64(5), "horizon") == 5
    with pytest.raises(ValueError, match=r"an integer in \[1, 1000\]"):
        check_number("NmpcConfig", "horizon", 5.0, "horizon")


def test_every_limit_has_a_reason_and_an_ordered_range():
    table = limits_table()
    for key, limit in LIMITS.items():
        assert limit.low < limit.high and limit.why, key
        assert f"| {key} | {limit.describe()} | {limit.why} |" in table


def test_defaults_and_shipped_studies_are_inside_the_bounds():
    # Each constructor checks its bounds: building them is the test; a few at the edges.
    for path in sorted((Path(__file__).parent.parent / "scenarios").glob("*.yaml")):
        scenario = load_scenario(path)
        assert scenario.duration / scenario.dt <= MAX_SAMPLES
    scenarios = [
        *paper_scenarios(),
        *(s for _, s in fault_study_scenarios()),
        *(s for _, _, s in estimation_study_scenarios()),
    ]
    assert len(scenarios) >= 4
    for scenario in scenarios:
        check_scenario(scenario)
    NmpcConfig(), PidConfig(kp=1.0, ki=1.0, kd=1.0, dt=0.01), ArmParams(), SimulatorSpec()
    for name in ("table1", "table2_dt0.01", "table2_dt0.1"):
        nmpc_preset(name), pid_preset(name)
    # The paper's compare: 5,000 samples at dt = 0.01 s, a budget of 1100 s for a ~5 s run.
    assert SimulatorSpec().wall_time_budget(50 / 0.01) == pytest.approx(1100.0)
    assert SimulatorSpec(max_wall_time=math.inf).wall_time_budget(1e6) == math.inf


# (YAML, words the one-line error must contain: field, value, range).
YAML_CASES = {
    "control period 1 ns": (
        "controller: {dt: 1.0e-9}\n",
        ["NmpcSpec.dt", "1e-09", "[0.0001, 10] s"],
    ),
    "PID period 20 s": ("controller: !PidSpec {dt: 20}\n", ["PidSpec.dt", "20", "[0.0001, 10] s"]),
    "horizon 10,000": (
        "controller: {horizon: 10000}\n",
        ["NmpcSpec.horizon", "10000", "[1, 1000]"],
    ),
    "horizon 1e30": (
        "controller: {horizon: 1.0e+30}\n",
        ["NmpcSpec.horizon = 1000000000000000019884624838656", "[1, 1000]"],
    ),
    "horizon × substeps": (
        "controller: {horizon: 500, prediction_substeps: 50}\n",
        ["NmpcSpec.horizon = 500", "prediction_substeps = 50", f"{MAX_RK4_STEPS:,}"],
    ),
    "torque limit 1e308": (
        "controller: {torque_limit: 1.0e+308}\n",
        ["NmpcSpec.torque_limit", "1e+308", "(0, 1e6] N·m"],
    ),
    "PID gain 1e12": (
        "controller: !PidSpec {kp: 1.0e+12}\n",
        ["PidSpec.kp", "1000000000000.0", "[0, 1e9]"],
    ),
    "weight 1e20": ("controller: {Q: [1.0e+20, 1, 1, 1]}\n", ["NmpcSpec.Q", "1e+20", "[0, 1e12]"]),
    "R 1e-300": ("controller: {R: 1.0e-300}\n", ["NmpcSpec.R", "1e-300", "[1e-12, 1e12]"]),
    "velocity limit 1e9": (
        "controller: {velocity_limit: 1.0e+9}\n",
        ["NmpcSpec.velocity_limit", "1000000000.0", "(0, 10000] rad/s"],
    ),
    "max_iter 1e9": (
        "controller: {max_iter: 1000000000}\n",
        ["NmpcSpec.max_iter = 1000000000", "[1, 100000]"],
    ),
    "tolerance 1e-300": ("controller: {tolerance: 1.0e-300}\n", ["NmpcSpec.tolerance", "1e-300"]),
    "duration 1e308": ("duration: 1.0e+308\n", ["Scenario.duration", "1e+308", "(0, 1e6] s"]),
    "samples": (
        "duration: 100000\ncontroller: !PidSpec {dt: 0.01}\n",
        ["Scenario.duration = 100000", "dt = 0.01", "1e+07 control samples", "1,000,000"],
    ),
    "mass 1e-300": ("arm: {M1: 1.0e-300}\n", ["ArmParams.M1", "1e-300", "[0.001, 10000] kg"]),
    "mass 1e300": ("arm: {M2: 1.0e+300}\n", ["ArmParams.M2", "1e+300", "[0.001, 10000] kg"]),
    "length 1 km": ("arm: {L1: 1000}\n", ["ArmParams.L1", "1000", "[0.001, 100] m"]),
    "gravity": ("arm: {g: 1000}\n", ["ArmParams.g", "1000", "(0, 100] m/s²"]),
    "plant mass": ("faults: {plant_arm: {M2: 1.0e+300}}\n", ["ArmParams.M2", "1e+300"]),
    "payload mass": (
        "payloads: [{body: link2, mass: 1.0e+300}]\n",
        ["PayloadSpec.mass", "1e+300", "(0, 10000] kg"],
    ),
    "max step 1e-300": (
        "simulator: {max_step_size: 1.0e-300}\n",
        ["SimulatorSpec.max_step_size", "1e-300", "[1e-5, 10] s"],
    ),
    "accuracy": ("simulator: {accuracy: 1.0e-300}\n", ["SimulatorSpec.accuracy", "1e-300"]),
    "min step above max": (
        "simulator: {min_step_size: 1.0e-3, max_step_size: 1.0e-4}\n",
        ["SimulatorSpec.min_step_size = 0.001", "max_step_size = 0.0001"],
    ),
    "budget": ("simulator: {max_wall_time: 0}\n", ["SimulatorSpec.max_wall_time", "[0.001, inf]"]),
    "torque pulse 1e308": (
        "faults: {torque_pulses: [{start: 0.2, duration: 0.1, torque: [1.0e+308, 0]}]}\n",
        ["TorquePulseSpec.torque", "1e+308", "[-1e6, 1e6] N·m"],
    ),
    "pulse start": (
        "faults: {torque_pulses: [{start: 1.0e+300, torque: 1}]}\n",
        ["TorquePulseSpec.start", "1e+300", "[0, 1e6] s"],
    ),
    "noise std": (
        "faults: {noise_std: 1.0e+6}\n",
        ["FaultSpec.noise_std", "1000000.0", "[0, 1000]"],
    ),
    "noise period": (
        "faults: {noise_std: 0.01, noise_period: 1.0e-9}\n",
        ["FaultSpec.noise_period", "1e-09", "[0.0001, 1000] s"],
    ),
    "dropout": (
        "faults: {sensor_dropouts: [[1, 1.0e+300]]}\n",
        ["FaultSpec.sensor_dropouts[0][1]", "1e+300", "(0, 1e6] s"],
    ),
    "estimator std": (
        "estimator: {position_std: 1.0e+9}\n",
        ["EstimatorSpec.position_std", "1000000000.0", "[0, 1000]"],
    ),
    "estimator disturbance std": (
        "estimator: {disturbance: true, disturbance_process_std: 1.0e+300}\n",
        ["EstimatorSpec.disturbance_process_std", "1e+300", "[-1e6, 1e6] N·m"],
    ),
    "payload step time": (
        "faults: {payload_steps: [{time: 1.0e+300, body: link2, mass: 0.3}]}\n",
        ["FaultSpec.payload_steps[0].time", "1e+300", "[0, 1e6] s"],
    ),
    "frequency": (
        "reference: {frequency: 1.0e+9}\n",
        ["SinusoidSpec.frequency", "1000000000.0", "[-10000, 10000] rad/s"],
    ),
    "seed": ("seed: 100000000000000000000\n", ["Scenario.seed", "100000000000000000000"]),
    "abort angle": ("abort_angle: 1.0e+9\n", ["Scenario.abort_angle", "(0, 1000] rad"]),
    # Class 5: a reference inside the angle limit but beyond the abort angle.
    "reference beyond abort_angle": (
        "controller: {angle_limit: 100}\nreference: {offset: 6.5, amplitude: 0.1}\n",
        ["Scenario.reference", "Scenario.abort_angle = 6.28319 rad", "6.6 rad", "joint 1"],
    ),
    "initial state beyond abort_angle": (
        "controller: {angle_limit: 100}\ninitial_state: [7, 0, 0, 0]\n",
        ["Scenario.initial_state", "Scenario.abort_angle", "7 rad"],
    ),
}


@pytest.mark.parametrize("text, words", YAML_CASES.values(), ids=YAML_CASES.keys())
def test_out_of_bounds_yaml_is_one_line_naming_the_field(text, words):
    with pytest.raises(ScenarioError) as error:
        loads_scenario(text)
    message = str(error.value)
    assert "\n" not in message
    for word in words:
        assert word in message, (word, message)


PYTHON_CASES = {
    "NmpcConfig horizon 1e30": (lambda: NmpcConfig(horizon=10**30), ["NmpcConfig.horizon"]),
    "NmpcConfig dt 1e-9": (lambda: NmpcConfig(dt=1e-9), ["NmpcConfig.dt", "1e-09"]),
    "NmpcConfig torque": (
        lambda: NmpcConfig(torque_limit=1e308),
        ["NmpcConfig.torque_limit", "entry 0 is 1e+308", "(0, 1e6] N·m"],
    ),
    "NmpcConfig position": (
        lambda: NmpcConfig(position_lower=-1e9, position_upper=math.inf),
        ["NmpcConfig.position_lower", "-1000000000.0", "[-1000, 1000] rad or ±inf"],
    ),
    "NmpcConfig substeps": (
        lambda: NmpcConfig(horizon=1000, prediction_substeps=11),
        ["NmpcConfig.horizon = 1000", "11,000 RK4 steps"],
    ),
    "PidConfig kd": (
        lambda: PidConfig(kp=1.0, ki=1.0, kd=1e300, dt=0.01),
        ["PidConfig.kd", "1e+300", "[0, 1e9]"],
    ),
    "PidConfig dt": (lambda: PidConfig(kp=1, ki=1, kd=1, dt=1e-9), ["PidConfig.dt", "1e-09"]),
    "ArmParams M1": (lambda: ArmParams(M1=1e-300), ["ArmParams.M1", "1e-300", "kg"]),
    "TorquePulse": (
        lambda: TorquePulse(0.0, 0.1, 1e308),
        ["TorquePulse.torque", "1e+308", "[-1e6, 1e6] N·m"],
    ),
    "MeasurementNoise": (
        lambda: MeasurementNoise((0.1,) * 4, seed=0, period=1e-9),
        ["MeasurementNoise.period", "1e-09"],
    ),
    "SensorDropout": (
        lambda: SensorDropout([(1e300, 1.0)], num_states=4),
        ["SensorDropout.intervals[0].start", "1e+300"],
    ),
    "NmpcSpec": (lambda: NmpcSpec(horizon=10_000), ["NmpcSpec.horizon", "10000"]),
}


@pytest.mark.parametrize("build, words", PYTHON_CASES.values(), ids=PYTHON_CASES.keys())
def test_out_of_bounds_python_values_name_the_field(build, words):
    with pytest.raises(ValueError) as error:
        build()
    for word in words:
        assert word in str(error.value), (word, str(error.value))


def _pulse_scenario(**simulator):
    # A 1e6 N·m push (the largest allowed) on the paper's arm: the integrator's error
    # control shrinks its steps as the arm is flung round.
    pulse = TorquePulseSpec(start=0.2, duration=0.1, torque=[1e6, 0.0])
    return default_scenario(
        duration=1.0,
        controller=PidSpec(),
        faults=FaultSpec(torque_pulses=[pulse]),
        simulator=SimulatorSpec(**simulator),
    )


def test_a_step_below_the_minimum_stops_the_run_and_says_where():
    result = SimulateClosedLoop(_pulse_scenario(min_step_size=1e-3))
    assert not result.completed and result.stopped_by == "min_step"
    assert result.stopped_reason.startswith(
        "the integrator's step fell below SimulatorSpec.min_step_size = 0.001 s at t = 0.2"
    ), result.stopped_reason
    assert 0.2 <= result.final_time < 0.3  # within the pulse
    assert np.all(np.isfinite(result.x)) and len(result.t) == 20  # samples 0 .. 0.19 s
    record = metrics.metrics_from_run(result)
    assert record["completed"] is False and record["stopped_by"] == "min_step"
    # With the default minimum (1e-12 s) the same run goes on until the arm is past its
    # abort angle: the rule stops only runs whose steps collapse.
    default = SimulateClosedLoop(_pulse_scenario())
    assert default.stopped_by == "abort_angle", default.stopped_reason


def test_the_default_minimum_step_never_stops_a_normal_run():
    # Steps cut short by a sample time are not counted: a minimum of 1 ms on a run sampled
    # every 10 ms with 10 ms steps completes, with the same logs as the default minimum.
    scenario = default_scenario(duration=1.0, controller=PidSpec())
    strict = default_scenario(
        duration=1.0, controller=PidSpec(), simulator=SimulatorSpec(min_step_size=1e-3)
    )
    a, b = SimulateClosedLoop(scenario), SimulateClosedLoop(strict)
    assert a.completed and b.completed and a.stopped_by is None
    np.testing.assert_array_equal(a.x, b.x)


def test_the_wall_clock_budget_stops_the_run_and_says_when(tmp_path):
    scenario = default_scenario(duration=5.0, simulator=SimulatorSpec(max_wall_time=1e-3))
    result = SimulateClosedLoop(scenario)
    assert not result.completed and result.stopped_by == "wall_time"
    assert result.stopped_reason.startswith(
        "the wall-clock budget of 0.001 s (SimulatorSpec.max_wall_time) was exceeded at t = "
    ), result.stopped_reason
    assert result.final_time < 5.0
    # The CLI writes the outputs, records the run as not completed with the reason in
    # metrics.json, and exits 3.
    path = tmp_path / "budget.yaml"
    path.write_text("name: budget\nduration: 5\nsimulator: {max_wall_time: 0.001}\n")
    out = tmp_path / "out"
    assert main(["run", "--scenario", str(path), "--out", str(out), "--quiet"]) == 3
    (run,) = json.loads((out / "metrics.json").read_text())["runs"]
    assert run["completed"] is False and run["stopped_by"] == "wall_time"
    assert "SimulatorSpec.max_wall_time" in run["stopped_reason"]


def test_a_scenario_changed_after_it_was_built_is_checked_again(tmp_path):
    scenario = default_scenario()
    scenario.controller.dt = -1.0
    with pytest.raises(ScenarioError, match=r"NmpcSpec\.dt = -1\.0 is not allowed"):
        SimulateClosedLoop(scenario)
    # duration < 0 reached Drake's AdvanceTo and ended the program with a SystemExit.
    scenario = default_scenario()
    scenario.duration = -1.0
    with pytest.raises(ScenarioError, match=r"Scenario\.duration = -1\.0 is not allowed"):
        SimulateClosedLoop(scenario)
    # accuracy < 0 made the simulator spin forever.
    scenario = default_scenario()
    scenario.simulator.accuracy = -1.0
    with pytest.raises(ScenarioError, match=r"SimulatorSpec\.accuracy = -1\.0"):
        SimulateClosedLoop(scenario)
    # The CLI's helper too, before it creates the output folder.
    scenario = default_scenario()
    scenario.controller.horizon = 10_000
    out = tmp_path / "out"
    with pytest.raises(ScenarioError, match=r"NmpcSpec\.horizon = 10000"):
        run_scenario(scenario, out, progress=False)
    assert not out.exists()


def test_drake_asserts_are_errors_not_system_exit():
    # A real failed assert inside Drake: AdvanceTo a time before the context's.
    source = ConstantVectorSource([1.0])

    @_no_system_exit
    def advance_backwards():
        simulator = Simulator(source)
        simulator.get_mutable_context().SetTime(1.0)
        simulator.AdvanceTo(0.5)

    with pytest.raises(DrakeAssertionError, match="boundary_time >= context_->get_time()"):
        advance_backwards()

    @_no_system_exit
    def exits():
        sys.exit(4)

    with pytest.raises(SystemExit) as error:  # a program's own exit is not converted
        exits()
    assert error.value.code == 4


def test_compare_options_out_of_bounds_exit_2_before_the_folder_is_made(tmp_path, capsys):
    out = tmp_path / "out"
    assert main(["compare", "--dt", "1e-9", "--out", str(out), "--quiet"]) == 2
    message = capsys.readouterr().err
    assert (
        "--dt 1e-09" in message and "NmpcSpec.dt = 1e-09" in message and "[0.0001, 10] s" in message
    )
    assert main(["compare", "--duration", "1e308", "--out", str(out), "--quiet"]) == 2
    assert "Scenario.duration = 1e+308" in capsys.readouterr().err
    assert not out.exists()


def test_a_reference_given_to_the_builder_is_checked_against_abort_angle():
    from pydrake.systems.framework import DiagramBuilder
    from pydrake.trajectories import PiecewisePolynomial

    from drake_arm.diagram import BuildClosedLoop
    from drake_arm.references import TrajectoryReference

    scenario = default_scenario(controller=NmpcSpec(angle_limit=100.0), duration=1.0)
    ramp = PiecewisePolynomial.FirstOrderHold([0.0, 1.0], np.array([[0.0, 7.0], [0.0, 0.0]]))
    with pytest.raises(
        ValueError,
        match=r"reference is not allowed with Scenario\.abort_angle = 6\.28319 rad.*joint 1",
    ):
        BuildClosedLoop(
            scenario=scenario, builder=DiagramBuilder(), reference=TrajectoryReference(ramp)
        )
