"""The NMPC's control step without its Python overhead (issue 13): the shortcuts of the hot
path give the same values, bit for bit, as the general code they stand in for."""

import dataclasses
import math

import numpy as np
import pytest

from drake_arm.arm_model import EquationsArmModel
from drake_arm.controllers import ocp
from drake_arm.controllers.fast_backend import SqpSolution
from drake_arm.references import Sinusoid
from tests.conftest import preview_at

MODEL = EquationsArmModel()


def _reference_problem(x0, preview, config, model, disturbance=None):
    """make_checked_problem as it was written before CheckedProblemMaker: the module's
    general steps, one after the other."""
    nodes = ocp._preview_nodes(preview, config)
    if not np.all(np.isfinite(nodes)):
        return None, ocp._NON_FINITE
    checked, report, feedforward = ocp._checked_nodes(nodes, config, model)
    if config.reference_governor is not None and np.all(np.isfinite(feedforward)):
        checked, feedforward = ocp._governed(checked, feedforward, config, model, disturbance)
    if config.torque_reference == "feedforward" and not np.all(np.isfinite(feedforward)):
        return None, dataclasses.replace(report, finite=False)
    if config.disturbance_input:
        d = np.zeros(config.nu) if disturbance is None else np.asarray(disturbance, dtype=float)
        x_ref, u_ref = ocp._x_u_ref(checked, feedforward, config, d)
        return ocp.OcpProblem(x0=x0, x_ref=x_ref, u_ref=u_ref, disturbance=d), report
    x_ref, u_ref = ocp._x_u_ref(checked, feedforward, config)
    return ocp.OcpProblem(x0=x0, x_ref=x_ref, u_ref=u_ref), report


CONFIGS = {
    "paper": {},
    "zero torque, tight bounds": dict(
        torque_reference="zero", position_lower=-0.5, position_upper=0.5
    ),
    "governor": dict(reference_governor=0.8, torque_limit=3.0),
    "the guards (governor and hold)": dict(reference_governor=0.9, terminal_hold=0.9),
    "disturbance": dict(disturbance_input=True, velocity_limit=1.0),
    "disturbance and governor": dict(
        disturbance_input=True, reference_governor=0.9, torque_limit=4.0
    ),
}


@pytest.mark.parametrize("fields", CONFIGS.values(), ids=CONFIGS.keys())
def test_checked_problem_maker_is_the_general_path_bit_for_bit(rng, fields):
    config = ocp.NmpcConfig(dt=0.01, prediction_step=0.1, **fields)
    maker = ocp.CheckedProblemMaker(config, MODEL)
    for t in rng.uniform(0, 20, size=12):
        reference = Sinusoid(amplitude=rng.uniform(0.2, 2.5, 2), frequency=rng.uniform(0.5, 4, 2))
        preview = preview_at(reference, t, config)
        x0 = rng.uniform(-1, 1, 4)
        d = rng.uniform(-2, 2, 2) if config.disturbance_input else None
        problem, report = maker(x0, preview, d)
        expected, expected_report = _reference_problem(x0, preview, config, MODEL, d)
        assert report == expected_report
        for name in ("x0", "x_ref", "u_ref", "disturbance", "p_ref"):
            value, want = getattr(problem, name), getattr(expected, name)
            if want is None:
                assert value is None
                continue
            assert value.tobytes() == want.tobytes() and value.shape == want.shape, name
            assert not value.flags.writeable, name
    # Faults: a non-finite preview, an overflowing feed-forward, a NaN x0.
    nan_preview = np.full(config.preview_size, np.nan)
    assert maker(np.zeros(4), nan_preview) == (None, ocp._NON_FINITE)
    huge = preview_at(Sinusoid(), 1.0, config).reshape(config.horizon + 1, -1)
    huge[:, 4:] = 1e308  # finite accelerations whose torque overflows
    problem, report = maker(np.zeros(4), huge.ravel())
    assert (problem is None) == (config.torque_reference == "feedforward")
    assert report == _reference_problem(np.zeros(4), huge.ravel(), config, MODEL)[1]
    with pytest.raises(ValueError, match="x0 has non-finite entries"):
        maker(np.array([0.0, np.nan, 0.0, 0.0]), preview_at(Sinusoid(), 1.0, config))
    with pytest.raises(ValueError, match="reference preview has 3 entries"):
        maker(np.zeros(4), np.zeros(3))


def _solutions():
    U = np.arange(10.0).reshape(5, 2)
    X = np.arange(24.0).reshape(6, 4) / 7
    plain = ocp.OcpSolution(
        u0=U[0], U=U, X=X, cost=1.5, success=True, status="s", iterations=3, solve_time=1e-5
    )
    sqp = SqpSolution(
        u0=U[0], U=U, X=X, cost=1.5, success=True, status="s", iterations=3, solve_time=1e-5,
        fast_status="s", fast_iterations=2, fast_solve_time=1e-6, warm_start_data="payload",
    )  # fmt: skip
    return plain, sqp


@pytest.mark.parametrize("kind", ["OcpSolution", "SqpSolution"])
def test_replace_plan_is_dataclasses_replace(kind):
    solution = dict(zip(["OcpSolution", "SqpSolution"], _solutions(), strict=True))[kind]
    X = solution.X.copy()
    X[0] = [9.0, 8.0, 7.0, 6.0]
    U = solution.U[::-1].copy()
    for fields in (dict(X=X), dict(u0=U[0].copy(), U=U, X=X.copy(), warm_start_data=None)):
        fast = ocp.replace_plan(solution, **fields)
        want = dataclasses.replace(solution, **{k: np.copy(v) if v is not None else v
                                                for k, v in fields.items()})  # fmt: skip
        assert type(fast) is type(want)
        for field in dataclasses.fields(want):
            a, b = getattr(fast, field.name), getattr(want, field.name)
            if isinstance(b, np.ndarray):
                assert a.tobytes() == b.tobytes() and not a.flags.writeable, field.name
            else:
                assert a == b, field.name
    assert solution.X[0, 0] == 0.0  # the original is untouched


