"""The plots of a sweep's results (drake_arm/sweep.py), written atomically beside them.

The figure of merit is a run's RMS tracking error, averaged over the joints
(rad; ``metrics.json``'s ``error.rms``). Runs that stopped early (the arm fell)
or failed are left out of the values and counted on the figures instead (their
errors of radians would hide the others' milliradians).

- ``sweep_heatmap.png`` (two grid axes or more): the first two grid axes as
  rows and columns, each cell the median over the runs that share its values
  (seeds, random samples, other axes), log colour scale, annotated;
- ``sweep_lines.png`` (a grid, zip or random axis): the error per joint
  against the first such axis: the median over the runs at each value and the
  band from their minimum to their maximum (the spread over seeds and random
  samples); a random axis is drawn as points;
- ``sweep_pareto.png`` (NMPC runs): mean RMS error against mean solve time per
  run, the Pareto front (no run both faster and more accurate) drawn as a line
  and labelled with the first axis's value (e.g. the horizon).
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from pathlib import Path

import numpy as np
from matplotlib.colors import LogNorm
from matplotlib.figure import Figure

PLOT_NAMES = ("sweep_heatmap.png", "sweep_lines.png", "sweep_pareto.png")
_DPI = 120


def _error(record: dict, joint: int | None = None) -> float | None:
    """The run's RMS error (rad): of one joint, or the mean over joints; None for a run
    that failed or stopped early."""
    metrics = record.get("metrics")
    if record["status"] != "ok" or not metrics or not metrics.get("completed"):
        return None
    rms = metrics["error"]["rms"]
    values = rms if joint is None else [rms[joint]]
    if any(value is None for value in values):
        return None
    return float(np.mean(values))


def _label(value) -> str:
    if isinstance(value, float):
        return f"{value:.4g}"
    return str(value)


def _is_number(value) -> bool:
    return isinstance(value, int | float) and not isinstance(value, bool)


def _values(records: Sequence[dict], path: str) -> list:
    """The distinct values of ``path`` over the runs, in the sweep's order."""
    seen: dict[str, object] = {}
    for record in records:
        value = record["params"].get(path)
        seen.setdefault(repr(value), value)
    return list(seen.values())


def _save(figure: Figure, path: Path) -> Path:
    from drake_arm.plotting import save_png

    return save_png(figure, path, dpi=_DPI)


def _not_plotted(records: Sequence[dict]) -> str:
    failed = sum(1 for r in records if r["status"] != "ok")
    fell = sum(1 for r in records if r["status"] == "ok" and not r["metrics"]["completed"])
    parts = [f"{fell} stopped early"] * bool(fell) + [f"{failed} failed"] * bool(failed)
    return f" ({', '.join(parts)}: left out)" if parts else ""


def heatmap(records: Sequence[dict], rows: str, columns: str) -> Figure:
    """The median error over the runs of each (rows, columns) value pair (module docstring)."""
    row_values, column_values = _values(records, rows), _values(records, columns)
    grid = np.full((len(row_values), len(column_values)), math.nan)
    lost = np.zeros(grid.shape, dtype=int)
    for i, a in enumerate(row_values):
        for j, b in enumerate(column_values):
            cell = [r for r in records if r["params"].get(rows) == a and r["params"][columns] == b]
            errors = [e for e in map(_error, cell) if e is not None]
            lost[i, j] = len(cell) - len(errors)
            if errors:
                grid[i, j] = float(np.median(errors))
    figure = Figure(figsize=(1.2 * len(column_values) + 3.0, 0.6 * len(row_values) + 2.5))
    axes = figure.add_subplot()
    finite = grid[np.isfinite(grid) & (grid > 0)]
    norm = None
    if finite.size and finite.min() < finite.max():
        norm = LogNorm(finite.min(), finite.max())
    image = axes.imshow(np.ma.masked_invalid(grid), cmap="viridis", norm=norm, aspect="auto")
    figure.colorbar(image, ax=axes, label="RMS error, mean over joints (rad)")
    for i in range(len(row_values)):
        for j in range(len(column_values)):
            text = "-" if math.isnan(grid[i, j]) else f"{grid[i, j]:.3g}"
            if lost[i, j]:
                text += f"\n{lost[i, j]} fell/failed"
            shade = image.cmap(image.norm(grid[i, j])) if math.isfinite(grid[i, j]) else (1,) * 3
            dark = 0.299 * shade[0] + 0.587 * shade[1] + 0.114 * shade[2] < 0.5
            color = "white" if dark else "black"  # readable on the cell's colour
            axes.text(j, i, text, ha="center", va="center", fontsize=8, color=color)
    axes.set_xticks(range(len(column_values)), [_label(v) for v in column_values])
    axes.set_yticks(range(len(row_values)), [_label(v) for v in row_values])
    axes.set_xlabel(columns)
    axes.set_ylabel(rows)
    axes.set_title(f"Median over the runs of each cell{_not_plotted(records)}", fontsize=9)
    figure.tight_layout()
    return figure


