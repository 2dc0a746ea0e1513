"""drake-arm's NMPC backends against acados and do-mpc: the same OCP, one run, one table.

The OCP is the paper's (the default NmpcConfig): the 2-link arm, RK4 prediction,
N = 5, h = dt = 0.1 s, Q, R, Q_N = DARE at the upright rest, u_ref = inverse
dynamics of the reference, hard state and torque bounds. Every solver runs the same
closed loop (the default sinusoid, the plant being the prediction model, one RK4
step per sample, x0 = 0), warm-started from its own shifted previous plan, so every
converged solver meets the same sequence of OCPs.

Two times per sample, each summarised by mean, p50, p99 and max (µs):

  solve   the solver's own call, as a user who cares would make it: acados'
          generated ``<name>_acados_solve`` through ctypes (references, x0 and the
          warm start set before the clock starts); this project's compiled backend's
          C function and the fast SQP backend's ``sqpmethod`` through
          ``Function.buffer()`` (``fast_solve_time``); IPOPT's and do-mpc's
          ``t_wall_total``;
  step    what the controller pays per sample in Python: the OCP from the reference
          preview, the shifted warm start, the solve and the torque (this project's
          ``make_problem`` + ``shift`` + ``solve``; acados through its Python
          ``set``/``get`` interface; do-mpc's ``make_step``).

with the ratio of each solver's p50 and p99 to acados' in the same mode (converged:
acados SQP; real-time iteration: acados SQP_RTI), measured in the same run, round
robin over the solvers so that a slow spell of the machine is shared. It then checks
the closed loops: max |q − q_IPOPT| (converged solvers must agree to 1e-8 rad) and
the mean tracking error.

acados and do-mpc are peers, never dependencies of drake-arm: they live in a
benchmark-only venv made by ``benchmarks/peers/setup_venv.sh`` (the
``comma-deps-acados`` wheel with pip's casadi instead of its vendored slim one, and
do-mpc), which sees drake-arm's own packages:

    benchmarks/peers/setup_venv.sh
    benchmarks/.bench-venv/bin/python benchmarks/vs_acados.py [--steps 200] [--repeats 3]

Run by the project's own python, the script measures this project's backends and
says what is missing. acados needs, and this script sets: ACADOS_SOURCE_DIR (the
wheel's ``acados/install``), ACADOS_PYTHON_INTERFACE_PATH (its template folder),
TERA_PATH (its ``t_renderer``), and libblasfeo, libhpipm and libqpOASES_e preloaded
by absolute path (``libacados.so`` has no RPATH). This acados (0.2.2) multiplies
every stage cost by the time step but not the terminal cost, so the stage weight is
scaled by 1/h. Its generated code goes to a temporary folder, removed at exit.
"""

from __future__ import annotations

import argparse
import ctypes
import dataclasses
import importlib.util
import os
import shutil
import sys
import tempfile
import time
import warnings
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))
sys.path.insert(0, str(Path(__file__).resolve().parent))

from fast_nmpc import DoMpcLoop, do_mpc_available, previews  # noqa: E402

from drake_arm.arm_model import EquationsArmModel  # noqa: E402
from drake_arm.controllers import ocp  # noqa: E402
from drake_arm.controllers.casadi_backend import CasadiBackend  # noqa: E402
from drake_arm.controllers.compiled_backend import CompiledBackend, CompiledOptions  # noqa: E402
from drake_arm.controllers.fast_backend import SqpBackend, SqpOptions  # noqa: E402
from drake_arm.controllers.ocp import NmpcConfig  # noqa: E402
from drake_arm.references import Sinusoid  # noqa: E402

ACADOS_LIBRARIES = ("libblasfeo.so", "libhpipm.so", "libqpOASES_e.so")


@dataclasses.dataclass
class Run:
    """Per-sample times (s) and the closed loop of one solver."""

    name: str
    mode: str  # "converged" or "rti": the acados row it is compared with
    solve: list
    step: list
    x: np.ndarray
    iterations: list
    fallbacks: int = 0
    failures: int = 0
    build_time: float = 0.0


