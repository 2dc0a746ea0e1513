"""Writing a run's outputs safely: each file atomically, the folder complete or marked.

* :func:`check_out_dir` is called before anything is simulated: the folder must
  be creatable and writable, and must not hold an input the run would overwrite
  (``scenario.yaml``). Its errors name ``--out``.
* :func:`atomic_path` yields a temporary name next to the target; the file
  appears under its own name only once it is complete (``os.replace``), so an
  interrupted write never leaves a truncated PNG or JSON.
* :class:`OutputFolder` marks the folder incomplete (a file named
  :data:`INCOMPLETE_MARKER`) while a run writes it, after removing the files a
  previous run wrote there (so old and new never mix); the marker goes once
  every file is written. A folder with the marker is not a finished run.
"""

from __future__ import annotations

import contextlib
import os
from collections.abc import Iterator, Sequence
from pathlib import Path

INCOMPLETE_MARKER = "INCOMPLETE"
# Every name a run writes into its folder (the CLI's outputs; see the README, "Outputs").
OUTPUT_NAMES = (
    "metrics.json",
    "table.md",
    "end_effector.png",
    "joint_angles.png",
    "tracking_errors.png",
    "torques.png",
    "solve_times.png",
    "replay.html",
    "diagram.svg",
    "diagram.dot",
    "logs.npz",
    "logs.csv",
    "timing.csv",
    "scenario.yaml",
)
OUTPUT_FOLDERS = ("stopped_runs",)


def check_out_dir(out_dir, *, inputs: Sequence = ()) -> Path:
    """``out_dir`` as a Path, created, after checking a run can write its outputs there.

    Raises ValueError naming ``--out`` for an empty path, a path that is a file or
    lies under one, a folder that cannot be created or written, and a folder holding
    one of ``inputs`` under a name the run writes (it would be overwritten).
    """
    text = str(out_dir)
    if not text.strip():
        raise ValueError("--out '' is not allowed: give a folder")
    path = Path(out_dir).expanduser()
    for parent in (path, *path.parents):
        if parent.exists() and not parent.is_dir():
            raise ValueError(f"--out {text}: {parent} is a file, not a folder")
    written = {(path / name).resolve() for name in OUTPUT_NAMES}
    for item in inputs:
        if Path(item).resolve() in written:
            raise ValueError(
                f"--out {text} holds the input {item}, which the run would overwrite with its "
                f"own {Path(item).name}: choose another folder"
            )
    try:
        path.mkdir(parents=True, exist_ok=True)
        probe = path / f".drake_arm_write_test.{os.getpid()}"
        probe.write_bytes(b"")
        probe.unlink()
    except OSError as error:
        reason = error.strerror or type(error).__name__
        raise ValueError(f"--out {text}: cannot write there ({reason})") from None
    return path


@contextlib.contextmanager
def atomic_path(path) -> Iterator[Path]:
    """A temporary path beside ``path``; on success it is renamed to ``path`` (atomic on
    one file system), on an exception removed."""
    path = Path(path)
    temporary = path.with_name(f".{path.name}.partial-{os.getpid()}{path.suffix}")
    try:
        yield temporary
        os.replace(temporary, path)
    finally:
        with contextlib.suppress(FileNotFoundError):
            temporary.unlink()


def write_text_atomic(path, text: str) -> Path:
    """Write ``text`` (UTF-8) to ``path`` atomically."""
    with atomic_path(path) as temporary:
        temporary.write_text(text, encoding="utf-8")
    return Path(path)


class OutputFolder:
    """A run's output folder, marked incomplete while it is written (module docstring)."""

    def __init__(self, path):
        self.path = Path(path)
        self.marker = self.path / INCOMPLETE_MARKER

    def __enter__(self) -> OutputFolder:
        self.path.mkdir(parents=True, exist_ok=True)
        write_text_atomic(
            self.marker,
            "drake-arm is writing this folder, or was stopped before it finished: the files "
            "here are not a complete run.\n",
        )
        for name in OUTPUT_NAMES:  # a previous run's files: never mixed with this one's
            with contextlib.suppress(FileNotFoundError):
                (self.path / name).unlink()
        for name in OUTPUT_FOLDERS:
            folder = self.path / name
            if folder.is_dir():
                for child in folder.iterdir():
                    if child.name in OUTPUT_NAMES:
                        child.unlink()
        return self

    def __exit__(self, kind, value, traceback) -> bool:
        if kind is None:
            self.marker.unlink()
        return False
