"""Render the tables and the README of ``reports/`` from stored results (no evaluation).

Inputs, under the reports folder: ``results/{eth_ucy,robot}/*.json`` (``EvalResult``),
``results/latent/*.json`` (latent diagnostics), ``timing/timing.json`` and the
checkpoints in ``runs/`` (only their model configs: parameter counts, Table III).
Outputs, under the output folder (the reports folder by default): ``tables/<key>.{md,tex,
csv,json}`` through ``trajbench.reports.tables``, ``README.md``, ``provenance.md``.
Everything is a function of those inputs: the same inputs give the same bytes.

Rows. Results are grouped into rows by what produced them: the official checkpoints,
a trained model (every training seed of it together, so cells are mean ± std over
seeds), a baseline without weights, or anything else (by model and weights). A missing
input gives a note in the table and in the README, never a crash.
"""

from __future__ import annotations

import json
import math
import statistics
from collections.abc import Callable, Mapping, Sequence
from dataclasses import dataclass, field, replace
from pathlib import Path
from typing import Any

from trajbench.atomic import atomic_write_text
from trajbench.bench.timing import load_timing, render_timing
from trajbench.bench.weights import OFFICIAL
from trajbench.cli.list_cmd import parameter_count
from trajbench.datasets.cache import file_sha256
from trajbench.models.registry import create_model
from trajbench.paper.paper_jobs import (
    LATENT_MODELS,
    QMC,
    SAMPLING_BASELINES,
    SAMPLING_MODELS,
    SPREAD,
    TRAINED_MODELS,
    Expected,
    Run,
    expected_results,
    find_runs,
    train_seed_of,
)
from trajbench.paper.spec_jobs import (
    RowInfo,
    builtin_labels,
    keeps_builtin,
    own_run_folders,
    row_infos,
)
from trajbench.protocols.results import EvalResult
from trajbench.reports import paper_numbers, tables
from trajbench.reports.cells import UNDEFINED, Cell, default_row_label, fmt_cell
from trajbench.reports.provenance import (
    data_digest,
    machine_text,
    results_provenance_markdown,
    short_commit,
)
from trajbench.reports.render import Record, Table, table_files, to_markdown

MODEL_LABELS: Mapping[str, str] = {
    "social_stgcnn": "Social-STGCNN",
    "cvae_stgcnn.z10": "CVAE z_len=10",
    "cvae_stgcnn.z20": "CVAE z_len=20",
    "cvae_stgcnn.z30": "CVAE z_len=30",
    "spp_cvae": "SPP-CVAE (ablation)",
    # issue 18's variants (trajbench.models.cvae_variants)
    **{f"cvae_stgcnn_klbal.z{z}": f"CVAE z_len={z}, KL-balanced" for z in (10, 20, 30)},
    **{f"cvae_stgcnn.z{z}.refit_prior": f"CVAE z_len={z}, prior refitted" for z in (10, 20, 30)},
    "spp_cvae.kl_agent": "SPP-CVAE, KL per agent",
    "spp_cvae.bounded_logvar": "SPP-CVAE, bounded log-variance",
    "constant_velocity": "Constant velocity",
    "constant_velocity_sampled": "Constant velocity, sampled heading (25 deg)",
}
BASELINES = ("constant_velocity", "constant_velocity_sampled")
# "spec": a benchmark spec's own row (paper.spec_jobs), labelled and placed by the spec
KINDS = ("official", "trained", "baseline", "spec", "other")
ROBOT_SCENARIOS = ("S2-S4", "S2", "S3", "S4", "S1")
ROBOT_LABELS = {
    "S2-S4": "S2-S4 (all robot runs)",
    "S2": "S2 (wheelchair)",
    "S3": "S3 (wheelchair)",
    "S4": "S4 (Pepper robot)",
    "S1": "S1 (no robot, control)",
}
CVAE = "cvae_stgcnn.z20"
TABLE_ORDER = (
    "table1_compare",
    "table2_latent",
    "table3_encoders",
    "robot",
    "probabilistic",
    "paired_bootstrap",
    "best_of_k",
    "sampling",
    "latent_diagnostics",
    "latent_scenes",
)


# ---------------------------------------------------------------------------- inputs


@dataclass
class Row:
    """One table row: every result of one model and kind of weights."""

    kind: str
    model: str
    label: str
    results: list[EvalResult]
    tables: tuple[str, ...] | None = None  # a spec's own row: the tables it enters
    order: int = 0  # a spec's own row: its place in the spec

    def enters(self, table: str) -> bool:
        return self.tables is None or table in self.tables

    @property
    def train_seeds(self) -> list[int]:
        return sorted({s for r in self.results if (s := train_seed_of(r)) is not None})


def model_label(model: str) -> str:
    """The paper's name of a model, else its ``ModelMeta.description``, else its name."""
    if model in MODEL_LABELS:
        return MODEL_LABELS[model]
    try:
        return create_model(model).meta.description or model
    except (KeyError, ValueError, TypeError):
        return model


def result_kind(result: EvalResult) -> str:
    if result.weights == OFFICIAL:
        return "official"
    if result.weights in ("", "None", "none"):
        return "baseline"
    return "trained" if train_seed_of(result) is not None else "other"


