"""KDE-NLL (Trajectron++, Salzmann et al., ECCV 2020), batched over every (agent, step).

Trajectron++ fits ``scipy.stats.gaussian_kde`` to the samples of one agent at one step,
evaluates its log-density at the ground truth, clips it below at -20 and averages over
steps, then over agents. Looping over scipy objects costs minutes per scene; the same
estimator is a few tensor operations: Scott's factor n^(-1/6) times the unbiased sample
covariance is the kernel covariance, whitened by its Cholesky factor.

Degenerate KDEs (all samples identical, or collinear: a deterministic model, or a standing
agent under constant velocity) have a singular covariance; scipy raises and Trajectron++
turns the whole batch into NaN. Here the kernel covariance's eigenvalues are *always*
floored at ``kde_min_var`` (default 1e-4 m^2, a 1 cm kernel: the resolution of the ETH
annotations), in float64: C' = V max(L, kde_min_var) V^T for C = V L V^T. So a point
mass on the truth scores log(1 / (2 pi 1e-4)) = 7.4 nats at most and one 10 cm off hits
the -20 clip, and a KDE whose kernel is at least 1 cm wide in every direction is exactly
scipy's. The floor is a continuous function of the samples; an earlier version floored
only KDEs that a threshold test called singular, so sample sets near the threshold
jumped between the floor and scipy's huge near-singular densities.

``kde_degenerate`` says how much of the floor was used: per (agent, step),
``clip(1 - lambda_min / kde_min_var, 0, 1)`` with lambda_min the smaller eigenvalue of
scipy's kernel covariance: 1 for a singular KDE (identical or collinear samples), 0 for
one already wider than the floor, continuous in between. None is dropped.
"""

from __future__ import annotations

import math

import torch

from trajbench.protocols.draws import (
    draw_chunks,
    memo,
    option,
    sample_major,
    scored_agents,
)
from trajbench.protocols.metric_registry import (
    Metric,
    MetricContext,
    MetricStats,
    mean_of_first,
    register_metric,
)

LOG_PDF_LOWER_BOUND = -20.0
DEFAULT_KDE_SAMPLES = 1000
DEFAULT_MIN_VAR = 1e-4
_ELEMENTS_PER_PASS = 1 << 21  # per chunk of groups: cache-sized


def kde_bandwidth(
    points: torch.Tensor, min_var: float = DEFAULT_MIN_VAR
) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
    """Kernel covariance of ``gaussian_kde`` for each group of points (N, 2, G).

    Returns (center (G, 2), kernel covariance (G, 2, 2), degenerate (G,)), float64.
    The covariance is scipy's, Scott's factor N^(-1/6) squared times the unbiased
    covariance, with its eigenvalues floored at ``min_var``; ``degenerate`` is
    ``clip(1 - lambda_min / min_var, 0, 1)`` (module docstring). Sums run in the points'
    dtype after shifting by each group's first point, so float32 samples keep their
    digits without a float64 copy.
    """
    n = points.shape[0]
    shift = points[0]  # (2, G)
    xs = points - shift
    x0, x1 = xs[:, 0], xs[:, 1]
    s1 = xs.sum(0).double().T  # (G, 2)
    sxx, sxy, syy = ((u * w).sum(0).double() for u, w in ((x0, x0), (x0, x1), (x1, x1)))
    s2 = torch.stack([torch.stack([sxx, sxy], -1), torch.stack([sxy, syy], -1)], -2)
    cov = (s2 - s1[:, :, None] * s1[:, None, :] / n) / (n - 1) * n ** (-2.0 / 6.0)
    center = shift.double().T + s1 / n
    cov, lam_min = floor_eigenvalues(cov, min_var)
    degenerate = (1.0 - lam_min / min_var).clamp(0.0, 1.0)
    return center, cov, degenerate


