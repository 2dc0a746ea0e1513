"""NMPC speed on URDF arms: every backend on the 3-DOF arm and the 7-DOF KUKA iiwa14.

For each arm the OCP is its scenario's (task, weights, N = 10, h = dt = 0.05 s):

  3 DOF  scenarios/three_link_arm.yaml (package://drake_arm/three_link_arm.urdf), RK4;
  7 DOF  scenarios/iiwa14.yaml (package://drake_arm/iiwa14.urdf), implicit midpoint
         (RK4 would need 27 substeps for the iiwa's stiff joint damping).

The prediction model is ``LoadRobotModel(urdf).arm_model()`` (what the scenario
builds). Every backend is built once, in one process, and timed while it is
built (JIT compilation included; the model's CasADi expressions and the LQR
terminal weight are made before, once per arm, and timed apart as "model"):

  ipopt (casadi)   CasadiBackend: IPOPT with the exact Hessian of the Lagrangian
  sqp jit          SqpBackend, converged SQP (Gauss-Newton, qrqp), JIT-compiled NLP
  sqp no-jit       the same on CasADi's virtual machine
  sqp rti jit      SqpBackend in RTI mode (one SQP step per sample), JIT
  snopt (drake)    DrakeBackend: SNOPT on a MathematicalProgram, gradients="casadi"
  compiled         CompiledBackend: one generated C function per control step (here the
                   Riccati structure: stage Functions in loops, the unbounded QP by a
                   Riccati recursion, daqp when a bound would be crossed), converged
  compiled rti     the same, one SQP step per sample

The compiled backends' libraries are cached on disk (by the hash of their C source):
their build time is a load from the cache, or with ``--cold-cache`` (a new, empty cache
folder for this run) the code generation and C compilation a first user pays.

Each then runs the scenario's own closed loop (``SimulateClosedLoop`` with
``controller=`` an ``NmpcController`` on the prebuilt backend, so the build is
timed apart): the arm's continuous MultibodyPlant, the scenario's integrator
settings, reference and initial state, for ``--duration`` s of simulated time.
Per control sample it prints, in wall-clock ms (``RunResult.timing``),

  solve  the backend's ``solve_time`` (IPOPT's t_wall_total, the SQP call, or
         Drake's Solve; with an IPOPT fallback the fast attempt plus IPOPT);
  step   the controller's ``step_time``: the whole periodic update (the OCP
         from the preview, the shifted warm start, the solve, bookkeeping);

mean, p50, p99 and max of each, the solver iterations per solve (for SNOPT the
dynamics-constraint evaluations: Drake exposes no iteration count), the
backend's IPOPT fallbacks, failed samples, the loop's wall time per simulated
second, and the closed loop against IPOPT's, max |q − q_ipopt| over the logged
samples. The first sample of a run (a cold start) is left out of the times.

    .venv/bin/python benchmarks/arm_nmpc.py                  # both arms, 3 s each
    .venv/bin/python benchmarks/arm_nmpc.py --arms 7 --duration 5
    .venv/bin/python benchmarks/arm_nmpc.py --smoke          # 3 DOF, IPOPT, 0.25 s
    .venv/bin/python benchmarks/arm_nmpc.py --backends ipopt compiled crti --cold-cache
    .venv/bin/python benchmarks/arm_nmpc.py --arms 3 --horizon 40 --backends ipopt compiled
"""

from __future__ import annotations

import argparse
import dataclasses
import math
import sys
import time
import warnings
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))


from drake_arm.controllers import ocp  # noqa: E402
from drake_arm.controllers.casadi_backend import CasadiBackend  # noqa: E402
from drake_arm.controllers.compiled_backend import (  # noqa: E402
    CACHE_ENV,
    CompiledBackend,
    CompiledOptions,
)
from drake_arm.controllers.fast_backend import SqpBackend, SqpOptions  # noqa: E402
from drake_arm.controllers.nmpc import STAT_INDEX, STATUSES, NmpcController  # noqa: E402
from drake_arm.diagram import SimulateClosedLoop  # noqa: E402
from drake_arm.scenario import load_scenario  # noqa: E402

REPO = Path(__file__).resolve().parents[1]
ARMS = {
    3: REPO / "scenarios" / "three_link_arm.yaml",
    7: REPO / "scenarios" / "iiwa14.yaml",
}


def _drake_backend(config, model):
    from drake_arm.controllers.drake_backend import DrakeBackend

    return DrakeBackend(config, model, solver="snopt", gradients="casadi")


