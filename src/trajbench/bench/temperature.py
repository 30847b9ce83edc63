"""Spread-matched best-of-K: each model's sampling temperature, chosen on validation.

Best-of-K rewards spread: a wider sampler lowers min-over-K FDE whatever else it does.
To compare models at matched spread, each checkpoint gets the sampling temperature from
a small fixed grid that scores best on its scene's *validation* split, and the test split
is then evaluated once, at that temperature, with whatever metrics the spec names (NLL,
KDE-NLL, ECE, ... at the same temperature).

The temperature is a model option, named by the model's ``temperature_option``:
``sigma_scale`` (Social-STGCNN: every predicted sigma x t) or ``prior_std_scale`` (the
CVAE family: the prior's std x t, at inference only). The grid and the criterion were
fixed before any result was looked at: ``DEFAULT_GRID`` brackets the x1.5 / x2 of
issue 18's measurement on both sides, with 1 (the model as trained) in it; the
criterion is the validation metric to optimise (default ``fde``, the quantity whose
comparison is in question), mean over the spec's sampling seeds; ties go to the
temperature closest to 1.

A choice at an end of the grid is only a bound (the best may lie beyond it), so by
default the grid grows past that end, a geometric step at a time (the ratio of the
grid's last step, at least ``MIN_STEP``), until the choice is interior or ``MAX_EXTEND``
points were added; the grid that was actually searched is what the result records, and
``TemperatureChoice.at_end`` says whether the choice still sits at an end.
"""

from __future__ import annotations

import math
from collections.abc import Callable, Sequence
from dataclasses import asdict, dataclass, replace
from pathlib import Path
from typing import Any

from trajbench.bench.run_eval import EvalSpec, eth_ucy_result, run_eval
from trajbench.datasets import scenes as scene_data
from trajbench.models.registry import create_model
from trajbench.protocols.metric_registry import get_metric
from trajbench.protocols.results import EvalResult

DEFAULT_GRID: tuple[float, ...] = (0.75, 1.0, 1.25, 1.5, 2.0, 2.5, 3.0)
DEFAULT_CRITERION = "fde"
MIN_STEP = 1.25  # the smallest ratio between two added grid points
MAX_EXTEND = 12  # points added past an end before the choice is left as a bound


@dataclass(frozen=True)
class TemperatureChoice:
    """The temperature picked for one (model, checkpoint, scene), and why."""

    scene: str
    option: str
    temperature: float
    criterion: str
    grid: list[float]
    validation: dict[str, float | None]  # str(temperature) -> validation criterion
    at_end: bool = False  # the choice is the grid's smallest or largest point

    def to_dict(self) -> dict[str, Any]:
        return asdict(self)


def temperature_option(model: str, overrides: dict | None = None) -> str:
    """The constructor option that is the sampling temperature of ``model``."""
    built = create_model(model, **dict(overrides or {}))
    option = getattr(built, "temperature_option", None)
    if not option:
        raise ValueError(
            f"model {model!r} has no sampling temperature: a predictor names the "
            "constructor option that scales its spread in `temperature_option` "
            "(sigma_scale for Social-STGCNN, prior_std_scale for the CVAEs)"
        )
    return option


def parse_grid(text: str) -> tuple[float, ...]:
    try:
        grid = tuple(float(x) for x in text.split(",") if x.strip())
    except ValueError as e:
        raise ValueError(f"--grid {text!r}: expected comma-separated numbers ({e})") from None
    if not grid or any(not (t > 0 and math.isfinite(t)) for t in grid):
        raise ValueError(f"--grid {text!r}: expected positive temperatures, e.g. 1,1.5,2")
    return grid


