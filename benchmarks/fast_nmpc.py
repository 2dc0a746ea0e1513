"""Fast NMPC benchmark: drake-arm's backends against do-mpc, in one process, on one OCP.

Every solver runs the same closed loop: the default NMPC (N = 5, dt = h = 0.1 s,
Q, R, LQR terminal weight, hard bounds) on the default sinusoid, the plant being
the prediction model itself (one RK4 step per sample), so every converged solver
meets the same sequence of OCPs. Per control step it times, in wall clock:

  step   everything a controller pays per sample: the OCP from the reference
         (inverse-dynamics torque reference), the shifted warm start, the solve,
         the torque; for do-mpc, ``mpc.make_step(x)`` (its references are
         precomputed, so do-mpc is timed for less work than ours);
  solve  the backend's ``solve`` call alone (do-mpc: IPOPT's t_wall_total).

It prints mean, p50, p99 and max of each, and do-mpc's time divided by each
(how many times faster than do-mpc), then the solve time against the horizon N,
and the per-step overhead of the NmpcController inside a Drake diagram with
the MultibodyPlant arm.

do-mpc is the peer, never a dependency of drake-arm: install it in a separate
environment that sees drake-arm's packages, e.g.

    python3 -m venv .bench-venv
    echo "$(.venv/bin/python -c 'import site; print(site.getsitepackages()[0])')" \\
        > .bench-venv/lib/python3.11/site-packages/drake_arm_env.pth
    .bench-venv/bin/pip install do-mpc
    .bench-venv/bin/python benchmarks/fast_nmpc.py

(or ``pip install drake casadi numpy matplotlib do-mpc`` into a fresh venv).
Without do-mpc the script runs everything else and says how to get it.
"""

from __future__ import annotations

import argparse
import dataclasses
import importlib.util
import sys
import time
import warnings
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from drake_arm import dynamics  # noqa: E402
from drake_arm.arm_model import ArmModel, EquationsArmModel  # noqa: E402
from drake_arm.controllers import ocp  # noqa: E402
from drake_arm.controllers.casadi_backend import CasadiBackend  # noqa: E402
from drake_arm.controllers.fast_backend import (  # noqa: E402
    FatropBackend,
    SqpBackend,
    SqpOptions,
)
from drake_arm.controllers.ocp import NmpcConfig, OcpBackend  # noqa: E402
from drake_arm.references import ReferenceSource, Sinusoid  # noqa: E402

HORIZONS = (3, 5, 8, 10, 20, 50, 100)


def previews(config: NmpcConfig, reference, steps: int) -> list[np.ndarray]:
    """The reference preview at every sample k·dt, computed once for all solvers."""
    source = ReferenceSource(reference, horizon_steps=config.horizon, step=config.h)
    context = source.CreateDefaultContext()
    out = []
    for k in range(steps):
        context.SetTime(k * config.dt)
        out.append(np.array(source.get_output_port_preview().Eval(context)))
    return out


@dataclasses.dataclass
class Run:
    """Per-step timings (s) and the closed loop of one solver."""

    name: str
    step: np.ndarray
    solve: np.ndarray
    x: np.ndarray  # (steps + 1, 4)
    fallbacks: int = 0
    failures: int = 0
    build_time: float = 0.0  # s, constructing the solver (JIT included)


class BackendLoop:
    """An OcpBackend driven as NmpcController drives it (problem, shifted warm start)."""

    def __init__(self, backend: OcpBackend):
        self.backend = backend
        self.config = backend.config

    def run(self, name, x0, all_previews, build_time=0.0) -> Run:
        config, backend = self.config, self.backend
        steps = len(all_previews)
        x = np.array(x0, dtype=float)
        xs, step_times, solve_times = [x], np.zeros(steps), np.zeros(steps)
        plan, fallbacks, failures = None, 0, 0
        for k in range(steps):
            start = time.perf_counter()
            problem = ocp.make_problem(x, all_previews[k], config)
            warm = backend.shift(plan, x) if plan is not None else None
            solve_start = time.perf_counter()
            solution = backend.solve(problem, warm)
            solve_end = time.perf_counter()
            if solution.success:
                plan, torque = solution, solution.u0
            else:
                failures += 1
                torque = np.clip(warm.U[0] if warm is not None else np.zeros(2), -20, 20)
            step_times[k] = time.perf_counter() - start
            solve_times[k] = solve_end - solve_start
            fallbacks += int(getattr(solution, "fallback", False))
            x = np.asarray(backend.model.rk4_step(x, torque, config.dt), dtype=float)
            xs.append(x)
        return Run(name, step_times, solve_times, np.array(xs), fallbacks, failures, build_time)


