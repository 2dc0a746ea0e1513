"""Bad input, everywhere: each must fail when it is built or loaded, with a message
naming the field, the value given and what is allowed.

Each case is (thunk, exception type, substrings the message must contain):
the field name, the value as written, and the allowed range or choices.
"""

import math

import pytest
from pydrake.systems.framework import DiagramBuilder

from drake_arm.arm_model import EquationsArmModel
from drake_arm.controllers import ocp
from drake_arm.controllers.casadi_backend import CasadiBackend
from drake_arm.controllers.nmpc import NmpcController
from drake_arm.controllers.ocp import NmpcConfig
from drake_arm.controllers.pid import PidConfig, pid_preset
from drake_arm.faults import MeasurementNoise, SensorDropout, TorquePulse
from drake_arm.params import ArmParams
from drake_arm.plant import AddMultibodyArm
from drake_arm.references import ReferenceSource, Sinusoid
from drake_arm.scenario import NmpcSpec, ScenarioError, load_scenario, loads_scenario

NAN, INF = math.nan, math.inf
POSITIVE = "finite number > 0"


def pid(**changes):
    return lambda: PidConfig(**(dict(kp=1.0, ki=1.0, kd=1.0, dt=0.01) | changes))


def nmpc(**changes):
    return lambda: NmpcConfig(**changes)


def scenario_yaml(data):
    return lambda: loads_scenario(data)


def bypassed_backend():
    config = NmpcConfig()
    object.__setattr__(config, "backend", "acados")  # past __post_init__
    return ocp.make_backend(config)


