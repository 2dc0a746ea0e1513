"""The paper's study: *Design and implementation of NMPC for a two-DOF robotic arm using
CasADi*, reproduced on drake-arm's public API.

Its runs (:func:`paper_scenarios`): NMPC and PID at each sampling period dt in
{0.01, 0.1} s, 50 s each. Our reading of the paper: both controllers are
*sampled* at dt (the controller updates and the torque is held for dt); the
NMPC *predicts* with the paper's Table 1 step T = 0.1 s over N = 5 nodes (a
0.5 s look-ahead) at both dt. Each run takes the parameters Table 2 prints
under it: for the NMPC Q = diag(500, 55, 0.1, 0.1) and R = diag(1e-3, 1e-4)
at both dt (the "Q = 500, R = 0.001 | Q = 55, R = 0.0001" rows read per joint;
Sect. 4.3.1: no change between rates), for the PID 400/100/20 at 0.01 s and
30/15/1.2 at 0.1 s. The paper's own Table 2 (:data:`PAPER_TABLE2`) sits
beside ours in ``drake-arm compare``'s table.md (:func:`paper_table2_markdown`,
:data:`READING_NOTE`).
"""

from __future__ import annotations

import dataclasses

from drake_arm.metrics import table2_markdown
from drake_arm.scenario import NmpcSpec, PidSpec, Scenario

PAPER_PREDICTION_STEP = 0.1  # s, Table 1's sampling time T, the NMPC's RK4 step h
PAPER_DT_VALUES = (0.01, 0.1)  # s, the two sampling periods of Table 2
PAPER_DURATION = 50.0  # s, Table 1's simulation time

# The paper's Table 2 (rad; s), for the side-by-side in table.md.
PAPER_TABLE2 = {
    0.01: {
        "nmpc": {"mean": (0.0035, 0.0014), "max": (0.0058, 0.0019), "rms": (0.0038, 0.0015),
                 "solve_time": {"mean": 0.053, "max": 0.261}},
        "pid": {"mean": (0.0099, 0.0033), "max": (0.1347, 0.0510), "rms": (0.0170, 0.0050),
                "solve_time": {"mean": 3.61e-6, "max": 0.001595}},
    },
    0.1: {
        "nmpc": {"mean": (0.0055, 0.0013), "max": (0.0076, 0.0022), "rms": (0.0055, 0.0015),
                 "solve_time": {"mean": 0.056, "max": 0.246}},
        "pid": {"mean": (0.0125, 0.0036), "max": (0.1374, 0.0493), "rms": (0.0177, 0.0056),
                "solve_time": {"mean": 1.08e-5, "max": 0.001315}},
    },
}  # fmt: skip


READING_NOTE = """\
Reading of the paper used here: both controllers are sampled at dt (the
controller updates every dt and holds its torque); the NMPC predicts with
Table 1's step T = 0.1 s over N = 5 nodes at both dt. Each run takes the
parameters Table 2 prints for it: NMPC Q = diag(500, 55, 0.1, 0.1),
R = diag(1e-3, 1e-4) (read per joint) at both dt; PID Kp, Ki, Kd = 400, 100, 20
at dt = 0.01 s and 30, 15, 1.2 at dt = 0.1 s. Errors are |θ − θ_ref| at the control
samples, in rad; solve times are the NMPC solver's wall time per sample, in s.
"""


def paper_table2_markdown() -> str:
    """The paper's Table 2 in the same layout, for comparison."""
    runs = []
    for dt, group in PAPER_TABLE2.items():
        for controller, row in group.items():
            runs.append(
                {
                    "name": f"paper {controller}",
                    "controller": controller,
                    "dt": dt,
                    "error": {k: list(row[k]) for k in ("mean", "max", "rms")},
                    "solve_time": row["solve_time"],
                }
            )
    return table2_markdown(runs)


def _preset_for(dt: float, presets) -> str:
    """Table 2's preset for ``dt`` if the paper has one, else Table 1's."""
    name = f"table2_dt{dt:g}"
    return name if name in presets else "table1"


def paper_scenarios(
    dt_values=PAPER_DT_VALUES,
    duration: float = PAPER_DURATION,
    *,
    backend: str = "casadi",
    prediction_step: float | None = PAPER_PREDICTION_STEP,
    plant: str = "multibody",
) -> list[Scenario]:
    """The paper's runs: for each dt, NMPC then PID, on the default scenario.

    Both controllers are sampled at dt and take the parameters Table 2 prints
    for their dt (presets ``table2_dt0.01`` and ``table2_dt0.1`` of
    ``nmpc_preset`` and ``pid_preset``; Table 1's for any other dt). The NMPC
    predicts with the step ``prediction_step`` (Table 1's T = 0.1 s; None
    means h = dt) over Table 1's N = 5 nodes.
    """
    from drake_arm.controllers.ocp import NMPC_PRESETS
    from drake_arm.controllers.pid import PID_PRESETS

    runs = []
    for dt in dt_values:
        dt = float(dt)
        nmpc = dataclasses.replace(
            NmpcSpec.from_preset(_preset_for(dt, NMPC_PRESETS)),
            dt=dt,
            prediction_step=prediction_step,
            backend=backend,
        )
        pid = dataclasses.replace(PidSpec.from_preset(_preset_for(dt, PID_PRESETS)), dt=dt)
        for spec in (nmpc, pid):
            runs.append(
                Scenario(
                    name=f"{spec.kind}_dt{dt:g}",
                    plant=plant,
                    controller=spec,
                    duration=float(duration),
                )
            )
    return runs