def do_mpc_available() -> bool:
    return importlib.util.find_spec("do_mpc") is not None


class DoMpcLoop:
    """The same OCP in do-mpc: discrete RK4 model, the same cost, bounds and horizon."""

    def __init__(self, config: NmpcConfig, params: ArmModel, all_previews):
        import casadi as ca

        with warnings.catch_warnings():
            warnings.simplefilter("ignore")  # do-mpc's optional-feature notices
            import do_mpc
        self.config = config
        model = do_mpc.model.Model("discrete", "SX")
        x = model.set_variable("_x", "x", (4, 1))
        u = model.set_variable("_u", "u", (2, 1))
        x_ref = model.set_variable("_tvp", "x_ref", (4, 1))
        u_ref = model.set_variable("_tvp", "u_ref", (2, 1))
        model.set_rhs("x", params.rk4_step(x, u, config.h))
        model.setup()
        mpc = do_mpc.controller.MPC(model)
        mpc.settings.n_horizon = config.horizon
        mpc.settings.t_step = config.dt
        mpc.settings.n_robust = 0
        mpc.settings.store_full_solution = False
        mpc.settings.nlpsol_opts = {
            "ipopt.print_level": 0,
            "ipopt.sb": "yes",
            "print_time": 0,
            "record_time": True,  # for t_wall_total; as our backends
        }
        Q, R = np.diag(config.Q), np.diag(config.R)
        Q_N = ocp.terminal_weight(config, params)
        dx, du = x - x_ref, u - u_ref
        mpc.set_objective(
            lterm=ca.bilin(ca.DM(Q), dx, dx) + ca.bilin(ca.DM(R), du, du),
            mterm=ca.bilin(ca.DM(Q_N), dx, dx),
        )
        mpc.set_rterm(u=0.0)  # no Δu penalty: the paper's cost has none
        x_min, x_max = config.state_bounds()
        mpc.bounds["lower", "_x", "x"] = x_min
        mpc.bounds["upper", "_x", "x"] = x_max
        mpc.bounds["lower", "_u", "u"] = -np.array(config.torque_limit)
        mpc.bounds["upper", "_u", "u"] = np.array(config.torque_limit)
        self._template = mpc.get_tvp_template()
        self._references = [ocp.reference_from_preview(p, config, params) for p in all_previews]
        mpc.set_tvp_fun(self._tvp)
        with warnings.catch_warnings():
            warnings.simplefilter("ignore")
            mpc.setup()
        self.mpc = mpc

    def _tvp(self, t_now):
        x_ref, u_ref = self._references[round(float(np.ravel(t_now)[0]) / self.config.dt)]
        N = self.config.horizon
        for k in range(N + 1):
            self._template["_tvp", k, "x_ref"] = x_ref[k]
            self._template["_tvp", k, "u_ref"] = u_ref[min(k, N - 1)]
        return self._template

    def run(self, name, x0, build_time=0.0) -> Run:
        mpc, config = self.mpc, self.config
        steps = len(self._references)
        x = np.array(x0, dtype=float)
        mpc.reset_history()
        mpc.t0 = 0.0
        mpc.x0 = x.reshape(4, 1)
        mpc.set_initial_guess()
        xs, step_times, solve_times, failures = [x], np.zeros(steps), np.zeros(steps), 0
        for k in range(steps):
            start = time.perf_counter()
            torque = np.asarray(mpc.make_step(x.reshape(4, 1))).ravel()
            step_times[k] = time.perf_counter() - start
            stats = mpc.solver_stats
            solve_times[k] = stats["t_wall_total"]
            failures += int(not stats["success"])
            x = np.asarray(dynamics.rk4_step(x, torque, config.dt), dtype=float)
            xs.append(x)
        return Run(name, step_times, solve_times, np.array(xs), 0, failures, build_time)


