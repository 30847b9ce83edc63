"""Calibration by coverage: is the truth inside the model's p-probability region as often
as p says?

For every scored (agent, step) the metric stores the *HDR level* u of the true position:
the probability mass of the model's distribution that is denser than the truth. The truth
lies in the p-highest-density region exactly when u <= p, so one number per point gives
the coverage at every level, and the reliability diagram at any resolution.

- Single Gaussian (Social-STGCNN): over the *position* (N(last_obs + cumsum(mu),
  cumsum(Sigma)), see ``nll``) the HDR is the Mahalanobis ellipse and u = 1 - exp(-d^2/2),
  d the truth's Mahalanobis distance (the chi-square(2) CDF). Exact.
- Mixture (CVAE): the HDR of the mixture, by Monte Carlo: ``hdr_samples`` (default 200)
  draws from the position mixture, R = the number of draws denser than the truth.
- Sample-only models: a Gaussian KDE (as in ``kde``, eigenvalues floored at
  ``kde_min_var``) of ``coverage_kde_samples`` (default 100) fresh model samples defines
  the density; R = the number of ``coverage_eval_samples`` (n, default 100) further,
  independent model samples denser than the truth under that KDE, counted softly
  (``soft_rank_level``: a comparison within ``coverage_tie_nats``, default 0.01 nats,
  counts as a partial tie), so that R is a continuous function of the samples. Held-out
  samples avoid the self-density bias of scoring the KDE's own centres, and measure mass
  under the model itself.

Both Monte-Carlo paths use a *randomised rank*, u = (R + U) / (n + 1), U ~ U[0, 1) per
point. When the truth is a draw of the model, R is uniform on 0..n; R / n would then put
coverage(p) at (floor(n p) + 1) / (n + 1) instead of p, a floor of about 0.0023 (n = 200)
or 0.0045 (n = 100) on the ECE of a perfectly calibrated model. (R + U) / (n + 1) is
exactly uniform on [0, 1) in that case, so the floor is gone (tests: n = 4, ECE 0.065 ->
0.001). (The mixture's draws are stratified, h mod M, which makes R a little less
variable than for i.i.d. draws; the level is then nearly, not exactly, uniform.) U comes
from each window's own stream of the evaluation seed (``SALT_RANK``): it does not depend
on the samples, so u stays continuous in them, and it never moves the K samples.

ECE = mean over p in {0.1, ..., 0.9, 0.95} of |coverage(p) - p|, coverage(p) the
fraction of points with u <= p, a point within 0.025 of p counting partly (a linear
ramp, ``coverage``), so that ECE is a continuous function of the u values.
"""

from __future__ import annotations

import torch

from trajbench.protocols.draws import (
    SALT_HDR,
    draw_chunks,
    inv_logdet_2x2,
    option,
    position_gaussian,
    quad_form,
    sample_major,
    scored_agents,
    window_normal,
    window_uniform,
)
from trajbench.protocols.kde import DEFAULT_MIN_VAR, kde_logpdf
from trajbench.protocols.metric_registry import (
    Metric,
    MetricContext,
    MetricStats,
    register_metric,
)

LEVELS: tuple[float, ...] = (0.1, 0.2, 0.3, 0.4, 0.5, 0.6, 0.7, 0.8, 0.9, 0.95)
_ELEMENTS_PER_PASS = 1 << 20
DEFAULT_HDR_SAMPLES = 200
# salt of the randomised-rank U draws; draws.py's SALT_* are 1-3, kept apart from them
SALT_RANK = 101


def randomised_level(denser: torch.Tensor, n: int, u: torch.Tensor) -> torch.Tensor:
    """(R + U) / (n + 1) from R = ``denser`` (count of the n draws denser than the truth)
    and U ~ U[0, 1) of the same shape: exactly uniform when the truth is a model draw."""
    return (denser.double() + u.double()) / (n + 1)


COVERAGE_WIDTH = 0.05  # ramp width of coverage(): u within +-0.025 of p counts partly
DEFAULT_TIE_NATS = 0.01  # log densities this close count as tied (soft_rank_level)


def coverage(rows: torch.Tensor, p: float, width: float = COVERAGE_WIDTH) -> float:
    """Fraction of (agent, step) points whose HDR level u is within p, each point counted
    by a linear ramp of ``width`` centred on p: clip((p - u) / width + 1/2, 0, 1).

    The hard count 1[u <= p] jumps by 1/N when rounding moves a u across p; the ramp
    moves it by a rounding-level amount. It is the empirical CDF of u smoothed by a
    uniform kernel of ``width`` (0.05, half the spacing of the levels), a bias of order
    width^2 / 24 times the curvature of u's CDF; width 0 gives the hard count.
    """
    return float(inside(rows, p, width).mean()) if rows.numel() else float("nan")


