"""Predictions written by any program, scored as a predictor (``eval --predictions DIR``).

``DIR/<scene>.npz`` (or ``DIR/<scene>.jsonl``) holds, per window id of
``trajbench export-windows``, ``samples`` (S, 12, V, 2) absolute positions and
optionally one bivariate Gaussian mixture over per-step displacements: ``mu`` and
``sigma`` (M, 12, V, 2), ``rho`` (M, 12, V). ``DIR/meta.json`` may name the model.
The format is in docs/plugins.md.

``FilePredictions`` answers a batch by looking each window up in the files; batches do
not carry ids, so a window is recognised by its observed positions (the exact float32
values the evaluation reads), which identify it within its split.
"""

from __future__ import annotations

import json
from collections.abc import Mapping, Sequence
from pathlib import Path
from typing import Any

import numpy as np
import torch

from trajbench.datasets.export import window_ids
from trajbench.datasets.window import Window
from trajbench.models.base import BivariateGaussian, ModelMeta, Prediction

META_FILE = "meta.json"
GAUSSIAN_KEYS = ("mu", "sigma", "rho")
MAX_LISTED = 5


class PredictionFileError(ValueError):
    """A prediction file that cannot be scored; the message names the file and window."""


def _listed(ids: Sequence[str]) -> str:
    more = f" and {len(ids) - MAX_LISTED} more" if len(ids) > MAX_LISTED else ""
    return ", ".join(repr(i) for i in list(ids)[:MAX_LISTED]) + more


def prediction_file(directory: Path, scene: str) -> Path:
    for suffix in (".npz", ".jsonl"):
        path = directory / f"{scene}{suffix}"
        if path.is_file():
            return path
    raise FileNotFoundError(
        f"no predictions for scene {scene!r} in {directory}: expected {scene}.npz or "
        f"{scene}.jsonl (docs/plugins.md), made for the windows of `trajbench "
        f"export-windows --scene {scene}`"
    )


def scenes_in(directory: str | Path, candidates: Sequence[str]) -> list[str]:
    d = Path(directory)
    return [s for s in candidates if (d / f"{s}.npz").is_file() or (d / f"{s}.jsonl").is_file()]


def read_prediction_file(path: Path) -> dict[str, dict[str, np.ndarray]]:
    """window id -> {"samples": ..., optional "mu", "sigma", "rho"} (float64 arrays)."""
    out: dict[str, dict[str, np.ndarray]] = {}
    if path.suffix == ".npz":
        with np.load(path, allow_pickle=False) as z:
            for key in z.files:
                field, sep, wid = key.partition("/")
                if not sep or field not in ("samples", *GAUSSIAN_KEYS):
                    raise PredictionFileError(
                        f"{path}: array {key!r} is not named '<field>/<window id>' with field "
                        f"samples, {', '.join(GAUSSIAN_KEYS)}"
                    )
                out.setdefault(wid, {})[field] = np.asarray(z[key], dtype=np.float64)
        return out
    with open(path) as f:
        for lineno, line in enumerate(f, 1):
            if not line.strip():
                continue
            try:
                rec = json.loads(line)
                wid = rec.pop("id")
                arrays = {k: np.asarray(v, dtype=np.float64) for k, v in rec.items()}
            except (ValueError, KeyError, TypeError) as e:
                raise PredictionFileError(
                    f"{path}:{lineno}: expected a JSON object with 'id' and 'samples' "
                    f"(and optionally {', '.join(GAUSSIAN_KEYS)}): {e}"
                ) from e
            unknown = sorted(set(arrays) - {"samples", *GAUSSIAN_KEYS})
            if unknown:
                raise PredictionFileError(f"{path}:{lineno}: unknown field(s) {', '.join(unknown)}")
            if wid in out:
                raise PredictionFileError(f"{path}:{lineno}: window {wid!r} appears twice")
            out[wid] = arrays
    return out


def _check_window(path: Path, wid: str, w: Window, arrays: dict[str, np.ndarray]) -> None:
    pred_len = w.positions.shape[0] - w.obs_len
    v = w.num_agents
    if "samples" not in arrays:
        raise PredictionFileError(f"{path}: window {wid!r} has no samples")
    s = arrays["samples"]
    if s.ndim != 4 or s.shape[1:] != (pred_len, v, 2) or s.shape[0] < 1:
        raise PredictionFileError(
            f"{path}: window {wid!r}: samples have shape {s.shape}, expected "
            f"(S, {pred_len}, {v}, 2): S samples, {pred_len} future steps, its {v} agents in "
            "the export's agent_ids order, (x, y) in metres"
        )
    given = [k for k in GAUSSIAN_KEYS if k in arrays]
    if not given:
        return
    if len(given) != len(GAUSSIAN_KEYS):
        raise PredictionFileError(
            f"{path}: window {wid!r} has {', '.join(given)} but a Gaussian needs "
            f"all of {', '.join(GAUSSIAN_KEYS)}"
        )
    mu, sigma, rho = (arrays[k] for k in GAUSSIAN_KEYS)
    m = mu.shape[0] if mu.ndim == 4 else -1
    want = {"mu": (m, pred_len, v, 2), "sigma": (m, pred_len, v, 2), "rho": (m, pred_len, v)}
    for k in GAUSSIAN_KEYS:
        if m < 1 or arrays[k].shape != want[k]:
            raise PredictionFileError(
                f"{path}: window {wid!r}: {k} has shape {arrays[k].shape}, expected "
                f"(M, {', '.join(str(d) for d in want[k][1:])}) with M mixture components"
            )
    real = np.asarray(w.scored.tolist(), dtype=bool)
    if not (sigma[:, :, real] > 0).all() or not (np.abs(rho[:, :, real]) < 1).all():
        raise PredictionFileError(
            f"{path}: window {wid!r}: sigma must be > 0 and |rho| < 1 for every scored agent"
        )