def built(factory):
    start = time.perf_counter()
    value = factory()
    return value, time.perf_counter() - start


def drake_backend_class():
    try:
        from drake_arm.controllers.drake_backend import DrakeBackend
    except ImportError as error:
        print(
            f"[skip] Drake backend: drake_arm.controllers.drake_backend does not import ({error})"
        )
        return None
    return DrakeBackend


def run_all(
    config: NmpcConfig, steps: int, repeats: int, *, with_drake=True, only=None
) -> list[Run]:
    """Every solver (or those named in ``only``) on the same closed loop, ``repeats``
    times; timings pooled."""
    params = EquationsArmModel()
    all_previews = previews(config, Sinusoid(), steps)
    x0 = np.zeros(4)
    makers = {
        "ipopt (casadi)": lambda: CasadiBackend(config, params),
        "fast sqp (default)": lambda: SqpBackend(config, params),
        "fast sqp rti": lambda: SqpBackend(config, params, options=SqpOptions(mode="rti")),
        "fast sqp exact-hess": lambda: SqpBackend(
            config, params, options=SqpOptions(hessian="exact")
        ),
        "fast sqp no-jit": lambda: SqpBackend(config, params, options=SqpOptions(jit="off")),
        "fatrop": lambda: FatropBackend(config, params),
    }
    drake_class = drake_backend_class() if with_drake else None
    if drake_class is not None:
        makers["drake (mathprog)"] = lambda: drake_class(config, params)
    loops = {}
    for name, make in makers.items():
        if only is not None and name not in only:
            continue
        backend, build_time = built(make)
        loops[name] = (BackendLoop(backend), build_time)
        if isinstance(backend, SqpBackend) and not backend.jit_enabled:
            print(f"[note] {name}: runs without JIT")
    if do_mpc_available():
        loops["do-mpc"] = built(lambda: DoMpcLoop(config, params, all_previews))
    else:
        print("[skip] do-mpc: not importable here; see this script's docstring to install it")
    # Round robin over the solvers, so that a slow spell of the machine is shared.
    results = {name: [] for name in loops}
    for _ in range(repeats):
        for name, (loop, build_time) in loops.items():
            if name == "do-mpc":
                results[name].append(loop.run(name, x0, build_time))
            else:
                results[name].append(loop.run(name, x0, all_previews, build_time))
    runs = [pool(pooled) for pooled in results.values()]
    return runs


def pool(runs: list[Run]) -> Run:
    """Timings of repeated runs pooled (first, cold-start sample of each dropped)."""
    first = runs[0]
    return Run(
        first.name,
        np.concatenate([r.step[1:] for r in runs]),
        np.concatenate([r.solve[1:] for r in runs]),
        first.x,
        sum(r.fallbacks for r in runs),
        sum(r.failures for r in runs),
        first.build_time,
    )


def summary(times: np.ndarray) -> np.ndarray:
    """(mean, p50, p99, max) in ms."""
    return 1e3 * np.array([times.mean(), *np.percentile(times, [50, 99]), times.max()])


def print_table(runs: list[Run], config: NmpcConfig) -> None:
    peer = next((r for r in runs if r.name == "do-mpc"), None)
    reference = next(r for r in runs if r.name.startswith("ipopt"))
    Q = np.array(config.Q)
    for kind in ("step", "solve"):
        print(f"\nper-{kind} wall time, ms (N = {config.horizon}, dt = {config.dt} s)")
        header = f"{'solver':22s} {'mean':>8s} {'p50':>8s} {'p99':>8s} {'max':>8s}"
        if peer is not None:
            header += f" | {'do-mpc / this: mean':>20s} {'p50':>6s} {'p99':>6s} {'max':>6s}"
        print(header + f" | {'build s':>7s} {'fallb.':>6s} {'fail':>4s}")
        base = summary(getattr(peer, kind)) if peer is not None else None
        for run in runs:
            stats = summary(getattr(run, kind))
            line = f"{run.name:22s} " + " ".join(f"{v:8.3f}" for v in stats)
            if base is not None:
                ratio = base / stats
                line += f" | {ratio[0]:19.1f}x {ratio[1]:5.1f}x {ratio[2]:5.1f}x {ratio[3]:5.1f}x"
            line += f" | {run.build_time:7.2f} {run.fallbacks:6d} {run.failures:4d}"
            print(line)
    print("\nclosed loop vs the IPOPT backend (same plant, same references)")
    for run in runs:
        n = min(len(run.x), len(reference.x))
        deviation = np.max(np.abs(run.x[:n, :2] - reference.x[:n, :2]))
        print(f"  {run.name:22s} max |q - q_ipopt| = {deviation:.2e} rad")
    del Q