def _row_label(
    kind: str, model: str, results: Sequence[EvalResult], given: str | None = None
) -> str:
    """``given``: a spec's label of the row (the official row's whole label)."""
    if kind == "official":
        label = given or f"{model_label(model)}, official checkpoints"
    elif kind == "trained":
        label = f"{given or model_label(model)}, trained ({_seed_count(results)})"
    elif kind == "baseline":
        label = given or model_label(model)
    else:
        label = default_row_label(results[0])
    return label + vintage(results)


def vintage(results: Sequence[EvalResult]) -> str:
    """A mark for rows made before the current data pipeline or evaluation protocol:
    checkpoints trained on older model inputs, or results evaluated by older code. Empty
    for a current row."""
    from trajbench.paper.paper_jobs import CURRENT_VERSIONS, versions

    marks = []
    trained = [v for r in results if (v := _trained_pipeline(r)) is not None]
    if trained and min(trained) < CURRENT_VERSIONS["data_pipeline"]:
        marks.append(f"trained on data pipeline {min(trained)}")
    made = [versions(r.provenance) for r in results if r.provenance]  # {}: made by hand
    if any(m["data_pipeline"] < CURRENT_VERSIONS["data_pipeline"] for m in made) or any(
        m["eval_protocol"] < CURRENT_VERSIONS["eval_protocol"] for m in made
    ):
        marks.append("evaluated by older code")
    return f" [{'; '.join(marks)}]" if marks else ""


def _trained_pipeline(result: EvalResult) -> int | None:
    """The oldest data pipeline the result's checkpoints were trained on (their meta.json;
    a checkpoint without the field predates it: 1), or None where none can be read."""
    from trajbench.paper.paper_jobs import versions

    found = []
    for sc in result.scenes:
        weights = (sc.extra or {}).get("weights")
        if not isinstance(weights, str) or weights == OFFICIAL:
            continue
        path = Path(weights)
        for meta in (path / "meta.json", path.parent / "meta.json"):
            try:
                with open(meta, encoding="utf-8") as f:
                    doc = json.load(f)
            except (OSError, ValueError):
                continue
            if isinstance(doc, dict) and "provenance" in doc:
                found.append(versions(doc.get("provenance"))["data_pipeline"])
            break
    return min(found) if found else None


def _seeds_per_scene(results: Sequence[EvalResult]) -> dict[str, set]:
    per_scene: dict[str, set] = {}
    for r in results:
        for sc in r.scenes:
            per_scene.setdefault(sc.scene, set()).add(train_seed_of(r))
    return per_scene


def _seed_range(results: Sequence[EvalResult]) -> tuple[int, int]:
    """Fewest and most training seeds any scene of these results has."""
    counts = [len(v) for v in _seeds_per_scene(results).values()] or [0]
    return min(counts), max(counts)


def _uneven_seeds_note(row: Row) -> str:
    """The scenes of a trained row with fewer training seeds than its others, and their seeds."""
    per_scene = _seeds_per_scene(row.results)
    most = max(len(v) for v in per_scene.values())
    short = [
        f"{scene.upper()} seed{'s' if len(v) > 1 else ''} "
        + ", ".join(str(s) for s in sorted(v, key=lambda s: (s is None, s)))
        for scene, v in per_scene.items()
        if len(v) < most
    ]
    missing = "the missing seeds diverged or are not trained yet"
    return f"{row.label}: only {'; '.join(short)} ({missing})."


def _seed_count(results: Sequence[EvalResult]) -> str:
    """ "2 seeds", or "1–2 seeds" while some scenes have fewer training seeds than others."""
    lo, hi = _seed_range(results)
    return f"{hi} seed{'s' if hi != 1 else ''}" if lo == hi else f"{lo}–{hi} seeds"


def _row_order(row: Row) -> tuple:
    kind = KINDS.index(row.kind)
    if row.kind == "spec":
        return (kind, row.order, row.label)
    if row.kind == "trained" and row.model in TRAINED_MODELS:
        return (kind, TRAINED_MODELS.index(row.model), row.label)
    if row.kind == "baseline" and row.model in BASELINES:
        return (kind, BASELINES.index(row.model), row.label)
    return (kind, len(TRAINED_MODELS), row.label)


def _job_name(result: EvalResult) -> str | None:
    job = result.config.get("paper_job") if isinstance(result.config, dict) else None
    return job.get("name") if isinstance(job, dict) else None


def build_rows(
    results: Sequence[EvalResult],
    own: Mapping[str, RowInfo] | None = None,
    labels: Mapping[tuple[str, str], str] | None = None,
) -> list[Row]:
    """Results grouped into rows, in table order (official, trained, baselines, a spec's
    own rows, other). ``own``: job name -> how a spec's own row shows; ``labels``: (kind,
    model) -> a spec's label of a paper row (``spec_jobs``)."""
    own, labels = own or {}, labels or {}
    groups: dict[tuple[str, str], list[EvalResult]] = {}
    for r in results:
        info = own.get(_job_name(r) or "")
        if info is not None:
            groups.setdefault(("spec", info.name), []).append(r)
            continue
        kind = result_kind(r)
        ident = r.model if kind != "other" else default_row_label(r)
        groups.setdefault((kind, ident), []).append(r)
    rows = []
    for (k, _), rs in groups.items():
        if k == "spec":
            info = own[_job_name(rs[0]) or ""]
            label = f"{info.label}, trained ({_seed_count(rs)})" if info.trained else info.label
            rows.append(Row(k, rs[0].model, label, rs, info.tables, info.order))
        else:
            label = _row_label(k, rs[0].model, rs, labels.get((k, rs[0].model)))
            rows.append(Row(k, rs[0].model, label, rs))
    return sorted(rows, key=_row_order)


