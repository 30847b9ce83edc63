"""Report tables as pure functions: results in, a ``Table`` out.

Every builder here returns a ``Table`` (``reports.render``) whose cells follow
``reports.cells`` (how several results combine, what AVG means). Nothing reads files,
clocks or the registry, so regenerating from the same results is byte-identical.
"""

from __future__ import annotations

from collections.abc import Callable, Mapping, Sequence
from dataclasses import dataclass
from typing import Any

from trajbench.protocols.results import EvalResult
from trajbench.reports import paper_numbers as paper
from trajbench.reports.cells import (
    MISSING,
    Cell,
    average,
    combine,
    fmt_cell,
    fmt_number,
    fmt_pair,
    ordered_scenes,
    scene_label,
)
from trajbench.reports.paper_numbers import AVG, REPORTED_SUFFIX, SCENES
from trajbench.reports.render import Record, Table

# ---------------------------------------------------------------------------- Table I


def _reported_label(label: str) -> str:
    return f"{label} {REPORTED_SUFFIX}"


def _k_note(rows: Mapping[str, Sequence[EvalResult]]) -> tuple[str, dict[str, str]]:
    """A note on K, or per-row suffixes when rows were evaluated with different K."""
    ks = {label: sorted({r.k for r in rs}) for label, rs in rows.items()}
    distinct = sorted({k for v in ks.values() for k in v})
    if len(distinct) <= 1:
        k = distinct[0] if distinct else 20
        return f"best-of-{k} samples", {}
    return "best-of-K samples, K per row", {
        label: f" [K={'/'.join(map(str, v))}]" for label, v in ks.items()
    }


def _pair_cells(
    label: str,
    results: Sequence[EvalResult],
    scenes: Sequence[str],
    metrics: tuple[str, str],
    records: list[Record],
) -> list[str]:
    """ "ADE / FDE" cells for each scene and the scene average; their records go to
    ``records``."""
    cells = []
    for s in (*scenes, AVG):
        pair = []
        for metric in metrics:
            cell = average(results, scenes, metric) if s == AVG else combine(results, s, metric)
            pair.append(cell)
            records.append(Record.of(label, s, metric, cell))
        cells.append(fmt_pair(*pair))
    return cells


def comparison_table(
    rows: Mapping[str, Sequence[EvalResult]],
    *,
    reported: Sequence[paper.ReportedAdeFde] | None = paper.TABLE1,
    scenes: Sequence[str] = SCENES,
    metrics: tuple[str, str] = ("ade", "fde"),
    key: str = "table1_compare",
) -> Table:
    """Table I: ADE / FDE per scene and AVG; paper rows first, labelled ``(reported)``.

    ``rows`` maps a row label to the results behind it (e.g. the five leave-one-out
    evaluations, or several seeds of each); order is kept as given.
    """
    ade, fde = metrics
    header = ("Model", *(scene_label(s) for s in scenes), "AVG")
    records: list[Record] = []
    groups: list[tuple[tuple[str, ...], ...]] = []
    if reported:
        by_group: dict[str, list[tuple[str, ...]]] = {}
        for rep in reported:
            label = _reported_label(rep.label)
            cells = []
            for s in (*scenes, AVG):
                a, f = rep.ade.get(s), rep.fde.get(s)
                cells.append(fmt_pair(Cell.of(a), Cell.of(f)))
                for metric, v in ((ade, a), (fde, f)):
                    records.append(Record(rep.label, s, metric, v, source="reported"))
            by_group.setdefault(rep.group, []).append((label, *cells))
        groups += [tuple(g) for g in by_group.values()]
    k_note, k_suffix = _k_note(rows)
    measured = []
    for label, results in rows.items():
        cells = _pair_cells(label, results, scenes, (ade, fde), records)
        measured.append((label + k_suffix.get(label, ""), *cells))
    if measured:
        groups.append(tuple(measured))
    notes = [
        f"Cells: ADE / FDE in metres, {k_note}, lower is better.",
        "Rows marked (reported) are quoted from the seed paper's Table I, not measured "
        "by trajbench; the other rows come from this code.",
        "± is the std over sampling seeds (one result) or the sample std over "
        "checkpoints/runs (several results); AVG is the mean over the scenes.",
    ]
    return Table(
        key=key,
        title="Table I. Best-of-K ADE / FDE (m) on ETH/UCY, leave-one-scene-out.",
        header=header,
        groups=tuple(groups),
        align=("l", *("r" * (len(header) - 1))),
        notes=tuple(notes),
        records=tuple(records),
        wide=True,
    )


# ---------------------------------------------------------------------------- Table II