def tracking_costs(config: NmpcConfig, duration: float = 10.0, dts=(0.1, 0.01)) -> None:
    """RTI against converged SQP: the closed loop's tracking cost Σ (x−x_ref)ᵀQ(x−x_ref)·dt."""
    print(f"\nRTI tracking cost over {duration} s (closed loop on the RK4 model; lower is better)")
    header = ("reference, start", "dt", "converged", "rti", "rti/conv", "fallbacks c/r")
    print(
        f"{header[0]:36s} {header[1]:>5s} {header[2]:>10s} {header[3]:>10s} "
        f"{header[4]:>8s} {header[5]:>13s}"
    )
    faster = Sinusoid(amplitude=(0.4, 0.3), frequency=(1.6, 2.6))
    cases = [
        ("default sinusoid, x0 = 0", Sinusoid(), np.zeros(4)),
        ("w (1.6, 2.6) rad/s, x0 = 0", faster, np.zeros(4)),
        ("default, x0 = (1, -1, 0, 0)", Sinusoid(), np.array([1.0, -1.0, 0.0, 0.0])),
    ]
    for label, reference, x0 in cases:
        for dt in dts:
            cfg = dataclasses.replace(config, dt=dt)
            all_previews = previews(cfg, reference, round(duration / dt))
            x_ref = np.array([ocp.reference_from_preview(p, cfg)[0][0] for p in all_previews])
            costs, fallbacks = [], []
            for options in (SqpOptions(), SqpOptions(mode="rti")):
                run = BackendLoop(SqpBackend(cfg, options=options)).run("", x0, all_previews)
                dx = run.x[:-1] - x_ref
                costs.append(float(np.einsum("ki,i,ki->", dx, np.array(cfg.Q), dx) * dt))
                fallbacks.append(run.fallbacks)
            print(
                f"{label:36s} {dt:5.2f} {costs[0]:10.5f} {costs[1]:10.5f} "
                f"{costs[1] / costs[0]:8.5f} {fallbacks[0]:6d}/{fallbacks[1]:<6d}"
            )


def horizon_scaling(config: NmpcConfig, steps: int, horizons) -> None:
    """Per-step wall time against N for each solver (and build time, fallbacks)."""
    makers = {
        "ipopt (casadi)": lambda c: CasadiBackend(c),
        "fast sqp": lambda c: SqpBackend(c),
        "fast sqp rti": lambda c: SqpBackend(c, options=SqpOptions(mode="rti")),
        "fatrop": lambda c: FatropBackend(c),
    }
    names = list(makers) + (["do-mpc"] if do_mpc_available() else [])
    print("\nper-step wall time against the horizon N, ms: mean / p50 (build s, fallbacks)")
    print(f"{'N':>4s} " + " ".join(f"{name:>26s}" for name in names))
    for N in horizons:
        cfg = dataclasses.replace(config, horizon=N)
        all_previews = previews(cfg, Sinusoid(), steps)
        cells = []
        for name in names:
            if name == "do-mpc":
                loop, build_time = built(
                    lambda c=cfg, p=all_previews: DoMpcLoop(c, EquationsArmModel(), p)
                )
                run = loop.run(name, np.zeros(4))
            else:
                backend, build_time = built(lambda c=cfg, m=makers[name]: m(c))
                run = BackendLoop(backend).run(name, np.zeros(4), all_previews)
            stats = summary(run.step[1:])
            cells.append(f"{stats[0]:6.3f} / {stats[1]:6.3f} ({build_time:4.1f}, {run.fallbacks})")
        print(f"{N:4d} " + " ".join(f"{cell:>26s}" for cell in cells), flush=True)


