"""CPU and wall time of each job of ``paper --recompute`` (issue 23 item 5).

``recompute`` times every job it runs and merges the times into
``<reports>/timing/jobs.json`` (a job not run this time keeps its last time) and renders
``jobs.md``, the jobs by CPU time, so the next bottleneck of a full recompute is visible.
CPU time is this process's (``time.process_time``): unlike wall time it hardly moves with
what else runs on the machine; the load average at the job's end is recorded beside it.
"""

from __future__ import annotations

import datetime as dt
import json
import os
import time
from collections.abc import Iterator
from contextlib import contextmanager
from pathlib import Path
from typing import Any

from trajbench.atomic import atomic_write_json, atomic_write_text

FILE = "jobs.json"


@contextmanager
def clock() -> Iterator[dict[str, Any]]:
    """Yields a dict that holds ``cpu_s``, ``wall_s`` and ``load_average`` on exit."""
    out: dict[str, Any] = {}
    cpu, wall = time.process_time(), time.perf_counter()
    try:
        yield out
    finally:
        out["cpu_s"] = round(time.process_time() - cpu, 3)
        out["wall_s"] = round(time.perf_counter() - wall, 3)
        if hasattr(os, "getloadavg"):
            out["load_average"] = round(os.getloadavg()[0], 2)


def load(folder: Path) -> dict[str, dict[str, Any]]:
    try:
        with open(folder / FILE) as f:
            jobs = json.load(f).get("jobs")
    except (OSError, ValueError, AttributeError):
        return {}
    return jobs if isinstance(jobs, dict) else {}


def write(folder: Path, times: dict[str, dict[str, Any]]) -> list[Path]:
    """Merge ``times`` (job name -> clock) into ``folder/jobs.json``; render ``jobs.md``."""
    if not times:
        return []
    jobs = {**load(folder), **times}
    now = dt.datetime.now(dt.timezone.utc).isoformat(timespec="seconds")
    doc = {"jobs": dict(sorted(jobs.items())), "updated": now, "cpu_count": os.cpu_count()}
    atomic_write_json(folder / FILE, doc)
    atomic_write_text(folder / "jobs.md", render(doc))
    return [folder / FILE, folder / "jobs.md"]


def render(doc: dict[str, Any]) -> str:
    jobs = sorted(doc["jobs"].items(), key=lambda kv: -float(kv[1].get("cpu_s") or 0))
    total = sum(float(t.get("cpu_s") or 0) for _, t in jobs)
    lines = [
        "# Evaluation jobs of `trajbench paper --recompute`, by CPU time",
        "",
        f"CPU seconds of this process per job (wall seconds and the 1-minute load average "
        f"on {doc.get('cpu_count')} cores at the job's end beside them; a job not run by "
        f"the last recompute keeps its last time). Total CPU {total / 60:.1f} min.",
        "",
        "| job | CPU s | share | wall s | load |",
        "|---|---:|---:|---:|---:|",
    ]
    for name, t in jobs:
        cpu = float(t.get("cpu_s") or 0)
        share = f"{100 * cpu / total:.1f} %" if total else ""
        lines.append(
            f"| {name} | {cpu:.1f} | {share} | {float(t.get('wall_s') or 0):.1f} | "
            f"{t.get('load_average', '')} |"
        )
    return "\n".join(lines) + "\n"
