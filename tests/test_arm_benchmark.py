"""benchmarks/arm_nmpc.py end to end: the --smoke run prints a table of finite numbers."""

import math
import subprocess
import sys
from pathlib import Path

REPO = Path(__file__).resolve().parents[1]


def test_arm_benchmark_smoke_run():
    result = subprocess.run(
        [sys.executable, str(REPO / "benchmarks" / "arm_nmpc.py"), "--smoke"],
        capture_output=True,
        text=True,
        timeout=120,
        cwd=REPO,
    )
    assert result.returncode == 0, result.stderr
    out = result.stdout
    assert "[fail]" not in out, out
    lines = out.splitlines()
    assert any(line.startswith("3 DOF (three_link_arm.urdf)") for line in lines), out
    rows = [line for line in lines if line.startswith("ipopt (casadi)")]
    assert len(rows) == 1, out
    # name | solve mean p50 p99 max | step mean p50 p99 max | K iter fallb fail wall | max|dq|
    cells = [cell.split() for cell in rows[0].split("|")[1:]]
    numbers = [float(value) for cell in cells for value in cell]
    assert len(numbers) == 4 + 4 + 5 + 1, rows[0]
    assert all(math.isfinite(v) for v in numbers), rows[0]
    solve, step, counts = cells[0], cells[1], cells[2]
    assert all(float(v) > 0 for v in solve + step), rows[0]
    assert int(counts[0]) >= 3 and float(counts[1]) >= 1, rows[0]  # samples timed, iterations
    assert int(counts[2]) == 0 and int(counts[3]) == 0, rows[0]  # no fallbacks, no failures
    assert float(cells[3][0]) == 0.0  # IPOPT against itself
    builds = [line for line in lines if line.startswith("build s (3 DOF):")]
    assert len(builds) == 1 and "ipopt (casadi)" in builds[0], out
    build_times = [float(part.split()[-1]) for part in builds[0].split(":", 1)[1].split(",")]
    assert all(math.isfinite(v) and v > 0 for v in build_times), builds[0]