def lines(records: Sequence[dict], path: str, *, points: bool = False) -> Figure:
    """The error per joint against ``path``: median and min-max band over the runs at each
    value, or every run as a point (``points``, for a random axis)."""
    ok = [r for r in records if _error(r) is not None]
    n = len(ok[0]["metrics"]["error"]["rms"]) if ok else 0
    names = ok[0]["metrics"].get("joint_names") or [] if ok else []
    values = _values(records, path)
    numeric = all(_is_number(v) for v in values)
    position = {repr(v): (v if numeric else i) for i, v in enumerate(values)}
    figure = Figure(figsize=(7.0, 4.2))
    axes = figure.add_subplot()
    for joint in range(n):
        label = names[joint] if joint < len(names) else f"joint {joint + 1}"
        if points:
            x = [position[repr(r["params"][path])] for r in ok]
            axes.scatter(x, [_error(r, joint) for r in ok], s=12, label=label)
            continue
        xs, median, low, high = [], [], [], []
        for value in values:
            errors = [
                _error(r, joint) for r in ok if repr(r["params"].get(path)) == repr(value)
            ]
            if errors:
                xs.append(position[repr(value)])
                median.append(np.median(errors))
                low.append(min(errors))
                high.append(max(errors))
        (line,) = axes.plot(xs, median, marker="o", label=f"{label} (median)")
        if any(h > lo for h, lo in zip(high, low, strict=True)):
            axes.fill_between(xs, low, high, color=line.get_color(), alpha=0.2)
    if not numeric:
        axes.set_xticks(range(len(values)), [_label(v) for v in values])
    axes.set_yscale("log")
    axes.set_xlabel(path)
    axes.set_ylabel("RMS tracking error (rad)")
    spread = "every run" if points else "median, band: min to max over the runs at each value"
    axes.set_title(f"{spread}{_not_plotted(records)}", fontsize=9)
    axes.grid(True, which="both", alpha=0.3)
    if n:
        axes.legend(fontsize=8)
    figure.tight_layout()
    return figure


def pareto(records: Sequence[dict], path: str | None) -> Figure:
    """Mean RMS error against mean solve time per run, with the Pareto front."""
    runs = [
        (r["metrics"]["solve_time"]["mean"], _error(r), r)
        for r in records
        if _error(r) is not None and (r["metrics"].get("solve_time") or {}).get("mean")
    ]
    figure = Figure(figsize=(7.0, 4.2))
    axes = figure.add_subplot()
    times = np.array([1e3 * t for t, _, _ in runs])
    errors = np.array([e for _, e, _ in runs])
    axes.scatter(times, errors, s=14, color="0.6", label="runs")
    front, best = [], math.inf
    for k in np.argsort(times, kind="stable"):
        if errors[k] < best:
            best = errors[k]
            front.append(k)
    axes.plot(times[front], errors[front], marker="o", color="C3", label="Pareto front")
    if path is not None:
        for k in front:
            value = runs[k][2]["params"].get(path)
            axes.annotate(f"{path.split('.')[-1]} = {_label(value)}", (times[k], errors[k]),
                          textcoords="offset points", xytext=(4, 4), fontsize=7)  # fmt: skip
    axes.set_xscale("log")
    axes.set_yscale("log")
    axes.set_xlabel("solve time, mean per run (ms)")
    axes.set_ylabel("RMS error, mean over joints (rad)")
    axes.set_title(f"Error against solve time{_not_plotted(records)}", fontsize=9)
    axes.grid(True, which="both", alpha=0.3)
    axes.legend(fontsize=8)
    figure.tight_layout()
    return figure


def write_sweep_plots(out, sweep, records: Sequence[dict]) -> list[Path]:
    """Write the plots the sweep's axes allow (module docstring) into ``out``; a plot that
    does not apply is not written (and an old one of that name is removed)."""
    out = Path(out)
    figures = {}
    plotted = any(_error(r) is not None for r in records)
    if plotted and len(sweep.grid) >= 2:
        figures["sweep_heatmap.png"] = heatmap(records, sweep.grid[0], sweep.grid[1])
    axis = (sweep.grid or sweep.zip or sweep.random or (None,))[0]
    if plotted and axis is not None:
        points = not sweep.grid and not sweep.zip
        figures["sweep_lines.png"] = lines(records, axis, points=points)
    timed = any(
        _error(r) is not None and (r["metrics"].get("solve_time") or {}).get("mean")
        for r in records
    )
    if timed:
        figures["sweep_pareto.png"] = pareto(records, axis)
    for name in PLOT_NAMES:
        if name not in figures:
            (out / name).unlink(missing_ok=True)
    return [_save(figure, out / name) for name, figure in figures.items()]
