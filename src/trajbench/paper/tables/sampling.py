"""The sampling table: every row with a sampling variant (``spread_matched``, ``qmc``)
under default, spread-matched and QMC sampling, beside its default results."""

from __future__ import annotations

from collections.abc import Sequence

from trajbench.paper.inputs import Inputs, shown_mark
from trajbench.paper.runs import train_seed_of
from trajbench.paper.tables.common import placeholder_table, with_notes
from trajbench.protocols.results import EvalResult
from trajbench.reports import paper_numbers, tables
from trajbench.reports.render import Table


def _with_seeds(results: Sequence[EvalResult], seeds: set) -> list[EvalResult]:
    return [r for r in results if train_seed_of(r) in seeds]


def sampling(inp: Inputs) -> Table:
    title = "Each model under default, spread-matched and QMC sampling (ETH/UCY test)."
    rows, notes = [], []
    for srow in (r for r in inp.spec_rows if r.sampling):
        spread, qmc = inp.find(inp.spread, srow.name), inp.find(inp.qmc, srow.name)
        if spread is None and qmc is None:
            continue
        default = inp.find(inp.eth, srow.name)
        default_results = default.results if default else []
        label = (spread or qmc).label  # type: ignore[union-attr]
        if srow.kind == "trained":
            # the same training seeds in every column, so the columns compare like with like
            seeds = {train_seed_of(r) for row in (spread, qmc) if row for r in row.results}
            default_results = _with_seeds(default_results, seeds)
            shown = ", ".join(str(s) for s in sorted(seeds))
            plural = "s" if len(seeds) > 1 else ""
            label = f"{inp.label(srow.name)}, trained (seed{plural} {shown})"
            for name, row in (("spread-matched", spread), ("QMC", qmc)):
                have = {train_seed_of(r) for r in row.results} if row else set()
                if not have:
                    notes.append(f"{label}: no {name} evaluation.")
                elif have != seeds:
                    got = ", ".join(str(s) for s in sorted(have))
                    notes.append(f"{label}: {name} has training seeds {got} only.")
            # marked as every table marks stale rows, from the results it shows
            shown_rows = [(row, row.results) for row in (spread, qmc) if row]
            label += shown_mark([(default, default_results), *shown_rows])
        rows.append(
            tables.SamplingRow(
                label, default_results, spread.results if spread else [], qmc.results if qmc else []
            )
        )
    if not rows:
        return placeholder_table(
            "sampling",
            title,
            "no spread-matched or QMC results yet (results/spread_matched, results/qmc: "
            "`trajbench paper --recompute`)",
        )
    present = {s.scene for row in rows for r in (*row.spread, *row.qmc) for s in r.scenes}
    scenes = [s for s in paper_numbers.SCENES if s in present]
    notes.append(
        "Trained rows: the default columns use the same training seeds as the "
        "spread-matched and QMC ones."
    )
    return with_notes(tables.sampling_table(rows, scenes=scenes), notes)
