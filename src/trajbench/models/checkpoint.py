"""Checkpoints: a plain state_dict (``weights.pt``) plus JSON metadata, no pickled objects.

A checkpoint is a directory holding ``weights.pt`` (loadable with
``torch.load(..., weights_only=True)``), ``meta.json`` (config, epoch, provenance) and
``config.toml``. A bare ``.pt``/``.pth`` state_dict file (as upstream ships) also loads.
"""

from __future__ import annotations

import io
import json
from pathlib import Path
from typing import Any

import torch

from trajbench.atomic import atomic_write_bytes, atomic_write_json, atomic_write_text

WEIGHTS_FILE = "weights.pt"
META_FILE = "meta.json"
CONFIG_FILE = "config.toml"


def save_checkpoint(
    directory: str | Path,
    state_dict: dict[str, torch.Tensor],
    meta: dict[str, Any],
    config_toml: str | None = None,
) -> Path:
    directory = Path(directory)
    buf = io.BytesIO()
    torch.save({k: v.detach().cpu().clone() for k, v in state_dict.items()}, buf)
    atomic_write_bytes(directory / WEIGHTS_FILE, buf.getvalue())
    if config_toml is not None:
        atomic_write_text(directory / CONFIG_FILE, config_toml)
    atomic_write_json(directory / META_FILE, meta)
    return directory


def load_state_dict(path: str | Path) -> dict[str, torch.Tensor]:
    path = Path(path)
    file = path / WEIGHTS_FILE if path.is_dir() else path
    if not file.is_file():
        raise FileNotFoundError(
            f"no checkpoint at {file} (expected a state_dict file or a "
            f"directory holding {WEIGHTS_FILE})"
        )
    return torch.load(file, map_location="cpu", weights_only=True)


def load_meta(path: str | Path) -> dict[str, Any]:
    path = Path(path)
    meta = path / META_FILE if path.is_dir() else path.with_name(META_FILE)
    if not meta.is_file():
        return {}
    with open(meta) as f:
        return json.load(f)


def stored_model_kwargs(path: str | Path) -> dict[str, Any]:
    """The ``model_kwargs`` a checkpoint was trained with (``meta.json``), else ``{}``.

    Applied by ``create_model`` before explicit options, so a checkpoint trained with
    ``model_kwargs={hidden=32}`` builds the model it fits without repeating them.
    """
    try:
        meta = load_meta(path)
    except (OSError, ValueError):
        return {}
    config = meta.get("config") if isinstance(meta, dict) else None
    kwargs = config.get("model_kwargs") if isinstance(config, dict) else None
    return dict(kwargs) if isinstance(kwargs, dict) else {}
