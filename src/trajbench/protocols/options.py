"""Checks of metric options and of the samples' memory, shared by every caller: the
command line (``cli.args`` re-exports them), ``EvalSpec`` and the gate files."""

from __future__ import annotations

import os
from collections.abc import Mapping
from typing import Any

# Every option a metric reads through ``protocols.draws.option`` (tests/test_cli_errors
# checks this list against the protocols' source, so a new option cannot be forgotten).
METRIC_OPTIONS = frozenset(
    {
        "amd_backend",
        "amd_degenerate_var",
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


def check_metric_options(options: Mapping[str, Any], flag: str = "--metric-option") -> None:
    """An option no metric reads would be silently ignored: refuse it, naming the known."""
    import difflib

    if not isinstance(options, Mapping):
        raise ValueError(f"{flag}s must map option names to values, got {options!r}")
    for name in options:
        if name not in METRIC_OPTIONS:
            close = difflib.get_close_matches(name, METRIC_OPTIONS, n=1)
            hint = f"did you mean {close[0]!r}? " if close else ""
            raise ValueError(
                f"unknown {flag} {name!r}; {hint}expected one of "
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
        batch = f" with --batch-size {batch_size}" if batch_size > 1 else ""
        raise ValueError(
            f"{flag} {k}{batch} needs at least {need / gib:.1f} GiB for the samples of one "
            f"batch (K x windows x {PRED_LEN} steps x 2 x 4 bytes, one agent per window); "
            f"this machine has {have / gib:.1f} GiB: lower {flag}"
            + (" or --batch-size" if batch else "")
        )
