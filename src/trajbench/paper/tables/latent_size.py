"""Table II: the rows that enter ``table2_latent`` (the paper's latent sizes) with
parameter counts, measured inference time and ETH ADE/FDE, beside the paper's rows
(a row's ``reported.table2_latent``). Official rows first, then by parameter count,
smallest first, as the paper orders its latent sizes."""

from __future__ import annotations

import math
from collections.abc import Mapping
from typing import Any

from trajbench.models.registry import create_model, parameter_count
from trajbench.paper.inputs import Inputs
from trajbench.paper.tables.common import missing_trained_note, trained_rows, with_notes
from trajbench.reports import tables
from trajbench.reports.cells import Cell
from trajbench.reports.provenance import machine_text
from trajbench.reports.render import Table


def params(model: str, overrides: Mapping[str, Any] | None = None) -> int | None:
    try:
        return parameter_count(create_model(model, **dict(overrides or {})))
    except (KeyError, ValueError, TypeError):
        return None


def run_overrides(inp: Inputs, name: str) -> dict[str, Any]:
    """The options the row's first finished run was trained with ({} without runs)."""
    runs = inp.runs_of(name)
    return runs[0].overrides() if runs else {}


def _latency(inp: Inputs, model: str) -> Cell | None:
    row = (inp.timing or {}).get("models", {}).get(model)
    if not row or not row.get("latency_s"):
        return None
    lat = row["latency_s"]
    return Cell(lat["mean"], lat["std"], lat["n"])


def table2(inp: Inputs) -> Table:
    entries = []
    for order, srow in enumerate(r for r in inp.spec_rows if "table2_latent" in r.tables):
        trained = srow.kind == "trained"
        options = run_overrides(inp, srow.name) if trained else dict(srow.options)
        count = params(srow.model, options if trained else None)
        rank = (srow.kind != "official", math.inf if count is None else count, order)
        entries.append((rank, srow, count))
    rows, shown = [], []
    for _, srow, count in sorted(entries, key=lambda e: e[0]):
        shown.append(srow.name)
        row = inp.find(inp.eth, srow.name)
        if row is not None:
            label = row.label
        else:
            label = inp.label(srow.name) + (", trained" if srow.kind == "trained" else "")
        rows.append(
            tables.LatentRow(
                label,
                row.results if row else [],
                count,
                _latency(inp, srow.model),
                srow.reported.get("table2_latent"),
            )
        )
    trained = set(trained_rows(inp, "table2_latent"))
    notes = missing_trained_note(inp, [n for n in shown if n in trained])
    if inp.timing is None:
        machine = "no machine yet"
        notes.append(
            "No reports/timing/timing.json: inference times are not measured yet "
            "(`trajbench paper --recompute --only timing`)."
        )
    else:
        machine = machine_text(inp.timing.get("machine"))
    return with_notes(tables.latent_table(rows, machine=machine), notes)