@dataclass(frozen=True)
class LatentRow:
    """One row of Table II. ``results`` are ETH evaluations; ``reported`` a TABLE2 key."""

    label: str
    results: Sequence[EvalResult]
    params: int | None = None
    latency_s: Cell | float | None = None
    reported: str | None = None


def _params_text(n: int | None) -> str:
    return "—" if n is None else f"{n:,}"


def _scaled(cell: Cell, factor: float) -> Cell:
    if cell.mean is None:
        return cell
    std = None if cell.std is None else cell.std * factor
    return Cell(cell.mean * factor, std, cell.n, cell.status)


def latent_table(
    rows: Sequence[LatentRow],
    *,
    scene: str = "eth",
    machine: str = "this machine",
    metrics: tuple[str, str] = ("ade", "fde"),
    key: str = "table2_latent",
) -> Table:
    """Table II: parameters, inference time per step and ETH ADE/FDE, paper beside ours."""
    ade, fde = metrics
    sl = scene_label(scene)
    header = (
        "Model",
        "Params",
        f"Params {REPORTED_SUFFIX}",
        "Inference ms/step",
        f"Inference ms/step {REPORTED_SUFFIX}",
        f"{sl} ADE / FDE",
        f"{sl} ADE / FDE {REPORTED_SUFFIX}",
    )
    records: list[Record] = []
    out = []
    for row in rows:
        rep = paper.TABLE2[row.reported] if row.reported else None
        lat = _scaled(Cell.of(row.latency_s), 1000.0)
        a, f = combine(row.results, scene, ade), combine(row.results, scene, fde)
        out.append(
            (
                row.label,
                _params_text(row.params),
                rep.params_text if rep else "—",
                fmt_cell(lat),
                fmt_number(rep.inference_s * 1000, 1) if rep else "—",
                fmt_pair(a, f),
                f"{rep.eth_ade:.2f} / {rep.eth_fde:.2f}" if rep else "—",
            )
        )
        records += [
            Record(row.label, "params", "params", row.params, None, 1),
            Record.of(row.label, "latency", "latency_ms", lat),
            Record.of(row.label, scene, ade, a),
            Record.of(row.label, scene, fde, f),
        ]
        if rep:
            records += [
                Record(rep.label, "params", "params", rep.params, source="reported"),
                Record(
                    rep.label, "latency", "latency_ms", rep.inference_s * 1000, None, 1, "reported"
                ),
                Record(rep.label, "eth", ade, rep.eth_ade, source="reported"),
                Record(rep.label, "eth", fde, rep.eth_fde, source="reported"),
            ]
    notes = (
        f"Measured columns: trajbench on {machine}; inference is one window, batch 1, "
        "after warm-up (mean ± std over repeats).",
        f"Columns marked {REPORTED_SUFFIX} are the seed paper's Table II "
        f"(on an {paper.TABLE2_MACHINE}), quoted, not measured; the paper rounds parameter counts.",
        f"ADE / FDE in metres, {_k_note({r.label: r.results for r in rows})[0]} on {sl}.",
    )
    return Table(
        key=key,
        title=f"Table II. Latent length: model size, inference time and {sl} accuracy.",
        header=header,
        groups=(tuple(out),) if out else (),
        align=("l", "r", "r", "r", "r", "r", "r"),
        notes=notes,
        records=tuple(records),
        wide=True,
    )


# ---------------------------------------------------------------------------- Table III

ENCODER_FIELDS: Mapping[str, str] = {
    "input": "Input",
    "gcn_layers": "GCN layers",
    "tcn_layers": "TCN layers",
    "dropout": "Dropout",
    "noise": "Gaussian noise",
    "role": "Role",
}
_NETWORK_LABELS = {"prior": "Prior network", "recognition": "Recognition network"}
_FLOAT_SYMBOL = {"dropout": "p", "noise": "σ"}


def _encoder_value(field_name: str, value: Any) -> str:
    if value is None:
        return "—"
    if isinstance(value, bool):
        return "Yes" if value else "No"
    if isinstance(value, float):
        if value == 0:
            return "No"
        sym = _FLOAT_SYMBOL.get(field_name)
        return f"Yes ({sym} = {value:g})" if sym else f"{value:g}"
    if isinstance(value, (list, tuple)):
        return ", ".join(str(v) for v in value)
    return str(value)


def _same(field_name: str, ours: Any, theirs: Any) -> bool:
    if isinstance(theirs, bool):
        return ours is not None and bool(ours) == theirs
    return ours == theirs


