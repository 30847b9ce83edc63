"""The latent-diagnostics tables: every ``latent`` row's diagnostics on ETH (mean ± std
over training seeds), and per leave-one-out scene for rows trained beyond ETH."""

from __future__ import annotations

import statistics
from collections.abc import Mapping, Sequence
from typing import Any

from trajbench.paper.inputs import Inputs, latent_scene, latent_vintage
from trajbench.paper.tables.common import placeholder_table
from trajbench.reports import paper_numbers
from trajbench.reports.cells import UNDEFINED, Cell, fmt_cell
from trajbench.reports.render import Record, Table

# Latent diagnostics summary: (key in LatentDiagnostics, header, digits)
_LATENT_COLUMNS = (
    ("kl_total", "KL(q‖p) (nats)", 2),
    ("active_units", "Active units", 1),
    ("active_units_conditional", "Active units (cond.)", 1),
    ("prior_kl_to_standard", "KL(p‖N(0,I)) (nats)", 2),
    ("gap_ade", "Prior vs N(0,I) gap ADE (m)", 3),
    ("spread_ade", "Spread ADE (m)", 3),
    ("relative_gap_ade", "Relative gap", 2),
    ("prior_min_fde", "Min FDE, prior z (m)", 3),
    ("posterior_min_fde", "Min FDE, posterior z (m)", 3),
)


def _cell_of(values: Sequence[float | None]) -> Cell:
    vals = [float(v) for v in values if v is not None]
    if not vals:
        return UNDEFINED
    if len(vals) == 1:
        return Cell(vals[0])
    return Cell(statistics.fmean(vals), statistics.stdev(vals), len(vals))


def _latent_cells(
    label: str,
    where: str,
    diags: Sequence[Mapping[str, Any]],
    columns: Sequence[tuple[str, str, int]],
    records: list[Record],
) -> list[str]:
    """Formatted mean ± std over seeds of each column; its records go to ``records``."""
    cells = []
    for key, _, digits in columns:
        cell = _cell_of([d.get(key) for d in diags])
        cells.append(fmt_cell(cell, digits))
        records.append(Record.of(label, where, key, cell))
    return cells


def _marked(inp: Inputs, name: str, docs: Sequence[Mapping[str, Any]]) -> str:
    """The row's label, marked as the evaluation tables mark rows made from checkpoints
    of an older data pipeline or by older code (``inputs.stale_mark``)."""
    assert inp.spec is not None
    return inp.label(name) + latent_vintage(docs, inp.reports, inp.spec)


def latent_groups(inp: Inputs, scene: str = "eth") -> dict[str, list[Mapping[str, Any]]]:
    """``scene``'s latent documents by spec row, in spec order (seeds sorted)."""
    by_row: dict[str, list[Mapping[str, Any]]] = {}
    docs = sorted(inp.latent, key=lambda d: (d["spec_row"], d["config"].get("train_seed", 0)))
    for d in docs:
        if latent_scene(d) == scene:
            by_row.setdefault(d["spec_row"], []).append(d)
    order = [r.name for r in inp.spec_rows if r.name in by_row]
    return {name: by_row[name] for name in order}


