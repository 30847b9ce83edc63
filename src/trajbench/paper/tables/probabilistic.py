"""The probabilistic-metrics table: the rows that enter ``probabilistic`` and hold
probabilistic metrics, per scene."""

from __future__ import annotations

from trajbench.paper.inputs import Inputs, Row
from trajbench.paper.runs import train_seed_of
from trajbench.paper.tables.common import placeholder_table, with_notes
from trajbench.reports import paper_numbers, tables
from trajbench.reports.render import Table


def _has_probabilistic(row: Row) -> bool:
    names = {c.metric for c in tables.PROBABILISTIC_COLUMNS}
    return any(names & set(s.metrics) for r in row.results for s in r.scenes)


def _seed_list(seeds: set) -> str:
    return ", ".join(str(s) for s in sorted(seeds, key=lambda s: (s is None, s)))


def partial_seed_notes(rows: dict[str, list]) -> list[str]:
    """One note per row whose cells of some metric average fewer training seeds than the
    row has on that scene (a metric's own job, e.g. AMD/AMV, not run for every seed yet),
    so that a mean of one seed is not read as the row's."""
    notes = []
    for label, results in rows.items():
        seeds: dict[str, set] = {}  # the row's training seeds per scene
        have: dict[tuple[str, str], set] = {}  # (metric, scene) -> the seeds behind its cell
        for r in results:
            for sc in r.scenes:
                seeds.setdefault(sc.scene, set()).add(train_seed_of(r))
                for m in sc.metrics:
                    have.setdefault((m, sc.scene), set()).add(train_seed_of(r))
        short: dict[tuple[str, str], list[str]] = {}  # (its seeds, of) -> metrics
        for c in tables.PROBABILISTIC_COLUMNS:
            for scene, row_seeds in seeds.items():
                got = have.get((c.metric, scene), set())
                if got and got < row_seeds:
                    key = (_seed_list(got), _seed_list(row_seeds))
                    if c.label.split(" ")[0] not in short.setdefault(key, []):
                        short[key].append(c.label.split(" ")[0])
        for (got, of), metrics in short.items():
            notes.append(
                f"{label}: {', '.join(metrics)} from training seed{'s' if ',' in got else ''} "
                f"{got} only (of {of}); the other seeds' jobs have not run yet."
            )
    return notes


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
    notes += partial_seed_notes(rows)
    return with_notes(tables.probabilistic_table(rows, scenes=scenes), notes)
