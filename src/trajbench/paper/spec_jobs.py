"""A benchmark spec (``paper.spec``) as paper jobs, expected results, row labels and
campaign runs: what ``trajbench paper --spec`` and ``trajbench campaign run --spec`` use.

A spec row named like one of the paper's own rows (``BUILTIN``) is that row: the
pipeline's own jobs evaluate it, as without a spec, and a built-in row the spec leaves
out is not evaluated or shown. Every other row is the spec's own: a registered model
with ``weights`` (or none, a baseline), a trained row (its runs in
``runs/<row>/<scene>/seed<k>/``), or a ``predictions`` folder scored with
``FilePredictions``. Its jobs are named after the row (``<row>``, ``<row>.seed<k>``
for a trained row) and it enters only the tables it lists.
"""

from __future__ import annotations

import json
from collections.abc import Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

from trajbench.datasets.scenes import SCENES
from trajbench.paper.spec import BenchmarkSpec, SpecError, SpecRow, load_spec

# The paper's own rows (reports/paper.toml) and the model each one evaluates.
BUILTIN = {
    "social_stgcnn.official": "social_stgcnn",
    "constant_velocity": "constant_velocity",
    "constant_velocity_sampled": "constant_velocity_sampled",
    "social_stgcnn": "social_stgcnn",
    "cvae_stgcnn.z20": "cvae_stgcnn.z20",
    "spp_cvae": "spp_cvae",
    "cvae_stgcnn.z10": "cvae_stgcnn.z10",
    "cvae_stgcnn.z30": "cvae_stgcnn.z30",
}
# tables built from the paper's own models only (Table II's fixed rows, the CVAE's encoders)
PAPER_ONLY_TABLES = ("table2_latent", "table3_encoders")
SPEC_FILE = "paper.toml"


def default_spec(reports: Path) -> BenchmarkSpec | None:
    """``<reports>/paper.toml`` when there is one, else None: the built-in rows, which
    are the same rows (tests/test_spec_wiring.py checks they plan the same jobs)."""
    path = Path(reports) / SPEC_FILE
    return checked(load_spec(path, check_models=True)) if path.is_file() else None


def checked(spec: BenchmarkSpec) -> BenchmarkSpec:
    """``spec``, refused where the paper pipeline cannot honour a row."""
    where = spec.path or "spec"
    for row in spec.rows:
        builtin = BUILTIN.get(row.name)
        if builtin is not None and row.model != builtin:
            raise SpecError(
                f"{where}, row {row.name!r}: that name is the paper's row of {builtin}; "
                f"name a row of {row.model} otherwise"
            )
        if builtin is None:
            paper_only = sorted(set(row.tables) & set(PAPER_ONLY_TABLES))
            if paper_only:
                raise SpecError(
                    f"{where}, row {row.name!r}: {', '.join(paper_only)} show the paper's own "
                    "models only; a spec's own row can enter table1_compare, robot, probabilistic"
                )
    return spec


def own_rows(spec: BenchmarkSpec | None) -> list[SpecRow]:
    return [] if spec is None else [r for r in spec.rows if r.name not in BUILTIN]


def keeps_builtin(spec: BenchmarkSpec | None, row: str) -> bool:
    """Whether the paper's own row ``row`` (a job name's row: model of a run, or
    ``constant_velocity_sampled`` for its ``.prob`` job) is in the spec."""
    if spec is None or row not in BUILTIN:
        return True  # no spec, or a run folder of no paper row: evaluated as without one
    return any(r.name == row for r in spec.rows)


def own_run_folders(spec: BenchmarkSpec | None) -> frozenset[str]:
    """``runs/`` folders of the spec's own trained rows (not found as generic runs)."""
    return frozenset(r.name for r in own_rows(spec) if r.train is not None)


def predictions_dir(spec: BenchmarkSpec, row: SpecRow) -> Path:
    """A predictions folder, relative to the spec file's folder."""
    folder = Path(row.predictions or "")
    return folder if folder.is_absolute() or spec.path is None else spec.path.parent / folder


def predictions_meta(folder: Path) -> dict[str, Any]:
    path = folder / "meta.json"
    if not path.is_file():
        return {}
    with open(path) as f:
        doc = json.load(f)
    return doc if isinstance(doc, dict) else {}


