"""What ``trajbench paper --recompute`` evaluates, and running it resumably.

Layout (the contract with the training campaign), under the reports folder:

- ``runs/<model>/<scene>/seed<k>/best/``: a trained checkpoint (weights.pt, meta.json,
  config.toml); not every (model, scene, seed) needs to exist.
- ``results/eth_ucy/<job>.json``, ``results/robot/<job>.json``: one ``EvalResult`` per
  job; ``results/latent/<model>.seed<k>.<scene>.json``: CVAE latent diagnostics;
  ``results/paired/<A>_vs_<B>.seed<k>.json``: paired bootstrap CIs of A - B (``PAIRED``);
  ``results/spread_matched/<job>.json`` and ``results/qmc/<job>.json``: the same ETH/UCY
  rows (``sampling_jobs``) at the temperature chosen on validation
  (``bench.temperature``) and under the quasi-Monte Carlo sampler, in folders of their
  own so they never pool into the default rows.

Jobs: the official Social-STGCNN checkpoints (5 sampling seeds), the constant-velocity
baselines, and every training run found (one sampling seed, the scenes that exist). The
robot protocol needs a run's five leave-one-out checkpoints. A job is skipped when its
stored result was made with the same evaluation settings and the same checkpoint bytes
(sha256), so a stopped recompute resumes where it stopped.
"""

from __future__ import annotations

import fnmatch
import json
import re
import statistics
import sys
from collections.abc import Callable, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from tqdm import tqdm

from trajbench.atomic import atomic_write_json
from trajbench.bench.provenance import provenance
from trajbench.bench.run_eval import EvalSpec, run_eval
from trajbench.bench.weights import OFFICIAL, official_dir, resolve_weights
from trajbench.datasets import PIPELINE_VERSION
from trajbench.datasets.cache import file_sha256
from trajbench.datasets.scenes import SCENES, data_checksums, load_split, split_files
from trajbench.paths import under
from trajbench.protocols.evaluate import EVAL_PROTOCOL_VERSION
from trajbench.protocols.latent import diagnostic_fields
from trajbench.protocols.metric_registry import list_metrics, resolve_metrics
from trajbench.protocols.results import EvalResult

if sys.version_info >= (3, 11):
    import tomllib
else:  # pragma: no cover
    import tomli as tomllib

PROTOCOLS = ("eth_ucy", "robot")
# The campaign's models (issue 7), in table order; any other model folder under runs/
# is evaluated too and listed after these.
TRAINED_MODELS = (
    "social_stgcnn",
    "cvae_stgcnn.z20",
    "spp_cvae",
    "cvae_stgcnn.z10",
    "cvae_stgcnn.z30",
)
LATENT_MODELS = ("cvae_stgcnn.z20", "spp_cvae", "cvae_stgcnn.z10", "cvae_stgcnn.z30")
# (A, B) pairs compared window by window (paired bootstrap) for every training seed both
# have: the paper's central claim is that the CVAE lowers FDE against Social-STGCNN, and
# the SPP ablation is set against the same baseline.
PAIRED = (("cvae_stgcnn.z20", "social_stgcnn"), ("spp_cvae", "social_stgcnn"))
# Sampling variants of the ETH/UCY rows (issue 18 item 4), each in its own results folder:
# spread-matched best-of-K (temperature chosen per scene on val, test read once) and the
# scrambled-Sobol sampler. The rows: the official checkpoints, the baseline with a spread
# to scale, and every finished run of these trained models.
SPREAD = "spread_matched"
QMC = "qmc"
SAMPLING_FOLDERS = (SPREAD, QMC)
SAMPLING_MODELS = ("social_stgcnn", "cvae_stgcnn.z20")
SAMPLING_BASELINES = ("constant_velocity_sampled",)
# spread-matched: best-of-K and the calibration metrics at the chosen temperature
SPREAD_METRICS = ("ade", "fde", "ade_joint", "fde_joint", "nll", "kde_nll", "kde_degenerate", "ece")
SAMPLING_SEEDS = (0, 1, 2, 3, 4)
CORE = "core"
ALL = "all"
PROB_SUFFIX = ".prob"
_SEED_DIR = re.compile(r"seed(\d+)$")
_SEED_IN_SPEC = re.compile(r"/seed(\d+)/")
# What decides a result; a stored result with the same values is not recomputed.
MATCH_KEYS = ("model", "scenes", "split", "k", "seeds", "metrics", "strict", "overrides")
# results made before the sampler was recorded used i.i.d. normals
DEFAULT_SAMPLER = "mc"


# ---------------------------------------------------------------------------- runs


