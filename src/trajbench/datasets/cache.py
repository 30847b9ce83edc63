"""Window cache keyed on everything that made it: file bytes, window params, code version.

An entry is a ``torch.save`` of plain tensors and ints (loads with ``weights_only=True``),
written atomically. Its file name says what made it; the full key is stored inside and
checked on load, so a stale, foreign or corrupt entry is rebuilt, never trusted.
"""

from __future__ import annotations

import io
import os
import warnings
from pathlib import Path
from typing import Any

import numpy as np
import torch

from trajbench.atomic import atomic_write_bytes

# file_sha256 lives in the light datasets.digest; callers still import it from here
from trajbench.datasets.digest import file_sha256 as file_sha256
from trajbench.datasets.digest import sha256_bytes
from trajbench.datasets.parse import parse_trajectory
from trajbench.datasets.windows import DEFAULT_PARAMS, WindowParams, WindowTable, window_table

# Bump whenever parsing or windowing changes what a file produces.
# 2: strict numbers, whole in-range frames/ids, bounded positions (issue 16).
# 3: entries also carry the displacements subtracted in float64, as upstream (issue 14).
# 4: entries also carry the unrounded float64 positions (Social-Implicit, issue 24).
CODE_VERSION = 4
_TENSORS = ("positions", "agent_ids", "counts", "start_frames", "rel", "positions64")


def cache_root() -> Path:
    """``$TRAJBENCH_CACHE``, else ``~/.cache/trajbench``; read at call time."""
    env = os.environ.get("TRAJBENCH_CACHE")
    return Path(env).expanduser() if env else Path.home() / ".cache" / "trajbench"


def cache_key(sha256: str, params: WindowParams, delimiter: str = "whitespace") -> dict[str, Any]:
    key = {
        "sha256": sha256,
        "obs_len": params.obs_len,
        "pred_len": params.pred_len,
        "min_agents": params.min_agents,
        "strict": params.strict,
        "code_version": CODE_VERSION,
    }
    # only another reader joins the key, so that every ETH/UCY entry keeps its name and key
    if delimiter != "whitespace":
        key["delimiter"] = delimiter
    return key


def cache_path(name: str, sha256: str, params: WindowParams, delimiter: str = "whitespace") -> Path:
    """E.g. ``windows/biwi_eth-cf8d3fd342a1-obs8-pred12-min2-span-v1.pt``."""
    mode = "strict" if params.strict else "span"
    if delimiter != "whitespace":
        mode += f"-{delimiter}"
    stem = Path(name).stem
    file = (
        f"{stem}-{sha256[:12]}-obs{params.obs_len}-pred{params.pred_len}"
        f"-min{params.min_agents}-{mode}-v{CODE_VERSION}.pt"
    )
    return cache_root() / "windows" / file


def _load_entry(path: Path, key: dict[str, Any], params: WindowParams) -> WindowTable | None:
    if not path.is_file():
        return None
    try:
        entry = torch.load(path, map_location="cpu", weights_only=True)
        if entry["key"] != key:
            raise ValueError("key mismatch")
        table = WindowTable(**{name: entry[name] for name in _TENSORS}, obs_len=entry["obs_len"])
        _check_table(table, params)
        return table
    except Exception as e:  # any unreadable or inconsistent entry is rebuilt
        warnings.warn(f"rebuilding cache entry {path}: {e}", stacklevel=3)
        return None


def _check_table(t: WindowTable, params: WindowParams) -> None:
    n = t.agent_ids.numel()
    for name in ("positions", "rel"):
        x = getattr(t, name)
        if x.dtype != torch.float32 or tuple(x.shape) != (params.seq_len, n, 2):
            raise ValueError(f"{name} have shape {tuple(x.shape)}")
    p64 = t.positions64
    if p64 is None or p64.dtype != torch.float64 or p64.shape != t.positions.shape:
        raise ValueError("positions64 missing or of another shape")
    if int(t.counts.sum()) != n or t.counts.numel() != t.start_frames.numel():
        raise ValueError("window counts do not match the agents")
    finite = all(np.isfinite(x.numpy()).all() for x in (t.positions, t.rel, p64))
    if t.obs_len != params.obs_len or not finite:
        raise ValueError("inconsistent contents")


def _save_entry(path: Path, key: dict[str, Any], table: WindowTable) -> None:
    entry = {"key": key, "obs_len": table.obs_len}
    entry.update({name: getattr(table, name) for name in _TENSORS})
    buf = io.BytesIO()
    torch.save(entry, buf)
    try:
        atomic_write_bytes(path, buf.getvalue())
    except OSError as e:  # a read-only cache must not stop anyone from loading data
        warnings.warn(f"could not write cache entry {path}: {e}", stacklevel=3)


def cached_window_table(
    path: str | os.PathLike,
    params: WindowParams = DEFAULT_PARAMS,
    *,
    use_cache: bool = True,
    rebuild: bool = False,
    delimiter: str = "whitespace",
) -> WindowTable:
    """Windows of one file, from the cache when an entry with the same key exists;
    ``delimiter`` is the file's dataset's (``datasets.description``)."""
    path = Path(path)
    data = path.read_bytes()
    if not use_cache:
        return window_table(parse_trajectory(data, path, delimiter), params)
    sha = sha256_bytes(data)
    key = cache_key(sha, params, delimiter)
    entry_path = cache_path(path.name, sha, params, delimiter)
    table = None if rebuild else _load_entry(entry_path, key, params)
    if table is None:
        table = window_table(parse_trajectory(data, path, delimiter), params)
        _save_entry(entry_path, key, table)
    return table