def test_replace_plan_leaves_other_fields_and_classes_to_dataclasses(rng):
    plain, _ = _solutions()
    # A field replace_plan does not take over, and a list where an array should be: both go
    # through dataclasses.replace, which checks and converts them.
    assert ocp.replace_plan(plain, cost=2).cost == 2.0
    with pytest.raises(ValueError, match="X has shape"):
        ocp.replace_plan(plain, X=[[0.0]])

    @dataclasses.dataclass(frozen=True, eq=False)
    class Subclass(ocp.OcpSolution):
        def __post_init__(self):
            super().__post_init__()
            object.__setattr__(self, "status", self.status + "!")

    sub = Subclass(**{f.name: getattr(plain, f.name) for f in dataclasses.fields(plain)})
    assert ocp.replace_plan(sub, X=plain.X.copy()).status == "s!!"  # its __init__ ran


def test_with_p_ref_is_dataclasses_replace(rng):
    config = ocp.NmpcConfig()
    problem, _ = ocp.make_checked_problem(np.zeros(4), preview_at(Sinusoid(), 1.0, config), config)
    p_ref = rng.uniform(-1, 1, (config.horizon + 1, 3))
    fast, want = problem.with_p_ref(p_ref), dataclasses.replace(problem, p_ref=p_ref)
    for name in ("x0", "x_ref", "u_ref", "p_ref"):
        a, b = getattr(fast, name), getattr(want, name)
        assert a.tobytes() == b.tobytes() and a.shape == b.shape and not a.flags.writeable
    assert fast.disturbance is None and problem.p_ref is None
    p_ref[0, 0] = 5.0
    assert fast.p_ref[0, 0] != 5.0  # a copy
    with pytest.raises(ValueError, match="p_ref has shape"):
        problem.with_p_ref(np.zeros((2, 3)))
    with pytest.raises(ValueError, match="p_ref has non-finite entries"):
        problem.with_p_ref(np.full((config.horizon + 1, 3), np.nan))


def _numpy_trig_is_libm() -> bool:
    """Whether numpy's float64 sin and cos give libm's bits here (CasADi calls libm). On
    CPUs where numpy dispatches them to its own SIMD code (AVX-512) they may differ in
    the last bit."""
    x = np.random.default_rng(0).uniform(-1e3, 1e3, 4096)
    return np.array_equal(np.sin(x), [math.sin(v) for v in x]) and np.array_equal(
        np.cos(x), [math.cos(v) for v in x]
    )


NUMPY_TRIG_IS_LIBM = _numpy_trig_is_libm()


def _assert_same_preview(value: np.ndarray, want: np.ndarray) -> None:
    """The preview's CasADi call against numpy's arithmetic: bit for bit (signed zeros
    too) where numpy's sin and cos are libm's, else within a few units in the last place."""
    if NUMPY_TRIG_IS_LIBM:
        assert value.tobytes() == want.tobytes()
    else:
        np.testing.assert_array_max_ulp(value, want, maxulp=4)


def _sinusoid_rows_as_before(reference: Sinusoid, times) -> np.ndarray:
    """Sinusoid.evaluate_many as it was written before the preview's fast path: the
    fields made arrays per call, the products in the expression's order."""
    a, A = np.array(reference.offset), np.array(reference.amplitude)
    w, phi = np.array(reference.frequency), np.array(reference.phase)
    t = np.asarray(times, dtype=float)[:, np.newaxis]
    s, c = np.sin(w * t + phi), np.cos(w * t + phi)
    return np.hstack([a + A * s, A * w * c, -A * w**2 * s])


@pytest.mark.parametrize("joints", [2, 3, 7])
def test_reference_source_ports_are_the_old_arithmetic_bit_for_bit(rng, joints):
    from pydrake.trajectories import PiecewisePolynomial

    from drake_arm.references import ReferenceSource, TrajectoryReference

    sinusoid = Sinusoid(
        offset=tuple(rng.uniform(-0.5, 0.5, joints)), amplitude=tuple(rng.uniform(0, 2, joints)),
        frequency=tuple(rng.uniform(0, 4, joints)), phase=tuple(rng.uniform(-3, 3, joints)),
    )  # fmt: skip
    knots = np.linspace(0.0, 5.0, 6)
    spline = TrajectoryReference(
        PiecewisePolynomial.CubicShapePreserving(knots, rng.uniform(-1, 1, (joints, 6)), True)
    )
    for reference in (sinusoid, spline):
        for steps, step in ((5, 0.1), (0, 0.1), (8, 0.037)):
            source = ReferenceSource(reference, horizon_steps=steps, step=step)
            context = source.CreateDefaultContext()
            for t in (0.0, *rng.uniform(0, 60, 5)):
                context.SetTime(t)
                times = t + step * np.arange(steps + 1)
                if isinstance(reference, Sinusoid):
                    rows = _sinusoid_rows_as_before(reference, times)
                else:
                    rows = reference.evaluate_many(times)
                preview = source.get_output_port_preview().Eval(context)
                _assert_same_preview(np.asarray(preview), rows.ravel())
                desired = source.get_output_port_desired_state().Eval(context)
                if isinstance(reference, Sinusoid):
                    q, v, _ = np.split(_sinusoid_rows_as_before(reference, [t])[0], 3)
                else:
                    q, v, _ = reference.evaluate(t)
                assert desired.tobytes() == np.concatenate([q, v]).tobytes()
    # evaluate and evaluate_many are the old arithmetic too.
    times = rng.uniform(0, 60, 7)
    assert sinusoid.evaluate_many(times).tobytes() == _sinusoid_rows_as_before(
        sinusoid, times
    ).tobytes()