@dataclass(frozen=True)
class Run:
    """One training run (model, seed) of the campaign: its ``best/`` folder per scene."""

    model: str
    seed: int
    checkpoints: dict[str, Path]

    @property
    def name(self) -> str:
        return f"{self.model}.seed{self.seed}"

    def weights_spec(self, reports: Path) -> str:
        """``<reports>/runs/<model>/{scene}/seed<k>/best``, as ``weights.py`` reads it."""
        return (reports / "runs" / self.model / "{scene}" / f"seed{self.seed}" / "best").as_posix()

    def overrides(self) -> dict[str, Any]:
        """The ``model_kwargs`` the run was trained with (equal across its scenes)."""
        found = {scene: checkpoint_model_kwargs(path) for scene, path in self.checkpoints.items()}
        distinct = {json.dumps(v, sort_keys=True) for v in found.values()}
        if len(distinct) > 1:
            raise ValueError(f"{self.name}: the scenes' checkpoints disagree on model_kwargs")
        return next(iter(found.values()), {})


def checkpoint_model_kwargs(path: Path) -> dict[str, Any]:
    """The model's constructor arguments for a checkpoint folder: the full
    ``model_config`` of its meta.json when recorded, else config.toml's ``model_kwargs``."""
    meta = path / "meta.json"
    if meta.is_file():
        with open(meta) as f:
            doc = json.load(f)
        if isinstance(doc.get("model_config"), dict):
            return dict(doc["model_config"])
    toml = path / "config.toml"
    if toml.is_file():
        with open(toml, "rb") as f:
            return dict(tomllib.load(f).get("model_kwargs", {}))
    return {}


def run_finished(run_dir: Path) -> bool:
    """Whether a campaign run is done (``campaign.status``): not running, all epochs."""
    from trajbench.train.campaign import Run as CampaignRun
    from trajbench.train.campaign import status

    model, scene, seed = run_dir.parents[1].name, run_dir.parent.name, run_dir.name
    m = _SEED_DIR.match(seed)
    if m is None:
        return False
    return status(CampaignRun(model, scene, int(m.group(1))), run_dir.parents[2].parent) == "done"


def _model_order(model: str) -> tuple[int, str]:
    return (TRAINED_MODELS.index(model) if model in TRAINED_MODELS else len(TRAINED_MODELS), model)


def find_runs(
    reports: Path, *, unfinished: bool = False, exclude: frozenset[str] = frozenset()
) -> list[Run]:
    """Every finished ``runs/<model>/<scene>/seed<k>/best/``, grouped by (model, seed).

    A run still training (or stopped before its last epoch) is left out unless
    ``unfinished``: its ``best/`` is a moving target. ``exclude``: folders that are no
    model's (a benchmark spec's own trained rows, see ``spec_jobs``).
    """
    root = reports / "runs"
    found: dict[tuple[str, int], dict[str, Path]] = {}
    if root.is_dir():
        for best in sorted(root.glob("*/*/seed*/best")):
            seed_dir, scene_dir, model_dir = best.parent, best.parent.parent, best.parents[2]
            m = _SEED_DIR.match(seed_dir.name)
            ok = m and scene_dir.name in SCENES and (best / "weights.pt").is_file()
            ok = ok and model_dir.name not in exclude
            if ok and (unfinished or run_finished(seed_dir)):
                key = (model_dir.name, int(m.group(1)))
                found.setdefault(key, {})[scene_dir.name] = best
    keys = sorted(found, key=lambda k: (_model_order(k[0]), k[1]))
    return [
        Run(m, s, {sc: found[(m, s)][sc] for sc in SCENES if sc in found[(m, s)]}) for m, s in keys
    ]


def train_seed_of(result: EvalResult) -> int | None:
    """The training seed behind a result (from its job record or its weights spec)."""
    job = result.config.get("paper_job") or {}
    if job.get("train_seed") is not None:
        return int(job["train_seed"])
    m = _SEED_IN_SPEC.search(result.weights or "")
    return int(m.group(1)) if m else None


# ---------------------------------------------------------------------------- jobs


@dataclass(frozen=True)
class Job:
    """One evaluation: ``results/<folder>/<name>.json`` made from ``spec``; the folder is
    the protocol's unless the job is a sampling variant (``SAMPLING_FOLDERS``). A
    spread-matched job (``grid`` set) chooses its temperature on val from ``grid`` by
    ``criterion`` before it reads ``spec.split``."""

    name: str
    protocol: str
    spec: EvalSpec
    train_seed: int | None = None
    folder: str | None = None
    grid: tuple[float, ...] | None = None
    criterion: str | None = None
    predictions: Path | None = None  # a spec's predictions row: scored with FilePredictions

    @property
    def where(self) -> str:
        return self.folder or self.protocol

    def path(self, reports: Path) -> Path:
        return under(reports, "results", self.where, f"{self.name}.json", what="result")

    def temperature(self) -> dict[str, Any] | None:
        """What decides a spread-matched result beyond its spec (not the chosen values)."""
        if self.grid is None:
            return None
        return {"grid": [float(t) for t in self.grid], "criterion": self.criterion}