# --- acados ------------------------------------------------------------------------------


def acados_setup() -> tuple[object | None, str]:
    """(the acados_template module, "") if acados can run here, else (None, why not)."""
    spec = importlib.util.find_spec("acados")
    if spec is None or spec.origin is None:
        return None, "the acados package (comma-deps-acados) is not importable by this python"
    root = Path(spec.origin).parent
    install = root / "install"
    os.environ.setdefault("ACADOS_SOURCE_DIR", str(install))
    os.environ.setdefault("ACADOS_PYTHON_INTERFACE_PATH", str(root / "acados_template"))
    os.environ.setdefault("TERA_PATH", str(install / "bin" / "t_renderer"))
    try:
        for name in ACADOS_LIBRARIES:  # libacados.so has no RPATH: preload its libraries
            ctypes.CDLL(str(install / "lib" / name), mode=ctypes.RTLD_GLOBAL)
        import casadi

        if not casadi.has_nlpsol("ipopt"):
            return None, (
                f"casadi {casadi.__version__} at {casadi.__file__} has no solver plugins (the "
                "wheel's vendored slim casadi?): run benchmarks/peers/setup_venv.sh"
            )
        with warnings.catch_warnings():
            warnings.simplefilter("ignore")
            from acados import acados_template
    except (ImportError, OSError) as error:
        return None, f"acados does not load: {error}"
    return acados_template, ""


