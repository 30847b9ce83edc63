"""Reliability diagram of coverage-based calibration (the ``ece`` metric's curve).

A pure function of plain numbers: ``{level p: observed coverage}`` per model in, PNG and
PDF out. A calibrated model lies on the diagonal; below it the model's regions are too
small (over-confident), above it too large.
"""

from __future__ import annotations

from collections.abc import Mapping
from pathlib import Path

from matplotlib.figure import Figure

from trajbench.reports.figures import figure_style, save_figure

Curve = Mapping[float, float]


def reliability_figure(coverages: Curve | Mapping[str, Curve], title: str = "") -> Figure:
    """One line per model (or a single unnamed curve) against the ideal diagonal."""
    curves = _named(coverages)
    with figure_style():
        fig = Figure(figsize=(3.6, 3.4), layout="constrained")
        ax = fig.subplots()
        ax.plot([0, 1], [0, 1], color="0.5", linestyle="--", linewidth=0.8, label="calibrated")
        for name, curve in curves.items():
            levels = sorted(curve)
            ax.plot(levels, [curve[p] for p in levels], marker="o", markersize=3, label=name)
        ax.set_xlim(0, 1)
        ax.set_ylim(0, 1)
        ax.set_aspect("equal")
        ax.set_xlabel("nominal probability p of the region")
        ax.set_ylabel("observed coverage of the ground truth")
        ax.grid(True, linewidth=0.4, alpha=0.4)
        ax.legend(loc="upper left")
        if title:
            ax.set_title(title)
        fig.draw_without_rendering()
        fig.set_layout_engine("none")
    return fig


def reliability_diagram(
    coverages: Curve | Mapping[str, Curve], path: str | Path, title: str = ""
) -> list[Path]:
    """Write ``path`` as PNG and PDF (the suffix is replaced); returns both paths."""
    with figure_style():
        return save_figure(reliability_figure(coverages, title), Path(path))


def _named(coverages: Curve | Mapping[str, Curve]) -> dict[str, Curve]:
    if coverages and all(isinstance(v, Mapping) for v in coverages.values()):
        return dict(coverages)  # type: ignore[arg-type]
    return {"model": coverages}  # type: ignore[dict-item]
