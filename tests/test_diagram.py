"""The closed-loop diagram: wiring, log alignment, plant agreement, clean stops."""

import dataclasses

import numpy as np
import pytest
from pydrake.systems.analysis import Simulator
from pydrake.systems.framework import DiagramBuilder
from pydrake.trajectories import PiecewisePolynomial

from drake_arm.diagram import BuildClosedLoop, SimulateClosedLoop
from drake_arm.references import TrajectoryReference
from drake_arm.scenario import NmpcSpec, PidSpec, Scenario

PD = PidSpec(kp=[300.0, 200.0], ki=[0.0, 0.0], kd=[20.0, 10.0], dt=0.01, torque_limit=20.0)


def _pid_scenario(**changes):
    return dataclasses.replace(Scenario(name="pid", controller=PD, duration=1.0), **changes)


def test_build_returns_handles_a_script_can_wire_to():
    builder = DiagramBuilder()
    loop = BuildClosedLoop(scenario=_pid_scenario(), builder=builder)
    assert loop.controller_kind == "pid"
    assert loop.scene_graph is not None  # the multibody plant's
    assert loop.statistics_names[:2] == ("saturated_1", "saturated_2")  # then FAULT_NAMES
    # The handles belong to this builder's systems: a script can wire more to them.
    names = {system.get_name() for system in builder.GetSystems()}
    for system in (loop.plant, loop.controller, loop.reference_source, loop.state_logger):
        assert system.get_name() in names
    diagram = builder.Build()
    assert "pid_controller" in diagram.GetGraphvizString()


def test_logs_are_aligned_at_the_control_samples():
    # Oracle: the paper's PD law (Ki = 0) evaluated on the *logged* state and
    # reference of row k must give the logged torque of row k. This holds only if
    # row k's torque is the one computed at t_k and applied from t_k on.
    result = SimulateClosedLoop(_pid_scenario())
    assert result.completed, result.stopped_reason
    np.testing.assert_allclose(result.t, 0.01 * np.arange(100), atol=1e-12)
    assert result.x.shape == result.x_ref.shape == (100, 4) and result.u.shape == (100, 2)
    e = result.x_ref - result.x
    kp, kd = np.array(PD.kp), np.array(PD.kd)
    expected = np.clip(kp * e[:, :2] + kd * e[:, 2:], -20.0, 20.0)
    np.testing.assert_allclose(result.u, expected, atol=1e-9)
    # The PID's `saturated` statistic flags exactly the clipped samples.
    raw = kp * e[:, :2] + kd * e[:, 2:]
    np.testing.assert_array_equal(result.stats[:, :2] > 0.5, np.abs(raw) > 20.0)
    # The logged reference is the sinusoid itself.
    q_ref = np.array([0.4, 0.3]) * np.cos(np.outer(result.t, [0.8, 1.3]))  # the default
    np.testing.assert_allclose(result.x_ref[:, :2], q_ref, atol=1e-12)


def test_multibody_and_lagrangian_plants_agree():
    # Independent models of the same arm (URDF vs eqs. (5)-(15)); the integrator's
    # accuracy 1e-6 bounds the difference.
    multibody = SimulateClosedLoop(_pid_scenario())
    lagrange = SimulateClosedLoop(_pid_scenario(plant="lagrange"))
    np.testing.assert_allclose(multibody.x, lagrange.x, atol=1e-5)


def test_runs_are_repeatable():
    first, second = SimulateClosedLoop(_pid_scenario()), SimulateClosedLoop(_pid_scenario())
    np.testing.assert_array_equal(first.x, second.x)
    np.testing.assert_array_equal(first.u, second.u)


@pytest.mark.parametrize("controller", [PD, NmpcSpec(dt=0.1)])
def test_one_diagram_simulated_twice_in_fresh_contexts_gives_the_same_answers(controller):
    # Everything a controller remembers must live in the Context: a second
    # Simulator on the *same* diagram (same system objects) starts from scratch.
    builder = DiagramBuilder()
    scenario = _pid_scenario(controller=controller, plant="lagrange", duration=1.0)
    loop = BuildClosedLoop(scenario=scenario, builder=builder)
    diagram = builder.Build()

    def run():
        simulator = Simulator(diagram)
        loop.SetInitialState(simulator.get_mutable_context(), [0.45, 0.25, 0.0, 0.0])
        simulator.AdvanceTo(scenario.duration)
        log = loop.state_logger.FindLog(simulator.get_context())
        return log.data().copy()

    first, second = run(), run()
    assert first.shape[1] >= 10
    np.testing.assert_array_equal(first, second)