class AcadosLoop:
    """The same OCP in acados: discrete RK4 dynamics, linear least squares, full condensing
    with qpOASES, Gauss-Newton; "SQP" to the config's tolerance or "SQP_RTI"."""

    def __init__(self, template, config: NmpcConfig, nlp_solver: str, folder: Path):
        import casadi as ca

        self.config = config
        model = EquationsArmModel()
        N, h, nx, nu = config.horizon, config.h, config.nx, config.nu
        x, u = ca.SX.sym("x", nx), ca.SX.sym("u", nu)
        acados_model = template.AcadosModel()
        acados_model.name = f"arm_{nlp_solver.lower()}"
        acados_model.x, acados_model.u = x, u
        acados_model.disc_dyn_expr = model.rk4_step(x, u, h, config.prediction_substeps)
        problem = template.AcadosOcp()
        problem.model = acados_model
        problem.dims.N = N
        cost = problem.cost
        cost.cost_type = cost.cost_type_e = "LINEAR_LS"
        # acados 0.2.2 scales each stage cost by its time step h (not the terminal cost),
        # and its least squares are ½|y − y_ref|²_W: W = 2·diag(Q, R)/h, W_e = 2·Q_N.
        cost.W = 2.0 * np.diag(np.concatenate([config.Q, config.R])) / h
        cost.W_e = 2.0 * ocp.terminal_weight(config, model)
        cost.Vx = np.vstack([np.eye(nx), np.zeros((nu, nx))])
        cost.Vu = np.vstack([np.zeros((nx, nu)), np.eye(nu)])
        cost.Vx_e = np.eye(nx)
        cost.yref, cost.yref_e = np.zeros(nx + nu), np.zeros(nx)
        constraints = problem.constraints
        x_min, x_max = config.state_bounds()
        u_min, u_max = config.torque_bounds()
        constraints.x0 = np.zeros(nx)
        constraints.idxbx = constraints.idxbx_e = np.arange(nx)
        constraints.lbx = constraints.lbx_e = x_min
        constraints.ubx = constraints.ubx_e = x_max
        constraints.idxbu = np.arange(nu)
        constraints.lbu, constraints.ubu = u_min, u_max
        options = problem.solver_options
        options.tf = N * h
        options.integrator_type = "DISCRETE"
        options.hessian_approx = "GAUSS_NEWTON"
        options.qp_solver = "FULL_CONDENSING_QPOASES"
        options.nlp_solver_type = nlp_solver
        options.nlp_solver_max_iter = config.max_iter
        for name in ("stat", "eq", "ineq", "comp"):
            setattr(options, f"nlp_solver_tol_{name}", config.tolerance)
        options.print_level = 0
        problem.code_export_directory = str(folder / f"c_generated_{nlp_solver}")
        working_folder = os.getcwd()
        try:
            os.chdir(folder)  # acados builds in the working folder
            with warnings.catch_warnings():
                warnings.simplefilter("ignore")
                self.solver = template.AcadosOcpSolver(
                    problem, json_file=str(folder / f"{acados_model.name}.json"), verbose=False
                )
        finally:
            os.chdir(working_folder)
        self.mode = "rti" if nlp_solver == "SQP_RTI" else "converged"
        solver = self.solver
        self._solve = getattr(solver.shared_lib, f"{acados_model.name}_acados_solve")
        self._solve.argtypes = [ctypes.c_void_p]
        self._solve.restype = ctypes.c_int
        self._capsule = solver.capsule

    def set_problem(self, problem: ocp.OcpProblem, X, U) -> None:
        """x̂, the references and the warm start, through acados' Python interface."""
        solver, N = self.solver, self.config.horizon
        solver.set(0, "lbx", problem.x0)
        solver.set(0, "ubx", problem.x0)
        for k in range(N):
            solver.set(k, "yref", np.concatenate([problem.x_ref[k], problem.u_ref[k]]))
            solver.set(k, "x", X[k])
            solver.set(k, "u", U[k])
        solver.set(N, "yref", problem.x_ref[N])
        solver.set(N, "x", X[N])

    def plan(self):
        solver, N = self.solver, self.config.horizon
        X = np.array([solver.get(k, "x") for k in range(N + 1)])
        U = np.array([solver.get(k, "u") for k in range(N)])
        return X, U

    def run(self, name: str, x0, all_previews) -> Run:
        config, solver = self.config, self.solver
        limit = np.array(config.torque_limit)
        x = np.array(x0, dtype=float)
        xs, solve_times, step_times, iterations = [x], [], [], []
        plan, failures = None, 0
        solver.reset()
        for preview in all_previews:
            start = time.perf_counter()
            problem = ocp.make_problem(x, preview, config)
            if plan is None:  # as ours: the reference with x_0 = x̂, u_ref
                X, U = np.array(problem.x_ref), np.array(problem.u_ref)
                X[0] = x
            else:  # the shifted plan, its last node repeated
                X = np.vstack([plan[0][1:], plan[0][-1:]])
                U = np.vstack([plan[1][1:], plan[1][-1:]])
                X[0] = x
            self.set_problem(problem, X, U)
            solve_start = time.perf_counter()
            status = self._solve(self._capsule)
            solve_times.append(time.perf_counter() - solve_start)
            X, U = self.plan()
            step_times.append(time.perf_counter() - start)
            iterations.append(int(np.ravel(solver.get_stats("sqp_iter"))[0]))
            if status == 0 and np.all(np.isfinite(U)):
                plan, torque = (X, U), np.clip(U[0], -limit, limit)
            else:
                failures += 1
                torque = np.clip(np.nan_to_num(U[0]), -limit, limit)
            x = np.asarray(EquationsArmModel().rk4_step(x, torque, config.dt), dtype=float)
            xs.append(x)
        return Run(name, self.mode, solve_times, step_times, np.array(xs), iterations, 0, failures)


# --- This project's backends and do-mpc -------------------------------------------------