def select_temperature(
    spec: EvalSpec,
    scene: str,
    data_root: Path,
    *,
    grid: Sequence[float] = DEFAULT_GRID,
    criterion: str = DEFAULT_CRITERION,
    progress: Callable[[int], None] | None = None,
    extend: bool = True,
) -> TemperatureChoice:
    """Evaluate ``spec``'s model on ``scene``'s validation split at every temperature of
    ``grid`` and return the best by ``criterion``; with ``extend``, grow the grid past an
    end the best sits at (module docstring). Reads the validation split only."""
    metric = get_metric(criterion)
    option = temperature_option(spec.model, spec.overrides)
    windows = scene_data.load_split(data_root, scene, "val", strict=spec.strict)
    values: dict[float, float | None] = {}

    def score(t: float) -> None:
        trial = replace(
            spec,
            scenes=[scene],
            split="val",
            metrics=[metric.name],
            overrides={**spec.overrides, option: float(t)},
        )
        result = run_eval(trial, data_root, windows_by_scene={scene: windows}, progress=progress)
        value = result.scenes[0].metrics[metric.name]
        values[float(t)] = value if value is not None and math.isfinite(value) else None

    for t in grid:
        score(t)
    best = _best(values, metric.higher_is_better, spec.model, scene, criterion)
    for _ in range(MAX_EXTEND if extend and len(values) > 1 else 0):
        nxt = _beyond(sorted(values), best)
        if nxt is None:
            break
        score(nxt)
        best = _best(values, metric.higher_is_better, spec.model, scene, criterion)
    searched = sorted(values)
    return TemperatureChoice(
        scene,
        option,
        best,
        metric.name,
        searched,
        {str(t): values[t] for t in searched},
        at_end=len(searched) > 1 and best in (searched[0], searched[-1]),
    )


def _best(values, higher_is_better: bool, model: str, scene: str, criterion: str) -> float:
    scored = [(t, v) for t, v in values.items() if v is not None]
    if not scored:
        raise ValueError(f"{model} on {scene}: {criterion} is undefined at every temperature")
    sign = -1.0 if higher_is_better else 1.0
    return min(scored, key=lambda tv: (sign * tv[1], abs(math.log(tv[0]))))[0]


def _beyond(grid: list[float], best: float) -> float | None:
    """The next temperature past the end ``best`` sits at; None when it is interior."""
    if best == grid[-1]:
        return grid[-1] * max(grid[-1] / grid[-2], MIN_STEP)
    if best == grid[0]:
        return grid[0] / max(grid[1] / grid[0], MIN_STEP)
    return None


def spread_matched_eval(
    spec: EvalSpec,
    data_root: Path,
    *,
    grid: Sequence[float] = DEFAULT_GRID,
    criterion: str = DEFAULT_CRITERION,
    progress: Callable[[int], None] | None = None,
    keep_stats: dict | None = None,
) -> EvalResult:
    """Per scene: choose the temperature on validation, then evaluate ``spec`` (its split,
    normally test, read once) at it. The result records every choice in
    ``config["temperature"]`` and each scene's ``extra["temperature"]``; ``progress`` and
    ``keep_stats`` as in ``run_eval`` (the stats of the final evaluation only)."""
    scenes_out, checksums, choices = [], {}, {}
    for scene in spec.scenes:
        choice = select_temperature(
            spec, scene, data_root, grid=grid, criterion=criterion, progress=progress
        )
        choices[scene] = choice
        val_files = scene_data.split_files(data_root, scene, "val")
        checksums.update(scene_data.data_checksums(val_files, root=data_root))
        final = replace(
            spec, scenes=[scene], overrides={**spec.overrides, choice.option: choice.temperature}
        )
        result = run_eval(final, data_root, progress=progress, keep_stats=keep_stats)
        checksums.update(result.provenance.get("data_sha256", {}))
        scene_result = result.scenes[0]
        scene_result.extra = {**scene_result.extra, "temperature": choice.to_dict()}
        scenes_out.append(scene_result)
    config = spec.config()
    config["temperature"] = {
        "protocol": "spread_matched",
        "option": next(iter(choices.values())).option,
        "selected_on": "val",
        "criterion": get_metric(criterion).name,
        "grid": [float(t) for t in grid],
        "extended": True,
        "searched": {s: c.grid for s, c in choices.items()},
        "chosen": {s: c.temperature for s, c in choices.items()},
        "at_end": sorted(s for s, c in choices.items() if c.at_end),
    }
    return eth_ucy_result(spec, scenes_out, config, checksums)


__all__ = [
    "DEFAULT_CRITERION",
    "DEFAULT_GRID",
    "MAX_EXTEND",
    "MIN_STEP",
    "TemperatureChoice",
    "parse_grid",
    "select_temperature",
    "spread_matched_eval",
    "temperature_option",
]
