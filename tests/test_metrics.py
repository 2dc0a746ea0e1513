"""Metrics against hand computations, and the paper's own Table 2 arithmetic."""

import json
import math

import numpy as np
import pytest

from drake_arm import metrics
from drake_arm.studies import paper_2020


def _hand_logs():
    # Three samples; errors of joint 1: 0.1, 0.3, 0.1; joint 2: 0.2, 0.0, 0.2 (rad).
    x_ref = np.array([[0.5, -0.5, 1.0, 2.0]] * 3)
    x = x_ref + np.array([[0.1, -0.2, 9, 9], [-0.3, 0.0, 9, 9], [0.1, 0.2, 9, 9]])
    u = np.array([[20.0, -20.5], [19.0, 3.0], [-21.0, 0.0]])
    return x, x_ref, u


def test_tracking_errors_equal_hand_computation():
    x, x_ref, _ = _hand_logs()
    errors = metrics.tracking_errors(x, x_ref)
    np.testing.assert_allclose(errors["mean"], [0.5 / 3, 0.4 / 3], rtol=1e-12)
    np.testing.assert_allclose(errors["max"], [0.3, 0.2], rtol=1e-12)
    # Velocity errors (9 rad/s) must not enter: Table 2 is about angles only.
    np.testing.assert_allclose(
        errors["rms"], [math.sqrt(0.11 / 3), math.sqrt(0.08 / 3)], rtol=1e-12
    )


def test_torque_summary_counts_only_real_violations():
    _, _, u = _hand_logs()
    summary = metrics.torque_summary(u, torque_limit=20.0)
    assert summary["torque_abs_max"] == [21.0, 20.5]
    # |τ| = 20 exactly is at the limit, not over it; 20.5 and 21 are over.
    assert summary["torque_violations"] == 2
    assert summary["torque_violation_max"] == pytest.approx(1.0)
    assert metrics.torque_summary(np.clip(u, -20, 20), 20.0)["torque_violations"] == 0


def test_timing_summary_equal_hand_computation():
    timing = metrics.timing_summary(np.array([0.04, 0.01, 0.03, 0.02]))
    assert timing["mean"] == pytest.approx(0.025)
    assert timing["p50"] == pytest.approx(0.025)
    # Linear interpolation between order statistics: rank 0.99·3 = 2.97.
    assert timing["p99"] == pytest.approx(0.03 + 0.97 * 0.01)
    assert timing["max"] == pytest.approx(0.04)
    assert metrics.timing_summary(None) is None


def test_compute_metrics_has_the_documented_keys(tmp_path):
    x, x_ref, u = _hand_logs()
    record = metrics.compute_metrics(
        name="nmpc_dt0.1",
        controller="nmpc",
        backend="casadi",
        dt=0.1,
        duration=0.3,
        x=x,
        x_ref=x_ref,
        u=u,
        torque_limit=20.0,
        wall_time=1.5,
        solve_time=np.array([0.01, 0.02, 0.03]),
        success=np.array([1.0, 0.0, 1.0]),
    )
    required = {
        "name", "controller", "backend", "dt", "duration", "error", "torque_abs_max",
        "torque_limit", "torque_violations", "solve_time", "solver_failures", "wall_time",
    }  # fmt: skip
    assert required <= set(record)
    assert record["solver_failures"] == 1
    assert record["completed"] is True
    path = metrics.write_metrics_json(tmp_path / "metrics.json", [record])
    loaded = json.loads(path.read_text())
    assert loaded["runs"][0]["error"]["max"] == pytest.approx([0.3, 0.2])


def test_improvement_reproduces_the_papers_table2_row():
    # The paper's "Improvement (%)" row at dt = 0.01 s follows from its own
    # NMPC and PID rows: an independent check of the formula 100·(PID − NMPC)/PID.
    paper = paper_2020.PAPER_TABLE2[0.01]
    got = [
        metrics.improvement(paper["nmpc"][stat][joint], paper["pid"][stat][joint])
        for joint in (0, 1)
        for stat in ("mean", "max", "rms")
    ]
    np.testing.assert_allclose(got, [64.65, 95.69, 77.65, 57.58, 96.27, 70.00], atol=0.006)


def test_table_has_a_row_per_run_and_improvement_rows():
    table = paper_2020.paper_table2_markdown()
    lines = table.strip().splitlines()
    assert len(lines) == 2 + 2 * 3  # header, rule, (NMPC, PID, improvement) per dt
    assert "| 0.01 | improvement (%) | 64.65 | 95.69 | 77.65 | 57.58 | 96.27 | 70.00" in table
    text = metrics.print_table([])
    assert "J1 mean" in text


def test_no_improvement_percentage_against_a_run_that_stopped_early():
    x, x_ref, u = _hand_logs()
    common = dict(dt=0.1, duration=0.3, x=x, x_ref=x_ref, u=u, torque_limit=20.0, wall_time=1.0)
    nmpc = metrics.compute_metrics(name="n", controller="nmpc", backend="casadi", **common)
    pid = metrics.compute_metrics(
        name="p", controller="pid", backend=None, stopped_reason="fell", **common
    )
    table = metrics.table2_markdown([nmpc, pid])
    assert "p (stopped early)" in table
    assert "n/a, a run stopped" in table and "0.00" not in table