def test_sinusoid_preview_call_is_evaluate_into_bit_for_bit(rng):
    # The preview's buffered CasADi call against the numpy arithmetic, where folding a
    # constant would change a bit: zero offsets, amplitudes and phases (a + A·s with
    # a = 0 keeps -0.0 only without folding), negative frequencies, t = 0 and -0.0.
    fields = [
        dict(offset=0.0, amplitude=(0.0, 0.3), frequency=(-1.0, 2.0), phase=0.0),
        dict(offset=(0.0, -0.0), amplitude=(-0.5, 0.0), frequency=(0.0, -3.0), phase=(-0.0, 1.0)),
        dict(offset=tuple(rng.uniform(-1, 1, 7)), amplitude=tuple(rng.uniform(-2, 2, 7)),
             frequency=tuple(rng.uniform(-5, 5, 7)), phase=tuple(rng.uniform(-3, 3, 7))),
    ]  # fmt: skip
    for field in fields:
        reference = Sinusoid(**field)
        offsets = 0.1 * np.arange(6)
        preview = reference.preview_evaluator(offsets)
        out = np.zeros(offsets.size * 3 * reference.num_joints)
        for t in (0.0, -0.0, *rng.uniform(0, 1e3, 20)):
            preview(t, out)
            want = np.zeros((offsets.size, 3 * reference.num_joints))
            reference.evaluate_into(t + offsets, want)
            _assert_same_preview(out, want.ravel())


@pytest.fixture(scope="module")
def parsed_arm():
    """The paper's arm generated from its URDF: a CasADi inverse dynamics (the fused path)."""
    from drake_arm.studies.paper_2020 import paper_scenarios

    return paper_scenarios()[0].controller_model()


@pytest.mark.parametrize("fields", CONFIGS.values(), ids=CONFIGS.keys())
def test_checked_problem_maker_of_a_parsed_arm_is_the_general_path_bit_for_bit(
    rng, fields, parsed_arm
):
    config = ocp.NmpcConfig(dt=0.01, prediction_step=0.1, **fields)
    maker = ocp.CheckedProblemMaker(config, parsed_arm)
    assert (maker._fused is not None) == (not config.disturbance_input)
    clipped = governed = holds = 0
    for t in rng.uniform(0, 20, size=25):
        reference = Sinusoid(amplitude=rng.uniform(0.2, 3.5, 2), frequency=rng.uniform(0.5, 5, 2))
        preview = preview_at(reference, t, config)
        x0 = rng.uniform(-1, 1, 4)
        d = rng.uniform(-2, 2, 2) if config.disturbance_input else None
        problem, report = maker(x0, preview, d)
        expected, expected_report = _reference_problem(x0, preview, config, parsed_arm, d)
        assert report == expected_report
        clipped += report.clipped
        # The terminal hold where the reference is unfollowable (no disturbance here).
        hold = config.terminal_hold is not None and report.torque_excess > 0.0
        assert problem.hold == hold
        holds += hold
        if config.reference_governor is not None:  # the samples the governor scaled
            plain, _ = _reference_problem(
                x0, preview, dataclasses.replace(config, reference_governor=None), parsed_arm, d
            )
            governed += plain.x_ref.tobytes() != expected.x_ref.tobytes()
        for name in ("x0", "x_ref", "u_ref", "disturbance"):
            value, want = getattr(problem, name), getattr(expected, name)
            if want is None:
                assert value is None
                continue
            assert value.tobytes() == want.tobytes() and value.shape == want.shape, name
            assert not value.flags.writeable, name
    assert clipped > 0  # some references left the bounds: the clip and its flag are tested
    if config.reference_governor is not None:
        assert governed > 0
    if config.terminal_hold is not None:  # both paths of the fused maker with its guards ran
        assert 0 < governed < 25 and 0 < holds < 25
    # Overflowing torques (finite accelerations): the report and the problem as before.
    huge = preview_at(Sinusoid(), 1.0, config).reshape(config.horizon + 1, -1)
    huge[:, 4:] = 1e308
    huge[2, 5] = -1e308
    problem, report = maker(np.zeros(4), huge.ravel())
    expected, expected_report = _reference_problem(np.zeros(4), huge.ravel(), config, parsed_arm)
    assert report == expected_report and (problem is None) == (expected is None)
    # A different model for one sample (the adaptive NMPC's) takes the general path.
    other = ocp.EquationsArmModel()
    preview = preview_at(Sinusoid(), 2.0, config)
    problem, report = maker(np.zeros(4), preview, model=other)
    expected, _ = _reference_problem(np.zeros(4), preview, config, other)
    assert problem.u_ref.tobytes() == expected.u_ref.tobytes()


