"""Work in forked worker processes (drake_arm.parallel, `drake-arm compare --jobs`): the same
values and files as in one process, in order; a task that raises is an error naming it."""

import json
import os

import pytest

from drake_arm import parallel
from drake_arm.cli import main

pytestmark = pytest.mark.skipif(not parallel.can_fork(), reason="needs fork")


def _square(value, stop):
    return value * value, os.getpid()


def test_run_in_workers_is_run_serially_in_order():
    import functools

    tasks = [functools.partial(_square, v) for v in range(7)]
    seen = []
    values = parallel.run_in_workers(tasks, 3, on_value=lambda i, v: seen.append(i))
    assert [v for v, _ in values] == [v * v for v in range(7)]
    assert sorted(seen) == list(range(7))
    assert {pid for _, pid in values} - {os.getpid()}  # ran elsewhere
    serial = parallel.run_in_workers(tasks, 1)
    assert [v for v, _ in serial] == [v for v, _ in values]
    assert {pid for _, pid in serial} == {os.getpid()}


def test_a_task_that_raises_is_an_error_naming_it():
    def fails(stop):
        raise ValueError("bad value 3")

    tasks = [lambda stop: 1, fails, lambda stop: 2]
    with pytest.raises(RuntimeError, match=r"second failed in a worker process: ValueError: bad"):
        parallel.run_in_workers(tasks, 2, names=["first", "second", "third"])

    def dies(stop):
        os._exit(7)

    with pytest.raises(RuntimeError, match=r"dies: a worker process ended without a result"):
        parallel.run_in_workers([lambda stop: 1, dies], 2, names=["lives", "dies"])


def _timing_free(document):
    for run in document["runs"]:
        for key in ("solve_time", "wall_time", "time_overruns"):
            run.pop(key, None)
    return document


@pytest.mark.slow
def test_compare_in_workers_writes_the_same_results_and_figures(tmp_path):
    outputs = {}
    for jobs in (1, 2):
        out = tmp_path / f"jobs{jobs}"
        argv = ["compare", "--duration", "1", "--quiet", "--out", str(out)]
        assert main([*argv, "--jobs", str(jobs)]) == 0
        outputs[jobs] = out
    one, two = (json.loads((outputs[j] / "metrics.json").read_text()) for j in (1, 2))
    assert [r["name"] for r in two["runs"]] == ["nmpc_dt0.01", "pid_dt0.01", "nmpc_dt0.1",
                                               "pid_dt0.1"]  # fmt: skip
    assert _timing_free(one) == _timing_free(two)
    # Figures without wall-clock times, and the replay: the same bytes.
    for name in ("joint_angles.png", "tracking_errors.png", "torques.png", "end_effector.png",
                 "replay.html"):  # fmt: skip
        assert (outputs[1] / name).read_bytes() == (outputs[2] / name).read_bytes(), name
    files = sorted(p.name for p in outputs[2].iterdir())
    assert files == sorted(p.name for p in outputs[1].iterdir())
    pictures = [name for name in files if name.startswith("diagram.")]
    assert len(pictures) == 1  # drawn from a worker's Graphviz text: the same bytes
    assert (outputs[1] / pictures[0]).read_bytes() == (outputs[2] / pictures[0]).read_bytes()
    assert not (outputs[1] / "stopped_runs").exists()  # 1 s: every run completes
    assert not (outputs[2] / "stopped_runs").exists()


@pytest.mark.skipif(not hasattr(os, "sched_setaffinity"), reason="no CPU affinity here")
def test_compare_without_jobs_uses_the_cpus_this_process_may_use():
    from drake_arm.cli import default_jobs

    allowed = os.sched_getaffinity(0)
    try:
        os.sched_setaffinity(0, {min(allowed)})  # one CPU: everything in this process
        assert default_jobs(4) == 1
        if len(allowed) > 1:
            os.sched_setaffinity(0, set(sorted(allowed)[:2]))
            assert default_jobs(4) == 2 and default_jobs(1) == 1
    finally:
        os.sched_setaffinity(0, allowed)
