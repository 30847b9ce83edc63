"""Evaluate a predictor on a list of windows: batched, seeded, metric by metric."""

from __future__ import annotations

from collections.abc import Callable, Sequence
from dataclasses import dataclass

import torch

from trajbench.datasets.batch import collate
from trajbench.datasets.graph import Kernel
from trajbench.datasets.window import Window
from trajbench.models.base import Predictor
from trajbench.protocols.metric_registry import MetricContext, MetricStats, get_metric


@dataclass
class SceneEvaluation:
    values: dict[str, float | None]
    stats: dict[str, MetricStats | None]
    num_windows: int
    num_agents: int


def padding_order(windows: Sequence[Window]) -> list[int]:
    """Window indices sorted by agent count (stable), so batches carry little padding."""
    return sorted(range(len(windows)), key=lambda i: windows[i].num_agents)


class NonFinitePredictionError(ValueError):
    """A model predicted inf/NaN positions for real agents: no metric can score that."""


def _check_finite(samples: torch.Tensor, mask: torch.Tensor, chunk, model) -> None:
    """samples (S, B, T, V, 2); mask (B, V). Names the first windows that diverged."""
    bad = (~torch.isfinite(samples)).any(-1).any(2).any(0) & mask.bool()  # (B, V)
    if not bad.any():
        return
    rows = bad.any(1).nonzero().flatten().tolist()
    where = "; ".join(
        f"{chunk[i].source} frame {chunk[i].start_frame:g} ({int(bad[i].sum())} agents)"
        for i in rows[:5]
    )
    more = f" and {len(rows) - 5} more in this batch" if len(rows) > 5 else ""
    name = getattr(getattr(model, "meta", None), "name", type(model).__name__)
    raise NonFinitePredictionError(
        f"{name} predicted non-finite positions for {len(rows)} window(s) in a batch of "
        f"{len(chunk)}: {where}{more}. The model diverges on these inputs (e.g. an "
        "unbounded variance far outside the training data); no metric can score them."
    )


def evaluate_windows(
    model: Predictor,
    windows: Sequence[Window],
    *,
    metrics: Sequence[str],
    k: int = 20,
    seed: int = 0,
    batch_size: int = 256,
    kernel: Kernel = "displacement",
    options: dict | None = None,
    on_batch: Callable[[int], None] | None = None,
    device: torch.device | str = "cpu",
) -> SceneEvaluation:
    """Metrics of ``model`` on ``windows`` with K samples from a generator seeded by seed.

    ``device``: where the batches, the generator and ``model`` (moved by the caller)
    live. A CUDA generator draws other numbers than the CPU's for the same seed."""
    if not windows:
        raise ValueError("no windows to evaluate")
    generator = torch.Generator(device=device).manual_seed(seed)
    order = padding_order(windows)
    parts: dict[str, list[MetricStats]] = {m: [] for m in metrics}
    undefined: set[str] = set()
    with torch.inference_mode():
        for start in range(0, len(order), batch_size):
            idx = order[start : start + batch_size]
            chunk = [windows[i] for i in idx]
            batch = collate(chunk, kernel, graph_frames=chunk[0].obs_len).to(device)
            pred = model.predict(batch, num_samples=k, generator=generator)
            _check_finite(pred.samples, batch.mask, chunk, model)
            ctx = MetricContext(
                prediction=pred,
                batch=batch,
                window_index=torch.tensor(idx),
                generator=generator,
                model=model,
                options=options or {},
            )
            for name in metrics:
                if name in undefined:
                    continue
                st = get_metric(name).compute(ctx)
                if st is None:
                    undefined.add(name)
                else:
                    parts[name].append(st)
            if on_batch is not None:
                on_batch(len(idx))
    values: dict[str, float | None] = {}
    stats: dict[str, MetricStats | None] = {}
    for name in metrics:
        if name in undefined:
            values[name], stats[name] = None, None
        else:
            stats[name] = MetricStats.cat(parts[name])
            values[name] = get_metric(name).aggregate(stats[name].rows)
    num_agents = sum(int(w.scored.sum()) for w in windows)
    return SceneEvaluation(values, stats, len(windows), num_agents)