@dataclass(frozen=True)
class LatentJob:
    """Latent diagnostics of one CVAE run's checkpoint on ``scene``'s ``split``."""

    run: Run
    scene: str = "eth"
    split: str = "val"
    num_samples: int = 20
    seed: int = 0
    batch_size: int = 128

    @property
    def name(self) -> str:
        return f"{self.run.name}.{self.scene}"

    def path(self, reports: Path) -> Path:
        return under(reports, "results", "latent", f"{self.name}.json", what="result")

    def config(self) -> dict[str, Any]:
        path = self.run.checkpoints[self.scene]
        return {
            "model": self.run.model,
            "train_seed": self.run.seed,
            "scene": self.scene,
            "split": self.split,
            "num_samples": self.num_samples,
            "seed": self.seed,
            "overrides": self.run.overrides(),
            "checkpoint_sha256": file_sha256(path / "weights.pt"),
            # a result written before a diagnostic was added is stale
            "diagnostics": diagnostic_fields(),
        }


@dataclass(frozen=True)
class PairedJob:
    """Paired bootstrap of run ``a`` minus run ``b`` (same training seed) on the test
    windows of the scenes both have, one sampling seed shared by both models."""

    a: Run
    b: Run
    scenes: tuple[str, ...]
    k: int = 20
    seed: int = 0
    metrics: tuple[str, ...] = ("ade", "fde")
    bootstrap: int = 2000
    level: float = 0.95

    @property
    def name(self) -> str:
        return f"{self.a.model}_vs_{self.b.model}.seed{self.a.seed}"

    def path(self, reports: Path) -> Path:
        return under(reports, "results", "paired", f"{self.name}.json", what="result")

    def config(self) -> dict[str, Any]:
        def digests(run: Run) -> dict[str, str]:
            return {s: file_sha256(run.checkpoints[s] / "weights.pt") for s in self.scenes}

        return {
            "model_a": self.a.model,
            "model_b": self.b.model,
            "train_seed": self.a.seed,
            "scenes": list(self.scenes),
            "k": self.k,
            "seed": self.seed,
            "metrics": list(self.metrics),
            "bootstrap": self.bootstrap,
            "level": self.level,
            "overrides_a": self.a.overrides(),
            "overrides_b": self.b.overrides(),
            "checkpoint_sha256": {"a": digests(self.a), "b": digests(self.b)},
        }


def selected(rows: Sequence[str], *names: str) -> bool:
    """Whether any of a job's names matches a ``--rows`` glob (no globs: every job)."""
    return not rows or any(fnmatch.fnmatchcase(n, p) for n in names for p in rows)


@dataclass
class Plan:
    jobs: list[Job] = field(default_factory=list)
    latent: list[LatentJob] = field(default_factory=list)
    paired: list[PairedJob] = field(default_factory=list)
    notes: list[str] = field(default_factory=list)


def _metrics(spec: str | Sequence[str]) -> list[str]:
    return resolve_metrics(spec) if isinstance(spec, str) else list(spec)


def _official_available(data_root: Path) -> Path | None:
    folder = official_dir(data_root)
    return folder if all((folder / f"{s}.pth").is_file() for s in SCENES) else None


