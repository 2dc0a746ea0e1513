"""Scenario YAML: round trips, clear errors, the paper's runs."""

import dataclasses
import math
from pathlib import Path

import numpy as np
import pytest

from drake_arm.scenario import (
    SAFE_GOVERNOR,
    SAFE_HOLD,
    FaultSpec,
    NmpcSpec,
    PayloadSpec,
    PidSpec,
    Scenario,
    ScenarioError,
    SinusoidSpec,
    load_scenario,
    loads_scenario,
    save_scenario,
)
from drake_arm.studies.paper_2020 import paper_scenarios

SCENARIOS_DIR = Path(__file__).resolve().parent.parent / "scenarios"


def _non_default_scenarios():
    return [
        Scenario(),
        Scenario(
            name="pid_custom",
            plant="paper",
            controller=PidSpec(kp=[30.0, 25.0], ki=[15.0, 14.0], kd=[1.2, 1.1], dt=0.1),
            reference=SinusoidSpec(offset=[0.1, -0.1], amplitude=[0.2, 0.3], phase=[0.5, 0]),
            initial_state=[0.1, -0.2, 0.0, 0.3],
            duration=3.5,
            seed=7,
        ),
        Scenario(
            name="nmpc_custom",
            plant="lagrange",
            controller=NmpcSpec(horizon=8, dt=0.01, prediction_step=0.1, backend="drake"),
        ),
    ]


@pytest.mark.parametrize("scenario", _non_default_scenarios(), ids=lambda s: s.name)
def test_yaml_round_trip(scenario, tmp_path):
    path = tmp_path / "scenario.yaml"
    save_scenario(scenario, path)
    loaded = load_scenario(path)
    assert loaded == scenario
    assert type(loaded.controller) is type(scenario.controller)
    assert loads_scenario(save_scenario(scenario)) == scenario


def test_shipped_scenarios_load():
    files = sorted(SCENARIOS_DIR.glob("*.yaml"))
    assert files, "scenarios/ holds no YAML file"
    for path in files:
        load_scenario(path)
    default = load_scenario(SCENARIOS_DIR / "default.yaml")
    # The file states Table 1's limits, the scenario leaves them to the URDF: the same config.
    assert default.controller_config() == Scenario().controller_config()
    assert (
        dataclasses.replace(
            default,
            controller=dataclasses.replace(
                default.controller, angle_limit=None, velocity_limit=None, torque_limit=None
            ),
        )
        == Scenario()
    )


@pytest.mark.parametrize(
    "text, words",
    [
        ("durations: 3\n", ["unknown key", "durations", "duration"]),
        ("controller: !PidSpec\n  kq: [1, 1]\n", ["controller.kq", "PidSpec"]),
        ("duration: soon\n", ["duration", "'soon'", "number"]),
        ("controller: !PidSpec\n  kp: fast\n", ["controller.kp", "list"]),
        ("controller: {horizon: 2.5}\n", ["controller.horizon", "integer"]),
        ("controller: !Lqr {}\n", ["!Lqr", "!NmpcSpec", "!PidSpec"]),
        ("plant: rigid\n", ["Scenario.plant", "'rigid'", "multibody"]),
        ("duration: -1\n", ["Scenario.duration", "-1", "(0, 1e6] s"]),
        ("initial_state: [0, 0]\n", ["initial_state", "4"]),
        ("reference: {amplitude: [3.0, 0.3], offset: [0.5, 0]}\n", ["angle bounds", "3.5"]),
        ("controller: {backend: acados}\n", ["backend", "acados", "casadi"]),
        ("arm: {M1: 0}\n", ["M1", "0"]),
        ("simulator: {integration_scheme: euler}\n", ["integration_scheme", "runge_kutta3"]),
        ("duration: [\n", ["scenario.yaml"]),
    ],
)
def test_bad_yaml_is_a_clear_error(text, words, tmp_path):
    path = tmp_path / "scenario.yaml"
    path.write_text(text)
    with pytest.raises(ScenarioError) as info:
        load_scenario(path)
    message = str(info.value)
    assert str(path) in message  # the error names the file
    for word in words:
        assert word in message, message
    assert "\n" not in message  # one line


