"""Collision rates after TrajNet++ (Kothari et al., T-ITS 2021).

TrajNet++'s test (``trajnetplusplustools.metrics.collision``) checks whether two paths
come within twice the person radius (2 x 0.1 m), on the predicted frames and at
``inter_parts = 2`` linearly interpolated parts per frame-to-frame segment (the segment's
midpoint as well as its ends). Option ``collision_parts`` sets the interpolation (0: the
exact minimum distance of linear motion within each segment). Three metrics use it:

- ``collision_all_pairs`` (called ``collision`` before; the old name is an alias and
  stored results are renamed on load): a window collides in a sample when *any* pair of
  its agents does; the fraction of (window, sample) pairs that collide, i.e. per window
  the fraction of its K samples with a collision, averaged over windows. Not TrajNet++'s
  number: it scores every pair and every sample, so it grows with crowd size and K.
- ``col_i``: TrajNet++ Col-I literally (its evaluator's "collision in predictions"):
  the *primary* agent's prediction 0 against every neighbour's prediction 0, 1 if any
  neighbour is hit, averaged over scenes that have a neighbour. TrajNet++ builds one
  scene per primary pedestrian; here every scored agent of a window is the primary once,
  so a row is a (window, scored agent with a real neighbour).
- ``col_ii``: TrajNet++ Col-II (its "collisions in GT"): the primary's prediction 0
  against the neighbours' *true* futures, same rows.

(TrajNet++'s ``fast_evaluator.py`` prints these two under swapped labels; the names here
follow the paper, ``trajnet_evaluator.py`` and the maintainers, for whom Col-I is -1 when
a submission lacks the neighbours' predictions: vita-epfl/trajnetplusplusdataset#8.
Col-I of one prediction is noisy: on HOTEL, official Social-STGCNN, sampling seeds 0-4
give col_i 0.103 +- 0.009, col_ii 0.047 +- 0.003, collision_all_pairs 0.164.)

Only real agents (mask) count, and only pairs with at least one scored agent. A robot
node (seen, never scored) is an obstacle at its *ground-truth* future: its prediction is
never scored and may be arbitrary, while the path it actually drove is what pedestrians
had to avoid. Windows without such a pair have no rows. The second column of each row is
whether the ground truth itself collides (a reference for the scene's crowding).
"""

from __future__ import annotations

import torch

from trajbench.protocols.draws import option
from trajbench.protocols.metric_registry import (
    Metric,
    MetricContext,
    MetricStats,
    mean_of_first,
    register_metric,
)

PERSON_RADIUS = 0.1
INTER_PARTS = 2
_ELEMENTS_PER_PASS = 1 << 21


def pair_min_sqdist(rel0: torch.Tensor, rel1: torch.Tensor, parts: int) -> torch.Tensor:
    """Minimum over the horizon of the squared distance of agent pairs (..., T) -> (...).

    rel0, rel1: x and y of the pairs' relative position at the predicted frames; linear
    motion between frames makes the relative motion linear too. ``parts`` > 0 checks the
    frames and ``parts - 1`` evenly spaced points inside each segment (TrajNet++:
    2 -> midpoints); 0 takes each segment's exact closest approach.
    """
    best = torch.addcmul(rel0 * rel0, rel1, rel1).amin(-1)
    d0, d1 = rel0[..., 1:] - rel0[..., :-1], rel1[..., 1:] - rel1[..., :-1]
    r0, r1 = rel0[..., :-1], rel1[..., :-1]
    if parts == 0:
        along = torch.addcmul(r0 * d0, r1, d1).neg_()
        tau = (along / torch.addcmul(d0 * d0, d1, d1).clamp_min(1e-30)).clamp_(0, 1)
        p0, p1 = torch.addcmul(r0, tau, d0), torch.addcmul(r1, tau, d1)
        return torch.minimum(best, torch.addcmul(p0 * p0, p1, p1).amin(-1))
    for f in range(1, parts):
        p0, p1 = torch.add(r0, d0, alpha=f / parts), torch.add(r1, d1, alpha=f / parts)
        best = torch.minimum(best, torch.addcmul(p0 * p0, p1, p1).amin(-1))
    return best


def _pair_offsets(shape: torch.Size, b: torch.Tensor, v: torch.Tensor) -> torch.Tensor:
    """Flat offsets (E, T) of agent v of window b at every step in a (B, T, V, 2) block."""
    _, t, nv, _ = shape
    steps = torch.arange(t, device=b.device)
    return ((b[:, None] * t + steps) * nv + v[:, None]) * 2


