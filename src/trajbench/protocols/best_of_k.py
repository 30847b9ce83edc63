"""Best-of-K ADE/FDE under both conventions.

Per-agent (upstream Social-STGCNN ``test.py``): for every agent, ADE and FDE are each
minimised over the K samples independently, then averaged over all agents of the scene.
Joint (Social-GAN ``evaluate_helper``): per window, the sample minimising the *sum* over
the window's agents is chosen (separately for ADE and FDE), and the scene value is the
sum over windows divided by the number of agents.
"""

from __future__ import annotations

import torch

from trajbench.protocols.metric_registry import (
    Metric,
    MetricContext,
    MetricStats,
    mean_of_first,
    ratio_of_sums,
    register_metric,
)


def displacement_errors(samples: torch.Tensor, truth: torch.Tensor) -> torch.Tensor:
    """Euclidean errors (S, B, T, V) of samples (S, B, T, V, 2) against truth (B, T, V, 2)."""
    return torch.linalg.vector_norm(samples - truth.unsqueeze(0), dim=-1)


def sample_errors(ctx: MetricContext, final: bool) -> torch.Tensor:
    """(S, B, V) final or average displacement error of every sample, computed once."""
    err = ctx.memo("errors", lambda: displacement_errors(ctx.prediction.samples, ctx.batch.fut))
    return err[:, :, -1] if final else ctx.memo("ade_per_sample", lambda: err.mean(2))


def per_agent_min(ctx: MetricContext, final: bool) -> MetricStats:
    per_sample = sample_errors(ctx, final)
    best = per_sample.min(0).values  # (B, V)
    scored = ctx.batch.scored & ctx.batch.mask
    b_idx, v_idx = scored.nonzero(as_tuple=True)
    return MetricStats(best[b_idx, v_idx].double().unsqueeze(1), ctx.window_index[b_idx])


def joint_min(ctx: MetricContext, final: bool) -> MetricStats:
    per_sample = sample_errors(ctx, final)
    scored = (ctx.batch.scored & ctx.batch.mask).to(per_sample.dtype)
    summed = (per_sample * scored).sum(-1)  # (S, B)
    best = summed.min(0).values
    rows = torch.stack([best.double(), scored.sum(-1).double()], 1)
    return MetricStats(rows, ctx.window_index)


for _name, _desc, _fn, _final in (
    ("ade", "best-of-K ADE, per-agent minimum (upstream Social-STGCNN)", per_agent_min, False),
    ("fde", "best-of-K FDE, per-agent minimum (upstream Social-STGCNN)", per_agent_min, True),
    ("ade_joint", "best-of-K ADE, joint per-window minimum (Social-GAN)", joint_min, False),
    ("fde_joint", "best-of-K FDE, joint per-window minimum (Social-GAN)", joint_min, True),
):
    register_metric(
        Metric(
            name=_name,
            description=_desc,
            higher_is_better=False,
            compute=lambda ctx, fn=_fn, final=_final: fn(ctx, final),
            aggregate=ratio_of_sums if _fn is joint_min else mean_of_first,
            aggregation="sum over windows / agents" if _fn is joint_min else "mean over agents",
        )
    )