def test_a_falling_arm_stops_cleanly_with_its_reason():
    # Table 2's dt = 0.1 s PID gains cannot hold this arm upright (see pid.py).
    scenario = Scenario(
        name="falls",
        controller=PidSpec.from_preset("table2_dt0.1"),
        duration=20.0,
        abort_angle=1.0,
    )
    progress = []
    result = SimulateClosedLoop(scenario, progress=lambda t, T: progress.append(t))
    assert not result.completed
    assert "abort angle" in result.stopped_reason
    assert result.final_time < scenario.duration
    assert 0 < len(result.t) < 200
    assert np.all(np.isfinite(result.x)) and np.all(np.isfinite(result.u))
    assert np.max(np.abs(result.x[:, :2])) <= 1.0 + 1.0  # it stopped soon after leaving
    assert progress and progress[-1] == pytest.approx(result.final_time)


def test_a_script_can_supply_any_trajectory_reference():
    times = [0.0, 0.5, 1.0]
    knots = np.array([[0.0, 0.2, 0.1], [0.0, -0.1, 0.0]])
    reference = TrajectoryReference(PiecewisePolynomial.CubicShapePreserving(times, knots))
    result = SimulateClosedLoop(_pid_scenario(plant="lagrange"), reference=reference)
    np.testing.assert_allclose(result.x_ref[50, :2], reference.evaluate(0.5)[0], atol=1e-12)
    too_far = TrajectoryReference(PiecewisePolynomial.FirstOrderHold(times, 4 * knots + 3))
    with pytest.raises(ValueError, match="angle bounds"):
        BuildClosedLoop(scenario=_pid_scenario(), builder=DiagramBuilder(), reference=too_far)


def test_meshcat_draws_the_lagrangian_arm_too():
    from pydrake.geometry import Meshcat

    meshcat = Meshcat()
    builder = DiagramBuilder()
    loop = BuildClosedLoop(
        scenario=_pid_scenario(plant="lagrange"), builder=builder, meshcat=meshcat
    )
    assert loop.scene_graph is not None
    builder.Build()


def test_nmpc_closed_loop_logs_solver_statistics():
    scenario = Scenario(name="nmpc", controller=NmpcSpec(dt=0.1), duration=1.0, plant="lagrange")
    result = SimulateClosedLoop(scenario)
    assert result.completed, result.stopped_reason
    assert result.u.shape == (10, 2)
    assert np.all(np.abs(result.u) <= 20.0)
    solve_time = result.stat("solve_time")
    assert np.all(solve_time > 0)  # every row is a real solve, the first one included
    assert np.all(result.stat("success") == 1.0)


@pytest.mark.slow
@pytest.mark.parametrize("dt", [0.01, 0.1])
def test_nmpc_tracks_better_than_pid_on_the_default_scenario(dt):
    # The acceptance test: the default scenario over 10 s, at both dt,
    # the NMPC with Table 1's weights (the default) and with Table 2's (the
    # paper's runs) against the PID of Table 2 for that dt.
    from drake_arm.metrics import metrics_from_run
    from drake_arm.studies.paper_2020 import paper_scenarios

    nmpc_paper, pid = paper_scenarios((dt,), duration=10.0)
    nmpc_default = Scenario(
        name="nmpc_table1", controller=NmpcSpec(dt=dt, prediction_step=0.1), duration=10.0
    )
    runs = [metrics_from_run(SimulateClosedLoop(s)) for s in (nmpc_default, nmpc_paper, pid)]
    *nmpcs, pid = runs
    for nmpc in nmpcs:
        assert nmpc["completed"], nmpc["stopped_reason"]
        for stat in ("mean", "max"):
            assert all(np.less(nmpc["error"][stat], pid["error"][stat])), (stat, nmpc, pid)
    for run in runs:
        assert max(run["torque_abs_max"]) <= 20.0 + 1e-9, run["name"]
        assert run["torque_violations"] == 0


