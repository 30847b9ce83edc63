"""AMD / AMV (Social-Implicit, Mohamed et al., ECCV 2022), batched.

Definition, as in the paper's reference code (``amd_amv_kde_metrics.py``): for every
agent and step, fit full-covariance GMMs with 1, 2, ... components to the samples and keep
the last one that lowered the BIC (early stop at the first non-improvement, at most 4
components). With the mixture's mean c (weighted component means) and covariance
(law of total covariance: sum_k w_k Sigma_k + sum_k w_k (mu_k - c)(mu_k - c)^T):

- AMD: the Mahalanobis distance for GMMs of the truth y to c, d = sqrt(v^T G v) with
  v = c - y and G = sum_k a_k Sigma_k^-1, where a_k is proportional to w_k times the
  integral of component k's kernel exp(-q_k/2) along the segment from y to c (closed form
  with erf). With one component G = Sigma^-1 and d is the ordinary Mahalanobis distance.
- AMV: the largest eigenvalue of the mixture covariance averaged over the window's
  (agent, step) points.

Both are per window (mean over the window's scored agents and steps) and averaged over
windows, as the reference does with one window per batch. Differences from the reference,
all deliberate: the fits are seeded (``amd_seed``); the GMM Mahalanobis weights are
computed in log space, where the reference's exp/erf underflow turns a far-off truth into
a NaN that it silently reports as distance 0; only scored agents count.

The fits dominate the cost of every metric here. sklearn's ``GaussianMixture`` takes
milliseconds per fit, i.e. hours per scene, so the default backend is a batched torch EM
over all (agent, step) groups at once that follows sklearn's algorithm (k-means++ then
Lloyd for the initial responsibilities, EM with tol 1e-3 on the mean log-likelihood,
reg_covar 1e-6, at most 100 iterations, BIC with 6k - 1 parameters). ``amd_backend =
"sklearn"`` runs sklearn itself across ``amd_workers`` processes (default 2), for
reference; on clear-cut data the two agree to 1e-6, elsewhere they find different local
optima at the same rate. A deterministic model's identical samples give a covariance of
reg_covar (1e-6 m^2), so its AMD is its error in millimetres, as the definition implies.

Samples: the evaluation's K (20) by default; Social-Implicit used 1000 (``amd_samples``,
drawn afresh like KDE-NLL's, about 10x the cost). With 20 samples the BIC sometimes
(about 1 group in 10 for a Gaussian cloud, with sklearn too) accepts an extra component
sitting on one or two samples, whose tiny covariance inflates that group's AMD; with
1000 samples the penalty rules such components out.
"""

from __future__ import annotations

import math
from concurrent.futures import ProcessPoolExecutor
from dataclasses import dataclass
from multiprocessing import get_context

import numpy as np
import torch

from trajbench.protocols.draws import (
    SALT_GMM,
    derived_generator,
    draw_chunks,
    inv_logdet_2x2,
    max_eigenvalue_2x2,
    memo,
    option,
    quad_form,
    sample_major,
    scored_agents,
)
from trajbench.protocols.gmm_sklearn import fit_groups
from trajbench.protocols.metric_registry import (
    Metric,
    MetricContext,
    MetricStats,
    mean_of_first,
    register_metric,
)

REG_COVAR = 1e-6
TOL = 1e-3
MAX_ITER = 100
_EPS = 10 * torch.finfo(torch.float64).eps
_ELEMENTS_PER_PASS = 2_000_000


@dataclass
class GMM:
    """Fitted mixtures of G groups, padded to K components (unused ones have weight 0)."""

    weights: torch.Tensor  # (G, K)
    means: torch.Tensor  # (G, K, 2)
    covs: torch.Tensor  # (G, K, 2, 2)

    @property
    def n_components(self) -> torch.Tensor:
        return (self.weights > 0).sum(1)

    def moments(self) -> tuple[torch.Tensor, torch.Tensor]:
        """Mixture mean (G, 2) and covariance (G, 2, 2) by the law of total covariance."""
        w = self.weights
        center = (w[..., None] * self.means).sum(1)
        dev = self.means - center[:, None]
        between = (w[..., None, None] * dev[..., :, None] * dev[..., None, :]).sum(1)
        within = (w[..., None, None] * self.covs).sum(1)
        return center, within + between


