"""Ctrl-C: a real SIGINT sent to a real `drake-arm compare` at several moments (most of a
run's time is inside IPOPT's solves) stops it within a second or two, with exit status 130,
one line on stderr, and no output folder that claims a finished run (issue 15, class 1)."""

import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import pytest

from drake_arm.interrupts import CatchInterrupt

ROOT = Path(__file__).resolve().parents[1]


def _wait_for_cpu_time(process, seconds: float, timeout: float = 300.0) -> None:
    """Until ``process`` and its children have used ``seconds`` of CPU: a point in the
    run that does not move with the machine's load (wall-clock time does, and a loaded
    machine was seen to deliver the interrupt during the imports)."""
    import psutil

    root = psutil.Process(process.pid)
    deadline = time.monotonic() + timeout
    while time.monotonic() < deadline and process.poll() is None:
        try:
            used = sum(
                p.cpu_times().user + p.cpu_times().system
                for p in [root, *root.children(recursive=True)]
            )
        except psutil.NoSuchProcess:
            used = 0.0
        if used >= seconds:
            return
        time.sleep(0.05)


@pytest.mark.parametrize(("after", "jobs"), [(2.5, 1), (4.0, 1), (6.0, 1), (8.0, 2)])
def test_ctrl_c_stops_compare_cleanly(tmp_path, after, jobs):
    out = tmp_path / "out"
    env = {**os.environ, "PYTHONPATH": str(ROOT)}
    command = ["compare", "--out", str(out), "--quiet", "--jobs", str(jobs)]
    process = subprocess.Popen(
        [sys.executable, "-m", "drake_arm.cli", *command],
        stdout=subprocess.PIPE,
        stderr=subprocess.PIPE,
        env=env,
        cwd=tmp_path,
    )
    _wait_for_cpu_time(process, after)
    assert process.poll() is None, "the 50 s study ended before the interrupt"
    sent = time.monotonic()
    process.send_signal(signal.SIGINT)
    _, err = process.communicate(timeout=30)
    stopped_after = time.monotonic() - sent
    assert process.returncode == 130, err.decode()
    lines = [line for line in err.decode().splitlines() if not line.startswith("INFO:drake")]
    assert lines == ["drake-arm: interrupted"], lines
    assert stopped_after < 2.0, stopped_after  # at the next integration step
    assert not (out / "metrics.json").exists()  # nothing claims a finished run


def test_the_handler_is_restored_and_a_second_ctrl_c_raises():
    before = signal.getsignal(signal.SIGINT)
    with CatchInterrupt() as stop:
        os.kill(os.getpid(), signal.SIGINT)
        time.sleep(0.01)
        assert stop.requested
        with pytest.raises(KeyboardInterrupt):
            os.kill(os.getpid(), signal.SIGINT)
            time.sleep(0.01)
    assert signal.getsignal(signal.SIGINT) is before
