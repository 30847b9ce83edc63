"""The state file a distributed campaign's driver keeps: ``<reports>/runs/campaign_state.json``.

A run's folder says whether it is new, partial, done or diverged; it cannot say that a
run is queued on a cluster, which worker trains it, or that it failed every retry. The
driver (the ``trajbench campaign run --executor ray`` process) records that here,
atomically, on every change and at least every ``HEARTBEAT_S``; ``campaign status``
overlays it on the run folders. No Ray import: status works without the extra.
"""

from __future__ import annotations

import datetime as dt
import json
import os
import socket
import time
import uuid
from pathlib import Path
from typing import Any

from trajbench.atomic import atomic_write_json
from trajbench.train.campaign import Run

STATE_FILE = "campaign_state.json"
HEARTBEAT_S = 10.0
# a driver on another host whose file is older than this is taken for gone
STALE_S = 6 * HEARTBEAT_S


def state_path(reports: Path) -> Path:
    return reports / "runs" / STATE_FILE


def run_key(run: Run) -> str:
    return f"{run.folder or run.model}/{run.scene}/seed{run.seed}"


def _now() -> str:
    return dt.datetime.now(dt.timezone.utc).isoformat(timespec="seconds")


class CampaignState:
    """The driver's record of its runs: ``state`` is queued, running, done, diverged,
    failed or elsewhere (another campaign trains it), with attempts, host and node."""

    def __init__(self, reports: Path, runs: list[Run], executor: str, address: str | None):
        self.path = state_path(reports)
        self.id = uuid.uuid4().hex
        self.doc: dict[str, Any] = {
            "campaign_id": self.id,
            "executor": executor,
            "address": address,
            "driver": {"host": socket.gethostname(), "pid": os.getpid()},
            "started": _now(),
            "updated": _now(),
            "updated_unix": time.time(),
            "finished": False,
            "runs": {run_key(r): {"state": "queued", "attempts": 0} for r in runs},
        }
        self._written = 0.0

    def set(self, run: Run, **fields: Any) -> None:
        self.doc["runs"][run_key(run)].update(fields)
        self._written = 0.0  # write at the next write()

    def get(self, run: Run, field: str, default: Any = None) -> Any:
        return self.doc["runs"][run_key(run)].get(field, default)

    def write(self) -> None:
        """Write if anything changed, or as a heartbeat."""
        if time.monotonic() - self._written < HEARTBEAT_S and self._written:
            return
        self.doc["updated"], self.doc["updated_unix"] = _now(), time.time()
        atomic_write_json(self.path, self.doc)
        self._written = time.monotonic()

    def close(self) -> None:
        self.doc["finished"] = True
        self._written = 0.0
        self.write()


def load_state(reports: Path) -> dict[str, Any] | None:
    try:
        with open(state_path(reports)) as f:
            doc = json.load(f)
    except (OSError, ValueError):
        return None
    return doc if isinstance(doc, dict) and isinstance(doc.get("runs"), dict) else None


def is_live(doc: dict[str, Any]) -> bool:
    """Whether the campaign that wrote ``doc`` is still going."""
    if doc.get("finished"):
        return False
    driver = doc.get("driver") or {}
    if driver.get("host") == socket.gethostname():
        return Path(f"/proc/{driver.get('pid')}").exists()
    return time.time() - float(doc.get("updated_unix") or 0) < STALE_S


def shown(doc: dict[str, Any] | None, run: Run, on_disk: str) -> tuple[str, str]:
    """(state, where) for ``campaign status``: the run folder's own state, refined by a
    campaign state file (queued / running on which worker / failed after its retries)."""
    rec = (doc or {}).get("runs", {}).get(run_key(run))
    if not rec or on_disk in ("done", "diverged"):
        return on_disk, ""
    where = rec.get("host") or ""
    if rec.get("node"):
        where += f" ({rec['node'][:8]})"
    if rec.get("state") == "failed":
        return "failed", where
    if is_live(doc) and rec.get("state") in ("queued", "running"):
        return rec["state"], where if rec["state"] == "running" else ""
    return on_disk, ""