class ResultError(ValueError):
    """A planned result that cannot be read or holds what its job cannot have written."""


# Metrics whose range is known; any other metric value need only be a finite number.
_NONNEGATIVE = ("ade", "fde", "ade_joint", "fde_joint", "amd", "amv", "apd", "fpd")
_FRACTIONS = ("collision", "miss_rate", "ece", "kde_degenerate")
METRIC_RANGES: Mapping[str, tuple[float, float]] = {
    **{m: (0.0, math.inf) for m in _NONNEGATIVE},
    **{m: (0.0, 1.0) for m in _FRACTIONS},
}
_FIX = "fix or delete it, or run `trajbench paper --recompute` to evaluate it again"


def _range_text(lo: float, hi: float) -> str:
    if math.isinf(lo) and math.isinf(hi):
        return "a finite number or null"
    if math.isinf(hi):
        return f"a number >= {lo:g} or null"
    return f"a number in [{lo:g}, {hi:g}] or null"


def _check_number(path: Path, where: str, value: Any, lo: float, hi: float) -> None:
    ok = value is None or (
        isinstance(value, (int, float))
        and not isinstance(value, bool)
        and math.isfinite(value)
        and lo <= value <= hi
    )
    if not ok:
        raise ResultError(f"{path}: {where} is {value!r}; expected {_range_text(lo, hi)}")


def _read_doc(path: Path) -> dict[str, Any]:
    try:
        doc = json.loads(path.read_bytes().decode("utf-8"))
    except (OSError, UnicodeDecodeError, json.JSONDecodeError) as e:
        raise ResultError(f"{path}: unreadable result ({e}); {_FIX}") from None
    if not isinstance(doc, dict):
        raise ResultError(
            f"{path}: holds a JSON {type(doc).__name__}; expected a result object; {_FIX}"
        )
    return doc


def check_result(path: Path, result: EvalResult, protocol: str, name: str, exp: Expected) -> None:
    """Reject a result its job cannot have written: other protocol, model, job, seed, or a
    metric value outside its range."""
    job = result.config.get("paper_job") if isinstance(result.config, dict) else None
    made_by = job.get("name") if isinstance(job, dict) else None
    wrong = [
        (f"protocol {result.protocol!r}", repr(protocol)) if result.protocol != protocol else None,
        (f"model {result.model!r}", repr(exp.model)) if result.model != exp.model else None,
        (f"made by job {made_by!r}", repr(name)) if made_by not in (None, name) else None,
    ]
    if exp.train_seed is not None and train_seed_of(result) != exp.train_seed:
        wrong.append((f"training seed {train_seed_of(result)}", str(exp.train_seed)))
    for got, want in filter(None, wrong):
        raise ResultError(f"{path}: {got}; expected {want} for job {name}")
    for scene in result.scenes:
        if not isinstance(scene.metrics, dict) or not isinstance(scene.metrics_std, dict):
            raise ResultError(f"{path}: {scene.scene}: metrics are not a JSON object")
        for metric, value in scene.metrics.items():
            lo, hi = METRIC_RANGES.get(metric, (-math.inf, math.inf))
            _check_number(path, f"{scene.scene} {metric}", value, lo, hi)
        for metric, value in scene.metrics_std.items():
            _check_number(path, f"{scene.scene} {metric} std", value, 0.0, math.inf)
        _check_number(path, f"{scene.scene} num_windows", scene.num_windows, 0, math.inf)


def load_result(path: Path, protocol: str, name: str, exp: Expected) -> EvalResult:
    """The planned result of job ``name``, or a ``ResultError`` naming ``path``."""
    doc = _read_doc(path)
    try:
        result = EvalResult.from_dict(doc)
    except (ValueError, KeyError, TypeError, AttributeError) as e:
        raise ResultError(f"{path}: not a result ({type(e).__name__}: {e}); {_FIX}") from None
    if not isinstance(result.scenes, list) or not isinstance(result.config, dict):
        raise ResultError(f"{path}: not a result (scenes or config malformed); {_FIX}")
    check_result(path, result, protocol, name, exp)
    return result


def _planned_paths(folder: Path, expected: Mapping[str, Expected], unplanned: list[Path]):
    """(name, path, expected) of each planned file present, by file name; other ``*.json``
    files go to ``unplanned``."""
    files = sorted(folder.glob("*.json")) if folder.is_dir() else []
    unplanned += [p for p in files if p.stem not in expected]
    for name in sorted(expected, key=lambda n: f"{n}.json"):
        path = folder / f"{name}.json"
        if path.exists() or path.is_symlink():
            yield name, path, expected[name]


def load_results(
    folder: Path,
    expected: Mapping[str, Expected],
    unplanned: list[Path],
    protocol: str | None = None,
) -> list[EvalResult]:
    """The planned ``EvalResult`` files in ``folder`` (a missing one: no row, its table says
    so); an unreadable or impossible one raises ``ResultError``. Their protocol is the
    folder's name unless given (the sampling folders hold ETH/UCY results)."""
    protocol = protocol or folder.name
    return [
        load_result(p, protocol, n, e) for n, p, e in _planned_paths(folder, expected, unplanned)
    ]