def _pid_update_as_before(controller, x, x_ref, fault, integral):
    """PidController's update as it was written before its scalar fast path (numpy): the
    new (fault, integral or None, torque or None, saturated) of one sample."""
    from drake_arm.controllers.pid import FAULT_INDEX

    n = controller.num_joints
    config = controller.config
    kp, ki, kd = (np.array(getattr(config, name)) for name in ("kp", "ki", "kd"))
    limit = np.array(config.torque_limit)
    velocity = np.array(config.velocity_limit)
    lower = np.concatenate([config.position_lower, -velocity])
    upper = np.concatenate([config.position_upper, velocity])
    fault = np.array(fault)
    fault[FAULT_INDEX["samples"]] += 1.0
    fault[FAULT_INDEX["measurement_fault"]] = float(not np.all(np.isfinite(x)))
    fault[FAULT_INDEX["reference_fault"]] = float(not np.all(np.isfinite(x_ref)))
    fault[FAULT_INDEX["reference_clipped"]] = 0.0
    fault[FAULT_INDEX["numerical_fault"]] = 0.0
    if fault[FAULT_INDEX["measurement_fault"]] or fault[FAULT_INDEX["reference_fault"]]:
        fault[FAULT_INDEX["held_samples"]] += 1.0
        return fault, None, None, np.zeros(n)
    clipped = np.clip(x_ref, lower, upper)
    if np.any(clipped != x_ref):
        fault[FAULT_INDEX["reference_clipped"]] = 1.0
        x_ref = clipped
    error = x_ref[:n] - x[:n]
    error_rate = x_ref[n:] - x[n:]
    unsaturated = kp * error + ki * integral + kd * error_rate
    torque = np.clip(unsaturated, -limit, limit)
    saturated = np.abs(unsaturated) > limit
    integrate = np.ones(n, dtype=bool)
    if config.anti_windup == "clamp":
        integrate = ~(saturated & (error * unsaturated > 0))
    new_integral = integral + np.where(integrate, error * config.dt, 0.0)
    if not (np.all(np.isfinite(unsaturated)) and np.all(np.isfinite(new_integral))):
        fault[FAULT_INDEX["numerical_fault"]] = 1.0
        fault[FAULT_INDEX["held_samples"]] += 1.0
        return fault, None, None, np.zeros(n)
    return fault, new_integral, torque, saturated.astype(float)


@pytest.mark.parametrize("anti_windup", ["clamp", "none"])
@pytest.mark.parametrize("joints", [2, 7])
def test_pid_update_is_the_numpy_law_bit_for_bit(rng, anti_windup, joints):
    from drake_arm.controllers.pid import PidConfig, PidController

    config = PidConfig(
        kp=tuple(rng.uniform(0, 500, joints)), ki=tuple(rng.uniform(0, 100, joints)),
        kd=tuple(rng.uniform(0, 30, joints)), dt=0.01, anti_windup=anti_windup,
        torque_limit=tuple(rng.uniform(1, 30, joints)), position_lower=0.0,
        position_upper=tuple(rng.uniform(0.5, 3, joints)), velocity_limit=2.0,
    )  # fmt: skip
    controller = PidController(config)
    context = controller.CreateDefaultContext()
    cases = [rng.uniform(-3, 3, (3, 2 * joints)) for _ in range(60)]
    cases[0][0, 0] = np.nan  # a NaN measurement
    cases[1][1, -1] = np.inf  # an infinite reference
    cases[2][1, :joints] = 0.0  # on the lower bound (0 rad): signed zeros
    cases[2][1, 0] = -0.0
    cases[3][0, 0] = 1e308  # finite, but the law overflows
    cases[3][1, 0] = -1e308
    seen = set()
    for x, x_ref, integral in cases:
        integral = integral[:joints] * rng.choice([0.0, 1.0, 100.0])
        fault = np.array(rng.integers(0, 5, 6), dtype=float)
        controller.GetInputPort("estimated_state").FixValue(context, x)
        controller.GetInputPort("desired_state").FixValue(context, x_ref)
        context.SetDiscreteState(controller._fault_index, fault)
        controller.set_integral(context, integral)
        values = context.get_discrete_state().Clone()
        controller._update(context, values)
        with np.errstate(over="ignore", invalid="ignore"):  # the overflow case
            want = _pid_update_as_before(controller, x, x_ref, fault, integral)
        indices = (controller._fault_index, controller._integral_index,
                   controller._control_index, controller._saturated_index)  # fmt: skip
        for index, expected in zip(indices, want, strict=True):
            value = values.get_vector(index).get_value()
            if expected is None:  # held: unchanged
                expected = context.get_discrete_state(index).get_value()
            assert value.tobytes() == np.asarray(expected, dtype=float).tobytes(), index
        seen.add(tuple(want[0][:3]) + (want[0][5], bool(want[3].any())))
    # Every branch was met: measurement / reference faults, clipping, overflow, saturation.
    assert {s[0] for s in seen} == {0.0, 1.0} and {s[1] for s in seen} == {0.0, 1.0}
    assert {s[2] for s in seen} == {0.0, 1.0} and {s[3] for s in seen} == {0.0, 1.0}
    assert True in {s[4] for s in seen}


# --- The lean path (NmpcController's usual compiled sample in one C call) ----------------

_PLAN_FIELDS = ("u0", "U", "X", "cost", "success", "status", "iterations", "fallback",
                "fast_status", "fast_iterations")  # fmt: skip


def _recording_controller(*args, **kwargs):
    """An NmpcController that keeps, after every update, its solver's last answer (the
    plan as get_last_solution returns it), the memory's age and plan (both paths'
    methods wrapped on the instance: the diagram takes NmpcController itself only)."""
    from drake_arm.controllers.nmpc import NmpcController

    controller = NmpcController(*args, **kwargs)
    controller.answers = []

    def recorded(method):
        def update(context, state, *rest):
            finished = method(context, state, *rest)
            if finished is not False:  # the lean path's False: the general path follows
                memory = state.get_abstract_state(controller._memory_index).get_value()
                controller.answers.append((memory.last_solution, memory.age, memory.plan))
            return finished

        return update

    controller._lean_update = recorded(controller._lean_update)
    controller._general_update = recorded(controller._general_update)
    controller.lean_solves = 0  # the fast lean path's sqpmethod calls
    if controller._fast_lean:
        solve = controller._lean.solve

        def counted():
            controller.lean_solves += 1
            solve()

        controller._lean.solve = counted
    return controller