# name -> factory(config, model); the first is the reference of the agreement column.
BACKENDS = {
    "ipopt (casadi)": lambda c, m: CasadiBackend(c, m),
    "ipopt gauss-newton": lambda c, m: CasadiBackend(
        dataclasses.replace(c, ipopt_hessian="gauss-newton"), m
    ),
    "sqp jit": lambda c, m: SqpBackend(c, m, options=SqpOptions(jit="on")),
    "sqp no-jit": lambda c, m: SqpBackend(c, m, options=SqpOptions(jit="off")),
    "sqp rti jit": lambda c, m: SqpBackend(c, m, options=SqpOptions(mode="rti", jit="on")),
    "snopt (drake)": _drake_backend,
    "compiled": lambda c, m: CompiledBackend(c, m),
    "compiled rti": lambda c, m: CompiledBackend(c, m, options=CompiledOptions(mode="rti")),
}
SHORT = {"ipopt": "ipopt (casadi)", "ipoptgn": "ipopt gauss-newton", "sqp": "sqp jit"}
SHORT["nojit"] = "sqp no-jit"
SHORT.update({"rti": "sqp rti jit", "snopt": "snopt (drake)"})
SHORT.update({"compiled": "compiled", "crti": "compiled rti"})
REFERENCE = "ipopt (casadi)"


@dataclasses.dataclass
class Run:
    """One backend's closed loop: per-sample statistics (first sample dropped) and q(t)."""

    name: str
    build_time: float  # s
    solve: np.ndarray  # s, per sample
    step: np.ndarray  # s, per sample
    iterations: np.ndarray
    q: np.ndarray  # (samples, n), rad, logged every dt
    fallbacks: int
    failures: int
    wall_per_second: float  # s of wall time per s of simulated time
    error: str | None = None
    failed_statuses: dict[str, int] = dataclasses.field(default_factory=dict)


@dataclasses.dataclass
class Arm:
    """One arm's scenario, pieces and runs."""

    dof: int
    scenario: object
    config: ocp.NmpcConfig
    model: object
    model_time: float  # s, the model's expressions and Q_N, before any backend
    runs: list[Run] = dataclasses.field(default_factory=list)


def prepare_arm(dof: int, horizon: int | None = None) -> Arm:
    """The scenario (with ``horizon`` N if given), its NMPC config and prediction model,
    with the model's own set-up done."""
    start = time.perf_counter()
    scenario = load_scenario(ARMS[dof])
    if horizon is not None:
        controller = dataclasses.replace(scenario.controller, horizon=horizon)
        scenario = dataclasses.replace(scenario, controller=controller)
    config = scenario.controller_config()
    model = scenario.controller_model()  # = LoadRobotModel(scenario.model).arm_model()
    # What every backend would otherwise pay first: the LQR terminal weight and the
    # prediction map (the model's CasADi graph evaluated once).
    ocp.terminal_weight(config, model)
    ocp.prediction_function(config, model)(np.zeros(config.nx), np.zeros(config.nu))
    return Arm(dof, scenario, config, model, time.perf_counter() - start)


def closed_loop(arm: Arm, name: str, backend, build_time: float, duration: float) -> Run:
    """The NMPC with ``backend`` on the arm's MultibodyPlant for ``duration`` s: the
    scenario's closed loop (SimulateClosedLoop) with a controller built on this backend."""
    scenario, config = dataclasses.replace(arm.scenario, duration=duration), arm.config
    controller = NmpcController(config, arm.model, backend=backend)
    result = SimulateClosedLoop(scenario, controller=controller)
    # Row k of the logs is sample k: drop the cold first sample (k = 0).
    solved = result.stats[1:]
    failed = solved[solved[:, STAT_INDEX["success"]] == 0]
    failed_statuses: dict[str, int] = {}
    for code in failed[:, STAT_INDEX["status"]].astype(int):
        status = STATUSES[code] if 0 <= code < len(STATUSES) else f"status {code}"
        failed_statuses[status] = failed_statuses.get(status, 0) + 1
    n = config.num_joints
    last = result.stats[-1] if len(result.stats) else np.zeros(len(STAT_INDEX))
    return Run(
        name=name,
        build_time=build_time,
        # Wall-clock times (RunResult.timing, kept out of the Context), same rows.
        solve=result.stat("solve_time")[1:],
        step=result.stat("step_time")[1:],
        iterations=solved[:, STAT_INDEX["iterations"]],
        q=result.x[:, :n],
        fallbacks=int(last[STAT_INDEX["backend_fallbacks"]]),
        failures=int(last[STAT_INDEX["failures"]]),
        wall_per_second=result.wall_time / max(result.final_time, 1e-12),
        error=result.stopped_reason,
        failed_statuses=failed_statuses,
    )


def run_arm(dof: int, names: list[str], duration: float, horizon: int | None = None) -> Arm:
    arm = prepare_arm(dof, horizon)
    for name in names:
        start = time.perf_counter()
        try:
            with warnings.catch_warnings():
                warnings.simplefilter("error", RuntimeWarning)  # a JIT fallback is an error here
                backend = BACKENDS[name](arm.config, arm.model)
        except Exception as exc:
            build_time = time.perf_counter() - start
            message = str(exc).strip().splitlines()[-1] if str(exc).strip() else type(exc).__name__
            print(f"[fail] {dof} DOF, {name}: build failed after {build_time:.1f} s: {message}")
            empty = np.zeros(0)
            arm.runs.append(
                Run(
                    name,
                    build_time,
                    empty,
                    empty,
                    empty,
                    np.zeros((0, dof)),
                    0,
                    0,
                    math.nan,
                    f"build failed: {message}",
                )
            )
            continue
        build_time = time.perf_counter() - start
        print(f"[built] {dof} DOF, {name}: {build_time:.2f} s", flush=True)
        run = closed_loop(arm, name, backend, build_time, duration)
        if run.error:
            print(f"[fail] {dof} DOF, {name}: {run.error}")
        arm.runs.append(run)
    return arm