def inside(rows: torch.Tensor, p: float, width: float = COVERAGE_WIDTH) -> torch.Tensor:
    """How much each u counts as within p (see ``coverage``), float64, rows' shape."""
    if width == 0:
        return (rows <= p).double()
    return ((p - rows.double()) / width + 0.5).clamp(0.0, 1.0)


def calibration_curve(rows: torch.Tensor, levels: tuple[float, ...] = LEVELS) -> dict[float, float]:
    """Coverage at each level, from the rows of the ``ece`` metric (reliability diagram)."""
    return {p: coverage(rows, p) for p in levels}


def expected_calibration_error(rows: torch.Tensor) -> float:
    """Mean over LEVELS of |coverage(p) - p|."""
    if not rows.numel():
        return float("nan")
    return sum(abs(coverage(rows, p) - p) for p in LEVELS) / len(LEVELS)


def mixture_hdr_level(
    mean: torch.Tensor,
    cov: torch.Tensor,
    truth: torch.Tensor,
    draws: int,
    gen: torch.Generator | torch.Tensor,
    rank_gen: torch.Generator | torch.Tensor | None = None,
) -> torch.Tensor:
    """u (G,) of truth (2, G) under equal-weight mixtures: means (M, 2, G), covariances
    (M, 4, G) as (xx, xy, yx, yy). Monte Carlo: ``draws`` points from the mixture, draw h
    from component h mod M (stratified, as ``sample_displacements``); R = the number of
    draws denser than the truth, u = (R + U) / (draws + 1) with U from ``rank_gen`` (a
    generator, or the (G,) uniforms themselves; without one: R / draws, the old, floored
    level). Computed relative to the truth, in
    float32.
    """
    m, _, g = mean.shape
    comp = torch.arange(draws, device=mean.device) % m
    out = torch.empty(g, dtype=torch.float64, device=mean.device)
    step = max(1, _ELEMENTS_PER_PASS // (draws * m))
    for s in range(0, g, step):
        e = slice(s, s + step)
        mu0 = (mean[:, 0, e] - truth[0, e]).float()  # (M, g), relative to the truth
        mu1 = (mean[:, 1, e] - truth[1, e]).float()
        sxx, sxy, syy = cov[:, 0, e], cov[:, 1, e], cov[:, 3, e]
        l00 = torch.sqrt(sxx)
        l10 = sxy / l00
        l11 = torch.sqrt(syy - l10 * l10)
        c00, c10, c11 = (v.float()[comp] for v in (l00, l10, l11))  # (H, g)
        if isinstance(gen, torch.Tensor):  # per-window normals (2, draws, G), drawn already
            eps = gen[:, :, e].to(mean.device)
        else:
            eps = torch.randn((2, draws, mu0.shape[1]), generator=gen, device=mean.device)
        x0 = torch.addcmul(mu0[comp], c00, eps[0])  # (H, g)
        x1 = torch.addcmul(torch.addcmul(mu1[comp], c10, eps[0]), c11, eps[1])
        # points: the truth (0, 0) then the draws; log density under every component
        p0 = torch.cat([torch.zeros_like(x0[:1]), x0])[None] - mu0[:, None]  # (M, 1 + H, g)
        p1 = torch.cat([torch.zeros_like(x1[:1]), x1])[None] - mu1[:, None]
        det = sxx * syy - sxy * sxy
        a, b, c = ((v / det).float()[:, None] for v in (syy, -2 * sxy, sxx))
        q = torch.addcmul(torch.addcmul(a * p0 * p0, b * p0, p1), c * p1, p1)
        logp = q.mul_(-0.5).sub_(0.5 * torch.log(det).float()[:, None])
        dens = _logsumexp0(logp)  # (1 + H, g); constants common to all points dropped
        out[e] = (dens[1:] > dens[:1]).double().sum(0)
    if rank_gen is None:
        return out / draws
    if isinstance(rank_gen, torch.Tensor):
        u = rank_gen
    else:
        u = torch.rand(g, generator=rank_gen, dtype=torch.float64, device=rank_gen.device)
    return randomised_level(out, draws, u.to(out.device))


def _logsumexp0(x: torch.Tensor) -> torch.Tensor:
    """logsumexp over the leading dim, in place."""
    m = x.amax(0)
    return x.sub_(m).exp_().sum(0).log_().add_(m)


def _gaussian_levels(ctx: MetricContext) -> tuple[torch.Tensor, torch.Tensor]:
    batch, g = ctx.batch, ctx.prediction.gaussian
    mean, cov = position_gaussian(g, batch.last_obs)  # (M, B, T, V, 2[, 2])
    b_idx, v_idx = scored_agents(batch)
    a, t = b_idx.numel(), batch.pred_len
    if mean.shape[0] == 1:
        truth = batch.fut.double()[b_idx, :, v_idx]  # (A, T, 2)
        inv, _ = inv_logdet_2x2(cov[0, b_idx, :, v_idx])
        d2 = quad_form(inv, truth - mean[0, b_idx, :, v_idx])
        return -torch.expm1(-0.5 * d2), b_idx
    mu = sample_major(mean, b_idx, v_idx)  # (M, 2, A * T)
    c = sample_major(cov.flatten(-2), b_idx, v_idx)  # (M, 4, A * T)
    truth = sample_major(batch.fut.double()[None], b_idx, v_idx)[0]  # (2, A * T)
    n = option(ctx, "hdr_samples", DEFAULT_HDR_SAMPLES)
    eps = window_normal(ctx, b_idx, t, n, SALT_HDR)  # each window's own stream
    u = window_uniform(ctx, b_idx, t, SALT_RANK)  # the rank's tie-break, per window
    return mixture_hdr_level(mu, c, truth, n, eps, u).reshape(a, t), b_idx


def soft_rank_level(
    denser_by: torch.Tensor, tie: float, u: torch.Tensor | None = None
) -> torch.Tensor:
    """HDR level u (G,) from n held-out samples' log-density minus the truth's (n, G).

    The truth's randomised rank among the samples, (k + U) / (n + 1) (U the (G,)
    uniforms ``u``; without them the mid-rank, U = 1/2), with k the number of
    samples denser than the truth counted softly: each comparison contributes
    Phi(difference / tie), so densities within ``tie`` nats count as (partly) tied. A
    hard count jumps by 1/n whenever rounding reorders two nearly equal densities, and
    such near-ties are common where samples lie on a curve (e.g. a sampled heading); the
    soft count moves by a rounding-level amount instead, and a point mass on the truth
    gets u = 1/2 (tied with every sample), not 0 or 1 by the sign of a rounding error.
    """
    n = denser_by.shape[0]
    k = torch.special.ndtr(denser_by / tie).sum(0)
    return (k + (0.5 if u is None else u.double())) / (n + 1)


def _sample_levels(ctx: MetricContext) -> tuple[list[torch.Tensor], list[torch.Tensor]]:
    n_kde = option(ctx, "coverage_kde_samples", 100)
    n_eval = option(ctx, "coverage_eval_samples", 100)
    min_var = option(ctx, "kde_min_var", DEFAULT_MIN_VAR)
    tie = option(ctx, "coverage_tie_nats", DEFAULT_TIE_NATS)
    levels, wins = [], []
    for sl, samples, sub in draw_chunks(ctx, n_kde + n_eval):
        b_idx, v_idx = scored_agents(sub)
        pts = sample_major(samples, b_idx, v_idx)  # (n, 2, A * T)
        a, t, n = b_idx.numel(), sub.pred_len, pts.shape[0]
        if n < n_kde + 1:
            raise ValueError(f"ece needs {n_kde + n_eval} samples, the model returned {n}")
        truth = sample_major(sub.fut[None].to(pts.dtype), b_idx, v_idx)  # (1, 2, A * T)
        query = torch.cat([truth, pts[n_kde:]], 0)
        logp, _ = kde_logpdf(pts[:n_kde], query, min_var=min_var)  # (1 + n_eval, A * T)
        rank_u = window_uniform(ctx, b_idx, t, SALT_RANK, sl=sl)
        u = soft_rank_level(logp[1:].double() - logp[:1].double(), tie, rank_u.to(logp.device))
        levels.append(u.reshape(a, t).cpu())
        wins.append(ctx.window_index[sl][b_idx.cpu()])
    return levels, wins


def compute_hdr_levels(ctx: MetricContext) -> MetricStats:
    """Per scored agent: the HDR level u of the truth at each step (T columns)."""
    if ctx.prediction.gaussian is not None:
        u, b_idx = _gaussian_levels(ctx)
        return MetricStats(u.cpu(), ctx.window_index[b_idx.cpu()])
    levels, wins = _sample_levels(ctx)
    return MetricStats(torch.cat(levels), torch.cat(wins))


register_metric(
    Metric(
        name="ece",
        reads_density=True,
        description=(
            "expected calibration error: mean over p in 0.1..0.9, 0.95 of |coverage(p) - p|, "
            "coverage(p) the fraction of true positions inside the model's p-probability "
            "region of the position (Mahalanobis ellipse of the Gaussian; mixture HDR by "
            "Monte Carlo; KDE HDR for sample-only models; both Monte-Carlo paths with a "
            "randomised rank (R + U)/(n + 1), so a calibrated model has no floor); per-level "
            "coverage from the rows via calibration_curve"
        ),
        higher_is_better=False,
        compute=compute_hdr_levels,
        aggregate=expected_calibration_error,
        unit="",
        group="probabilistic",
        aggregation="over all (scored agent, step) points, then mean over levels",
    )
)