def test_missing_file_is_a_clear_error(tmp_path):
    with pytest.raises(ScenarioError, match="does not exist"):
        load_scenario(tmp_path / "nowhere.yaml")


def test_reference_outside_the_angle_bounds_is_rejected():
    with pytest.raises(ValueError, match="angle bounds"):
        Scenario(reference=SinusoidSpec(offset=[3.0, 0.0], amplitude=[0.2, 0.1]))
    # The NMPC's own (tighter) bound counts.
    with pytest.raises(ValueError, match="angle bounds"):
        Scenario(controller=NmpcSpec(angle_limit=0.3))


def test_specs_mirror_the_controllers_configs():
    from drake_arm.arm_model import PAPER_LIMITS
    from drake_arm.controllers.ocp import NmpcConfig
    from drake_arm.controllers.pid import pid_preset

    # The specs leave the limits to the model: the paper's arm's are the configs' defaults;
    # a spec adds the NMPC's guards (off in the Python API's NmpcConfig, the paper's OCP).
    guards = dict(reference_governor=SAFE_GOVERNOR, terminal_hold=SAFE_HOLD)
    assert NmpcSpec().to_config(PAPER_LIMITS) == NmpcConfig(**guards)
    # ... and its terminal pose is the reference's centre, upright.
    assert Scenario().controller_config() == NmpcConfig(terminal_pose=(0.0, 0.0), **guards)
    assert PidSpec().to_config(PAPER_LIMITS) == PidSpec.from_preset("table2_dt0.01").to_config(
        PAPER_LIMITS
    )
    assert PidSpec.from_preset("table2_dt0.01").to_config(PAPER_LIMITS) == pid_preset(
        "table2_dt0.01"
    )
    from drake_arm.controllers.ocp import nmpc_preset

    assert NmpcSpec.from_preset("table2_dt0.1").to_config(PAPER_LIMITS) == nmpc_preset(
        "table2_dt0.1", **guards
    )


def test_paper_scenarios():
    runs = paper_scenarios()
    assert [run.name for run in runs] == ["nmpc_dt0.01", "pid_dt0.01", "nmpc_dt0.1", "pid_dt0.1"]
    for run in runs:
        assert run.duration == 50.0
        assert run.plant == "multibody"
    nmpc_fast, pid_fast, nmpc_slow, pid_slow = runs
    # Both controllers sampled at dt; the NMPC predicts with Table 1's T = 0.1 s.
    assert (nmpc_fast.dt, pid_fast.dt, nmpc_slow.dt, pid_slow.dt) == (0.01, 0.01, 0.1, 0.1)
    assert nmpc_fast.controller.h == nmpc_slow.controller.h == 0.1
    # Table 2's NMPC weights (per joint) at both dt.
    for nmpc in (nmpc_fast, nmpc_slow):
        assert nmpc.controller.Q == [500.0, 55.0, 0.1, 0.1]
        assert nmpc.controller.R == [1e-3, 1e-4]
        assert nmpc.controller.horizon == 5
    # Table 2's PID gains per dt.
    assert (pid_fast.controller.kp, pid_fast.controller.kd) == ([400.0] * 2, [20.0] * 2)
    assert (pid_slow.controller.kp, pid_slow.controller.ki) == ([30.0] * 2, [15.0] * 2)
    assert math.isclose(pid_slow.controller.kd[0], 1.2)
    short = paper_scenarios((0.1,), duration=2.0, backend="drake", prediction_step=None)
    assert len(short) == 2 and short[0].controller.backend == "drake"
    assert short[0].controller.h == 0.1 and short[0].duration == 2.0


# --- Scenarios of other arms: sizes from the model, clear errors, relative model paths ---

THREE_LINK = "model: package://drake_arm/three_link_arm.urdf\n"
THREE_LINK_TASK = (
    "reference: {offset: [0.0, 0.4, 0.6], amplitude: 0.2, frequency: 0.5, phase: 0.0}\n"
)