def encoder_table(
    summary: Mapping[str, Mapping[str, Any]],
    *,
    model: str = "cvae_stgcnn",
    reported: Mapping[str, Mapping[str, Any]] | None = paper.TABLE3,
    key: str = "table3_encoders",
) -> Table:
    """Table III from the model's own ``encoder_summary()``, with the paper's beside it.

    Expected shape (one entry per encoder network; ``prior`` and ``recognition`` first)::

        {"prior": {"input": "Past trajectories (8 frames)", "gcn_layers": 3,
                   "tcn_layers": 3, "dropout": False, "noise": False,
                   "role": "Conditional prior"},
         "recognition": {"input": "Past + future trajectories (20 frames)",
                         "gcn_layers": 2, "tcn_layers": 2, "dropout": 0.1,
                         "noise": 0.05, "role": "Approximate posterior"}}

    Values: bool (Yes/No), int, str, or a float for ``dropout`` (probability) and
    ``noise`` (std), shown as ``Yes (p = 0.1)``; 0.0 means No. Keys beyond the six
    known ones become extra rows (sorted, label from the key). Non-text fields that
    differ from the paper's Table III are listed in the notes.
    """
    nets = [n for n in _NETWORK_LABELS if n in summary] + sorted(
        n for n in summary if n not in _NETWORK_LABELS
    )
    fields = [f for f in ENCODER_FIELDS if any(f in summary[n] for n in nets)]
    fields += sorted({f for n in nets for f in summary[n]} - set(ENCODER_FIELDS))
    rep_nets = [n for n in nets if reported and n in reported]
    header = (
        "Component",
        *(_NETWORK_LABELS.get(n, n) for n in nets),
        *(f"{_NETWORK_LABELS.get(n, n)} {REPORTED_SUFFIX}" for n in rep_nets),
    )
    rows = []
    for f in fields:
        label = ENCODER_FIELDS.get(f, f.replace("_", " ").capitalize())
        ours = [_encoder_value(f, summary[n].get(f)) for n in nets]
        theirs = [_encoder_value(f, reported[n].get(f)) for n in rep_nets] if reported else []
        rows.append((label, *ours, *theirs))
    differences = []
    for n in rep_nets:
        assert reported is not None
        for f, theirs in reported[n].items():
            if isinstance(theirs, str):
                continue
            ours = summary[n].get(f)
            if not _same(f, ours, theirs):
                differences.append(
                    f"{_NETWORK_LABELS.get(n, n)} {ENCODER_FIELDS.get(f, f)}: "
                    f"{_encoder_value(f, ours)} here, {_encoder_value(f, theirs)} in the paper"
                )
    notes = [f"Generated from {model}.encoder_summary(), not typed by hand."]
    if rep_nets:
        notes.append(
            f"Columns marked {REPORTED_SUFFIX} are the seed paper's Table III."
            + (
                " Differences: " + "; ".join(differences) + "."
                if differences
                else " The structured fields (layers, dropout, noise) match it."
            )
        )
    records = tuple(
        Record(_NETWORK_LABELS.get(n, n), f, f, float(v), None, 1)
        for n in nets
        for f in fields
        if isinstance((v := summary[n].get(f)), (int, float)) and not isinstance(v, bool)
    )
    return Table(
        key=key,
        title="Table III. Prior and recognition networks of the CVAE.",
        header=header,
        groups=(tuple(rows),),
        align=("l", *("c" * (len(header) - 1))),
        notes=tuple(notes),
        records=records,
        extra={"summary": {n: dict(summary[n]) for n in nets}},
    )


# ---------------------------------------------------------------------------- robot set


def _counts(results: Sequence[EvalResult], scene: str) -> tuple[int, int] | None:
    seen = {(s.num_windows, s.num_agents) for r in results for s in r.scenes if s.scene == scene}
    if len(seen) > 1:
        raise ValueError(f"results disagree on the windows/agents of {scene}: {sorted(seen)}")
    return seen.pop() if seen else None