def _doc_error(path: Path, what: str, exp_text: str) -> ResultError:
    return ResultError(f"{path}: {what}; expected {exp_text}; {_FIX}")


def load_latent(
    folder: Path, expected: Mapping[str, Expected], unplanned: list[Path]
) -> list[dict[str, Any]]:
    """Planned latent diagnostics documents (``paper_jobs.run_latent_job``)."""
    out = []
    for name, path, exp in _planned_paths(folder, expected, unplanned):
        doc = _read_doc(path)
        cfg, diag = doc.get("config"), doc.get("diagnostics")
        if not isinstance(cfg, dict) or not isinstance(diag, dict) or "kl_per_unit" not in diag:
            raise _doc_error(path, "no config or diagnostics", "latent diagnostics")
        got = (cfg.get("model"), cfg.get("train_seed"), latent_scene(doc))
        if got != (exp.model, exp.train_seed, exp.scene):
            want = f"model {exp.model}, seed {exp.train_seed}, scene {exp.scene} (job {name})"
            raise _doc_error(path, f"model {got[0]}, seed {got[1]}, scene {got[2]}", want)
        out.append(doc)
    return out


def load_paired(
    folder: Path, expected: Mapping[str, Expected], unplanned: list[Path]
) -> list[dict[str, Any]]:
    """Planned paired-bootstrap documents (``paper_jobs.run_paired_job``)."""
    out = []
    for name, path, exp in _planned_paths(folder, expected, unplanned):
        doc = _read_doc(path)
        cfg = doc.get("config")
        keys = {"model_a", "model_b", "train_seed", "scenes", "metrics"}
        if (
            not isinstance(cfg, dict)
            or not keys <= set(cfg)
            or not isinstance(doc.get("rows"), list)
        ):
            raise _doc_error(path, "no config or rows", f"a paired result with {sorted(keys)}")
        got = (cfg["model_a"], cfg["model_b"], cfg["train_seed"])
        if got != (exp.model, exp.model_b, exp.train_seed):
            want = f"{exp.model} vs {exp.model_b}, seed {exp.train_seed} (job {name})"
            raise _doc_error(path, f"{got[0]} vs {got[1]}, seed {got[2]}", want)
        out.append(doc)
    return out


def load_sampling(
    folder: Path, expected: Mapping[str, Expected], unplanned: list[Path]
) -> list[EvalResult]:
    """The planned results of a sampling folder (``SPREAD`` or ``QMC``): ETH/UCY results
    that must record the spread-matched choice, or the QMC sampler."""
    results = load_results(folder, expected, unplanned, protocol="eth_ucy")
    for r in results:
        name = (r.config.get("paper_job") or {}).get("name")
        temperature = r.config.get("temperature")
        if folder.name == SPREAD and not (
            isinstance(temperature, dict) and isinstance(temperature.get("chosen"), dict)
        ):
            raise ResultError(
                f"{folder / f'{name}.json'}: no config.temperature.chosen; expected a "
                f"spread-matched result (`trajbench spread-match`); {_FIX}"
            )
        if folder.name == QMC and (r.config.get("sampler") != "qmc" or temperature):
            raise ResultError(
                f"{folder / f'{name}.json'}: sampler {r.config.get('sampler')!r}; expected "
                f"'qmc' at temperature 1 (`trajbench eval --sampler qmc`); {_FIX}"
            )
    return results


@dataclass
class Inputs:
    """Everything the report is made from."""

    reports: Path
    eth: list[Row]
    robot: list[Row]
    latent: list[dict[str, Any]]
    timing: dict[str, Any] | None
    runs: list[Run]
    paired: list[dict[str, Any]] = field(default_factory=list)
    notes: list[str] = field(default_factory=list)
    unplanned: list[Path] = field(default_factory=list)
    spec: Any = None  # the BenchmarkSpec of the rows (None: the paper's)
    spread: list[Row] = field(default_factory=list)  # results/spread_matched
    qmc: list[Row] = field(default_factory=list)  # results/qmc

    @property
    def all_results(self) -> list[EvalResult]:
        return [r for row in (*self.eth, *self.robot) for r in row.results]

    def eth_row(self, kind: str, model: str) -> Row | None:
        return next((r for r in self.eth if r.kind == kind and r.model == model), None)


