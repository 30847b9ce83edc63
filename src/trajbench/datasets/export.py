"""The windows a predictor must answer, as a file any program can read (``export-windows``).

``<scene>.windows.json`` holds, per window, its id, the agents' ids, which agents are
scored and their *observed* positions only: a file holds no future, so predictions
made from it cannot have seen the answer. The id, ``<source file>:<start frame>``, is
what a prediction file is keyed by (docs/plugins.md).
"""

from __future__ import annotations

from collections.abc import Sequence
from pathlib import Path
from typing import Any

from trajbench.atomic import atomic_write_json
from trajbench.datasets.window import DT, Window

WINDOWS_FORMAT = "trajbench.windows"
WINDOWS_VERSION = 1
WINDOWS_SUFFIX = ".windows.json"


def window_id(w: Window) -> str:
    """``<source>:<start frame>``, e.g. ``eth_ucy/eth/test/biwi_eth.txt:780``."""
    f = float(w.start_frame)
    frame = str(int(f)) if f.is_integer() else repr(f)
    return f"{w.source}:{frame}"


def window_ids(windows: Sequence[Window]) -> list[str]:
    """Ids of ``windows``; two windows with one id (one file read twice) are an error."""
    ids = [window_id(w) for w in windows]
    seen: set[str] = set()
    for i in ids:
        if i in seen:
            raise ValueError(f"two windows have the id {i!r}; each source file must be read once")
        seen.add(i)
    return ids


def windows_document(windows: Sequence[Window], *, scene: str, split: str) -> dict[str, Any]:
    ids = window_ids(windows)
    obs_len = windows[0].obs_len if windows else 8
    pred_len = windows[0].positions.shape[0] - obs_len if windows else 12
    return {
        "format": WINDOWS_FORMAT,
        "version": WINDOWS_VERSION,
        "scene": scene,
        "split": split,
        "obs_len": obs_len,
        "pred_len": pred_len,
        "dt": DT,
        "units": "metres",
        "windows": [
            {
                "id": i,
                "source": w.source,
                "start_frame": float(w.start_frame),
                "agent_ids": [int(a) for a in w.agent_ids],
                "scored": [bool(s) for s in w.scored.tolist()],
                # (obs_len, V, 2): frame-major, agents in agent_ids order
                "obs": [[[round(float(x), 6) for x in p] for p in f] for f in w.obs.tolist()],
            }
            for i, w in zip(ids, windows, strict=True)
        ],
    }


def export_windows(
    windows: Sequence[Window], out_dir: str | Path, *, scene: str, split: str
) -> Path:
    path = Path(out_dir) / f"{scene}{WINDOWS_SUFFIX}"
    atomic_write_json(path, windows_document(windows, scene=scene, split=split))
    return path