def robot_table(
    models: Mapping[str, Sequence[EvalResult]],
    *,
    scenarios: Sequence[str] | None = None,
    scenario_labels: Mapping[str, str] | None = None,
    reported_columns: Mapping[str, str] | None = None,
    metrics: tuple[str, str] = ("ade", "fde"),
    key: str = "robot",
) -> Table:
    """The robot-set table: a row per scenario with its window and scored-agent counts.

    ``models`` maps a column label to its results, typically the five leave-one-out
    ETH/UCY checkpoints of one model, each evaluated on every scenario: cells show their
    mean ± std. ``reported_columns`` maps a column label to a ``paper_numbers.ROBOT`` key
    ("Social-STGCNN", "CVAE") to add the paper's row (their data, not ours).
    """
    ade, fde = metrics
    every = [r for rs in models.values() for r in rs]
    scenarios = list(scenarios) if scenarios is not None else ordered_scenes(every, ())
    labels = scenario_labels or {}
    header = ("Scenario", "Windows", "Agents", *(f"{m} ADE / FDE" for m in models))
    records: list[Record] = []
    rows = []
    for sc in scenarios:
        counts = _counts(every, sc)
        cells = []
        for m, rs in models.items():
            a, f = combine(rs, sc, ade), combine(rs, sc, fde)
            cells.append(fmt_pair(a, f))
            records += [Record.of(m, sc, ade, a), Record.of(m, sc, fde, f)]
        win, agents = (str(c) for c in counts) if counts else ("—", "—")
        if counts:
            records += [
                Record("counts", sc, "windows", counts[0]),
                Record("counts", sc, "agents", counts[1]),
            ]
        rows.append((labels.get(sc, sc), win, agents, *cells))
    groups = [tuple(rows)]
    if reported_columns:
        cells = []
        for m in models:
            pk = reported_columns.get(m)
            cells.append("—" if pk is None else "{:.2f} / {:.2f}".format(*paper.ROBOT[pk]))
        groups.append(((f"Paper's robot set {REPORTED_SUFFIX}", "—", "—", *cells),))
    for pk, (a_rep, f_rep) in paper.ROBOT.items():
        records += [
            Record(pk, "paper robot set", ade, a_rep, source="reported"),
            Record(pk, "paper robot set", fde, f_rep, source="reported"),
        ]
    ks = sorted({r.k for r in every})
    rep_text = ", ".join(f"{k} {a:.2f} / {f:.2f}" for k, (a, f) in paper.ROBOT.items())
    notes = (
        f"ADE / FDE in metres, best-of-{'/'.join(map(str, ks)) or 'K'}; pretrained ETH/UCY "
        "models, no fine-tuning; ± is the std over the checkpoints of each column.",
        "Agents counts the scored pedestrians; a robot is a graph node, never scored.",
        f"The seed paper reports {rep_text} on {paper.ROBOT_DATA}: different data, so "
        "compare directions, not values.",
    )
    return Table(
        key=key,
        title="Robot set: pretrained models on pedestrians around a robot.",
        header=header,
        groups=tuple(groups),
        align=("l", "r", "r", *("r" * len(models))),
        notes=notes,
        records=tuple(records),
    )


# ---------------------------------------------------------------------------- probabilistic


@dataclass(frozen=True)
class MetricColumn:
    """A metric name in the results, its header label and decimals."""

    metric: str
    label: str
    digits: int = 2


# Names as registered in trajbench.protocols (nll, kde, amd, calibration, diversity,
# collision, probabilistic).
PROBABILISTIC_COLUMNS: tuple[MetricColumn, ...] = (
    MetricColumn("nll", "NLL (nats) ↓"),
    MetricColumn("kde_nll", "KDE-NLL (nats) ↓"),
    MetricColumn("amd", "AMD ↓"),
    MetricColumn("amv", "AMV (m²) ↓"),
    MetricColumn("ece", "ECE ↓", 3),
    MetricColumn("apd", "APD (m)"),
    MetricColumn("fpd", "FPD (m)"),
    MetricColumn("collision_all_pairs", "Col. pairs ↓", 3),
    MetricColumn("col_i", "Col-I ↓", 3),
    MetricColumn("miss_rate", "Miss ↓", 3),
)


PROBABILISTIC_NOTES = (
    "NLL: analytic, of the model's own distribution (n/a for sample-only models); "
    "KDE-NLL from samples; AMD/AMV after Social-Implicit; ECE from coverage levels; "
    "APD/FPD: average/final pairwise distance of the samples (a spread, not a score); "
    "Col. pairs: fraction of (window, sample) in which any two predicted agents come "
    "within 0.2 m (all pairs, all samples); Col-I: TrajNet++'s, each scored agent's "
    "prediction 0 against its neighbours' prediction 0; Miss: fraction of agents "
    "with best-of-K FDE > 2 m.",
    "n/a: undefined for the model; —: not evaluated.",
)


def probabilistic_table(
    rows: Mapping[str, Sequence[EvalResult]],
    *,
    scenes: Sequence[str] | None = None,
    columns: Sequence[MetricColumn] = PROBABILISTIC_COLUMNS,
    key: str = "probabilistic",
) -> Table:
    """Distribution quality per model × scene; ``n/a`` where a metric is undefined."""
    every = [r for rs in rows.values() for r in rs]
    scenes = list(scenes) if scenes is not None else ordered_scenes(every)
    header = ("Model", "Scene", *(c.label for c in columns))
    records: list[Record] = []
    groups = []
    for label, results in rows.items():
        group = []
        for s in scenes:
            cells = []
            for c in columns:
                cell = combine(results, s, c.metric)
                cells.append(fmt_cell(cell, c.digits))
                records.append(Record.of(label, s, c.metric, cell))
            group.append((label, scene_label(s), *cells))
        groups.append(tuple(group))
    return Table(
        key=key,
        title="Probabilistic metrics per model and scene.",
        header=header,
        groups=tuple(groups),
        align=("l", "l", *("r" * len(columns))),
        notes=PROBABILISTIC_NOTES,
        records=tuple(records),
        wide=True,
    )