def floor_eigenvalues(cov: torch.Tensor, min_var: float) -> tuple[torch.Tensor, torch.Tensor]:
    """V max(L, min_var) V^T of symmetric 2x2 matrices (G, 2, 2), and their smaller
    eigenvalue before the floor (G,). Closed form, by the spectral projector
    P = (C - l_min I) / (l_max - l_min): f(C) = f(l_min) I + (f(l_max) - f(l_min)) P,
    whose slope (f(l_max) - f(l_min)) / (l_max - l_min) lies in [0, 1] (f is
    1-Lipschitz), so it is continuous also where the eigenvalues meet. A matrix
    with both eigenvalues above the floor is returned unchanged."""
    cov = cov.nan_to_num(0.0)
    a, b, c = cov[:, 0, 0], cov[:, 0, 1], cov[:, 1, 1]
    root = torch.sqrt((0.5 * (a - c)) ** 2 + b * b)
    lam_min, lam_max = 0.5 * (a + c) - root, 0.5 * (a + c) + root
    f_min, f_max = lam_min.clamp_min(min_var), lam_max.clamp_min(min_var)
    gap = lam_max - lam_min
    slope = torch.where(gap > 0, (f_max - f_min) / gap.clamp_min(1e-300), 1.0)
    eye = torch.eye(2, dtype=cov.dtype, device=cov.device)
    lo, k = lam_min[:, None, None], slope[:, None, None]
    floored = f_min[:, None, None] * eye + k * (cov - lo * eye)
    return torch.where((lam_min >= min_var)[:, None, None], cov, floored), lam_min