def read_inputs(reports: Path, *, unfinished: bool = False, spec: Any = None) -> Inputs:
    """What the report is made from: only the result files the plan names
    (``paper_jobs.expected_results``; ``unfinished`` as in ``paper --unfinished``;
    ``spec``: a ``BenchmarkSpec``'s rows, None: the paper's); every other file is listed
    in ``unplanned``."""
    notes: list[str] = []
    unplanned: list[Path] = []
    expected = expected_results(reports, unfinished=unfinished, spec=spec)
    own = row_infos(spec, reports, unfinished=unfinished)
    labels = builtin_labels(spec)
    results = reports / "results"
    eth = build_rows(load_results(results / "eth_ucy", expected["eth_ucy"], unplanned), own, labels)
    robot = build_rows(load_results(results / "robot", expected["robot"], unplanned), own, labels)
    latent = load_latent(results / "latent", expected["latent"], unplanned)
    timing = load_timing(reports / "timing" / "timing.json")
    paired = load_paired(results / "paired", expected["paired"], unplanned)
    spread = build_rows(load_sampling(results / SPREAD, expected[SPREAD], unplanned))
    qmc = build_rows(load_sampling(results / QMC, expected[QMC], unplanned))
    for path in unplanned:
        notes.append(
            f"unplanned result {path.relative_to(reports).as_posix()} is not used: no job "
            "of the plan writes it (a copy, an ad-hoc `eval --output`, or an unfinished run)"
        )
    for path in sorted((reports / "runs").glob("*/*/seed*/diverged.json")):
        run = "/".join(path.parent.parts[-3:])
        try:
            with open(path) as f:
                epoch = json.load(f)["epoch"]
            notes.append(
                f"run {run} diverged at epoch {epoch} (non-finite training loss with the "
                "paper's config) and is not evaluated"
            )
        except (OSError, KeyError, TypeError, json.JSONDecodeError) as e:
            notes.append(f"skipped unreadable divergence record of {run}: {e}")
    for path in sorted((reports / "results" / "failed").glob("*.json")):
        try:
            with open(path) as f:
                doc = json.load(f)
            notes.append(f"evaluation {doc['protocol']}/{doc['job']} failed: {doc['error']}")
        except (OSError, KeyError, TypeError, json.JSONDecodeError) as e:
            notes.append(f"skipped unreadable failure record {path.name}: {e}")
    runs = find_runs(reports, exclude=own_run_folders(spec))
    return Inputs(
        reports, eth, robot, latent, timing, runs, paired, notes, unplanned, spec, spread, qmc
    )


# ---------------------------------------------------------------------------- tables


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


def _with_notes(table: Table, notes: Sequence[str]) -> Table:
    return replace(table, notes=(*table.notes, *notes)) if notes else table


def _missing_trained_note(rows: Sequence[Row], models: Sequence[str]) -> list[str]:
    have = {r.model for r in rows if r.kind == "trained"}
    missing = [model_label(m) for m in models if m not in have]
    if not missing:
        return []
    return [
        "No trained runs evaluated yet for "
        + ", ".join(missing)
        + " (reports/runs, filled by the training campaign; then `trajbench paper --recompute`)."
    ]


def table1(inp: Inputs) -> Table:
    rows = {r.label: r.results for r in inp.eth if r.enters("table1_compare")}
    kept = [m for m in TRAINED_MODELS if keeps_builtin(inp.spec, m)]
    notes = _missing_trained_note(inp.eth, kept)
    official = keeps_builtin(inp.spec, "social_stgcnn.official")
    if official and inp.eth_row("official", "social_stgcnn") is None:
        notes.append("No result of the official Social-STGCNN checkpoints yet.")
    trained = [r for r in inp.eth if r.kind == "trained"]
    if trained:
        notes.append(
            "Trained rows: mean ± sample std over training seeds (one sampling seed each); "
            "the official row: ± over its sampling seeds."
        )
    uneven = [r for r in trained if len(set(_seed_range(r.results))) > 1]
    if uneven:
        notes.append(
            "A row marked 'a–b seeds' has fewer training seeds on some scenes; "
            "its cells without ± come from one training seed."
        )
        notes.extend(_uneven_seeds_note(r) for r in uneven)
    return _with_notes(tables.comparison_table(rows), notes)


def _params(model: str, overrides: Mapping[str, Any] | None = None) -> int | None:
    try:
        return parameter_count(create_model(model, **dict(overrides or {})))
    except (KeyError, ValueError, TypeError):
        return None


def _run_overrides(inp: Inputs, model: str) -> dict[str, Any]:
    run = next((r for r in inp.runs if r.model == model), None)
    return run.overrides() if run is not None else {}


def _latency(inp: Inputs, model: str) -> Cell | None:
    row = (inp.timing or {}).get("models", {}).get(model)
    if not row or not row.get("latency_s"):
        return None
    lat = row["latency_s"]
    return Cell(lat["mean"], lat["std"], lat["n"])


def table2(inp: Inputs) -> Table:
    spec = [
        ("official", "social_stgcnn", "social_stgcnn"),
        ("trained", "social_stgcnn", None),
        ("trained", "cvae_stgcnn.z10", "z10"),
        ("trained", CVAE, "z20"),
        ("trained", "cvae_stgcnn.z30", "z30"),
    ]
    rows = []
    for kind, model, reported in spec:
        row = inp.eth_row(kind, model)
        label = (
            row.label
            if row
            else (
                f"{model_label(model)}, official checkpoints"
                if kind == "official"
                else f"{model_label(model)}, trained"
            )
        )
        rows.append(
            tables.LatentRow(
                label,
                row.results if row else [],
                _params(model, _run_overrides(inp, model) if kind == "trained" else None),
                _latency(inp, model),
                reported,
            )
        )
    notes = _missing_trained_note(
        inp.eth, ("social_stgcnn", "cvae_stgcnn.z10", CVAE, "cvae_stgcnn.z30")
    )
    if inp.timing is None:
        machine = "no machine yet"
        notes.append(
            "No reports/timing/timing.json: inference times are not measured yet "
            "(`trajbench paper --recompute --only timing`)."
        )
    else:
        machine = machine_text(inp.timing.get("machine"))
    return _with_notes(tables.latent_table(rows, machine=machine), notes)