def dataset_table(
    rows: Mapping[str, Sequence[EvalResult]],
    *,
    scene: str,
    key: str,
    title: str,
    columns: Sequence[MetricColumn] = PROBABILISTIC_COLUMNS,
) -> Table:
    """One fixed-split dataset (one scene): per model, best-of-K ADE / FDE and the
    probabilistic metrics; ``n/a`` where a metric is undefined for the model."""
    header = ("Model", "ADE / FDE", *(c.label for c in columns))
    records: list[Record] = []
    k_note, k_suffix = _k_note(rows)
    body = []
    for label, results in rows.items():
        pair = [combine(results, scene, m) for m in ("ade", "fde")]
        records += [Record.of(label, scene, m, pair[i]) for i, m in enumerate(("ade", "fde"))]
        cells = []
        for c in columns:
            cell = combine(results, scene, c.metric)
            cells.append(fmt_cell(cell, c.digits))
            records.append(Record.of(label, scene, c.metric, cell))
        body.append((label + k_suffix.get(label, ""), fmt_pair(*pair), *cells))
    notes = (
        f"ADE / FDE in metres, {k_note}, lower is better; the dataset's test split.",
        "± is the std over sampling seeds (one result) or the sample std over runs "
        "(several results).",
        *PROBABILISTIC_NOTES,
    )
    return Table(
        key=key,
        title=title,
        header=header,
        groups=(tuple(body),) if body else (),
        align=("l", "r", *("r" * len(columns))),
        notes=notes,
        records=tuple(records),
        wide=True,
    )


# ---------------------------------------------------------------------------- best-of-K


def best_of_k_table(
    rows: Mapping[str, Sequence[EvalResult]],
    *,
    scenes: Sequence[str] = SCENES,
    per_agent: tuple[str, str] = ("ade", "fde"),
    joint: tuple[str, str] = ("ade_joint", "fde_joint"),
    key: str = "best_of_k",
) -> Table:
    """Per-agent (Social-STGCNN) and joint (Social-GAN) best-of-K, one row each."""
    header = ("Model", "Minimum", *(scene_label(s) for s in scenes), "AVG")
    records: list[Record] = []
    groups = []
    for label, results in rows.items():
        group = []
        for name, (ade, fde) in (("per-agent", per_agent), ("joint", joint)):
            cells = _pair_cells(label, results, scenes, (ade, fde), records)
            group.append((label, name, *cells))
        groups.append(tuple(group))
    notes = (
        "ADE / FDE in metres. per-agent: each agent's minimum over the K samples, ADE and "
        "FDE minimised independently (upstream Social-STGCNN test.py). joint: one sample "
        "per window, the one minimising the sum over its agents (Social-GAN).",
        "Joint is never below per-agent; the gap shows how much best-of-K rewards "
        "independent per-agent sampling.",
    )
    return Table(
        key=key,
        title="Best-of-K: per-agent against joint minimum.",
        header=header,
        groups=tuple(groups),
        align=("l", "l", *("r" * (len(scenes) + 1))),
        notes=notes,
        records=tuple(records),
        wide=True,
    )


# ---------------------------------------------------------------------------- timing


@dataclass(frozen=True)
class TimingRow:
    """Per model: parameters, batch-1 latency per step (s), windows/s, train epoch (s)."""

    model: str
    params: int | None
    latency_s: Cell | float | None
    throughput: Cell | float | None = None
    train_epoch_s: Cell | float | None = None


def machine_line(machine: Mapping[str, Any]) -> str:
    """``Machine: <cpu> (<n> cores, <t> torch threads), <platform>; torch <v>``."""
    cpu = machine.get("cpu") or machine.get("device") or "unknown CPU"
    parts = []
    if machine.get("cpu_count") is not None:
        parts.append(f"{machine['cpu_count']} cores")
    if machine.get("torch_threads") is not None:
        n = machine["torch_threads"]
        parts.append(f"{n} torch thread{'' if n == 1 else 's'}")
    text = f"Machine: {cpu}" + (f" ({', '.join(parts)})" if parts else "")
    if machine.get("platform"):
        text += f", {machine['platform']}"
    torch_v = machine.get("torch_version") or machine.get("torch")
    if torch_v:
        text += f"; torch {torch_v}"
    if machine.get("python"):
        text += f"; Python {machine['python']}"
    return text + "."


