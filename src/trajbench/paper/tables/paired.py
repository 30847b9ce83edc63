"""The paired-bootstrap table: the spec's ``[[paired]]`` comparisons, per sampling,
training seed and scene, each side named by its spec row's label; a planned pair without
a result is shown as not computed, with what it waits for."""

from __future__ import annotations

from collections.abc import Mapping
from typing import Any

from trajbench.paper.inputs import Inputs
from trajbench.paper.paper_jobs import DEFAULT_SAMPLING
from trajbench.paper.tables.common import placeholder_table
from trajbench.reports import tables
from trajbench.reports.render import Table


def by_row(doc: Mapping[str, Any]) -> dict[str, Any]:
    """A paired document whose ``model_a``/``model_b`` are its spec rows: what names a
    pair in the table and the figure (two rows may evaluate one model)."""
    row_a, row_b = doc["spec_rows"]
    return {**doc, "config": {**doc["config"], "model_a": row_a, "model_b": row_b}}


def why_missing(inp: Inputs, a: str, b: str, sampling: str) -> str:
    """Why a planned pair has no result: what it waits for, in words."""
    assert inp.spec is not None
    trained = [r for r in (a, b) if inp.spec.row(r).kind == "trained"]
    seeds = {r: {run.seed for run in inp.runs_of(r)} for r in trained}
    untrained = [r for r in trained if not seeds[r]]
    if untrained:
        return f"no trained runs of {' or '.join(inp.label(r) for r in untrained)} yet"
    if len(trained) == 2 and not seeds[a] & seeds[b]:
        return "no training seed with finished runs of both rows yet"
    if sampling != DEFAULT_SAMPLING:
        return "needs both rows' spread-matched results, then `trajbench paper --recompute`"
    return "`trajbench paper --recompute`"


def paired(inp: Inputs) -> Table:
    if not inp.paired:
        return placeholder_table(
            "paired_bootstrap",
            "Paired bootstrap: each trained model against its baseline, window by window.",
            inp.wording(
                "paired_bootstrap.missing",
                "no paired results yet: they need runs of both rows of a [[paired]] comparison "
                "(of the same seed, reports/runs) and `trajbench paper --recompute`",
            ),
        )
    plans = inp.spec.paired if inp.spec is not None else ()
    have = {(*d["spec_rows"], d["sampling"]) for d in inp.paired}
    missing = [(p.a, p.b, p.sampling, why_missing(inp, p.a, p.b, p.sampling))
               for p in plans if (p.a, p.b, p.sampling) not in have]  # fmt: skip
    samplings = {p.sampling for p in plans} | {d["sampling"] for d in inp.paired}
    return tables.paired_table(
        [by_row(d) for d in inp.paired],
        label=inp.label,
        claim=inp.wording("paired_bootstrap.claim", tables.PAIRED_CLAIM),
        missing=missing,
        samplings=samplings != {DEFAULT_SAMPLING},
    )