def table3(inp: Inputs) -> Table:
    model = create_model(CVAE, **_run_overrides(inp, CVAE))
    summary = getattr(model, "encoder_summary", None)
    if not callable(summary):
        return placeholder_table(
            "table3_encoders",
            "Table III. Prior and recognition networks of the CVAE.",
            f"{CVAE} has no encoder_summary() method yet; Table III is generated from it, "
            "never typed by hand",
        )
    return tables.encoder_table(summary(), model=CVAE)


def robot(inp: Inputs) -> Table:
    title = "Robot set: pretrained models on pedestrians around a robot."
    if not inp.robot:
        return placeholder_table(
            "robot", title, "no robot-protocol results in reports/results/robot yet"
        )
    reported = {}
    for row in inp.robot:
        if row.kind == "official" and row.model == "social_stgcnn":
            reported[row.label] = "Social-STGCNN"
        if row.kind == "trained" and row.model == CVAE:
            reported[row.label] = "CVAE"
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
    return _with_notes(table, notes)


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
    return _with_notes(tables.probabilistic_table(rows, scenes=scenes), notes)


def best_of_k(inp: Inputs) -> Table:
    rows = {r.label: r.results for r in inp.eth if r.enters("table1_compare")}
    if not rows:
        return placeholder_table(
            "best_of_k", "Best-of-K: per-agent against joint minimum.", "no ETH/UCY results yet"
        )
    return tables.best_of_k_table(rows)


def _with_seeds(results: Sequence[EvalResult], seeds: set) -> list[EvalResult]:
    return [r for r in results if train_seed_of(r) in seeds]


def sampling(inp: Inputs) -> Table:
    """Each row of ``SAMPLING_MODELS`` / ``SAMPLING_BASELINES`` / the official checkpoints
    that has a spread-matched or QMC result, beside its default results."""
    title = "Each model under default, spread-matched and QMC sampling (ETH/UCY test)."
    keys = [("official", "social_stgcnn")]
    keys += [("trained", m) for m in SAMPLING_MODELS]
    keys += [("baseline", m) for m in SAMPLING_BASELINES]

    def find(rows: Sequence[Row], kind: str, model: str) -> Row | None:
        return next((r for r in rows if r.kind == kind and r.model == model), None)

    rows, notes = [], []
    for kind, model in keys:
        spread, qmc = find(inp.spread, kind, model), find(inp.qmc, kind, model)
        if spread is None and qmc is None:
            continue
        default = find(inp.eth, kind, model)
        default_results = default.results if default else []
        label = (spread or qmc).label
        if kind == "trained":
            # the same training seeds in every column, so the columns compare like with like
            seeds = {train_seed_of(r) for row in (spread, qmc) if row for r in row.results}
            default_results = _with_seeds(default_results, seeds)
            shown = ", ".join(str(s) for s in sorted(seeds))
            label = f"{model_label(model)}, trained (seed{'s' if len(seeds) > 1 else ''} {shown})"
            for name, row in (("spread-matched", spread), ("QMC", qmc)):
                have = {train_seed_of(r) for r in row.results} if row else set()
                if have != seeds:
                    got = ", ".join(str(s) for s in sorted(have)) or "none"
                    notes.append(f"{label}: {name} has training seeds {got} only.")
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
    return _with_notes(tables.sampling_table(rows, scenes=scenes), notes)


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


def latent_scene(doc: Mapping[str, Any]) -> str:
    return str(doc["config"].get("scene", "eth"))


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


def latent_groups(
    docs: Sequence[Mapping[str, Any]], scene: str = "eth"
) -> dict[str, list[Mapping[str, Any]]]:
    """``scene``'s latent documents by model, in table order (seeds sorted)."""
    by_model: dict[str, list[Mapping[str, Any]]] = {}
    for d in sorted(docs, key=lambda d: (d["config"]["model"], d["config"].get("train_seed", 0))):
        if latent_scene(d) == scene:
            by_model.setdefault(d["config"]["model"], []).append(d)
    order = [m for m in LATENT_MODELS if m in by_model] + sorted(set(by_model) - set(LATENT_MODELS))
    return {m: by_model[m] for m in order}


def latent_table(inp: Inputs) -> Table:
    title = "Latent diagnostics of the CVAEs and the SPP ablation (ETH checkpoints, ETH val)."
    groups = latent_groups(inp.latent)
    if not groups:
        return placeholder_table(
            "latent_diagnostics",
            title,
            "no latent diagnostics yet: they need trained CVAE / SPP checkpoints on ETH "
            "(reports/runs) and `trajbench paper --recompute`",
        )
    header = ("Model", "Seeds", "Units", *(c[1] for c in _LATENT_COLUMNS))
    rows, records = [], []
    for model, docs in groups.items():
        diags = [d["diagnostics"] for d in docs]
        label = model_label(model)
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
    models = [m for m in LATENT_MODELS if any(
        d["config"]["model"] == m and latent_scene(d) != "eth" for d in inp.latent)]  # fmt: skip
    if not models:
        return placeholder_table(
            "latent_scenes",
            title,
            "no latent diagnostics beyond ETH yet: they need trained CVAE / SPP checkpoints "
            "on other scenes (reports/runs) and `trajbench paper --recompute`",
        )
    header = ("Model", "Scene", "Seeds", "Units", *(c[1] for c in _LATENT_SCENE_COLUMNS))
    by_scene = {scene: latent_groups(inp.latent, scene) for scene in paper_numbers.SCENES}
    groups, records = [], []
    for model in models:
        label = model_label(model)
        rows = []
        for scene, by_model in by_scene.items():
            docs = by_model.get(model)
            if not docs:
                continue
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


