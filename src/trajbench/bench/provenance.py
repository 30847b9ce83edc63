"""Where a number came from: code version, machine, software, data."""

from __future__ import annotations

import datetime as dt
import os
import platform
import socket
import subprocess
from pathlib import Path
from typing import Any

import torch

import trajbench
from trajbench.datasets import PIPELINE_VERSION
from trajbench.protocols.evaluate import EVAL_PROTOCOL_VERSION

# Outputs, not code: a campaign rewrites tracked files here all the time, and counting
# them would mark every result made while training as dirty.
OUTPUT_DIRS = ("reports/",)
MAX_DIRTY_FILES = 20
# set by a campaign executor for the runs it starts: its name for the worker (a Ray node id)
WORKER_ENV = "TRAJBENCH_WORKER"


def git_commit() -> dict[str, Any]:
    """Commit of the trajbench checkout, and the code files changed since it."""
    return git_state(Path(trajbench.__file__).resolve().parent)


def git_state(where: Path) -> dict[str, Any]:
    """``commit`` (HEAD of the repository holding ``where``), ``dirty`` (tracked files
    outside ``OUTPUT_DIRS`` differ from it) and ``dirty_files`` (the first of them)."""
    try:
        sha = _git(where, "rev-parse", "HEAD").strip()
        status = _git(where, "status", "--porcelain", "--untracked-files=no")
    except (OSError, subprocess.CalledProcessError):
        return {"commit": "unknown", "dirty": None}
    # porcelain lines: "XY path" or "XY old -> new", paths relative to the repository root
    paths = [line[3:].split(" -> ")[-1] for line in status.splitlines() if line.strip()]
    code = sorted(p for p in paths if not p.startswith(OUTPUT_DIRS))
    return {"commit": sha, "dirty": bool(code), "dirty_files": code[:MAX_DIRTY_FILES]}


def _git(where: Path, *args: str) -> str:
    return subprocess.run(
        ["git", *args], cwd=where, capture_output=True, text=True, check=True
    ).stdout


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


def worker() -> dict[str, Any]:
    """Who is training: the hostname, and the executor's worker name where it set one."""
    out: dict[str, Any] = {"hostname": socket.gethostname()}
    if os.environ.get(WORKER_ENV):
        out["node"] = os.environ[WORKER_ENV]
    return out


def provenance(
    *,
    config: dict[str, Any],
    data_sha256: dict[str, str],
    seeds: list[int],
    device: str | torch.device = "cpu",
) -> dict[str, Any]:
    from trajbench.bench.device import device_info

    return {
        **git_commit(),
        **device_info(device),
        "trajbench_version": trajbench.__version__,
        "model_source": _model_source(config.get("model")),
        "data_pipeline": PIPELINE_VERSION,  # missing in older records: version 1
        "eval_protocol": EVAL_PROTOCOL_VERSION,  # likewise
        "torch_version": torch.__version__,
        "machine": machine(),
        "seeds": seeds,
        "config": config,
        "data_sha256": data_sha256,
        "created": dt.datetime.now(dt.timezone.utc).isoformat(timespec="seconds"),
    }


def _model_source(model: Any) -> dict[str, Any] | None:
    """The distribution (and version) the evaluated model's code comes from: a plugin's
    release is part of where a number came from, as trajbench's commit is."""
    if model is None:
        return None
    from trajbench.models.registry import model_source

    return model_source(model)