class FilePredictions:
    """A predictor that reads its answers from a directory of prediction files."""

    def __init__(self, directory: str | Path, windows_by_scene: Mapping[str, Sequence[Window]]):
        self.directory = Path(directory)
        if not self.directory.is_dir():
            raise FileNotFoundError(f"predictions folder {self.directory} does not exist")
        self._by_obs: dict[bytes, dict[str, np.ndarray]] = {}
        self.num_samples: int | None = None
        has_gaussian: set[bool] = set()
        components: set[int] = set()
        for scene, windows in windows_by_scene.items():
            path = prediction_file(self.directory, scene)
            preds = read_prediction_file(path)
            ids = window_ids(windows)
            missing = [i for i in ids if i not in preds]
            extra = sorted(set(preds) - set(ids))
            if missing or extra:
                parts = []
                if missing:
                    parts.append(f"{len(missing)} window(s) missing: {_listed(missing)}")
                if extra:
                    parts.append(f"{len(extra)} id(s) that are no window of the split: "
                                 f"{_listed(extra)}")  # fmt: skip
                raise PredictionFileError(
                    f"{path}: {'; '.join(parts)}. Predict exactly the windows of `trajbench "
                    f"export-windows --scene {scene}` for the split evaluated"
                )
            for wid, w in zip(ids, windows, strict=True):
                arrays = preds[wid]
                _check_window(path, wid, w, arrays)
                has_gaussian.add("mu" in arrays)
                if "mu" in arrays:
                    components.add(arrays["mu"].shape[0])
                s = arrays["samples"].shape[0]
                self.num_samples = s if self.num_samples is None else min(self.num_samples, s)
                self._by_obs.setdefault(_obs_key(w.obs), arrays)
        if len(has_gaussian) > 1 or len(components) > 1:
            raise PredictionFileError(
                f"{self.directory}: give a Gaussian with the same number of components for "
                "every window, or for none"
            )
        self.meta = self._meta(bool(has_gaussian and has_gaussian.pop()))

    def _meta(self, has_gaussian: bool) -> ModelMeta:
        info: dict[str, Any] = {}
        path = self.directory / META_FILE
        if path.is_file():
            with open(path) as f:
                info = json.load(f)
        allowed = {"name", "description", "paper", "version", "source", "license"}
        unknown = sorted(set(info) - allowed)
        if unknown:
            raise PredictionFileError(
                f"{path}: unknown key(s) {', '.join(unknown)}; "
                f"allowed: {', '.join(sorted(allowed))}"
            )
        return ModelMeta(
            name=str(info.get("name", f"predictions:{self.directory.name}")),
            description=str(info.get("description", f"predictions read from {self.directory}")),
            paper=str(info.get("paper", "")),
            has_gaussian=has_gaussian,
            version=str(info.get("version", "")),
            source=str(info.get("source", "")),
            license=str(info.get("license", "")),
        )

    def predict(self, batch, *, num_samples: int, **_: Any) -> Prediction:
        """The stored answers of the batch's windows; the noise source is not used."""
        if self.num_samples is not None and num_samples > self.num_samples:
            raise PredictionFileError(
                f"{self.directory}: {num_samples} samples per window are needed but the files "
                f"hold {self.num_samples}; write at least that many (a metric drawing more "
                'samples than K can use the Gaussian: --metric-option draw_source="gaussian")'
            )
        b, t_pred, v = batch.batch_size, batch.pred_len, batch.max_agents
        last = batch.last_obs
        samples = last[None, :, None].expand(num_samples, b, t_pred, v, 2).clone()
        rows = []
        for i in range(b):
            n = int(batch.mask[i].sum())
            arrays = self._by_obs.get(_obs_key(batch.obs[i, :, :n]))
            if arrays is None:
                raise PredictionFileError(
                    f"{self.directory}: batch row {i} is no window of the prediction files "
                    "(its observed positions match none)"
                )
            rows.append((n, arrays))
            samples[:, i, :, :n] = torch.from_numpy(arrays["samples"][:num_samples]).to(last)
        return Prediction(samples=samples, gaussian=self._gaussian(rows, b, t_pred, v, last))

    def _gaussian(self, rows, b, t_pred, v, like) -> BivariateGaussian | None:
        if not self.meta.has_gaussian:
            return None
        m = rows[0][1]["mu"].shape[0]
        mu = torch.zeros(m, b, t_pred, v, 2).to(like)
        sigma = torch.ones(m, b, t_pred, v, 2).to(like)
        rho = torch.zeros(m, b, t_pred, v).to(like)
        for i, (n, arrays) in enumerate(rows):
            mu[:, i, :, :n] = torch.from_numpy(arrays["mu"]).to(like)
            sigma[:, i, :, :n] = torch.from_numpy(arrays["sigma"]).to(like)
            rho[:, i, :, :n] = torch.from_numpy(arrays["rho"]).to(like)
        return BivariateGaussian(mu, sigma, rho)


def _obs_key(obs: torch.Tensor) -> bytes:
    return obs.detach().to("cpu", torch.float32).contiguous().numpy().tobytes()