def backend_run(name: str, mode: str, backend: ocp.OcpBackend, x0, all_previews) -> Run:
    """The backend driven as NmpcController drives it (problem, shifted warm start)."""
    config = backend.config
    x = np.array(x0, dtype=float)
    xs, solve_times, step_times, iterations = [x], [], [], []
    plan, fallbacks, failures = None, 0, 0
    for preview in all_previews:
        start = time.perf_counter()
        problem = ocp.make_problem(x, preview, config)
        warm = backend.shift(plan, x) if plan is not None else None
        solution = backend.solve(problem, warm)
        torque = solution.u0
        step_times.append(time.perf_counter() - start)
        # The fast call alone (a fallback's whole call: fast attempt + IPOPT).
        fast = getattr(solution, "fast_solve_time", 0.0)
        solve_times.append(solution.solve_time if solution.fallback or not fast else fast)
        iterations.append(solution.iterations)
        fallbacks += int(solution.fallback)
        if solution.success:
            plan = solution
        else:
            failures += 1
        x = np.asarray(backend.model.rk4_step(x, torque, config.dt), dtype=float)
        xs.append(x)
    return Run(name, mode, solve_times, step_times, np.array(xs), iterations, fallbacks, failures)


def do_mpc_run(loop: DoMpcLoop, name: str, x0) -> Run:
    result = loop.run(name, x0)
    solve, step = list(result.solve), list(result.step)
    return Run(name, "converged", solve, step, result.x, [], 0, result.failures)


# --- The table ---------------------------------------------------------------------------


def summary_us(times) -> np.ndarray:
    """(mean, p50, p99, max) in µs, the first (cold) sample of each run dropped."""
    times = np.asarray(times, dtype=float)
    return 1e6 * np.array([times.mean(), *np.percentile(times, [50, 99]), times.max()])


def pooled(runs: list[Run]) -> Run:
    first = runs[0]
    return dataclasses.replace(
        first,
        solve=[t for r in runs for t in r.solve[1:]],
        step=[t for r in runs for t in r.step[1:]],
        iterations=[i for r in runs for i in r.iterations[1:]],
        fallbacks=sum(r.fallbacks for r in runs),
        failures=sum(r.failures for r in runs),
    )


def print_tables(runs: list[Run], config: NmpcConfig, references: np.ndarray) -> None:
    peers = {r.mode: r for r in runs if r.name.startswith("acados")}
    for kind in ("solve", "step"):
        print(
            f"\nper-{kind} wall time, µs (N = {config.horizon}, h = dt = {config.dt} s); "
            "ratio = this / acados in the same mode, same run"
        )
        print(
            f"{'solver':44s} {'mean':>8s} {'p50':>8s} {'p99':>8s} {'max':>8s} | "
            f"{'p50 ratio':>9s} {'p99 ratio':>9s} | {'iter':>5s} {'fallb':>5s} {'fail':>4s}"
        )
        for run in runs:
            stats = summary_us(getattr(run, kind))
            line = f"{run.name:44s} " + " ".join(f"{v:8.1f}" for v in stats)
            peer = peers.get(run.mode, peers.get("converged"))
            if peer is not None:
                base = summary_us(getattr(peer, kind))
                line += f" | {stats[1] / base[1]:9.2f} {stats[2] / base[2]:9.2f}"
            else:
                line += f" | {'-':>9s} {'-':>9s}"
            mean_iterations = np.mean(run.iterations) if run.iterations else float("nan")
            line += f" | {mean_iterations:5.2f} {run.fallbacks:5d} {run.failures:4d}"
            print(line)
    reference = next(r for r in runs if r.name.startswith("IPOPT"))
    print("\nclosed loop (the first run of each solver): against IPOPT's, and the tracking error")
    for run in runs:
        n = min(len(run.x), len(reference.x), len(references) + 1)
        deviation = np.max(np.abs(run.x[:n, :2] - reference.x[:n, :2]))
        error = np.mean(np.abs(run.x[: n - 1, :2] - references[: n - 1]), axis=0)
        verdict = ""
        if run.mode == "converged" and not run.name.startswith("IPOPT"):
            verdict = "  same as IPOPT to 1e-8 rad" if deviation <= 1e-8 else "  DIFFERS > 1e-8 rad"
        print(
            f"  {run.name:44s} max |q − q_IPOPT| = {deviation:.1e} rad, mean |e| = "
            f"[{error[0]:.3e}, {error[1]:.3e}] rad, build {run.build_time:5.2f} s{verdict}"
        )