def kde_logpdf(
    points: torch.Tensor, query: torch.Tensor, *, min_var: float = DEFAULT_MIN_VAR
) -> tuple[torch.Tensor, torch.Tensor]:
    """log-density (Q, G) at query (Q, 2, G) of the Gaussian KDE of each group (N, 2, G).

    Sample-major layout (see ``draws.sample_major``). Equals
    ``scipy.stats.gaussian_kde(points[:, :, g].T).logpdf(query[:, :, g].T)`` for every
    group whose kernel variances are at least ``min_var`` (to 1e-10 in float64; float32
    points compute in float32); also returns ``degenerate`` (G,) in [0, 1]. Runs over
    chunks of groups small enough to stay in cache: the cost is memory traffic, not
    arithmetic.
    """
    n, _, g = points.shape
    query = query.to(points.dtype)
    out = torch.empty(query.shape[0], g, dtype=points.dtype, device=points.device)
    degenerate = torch.empty(g, dtype=torch.float64, device=points.device)
    step = max(64, _ELEMENTS_PER_PASS // (n * (query.shape[0] + 2)))
    for s in range(0, g, step):
        e = slice(s, s + step)
        out[:, e], degenerate[e] = _kde_chunk(points[:, :, e], query[:, :, e], min_var)
    return out, degenerate


def _logsumexp0_(x: torch.Tensor, dim: int) -> torch.Tensor:
    """logsumexp over ``dim``, overwriting x (fewer passes than torch.logsumexp)."""
    m = x.amax(dim, keepdim=True)
    return x.sub_(m).exp_().sum(dim).log_().add_(m.squeeze(dim))


def _kde_chunk(
    points: torch.Tensor, query: torch.Tensor, min_var: float
) -> tuple[torch.Tensor, torch.Tensor]:
    """Whitened by the kernel's Cholesky factor L (z = L^-1 (x - c), forward substitution),
    log K(q - x) = -|z_q - z_x|^2 / 2 + const, evaluated elementwise along groups."""
    dtype, n = points.dtype, points.shape[0]
    center, cov, degenerate = kde_bandwidth(points, min_var)
    l00 = torch.sqrt(cov[:, 0, 0])
    l10 = cov[:, 0, 1] / l00
    l11 = torch.sqrt(cov[:, 1, 1] - l10 * l10)
    log_norm = (-math.log(n) - math.log(2 * math.pi) - torch.log(l00 * l11)).to(dtype)
    a0, a1, a2 = (c.to(dtype) for c in (1 / l00, 1 / l11, -l10 / l11))
    c0, c1 = (c.to(dtype) for c in (-center[:, 0] / l00, -center[:, 1] / l11))

    def whiten(x: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        z0 = torch.addcmul(c0, x[:, 0], a0)
        return z0, torch.addcmul(torch.addcmul(c1, x[:, 1], a1), z0, a2)

    p0, p1 = whiten(points)  # (N, g) each
    q0, q1 = whiten(query)  # (Q, g) each
    if query.shape[0] == 1:
        d2 = torch.addcmul((p0 - q0).square_(), p1 - q1, p1 - q1)
        return (_logsumexp0_(d2.mul_(-0.5), 0) + log_norm)[None], degenerate
    # -|z_q - z_x|^2 / 2 = (z_q . z_x - |z_x|^2 / 2) - |z_q|^2 / 2, over (Q, N, g)
    half = torch.addcmul(p0 * p0, p1, p1).mul_(-0.5)
    t = torch.addcmul(torch.addcmul(half, q0[:, None], p0), q1[:, None], p1)
    lse = _logsumexp0_(t, 1) - 0.5 * torch.addcmul(q0 * q0, q1, q1)
    return lse + log_norm, degenerate


def _kde_pass(ctx: MetricContext) -> tuple[MetricStats, MetricStats]:
    """Rows of kde_nll and kde_degenerate: per scored agent, [mean over steps, per step]."""
    n = option(ctx, "kde_samples", DEFAULT_KDE_SAMPLES)
    min_var = option(ctx, "kde_min_var", DEFAULT_MIN_VAR)
    nll_parts, deg_parts, win_parts = [], [], []
    for sl, samples, sub in draw_chunks(ctx, n):
        b_idx, v_idx = scored_agents(sub)
        if b_idx.numel() == 0:
            continue
        pts = sample_major(samples, b_idx, v_idx)  # (n, 2, A * T)
        a, t = b_idx.numel(), sub.pred_len
        truth = sample_major(sub.fut[None], b_idx, v_idx)  # (1, 2, A * T)
        logpdf, deg = kde_logpdf(pts, truth, min_var=min_var)
        nll = -logpdf.double().clamp_min(LOG_PDF_LOWER_BOUND).reshape(a, t)
        nll_parts.append(nll)
        deg_parts.append(deg.reshape(a, t).double())
        win_parts.append(ctx.window_index[sl][b_idx.cpu()])
    if not nll_parts:
        empty = torch.zeros(0, 1 + ctx.batch.pred_len, dtype=torch.float64)
        none = torch.zeros(0, dtype=torch.long)
        return MetricStats(empty, none), MetricStats(empty.clone(), none)
    nll, deg, win = torch.cat(nll_parts), torch.cat(deg_parts), torch.cat(win_parts)
    return (
        MetricStats(torch.cat([nll.mean(1, keepdim=True), nll], 1).cpu(), win.cpu()),
        MetricStats(torch.cat([deg.mean(1, keepdim=True), deg], 1).cpu(), win.cpu()),
    )


def _kde_stats(ctx: MetricContext, which: int) -> MetricStats:
    return memo(ctx, "kde", lambda: _kde_pass(ctx))[which]


register_metric(
    Metric(
        name="kde_nll",
        description=(
            "KDE-NLL (Trajectron++): -log density of the true position under a Gaussian KDE "
            "(scipy's, Scott's rule) of the model's samples of that agent and step, log "
            "density clipped at -20, 1000 samples (option kde_samples) drawn afresh; "
            "comparable across every model; kernel covariance eigenvalues floored at "
            "kde_min_var (1e-4 m^2) always, see kde_degenerate; rows also hold the per-step "
            "curve"
        ),
        higher_is_better=False,
        compute=lambda ctx: _kde_stats(ctx, 0),
        aggregate=mean_of_first,
        unit="nats",
        group="probabilistic",
        aggregation="mean over steps, then over scored agents",
    )
)

register_metric(
    Metric(
        name="kde_degenerate",
        description=(
            "how much of the kde_min_var floor (1e-4 m^2) the kernels of kde_nll needed: mean "
            "over (agent, step) of clip(1 - smaller kernel eigenvalue / kde_min_var, 0, 1); "
            "1 for identical or collinear samples, 0 for kernels wider than 1 cm"
        ),
        higher_is_better=False,
        compute=lambda ctx: _kde_stats(ctx, 1),
        aggregate=mean_of_first,
        unit="fraction",
        group="probabilistic",
        aggregation="mean over (scored agent, step)",
    )
)
