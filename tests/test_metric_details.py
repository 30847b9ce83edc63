"""Issue 18's metric details: ECE without a Monte-Carlo floor, TrajNet++ Col-I/II, the
renamed all-pairs collision rate (alias and stored-result migration)."""

from __future__ import annotations

import torch

from tests.test_probabilistic import (
    GaussianModel,
    SampleModel,
    _crossing,
    context,
    gaussian_windows,
    still_window,
)
from trajbench.protocols.calibration import (
    LEVELS,
    calibration_curve,
    expected_calibration_error,
    mixture_hdr_level,
)
from trajbench.protocols.evaluate import evaluate_windows
from trajbench.protocols.metric_registry import get_metric, resolve_metrics
from trajbench.protocols.results import EvalResult


def _truth_from_mixture(g: int, seed: int, m: int = 1) -> tuple[torch.Tensor, ...]:
    """G points, each with an m-component equal-weight mixture and a truth drawn from it.

    The HDR draws are stratified (component h mod M), so the truth is exchangeable with
    them, and its rank exactly uniform, for M = 1; for M > 1 stratification makes the
    count less variable than a binomial and the randomised rank is nearly, not exactly,
    uniform."""
    gen = torch.Generator().manual_seed(seed)
    mean = torch.randn(m, 2, g, generator=gen, dtype=torch.float64)
    sx, sy = (0.2 + torch.rand(m, g, generator=gen, dtype=torch.float64) for _ in range(2))
    r = 0.8 * (2 * torch.rand(m, g, generator=gen, dtype=torch.float64) - 1)
    cov = torch.stack([sx * sx, r * sx * sy, r * sx * sy, sy * sy], 1)  # (M, 4, G)
    comp = torch.randint(0, m, (g,), generator=gen)
    e0, e1 = torch.randn(2, g, generator=gen, dtype=torch.float64)
    cols = torch.arange(g)
    s0, s1, rr = sx[comp, cols], sy[comp, cols], r[comp, cols]
    truth = torch.stack(
        [
            mean[comp, 0, cols] + s0 * e0,
            mean[comp, 1, cols] + s1 * (rr * e0 + torch.sqrt(1 - rr * rr) * e1),
        ]
    )
    return mean, cov, truth


def test_randomised_rank_removes_the_mixture_floor():
    # with n = 4 draws the plain rank R / n gives coverage (floor(4p) + 1) / 5: an ECE
    # floor of 0.1 for a perfectly calibrated model; (R + U) / (n + 1) has none
    mean, cov, truth = _truth_from_mixture(40_000, seed=1)
    plain = mixture_hdr_level(mean, cov, truth, 4, torch.Generator().manual_seed(2))
    rand = mixture_hdr_level(
        mean, cov, truth, 4, torch.Generator().manual_seed(2), torch.Generator().manual_seed(3)
    )
    floor = sum(abs((int(4 * p) + 1) / 5 - p) for p in LEVELS) / len(LEVELS)
    assert abs(expected_calibration_error(plain) - floor) < 0.01
    assert expected_calibration_error(rand) < 0.006  # sampling noise only, ~0.002
    assert rand.min() >= 0 and rand.max() < 1
    # the same R underneath: the randomised level lies in [R, R + 1) / (n + 1)
    r = plain * 4
    assert torch.all((rand * 5 >= r - 1e-9) & (rand * 5 < r + 1))
    # a 2-component mixture (stratified draws): the floor is gone there too
    mean, cov, truth = _truth_from_mixture(40_000, seed=8, m=2)
    rand = mixture_hdr_level(
        mean, cov, truth, 4, torch.Generator().manual_seed(2), torch.Generator().manual_seed(3)
    )
    assert expected_calibration_error(rand) < 0.02


def test_randomised_rank_is_seeded():
    mean, cov, truth = _truth_from_mixture(500, seed=4)

    def run():
        g, rg = torch.Generator().manual_seed(5), torch.Generator().manual_seed(6)
        return mixture_hdr_level(mean, cov, truth, 8, g, rg)

    assert torch.equal(run(), run())


def test_mixture_and_sample_paths_have_no_floor_through_the_metric():
    windows = gaussian_windows(400, 3, seed=7)
    for model, opts in (
        (GaussianModel(components=2), {"hdr_samples": 5}),
        (SampleModel(), {"coverage_kde_samples": 60, "coverage_eval_samples": 5}),
    ):
        ev = evaluate_windows(model, windows, metrics=["ece"], k=20, options=opts)
        curve = calibration_curve(ev.stats["ece"].rows)
        # plain ranks with n = 5 would be off by up to 1/6 at some level
        assert max(abs(curve[p] - p) for p in LEVELS) < 0.04, (model, curve)
        again = evaluate_windows(model, windows, metrics=["ece"], k=20, options=opts)
        assert again.values["ece"] == ev.values["ece"]


