"""Diversity of the K samples: APD and FPD.

APD is the mean over unordered sample pairs (i < j) of the mean over the 12 steps of
||x_i,t - x_j,t||; FPD the same distance at the final step only. They measure spread,
not quality: a model that sprays samples scores high. Registered as higher-is-better
because that is the direction diversity papers report, never as a ranking of accuracy.
"""

from __future__ import annotations

import torch

from trajbench.protocols.draws import per_agent_step, scored_agents
from trajbench.protocols.metric_registry import (
    Metric,
    MetricContext,
    MetricStats,
    mean_of_first,
    register_metric,
)

_ELEMENTS_PER_PASS = 8_000_000


def pairwise_distance(ctx: MetricContext, final: bool) -> MetricStats | None:
    """Per scored agent: mean pairwise distance between its samples; None if K < 2."""
    samples = ctx.prediction.samples
    k = samples.shape[0]
    if k < 2:
        return None
    b_idx, v_idx = scored_agents(ctx.batch)
    pts = per_agent_step(samples, b_idx, v_idx)  # (A, T, K, 2)
    if final:
        pts = pts[:, -1:]
    a, t = pts.shape[:2]
    upper = torch.triu(torch.ones(k, k, dtype=torch.bool, device=pts.device), 1)
    out = torch.empty(a, dtype=torch.float64)
    step = max(1, _ELEMENTS_PER_PASS // (t * k * k))
    for s in range(0, a, step):
        e = slice(s, s + step)
        d = torch.cdist(pts[e].double(), pts[e].double())  # (a, T, K, K)
        out[e] = d[..., upper].mean((1, 2)).cpu()
    return MetricStats(out.unsqueeze(1), ctx.window_index[b_idx.cpu()])


for _name, _final, _what in (
    ("apd", False, "mean over the horizon of"),
    ("fpd", True, "at the final step,"),
):
    register_metric(
        Metric(
            name=_name,
            description=(
                f"diversity: {_what} the distance between two of an agent's K samples, "
                "averaged over all sample pairs; a spread, not a quality score"
            ),
            higher_is_better=True,
            compute=lambda ctx, final=_final: pairwise_distance(ctx, final),
            aggregate=mean_of_first,
            group="probabilistic",
            aggregation="mean over scored agents",
        )
    )
