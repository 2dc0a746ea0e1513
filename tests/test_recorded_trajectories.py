"""Recorded trajectories from CSV: `!JointTrajectory` and Cartesian waypoints from a file.

Oracles: the rows written (a round trip reproduces them exactly, 17 digits);
a cubic polynomial, which a clamped cubic spline through its samples
reproduces exactly when its end velocities are zero; the Hermite spline's
velocities at the rows are the file's; every bad file's one-line message.
"""

import re

import numpy as np
import pytest

from drake_arm.references import LoadJointTrajectoryCsv, SaveJointTrajectoryCsv
from drake_arm.scenario import ScenarioError, load_scenario


def _cubic(t):
    """q(t) = 3t² − 2t³ on [0, 1] per joint, scaled: q'(0) = q'(1) = 0 (clamped ends)."""
    scale = np.array([0.5, -0.3])
    return np.outer(3 * t**2 - 2 * t**3, scale), np.outer(6 * t - 6 * t**2, scale), scale


def test_round_trip_and_end_conditions(tmp_path):
    t = np.linspace(0.0, 1.0, 9)
    q, v, scale = _cubic(t)
    SaveJointTrajectoryCsv(tmp_path / "q.csv", t, q)
    reference = LoadJointTrajectoryCsv(tmp_path / "q.csv", 2)
    np.testing.assert_array_equal(reference.evaluate_many(t)[:, :2], q)  # the rows, exactly
    # A clamped cubic spline through samples of a cubic with zero end slopes is that cubic.
    fine = np.linspace(0.0, 1.0, 57)
    q_fine, v_fine, _ = _cubic(fine)
    a_fine = np.outer(6 - 12 * fine, scale)
    rows = reference.evaluate_many(fine)
    np.testing.assert_allclose(rows[:, :2], q_fine, atol=1e-12)
    np.testing.assert_allclose(rows[:, 2:4], v_fine, atol=1e-11)
    np.testing.assert_allclose(rows[:, 4:], a_fine, atol=1e-9)
    # Held after the end, at rest.
    np.testing.assert_array_equal(reference.evaluate_many([5.0])[0], [*q[-1], 0, 0, 0, 0])
    # With velocities: the cubic Hermite spline; its velocities at the rows are the file's.
    v_given = v + 0.1
    SaveJointTrajectoryCsv(tmp_path / "qv.csv", t, q, v_given)
    hermite = LoadJointTrajectoryCsv(tmp_path / "qv.csv", 2)
    rows = hermite.evaluate_many(t)
    np.testing.assert_array_equal(rows[:, :2], q)
    np.testing.assert_allclose(rows[1:-1, 2:4], v_given[1:-1], atol=1e-12)


BAD = {
    "unsorted": ("t,q1,q2\n0,0,0\n0.2,0,0\n0.1,0,0\n", r"row 4, column 1 \(t\) = 0.1 goes back"),
    "repeated": ("t,q1,q2\n0,0,0\n0.2,0,0\n0.2,0,0\n", r"row 4, column 1 \(t\) = 0.2 repeats"),
    "columns": ("t,q1,q2\n0,0,0\n0.2,0\n", r"row 3 has 2 columns; expected 3 or 5"),
    "mixed": ("0,0,0\n1,0,0,0,0\n", r"row 2 has 5 columns; the rows before have 3"),
    "nan": ("t,q1,q2\n0,0,0\n1,nan,0\n", r"row 3, column 2 \(q1\) = 'nan' is not allowed"),
    "text": ("t,q1,q2\n0,0,0\n1,0,abc\n", r"row 3, column 3 \(q2\) = 'abc' is not allowed"),
    "angle": ("t,q1,q2\n0,0,0\n# a comment\n1,0,3.5\n", r"row 4, column 3 \(q2\) = 3.5 rad is "
              r"outside the bounds \[-3.142, 3.142\] rad"),  # fmt: skip
    "speed": ("0,0,0,0,0\n1,0,0,0,12\n", r"row 2, column 5 \(v2\) = 12 rad/s is outside"),
    "short": ("t,q1,q2\n0,0,0\n", r"it has 1 data rows; give at least 2"),
}


@pytest.mark.parametrize("case", list(BAD))
def test_bad_files_name_the_file_row_and_column(tmp_path, case):
    text, message = BAD[case]
    (tmp_path / "traj.csv").write_text(text)
    (tmp_path / "s.yaml").write_text(
        "reference: !JointTrajectory {file: traj.csv}\nduration: 1.0\n"
    )
    with pytest.raises(ScenarioError) as error:
        load_scenario(tmp_path / "s.yaml")
    line = str(error.value)
    assert "\n" not in line
    assert f"{tmp_path / 'traj.csv'}: " in line
    assert re.search(message, line), line


def test_scenario_with_a_recorded_trajectory_and_csv_waypoints(tmp_path):
    t = np.linspace(0.0, 1.0, 9)
    q, _, _ = _cubic(t)
    SaveJointTrajectoryCsv(tmp_path / "traj.csv", t, q)
    (tmp_path / "s.yaml").write_text(
        "reference: !JointTrajectory {file: traj.csv}\nduration: 1.5\n"
    )
    scenario = load_scenario(tmp_path / "s.yaml")
    np.testing.assert_array_equal(scenario.x0, [*q[0], 0.0, 0.0])
    np.testing.assert_array_equal(scenario.joint_reference().evaluate(1.0)[0], q[-1])
    # Cartesian waypoints from a CSV (t, x, y, z) for the paper's arm's tip.
    (tmp_path / "points.csv").write_text("t,x,y,z\n0,0.3,0,1.8\n1,0.5,0,1.6\n2,0.3,0,1.5\n")
    (tmp_path / "w.yaml").write_text(
        "reference: !EndEffectorPath {frame: link2, offset: [0, 0, 1], shape: waypoints,"
        " file: points.csv, sample_step: 0.05}\nduration: 3.0\n"
    )
    scenario = load_scenario(tmp_path / "w.yaml")
    reference = scenario.joint_reference()
    times = np.array([0.0, 1.0, 2.0, 2.5])
    tip = scenario.robot.end_effector_positions(
        reference.evaluate_many(times)[:, :2], "link2", (0, 0, 1)
    )
    expected = [[0.3, 0, 1.8], [0.5, 0, 1.6], [0.3, 0, 1.5], [0.3, 0, 1.5]]
    np.testing.assert_allclose(tip, expected, atol=1e-6)
    (tmp_path / "points.csv").write_text("t,x,y,z\n0,0.3,0,1.8\n1,0.5,0\n")
    with pytest.raises(ScenarioError, match=r"points.csv: row 3 has 3 columns; expected 4"):
        load_scenario(tmp_path / "w.yaml")