def min_pair_distance(
    paths: torch.Tensor, b: torch.Tensor, i: torch.Tensor, j: torch.Tensor, parts: int
) -> torch.Tensor:
    """Squared closest approach (S, E) of pairs (window b, agents i, j) in paths
    (S, B, T, V, 2), in chunks of pairs; only the listed pairs are computed."""
    s_count = paths.shape[0]
    flat = paths.reshape(s_count, -1)
    out = torch.empty(s_count, b.numel(), dtype=paths.dtype, device=paths.device)
    step = max(1, _ELEMENTS_PER_PASS // (s_count * paths.shape[2]))
    for s in range(0, b.numel(), step):
        e = slice(s, s + step)
        oi = _pair_offsets(paths.shape[1:], b[e], i[e])
        oj = _pair_offsets(paths.shape[1:], b[e], j[e])
        shape = (s_count, *oi.shape)

        def coord(c: int, oi=oi, oj=oj, shape=shape) -> torch.Tensor:
            pi = flat.index_select(1, (oi + c).reshape(-1)).view(shape)
            return pi - flat.index_select(1, (oj + c).reshape(-1)).view(shape)

        out[:, e] = pair_min_sqdist(coord(0), coord(1), parts)
    return out


def compute_collision(ctx: MetricContext) -> MetricStats:
    """Per window with an eligible pair: [fraction of samples colliding, truth collides]."""
    batch = ctx.batch
    parts = option(ctx, "collision_parts", INTER_PARTS)
    thresh = (2 * option(ctx, "person_radius", PERSON_RADIUS)) ** 2
    v = batch.max_agents
    i, j = torch.triu_indices(v, v, 1, device=batch.fut.device)
    real, scored = batch.mask, batch.mask & batch.scored
    eligible = real[:, i] & real[:, j] & (scored[:, i] | scored[:, j])  # (B, P)
    b, p = eligible.nonzero(as_tuple=True)
    i, j = i[p], j[p]
    robot = (real & ~batch.scored)[None, :, None, :, None]
    samples = ctx.prediction.samples
    if robot.any():
        samples = torch.where(robot, batch.fut.unsqueeze(0).to(samples.dtype), samples)
    k = samples.shape[0]
    hit = min_pair_distance(samples.contiguous(), b, i, j, parts) <= thresh  # (K, E)
    per_window = torch.zeros(k, batch.batch_size, device=hit.device)
    pred = per_window.index_add_(1, b, hit.to(per_window.dtype)).gt(0).double().mean(0)
    truth_hit = min_pair_distance(batch.fut[None].contiguous(), b, i, j, parts)[0] <= thresh
    truth = torch.zeros(batch.batch_size, device=hit.device).index_add_(0, b, truth_hit.float())
    has = eligible.any(-1)
    rows = torch.stack([pred, truth.gt(0).double()], 1)[has]
    return MetricStats(rows.cpu(), ctx.window_index[has.cpu()])


def compute_primary_collisions(ctx: MetricContext) -> MetricStats:
    """Per (window, scored agent with a real neighbour): [Col-I hit, Col-II hit] of its
    prediction 0 against the neighbours' prediction 0 (robots: their true path) and
    against the neighbours' true futures."""

    def make() -> MetricStats:
        batch = ctx.batch
        parts = option(ctx, "collision_parts", INTER_PARTS)
        thresh = (2 * option(ctx, "person_radius", PERSON_RADIUS)) ** 2
        v, nb = batch.max_agents, batch.batch_size
        real, primary = batch.mask, batch.mask & batch.scored
        pred0 = ctx.prediction.samples[:1]
        fut = batch.fut.unsqueeze(0).to(pred0.dtype)
        robot = (real & ~batch.scored)[None, :, None, :, None]
        pred0 = torch.where(robot, fut, pred0)
        paths = torch.cat([pred0, fut], 3).contiguous()  # agents 0..V-1 predicted, V.. true
        i, j = torch.meshgrid(torch.arange(v), torch.arange(v), indexing="ij")
        off = i != j
        i, j = i[off].to(real.device), j[off].to(real.device)
        b, p = (primary[:, i] & real[:, j]).nonzero(as_tuple=True)
        i, j = i[p], j[p]
        flat = b * v + i
        rows = []
        for target in (j, j + v):  # Col-I: predicted neighbours; Col-II: true neighbours
            hit = min_pair_distance(paths, b, i, target, parts)[0] <= thresh
            per = torch.zeros(nb * v, dtype=torch.float64, device=hit.device)
            rows.append(per.index_add_(0, flat, hit.double()).gt(0).double())
        has = (
            torch.zeros(nb * v, device=flat.device)
            .index_add_(0, flat, torch.ones_like(flat, dtype=torch.float32))
            .gt(0)
        )
        out = torch.stack(rows, 1)[has]
        win = torch.div(has.nonzero().flatten(), v, rounding_mode="floor")
        return MetricStats(out.cpu(), ctx.window_index[win.cpu()])

    return ctx.memo("collision.primary", make)


def _mean_of_second(rows: torch.Tensor) -> float:
    return float(rows[:, 1].mean()) if rows.numel() else float("nan")


for _name, _what, _agg in (
    ("col_i", "neighbours' prediction 0 (robots: their true path)", mean_of_first),
    ("col_ii", "neighbours' true futures", _mean_of_second),
):
    register_metric(
        Metric(
            name=_name,
            description=(
                f"TrajNet++ {'Col-I' if _name == 'col_i' else 'Col-II'}: fraction of primary "
                f"agents whose prediction 0 comes within 0.2 m of one of the {_what}, at the "
                "predicted frames and segment midpoints; each scored agent is the primary once"
            ),
            higher_is_better=False,
            compute=compute_primary_collisions,
            aggregate=_agg,
            unit="fraction",
            group="probabilistic",
            aggregation="mean over (window, scored agent) with a real neighbour",
        )
    )


register_metric(
    Metric(
        name="collision_all_pairs",
        description=(
            "collisions over all pairs and all samples (not TrajNet++ Col-I, see col_i): "
            "fraction of (window, sample) where any two predicted agents come within 0.2 m, "
            "checked at the predicted frames and segment midpoints (linear interpolation); "
            "per window over its K samples, averaged over windows; robots are obstacles at "
            "their true path"
        ),
        higher_is_better=False,
        compute=compute_collision,
        aggregate=mean_of_first,
        unit="fraction",
        group="probabilistic",
        aggregation="mean over samples, then over windows with an agent pair",
    )
)