# -- batched EM, sample-major: points (N, 2, G), parameters (k, G) ----------------------


@dataclass
class _Params:
    """k components of G mixtures: weight, mean (m0, m1), covariance (sxx, sxy, syy)."""

    w: torch.Tensor
    m0: torch.Tensor
    m1: torch.Tensor
    sxx: torch.Tensor
    sxy: torch.Tensor
    syy: torch.Tensor

    def take(self, idx: torch.Tensor) -> _Params:
        return _Params(*(getattr(self, f)[:, idx] for f in _FIELDS))

    def put(self, idx: torch.Tensor, other: _Params) -> None:
        for f in _FIELDS:
            getattr(self, f)[:, idx] = getattr(other, f)

    def to_gmm(self) -> GMM:
        means = torch.stack([self.m0, self.m1], -1).transpose(0, 1)
        row0 = torch.stack([self.sxx, self.sxy], -1)
        row1 = torch.stack([self.sxy, self.syy], -1)
        return GMM(self.w.T, means, torch.stack([row0, row1], -2).transpose(0, 1))


_FIELDS = ("w", "m0", "m1", "sxx", "sxy", "syy")


def _argmin0(d: torch.Tensor) -> torch.Tensor:
    """argmin over a short leading dim (k, ...): elementwise, much faster than argmin(0)."""
    best, label = d[0], torch.zeros(d.shape[1:], dtype=torch.long, device=d.device)
    for j in range(1, d.shape[0]):
        closer = d[j] < best
        best = torch.where(closer, d[j], best)
        label = label.masked_fill_(closer, j)
    return label


def _logsumexp0(x: torch.Tensor) -> torch.Tensor:
    """logsumexp over a short leading dim (k, ...), elementwise."""
    m = x[0]
    for j in range(1, x.shape[0]):
        m = torch.maximum(m, x[j])
    return (x - m).exp_().sum(0).log_().add_(m)


def _log_prob(x0: torch.Tensor, x1: torch.Tensor, p: _Params) -> torch.Tensor:
    """Weighted component log-densities (k, N, G) of points x0, x1 (N, G)."""
    det = p.sxx * p.syy - p.sxy * p.sxy  # (k, G)
    a, b, c = (v[:, None] for v in (p.syy / det, -2 * p.sxy / det, p.sxx / det))
    d0, d1 = x0 - p.m0[:, None], x1 - p.m1[:, None]  # (k, N, G)
    q = torch.addcmul(torch.addcmul(a * d0 * d0, b * d0, d1), c * d1, d1)
    const = torch.log(p.w) - math.log(2 * math.pi) - 0.5 * torch.log(det)
    return q.mul_(-0.5).add_(const[:, None])


def _m_step(x0: torch.Tensor, x1: torch.Tensor, resp: torch.Tensor, reg: float) -> _Params:
    """sklearn's ``_estimate_gaussian_parameters`` for full covariances, resp (k, N, G)."""
    nk = resp.sum(1) + _EPS  # (k, G)
    m0, m1 = (resp * x0).sum(1) / nk, (resp * x1).sum(1) / nk
    d0, d1 = x0 - m0[:, None], x1 - m1[:, None]
    rd0 = resp * d0
    sxx = (rd0 * d0).sum(1) / nk + reg
    sxy = (rd0 * d1).sum(1) / nk
    syy = (resp * d1 * d1).sum(1) / nk + reg
    return _Params(nk / nk.sum(0), m0, m1, sxx, sxy, syy)