def timing_table(
    rows: Sequence[TimingRow],
    *,
    machine: Mapping[str, Any],
    ratios: Sequence[tuple[str, str]] = (),
    key: str = "timing",
) -> Table:
    """Timing per model with the machine in the preamble and latency ratios in the notes.

    ``machine`` takes the keys of ``bench.provenance.machine()`` plus ``torch_version``;
    ``ratios`` lists (numerator, denominator) model names, e.g. CVAE over Social-STGCNN.
    """
    header = ("Model", "Params", "Latency ms/step", "Throughput windows/s", "Train epoch s")
    out = []
    records: list[Record] = []
    by_model = {r.model: r for r in rows}
    for r in rows:
        lat = _scaled(Cell.of(r.latency_s), 1000.0)
        thr, ep = Cell.of(r.throughput), Cell.of(r.train_epoch_s)
        out.append(
            (r.model, _params_text(r.params), fmt_cell(lat), fmt_cell(thr, 0), fmt_cell(ep, 1))
        )
        records += [
            Record(r.model, "params", "params", r.params),
            Record.of(r.model, "latency", "latency_ms", lat),
            Record.of(r.model, "throughput", "windows_per_s", thr),
            Record.of(r.model, "train_epoch", "train_epoch_s", ep),
        ]
    notes = ["Latency: one window, batch 1, after warm-up; mean ± std over repeats."]
    for num, den in ratios:
        a, b = by_model.get(num), by_model.get(den)
        ca = Cell.of(a.latency_s) if a else MISSING
        cb = Cell.of(b.latency_s) if b else MISSING
        if ca.mean is None or cb.mean is None or cb.mean <= 0:
            notes.append(f"Latency ratio {num} / {den}: not measured.")
            continue
        ratio = ca.mean / cb.mean
        records.append(Record(f"{num} / {den}", "latency", "latency_ratio", ratio))
        notes.append(f"Latency ratio {num} / {den}: {ratio:.2f}×.")
    rep = paper.TABLE2
    paper_ratio = rep["z20"].inference_s / rep["social_stgcnn"].inference_s
    notes.append(
        f"The seed paper {REPORTED_SUFFIX} gives {rep['z20'].inference_s} s (CVAE z 20) "
        f"against {rep['social_stgcnn'].inference_s} s (Social-STGCNN) per step on an "
        f"{paper.TABLE2_MACHINE}: {paper_ratio:.2f}×."
    )
    records.append(
        Record(
            "paper z20 / social_stgcnn", "latency", "latency_ratio", paper_ratio, source="reported"
        )
    )
    return Table(
        key=key,
        title="Timing per model.",
        header=header,
        groups=(tuple(out),) if out else (),
        align=("l", "r", "r", "r", "r"),
        preamble=(machine_line(machine),),
        notes=tuple(notes),
        records=tuple(records),
    )


# ---------------------------------------------------------------------------- paired bootstrap


def _signed(x: float | None) -> str:
    return "n/a" if x is None else f"{x:+.2f}"


def _diff_text(row: Mapping[str, Any]) -> str:
    if row.get("diff") is None:
        return "n/a"
    star = "*" if row.get("significant") else ""
    return f"{_signed(row['diff'])} [{_signed(row['lo'])}, {_signed(row['hi'])}]{star}"


# how a paired comparison's sides sampled (a paired document's ``sampling``): the name in
# the table's Sampling column, and the tag its records' rows end with (none for default
# sampling, so the rows cited before spread-matched pairs existed keep their names)
PAIRED_SAMPLING = {"default": "default", "spread_matched": "spread-matched"}
PAIRED_SAMPLING_TAGS = {"default": "", "spread_matched": ", spread-matched"}
PAIRED_CLAIM = "The pairs are the spec's [[paired]] comparisons."


def _sampling_cell(doc: Mapping[str, Any], scene: str) -> str:
    how = doc.get("sampling", "default")
    text = PAIRED_SAMPLING.get(how, how)
    t = doc["config"].get("temperature")
    if isinstance(t, dict):
        text += f" (T {t['a']['chosen'][scene]:g} / {t['b']['chosen'][scene]:g})"
    return text