CASES = {
    # --- ArmParams: every field finite and > 0 -------------------------------------------
    "arm M1 zero": (lambda: ArmParams(M1=0.0), ValueError, ["ArmParams.M1", "0.0", POSITIVE]),
    "arm M2 negative": (lambda: ArmParams(M2=-1.5), ValueError, ["ArmParams.M2", "-1.5", POSITIVE]),
    "arm L1 nan": (lambda: ArmParams(L1=NAN), ValueError, ["ArmParams.L1", "nan", POSITIVE]),
    "arm L2 inf": (lambda: ArmParams(L2=INF), ValueError, ["ArmParams.L2", "inf", POSITIVE]),
    "arm g string": (lambda: ArmParams(g="9.81"), ValueError, ["ArmParams.g", "'9.81'", POSITIVE]),
    # --- PidConfig ----------------------------------------------------------------------
    "pid kp negative": (pid(kp=-1.0), ValueError, ["PidConfig.kp", "-1.0", "finite and >= 0"]),
    "pid ki nan entry": (
        pid(ki=(1.0, NAN)),
        ValueError,
        ["PidConfig.ki", "(1.0, nan)", "joint 2", ">= 0"],
    ),
    "pid kd three entries": (
        pid(kp=(1.0, 2.0), kd=(1.0, 2.0, 3.0)),
        ValueError,
        ["PidConfig.kd", "(1.0, 2.0, 3.0)", "3 entries", "2 numbers"],
    ),
    "pid dt zero": (pid(dt=0.0), ValueError, ["PidConfig.dt", "0.0", POSITIVE]),
    "pid dt inf": (pid(dt=INF), ValueError, ["PidConfig.dt", "inf", POSITIVE]),
    "pid torque limit zero": (
        pid(torque_limit=0.0),
        ValueError,
        ["PidConfig.torque_limit", "0.0", "finite and > 0"],
    ),
    "pid anti-windup name": (
        pid(anti_windup="back-calculation"),
        ValueError,
        ["PidConfig.anti_windup", "'back-calculation'", "'clamp'", "'none'"],
    ),
    "pid position bounds crossed": (
        pid(position_lower=1.0, position_upper=-1.0),
        ValueError,
        ["PidConfig.position_upper", "-1.0", "joint 1", "> position_lower"],
    ),
    "pid velocity limit nan": (
        pid(velocity_limit=NAN),
        ValueError,
        ["PidConfig.velocity_limit", "nan", POSITIVE],
    ),
    "pid unknown preset": (
        lambda: pid_preset("table3"),
        ValueError,
        ["PID preset", "'table3'", "'table1'"],
    ),
    # --- NmpcConfig ---------------------------------------------------------------------
    "nmpc N zero": (nmpc(horizon=0), ValueError, ["NmpcConfig.horizon", "0", "integer >= 1"]),
    "nmpc N negative": (
        nmpc(horizon=-3),
        ValueError,
        ["NmpcConfig.horizon", "-3", "integer >= 1"],
    ),
    "nmpc N not an integer": (
        nmpc(horizon=2.5),
        ValueError,
        ["NmpcConfig.horizon", "2.5", "integer >= 1"],
    ),
    "nmpc dt negative": (nmpc(dt=-0.1), ValueError, ["NmpcConfig.dt", "-0.1", POSITIVE]),
    "nmpc dt inf": (nmpc(dt=INF), ValueError, ["NmpcConfig.dt", "inf", POSITIVE]),
    "nmpc h zero": (
        nmpc(prediction_step=0.0),
        ValueError,
        ["NmpcConfig.prediction_step", "0.0", POSITIVE],
    ),
    "nmpc Q wrong size": (
        nmpc(Q=(1.0, 1.0, 1.0)),
        ValueError,
        ["NmpcConfig.Q", "(1.0, 1.0, 1.0)", "3 entries", "4 diagonal entries"],
    ),
    "nmpc Q not PSD": (
        nmpc(Q=(1.0, 1.0, -1.0, 1.0)),
        ValueError,
        ["NmpcConfig.Q", "(1.0, 1.0, -1.0, 1.0)", "not positive semi-definite", ">= 0"],
    ),
    "nmpc Q not numbers": (
        nmpc(Q="diag"),
        ValueError,
        ["NmpcConfig.Q", "'diag'", "4 diagonal entries"],
    ),
    "nmpc R not PD": (
        nmpc(R=(1e-3, 0.0)),
        ValueError,
        ["NmpcConfig.R", "(0.001, 0.0)", "not positive definite", "> 0"],
    ),
    "nmpc R wrong size": (
        nmpc(R=(1.0, 1.0, 1.0)),  # R sets n = 3 joints; Q keeps the 2-joint default
        ValueError,
        ["NmpcConfig.Q", "(55.0, 55.0, 0.1, 0.1)", "4 entries", "6 diagonal entries"],
    ),
    "nmpc Q_N has no stabilising DARE solution": (
        lambda: NmpcController(NmpcConfig(Q=(0.0, 0.0, 0.0, 0.0))),
        ValueError,
        ["NmpcConfig.terminal_cost", "'lqr'", "(0.0, 0.0, 0.0, 0.0)", "'stage'"],
    ),
    # Symmetric bounds ±limit: min < max is limit > 0.
    "nmpc angle bound empty": (
        nmpc(position_lower=0.0, position_upper=0.0),
        ValueError,
        ["NmpcConfig.position_upper", "0.0", "must be > position_lower[0] = 0.0"],
    ),
    "nmpc velocity bound negative": (
        nmpc(velocity_limit=-10.0),
        ValueError,
        ["NmpcConfig.velocity_limit", "-10.0", POSITIVE],
    ),
    "nmpc torque bound inf": (
        nmpc(torque_limit=INF),
        ValueError,
        ["NmpcConfig.torque_limit", "inf", POSITIVE],
    ),
    "nmpc terminal cost name": (
        nmpc(terminal_cost="riccati"),
        ValueError,
        ["NmpcConfig.terminal_cost", "'riccati'", "'lqr'", "'stage'"],
    ),
    "nmpc torque reference name": (
        nmpc(torque_reference="gravity"),
        ValueError,
        ["NmpcConfig.torque_reference", "'gravity'", "'feedforward'", "'zero'"],
    ),
    "nmpc coriolis name": (
        lambda: NmpcSpec(coriolis="christoffel"),
        ValueError,
        ["NmpcSpec.coriolis", "'christoffel'", "lagrange", "paper"],
    ),
    "nmpc backend name": (
        nmpc(backend="acados"),
        ValueError,
        ["NmpcConfig.backend", "'acados'", "'casadi'", "'drake'"],
    ),
    "backend name past the config": (
        bypassed_backend,
        ValueError,
        ["backend", "'acados'", "'casadi'"],
    ),
    "nmpc max_iter zero": (
        nmpc(max_iter=0),
        ValueError,
        ["NmpcConfig.max_iter", "0", "integer >= 1"],
    ),
    "nmpc tolerance zero": (
        nmpc(tolerance=0.0),
        ValueError,
        ["NmpcConfig.tolerance", "0.0", POSITIVE],
    ),
    "nmpc warm_start not bool": (
        nmpc(warm_start="yes"),
        ValueError,
        ["NmpcConfig.warm_start", "'yes'", "True or False"],
    ),
    "nmpc time cap negative": (
        nmpc(max_solve_time=-1.0),
        ValueError,
        ["NmpcConfig.max_solve_time", "-1.0", "> 0", "None"],
    ),
    "nmpc time cap nan": (
        nmpc(max_solve_time=NAN),
        ValueError,
        ["NmpcConfig.max_solve_time", "nan", "> 0"],
    ),
    "nmpc unknown preset": (
        lambda: ocp.nmpc_preset("table3"),
        ValueError,
        ["NMPC preset", "'table3'", "'table1'"],
    ),
    # --- The controller's settings from YAML (a scenario's controller section) --------
    "yaml unknown key": (
        scenario_yaml("controller: {horizon: 5, horizn: 3}\n"),
        ScenarioError,
        ["'controller.horizn'", "unknown", "allowed keys", "horizon"],
    ),
    "yaml int field given a word": (
        scenario_yaml("controller: {horizon: five}\n"),
        ScenarioError,
        ["controller.horizon", "'five'", "expected an integer"],
    ),
    "yaml int field given a float": (
        scenario_yaml("controller: {horizon: 2.5}\n"),
        ScenarioError,
        ["controller.horizon", "2.5", "expected an integer"],
    ),
    "yaml list field given a word": (
        scenario_yaml("controller: {Q: fast}\n"),
        ScenarioError,
        ["controller.Q", "'fast'", "expected a list"],
    ),
    "yaml bool field given an int": (
        scenario_yaml("controller: {warm_start: 3}\n"),
        ScenarioError,
        ["controller.warm_start", "3", "true or false"],
    ),
    "yaml value out of range": (
        scenario_yaml("controller: {dt: -1}\n"),
        ScenarioError,
        ["NmpcSpec.dt", "-1.0", "[0.0001, 10] s"],
    ),
    "yaml not a mapping": (
        scenario_yaml("[1, 2]\n"),
        ScenarioError,
        ["[1, 2]", "mapping"],
    ),
    "yaml does not parse": (
        scenario_yaml("controller: {Q: [1,\n"),
        ScenarioError,
        ["not valid YAML"],
    ),
    # --- Scenario from YAML -------------------------------------------------------------
    "scenario unknown key": (
        scenario_yaml("colour: red\n"),
        ScenarioError,
        ["'colour'", "unknown key", "allowed keys", "controller"],
    ),
    "scenario unknown nested key": (
        scenario_yaml("controller: {horizn: 3}\n"),
        ScenarioError,
        ["'controller.horizn'", "allowed keys", "horizon"],
    ),
    "scenario wrong type": (
        scenario_yaml("duration: soon\n"),
        ScenarioError,
        ["duration", "'soon'", "a number"],
    ),
    "scenario list given a scalar": (
        scenario_yaml("initial_state: 0.1\n"),
        ScenarioError,
        ["initial_state", "0.1", "a list"],
    ),
    "scenario missing file": (
        lambda: load_scenario("/nonexistent/scenario.yaml"),
        ScenarioError,
        ["'/nonexistent/scenario.yaml'", "does not exist"],
    ),
    "scenario unknown plant": (
        scenario_yaml("plant: rigid\n"),
        ScenarioError,
        ["Scenario.plant", "'rigid'", "multibody", "lagrange"],
    ),
    "scenario unknown controller tag": (
        scenario_yaml("controller: !LqrSpec {}\n"),
        ScenarioError,
        ["!LqrSpec", "!NmpcSpec", "!PidSpec"],
    ),
    "scenario initial angle outside the bounds": (
        scenario_yaml("initial_state: [3.5, 0, 0, 0]\n"),
        ScenarioError,
        ["Scenario.initial_state", "[3.5, 0.0, 0.0, 0.0]", "3.142 rad"],
    ),
    "scenario initial speed outside the bounds": (
        scenario_yaml("initial_state: [0, 0, -12, 0]\n"),
        ScenarioError,
        ["Scenario.initial_state", "-12.0", "10 rad/s"],
    ),
    "scenario reference outside the bounds": (
        scenario_yaml("reference: {amplitude: [3.5, 0.0]}\n"),
        ScenarioError,
        ["Scenario.reference", "3.5", "3.142"],
    ),
    "scenario noise std negative": (
        scenario_yaml("faults: {noise_std: [0.1, -0.1, 0, 0]}\n"),
        ScenarioError,
        ["FaultSpec.noise_std[1]", "-0.1", ">= 0"],
    ),
    "scenario pulse torque size": (
        scenario_yaml("faults: {torque_pulses: [{torque: [1, 2, 3]}]}\n"),
        ScenarioError,
        ["TorquePulseSpec.torque", "[1.0, 2.0, 3.0]", "2 numbers"],
    ),
    "scenario PID gain negative": (
        scenario_yaml("controller: !PidSpec {kp: [400, -1]}\n"),
        ScenarioError,
        ["PidSpec.kp[1]", "-1", ">= 0"],
    ),
    # --- references and fault systems ---------------------------------------------------
    "sinusoid amplitude nan": (
        lambda: Sinusoid(amplitude=(0.4, NAN)),
        ValueError,
        ["Sinusoid.amplitude", "(0.4, nan)", "finite"],
    ),
    "reference beyond the angle bounds": (
        lambda: Sinusoid(offset=(3.0, 0.0)).check_within(math.pi),
        ValueError,
        ["angle bounds", "3.4", "3.142"],
    ),
    "preview horizon negative": (
        lambda: ReferenceSource(Sinusoid(), horizon_steps=-1),
        ValueError,
        ["horizon_steps", "-1", "integer >= 0"],
    ),
    "torque pulse duration zero": (
        lambda: TorquePulse(start=1.0, duration=0.0, torque=1.0),
        ValueError,
        ["TorquePulse.duration", "0.0", "> 0"],
    ),
    "noise std negative": (
        lambda: MeasurementNoise((0.1, -0.1, 0, 0), seed=1, period=0.01),
        ValueError,
        ["MeasurementNoise.std", "(0.1, -0.1, 0, 0)", ">= 0"],
    ),
    "noise seed not an integer": (
        lambda: MeasurementNoise(0.1, seed=1.5, period=0.01),
        ValueError,
        ["MeasurementNoise.seed", "1.5", "integer >= 0"],
    ),
    "dropout start negative": (
        lambda: SensorDropout([(-1.0, 0.1)], num_states=4),
        ValueError,
        ["SensorDropout.intervals[0].start", "-1.0", ">= 0"],
    ),
    "multibody time step negative": (
        lambda: AddMultibodyArm(DiagramBuilder(), time_step=-0.001),
        ValueError,
        ["time_step", "-0.001", ">= 0"],
    ),
    # Runs that would be empty or fail later (issue 15, class 5).
    "scenario shorter than one sample": (
        scenario_yaml("duration: 0.05\ncontroller: {dt: 0.1}\n"),
        ScenarioError,
        ["Scenario.duration", "0.05", "at least the controller's dt = 0.1"],
    ),
    "scenario negative seed": (
        scenario_yaml("seed: -1\n"),
        ScenarioError,
        ["Scenario.seed", "-1", ">= 0"],
    ),
    # Python-API types (issue 15, class 7): a bool is not a number, a string not a list.
    "nmpc dt given a bool": (nmpc(dt=True), ValueError, ["NmpcConfig.dt", "True", POSITIVE]),
    "nmpc torque limit given a bool": (
        nmpc(torque_limit=True),
        ValueError,
        ["NmpcConfig.torque_limit", "True", "finite number > 0"],
    ),
    "nmpc Q given a string": (
        nmpc(Q="1234"),
        ValueError,
        ["NmpcConfig.Q", "'1234'", "not a sequence of numbers"],
    ),
    "nmpc Q given a dict": (
        nmpc(Q={1: 1, 2: 2, 3: 3, 4: 4}),
        ValueError,
        ["NmpcConfig.Q", "not a sequence of numbers"],
    ),
    "controller model not the backend's": (
        lambda: NmpcController(
            NmpcConfig(horizon=3),
            EquationsArmModel(ArmParams(M2=2.0)),
            backend=CasadiBackend(NmpcConfig(horizon=3)),
        ),
        ValueError,
        ["model and backend.model differ"],
    ),
    "controller params wrong type": (
        lambda: NmpcController(NmpcConfig(), model={"M1": 1.0}),
        TypeError,
        ["model", "ArmModel", "dict"],
    ),
}


def test_there_are_at_least_25_distinct_bad_inputs():
    assert len(CASES) >= 25


@pytest.mark.parametrize("name", list(CASES))
def test_bad_input_message_names_field_value_and_allowed_range(name):
    thunk, error_type, expected = CASES[name]
    with pytest.raises(error_type) as info:
        thunk()
    message = str(info.value)
    missing = [text for text in expected if text not in message]
    assert not missing, f"{name}: {missing} not in {message!r}"
    assert "\n" not in message.strip(), f"{name}: not one line: {message!r}"