def paired(inp: Inputs) -> Table:
    if not inp.paired:
        return placeholder_table(
            "paired_bootstrap",
            "Paired bootstrap: each trained model against its baseline, window by window.",
            "no paired results yet: they need a trained CVAE z20 or SPP-CVAE run and a "
            "Social-STGCNN run of the same seed (reports/runs) and `trajbench paper --recompute`",
        )
    return tables.paired_table(inp.paired, label=model_label)


BUILDERS: Mapping[str, Callable[[Inputs], Table]] = {
    "table1_compare": table1,
    "table2_latent": table2,
    "table3_encoders": table3,
    "robot": robot,
    "probabilistic": probabilistic,
    "paired_bootstrap": paired,
    "best_of_k": best_of_k,
    "sampling": sampling,
    "latent_diagnostics": latent_table,
    "latent_scenes": latent_scenes_table,
}


def build_tables(inp: Inputs) -> list[Table]:
    return [BUILDERS[key](inp) for key in TABLE_ORDER]


def write_tables(built: Sequence[Table], out: Path) -> list[Path]:
    """Every table in its four formats under ``out/tables``, atomically."""
    paths = []
    for table in built:
        for name, text in table_files(table).items():
            path = out / "tables" / name
            atomic_write_text(path, text)
            paths.append(path)
    return paths


def write_timing(inp: Inputs, out: Path) -> list[Path]:
    """Re-render ``timing/*.md|tex`` from every ``timing/*.json`` measurement there."""
    paths = []
    for path in sorted((inp.reports / "timing").glob("timing*.json")):
        doc = load_timing(path)
        if doc and "models" in doc:
            paths += render_timing(doc, out / "timing", path.stem)
    return paths


# ---------------------------------------------------------------------------- README


@dataclass(frozen=True)
class FigureEntry:
    """A figure for the README: its stem under figures/, caption, or why it is missing."""

    stem: str
    caption: str
    note: str = ""
    written: bool = True


def _checkpoint_text(scene: str, path: Path) -> str:
    """``eth: epoch 217, `sha12```: the selected epoch (meta.json) and the weights' digest."""
    meta = path / "meta.json"
    epoch = None
    if meta.is_file():
        with open(meta) as f:
            epoch = json.load(f).get("epoch")
    where = f"epoch {epoch}, " if epoch is not None else ""
    return f"{scene}: {where}`{file_sha256(path / 'weights.pt')[:12]}`"


def _runs_markdown(runs: Sequence[Run]) -> str:
    if not runs:
        return "No finished trained checkpoints under `reports/runs/` yet.\n"
    lines = [
        "| Model | Seed | Scenes | best/ per scene: selected epoch, weights.pt sha256 |",
        "|---|---|---|---|",
    ]
    for run in runs:
        cks = "; ".join(_checkpoint_text(s, p) for s, p in run.checkpoints.items())
        lines.append(f"| {run.model} | {run.seed} | {len(run.checkpoints)} | {cks} |")
    return "\n".join(lines) + "\n"


def provenance_text(inp: Inputs) -> str:
    """``provenance.md``: every result's provenance, the latent runs and the checkpoints."""
    parts = [
        "# Provenance of reports/",
        "",
        "Generated by `trajbench paper` from the files named here. Commit, torch, machine "
        "and data digests are those recorded by each evaluation when it ran.",
        "",
    ]
    results = inp.all_results
    if results:
        parts.append(results_provenance_markdown(results, title="Evaluation results"))
    else:
        parts += ["### Evaluation results", "", "None yet.", ""]
    variants = [r for row in (*inp.spread, *inp.qmc) for r in row.results]
    if variants:
        parts.append(
            results_provenance_markdown(
                variants, title="Spread-matched and QMC results (results/spread_matched, qmc)"
            )
        )
    parts += ["### Latent diagnostics", ""]
    if inp.latent:
        lines = [
            "| Model | Seed | Split | Commit | Data | checkpoint sha256 |",
            "|---|---|---|---|---|---|",
        ]
        for d in inp.latent:
            c, p = d["config"], d.get("provenance", {})
            lines.append(
                f"| {c['model']} | {c.get('train_seed')} | {c.get('scene')}/{c.get('split')} | "
                f"`{str(p.get('commit', 'unknown'))[:12]}` | "
                f"`{data_digest(p.get('data_sha256'))[:12]}` | "
                f"`{c.get('checkpoint_sha256', '')[:12]}` |"
            )
        parts += [*lines, ""]
    else:
        parts += ["None yet.", ""]
    parts += ["### Paired bootstrap", "", *_paired_provenance(inp.paired), ""]
    parts += ["### Trained checkpoints (reports/runs)", "", _runs_markdown(inp.runs)]
    if inp.timing:
        t = inp.timing
        parts += [
            "### Timing",
            "",
            f"`timing/timing.json`: {machine_text(t.get('machine'))}, torch "
            f"{t.get('torch_version')}, {t.get('torch_threads')} threads, device "
            f"{t.get('device')}, commit `{str((t.get('commit') or {}).get('commit'))[:12]}`.",
            "",
        ]
    return "\n".join(parts)