def predictions_name(folder: Path) -> str:
    """The model name ``FilePredictions`` gives the folder's results."""
    return str(predictions_meta(folder).get("name", f"predictions:{folder.name}"))


@dataclass(frozen=True)
class OwnJob:
    """One job of a spec's own row: the row, its job name, training seed, scenes, model
    name of its results and (a trained row) its checkpoints per scene."""

    row: SpecRow
    name: str
    model: str
    scenes: tuple[str, ...]
    train_seed: int | None = None
    checkpoints: dict[str, Path] | None = None
    predictions: Path | None = None


def row_run_done(row: SpecRow, scene: str, seed: int, reports: Path) -> bool:
    from trajbench.train.campaign import Run, finished

    return finished(Run(row.model, scene, seed, folder=row.name), reports)


def own_jobs(
    spec: BenchmarkSpec | None, reports: Path, *, unfinished: bool = False
) -> list[OwnJob]:
    """Every job of the spec's own rows whose inputs exist (a trained row: a seed's
    finished runs; ``unfinished``: also runs still training)."""
    from trajbench.models.file_predictions import scenes_in

    out = []
    for row in own_rows(spec):
        if row.predictions is not None:
            folder = predictions_dir(spec, row)  # type: ignore[arg-type]
            found = scenes_in(folder, row.scenes or SCENES) if folder.is_dir() else []
            out.append(OwnJob(row, row.name, predictions_name(folder), tuple(found),
                              predictions=folder))  # fmt: skip
        elif row.train is None:
            out.append(OwnJob(row, row.name, row.model, tuple(row.scenes or SCENES)))
        else:
            for seed in row.train.seeds:
                ckpts = {}
                for scene in row.scenes or row.train.scenes:
                    best = row.run_dir(reports, scene, seed) / "best"
                    if (best / "weights.pt").is_file() and (
                        unfinished or row_run_done(row, scene, seed, reports)
                    ):
                        ckpts[scene] = best
                if ckpts:
                    name = f"{row.name}.seed{seed}"
                    out.append(OwnJob(row, name, row.model, tuple(ckpts), seed, ckpts))
    return out


def weights_of(job: OwnJob, reports: Path) -> str | None:
    if job.checkpoints is None:
        return job.row.weights
    run = Path(reports) / "runs" / job.row.name / "{scene}" / f"seed{job.train_seed}" / "best"
    return run.as_posix()


def overrides_of(job: OwnJob) -> dict[str, Any]:
    """Model options: a trained row's checkpoints' ``model_kwargs``, else the row's."""
    if job.checkpoints is None:
        return dict(job.row.options)
    from trajbench.paper.paper_jobs import Run

    return Run(job.row.model, job.train_seed or 0, job.checkpoints).overrides()


def robot_ok(job: OwnJob) -> bool:
    """The robot protocol needs every scene's checkpoint (or no checkpoints at all)."""
    if job.predictions is not None or "robot" not in job.row.tables:
        return False
    return job.checkpoints is None or list(job.checkpoints) == list(SCENES)


# ---------------------------------------------------------------------------- labels


@dataclass(frozen=True)
class RowInfo:
    """How ``paper`` shows the results of a spec's own row."""

    name: str
    label: str
    tables: tuple[str, ...]
    order: int
    trained: bool


def row_infos(spec: BenchmarkSpec | None, reports: Path, *, unfinished: bool = False):
    """Job name -> ``RowInfo`` for every job of the spec's own rows."""
    out: dict[str, RowInfo] = {}
    labels: dict[str, str] = {}
    order = {r.name: i for i, r in enumerate(spec.rows)} if spec else {}
    for job in own_jobs(spec, reports, unfinished=unfinished):
        row = job.row
        if row.name not in labels:
            labels[row.name] = _label(spec, row, job)  # type: ignore[arg-type]
        out[job.name] = RowInfo(
            row.name, labels[row.name], row.tables, order[row.name], row.train is not None
        )
    return out


