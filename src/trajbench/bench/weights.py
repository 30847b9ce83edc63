"""Resolve a ``--weights`` spec to the checkpoint of one scene.

A spec is ``official`` (the authors' Social-STGCNN checkpoints, looked up in
``$TRAJBENCH_REFERENCE`` or ``<data root>/../reference/social-stgcnn-official``), a
file (used for every scene), or a directory holding one checkpoint per scene as
``<scene>.pth``/``<scene>.pt`` files or ``<scene>/`` checkpoint directories. ``{scene}``
in a spec is replaced by the scene name.
"""

from __future__ import annotations

import os
from pathlib import Path

OFFICIAL = "official"


def official_dir(data_root: Path) -> Path:
    env = os.environ.get("TRAJBENCH_REFERENCE")
    return Path(env) if env else data_root.resolve().parent / "reference" / "social-stgcnn-official"


def resolve_weights(spec: str | None, scene: str, data_root: Path) -> str | None:
    if spec is None or spec == "none":
        return None
    if spec == OFFICIAL:
        path = official_dir(data_root) / f"{scene}.pth"
        if not path.is_file():
            raise FileNotFoundError(
                f"official checkpoint for {scene!r} not found at {path}; set TRAJBENCH_REFERENCE "
                "to the folder holding <scene>.pth"
            )
        return str(path)
    path = Path(spec.replace("{scene}", scene))
    if path.is_file():
        return str(path)
    if path.is_dir():
        if (path / "weights.pt").is_file():
            return str(path)
        for cand in (path / f"{scene}.pth", path / f"{scene}.pt", path / scene):
            if cand.exists():
                return str(cand)
        raise FileNotFoundError(f"no checkpoint for scene {scene!r} in {path}")
    raise FileNotFoundError(f"weights {spec!r} not found (a file, a directory, or 'official')")
