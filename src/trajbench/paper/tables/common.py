"""What several table families share: a table that says why it is empty, notes."""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import replace

from trajbench.paper.inputs import Inputs
from trajbench.reports.render import Table


def placeholder_table(key: str, title: str, reason: str) -> Table:
    """A table that says why it is empty, in every format."""
    return Table(
        key=key,
        title=title,
        header=("Status",),
        groups=(((f"not generated: {reason}",),),),
        align=("l",),
        notes=(reason,),
    )


def with_notes(table: Table, notes: Sequence[str]) -> Table:
    return replace(table, notes=(*table.notes, *notes)) if notes else table


def missing_trained_note(inp: Inputs, names: Sequence[str]) -> list[str]:
    """A note naming the trained spec rows among ``names`` without ETH/UCY results."""
    have = {r.name for r in inp.eth if r.kind == "trained"}
    missing = [inp.label(n) for n in names if n not in have]
    if not missing:
        return []
    return [
        "No trained runs evaluated yet for "
        + ", ".join(missing)
        + " (reports/runs, filled by the training campaign; then `trajbench paper --recompute`)."
    ]


def trained_rows(inp: Inputs, table: str | None = None) -> list[str]:
    """The spec's trained rows (that enter ``table``), in spec order."""
    return [
        r.name
        for r in inp.spec_rows
        if r.kind == "trained" and (table is None or table in r.tables)
    ]