def diagram_overhead(config: NmpcConfig, duration: float) -> None:
    """Per-control-step cost of the NmpcController in a diagram, apart from the solve."""
    from pydrake.systems.analysis import Simulator
    from pydrake.systems.framework import DiagramBuilder
    from pydrake.systems.primitives import TrajectorySource, VectorLogSink
    from pydrake.trajectories import PiecewisePolynomial

    from drake_arm.controllers.nmpc import STAT_INDEX, NmpcController
    from drake_arm.plant import AddMultibodyArm

    class Timed(OcpBackend):
        """Delegates to ``inner`` and records the wall time of every solve call."""

        def __init__(self, inner):
            super().__init__(inner.config, inner.model)
            self.inner, self.times = inner, []

        def solve(self, problem, warm_start=None):
            start = time.perf_counter()
            solution = self.inner.solve(problem, warm_start)
            self.times.append(time.perf_counter() - start)
            return solution

        def shift(self, solution, x0=None):
            return self.inner.shift(solution, x0)

    def simulate(torque_source):
        builder = DiagramBuilder()
        arm = AddMultibodyArm(builder)
        if torque_source is None:
            backend = Timed(SqpBackend(config))
            controller = builder.AddSystem(NmpcController(config, backend=backend))
            source = builder.AddSystem(
                ReferenceSource(Sinusoid(), horizon_steps=config.horizon, step=config.h)
            )
            builder.Connect(arm.state_output_port, controller.get_input_port_estimated_state())
            builder.Connect(
                source.get_output_port_preview(), controller.get_input_port_reference_preview()
            )
            torque = controller.get_output_port_control()
            stats_logger = builder.AddSystem(VectorLogSink(len(STAT_INDEX), config.dt))
            builder.Connect(
                controller.get_output_port_solver_statistics(), stats_logger.get_input_port()
            )
            reference_logger = builder.AddSystem(VectorLogSink(4, config.dt))
            builder.Connect(
                source.get_output_port_desired_state(), reference_logger.get_input_port()
            )
        else:
            backend, stats_logger = None, None
            torque = builder.AddSystem(torque_source).get_output_port()
        builder.Connect(torque, arm.torque_input_port)
        state_logger = builder.AddSystem(VectorLogSink(4, config.dt))
        builder.Connect(arm.state_output_port, state_logger.get_input_port())
        torque_logger = builder.AddSystem(VectorLogSink(2, config.dt))
        builder.Connect(torque, torque_logger.get_input_port())
        simulator = Simulator(builder.Build())
        simulator.Initialize()
        start = time.perf_counter()
        simulator.AdvanceTo(duration)
        wall = time.perf_counter() - start
        context = simulator.get_context()
        torque_log = torque_logger.FindLog(context)
        # The update times are kept out of the Context: the controller's TimingRecord.
        timing = None if stats_logger is None else controller.timing_record.array()
        return wall, torque_log, backend, timing

    steps = round(duration / config.dt)
    wall, torque_log, backend, timing = simulate(None)
    # The same plant driven by the same zero-order-hold torques without the controller:
    # what integrating the plant and logging cost by themselves.
    times, torques = torque_log.sample_times(), torque_log.data()
    replay = TrajectorySource(PiecewisePolynomial.ZeroOrderHold(times[1:], torques[:, 1:]))
    baseline_wall, *_ = simulate(replay)
    solve = float(np.sum(backend.times))
    update = float(np.sum(timing[:, 2]))  # t, solve_time, step_time
    per = 1e3 / steps
    print(
        f"\nNmpcController in a diagram, MultibodyPlant arm (continuous), fast backend,"
        f" dt = {config.dt} s, {steps} steps (ms per control step)"
    )
    print(f"  whole simulation                          {wall * per:8.3f}")
    print(f"  plant + integrator + loggers (replay)     {baseline_wall * per:8.3f}")
    print(f"  controller's share (whole - replay)       {(wall - baseline_wall) * per:8.3f}")
    print(f"    solve call (SqpBackend.solve)           {solve * per:8.3f}")
    print(f"    rest of the update (problem, shift, stats) {(update - solve) * per:5.3f}")
    print(
        f"    outside the update (events, ports, preview, logging) "
        f"{(wall - baseline_wall - update) * per:6.3f}"
    )
    print(
        f"  overhead = controller's share - solve     {(wall - baseline_wall - solve) * per:8.3f}"
    )
    micro_costs(config)


