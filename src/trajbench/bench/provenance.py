"""Where a number came from: code version, machine, software, data."""

from __future__ import annotations

import datetime as dt
import os
import platform
import subprocess
from pathlib import Path
from typing import Any

import torch

import trajbench


def git_commit() -> dict[str, Any]:
    """Commit of the trajbench checkout, and whether the tree had local changes."""
    here = Path(trajbench.__file__).resolve().parent
    try:
        sha = subprocess.run(
            ["git", "rev-parse", "HEAD"], cwd=here, capture_output=True, text=True, check=True
        ).stdout.strip()
        dirty = subprocess.run(
            ["git", "status", "--porcelain", "--untracked-files=no"],
            cwd=here,
            capture_output=True,
            text=True,
            check=True,
        ).stdout.strip()
        return {"commit": sha, "dirty": bool(dirty)}
    except (OSError, subprocess.CalledProcessError):
        return {"commit": "unknown", "dirty": None}


def cpu_model() -> str:
    try:
        for line in Path("/proc/cpuinfo").read_text().splitlines():
            if line.startswith("model name"):
                return line.split(":", 1)[1].strip()
    except OSError:
        pass
    return platform.processor() or "unknown"


def machine() -> dict[str, Any]:
    return {
        "platform": platform.platform(),
        "cpu": cpu_model(),
        "cpu_count": os.cpu_count(),
        "torch_threads": torch.get_num_threads(),
        "python": platform.python_version(),
    }


def provenance(
    *, config: dict[str, Any], data_sha256: dict[str, str], seeds: list[int]
) -> dict[str, Any]:
    return {
        **git_commit(),
        "trajbench_version": trajbench.__version__,
        "torch_version": torch.__version__,
        "machine": machine(),
        "seeds": seeds,
        "config": config,
        "data_sha256": data_sha256,
        "created": dt.datetime.now(dt.timezone.utc).isoformat(timespec="seconds"),
    }