def plan_jobs(
    reports: Path,
    data_root: Path,
    *,
    protocols: Sequence[str] = PROTOCOLS,
    metrics: str | None = None,
    rows: Sequence[str] = (),
    latent: bool = True,
    unfinished: bool = False,
    spec: Any = None,
    sampling: bool = True,
) -> Plan:
    """The jobs for the reports folder. ``metrics`` ("core", "all", or a comma list)
    replaces every job's default; ``rows`` keeps only job names matching a glob (a
    sampling variant is named ``<folder>/<name>``, e.g. ``qmc/*``); ``unfinished``
    also evaluates runs that are still training (a preview); ``spec`` (a
    ``BenchmarkSpec``; None: the paper's rows) says which rows (``spec_jobs``);
    ``sampling`` adds the spread-matched and QMC variants of the ETH/UCY rows
    (``sampling_jobs``)."""
    from trajbench.paper import spec_jobs

    bench_spec = spec  # the loop below names each EvalSpec ``spec``
    plan = Plan()
    eth_all = _metrics(metrics or ALL)
    robot_metrics = _metrics(metrics or CORE)
    core = _metrics(CORE)
    prob = list_metrics("probabilistic")
    official = _official_available(data_root)
    runs = _spec_runs(reports, unfinished, spec)
    own = spec_jobs.own_jobs(spec, reports, unfinished=unfinished)

    def add(name: str, protocol: str, job: EvalSpec, train_seed: int | None = None) -> None:
        if not selected(rows, name):
            return
        if not spec_jobs.keeps_builtin(bench_spec, name.removesuffix(PROB_SUFFIX)):
            return
        plan.jobs.append(Job(name, protocol, job, train_seed))

    for protocol in protocols:
        metric_set = eth_all if protocol == "eth_ucy" else robot_metrics
        robot = protocol == "robot"
        if official is None:
            if protocol == protocols[0]:
                plan.notes.append(
                    f"official Social-STGCNN checkpoints not found in {official_dir(data_root)} "
                    "(set TRAJBENCH_REFERENCE): their rows are not recomputed"
                )
        else:
            seeds = (0,) if robot else SAMPLING_SEEDS
            add(
                "social_stgcnn.official",
                protocol,
                EvalSpec("social_stgcnn", OFFICIAL, seeds=seeds, metrics=metric_set),
            )
        add("constant_velocity", protocol, EvalSpec("constant_velocity", metrics=metric_set))
        if robot or metrics is not None:
            add(
                "constant_velocity_sampled",
                protocol,
                EvalSpec("constant_velocity_sampled", metrics=metric_set),
            )
        else:  # sampling seeds for ADE/FDE; the costly probabilistic metrics on seed 0
            add(
                "constant_velocity_sampled",
                protocol,
                EvalSpec("constant_velocity_sampled", seeds=SAMPLING_SEEDS, metrics=core),
            )
            add(
                "constant_velocity_sampled" + PROB_SUFFIX,
                protocol,
                EvalSpec("constant_velocity_sampled", metrics=prob),
            )
        for run in runs:
            scenes = list(run.checkpoints)
            if robot and scenes != list(SCENES):
                if selected(rows, run.name):
                    plan.notes.append(
                        f"{run.name}: robot protocol skipped, it needs all five leave-one-out "
                        f"checkpoints (found {', '.join(scenes)})"
                    )
                continue
            spec = EvalSpec(
                run.model,
                run.weights_spec(reports),
                scenes=SCENES if robot else scenes,
                metrics=metric_set,
                overrides=run.overrides(),
            )
            add(run.name, protocol, spec, run.seed)
        for job in own:
            if robot and not spec_jobs.robot_ok(job):
                if "robot" in job.row.tables and selected(rows, job.name, job.row.name):
                    plan.notes.append(
                        f"{job.name}: robot protocol skipped, it needs all five leave-one-out "
                        "checkpoints and a model (not prediction files)"
                    )
                continue
            if not job.scenes:
                plan.notes.append(f"{job.name}: no prediction files in {job.predictions}")
                continue
            if selected(rows, job.name, job.row.name):
                eval_spec = EvalSpec(
                    job.model,
                    spec_jobs.weights_of(job, reports),
                    scenes=SCENES if robot else job.scenes,
                    seeds=job.row.seeds,
                    metrics=metric_set,
                    overrides=spec_jobs.overrides_of(job),
                )
                plan.jobs.append(
                    Job(job.name, protocol, eval_spec, job.train_seed, predictions=job.predictions)
                )
    if latent:
        for run in runs:
            if run.model in LATENT_MODELS:
                for job in (LatentJob(run, scene) for scene in run.checkpoints):
                    # a glob may name the run (all its scenes) or one scene's job
                    if selected(rows, run.name, job.name):
                        plan.latent.append(job)
    plan.paired = paired_jobs(runs, rows)
    if sampling and "eth_ucy" in protocols:
        plan.jobs += [  # the variants of the rows the spec keeps
            j
            for j in sampling_jobs(reports, runs, official is not None, metrics, rows)
            if spec_jobs.keeps_builtin(bench_spec, j.name)
        ]
    return plan


def _spec_runs(reports: Path, unfinished: bool, spec: Any) -> list[Run]:
    """The runs found, less a spec's own rows' folders and the paper rows it leaves out."""
    from trajbench.paper import spec_jobs

    exclude = spec_jobs.own_run_folders(spec)
    runs = find_runs(reports, unfinished=unfinished, exclude=exclude)
    return [r for r in runs if spec_jobs.keeps_builtin(spec, r.model)]


def _sampling_rows(
    reports: Path, runs: Sequence[Run], official: bool
) -> list[tuple[str, EvalSpec, int | None]]:
    """(name, spec of its model and weights, training seed) of every row with sampling
    variants: the official checkpoints, ``SAMPLING_BASELINES``, the ``SAMPLING_MODELS``
    runs."""
    out: list[tuple[str, EvalSpec, int | None]] = []
    if official:
        out.append(("social_stgcnn.official", EvalSpec("social_stgcnn", OFFICIAL), None))
    out += [(m, EvalSpec(m), None) for m in SAMPLING_BASELINES]
    return out + [
        (
            r.name,
            EvalSpec(
                r.model,
                r.weights_spec(reports),
                scenes=list(r.checkpoints),
                overrides=r.overrides(),
            ),
            r.seed,
        )
        for r in runs
        if r.model in SAMPLING_MODELS
    ]