def paired_table(
    docs: Sequence[Mapping[str, Any]],
    label: Callable[[str], str] = str,
    *,
    claim: str = PAIRED_CLAIM,
    missing: Sequence[tuple[str, ...]] = (),
    samplings: bool = False,
) -> Table:
    """Per pair, sampling, training seed and scene: A, B and A - B with its
    paired-bootstrap CI.

    ``docs`` are ``paper_jobs.run_paired_job`` documents (config + rows, ``sampling``
    "default" where absent); ``label`` maps a model name to its display name; ``claim``
    is the note that says what the pairs test; ``missing`` (a, b, sampling) are planned
    pairs without a result, shown as not yet computed (a fourth element: why, shown as
    "not computed: <why>"); ``samplings`` adds the Sampling column (with a spread-matched
    pair's temperatures, A / B). A pair of rows without training seeds (no trained row)
    shows "—" as its seed, and its records are named without one."""
    metrics = list(docs[0]["config"]["metrics"])
    level = docs[0]["config"]["level"]
    header = ["A - B", "Scene", "Seed", *(["Sampling"] if samplings else [])]
    for m in metrics:
        header += [f"{m.upper()} A", f"{m.upper()} B", f"{m.upper()} A - B [{level:.0%} CI]"]
    groups, records = [], []
    for doc in docs:
        cfg = doc["config"]
        if list(cfg["metrics"]) != metrics or cfg["level"] != level:
            raise ValueError("paired results disagree on metrics or CI level; recompute them")
        pair = f"{label(cfg['model_a'])} - {label(cfg['model_b'])}"
        tag = PAIRED_SAMPLING_TAGS[doc.get("sampling", "default")]
        by = {(r["scene"], r["metric"]): r for r in doc["rows"]}
        rows = []
        for scene in cfg["scenes"]:
            seed = cfg["train_seed"]
            cells = [pair, scene_label(scene), "—" if seed is None else str(seed)]
            if samplings:
                cells.append(_sampling_cell(doc, scene))
            row_id = f"{pair}{tag}" if seed is None else f"{pair}, seed {seed}{tag}"
            for m in metrics:
                r = by[(scene, m)]
                cells += [fmt_number(r["a"]), fmt_number(r["b"]), _diff_text(r)]
                for part in ("a", "b", "diff", "lo", "hi"):
                    records.append(Record(row_id, scene, f"{m}_{part}", r.get(part)))
            t = cfg.get("temperature")
            if isinstance(t, dict):
                for side in ("a", "b"):
                    value = t[side]["chosen"][scene]
                    records.append(Record(row_id, scene, f"temperature_{side}", value))
            rows.append(tuple(cells))
        groups.append(tuple(rows))
    if missing:
        rows = []
        for a, b, how, *why in missing:
            cells = [f"{label(a)} - {label(b)}", "—", "—"]
            cells += [PAIRED_SAMPLING.get(how, how)] if samplings else []
            said = f"not computed: {why[0]}" if why and why[0] else "not yet computed"
            # the reason once, in the first metric's A - B cell
            rows.append(tuple(cells + ["—", "—", said] + ["—", "—", "—"] * (len(metrics) - 1)))
        groups.append(tuple(rows))
    cfg = docs[0]["config"]
    notes = [
        f"Both models on the same test windows, best-of-{cfg['k']}, sampling seed "
        f"{cfg['seed']}; the CI resamples windows ({cfg['bootstrap']} paired bootstrap "
        "resamples, trajbench.protocols.stats.paired_bootstrap).",
        "Negative A - B: A has the lower error. * marks a CI that excludes 0.",
        "A and B are trained runs of the same training seed, each scene its leave-one-out "
        "checkpoint.",
    ]
    if samplings:
        notes.append(
            "Sampling: default draws each model as trained; spread-matched draws each side "
            "at the temperature (T A / B) its own spread-matched result chose for that scene "
            "and training seed on the validation split (the sampling table's choice)."
        )
    if missing:
        notes.append(
            "Not yet computed: a planned pair without a result (it needs runs of both rows of "
            "the same seed; a spread-matched pair also both rows' spread-matched results) and "
            "`trajbench paper --recompute`."
        )
    notes.append(claim)
    return Table(
        key="paired_bootstrap",
        title="Paired bootstrap: each trained model against its baseline, window by window.",
        header=tuple(header),
        groups=tuple(groups),
        align=("l", "l", "r", *(["l"] if samplings else []), *("r" * (3 * len(metrics)))),
        notes=tuple(notes),
        records=tuple(records),
        wide=True,
    )


# ---------------------------------------------------------------------------- sampling


@dataclass(frozen=True)
class SamplingRow:
    """One model under the three samplings: its default results, its spread-matched ones
    (``config["temperature"]`` records the choice) and its QMC ones."""

    label: str
    default: Sequence[EvalResult]
    spread: Sequence[EvalResult]
    qmc: Sequence[EvalResult]


# (metric, header, digits): the scene averages beside ADE / FDE
SAMPLING_PROB = (("nll", "NLL AVG", 2), ("kde_nll", "KDE-NLL AVG", 2), ("ece", "ECE AVG", 3))


def _chosen(result: EvalResult) -> Mapping[str, Any]:
    t = result.config.get("temperature") if isinstance(result.config, Mapping) else None
    return t.get("chosen", {}) if isinstance(t, Mapping) else {}