def _lean_and_general_runs(config, options, scenario, reference, parsed_arm):
    from drake_arm.controllers.compiled_backend import CompiledBackend
    from drake_arm.controllers.fast_backend import SqpBackend, SqpOptions
    from drake_arm.diagram import SimulateClosedLoop

    backend_class = SqpBackend if isinstance(options, SqpOptions) else CompiledBackend
    runs = {}
    for lean in (True, False):
        backend = backend_class(config, parsed_arm, options=options)
        controller = _recording_controller(config, parsed_arm, backend=backend, lean=lean)
        assert controller.uses_lean_path == lean
        result = SimulateClosedLoop(scenario, controller=controller, reference=reference)
        assert result.stopped_reason is None
        runs[lean] = (controller, result)
    (lean, lean_run), (general, general_run) = runs[True], runs[False]
    # The logs: state, torque, statistics (the Context's discrete state), bit for bit.
    for name in ("x", "u", "stats"):
        assert getattr(lean_run, name).tobytes() == getattr(general_run, name).tobytes(), name
    # The abstract state after every update: the same plans, statuses and ages.
    assert len(lean.answers) == len(general.answers) > 0
    for (a, age_a, plan_a), (b, age_b, plan_b) in zip(lean.answers, general.answers, strict=True):
        assert age_a == age_b
        for x, y in ((a, b), (plan_a, plan_b)):
            assert (x is None) == (y is None)
            if x is None:
                continue
            assert type(x) is type(y)
            for field in _PLAN_FIELDS:
                u, v = getattr(x, field), getattr(y, field)
                if isinstance(v, np.ndarray):
                    assert u.tobytes() == v.tobytes() and u.shape == v.shape, field
                    assert not u.flags.writeable, field
                else:
                    assert u == v and type(u) is type(v), field
            # The multipliers carried to the next sample (the hold's own too), bit for bit.
            m, n = x.warm_start_data, y.warm_start_data
            assert type(m) is type(n)
            for field in ("lam_x", "lam_g", "hold_x", "hold_g"):
                u, v = getattr(m, field, None), getattr(n, field, None)
                assert (u is None) == (v is None), field
                assert u is None or u.tobytes() == v.tobytes(), field
    assert general.lean_samples == 0
    return lean, general_run


def _lean_eligible(answers) -> int:
    """The samples the lean path should finish without a governor: after an accepted
    plan (age 0), the compiled step's own plan accepted (no hold, no fallback, no
    failure)."""
    count = 0
    for (answer, _, _), (_, age, plan) in zip(answers[1:], answers[:-1], strict=True):
        count += (
            age == 0 and plan is not None and answer is not None and answer.success
            and not answer.fallback and answer.fast_status in ("Solve_Succeeded", "RTI_Step_Taken")
        )  # fmt: skip
    return count


@pytest.fixture(scope="module")
def paper_dt001():
    from drake_arm.scenario import FaultSpec
    from drake_arm.studies.paper_2020 import paper_scenarios

    scenario = paper_scenarios(duration=3.0, backend="compiled")[0]
    assert scenario.name == "nmpc_dt0.01"
    # A sensor that stops answering for three samples: NaN measurements.
    return dataclasses.replace(scenario, faults=FaultSpec(sensor_dropouts=[[1.0, 0.03]]))


def test_lean_path_is_the_general_path_bit_for_bit(paper_dt001, parsed_arm):
    from drake_arm.controllers.compiled_backend import CompiledOptions
    from drake_arm.controllers.nmpc import STAT_INDEX

    # dt = 0.01 s, h = 0.1 s (no shift per sample), tight velocity and torque bounds and the
    # terminal hold: samples with a clipped reference, an active torque bound, a hold
    # (the hold SQP's), a NaN measurement, and the lean path's usual ones in between. Without
    # the governor, so that the lean path must finish every sample the compiled step did.
    config = dataclasses.replace(
        paper_dt001.controller_config(), terminal_hold=0.9, torque_limit=(20.0, 7.0),
        velocity_limit=(0.95, 0.95), reference_governor=None,
    )  # fmt: skip
    reference = Sinusoid(amplitude=(0.6, 0.4), frequency=(1.5, 2.5))
    lean, run = _lean_and_general_runs(
        config, CompiledOptions(), paper_dt001, reference, parsed_arm
    )
    stats = run.stats
    samples = int(stats[-1, STAT_INDEX["samples"]])
    assert samples == 300
    holds = sum(a is not None and a.fast_status == "Terminal_Hold" for a, _, _ in lean.answers)
    assert stats[:, STAT_INDEX["measurement_fault"]].sum() == 3
    assert stats[:, STAT_INDEX["reference_clipped"]].sum() > 0
    assert (np.abs(run.u) >= np.array(config.torque_limit) - 1e-9).any()  # the torque bound
    assert 0 < holds < samples
    assert lean.lean_samples == _lean_eligible(lean.answers) > 0