def sampling_jobs(
    reports: Path,
    runs: Sequence[Run],
    official: bool,
    metrics: str | None = None,
    rows: Sequence[str] = (),
    *,
    grid: Sequence[float] | None = None,
    criterion: str | None = None,
) -> list[Job]:
    """The spread-matched and QMC jobs of the rows of ``_sampling_rows``. The official
    checkpoints and the baseline keep their default row's sampling seeds; a run has one.
    ``metrics`` replaces the defaults (spread-matched: ``SPREAD_METRICS``, QMC: core)."""
    from trajbench.bench.temperature import DEFAULT_CRITERION, DEFAULT_GRID

    grid = tuple(float(t) for t in (grid or DEFAULT_GRID))
    criterion = criterion or DEFAULT_CRITERION
    jobs = []
    for name, spec, train_seed in _sampling_rows(reports, runs, official):
        seeds = (0,) if train_seed is not None else SAMPLING_SEEDS
        variants = (
            (SPREAD, _metrics(metrics or ",".join(SPREAD_METRICS)), "mc", grid),
            (QMC, _metrics(metrics or CORE), "qmc", None),
        )
        for folder, metric_set, sampler, job_grid in variants:
            # named with their folder: `--rows 'qmc/*'`, `--rows '*cvae*'`; a bare row name
            # keeps selecting the default job only
            if not selected(rows, f"{folder}/{name}"):
                continue
            job_spec = EvalSpec(
                spec.model,
                spec.weights,
                scenes=spec.scenes,
                seeds=seeds,
                metrics=metric_set,
                sampler=sampler,
                overrides=dict(spec.overrides),
            )
            crit = criterion if job_grid is not None else None
            jobs.append(Job(name, "eth_ucy", job_spec, train_seed, folder, job_grid, crit))
    return jobs


def paired_jobs(runs: Sequence[Run], rows: Sequence[str] = ()) -> list[PairedJob]:
    """A ``PairedJob`` per ``PAIRED`` pair and training seed with a scene in common."""
    by_key = {(r.model, r.seed): r for r in runs}
    jobs = []
    for model_a, model_b in PAIRED:
        for (model, seed), a in sorted(by_key.items()):
            b = by_key.get((model_b, seed))
            if model != model_a or b is None:
                continue
            scenes = tuple(s for s in SCENES if s in a.checkpoints and s in b.checkpoints)
            job = PairedJob(a, b, scenes)
            if scenes and selected(rows, job.name, a.name, b.name):
                jobs.append(job)
    return jobs


@dataclass(frozen=True)
class Expected:
    """What a planned result file must hold: its model (and B's, for a paired job), the
    training seed behind it and, for latent diagnostics, the scene."""

    model: str
    train_seed: int | None = None
    scene: str | None = None
    model_b: str | None = None


def expected_results(
    reports: Path, *, unfinished: bool = False, spec: Any = None
) -> dict[str, dict[str, Expected]]:
    """Every result file ``paper`` may read, by folder (protocol, latent, paired) and job
    name: the union of what ``plan_jobs`` can write for the finished runs under
    ``reports`` (with ``unfinished``, the runs still training too: a preview), whatever
    the data root, for ``spec``'s rows (None: the paper's). Any other file there is
    unplanned."""
    from trajbench.paper import spec_jobs

    runs = _spec_runs(reports, unfinished, spec)
    own = spec_jobs.own_jobs(spec, reports, unfinished=unfinished)
    folders = (*PROTOCOLS, "latent", "paired", *SAMPLING_FOLDERS)
    out: dict[str, dict[str, Expected]] = {p: {} for p in folders}
    for protocol in PROTOCOLS:
        names = out[protocol]
        for job in own:
            if protocol != "robot" or spec_jobs.robot_ok(job):
                names[job.name] = Expected(job.model, job.train_seed)
        names["social_stgcnn.official"] = Expected("social_stgcnn")
        names["constant_velocity"] = Expected("constant_velocity")
        names["constant_velocity_sampled"] = Expected("constant_velocity_sampled")
        if protocol == "eth_ucy":
            names["constant_velocity_sampled" + PROB_SUFFIX] = Expected("constant_velocity_sampled")
        for run in runs:
            if protocol != "robot" or list(run.checkpoints) == list(SCENES):
                names[run.name] = Expected(run.model, run.seed)
        for builtin in [
            n for n in names if not spec_jobs.keeps_builtin(spec, n.removesuffix(PROB_SUFFIX))
        ]:
            del names[builtin]
    for run in runs:
        if run.model in LATENT_MODELS:
            for scene in run.checkpoints:
                out["latent"][f"{run.name}.{scene}"] = Expected(run.model, run.seed, scene)
    for job in paired_jobs(runs):
        out["paired"][job.name] = Expected(job.a.model, job.a.seed, model_b=job.b.model)
    for name, spec, train_seed in _sampling_rows(reports, runs, official=True):
        for folder in SAMPLING_FOLDERS:
            out[folder][name] = Expected(spec.model, train_seed)
    return out