def summary(times: np.ndarray) -> np.ndarray:
    """(mean, p50, p99, max) in ms (NaN for no samples)."""
    if times.size == 0:
        return np.full(4, math.nan)
    return 1e3 * np.array([times.mean(), *np.percentile(times, [50, 99]), times.max()])


def print_arm(arm: Arm, duration: float) -> None:
    config = arm.config
    print(
        f"\n{arm.dof} DOF ({Path(arm.scenario.model).name}), N = {config.horizon}, "
        f"h = dt = {config.dt} s, {config.prediction_method}"
        + (f" x{config.prediction_substeps}" if config.prediction_substeps > 1 else "")
        + f", {duration:g} s closed loop ({round(duration / config.dt)} samples, first dropped)"
    )
    print(
        "K: samples timed; iter: per solve (snopt: dynamics evaluations); fallb: IPOPT "
        "fallbacks; wall/sim: loop wall s per simulated s"
    )
    header = (
        f"{'backend':15s} | {'solve ms: mean':>14s} {'p50':>7s} {'p99':>7s} {'max':>7s} | "
        f"{'step ms: mean':>13s} {'p50':>7s} {'p99':>7s} {'max':>7s} | {'K':>4s} {'iter':>5s} "
        f"{'fallb':>5s} {'fail':>4s} {'wall/sim':>8s} | {'max|q-q_ipopt|':>14s}"
    )
    print(header)
    print("-" * len(header))
    reference = next((r for r in arm.runs if r.name == REFERENCE and r.q.size), None)
    for run in arm.runs:
        solve, step = summary(run.solve), summary(run.step)
        iterations = run.iterations.mean() if run.iterations.size else math.nan
        if reference is not None and run.q.size:
            count = min(len(run.q), len(reference.q))
            deviation = f"{np.max(np.abs(run.q[:count] - reference.q[:count])):14.2e}"
        else:
            deviation = f"{'n/a':>14s}"
        print(
            f"{run.name:15s} | {solve[0]:14.3f} {solve[1]:7.3f} {solve[2]:7.3f} {solve[3]:7.3f} | "
            f"{step[0]:13.3f} {step[1]:7.3f} {step[2]:7.3f} {step[3]:7.3f} | "
            f"{run.solve.size:4d} {iterations:5.2f} {run.fallbacks:5d} {run.failures:4d} "
            f"{run.wall_per_second:8.3f} | {deviation}"
        )
    builds = ", ".join(f"{run.name} {run.build_time:.2f}" for run in arm.runs)
    print(f"build s ({arm.dof} DOF): model {arm.model_time:.2f}, {builds}")
    for run in arm.runs:
        if run.error:
            print(f"  [{run.name}] {run.error}")
        if run.failed_statuses:
            counts = ", ".join(f"{k} x{v}" for k, v in run.failed_statuses.items())
            print(f"  [{run.name}] failed samples: {counts}")


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(
        description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter
    )
    parser.add_argument("--arms", type=int, nargs="+", default=[3, 7], choices=sorted(ARMS))
    parser.add_argument("--duration", type=float, default=3.0, help="s of simulated time")
    parser.add_argument(
        "--backends",
        nargs="+",
        default=list(SHORT),
        choices=list(SHORT),
        help="which backends (ipopt is the reference of the agreement column)",
    )
    parser.add_argument(
        "--cold-cache",
        action="store_true",
        help="compile the compiled backends into a new, empty cache folder (build = compile)",
    )
    parser.add_argument(
        "--horizon", type=int, default=None, help="N instead of the scenario's (10)"
    )
    parser.add_argument("--smoke", action="store_true", help="3 DOF, IPOPT only, 0.25 s (tests)")
    args = parser.parse_args(argv)
    if args.smoke:
        args.arms, args.backends, args.duration = [3], ["ipopt"], 0.25
    names = [SHORT[b] for b in args.backends]
    if args.cold_cache:
        import os
        import tempfile

        os.environ[CACHE_ENV] = tempfile.mkdtemp(prefix="drake_arm_cold_cache_")
        print(f"compiled backends: cold cache {os.environ[CACHE_ENV]}")
    print(f"python {sys.version.split()[0]}; arms {args.arms}; {args.duration:g} s per loop")
    for dof in args.arms:
        arm = run_arm(dof, names, args.duration, args.horizon)
        print_arm(arm, args.duration)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