def _kmeans_labels(
    x0: torch.Tensor, x1: torch.Tensor, k: int, generator: torch.Generator
) -> torch.Tensor:
    """Greedy k-means++ seeding (sklearn's, 2 + log k trials), then Lloyd to a fixed
    point, per group; labels (N, G)."""
    n, g = x0.shape
    cols = torch.arange(g, device=x0.device)
    first = torch.randint(n, (g,), generator=generator).to(x0.device)
    c0, c1 = [x0[first, cols]], [x1[first, cols]]
    closest = (x0 - c0[0]).square_() + (x1 - c1[0]).square_()  # (N, G)
    trials = 2 + int(math.log(k))
    for _ in range(1, k):
        probs = (closest.T + 1e-300).cpu()
        cand = torch.multinomial(probs, trials, replacement=True, generator=generator).T
        cand = cand.to(x0.device)  # (L, G)
        cx0, cx1 = x0[cand, cols], x1[cand, cols]  # (L, G)
        dist = (x0 - cx0[:, None]).square_() + (x1 - cx1[:, None]).square_()  # (L, N, G)
        new_closest = torch.minimum(closest, dist)
        best = new_closest.sum(1).argmin(0)  # (G,)
        closest = new_closest[best, :, cols].T
        c0.append(cx0[best, cols])
        c1.append(cx1[best, cols])
    cen0, cen1 = torch.stack(c0), torch.stack(c1)  # (k, G)
    comp = torch.arange(k, device=x0.device)[:, None, None]

    def assign(a0, a1, m0, m1):
        return _argmin0((a0 - m0[:, None]).square_() + (a1 - m1[:, None]).square_())

    labels = assign(x0, x1, cen0, cen1)
    active = cols
    for _ in range(MAX_ITER):
        a0, a1, la = x0[:, active], x1[:, active], labels[:, active]
        onehot = (la == comp).to(x0.dtype)  # (k, N, g)
        count = onehot.sum(1)
        keep = count == 0
        m0 = torch.where(keep, cen0[:, active], (onehot * a0).sum(1) / count.clamp_min(1))
        m1 = torch.where(keep, cen1[:, active], (onehot * a1).sum(1) / count.clamp_min(1))
        new = assign(a0, a1, m0, m1)
        cen0[:, active], cen1[:, active], labels[:, active] = m0, m1, new
        active = active[(new != la).any(0)]
        if active.numel() == 0:
            break
    return labels


def fit_gmm(
    x: torch.Tensor, k: int, generator: torch.Generator, reg: float = REG_COVAR
) -> tuple[GMM, torch.Tensor]:
    """EM fit of k full-covariance components to every group of x (N, 2, G); BIC (G,).

    sklearn's algorithm: responsibilities from k-means labels, then EM until the mean
    log-likelihood moves by less than 1e-3 (each group stops on its own), at most 100
    iterations; BIC with 6k - 1 free parameters.
    """
    params, bic = _fit(x[:, 0], x[:, 1], k, generator, reg)
    return params.to_gmm(), bic


def _fit(x0: torch.Tensor, x1: torch.Tensor, k: int, generator: torch.Generator, reg: float):
    n, g = x0.shape
    if k == 1:
        p = _m_step(x0, x1, torch.ones(1, n, g, dtype=x0.dtype, device=x0.device), reg)
    else:
        labels = _kmeans_labels(x0, x1, k, generator)
        comp = torch.arange(k, device=x0.device)[:, None, None]
        p = _m_step(x0, x1, (labels == comp).to(x0.dtype), reg)
        lower = torch.full((g,), -math.inf, dtype=x0.dtype, device=x0.device)
        active = torch.arange(g, device=x0.device)
        for _ in range(MAX_ITER):
            a0, a1, pa = x0[:, active], x1[:, active], p.take(active)
            logp = _log_prob(a0, a1, pa)
            norm = _logsumexp0(logp)  # (N, g)
            p.put(active, _m_step(a0, a1, logp.sub_(norm).exp_(), reg))
            bound = norm.mean(0)
            done = (bound - lower[active]).abs() < TOL
            lower[active] = bound
            active = active[~done]
            if active.numel() == 0:
                break
    score = _logsumexp0(_log_prob(x0, x1, p)).mean(0)
    return p, -2 * score * n + (6 * k - 1) * math.log(n)