def test_lean_rti_path_is_the_general_path_bit_for_bit(paper_dt001, parsed_arm):
    from drake_arm.controllers.compiled_backend import CompiledOptions
    from drake_arm.controllers.nmpc import STAT_INDEX

    # dt = h = 0.1 s (one shift per sample), RTI with a defect limit that rejects some
    # steps: those are IPOPT's (the backend's fallback), the others the lean path's; the
    # paper's governor and hold, whose samples the general path takes.
    scenario = dataclasses.replace(
        paper_dt001, controller=dataclasses.replace(paper_dt001.controller, dt=0.1)
    )
    config = scenario.controller_config()
    reference = Sinusoid(amplitude=(0.6, 0.4), frequency=(1.5, 2.5))
    options = CompiledOptions(mode="rti", rti_defect_limit=1e-3)
    lean, run = _lean_and_general_runs(config, options, scenario, reference, parsed_arm)
    stats = run.stats
    assert stats[-1, STAT_INDEX["backend_fallbacks"]] > 0  # rejected RTI steps
    assert stats[:, STAT_INDEX["measurement_fault"]].sum() == 1
    assert config.reference_governor is not None and config.terminal_hold is not None
    assert 0 < lean.lean_samples <= _lean_eligible(lean.answers) < stats[-1, STAT_INDEX["samples"]]


def test_lean_path_only_where_it_is_the_general_path(parsed_arm):
    from drake_arm.controllers.compiled_backend import CompiledBackend
    from drake_arm.controllers.nmpc import NmpcController

    config = ocp.NmpcConfig(dt=0.01, prediction_step=0.1, backend="compiled")
    backend = CompiledBackend(config, parsed_arm)
    assert NmpcController(config, parsed_arm, backend=backend).uses_lean_path
    assert not NmpcController(config, parsed_arm, backend=backend, lean=False).uses_lean_path
    # The paper's equations (a numpy feed-forward), a solve-time cap: the general path.
    assert not NmpcController(config).uses_lean_path
    capped = dataclasses.replace(config, max_solve_time=1.0)
    backend = CompiledBackend(capped, parsed_arm)
    assert not NmpcController(capped, parsed_arm, backend=backend).uses_lean_path
    with pytest.raises(ValueError, match="lean = 1 is not allowed"):
        NmpcController(config, parsed_arm, backend=backend, lean=1)
    # A backend built for other guards (the lean call would decide them by its config):
    # the general path, which decides them by the controller's.
    guarded = dataclasses.replace(config, reference_governor=0.9, terminal_hold=0.9)
    other = CompiledBackend(guarded, parsed_arm)
    assert not NmpcController(config, parsed_arm, backend=other).uses_lean_path


def test_lean_step_call_is_the_backends_solve_bit_for_bit(rng, parsed_arm):
    # One call of the lean function against CompiledBackend.solve on the problem and warm
    # start the general path builds, from random states and references (bounds active on
    # some): the same plan and u_0, bit for bit; a NaN measurement is not accepted.
    from drake_arm.controllers.compiled_backend import CompiledBackend
    from drake_arm.controllers.nmpc import NmpcController

    config = ocp.NmpcConfig(dt=0.1, backend="compiled", torque_limit=(15.0, 8.0))
    backend = CompiledBackend(config, parsed_arm)
    controller = NmpcController(config, parsed_arm, backend=backend)
    lean, maker = controller._lean, controller._make_problem
    transcription = backend.transcription
    accepted = saturated = 0
    for t in rng.uniform(0, 20, 30):
        reference = Sinusoid(amplitude=rng.uniform(0.1, 1.0, 2), frequency=rng.uniform(0.5, 3, 2))
        preview = preview_at(reference, t, config)
        x_hat = rng.uniform(-0.5, 0.5, 4)
        problem, _ = maker(x_hat, preview)
        previous = backend.solve(problem)  # a plan to shift (dt = h: one node)
        if not previous.success or problem.hold:
            continue
        x_next = previous.X[1] + rng.normal(0, 1e-3, 4)
        t_next = t + config.dt
        preview_next = preview_at(reference, t_next, config)
        problem_next, _ = maker(x_next, preview_next)
        expected = backend.solve(problem_next, backend.shift(previous, x_next))
        lean.w_prev[:] = transcription.pack(previous.X, previous.U)
        lean.x_hat[:], lean.preview[:] = x_next, preview_next
        ok, _ = lean()
        want = expected.success and not expected.fallback and not problem_next.hold
        assert ok == want
        if ok:
            accepted += 1
            assert lean.w.tobytes() == transcription.pack(expected.X, expected.U).tobytes()
            assert lean.u0.tobytes() == expected.u0.tobytes()
            saturated += bool(np.any(np.abs(expected.U) >= np.array(config.torque_limit) - 1e-9))
        lean.x_hat[1] = np.nan
        ok, _ = lean()
        assert not ok and not lean.w.any()  # the solve skipped: zeros
    assert accepted > 10 and saturated > 0


def test_no_lean_path_when_it_cannot_be_built(tmp_path, parsed_arm):
    # The step's library gone from its cache folder after the backend loaded it (a cache
    # cleaned under a running process): the lean function cannot link it, so the
    # controller warns and takes the general path, which still solves.
    import shutil

    from drake_arm.controllers.compiled_backend import CompiledBackend, CompiledOptions
    from drake_arm.controllers.nmpc import NmpcController

    config = ocp.NmpcConfig(dt=0.1, backend="compiled")
    library = CompiledBackend(config, parsed_arm).library
    shutil.copy(library, tmp_path / library.name)  # the same hash: found, not compiled
    backend = CompiledBackend(config, parsed_arm, options=CompiledOptions(cache_dir=tmp_path))
    assert backend.library == tmp_path / library.name
    (tmp_path / library.name).unlink()
    with pytest.warns(RuntimeWarning, match="no lean path"):
        controller = NmpcController(config, parsed_arm, backend=backend)
    assert not controller.uses_lean_path
    context = controller.CreateDefaultContext()
    controller.get_input_port_estimated_state().FixValue(context, np.zeros(4))
    controller.get_input_port_reference_preview().FixValue(
        context, preview_at(Sinusoid(), 0.0, config)
    )
    state = context.get_mutable_state()
    controller._update(context, state)
    assert controller.get_last_solution(context).success