def _temperature_text(values: Sequence[float]) -> str:
    """``×2`` when every result chose the same; else each, in result order."""
    if not values:
        return "—"
    if len(set(values)) == 1:
        return f"×{values[0]:g}"
    return " / ".join(f"×{v:g}" for v in values)


def _grid_text(results: Sequence[EvalResult]) -> str:
    protocols = {
        (tuple(t.get("grid") or ()), t.get("criterion"), t.get("selected_on"), t.get("extended"))
        for r in results
        if isinstance(t := r.config.get("temperature"), Mapping)
    }
    parts = []
    for grid, criterion, split, extended in sorted(protocols, key=str):
        grid_text = ", ".join(f"{g:g}" for g in grid)
        grown = " (grown past an end while the choice sat there)" if extended else ""
        parts.append(f"{{{grid_text}}}{grown} by {split} {criterion}")
    return "; ".join(parts) or "none recorded"


def _edge_choices(results: Sequence[EvalResult]) -> tuple[int, int] | None:
    """(choices at the smallest or largest temperature of their grid, all choices)."""
    at_edge = total = 0
    for r in results:
        t = r.config.get("temperature")
        t = t if isinstance(t, Mapping) else {}
        searched = t.get("searched") if isinstance(t.get("searched"), Mapping) else {}
        for scene, v in _chosen(r).items():
            # an extended grid records, per scene, the points it actually searched
            grid = [float(g) for g in (searched.get(scene) or t.get("grid") or [])]
            total += 1
            at_edge += bool(grid) and float(v) in (min(grid), max(grid)) and len(grid) > 1
    return (at_edge, total) if at_edge else None


def sampling_table(
    rows: Sequence[SamplingRow],
    *,
    scenes: Sequence[str] = SCENES,
    metrics: tuple[str, str] = ("ade", "fde"),
    key: str = "sampling",
) -> Table:
    """Each model under default, spread-matched and QMC sampling: ADE / FDE per scene and
    AVG, the calibration averages, and the temperature each scene's checkpoint chose."""
    header = (
        "Model",
        "Sampling",
        *(scene_label(s) for s in scenes),
        "AVG",
        *(h for _, h, _ in SAMPLING_PROB),
    )
    records: list[Record] = []
    groups = []
    for row in rows:
        lines = []
        variants = (("default", row.default), ("spread-matched", row.spread), ("QMC", row.qmc))
        for name, results in variants:
            where = f"{row.label} [{name}]"
            cells = _pair_cells(where, results, scenes, metrics, records)
            prob = []
            for metric, _, digits in SAMPLING_PROB:
                cell = average(results, scenes, metric)
                records.append(Record.of(where, AVG, metric, cell))
                prob.append(fmt_cell(cell, digits))
            lines.append((row.label if not lines else "", name, *cells, *prob))
        temps = []
        for s in scenes:
            values = [float(v) for r in row.spread if (v := _chosen(r).get(s)) is not None]
            temps.append(_temperature_text(values))
            for v in values:
                records.append(Record(f"{row.label} [spread-matched]", s, "temperature", v))
        lines.append(("", "temperature (val)", *temps, "", *("" for _ in SAMPLING_PROB)))
        groups.append(tuple(lines))
    spread = [r for row in rows for r in row.spread]
    notes = [
        "Cells: ADE / FDE in metres, best-of-K (K as in each result, 20 by default), lower "
        "is better; ± as in Table I. NLL, KDE-NLL (nats) and ECE: mean over the scenes, at "
        "the row's sampling; — where not evaluated, n/a where undefined for the model.",
        "default: the model as trained, i.i.d. normals. spread-matched: the sampling "
        "temperature (σ × t for Social-STGCNN, the prior's std × t for the CVAEs, the "
        "heading noise × t for the sampled constant velocity) chosen per checkpoint and "
        f"scene from the grid {_grid_text(spread)}, on the validation split only; the test "
        "split is read once, at the chosen temperature. QMC: temperature 1, normals from a "
        "scrambled Sobol sequence per window (through the normal inverse CDF).",
        "temperature (val): the chosen t per scene; one per training seed, in seed order, "
        "where they differ.",
    ]
    edge = _edge_choices(spread)
    if edge:
        notes.append(
            f"{edge[0]} of {edge[1]} choices are at an end of the grid, where the validation "
            "criterion was still improving: a wider grid could move those rows further."
        )
    return Table(
        key=key,
        title="Each model under default, spread-matched and QMC sampling (ETH/UCY test).",
        header=header,
        groups=tuple(groups),
        align=("l", "l", *("r" * (len(header) - 2))),
        notes=tuple(notes),
        records=tuple(records),
        wide=True,
    )