def fit_best_gmm(x: torch.Tensor, generator: torch.Generator, max_components: int = 4) -> GMM:
    """Social-Implicit's early-stopped BIC selection, batched over the groups of x
    (N, 2, G): k = 1, 2, ... while the BIC drops, at most ``max_components``."""
    center = x.mean(0)  # (2, G): the fit is translation invariant; centred for precision
    x0, x1 = x[:, 0] - center[0], x[:, 1] - center[1]
    best, best_bic = _fit(x0, x1, 1, generator, REG_COVAR)
    g = x0.shape[1]
    pad = max_components - 1
    zeros = torch.zeros(pad, g, dtype=x.dtype, device=x.device)
    ones = torch.ones(pad, g, dtype=x.dtype, device=x.device)
    out = _Params(
        *(torch.cat([getattr(best, f), ones if f in ("sxx", "syy") else zeros]) for f in _FIELDS)
    )
    active = torch.arange(g, device=x.device)
    for k in range(2, max_components + 1):
        fit, bic = _fit(x0[:, active], x1[:, active], k, generator, REG_COVAR)
        better = bic < best_bic[active]
        idx = active[better]
        best_bic[idx] = bic[better]
        for f in _FIELDS:
            col = getattr(out, f)
            col[:k, idx] = getattr(fit, f)[:, better]
            col[k:, idx] = 0.0 if f not in ("sxx", "syy") else 1.0
        active = idx
        if active.numel() == 0:
            break
    gmm = out.to_gmm()
    return GMM(gmm.weights, gmm.means + center.T[:, None], gmm.covs)


# -- sklearn reference backend -----------------------------------------------------------


def fit_best_gmm_sklearn(
    x: torch.Tensor, max_components: int = 4, seed: int = 0, workers: int = 2
) -> GMM:
    """The same selection with sklearn itself, for x (N, 2, G), over ``workers`` processes."""
    arr = x.double().permute(2, 0, 1).cpu().numpy()  # (G, N, 2)
    parts = np.array_split(arr, max(1, min(workers, len(arr))))
    if workers <= 1 or len(parts) == 1:
        results = [fit_groups(p, max_components, seed) for p in parts]
    else:  # spawned workers import only numpy and sklearn (gmm_sklearn has no torch)
        with ProcessPoolExecutor(len(parts), mp_context=get_context("spawn")) as pool:
            n = len(parts)
            results = list(pool.map(fit_groups, parts, [max_components] * n, [seed] * n))
    w, m, c = (torch.from_numpy(np.concatenate(r)).to(x.device) for r in zip(*results, strict=True))
    return GMM(w, m, c)


# -- the distance --------------------------------------------------------------------


def _log_ndtr_diff(hi: torch.Tensor, lo: torch.Tensor) -> torch.Tensor:
    """log(Phi(hi) - Phi(lo)) for hi > lo, stable in both tails and for hi close to lo."""
    flip = lo > 0
    h, low = torch.where(flip, -lo, hi), torch.where(flip, -hi, lo)
    lh, ll = torch.special.log_ndtr(h), torch.special.log_ndtr(low)
    exact = lh + torch.log1p(-torch.exp(ll - lh))
    mid = 0.5 * (h + low)
    narrow = -0.5 * mid * mid - 0.5 * math.log(2 * math.pi) + torch.log(h - low)
    return torch.where(h - low < 1e-6, narrow, exact)


def gmm_mahalanobis(gmm: GMM, y: torch.Tensor) -> torch.Tensor:
    """Social-Implicit's Mahalanobis distance (G,) of points y (G, 2) to each GMM's mean."""
    center, _ = gmm.moments()
    v = center - y  # (G, 2)
    prec, _ = inv_logdet_2x2(gmm.covs)  # (G, K, 2, 2)
    u = gmm.means - y[:, None]  # (G, K, 2)
    vv = v[:, None].expand_as(u)
    vpv = quad_form(prec, vv)
    vpu = (vv[..., :, None] * prec * u[..., None, :]).sum((-1, -2))
    upu = quad_form(prec, u)
    b2 = 1 / vpv
    a = b2 * vpu
    z = upu - b2 * vpu * vpu
    sb = torch.sqrt(b2)
    log_pk = 0.5 * torch.log(2 * math.pi * b2) - 0.5 * z + _log_ndtr_diff((1 - a) / sb, -a / sb)
    alpha = torch.softmax(torch.log(gmm.weights) + log_pk, -1)  # (G, K)
    g_mat = (alpha[..., None, None] * prec).sum(1)
    dist = torch.sqrt(quad_form(g_mat, v).clamp_min(0))
    return torch.where(v.square().sum(-1) > 0, dist, torch.zeros_like(dist))


# -- the metrics ----------------------------------------------------------------------