# ---------------------------------------------------------------------------- matching


def checkpoint_digests(job: Job, data_root: Path) -> dict[str, str]:
    """sha256 of each scene's checkpoint file (weights.pt of a checkpoint folder)."""
    if job.predictions is not None:  # the prediction files' bytes decide the result
        from trajbench.models.file_predictions import prediction_file

        return {s: file_sha256(prediction_file(job.predictions, s)) for s in job.spec.scenes}
    if job.spec.weights is None:
        return {}
    scenes = SCENES if job.protocol == "robot" else job.spec.scenes
    out = {}
    for scene in scenes:
        path = Path(resolve_weights(job.spec.weights, scene, data_root) or "")
        out[scene] = file_sha256(path / "weights.pt" if path.is_dir() else path)
    return out


def _canonical(obj: Any) -> str:
    return json.dumps(obj, sort_keys=True, default=str)


def job_data_files(job: Job, data_root: Path) -> list[Path]:
    """The data files a job reads: its scenes' split files, or the PAMELA runs."""
    if job.protocol == "robot":
        from trajbench.datasets.pamela import pamela_files

        return pamela_files(data_root / "pamela")
    splits = ("val", job.spec.split) if job.grid is not None else (job.spec.split,)
    # spread-matched reads val (to choose) before its split; its provenance has both
    files = [f for s in job.spec.scenes for sp in splits for f in split_files(data_root, s, sp)]
    return list(dict.fromkeys(files))


def data_digests(job: Job, data_root: Path) -> dict[str, str]:
    """sha256 per data file of the job, keyed as its result's ``provenance.data_sha256``."""
    return data_checksums(job_data_files(job, data_root), root=data_root)


def versions(prov: dict[str, Any] | None) -> dict[str, int]:
    """The data-pipeline and evaluation-protocol versions a record was made with (1 where
    it predates them): code that changes what the same inputs score makes it stale."""
    prov = prov or {}
    return {
        "data_pipeline": int(prov.get("data_pipeline", 1)),
        "eval_protocol": int(prov.get("eval_protocol", 1)),
    }


CURRENT_VERSIONS = {"data_pipeline": PIPELINE_VERSION, "eval_protocol": EVAL_PROTOCOL_VERSION}


def _key(
    cfg: dict[str, Any],
    protocol: str,
    digests: dict[str, str],
    data: dict[str, str] | None,
    made_with: dict[str, int] = CURRENT_VERSIONS,
    temperature: dict[str, Any] | None = None,
) -> str:
    key = {k: cfg.get(k) for k in MATCH_KEYS}
    key["metrics"] = sorted(key["metrics"] or [])  # registration order is import order
    key["sampler"] = cfg.get("sampler") or DEFAULT_SAMPLER
    key["temperature"] = temperature
    # the data files' bytes decide a result as much as the checkpoint's (issue 16)
    return _canonical(
        {
            **key,
            "protocol": protocol,
            "checkpoint_sha256": digests,
            "data_sha256": data,
            **made_with,
        }
    )


def job_key(job: Job, digests: dict[str, str], data: dict[str, str]) -> str:
    return _key(job.spec.config(), job.protocol, digests, data, temperature=job.temperature())


def stored_temperature(config: dict[str, Any]) -> dict[str, Any] | None:
    """The grid and criterion a spread-matched result was chosen with (None: default)."""
    t = config.get("temperature")
    if not isinstance(t, dict):
        return None
    return {"grid": [float(x) for x in t.get("grid") or []], "criterion": t.get("criterion")}


def stored_key(result: EvalResult) -> str:
    return _key(
        result.config,
        result.protocol,
        result.config.get("checkpoint_sha256", {}),
        result.provenance.get("data_sha256"),
        versions(result.provenance),
        stored_temperature(result.config),
    )


def unreadable_reason(path: Path) -> str | None:
    """Why a stored result cannot be read, or None when it can (or is absent)."""
    if not (path.exists() or path.is_symlink()):
        return None
    try:
        EvalResult.load(path)
    except (OSError, ValueError, KeyError, TypeError, AttributeError) as e:
        return f"{type(e).__name__}: {e}"
    return None


def is_current(path: Path, key: str) -> bool:
    """Whether ``path`` holds a result made with exactly these settings."""
    if not path.is_file():
        return False
    try:
        return stored_key(EvalResult.load(path)) == key
    except (OSError, ValueError, KeyError, TypeError, AttributeError):
        return False


# ---------------------------------------------------------------------------- running


@dataclass
class Summary:
    ran: list[str] = field(default_factory=list)
    skipped: list[str] = field(default_factory=list)
    failed: list[tuple[str, str]] = field(default_factory=list)