# --- The fast backend's lean path (FastLeanStep: prepare, sqpmethod, finish) -------------


def test_fast_lean_path_is_the_general_path_bit_for_bit(paper_dt001, parsed_arm):
    from drake_arm.controllers.fast_backend import SqpOptions
    from drake_arm.controllers.nmpc import STAT_INDEX

    # As the compiled test: dt = 0.01 s (no shift), clipped references, active torque
    # bounds, hold samples (the hold SQP's), NaN measurements; and a max_iter of 3 that
    # rejects some SQP solves (IPOPT's answers, whose multipliers the next lean sample
    # shifts).
    config = dataclasses.replace(
        paper_dt001.controller_config(), terminal_hold=0.9, torque_limit=(20.0, 7.0),
        velocity_limit=(0.95, 0.95), reference_governor=None, backend="fast",
    )  # fmt: skip
    reference = Sinusoid(amplitude=(0.6, 0.4), frequency=(1.5, 2.5))
    lean, run = _lean_and_general_runs(config, SqpOptions(), paper_dt001, reference, parsed_arm)
    stats = run.stats
    samples = int(stats[-1, STAT_INDEX["samples"]])
    assert samples == 300
    holds = sum(a is not None and a.fast_status == "Terminal_Hold" for a, _, _ in lean.answers)
    assert stats[:, STAT_INDEX["measurement_fault"]].sum() == 3
    assert stats[:, STAT_INDEX["reference_clipped"]].sum() > 0
    assert (np.abs(run.u) >= np.array(config.torque_limit) - 1e-9).any()
    assert 0 < holds < samples
    assert lean.lean_samples == _lean_eligible(lean.answers) > 0


def test_fast_lean_path_with_shifts_bit_for_bit(paper_dt001, parsed_arm):
    from drake_arm.controllers.fast_backend import SqpOptions
    from drake_arm.controllers.nmpc import STAT_INDEX

    # dt = h = 0.1 s (one shift of plan and multipliers per sample), the paper's governor
    # and hold (the general path's samples), the hold solved by IPOPT: the lean samples
    # after a hold start from IPOPT's multipliers, shifted.
    scenario = dataclasses.replace(
        paper_dt001, controller=dataclasses.replace(paper_dt001.controller, dt=0.1)
    )
    config = dataclasses.replace(scenario.controller_config(), backend="fast")
    reference = Sinusoid(amplitude=(0.6, 0.4), frequency=(1.5, 2.5))
    options = SqpOptions(hold_solver="ipopt")
    succeeded = "Solve_Succeeded"
    lean, run = _lean_and_general_runs(config, options, scenario, reference, parsed_arm)
    stats = run.stats
    assert stats[:, STAT_INDEX["measurement_fault"]].sum() == 1
    assert 0 < lean.lean_samples == _lean_eligible(lean.answers) < stats[-1, STAT_INDEX["samples"]]
    # Lean samples right after IPOPT's hold samples.
    pairs = zip(lean.answers[:-1], lean.answers[1:], strict=True)
    after_hold = sum(
        None not in (a, b) and (a.fast_status, b.fast_status) == ("Terminal_Hold", succeeded)
        for (a, _, _), (b, _, _) in pairs
    )
    assert after_hold > 0


def test_fast_lean_path_rejected_solves_bit_for_bit(paper_dt001, parsed_arm):
    from drake_arm.controllers.fast_backend import SqpOptions
    from drake_arm.controllers.nmpc import STAT_INDEX

    # dt = h = 0.1 s, a reference beyond the torque limits and no hold or governor: failed
    # samples, IPOPT's fallbacks, and an SQP solve of the lean path that is rejected (its
    # sample then the general path's, which solves it again).
    scenario = dataclasses.replace(
        paper_dt001, controller=dataclasses.replace(paper_dt001.controller, dt=0.1)
    )
    config = dataclasses.replace(
        scenario.controller_config(), backend="fast", torque_limit=(20.0, 7.0),
        terminal_hold=None, reference_governor=None, velocity_limit=(0.95, 0.95),
    )  # fmt: skip
    reference = Sinusoid(amplitude=(1.5, 1.5), frequency=(1.5, 2.5))
    lean, run = _lean_and_general_runs(config, SqpOptions(), scenario, reference, parsed_arm)
    stats = run.stats
    assert stats[-1, STAT_INDEX["backend_fallbacks"]] > 0
    assert stats[-1, STAT_INDEX["failures"]] > 0
    assert 0 < lean.lean_samples == _lean_eligible(lean.answers) < lean.lean_solves