def latent_table(inp: Inputs) -> Table:
    title = inp.wording(
        "latent_diagnostics.title",
        "Latent diagnostics of the latent rows (ETH checkpoints, ETH val).",
    )
    groups = latent_groups(inp)
    if not groups:
        return placeholder_table(
            "latent_diagnostics",
            title,
            inp.wording(
                "latent_diagnostics.missing",
                "no latent diagnostics yet: they need trained checkpoints of the spec's latent "
                "rows on ETH (reports/runs) and `trajbench paper --recompute`",
            ),
        )
    header = ("Model", "Seeds", "Units", *(c[1] for c in _LATENT_COLUMNS))
    rows, records = [], []
    for name, docs in groups.items():
        diags = [d["diagnostics"] for d in docs]
        label = _marked(inp, name, docs)
        seeds = ", ".join(str(d["config"].get("train_seed")) for d in docs)
        cells = _latent_cells(label, "eth val", diags, _LATENT_COLUMNS, records)
        rows.append((label, seeds, str(diags[0]["num_units"]), *cells))
    cfg = inp.latent[0]["config"]
    notes = (
        "From trajbench.protocols.latent.latent_diagnostics on the ETH leave-one-out "
        f"checkpoint of each run, ETH {cfg.get('split', 'val')} split, "
        f"{cfg.get('num_samples', 20)} latent samples; ± is the std over training seeds.",
        "Active units: Cov_x(E_q[z_u]) > 0.01 (Burda et al.); cond.: of E_q[z_u] - E_p[z_u]. "
        "Gap: ADE between decodes of z from the prior and of the same eps from N(0, I); "
        "spread: ADE of prior decodes to their mean; a collapsed latent has both near 0.",
        "Min FDE: the best of the decoded means (no position noise) against the true future, "
        "per agent, with z drawn from the prior (what the model can do at test time) or "
        "from the recognition network, which has seen the future; a large difference means "
        "the decoder reads the future out of z and the prior cannot supply it.",
    )
    return Table(
        key="latent_diagnostics",
        title=title,
        header=header,
        groups=(tuple(rows),),
        align=("l", "l", "r", *("r" * len(_LATENT_COLUMNS))),
        notes=notes,
        records=tuple(records),
        wide=True,
    )


# The per-scene view keeps the columns that decide collapse and usefulness.
_LATENT_SCENE_COLUMNS = tuple(
    c for c in _LATENT_COLUMNS
    if c[0] in ("kl_total", "active_units", "relative_gap_ade", "prior_min_fde",
                "posterior_min_fde")
)  # fmt: skip


def latent_scenes_table(inp: Inputs) -> Table:
    """Latent diagnostics of every model trained beyond ETH, one row per scene."""
    title = "Latent diagnostics on every leave-one-out scene (each scene's checkpoint and val)."
    models = [r.name for r in inp.spec_rows if any(
        d["spec_row"] == r.name and latent_scene(d) != "eth" for d in inp.latent)]  # fmt: skip
    if not models:
        return placeholder_table(
            "latent_scenes",
            title,
            inp.wording(
                "latent_scenes.missing",
                "no latent diagnostics beyond ETH yet: they need trained checkpoints of the "
                "spec's latent rows on other scenes (reports/runs) and `trajbench paper "
                "--recompute`",
            ),
        )
    header = ("Model", "Scene", "Seeds", "Units", *(c[1] for c in _LATENT_SCENE_COLUMNS))
    by_scene = {scene: latent_groups(inp, scene) for scene in paper_numbers.SCENES}
    groups, records = [], []
    for model in models:
        rows = []
        for scene, by_model in by_scene.items():
            docs = by_model.get(model)
            if not docs:
                continue
            label = _marked(inp, model, docs)  # each scene's own checkpoints decide its mark
            diags = [d["diagnostics"] for d in docs]
            seeds = ", ".join(str(d["config"].get("train_seed")) for d in docs)
            cells = _latent_cells(label, f"{scene} val", diags, _LATENT_SCENE_COLUMNS, records)
            rows.append((label, paper_numbers.SCENE_LABELS[scene], seeds,
                         str(diags[0]["num_units"]), *cells))  # fmt: skip
        groups.append(tuple(rows))
    notes = (
        "Each row: the run's checkpoint for that leave-one-out scene, on the validation "
        "split of the same leave-one-out setting (the other scenes' val files), 20 latent "
        "samples; ± is the std over training seeds. Columns as in the ETH latent-diagnostics "
        "table. Diverged runs have no checkpoint and no row.",
    )
    return Table(
        key="latent_scenes",
        title=title,
        header=header,
        groups=tuple(groups),
        align=("l", "l", "l", "r", *("r" * len(_LATENT_SCENE_COLUMNS))),
        notes=notes,
        records=tuple(records),
        wide=True,
    )