def _calibration_curves(result: EvalResult, stats: dict) -> None:
    """Per scene, the coverage at each level (mean over sampling seeds) in ``extra``."""
    from trajbench.protocols.calibration import calibration_curve

    for scene in result.scenes:
        curves = [
            calibration_curve(st["ece"].rows)
            for (sc, _), st in sorted(stats.items())
            if sc == scene.scene and st.get("ece") is not None
        ]
        if curves:
            scene.extra["calibration_curve"] = {
                f"{p:g}": statistics.fmean(c[p] for c in curves) for p in curves[0]
            }


def _window_count(job: Job, data_root: Path, cache: dict) -> int:
    """Window evaluations a job performs, for the progress bar."""
    if job.protocol == "eth_ucy":
        n = 0
        for s in job.spec.scenes:
            if (s, job.spec.split) not in cache:
                cache[(s, job.spec.split)] = len(load_split(data_root, s, job.spec.split))
            n += cache[(s, job.spec.split)]
            if job.grid is not None:  # the validation sweep
                if (s, "val") not in cache:
                    cache[(s, "val")] = len(load_split(data_root, s, "val"))
                n += cache[(s, "val")] * len(job.grid)
        return n * len(job.spec.seeds)
    if "robot" not in cache:
        from trajbench.bench.robot_eval import robot_rows
        from trajbench.datasets.pamela import load_pamela

        rows = robot_rows(load_pamela(data_root / "pamela"))
        cache["robot"] = sum(len(w) for w in rows.values())
    ckpts = len(SCENES) if job.spec.weights is not None else 1
    return cache["robot"] * ckpts * len(job.spec.seeds)


def run_job(job: Job, data_root: Path, digests: dict[str, str], progress: Callable) -> EvalResult:
    """Evaluate one job and return its result with the job record and calibration."""
    if job.protocol == "robot":
        from trajbench.bench.robot_eval import run_robot

        result = run_robot(job.spec, data_root, include_robot=True, progress=progress)
    else:
        spec = job.spec if job.predictions is None else _predictions_spec(job, data_root)
        stats: dict = {}
        keep = stats if "ece" in spec.metrics else None
        if job.grid is not None:
            from trajbench.bench.temperature import spread_matched_eval

            result = spread_matched_eval(
                spec,
                data_root,
                grid=job.grid,
                criterion=job.criterion or "fde",
                progress=progress,
                keep_stats=keep,
            )
        else:
            result = run_eval(spec, data_root, progress=progress, keep_stats=keep)
        _calibration_curves(result, stats)
        if job.predictions is not None:  # as `trajbench eval --predictions` records it
            result.config["predictions"] = str(job.predictions)
            result.provenance["model_source"] = {
                "predictions": str(job.predictions),
                "version": spec.predictor.meta.version or None,
            }
            result.weights = f"predictions:{job.predictions}"
    result.config["checkpoint_sha256"] = digests
    result.config["paper_job"] = {"name": job.name, "train_seed": job.train_seed}
    if job.folder is not None:
        result.config["paper_job"]["folder"] = job.folder
    return result


def _predictions_spec(job: Job, data_root: Path) -> EvalSpec:
    """The job's spec with its folder's ``FilePredictions`` as the predictor."""
    from dataclasses import replace

    from trajbench.models.file_predictions import FilePredictions

    spec = job.spec
    windows = {s: load_split(data_root, s, spec.split, strict=spec.strict) for s in spec.scenes}
    predictor = FilePredictions(job.predictions, windows)
    options = dict(spec.options)
    if predictor.meta.has_gaussian:
        # a file holds K samples; metrics that draw more (kde_nll) draw them from its Gaussians
        options.setdefault("draw_source", "gaussian")
    return replace(spec, predictor=predictor, options=options, model=predictor.meta.name)


def run_latent_job(job: LatentJob, data_root: Path, reports: Path) -> None:
    """Latent diagnostics of the run's checkpoint; written to ``results/latent``."""
    from trajbench.cli.latent_cmd import measure

    cfg = job.config()
    diag = measure(
        job.run.model,
        str(job.run.checkpoints[job.scene]),
        job.scene,
        data_root,
        split=job.split,
        num_samples=job.num_samples,
        seed=job.seed,
        batch_size=job.batch_size,
        overrides=cfg["overrides"],
    )
    files = split_files(data_root, job.scene, job.split)
    doc = {
        "config": cfg,
        "diagnostics": diag,
        "provenance": provenance(
            config=cfg, data_sha256=data_checksums(files, root=data_root), seeds=[job.seed]
        ),
    }
    atomic_write_json(job.path(reports), doc)