@pytest.mark.parametrize(
    "text, words",
    [
        (
            THREE_LINK + THREE_LINK_TASK + "controller: {R: 0.001}\n",
            ["NmpcSpec.Q", "4 entries", "3 joints", "give 6"],
        ),
        (
            THREE_LINK + "controller: {Q: [1, 1, 1, 1, 1, 1], R: 0.001}\n",
            ["SinusoidSpec.offset", "3 joints", "give 3 numbers"],
        ),
        (
            THREE_LINK + THREE_LINK_TASK + "controller: !PidSpec {kp: [1, 2], dt: 0.01}\n",
            ["PidSpec.kp", "[1.0, 2.0]", "3 joints"],
        ),
        (
            THREE_LINK
            + THREE_LINK_TASK
            + "controller: !PidSpec {kp: 1, ki: 1, kd: 1, dt: 0.01}\ninitial_state: [0, 0, 0]\n",
            ["Scenario.initial_state", "6 numbers", "n = 3"],
        ),
        (
            THREE_LINK
            + THREE_LINK_TASK
            + "controller: !PidSpec {kp: 1, ki: 1, kd: 1, dt: 0.01}\n"
            + "faults: {torque_pulses: [{torque: [1, 2]}]}\n",
            ["TorquePulseSpec.torque", "3 joints"],
        ),
        (
            THREE_LINK + THREE_LINK_TASK + "controller: !PidSpec {kp: 1, ki: 1, kd: 1, dt: 0.01}\n"
            "payloads: [{body: hand, mass: 1.0}]\n",
            ["payloads[0].body = 'hand'", "forearm"],
        ),
        (
            "model: arms/none.urdf\n",
            ["model file not found", "none.urdf"],
        ),
        (
            THREE_LINK + THREE_LINK_TASK + "plant: lagrange\n",
            ["Scenario.plant = 'lagrange'", "multibody"],
        ),
    ],
)
def test_bad_scenarios_of_other_arms_are_one_line_errors(text, words, tmp_path):
    path = tmp_path / "scenario.yaml"
    path.write_text(text)
    with pytest.raises(ScenarioError) as info:
        load_scenario(path)
    message = str(info.value)
    assert str(path) in message and "\n" not in message
    for word in words:
        assert word in message, message


def test_model_path_is_relative_to_the_scenario_file(tmp_path):
    from drake_arm.resources import MODELS_DIR

    (tmp_path / "arms").mkdir()
    (tmp_path / "arms" / "mine.urdf").write_text((MODELS_DIR / "three_link_arm.urdf").read_text())
    path = tmp_path / "scenario.yaml"
    path.write_text(
        "model: arms/mine.urdf\ncontroller: !PidSpec {kp: 50, ki: 0, kd: 5, dt: 0.01}\n"
        + THREE_LINK_TASK
    )
    scenario = load_scenario(path)
    assert scenario.robot.joint_names == ("base_yaw", "shoulder", "elbow")
    # One number for every joint, and the URDF's limits.
    config = scenario.controller_config()
    assert config.kp == (50.0, 50.0, 50.0)
    assert config.torque_limit == (15.0, 30.0, 10.0)
    assert scenario.x0 == [0.0, 0.4, 0.6, 0.0, 0.0, 0.0]
    # The saved scenario reloads from another folder (the model path is absolute now).
    save_scenario(scenario, tmp_path / "copy.yaml")
    assert load_scenario(tmp_path / "copy.yaml") == scenario


def test_plant_payload_is_the_plants_alone():
    scenario = Scenario(
        faults=FaultSpec(plant_payloads=[PayloadSpec(body="link2", mass=0.5, position=[0, 0, 1])])
    )
    horizontal = [np.pi / 2, 0.0]
    controller = scenario.controller_model().gravity_torque(horizontal)
    plant = scenario.plant_robot.arm_model().gravity_torque(horizontal)
    assert controller[1] == pytest.approx(-9.81) and plant[1] == pytest.approx(-1.5 * 9.81)