def _amd_pass(ctx: MetricContext) -> tuple[MetricStats, MetricStats]:
    """Per window with a scored agent: [mean AMD] and [AMV]."""
    n = option(ctx, "amd_samples", 0) or ctx.prediction.samples.shape[0]
    max_k = option(ctx, "amd_max_components", 4)
    backend = option(ctx, "amd_backend", "torch")
    workers = option(ctx, "amd_workers", 2)
    seed = option(ctx, "amd_seed", 0)
    amd_rows, amv_rows, wins = [], [], []
    for sl, samples, sub in draw_chunks(ctx, n):
        b_idx, v_idx = scored_agents(sub)
        if b_idx.numel() == 0:
            continue
        x = sample_major(samples, b_idx, v_idx).double()  # (N, 2, A * T)
        a, t, ns = b_idx.numel(), sub.pred_len, x.shape[0]
        truth = sample_major(sub.fut[None], b_idx, v_idx)[0].T.double()  # (A * T, 2)
        if backend == "sklearn":
            gmm = fit_best_gmm_sklearn(x, max_k, seed, workers)
            dist, cov = gmm_mahalanobis(gmm, truth).cpu(), gmm.moments()[1].cpu()
        elif backend == "torch":
            gen = derived_generator(ctx, sl, SALT_GMM, seed, device="cpu")
            dist = torch.empty(a * t, dtype=torch.float64)
            cov = torch.empty(a * t, 2, 2, dtype=torch.float64)
            step = max(1, _ELEMENTS_PER_PASS // (ns * max_k))
            for s in range(0, a * t, step):
                e = slice(s, s + step)
                gmm = fit_best_gmm(x[:, :, e], gen, max_k)
                dist[e], cov[e] = gmm_mahalanobis(gmm, truth[e]).cpu(), gmm.moments()[1].cpu()
        else:
            raise ValueError(f"amd_backend must be 'torch' or 'sklearn', not {backend!r}")
        owner = b_idx.cpu().repeat_interleave(t)  # window (within the chunk) of each group
        nb = sub.batch_size
        count = torch.zeros(nb, dtype=torch.float64).index_add_(
            0, owner, torch.ones(a * t).double()
        )
        dsum = torch.zeros(nb, dtype=torch.float64).index_add_(0, owner, dist)
        csum = torch.zeros(nb, 2, 2, dtype=torch.float64).index_add_(0, owner, cov)
        has = count > 0
        amd_rows.append((dsum[has] / count[has]).unsqueeze(1))
        amv_rows.append(max_eigenvalue_2x2(csum[has] / count[has, None, None]).unsqueeze(1))
        wins.append(ctx.window_index[sl][has])
    win = torch.cat(wins) if wins else torch.zeros(0, dtype=torch.long)
    empty = torch.zeros(0, 1, dtype=torch.float64)
    amd = torch.cat(amd_rows) if amd_rows else empty
    amv = torch.cat(amv_rows) if amv_rows else empty
    return MetricStats(amd, win), MetricStats(amv, win.clone())


def _amd_stats(ctx: MetricContext, which: int) -> MetricStats:
    return memo(ctx, "amd", lambda: _amd_pass(ctx))[which]


register_metric(
    Metric(
        name="amd",
        description=(
            "AMD (Social-Implicit): Mahalanobis distance for GMMs of the true position to a "
            "GMM (1-4 components, early-stopped BIC) fitted to the K samples of each agent "
            "and step (option amd_samples for more); unitless"
        ),
        higher_is_better=False,
        compute=lambda ctx: _amd_stats(ctx, 0),
        aggregate=mean_of_first,
        unit="",
        group="probabilistic",
        aggregation="mean over the window's (scored agent, step), then over windows",
    )
)

register_metric(
    Metric(
        name="amv",
        description=(
            "AMV (Social-Implicit): the largest eigenvalue of the averaged covariance: each "
            "(agent, step)'s GMM mixture covariance (law of total covariance; at an EM fixed "
            "point this is the sample covariance of the K samples plus reg_covar, whatever "
            "the fit) averaged over the window's scored (agent, step), then its top "
            "eigenvalue; a spread, lower is tighter; read together with amd"
        ),
        higher_is_better=False,
        compute=lambda ctx: _amd_stats(ctx, 1),
        aggregate=mean_of_first,
        unit="m^2",
        group="probabilistic",
        aggregation="per window, then mean over windows",
    )
)
