"""The arm models shipped inside the package, and how Drake finds them.

The folder ``drake_arm/models`` is the ROS-style package ``drake_arm`` (it has
a ``package.xml``), so a model is ``package://drake_arm/<file>`` once
:func:`AddDrakeArmPackage` has told a parser's :class:`PackageMap` where the
folder is. The folder is found from the installed package itself, so this works
from a source checkout and after a (non-editable) wheel install alike.
"""

from __future__ import annotations

import errno
import importlib.resources
from pathlib import Path

from pydrake.multibody.parsing import PackageMap

PACKAGE_NAME = "drake_arm"
"""The package name of ``drake_arm/models/package.xml``."""

MODELS_DIR = Path(str(importlib.resources.files("drake_arm") / "models")).resolve()
"""The folder of the shipped models (``drake_arm/models``)."""

PAPER_ARM_URL = f"package://{PACKAGE_NAME}/two_link_arm.urdf"
"""The paper's planar two-link arm (Table 1)."""

THREE_LINK_ARM_URL = f"package://{PACKAGE_NAME}/three_link_arm.urdf"
"""A spatial 3-DOF arm: base yaw, shoulder and elbow pitch."""

IIWA14_URL = f"package://{PACKAGE_NAME}/iiwa14.urdf"
"""The KUKA LBR iiwa 14 (7 DOF), Drake's inertial parameters, primitive visuals."""

_PREFIX = f"package://{PACKAGE_NAME}/"


def AddDrakeArmPackage(package_map: PackageMap) -> None:
    """Add the package ``drake_arm`` (the folder :data:`MODELS_DIR`) to ``package_map``.

    Does nothing if the map already has it at this folder. A map that has a
    *different* folder under the name ``drake_arm`` is an error (a
    ``RuntimeError`` naming both folders): Drake's ``PackageMap.Add`` refuses
    it, and silently keeping the other folder would parse other models.
    """
    if package_map.Contains(PACKAGE_NAME):
        existing = Path(package_map.GetPath(PACKAGE_NAME)).resolve()
        if existing == MODELS_DIR:
            return
        raise RuntimeError(
            f"the PackageMap already has package {PACKAGE_NAME!r} at {existing}, "
            f"not at {MODELS_DIR}"
        )
    package_map.Add(PACKAGE_NAME, str(MODELS_DIR))


def ResolveModelPath(url_or_path: str | Path, *, relative_to: str | Path | None = None) -> Path:
    """The file of a model given as ``package://drake_arm/...``, a path, or a relative path.

    ``package://drake_arm/<file>`` is ``MODELS_DIR / <file>``; a relative path is
    taken relative to the folder ``relative_to`` (e.g. a scenario file's folder),
    or to the working directory if it is None; an absolute path is kept.
    Raises ``FileNotFoundError`` (one line, naming the path) if there is no such
    file, and ``ValueError`` for another package's URI.
    """
    text = str(url_or_path)
    if text.startswith(_PREFIX):
        path = MODELS_DIR / text[len(_PREFIX) :]
    elif "://" in text:
        raise ValueError(
            f"model {text!r}: only package://{PACKAGE_NAME}/... URIs and file paths are supported"
        )
    else:
        path = Path(text).expanduser()
        if not path.is_absolute() and relative_to is not None:
            path = Path(relative_to) / path
    if not path.is_file():
        raise FileNotFoundError(errno.ENOENT, f"model file not found (from {text!r})", str(path))
    return path
