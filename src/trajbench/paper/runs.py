"""Trained checkpoints of a spec row: ``runs/<folder>/<scene>/seed<k>/best/``.

A row with ``[row.train]`` has its runs in ``runs/<row>/`` (its training seeds and
scenes); a row with ``runs = "<folder>"`` evaluates whatever another tool (``trajbench
refit-prior``) wrote there. A run still training (or stopped before its last epoch) is
left out unless ``unfinished``: its ``best/`` is a moving target.
"""

from __future__ import annotations

import json
import re
import sys
from collections.abc import Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

from trajbench.datasets.scenes import SCENES
from trajbench.paper.spec import BenchmarkSpec, SpecRow
from trajbench.protocols.results import EvalResult

if sys.version_info >= (3, 11):
    import tomllib
else:  # pragma: no cover
    import tomli as tomllib

_SEED_DIR = re.compile(r"seed(\d+)$")
_SEED_IN_SPEC = re.compile(r"/seed(\d+)/")


@dataclass(frozen=True)
class Run:
    """One training seed of a row: its ``best/`` folder per scene, under
    ``runs/<folder>/`` (the row's ``run_folder``; a run found by folder alone: the model)."""

    model: str
    seed: int
    checkpoints: dict[str, Path]
    folder: str | None = None  # None: the model's name
    row_name: str | None = None  # the spec row (None: the folder)

    @property
    def row(self) -> str:
        """The spec row the run belongs to: what its jobs are named after."""
        return self.row_name or self.folder or self.model

    @property
    def name(self) -> str:
        return f"{self.row}.seed{self.seed}"

    def weights_spec(self, reports: Path) -> str:
        """``<reports>/runs/<folder>/{scene}/seed<k>/best``, as ``bench.weights`` reads it."""
        folder = self.folder or self.model
        return (
            Path(reports) / "runs" / folder / "{scene}" / f"seed{self.seed}" / "best"
        ).as_posix()

    def overrides(self) -> dict[str, Any]:
        """The ``model_kwargs`` the run was trained with that are equal across its scenes.

        A value that differs by scene (Social-Implicit's ``noise_weight``: ETH's is not the
        other scenes') is left out: each scene's checkpoint supplies its own, since
        ``create_model`` applies a checkpoint's stored ``model_kwargs`` before options.
        """
        found = [checkpoint_model_kwargs(path) for path in self.checkpoints.values()]
        if not found:
            return {}
        shared = {}
        for key, value in found[0].items():
            encoded = json.dumps(value, sort_keys=True)
            if all(key in kw and json.dumps(kw[key], sort_keys=True) == encoded for kw in found):
                shared[key] = value
        return shared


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


def run_finished(model: str, folder: str, scene: str, seed: int, reports: Path) -> bool:
    """Whether a campaign run trained all its epochs and is not running
    (``campaign.finished``)."""
    from trajbench.train.campaign import Run as CampaignRun
    from trajbench.train.campaign import finished

    run = CampaignRun(model, scene, seed, folder=None if folder == model else folder)
    return finished(run, Path(reports))


def ordered(scenes) -> list[str]:
    """ETH/UCY's scenes in their order, then any other dataset's as given."""
    return [s for s in SCENES if s in scenes] + [s for s in scenes if s not in SCENES]


def _seed_folders(root: Path) -> list[tuple[int, Path]]:
    found = []
    for d in sorted(root.glob("seed*")) if root.is_dir() else []:
        m = _SEED_DIR.match(d.name)
        if m:
            found.append((int(m.group(1)), d))
    return found


def row_runs(
    row: SpecRow, reports: Path, *, unfinished: bool = False, scenes: Sequence[str] | None = None
) -> list[Run]:
    """The row's runs with at least one usable checkpoint, by training seed; ``scenes``
    (a fixed-split dataset's) replaces the row's own."""
    folder = row.run_folder
    if folder is None:
        return []
    root = Path(reports) / "runs" / folder
    if row.train is not None:
        scenes = scenes or row.scenes or row.train.scenes
        seeds = row.train.seeds
    else:  # another tool's folder: whatever it holds
        scenes = scenes or row.scenes or SCENES
        seeds = tuple(sorted({s for sc in scenes for s, _ in _seed_folders(root / sc)}))
    out = []
    for seed in seeds:
        ckpts = {}
        for scene in ordered(scenes):
            best = root / scene / f"seed{seed}" / "best"
            if (best / "weights.pt").is_file() and (
                unfinished or run_finished(row.model, folder, scene, seed, reports)
            ):
                ckpts[scene] = best
        if ckpts:
            out.append(
                Run(row.model, seed, ckpts, None if folder == row.model else folder, row.name)
            )
    return out


def spec_runs(spec: BenchmarkSpec, reports: Path, *, unfinished: bool = False) -> list[Run]:
    """Every run of the spec's rows, in row order then seed."""
    return [run for row in spec.rows for run in row_runs(row, reports, unfinished=unfinished)]


def find_runs(reports: Path, *, unfinished: bool = False) -> list[Run]:
    """Every ``runs/<model>/<scene>/seed<k>/best/`` under ``reports``, whatever its folder
    (named after its model), grouped by (folder, seed): for tools that look at a
    reports folder without a spec."""
    root = Path(reports) / "runs"
    found: dict[tuple[str, int], dict[str, Path]] = {}
    for model_dir in sorted(p for p in root.iterdir() if p.is_dir()) if root.is_dir() else []:
        for scene in SCENES:
            for seed, seed_dir in _seed_folders(model_dir / scene):
                best = seed_dir / "best"
                if (best / "weights.pt").is_file() and (
                    unfinished or run_finished(model_dir.name, model_dir.name, scene, seed, reports)
                ):
                    found.setdefault((model_dir.name, seed), {})[scene] = best
    return [Run(m, s, found[(m, s)]) for m, s in sorted(found)]


def train_seed_of(result: EvalResult) -> int | None:
    """The training seed behind a result (from its job record or its weights spec)."""
    job = result.config.get("paper_job") or {}
    if job.get("train_seed") is not None:
        return int(job["train_seed"])
    m = _SEED_IN_SPEC.search(result.weights or "")
    return int(m.group(1)) if m else None