def test_a_controller_built_by_hand_closes_the_same_loop():
    """BuildClosedLoop(controller=...) wires a hand-built controller like the scenario's
    own: the same config and model give the same logs, bit for bit."""
    from drake_arm import NmpcController, PidController

    scenario = Scenario(name="nmpc", controller=NmpcSpec(dt=0.1), duration=1.0)
    own = SimulateClosedLoop(scenario)
    controller = NmpcController(scenario.controller_config(), scenario.controller_model())
    given = SimulateClosedLoop(scenario, controller=controller)
    np.testing.assert_array_equal(given.x, own.x)
    np.testing.assert_array_equal(given.u, own.u)
    with pytest.raises(ValueError, match="controller is a pid at dt = 0.01 s; the scenario's"):
        BuildClosedLoop(
            scenario=scenario,
            builder=DiagramBuilder(),
            controller=PidController(PD.to_config(scenario.limits)),
        )
    with pytest.raises(TypeError, match="NmpcController or a PidController, got Adder"):
        from pydrake.systems.primitives import Adder

        BuildClosedLoop(scenario=scenario, builder=DiagramBuilder(), controller=Adder(2, 2))


_RESULT_ARRAYS = ("t", "x", "x_ref", "u", "stats", "x_hat", "d_hat", "variance", "mass_hat")
_RESULT_FIELDS = (
    "final_time", "stopped_reason", "stopped_by", "left_bounds_time", "left_bounds"
)  # fmt: skip


# SimulateClosedLoop's keywords, none given: for diagram._simulate.
_NO_OPTIONS = dict(
    progress=None, reference=None, meshcat=None, controller_model=None, controller=None,
    stop=None, realtime_rate=None,
)  # fmt: skip


def _fall_scenario(**changes):
    # Table 2's dt = 0.1 s gains cannot hold the arm: it leaves its bounds, then falls.
    changes = {"duration": 8.0, **changes}
    return Scenario(name="falls", controller=PidSpec.from_preset("table2_dt0.1"), **changes)


def _payload_scenario():
    from drake_arm.scenario import FaultSpec, PayloadStepSpec

    # Two pick-ups, one between samples (1.005 s), one at a sample time, two at once.
    steps = [
        PayloadStepSpec(time=1.005, body="link2", mass=0.3, position=[0.0, 0.0, 1.0]),
        PayloadStepSpec(time=1.5, body="link1", mass=0.2, position=[0.0, 0.0, 0.5]),
        PayloadStepSpec(time=1.5, body="link2", mass=0.1, position=[0.0, 0.0, 0.5]),
    ]
    return _pid_scenario(duration=2.0, faults=FaultSpec(payload_steps=steps))


def _fixed_steps(step):
    from drake_arm.scenario import SimulatorSpec

    return SimulatorSpec(integration_scheme="runge_kutta2", max_step_size=step)


def _pulse_scenario(min_step_size):
    from drake_arm.scenario import FaultSpec, SimulatorSpec, TorquePulseSpec

    pulse = TorquePulseSpec(start=0.2, duration=0.1, torque=[1e6, 0.0])
    return _pid_scenario(
        faults=FaultSpec(torque_pulses=[pulse]),
        simulator=SimulatorSpec(min_step_size=min_step_size),
    )


@pytest.mark.parametrize(
    "make, monitored_runs",
    [
        (lambda: _pid_scenario(duration=3.0), 0),  # completes, never out of its bounds
        (lambda: Scenario(name="nmpc", duration=2.0), 0),  # the NMPC, the hold sample too
        (_payload_scenario, 0),  # payload steps between the chunks' ends
        (_fall_scenario, 0),  # leaves its bounds (the monitor from there), then falls
        (lambda: _fall_scenario(abort_angle=1.0), 0),  # stops inside a chunk: logs cut there
        # Fixed steps of dt: it stops at a sample time, whose logged sample the run keeps.
        (lambda: _fall_scenario(abort_angle=1.0, simulator=_fixed_steps(0.1)), 0),
        (lambda: _pulse_scenario(1e-3), 0),  # the integrator gives up after leaving bounds
        (lambda: _pulse_scenario(1e-12), 0),  # flung round past the abort angle in a chunk
    ],
)
def test_a_run_in_chunks_of_samples_is_the_run_monitored_at_every_step(
    monkeypatch, make, monitored_runs
):
    """SimulateClosedLoop's runs (Python between chunks of samples only, the state of every
    integrator step logged and checked after each chunk) are the runs with Drake's monitor
    after every step, bit for bit: logs, stop reason and time, the first exit from the bounds.
    Where a run stops inside a chunk, its logs end at the step the monitor stops it at."""
    from drake_arm import diagram

    scenario = make()
    reference = diagram._simulate(scenario, every_step=True, **_NO_OPTIONS)
    calls = []
    simulate = diagram._simulate

    def counted(scenario, *, every_step, **options):
        calls.append(every_step)
        return simulate(scenario, every_step=every_step, **options)

    monkeypatch.setattr(diagram, "_simulate", counted)
    chunked = SimulateClosedLoop(scenario)
    assert calls == [False] + [True] * monitored_runs
    for name in _RESULT_ARRAYS:
        np.testing.assert_array_equal(getattr(chunked, name), getattr(reference, name), name)
    for name in _RESULT_FIELDS:
        assert getattr(chunked, name) == getattr(reference, name), name
    assert len(chunked.t) > 3


