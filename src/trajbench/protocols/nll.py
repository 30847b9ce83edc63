"""Analytic NLL of the true future positions under the model's own Gaussian (mixture).

Gaussian predictors output per-step *displacement* Gaussians and sample every step
independently (per component), so under the model the position at step t is
N(last_obs + sum_{s<=t} mu_s, sum_{s<=t} Sigma_s). The metric scores that position
density: it is the distribution the model's samples follow, and it is comparable with
KDE-NLL (also over positions). A CVAE's M decoded components are equally weighted:
log p = logsumexp_m log p_m - log M. Sample-only models have no density: n/a (None).
"""

from __future__ import annotations

import math

import torch

from trajbench.datasets.batch import TrajBatch
from trajbench.models.base import BivariateGaussian
from trajbench.protocols.draws import (
    gaussian_logpdf_2d,
    option,
    position_gaussian,
    predict_chunks,
    scored_agents,
)
from trajbench.protocols.metric_registry import (
    Metric,
    MetricContext,
    MetricStats,
    mean_of_first,
    register_metric,
)


def position_log_likelihood(
    g: BivariateGaussian, last_obs: torch.Tensor, truth: torch.Tensor
) -> torch.Tensor:
    """log p(truth) (B, T, V) under the equally weighted mixture of position Gaussians."""
    mean, cov = position_gaussian(g, last_obs)
    logp = gaussian_logpdf_2d(truth.double().unsqueeze(0), mean, cov)  # (M, B, T, V)
    return torch.logsumexp(logp, 0) - math.log(logp.shape[0])


def nll_rows(g: BivariateGaussian, batch: TrajBatch) -> tuple[torch.Tensor, torch.Tensor]:
    """Per scored agent: [mean NLL over steps, NLL at each step]; and each row's window."""
    ll = position_log_likelihood(g, batch.last_obs, batch.fut)  # (B, T, V)
    b_idx, v_idx = scored_agents(batch)
    nll = -ll[b_idx, :, v_idx]  # (A, T)
    return torch.cat([nll.mean(1, keepdim=True), nll], 1), b_idx


def compute_nll(ctx: MetricContext) -> MetricStats | None:
    """None for sample-only models.

    With option ``nll_components`` = n (and a mixture model), fresh predictions with
    ``num_samples=n`` supply the mixture, since a CVAE decodes one component per latent
    sample; otherwise the prediction's own components are used.
    """
    g = ctx.prediction.gaussian
    if g is None:
        return None
    n = option(ctx, "nll_components", 0)
    if n and g.mu.shape[0] > 1 and n != g.mu.shape[0]:
        parts = [(sl, pred.gaussian, sub) for sl, pred, sub in predict_chunks(ctx, n, density=True)]
    else:
        parts = [(slice(0, ctx.batch.batch_size), g, ctx.batch)]
    rows, wins = [], []
    for sl, gs, sub in parts:
        if gs is None:
            raise ValueError("nll_components: the model's fresh prediction has no Gaussian")
        r, b_idx = nll_rows(gs, sub)
        rows.append(r.cpu())
        wins.append(ctx.window_index[sl][b_idx.cpu()])
    return MetricStats(torch.cat(rows), torch.cat(wins))


register_metric(
    Metric(
        name="nll",
        reads_density=True,
        description=(
            "analytic NLL of the true *position* at each step under the model's own "
            "distribution: per component N(last_obs + cumsum(mu), cumsum(Sigma)), since "
            "displacements are sampled independently per step; mixtures (CVAE) log-mean-exp "
            "over equally weighted components; n/a for sample-only models; rows also hold "
            "the per-step curve"
        ),
        higher_is_better=False,
        compute=compute_nll,
        aggregate=mean_of_first,
        unit="nats",
        group="probabilistic",
        aggregation="mean over steps, then over scored agents",
    )
)