def test_col_i_scores_the_primary_prediction_zero_only():
    path = _crossing(0.4)  # agents 0 and 1 cross (collide at the segment midpoint)
    far = torch.stack([torch.linspace(20, 24, 12), torch.zeros(12)], -1)[:, None]
    window = still_window(torch.cat([path, far], 1) + 0.0)  # truth: the crossing too
    samples = torch.cat([path, far], 1).expand(3, 1, 12, 3, 2).clone()
    samples[0, 0, :, 1, 1] += 1.0  # prediction 0: agent 1 passes 1 m to the side
    ctx = context(samples, [window])
    col_i = get_metric("col_i").compute(ctx)
    # rows: agents 0, 1, 2 as primary; only prediction 0 counts, which does not collide
    assert col_i.rows[:, 0].tolist() == [0.0, 0.0, 0.0]
    # Col-II: prediction 0 of agent 0 hits agent 1's true path; agent 1's (moved) one
    # passes 1 m from agent 0's true path; agent 2 is far from everyone
    assert col_i.rows[:, 1].tolist() == [1.0, 0.0, 0.0]
    assert get_metric("col_ii").aggregate(col_i.rows) == 1 / 3
    # the all-pairs rate counts every sample: 2 of 3 collide
    pairs = get_metric("collision_all_pairs").compute(context(samples, [window]))
    assert float(pairs.rows[0, 0]) == 2 / 3
    samples[0, 0, :, 1, 1] -= 1.0  # now prediction 0 collides: agents 0 and 1 both hit
    assert get_metric("col_i").compute(context(samples, [window])).rows[:, 0].tolist() == [
        1.0,
        1.0,
        0.0,
    ]


def test_col_i_needs_a_neighbour_and_treats_robots_as_their_truth():
    path = _crossing(0.4)
    lone = still_window(path[:, :1])
    assert get_metric("col_i").compute(context(path[None, None, :, :1], [lone])).rows.numel() == 0
    robot = still_window(path, scored=torch.tensor([True, False]))
    samples = path[None, None].clone()
    samples[..., 1, :] += 50.0  # the robot's prediction is never used
    rows = get_metric("col_i").compute(context(samples, [robot])).rows
    assert rows.tolist() == [[1.0, 1.0]]  # one row: the robot is never a primary


def test_old_collision_name_is_an_alias_and_stored_results_migrate():
    assert get_metric("collision").name == "collision_all_pairs"
    assert resolve_metrics("ade,collision") == ["ade", "collision_all_pairs"]
    stored = {
        "model": "m",
        "weights": "w",
        "protocol": "eth_ucy",
        "k": 20,
        "seeds": [0],
        "scenes": [
            {
                "scene": "eth",
                "metrics": {"ade": 0.5, "collision": 0.1},
                "num_windows": 1,
                "num_agents": 2,
                "metrics_std": {"collision": 0.01},
                "extra": {},
            }
        ],
        "config": {"metrics": ["ade", "collision"]},
        "provenance": {},
        "schema_version": 1,
    }
    r = EvalResult.from_dict(stored)
    assert r.scenes[0].metrics == {"ade": 0.5, "collision_all_pairs": 0.1}
    assert r.scenes[0].metrics_std == {"collision_all_pairs": 0.01}
    assert r.config["metrics"] == ["ade", "collision_all_pairs"]


def test_col_i_and_col_ii_equal_a_loop_over_primaries():
    from helpers import random_windows

    from trajbench.datasets.batch import collate
    from trajbench.protocols.collision import pair_min_sqdist

    windows = random_windows([2, 5, 3, 4, 2, 6], seed=3)
    batch = collate(windows)
    gen = torch.Generator().manual_seed(0)
    # predictions near the truth, in a tight space, so that some pairs collide
    samples = batch.fut[None] * 0.05 + 0.3 * torch.randn((2, *batch.fut.shape), generator=gen)
    truth = batch.fut * 0.05
    batch_small = type(batch)(
        batch.positions * 0.05, batch.rel, batch.laplacian, batch.mask, batch.scored
    )
    assert torch.allclose(batch_small.fut, truth)
    rows = get_metric("col_i").compute(context_for(samples, batch_small)).rows
    expected = []
    for b, w in enumerate(windows):
        n = w.num_agents
        for i in range(n):
            if n < 2:
                continue
            hit1 = hit2 = False
            for j in range(n):
                if j == i:
                    continue
                for other, flag in ((samples[0, b, :, j], 1), (truth[b, :, j], 2)):
                    rel = samples[0, b, :, i] - other
                    close = float(pair_min_sqdist(rel[:, 0], rel[:, 1], 2)) <= 0.04
                    if flag == 1:
                        hit1 |= close
                    else:
                        hit2 |= close
            expected.append([float(hit1), float(hit2)])
    assert rows.tolist() == expected
    assert 0 < rows[:, 0].sum() < len(expected)  # the case has hits and misses


def context_for(samples: torch.Tensor, batch) -> object:
    from trajbench.models.base import Prediction
    from trajbench.protocols.metric_registry import MetricContext

    return MetricContext(
        prediction=Prediction(samples),
        batch=batch,
        window_index=torch.arange(batch.batch_size),
        generator=torch.Generator().manual_seed(0),
    )