def test_fast_lean_step_calls_are_the_backends_solve_bit_for_bit(rng, parsed_arm):
    # FastLeanStep's calls against SqpBackend.solve on the problem and warm start (plan and
    # multipliers shifted one node) the general path builds, from random states and
    # references (bounds active on some): the same solver inputs, plan, u_0, multipliers
    # and iterations, bit for bit; a NaN measurement is not ready.
    from drake_arm.controllers.fast_backend import SqpBackend
    from drake_arm.controllers.nmpc import STAT_INDEX, NmpcController

    config = ocp.NmpcConfig(dt=0.1, backend="fast", torque_limit=(15.0, 8.0))
    backend = SqpBackend(config, parsed_arm)
    controller = NmpcController(config, parsed_arm, backend=backend)
    lean, maker = controller._lean, controller._make_problem
    transcription = backend.transcription
    names = ("x0", "p", "lam_x0", "lam_g0")
    accepted = saturated = 0
    for t in rng.uniform(0, 20, 30):
        reference = Sinusoid(amplitude=rng.uniform(0.1, 1.0, 2), frequency=rng.uniform(0.5, 3, 2))
        preview = preview_at(reference, t, config)
        x_hat = rng.uniform(-0.5, 0.5, 4)
        problem, _ = maker(x_hat, preview)
        previous = backend.solve(problem)  # a plan to shift (dt = h: one node)
        if not previous.success or problem.hold:
            continue
        x_next = previous.X[1] + rng.normal(0, 1e-3, 4)
        preview_next = preview_at(reference, t + config.dt, config)
        problem_next, _ = maker(x_next, preview_next)
        expected = backend.solve(problem_next, backend.shift(previous, x_next))
        inputs = {name: backend._inputs[name].copy() for name in names}
        data = previous.warm_start_data
        lean.plan_prev[:] = np.concatenate([
            transcription.pack(previous.X, previous.U), previous.u0, data.lam_x, data.lam_g
        ])  # fmt: skip
        lean.x_hat[:], lean.preview[:] = x_next, preview_next
        for name in names:  # prepare must write every input itself
            backend._inputs[name][:] = np.nan
        lean.prepare()
        assert lean.flags[0] == float(not problem_next.hold)
        if problem_next.hold:
            continue
        for name in names:
            assert backend._inputs[name].tobytes() == inputs[name].tobytes(), name
        lean.solve()
        stats = lean.solver_buffer.stats()
        lean.numbers[:] = stats["iter_count"], lean.flags[1], lean.flags[2]
        lean.finish()
        ok = bool(stats["success"]) and lean.inside[0] == 1.0
        assert ok == (expected.success and not expected.fallback)
        if ok:
            accepted += 1
            solution = lean.plan_solution(lean.plan, (expected.cost, stats["iter_count"], 0.0))
            for field in ("u0", "U", "X"):
                assert getattr(solution, field).tobytes() == getattr(expected, field).tobytes()
            for field in ("lam_x", "lam_g"):
                got = getattr(solution.warm_start_data, field)
                assert got.tobytes() == getattr(expected.warm_start_data, field).tobytes()
            assert solution.iterations == expected.iterations
            assert lean.statistics[STAT_INDEX["iterations"]] == expected.iterations
            assert lean.statistics[STAT_INDEX["cost"]] == expected.cost
            saturated += bool(np.any(np.abs(expected.U) >= np.array(config.torque_limit) - 1e-9))
        lean.x_hat[1] = np.nan
        lean.prepare()
        assert lean.flags[0] == 0.0
    assert accepted > 10 and saturated > 0


def test_fast_lean_path_only_where_it_is_the_general_path(parsed_arm):
    from drake_arm.controllers.fast_backend import SqpBackend, SqpOptions
    from drake_arm.controllers.nmpc import NmpcController

    config = ocp.NmpcConfig(dt=0.01, prediction_step=0.1, backend="fast")
    backend = SqpBackend(config, parsed_arm)
    assert NmpcController(config, parsed_arm, backend=backend).uses_lean_path
    assert not NmpcController(config, parsed_arm, backend=backend, lean=False).uses_lean_path
    # The stage-wise layout (HPIPM), a solve-time cap, the paper's equations: general.
    hpipm = SqpBackend(config, parsed_arm, options=SqpOptions(qpsol="hpipm"))
    assert not NmpcController(config, parsed_arm, backend=hpipm).uses_lean_path
    capped = dataclasses.replace(config, max_solve_time=1.0)
    capped_backend = SqpBackend(capped, parsed_arm)
    assert not NmpcController(capped, parsed_arm, backend=capped_backend).uses_lean_path
    assert not NmpcController(config).uses_lean_path
    with pytest.raises(ValueError, match="only in w's own layout"):
        hpipm.lean_step(None, 0, None, 0)


def test_fast_lean_rti_path_is_the_general_path_bit_for_bit(paper_dt001, parsed_arm):
    from drake_arm.controllers.fast_backend import SqpOptions
    from drake_arm.controllers.nmpc import STAT_INDEX

    # RTI at dt = h = 0.1 s with a defect limit that rejects some steps (IPOPT's answers,
    # after the lean path's rejected call), the paper's governor and hold (the general
    # path's samples), a NaN measurement.
    scenario = dataclasses.replace(
        paper_dt001, controller=dataclasses.replace(paper_dt001.controller, dt=0.1)
    )
    config = dataclasses.replace(scenario.controller_config(), backend="fast")
    reference = Sinusoid(amplitude=(0.6, 0.4), frequency=(1.5, 2.5))
    options = SqpOptions(mode="rti", rti_defect_limit=1e-3)
    lean, run = _lean_and_general_runs(config, options, scenario, reference, parsed_arm)
    stats = run.stats
    assert stats[-1, STAT_INDEX["backend_fallbacks"]] > 0  # rejected RTI steps
    assert stats[:, STAT_INDEX["measurement_fault"]].sum() == 1
    samples = stats[-1, STAT_INDEX["samples"]]
    assert 0 < lean.lean_samples == _lean_eligible(lean.answers) < lean.lean_solves < samples