def run_paired_job(
    job: PairedJob, data_root: Path, reports: Path, progress: Callable | None = None
) -> None:
    """The paired bootstrap of ``job``; written to ``results/paired``."""
    from trajbench.cli.compare_cmd import Side, compare_models

    cfg = job.config()
    rows = compare_models(
        Side(job.a.model, job.a.weights_spec(reports), cfg["overrides_a"]),
        Side(job.b.model, job.b.weights_spec(reports), cfg["overrides_b"]),
        job.scenes,
        data_root,
        k=job.k,
        seed=job.seed,
        metrics=job.metrics,
        bootstrap=job.bootstrap,
        level=job.level,
        progress=progress,
    )
    files = [f for s in job.scenes for f in split_files(data_root, s, "test")]
    doc = {
        "config": cfg,
        "rows": rows,
        "provenance": provenance(
            config=cfg, data_sha256=data_checksums(files, root=data_root), seeds=[job.seed]
        ),
    }
    atomic_write_json(job.path(reports), doc)


def paired_is_current(job: PairedJob, reports: Path, data_root: Path | None = None) -> bool:
    """Same config and, given ``data_root``, the same test files' bytes."""
    files = None
    if data_root is not None:
        try:
            files = [f for s in job.scenes for f in split_files(data_root, s, "test")]
        except (OSError, ValueError):
            return False  # running it reports the data problem
    return _config_matches(job.path(reports), job.config(), files, data_root)


def _config_matches(
    path: Path,
    config: dict[str, Any],
    files: list[Path] | None = None,
    data_root: Path | None = None,
) -> bool:
    if not path.is_file():
        return False
    try:
        with open(path) as f:
            doc = json.load(f)
        if _canonical(doc.get("config")) != _canonical(config):
            return False
        if versions(doc.get("provenance")) != CURRENT_VERSIONS:
            return False
        if files is None:
            return True
        stored = (doc.get("provenance") or {}).get("data_sha256")
        return stored == data_checksums(files, root=data_root)
    except (OSError, ValueError, AttributeError):
        return False


def latent_is_current(job: LatentJob, reports: Path, data_root: Path | None = None) -> bool:
    """Same config and, given ``data_root``, the same split files' bytes."""
    files = None
    if data_root is not None:
        try:
            files = split_files(data_root, job.scene, job.split)
        except (OSError, ValueError):
            return False  # running it reports the data problem
    return _config_matches(job.path(reports), job.config(), files, data_root)


def failure_path(reports: Path, protocol: str, name: str) -> Path:
    """Where the last failed evaluation of a job is recorded (see ``recompute``)."""
    return under(reports, "results", "failed", f"{protocol}.{name}.json", what="record")


def recompute(
    plan: Plan,
    reports: Path,
    data_root: Path,
    *,
    force: bool = False,
    progress: bool = True,
    log: Callable[[str], None] = print,
) -> Summary:
    """Run every job of ``plan`` whose stored result is missing or stale (all if force).

    Each result is written atomically as soon as it is done; a failing job is reported
    and the others still run.
    """
    summary = Summary()
    todo: list[tuple[Job, dict[str, str]]] = []
    for job in plan.jobs:
        try:
            digests = checkpoint_digests(job, data_root)
            data = data_digests(job, data_root)
        except FileNotFoundError as e:
            summary.failed.append((job.name, str(e)))
            continue
        path = job.path(reports)
        if not force and is_current(path, job_key(job, digests, data)):
            summary.skipped.append(f"{job.where}/{job.name}")
        else:
            reason = unreadable_reason(path)
            if reason is not None:
                log(f"recomputing {path}: the stored result cannot be read ({reason})")
            todo.append((job, digests))
    counts: dict = {}
    total = sum(_window_count(j, data_root, counts) for j, _ in todo)
    with tqdm(total=total, unit="win", disable=not progress, file=sys.stderr) as bar:
        for job, digests in todo:
            bar.set_description(f"{job.where}/{job.name}")
            failure = failure_path(reports, job.where, job.name)
            try:
                result = run_job(job, data_root, digests, bar.update)
                result.save(job.path(reports))
            except (FileNotFoundError, ValueError, KeyError, RuntimeError) as e:
                error = f"{type(e).__name__}: {e}"
                summary.failed.append((f"{job.where}/{job.name}", error))
                # kept for the report, so a missing row says why; cleared on success
                record = {"job": job.name, "protocol": job.where, "error": error}
                atomic_write_json(failure, record)
                continue
            failure.unlink(missing_ok=True)
            summary.ran.append(f"{job.where}/{job.name}")
            bar.write(f"wrote {job.path(reports)}")
        doc_jobs = [("latent", j, latent_is_current, run_latent_job) for j in plan.latent]
        doc_jobs += [("paired", j, paired_is_current, run_paired_job) for j in plan.paired]
        for kind, job, is_current_doc, run_doc in doc_jobs:
            name = f"{kind}/{job.name}"
            if not force and is_current_doc(job, reports, data_root):
                summary.skipped.append(name)
                continue
            bar.set_description(name)
            try:
                run_doc(job, data_root, reports)
            except (FileNotFoundError, ValueError, KeyError, RuntimeError) as e:
                summary.failed.append((name, f"{type(e).__name__}: {e}"))
                continue
            summary.ran.append(name)
            bar.write(f"wrote {job.path(reports)}")
    return summary
