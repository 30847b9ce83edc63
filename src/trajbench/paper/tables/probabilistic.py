"""The probabilistic-metrics table: the rows that enter ``probabilistic`` and hold
probabilistic metrics, per scene."""

from __future__ import annotations

from trajbench.paper.inputs import Inputs, Row
from trajbench.paper.tables.common import placeholder_table, with_notes
from trajbench.reports import paper_numbers, tables
from trajbench.reports.render import Table


def _has_probabilistic(row: Row) -> bool:
    names = {c.metric for c in tables.PROBABILISTIC_COLUMNS}
    return any(names & set(s.metrics) for r in row.results for s in r.scenes)


def probabilistic(inp: Inputs) -> Table:
    rows = {
        r.label: r.results for r in inp.eth if r.enters("probabilistic") and _has_probabilistic(r)
    }
    title = "Probabilistic metrics per model and scene."
    if not rows:
        return placeholder_table("probabilistic", title, "no result holds probabilistic metrics")
    present = {s.scene for rs in rows.values() for r in rs for s in r.scenes}
    scenes = [s for s in paper_numbers.SCENES if s in present]
    notes = []
    seeds = {label: sorted({s for r in rs for s in r.seeds}) for label, rs in rows.items()}
    if any(len(v) > 1 for v in seeds.values()):
        notes.append("A row evaluated with several sampling seeds shows mean ± std over them.")
    return with_notes(tables.probabilistic_table(rows, scenes=scenes), notes)