def _ends(scenario, payload_times, chunk_wall_time):
    """The chunk ends of a run whose every chunk takes chunk_wall_time (s) of wall time."""
    from drake_arm import diagram

    now = [0.0]

    def clock():  # read at each end's start and its finish: one chunk passes in between
        now[0] += 0.5 * chunk_wall_time
        return now[0]

    return list(diagram._chunk_ends(scenario, payload_times, clock=clock))


def test_the_chunks_end_at_sample_times_and_the_payload_steps():
    from drake_arm import diagram

    scenario = _pid_scenario(duration=50.0)  # 5000 samples: chunks of up to 50 (1 %)
    fast = _ends(scenario, [1.005, 60.0], 0.0)  # 1, 2, 4, ... 32, then 50 samples a chunk
    k = [1, 3, 7, 15, 31, 63]
    assert fast[:7] == [i * 0.01 for i in k] + [1.005]
    assert fast[7:9] == [150 * 0.01, 200 * 0.01] and fast[-1] == 50.0
    assert len(fast) == 6 + 1 + 97 + 1  # to 0.63 s, 1.005 s, 1.5 ... 49.5 s, 50 s
    # A chunk slower than _CHUNK_WALL_TIME halves the next: here one sample a chunk.
    slow = _ends(_pid_scenario(duration=2.0), [1.005], 2 * diagram._CHUNK_WALL_TIME)
    assert slow == sorted([i * 0.01 for i in range(1, 200)] + [1.005, 2.0])
    short = _ends(_pid_scenario(duration=0.05), [], 0.0)
    assert short == [0.01, 0.02, 0.03, 0.04, 0.05]
    # A step at t = 0 (picked up after Initialize, as the monitored run does) and at a sample.
    assert _ends(_pid_scenario(duration=0.05), [0.0, 0.02, 0.05], 0.0) == [0.0, *short]


def test_progress_never_goes_back_and_ends_at_the_stop():
    # Table 2's dt = 0.1 s gains cannot hold the arm: it stops inside a chunk.
    scenario = _fall_scenario(duration=40.0, abort_angle=1.0)
    calls = []
    result = SimulateClosedLoop(scenario, progress=lambda t, duration: calls.append(t))
    assert result.stopped_by == "abort_angle"
    assert calls[0] == 0.0 and calls == sorted(calls), calls
    assert calls[-1] == result.final_time < scenario.duration


def test_the_wall_clock_budget_stops_a_slow_run_soon_after_it_is_spent():
    # The budget is looked at after each chunk, and chunks are sized by their wall time
    # (about 0.1 s): a run that crawls (the Python plant at 1e5 steps per simulated second,
    # ~0.07 s a sample) stops soon after its 0.2 s, not after a chunk of 50 samples (3.4 s).
    from drake_arm import diagram
    from drake_arm.scenario import SimulatorSpec

    slow = Scenario(
        name="slow",
        controller=PidSpec(dt=0.01),
        duration=50.0,
        plant="lagrange",
        simulator=SimulatorSpec(max_step_size=1e-5, min_step_size=1e-15, max_wall_time=0.2),
    )
    monitored = diagram._simulate(slow, every_step=True, **_NO_OPTIONS)
    chunked = SimulateClosedLoop(slow)
    assert monitored.stopped_by == chunked.stopped_by == "wall_time"
    assert chunked.wall_time < 2.0, chunked.wall_time
    assert 0 < chunked.final_time < 1.0