def _paired_provenance(docs: Sequence[Mapping[str, Any]]) -> list[str]:
    """One line per paired-bootstrap result: what was compared, where, and by what code."""
    if not docs:
        return ["None yet."]
    lines = [
        "| A | B | Seed | Scenes | Commit | torch | Data | Created |",
        "|---|---|---|---|---|---|---|---|",
    ]
    for d in docs:
        c, p = d["config"], d.get("provenance", {})
        lines.append(
            f"| {c['model_a']} | {c['model_b']} | {c['train_seed']} | {', '.join(c['scenes'])} | "
            f"`{short_commit(p)}` | {p.get('torch_version', 'unknown')} | "
            f"`{data_digest(p.get('data_sha256'))[:12]}` | {p.get('created', 'unknown')} |"
        )
    return lines


def _summary_lines(inp: Inputs) -> list[str]:
    results = inp.all_results
    if not results:
        return ["- No evaluation results yet (`trajbench paper --recompute`)."]
    commits = sorted({str(r.provenance.get("commit") or "unknown")[:12] for r in results})
    torch_v = sorted({str(r.provenance.get("torch_version", "unknown")) for r in results})
    machines = sorted({machine_text(r.provenance.get("machine")) for r in results})
    data = sorted({data_digest(r.provenance.get("data_sha256"))[:12] for r in results})
    seeds = sorted({s for r in results for s in r.seeds})
    return [
        f"- {len(results)} results ({sum(r.protocol == 'eth_ucy' for r in results)} ETH/UCY, "
        f"{sum(r.protocol != 'eth_ucy' for r in results)} robot set), "
        f"{len(inp.latent)} latent diagnostics, {len(inp.runs)} trained runs.",
        f"- Commits: {', '.join(f'`{c}`' for c in commits)}; torch {', '.join(torch_v)}.",
        f"- Machines: {'; '.join(machines)}.",
        f"- Data (sha256 of the sorted file list, per result set): "
        f"{', '.join(f'`{d}`' for d in data)}; sampling seeds {', '.join(map(str, seeds))}.",
    ]


def readme_text(
    inp: Inputs,
    built: Sequence[Table],
    figures: Sequence[FigureEntry],
    comparison: str | None,
    notes: Sequence[str] = (),
) -> str:
    """The index of reports/: Table I first, the comparison, then every table and figure."""
    by_key = {t.key: t for t in built}
    parts = [
        "# trajbench reports",
        "",
        "Everything here is generated: `trajbench paper` renders it from `results/` and "
        "`runs/` (add `--recompute` to re-run the evaluations first). Rows marked "
        "(reported) quote the seed paper; every other number was measured by trajbench.",
        "",
        "## Table I: comparison with the paper",
        "",
    ]
    if "table1_compare" in by_key:
        parts += [to_markdown(by_key["table1_compare"]).rstrip(), ""]
    parts += ["## Comparison with the paper", ""]
    if comparison is not None:
        parts += [comparison.rstrip(), ""]
    else:
        parts += ["_Not written yet: `reports/comparison.md` is included here verbatim._", ""]
    sampled = by_key.get("sampling")
    if sampled is not None and sampled.header != ("Status",):
        # the check of the comparison's obvious alternative: best-of-K at matched spread
        parts += [
            "## Default, spread-matched and QMC sampling",
            "",
            to_markdown(sampled).rstrip(),
            "",
        ]
    parts += ["## Tables", ""]
    for t in built:
        status = " — _not generated, see the file_" if t.header == ("Status",) else ""
        links = " · ".join(f"[{ext}](tables/{t.key}.{ext})" for ext in ("md", "tex", "csv", "json"))
        parts.append(f"- **{t.title}**{status} {links}")
    timing = sorted((inp.reports / "timing").glob("timing*.json"))
    for path in timing:
        links = " · ".join(f"[{ext}](timing/{path.stem}.{ext})" for ext in ("md", "tex", "json"))
        parts.append(f"- **Timing per model** (`{path.stem}`) {links}")
    if not timing:
        parts.append(
            "- **Timing per model**: not measured yet (`trajbench paper --recompute --only "
            "timing`, or `python -m trajbench.bench.timing`)"
        )
    if (inp.reports / "timing" / "benchmarks.json").is_file():
        parts.append(
            "- **pytest-benchmark run** (`tox -e bench`): [benchmarks.json](timing/benchmarks.json)"
        )
    parts += ["", "## Figures", ""]
    for f in figures:
        if f.written:
            parts += [
                f"**{f.caption}** ([png](figures/{f.stem}.png) · [pdf](figures/{f.stem}.pdf))"
                + (f" {f.note}" if f.note else ""),
                "",
                f"![{f.caption}](figures/{f.stem}.png)",
                "",
            ]
        else:
            parts += [f"**{f.caption}**: not drawn: {f.note}", ""]
    parts += [
        "## Provenance",
        "",
        *_summary_lines(inp),
        "",
        "Per result, per checkpoint and per config: [provenance.md](provenance.md).",
        "",
    ]
    all_notes = [*inp.notes, *notes]
    if all_notes:
        parts += ["## Notes on missing inputs", "", *(f"- {n}" for n in all_notes), ""]
    return "\n".join(parts)
