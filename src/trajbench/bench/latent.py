"""Latent diagnostics of one checkpoint on one scene's split
(``protocols.latent.latent_diagnostics``): what ``trajbench latent`` prints and what
``trajbench paper`` records for a spec row with ``latent = true``."""

from __future__ import annotations

from pathlib import Path
from typing import Any

from trajbench.bench.weights import load_model
from trajbench.datasets.scenes import load_split


class NoLatentError(ValueError):
    """The model has no latent to diagnose (no encode_prior/encode_posterior/decode)."""


def measure(
    model_name: str,
    weights: str,
    scene: str,
    data_root: Path,
    *,
    split: str = "val",
    num_samples: int = 20,
    seed: int = 0,
    batch_size: int = 128,
    overrides: dict[str, Any] | None = None,
) -> dict[str, Any]:
    """``LatentDiagnostics.to_dict()`` of one checkpoint on one scene's split."""
    import torch

    from trajbench.datasets.batch import collate
    from trajbench.protocols.evaluate import prediction_groups
    from trajbench.protocols.latent import latent_diagnostics

    model = load_model(model_name, weights, overrides)  # one-line errors (issue 16)
    if not hasattr(model, "encode_posterior"):
        raise NoLatentError(f"{model_name} has no latent (encode_prior/encode_posterior/decode)")
    windows = load_split(data_root, scene, split)
    # evaluation's fixed prediction groups (all 20 frames' graphs: the posterior needs
    # them), so the numbers do not depend on batch_size (kept for old command lines)
    del batch_size
    groups = (collate([windows[i] for i in g]) for g in prediction_groups(windows))
    diag = latent_diagnostics(
        model,
        groups,
        generator=torch.Generator().manual_seed(seed),
        num_samples=num_samples,
    )
    return diag.to_dict()