def micro_costs(config: NmpcConfig) -> None:
    """What the pieces of one NmpcController update cost, each timed alone (µs)."""
    import casadi as ca

    backend = SqpBackend(config)
    source = ReferenceSource(Sinusoid(), horizon_steps=config.horizon, step=config.h)
    context = source.CreateDefaultContext()
    context.SetTime(0.3)
    preview = np.array(source.get_output_port_preview().Eval(context))
    x = np.array([0.1, -0.1, 0.2, 0.1])
    problem = ocp.make_problem(x, preview, config)
    solution = backend.solve(problem)
    warm = backend.shift(solution, x)
    solver = backend.solver
    arguments = dict(
        x0=np.concatenate([warm.X.ravel(), warm.U.ravel()]),
        p=np.concatenate([problem.x0, problem.x_ref.ravel(), problem.u_ref.ravel()]),
        lbx=backend.variable_bounds[0],
        ubx=backend.variable_bounds[1],
        lbg=0,
        ubg=0,
    )

    def cost(function, repeat=2000):
        function()
        start = time.perf_counter()
        for _ in range(repeat):
            function()
        return 1e6 * (time.perf_counter() - start) / repeat

    def evaluate_preview():
        context.SetTime(context.get_time() + 1e-9)  # invalidate the cache
        source.get_output_port_preview().Eval(context)

    rows = [
        ("ReferenceSource preview Eval", evaluate_preview),
        (
            "make_problem (inverse dynamics, OcpProblem)",
            lambda: ocp.make_problem(x, preview, config),
        ),
        ("backend.shift (RK4 tail + multipliers)", lambda: backend.shift(solution, x)),
        ("SqpBackend.solve (warm)", lambda: backend.solve(problem, warm)),
        ("  the same solver called as solver(**args)", lambda: solver(**arguments)),
        ("  a trivial CasADi Function called from Python", _trivial_call(ca)),
    ]
    print("\n  pieces timed alone, µs per call")
    for label, function in rows:
        print(f"    {label:48s} {cost(function):8.1f}")


def _trivial_call(ca):
    x = ca.SX.sym("x", 4)
    function = ca.Function("f", [x], [2 * x])
    value = np.zeros(4)
    return lambda: function(value)


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(
        description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter
    )
    parser.add_argument("--steps", type=int, default=100, help="control steps per closed loop")
    parser.add_argument("--repeats", type=int, default=5, help="closed loops per solver, pooled")
    parser.add_argument(
        "--horizons", type=int, nargs="*", default=list(HORIZONS), help="N for the scaling table"
    )
    parser.add_argument("--duration", type=float, default=10.0, help="s, diagram overhead run")
    parser.add_argument("--quick", action="store_true", help="short runs, N up to 10")
    parser.add_argument("--smoke", action="store_true", help="a few steps of everything (tests)")
    args = parser.parse_args(argv)
    config = NmpcConfig()
    only, tracking, dts, overhead_dt = None, 10.0, (0.1, 0.01), 0.01
    if args.quick:
        args.steps, args.repeats, args.duration, tracking = 20, 1, 1.0, 2.0
        args.horizons = [h for h in args.horizons if h <= 10]
    if args.smoke:
        args.steps, args.repeats, args.duration, args.horizons = 4, 1, 0.3, [3]
        only = ("ipopt (casadi)", "fast sqp (default)", "fast sqp rti", "fatrop")
        tracking, dts, overhead_dt = 0.3, (0.1,), 0.1
    print(f"python {sys.version.split()[0]}; do-mpc available: {do_mpc_available()}")
    runs = run_all(config, args.steps, args.repeats, only=only)
    print_table(runs, config)
    tracking_costs(config, tracking, dts)
    horizon_scaling(config, args.steps, args.horizons)
    diagram_overhead(dataclasses.replace(config, dt=overhead_dt), args.duration)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
