"""The robot-set table: the rows that enter ``robot``, per PAMELA scenario, beside the
paper's columns (a row's ``reported.robot``)."""

from __future__ import annotations

from trajbench.paper.inputs import Inputs
from trajbench.paper.tables.common import placeholder_table, with_notes
from trajbench.reports import tables
from trajbench.reports.render import Table

ROBOT_SCENARIOS = ("S2-S4", "S2", "S3", "S4", "S1")
ROBOT_LABELS = {
    "S2-S4": "S2-S4 (all robot runs)",
    "S2": "S2 (wheelchair)",
    "S3": "S3 (wheelchair)",
    "S4": "S4 (Pepper robot)",
    "S1": "S1 (no robot, control)",
}


def robot(inp: Inputs) -> Table:
    title = "Robot set: pretrained models on pedestrians around a robot."
    if not inp.robot:
        return placeholder_table(
            "robot", title, "no robot-protocol results in reports/results/robot yet"
        )
    reported = {}
    for row in inp.robot:
        key = row.spec_row.reported.get("robot") if row.spec_row else None
        if key is not None:
            reported[row.label] = key
    present = {s.scene for r in inp.all_results if r.protocol == "robot" for s in r.scenes}
    table = tables.robot_table(
        {r.label: r.results for r in inp.robot if r.enters("robot")},
        scenarios=[s for s in ROBOT_SCENARIOS if s in present],
        scenario_labels=ROBOT_LABELS,
        reported_columns=reported,
    )
    notes = []
    if any(r.kind == "trained" for r in inp.robot):
        notes.append(
            "Trained columns: each seed's value is the mean over its five leave-one-out "
            "checkpoints; ± is the std over training seeds, or over the five checkpoints "
            "where a column has one training seed."
        )
    return with_notes(table, notes)