def _label(spec: BenchmarkSpec, row: SpecRow, job: OwnJob) -> str:
    if row.predictions is not None and row.label is None:
        # a folder's meta.json: its description, else its name
        meta = predictions_meta(job.predictions or Path())
        text = str(meta.get("description") or job.model)
        return spec.label(row, _Meta(text))
    return spec.label(row)


@dataclass(frozen=True)
class _Meta:
    description: str


def builtin_labels(spec: BenchmarkSpec | None) -> dict[tuple[str, str], str]:
    """(row kind, model) -> the label a spec gives a paper row (its ``label``, else the
    model's ``ModelMeta.description``, marked where its training config departs); the
    paper's rows without a spec keep ``paper.MODEL_LABELS``."""
    out: dict[tuple[str, str], str] = {}
    for row in [] if spec is None else spec.rows:
        if row.name not in BUILTIN:
            continue
        kind = "official" if row.name.endswith(".official") else "trained"
        if row.train is None and kind == "trained":
            kind = "baseline"
        out[(kind, row.model)] = spec.label(row)
    return out


# ---------------------------------------------------------------------------- campaign


def _toml_value(value: Any) -> str:
    """``value`` as an inline TOML value (``--set KEY=VALUE``)."""
    if isinstance(value, bool):
        return "true" if value else "false"
    if isinstance(value, (int, float)):
        return repr(value)
    if isinstance(value, str):
        return json.dumps(value)
    if isinstance(value, (list, tuple)):
        return "[" + ", ".join(_toml_value(v) for v in value) + "]"
    if isinstance(value, dict):
        items = (f"{json.dumps(str(k))} = {_toml_value(v)}" for k, v in value.items())
        return "{" + ", ".join(items) + "}"
    raise SpecError(f"cannot pass {value!r} to trajbench train")


def campaign_runs(spec: BenchmarkSpec, reports: Path) -> list:
    """The spec's training runs as campaign runs (most needed first): a paper row in
    ``runs/<model>/``, an own row in ``runs/<row>/``; each with the ``--set`` flags that
    make its config (reference < row's train.config) from ``trajbench train``'s defaults."""
    from trajbench.models.registry import create_model
    from trajbench.paper.spec import RUN_KEYS
    from trajbench.train.campaign import Run
    from trajbench.train.config import TrainConfig

    where = spec.path or "spec"
    trainable: dict[str, bool] = {}
    defaults = TrainConfig().to_dict()
    out = []
    for row, cfg in spec.training_runs(Path(reports)):
        if row.name not in trainable:
            try:
                meta = create_model(row.model, **dict(row.options)).meta
            except (KeyError, ValueError, TypeError) as e:
                raise SpecError(f"{where}, row {row.name!r}: {e}") from e
            trainable[row.name] = bool(getattr(meta, "trainable", False))
        if not trainable[row.name]:
            raise SpecError(
                f"{where}, row {row.name!r}: model {row.model} is not trainable "
                "(ModelMeta.trainable is false); give weights instead of [row.train]"
            )
        keys = [k for k in cfg.to_dict() if k not in RUN_KEYS or k == "model_kwargs"]
        values = cfg.to_dict()
        sets = tuple(f"{k}={_toml_value(values[k])}" for k in keys if values[k] != defaults.get(k))
        folder = None if row.name in BUILTIN else row.name
        out.append(Run(row.model, cfg.scene, cfg.seed, folder=folder, sets=sets))
    return out


def select_runs(runs: Sequence, *, models: str | None, scenes: str | None, seed: int | None):
    """``campaign --models/--scenes/--seed`` on a spec's runs (models: row or model names)."""
    out = list(runs)
    if models:
        keep = set(models.split(","))
        known = {r.folder or r.model for r in out} | {r.model for r in out}
        unknown = sorted(keep - known)
        if unknown:
            raise SystemExit(
                f"--models: unknown {', '.join(unknown)}; "
                f"the spec trains {', '.join(sorted(known))}"
            )
        out = [r for r in out if r.model in keep or (r.folder or r.model) in keep]
    if scenes:
        keep = set(scenes.split(","))
        out = [r for r in out if r.scene in keep]
    if seed is not None:
        out = [r for r in out if r.seed == seed]
    return out
