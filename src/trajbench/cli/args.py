"""Checks of command-line values shared by the sub-commands (issue 16).

A bad value is refused before any work, in one line naming the flag, the value and what
was expected. argparse ``type=`` functions raise ``ArgumentTypeError`` (argparse adds the
flag's name); the others raise ``ValueError`` (``cli.main`` prints it in one line).
"""

from __future__ import annotations

import argparse
import os
from collections.abc import Mapping
from pathlib import Path
from typing import Any

# Every option a metric reads through ``protocols.draws.option`` (tests/test_cli_errors
# checks this list against the protocols' source, so a new option cannot be forgotten).
METRIC_OPTIONS = frozenset(
    {
        "amd_backend",
        "amd_max_components",
        "amd_samples",
        "amd_workers",
        "collision_parts",
        "coverage_eval_samples",
        "coverage_kde_samples",
        "coverage_tie_nats",
        "draw_budget",
        "draw_source",
        "hdr_samples",
        "kde_min_var",
        "kde_samples",
        "miss_threshold",
        "nll_components",
        "person_radius",
    }
)
PRED_LEN = 12


def positive_int(text: str) -> int:
    """argparse type: a whole number >= 1."""
    try:
        value = int(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"{text!r} is not a whole number") from None
    if value < 1:
        raise argparse.ArgumentTypeError(f"{value} is not allowed; expected a whole number >= 1")
    return value


def open_unit(text: str) -> float:
    """argparse type: a number strictly between 0 and 1 (a confidence level)."""
    try:
        value = float(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"{text!r} is not a number") from None
    if not 0.0 < value < 1.0:
        raise argparse.ArgumentTypeError(
            f"{value:g} is not allowed; expected a level strictly between 0 and 1 (e.g. 0.95)"
        )
    return value


def check_metric_options(options: Mapping[str, Any]) -> None:
    """An option no metric reads would be silently ignored: refuse it, naming the known."""
    import difflib

    for name in options:
        if name not in METRIC_OPTIONS:
            close = difflib.get_close_matches(name, METRIC_OPTIONS, n=1)
            hint = f"did you mean {close[0]!r}? " if close else ""
            raise ValueError(
                f"unknown --metric-option {name!r}; {hint}expected one of "
                + ", ".join(sorted(METRIC_OPTIONS))
            )


def _memory_bytes() -> int | None:
    try:
        return os.sysconf("SC_PAGE_SIZE") * os.sysconf("SC_PHYS_PAGES")
    except (ValueError, OSError, AttributeError):
        return None


def check_sample_memory(k: int, batch_size: int, flag: str = "--k") -> None:
    """Refuse a K whose samples alone (one agent per window, float32) cannot fit in memory."""
    need = k * batch_size * PRED_LEN * 2 * 4
    have = _memory_bytes()
    if have is not None and need > have:
        gib = 2**30
        raise ValueError(
            f"{flag} {k} with --batch-size {batch_size} needs at least {need / gib:.1f} GiB for "
            f"the samples of one batch (K x windows x {PRED_LEN} steps x 2 x 4 bytes, one agent "
            f"per window); this machine has {have / gib:.1f} GiB: lower {flag} or --batch-size"
        )


def check_output(path: str | os.PathLike | None, flag: str = "--output") -> None:
    """Refuse an output path that cannot be written, before the computation: a directory,
    a missing or unwritable folder (a later ``atomic_write`` creates missing folders, so
    the nearest existing ancestor must be writable)."""
    if path is None:
        return
    p = Path(path)
    if p.is_dir():
        raise ValueError(f"{flag} {p} is a directory; expected a file path")
    folder = p.parent
    while not folder.exists():
        folder = folder.parent
    if not folder.is_dir():
        raise ValueError(f"{flag} {p}: {folder} is not a directory")
    if not os.access(folder, os.W_OK | os.X_OK):
        raise ValueError(f"{flag} {p}: cannot write in {folder} (permission denied)")
    if p.exists() and not os.access(p, os.W_OK):
        raise ValueError(f"{flag} {p}: the file is not writable (permission denied)")