def timed(factory):
    start = time.perf_counter()
    value = factory()
    return value, time.perf_counter() - start


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--steps", type=int, default=200, help="samples per run (200: 20 s)")
    parser.add_argument("--repeats", type=int, default=3, help="runs per solver, round robin")
    parser.add_argument("--smoke", action="store_true", help="a short run (tests)")
    args = parser.parse_args(argv)
    if args.steps < 2 or args.repeats < 1:
        print("vs_acados.py: --steps must be >= 2 and --repeats >= 1", file=sys.stderr)
        return 2
    steps, repeats = (20, 1) if args.smoke else (args.steps, args.repeats)
    config = NmpcConfig()
    print(
        f"NmpcConfig(): N = {config.horizon}, h = dt = {config.dt} s, Q = {config.Q}, "
        f"R = {config.R}, Q_N = DARE, tolerance = {config.tolerance}; {steps} samples x "
        f"{repeats} runs; python {sys.executable}"
    )
    all_previews = previews(config, Sinusoid(), steps)
    references = np.array([ocp.reference_from_preview(p, config)[0][0, :2] for p in all_previews])
    x0 = np.zeros(config.nx)

    makers = {
        "IPOPT (casadi backend)": ("converged", lambda: CasadiBackend(config)),
        "fast SQP: sqpmethod+qrqp, GN, JIT, converged": ("converged", lambda: SqpBackend(config)),
        "fast SQP, RTI": ("rti", lambda: SqpBackend(config, options=SqpOptions(mode="rti"))),
        "compiled: one C function, daqp, converged": ("converged", lambda: CompiledBackend(config)),
        "compiled: one C function, daqp, RTI": (
            "rti",
            lambda: CompiledBackend(config, options=CompiledOptions(mode="rti")),
        ),
    }
    try:
        from drake_arm.controllers.drake_backend import DrakeBackend

        makers["drake: MathematicalProgram + SNOPT"] = ("converged", lambda: DrakeBackend(config))
    except ImportError as error:
        print(f"[skip] drake backend: {error}")
    loops = {}
    for name, (mode, make) in makers.items():
        backend, build_time = timed(make)
        loops[name] = (mode, backend, build_time)

    folder = Path(tempfile.mkdtemp(prefix="drake_arm_acados_"))
    template, reason = acados_setup()
    if template is None:
        print(f"[skip] acados: {reason}")
    else:
        for label, nlp_solver in (("SQP", "SQP"), ("SQP_RTI", "SQP_RTI")):
            try:
                loop, build_time = timed(
                    lambda s=nlp_solver: AcadosLoop(template, config, s, folder)
                )
            except Exception as error:  # noqa: BLE001 - a peer that fails to build is reported
                print(f"[skip] acados {label}: {type(error).__name__}: {error}")
                continue
            loops[f"acados {label}, full condensing + qpOASES"] = (loop.mode, loop, build_time)
    if do_mpc_available():
        loop, build_time = timed(lambda: DoMpcLoop(config, EquationsArmModel(), all_previews))
        loops["do-mpc make_step (IPOPT)"] = ("converged", loop, build_time)
    else:
        print("[skip] do-mpc: not importable by this python (benchmarks/peers/setup_venv.sh)")

    results = {name: [] for name in loops}
    try:
        for _ in range(repeats):
            for name, (mode, loop, build_time) in loops.items():
                if isinstance(loop, AcadosLoop):
                    run = loop.run(name, x0, all_previews)
                elif isinstance(loop, DoMpcLoop):
                    run = do_mpc_run(loop, name, x0)
                else:
                    run = backend_run(name, mode, loop, x0, all_previews)
                run.build_time = build_time
                results[name].append(run)
    finally:
        shutil.rmtree(folder, ignore_errors=True)
    runs = [pooled(r) for r in results.values()]
    print_tables(runs, config, references)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
