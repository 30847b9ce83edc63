"""Seed statistics and the paired window bootstrap, on synthetic rows."""

from __future__ import annotations

import numpy as np
import pytest
import torch

from trajbench.datasets.window import Window
from trajbench.models.base import ModelMeta, Prediction
from trajbench.protocols.calibration import expected_calibration_error
from trajbench.protocols.metric_registry import MetricStats, mean_of_first, ratio_of_sums
from trajbench.protocols.stats import evaluate_seeds, paired_bootstrap, seed_summary


def paired_rows(windows: int, diff: float, seed: int) -> tuple[MetricStats, MetricStats]:
    """Per-agent errors of two models on the same windows (1-4 agents each): a shared
    per-window difficulty, model A worse by ``diff`` on average, independent noise."""
    rng = np.random.default_rng(seed)
    agents = rng.integers(1, 5, size=windows)
    win = np.repeat(np.arange(windows), agents)
    hard = rng.gamma(2.0, 0.5, size=windows)[win]
    b = hard + rng.normal(0, 0.2, size=win.size)
    a = hard + diff + rng.normal(0, 0.2, size=win.size)
    w = torch.from_numpy(win)
    return (
        MetricStats(torch.from_numpy(a)[:, None], w),
        MetricStats(torch.from_numpy(b)[:, None], w.clone()),
    )


def test_identical_models_give_zero():
    a, _ = paired_rows(50, 0.0, seed=1)
    assert paired_bootstrap(a, a, mean_of_first, n=200) == (0.0, 0.0, 0.0)


def test_ci_covers_the_true_difference_at_its_level():
    covered = 0
    trials = 150
    for t in range(trials):
        a, b = paired_rows(60, 0.1, seed=100 + t)
        # the truth for this draw: the population difference is 0.1
        _, lo, hi = paired_bootstrap(a, b, mean_of_first, n=300, seed=t)
        covered += lo <= 0.1 <= hi
    assert 0.88 <= covered / trials <= 0.99


def test_difference_and_ci_on_one_scene():
    a, b = paired_rows(400, 0.1, seed=2)
    diff, lo, hi = paired_bootstrap(a, b, mean_of_first, n=1000)
    assert diff == pytest.approx(float(a.rows.mean() - b.rows.mean()))
    assert lo < diff < hi and lo > 0.05 and hi < 0.15


def test_fast_paths_equal_the_generic_bootstrap():
    a, b = paired_rows(40, 0.1, seed=3)
    generic = lambda rows: mean_of_first(rows)  # noqa: E731  not in the fast table
    assert paired_bootstrap(a, b, mean_of_first, n=50, seed=5) == pytest.approx(
        paired_bootstrap(a, b, generic, n=50, seed=5)
    )
    ra = MetricStats(torch.cat([a.rows, torch.ones_like(a.rows)], 1), a.window)
    rb = MetricStats(torch.cat([b.rows, torch.ones_like(b.rows)], 1), b.window)
    assert paired_bootstrap(ra, rb, ratio_of_sums, n=50, seed=5) == pytest.approx(
        paired_bootstrap(ra, rb, lambda r: ratio_of_sums(r), n=50, seed=5)
    )
    u = torch.rand(a.rows.shape[0], 12, generator=torch.Generator().manual_seed(0)).double()
    ua, ub = MetricStats(u, a.window), MetricStats(u.sqrt(), a.window)
    assert paired_bootstrap(ua, ub, expected_calibration_error, n=20) == pytest.approx(
        paired_bootstrap(ua, ub, lambda r: expected_calibration_error(r), n=20)
    )


def test_windows_must_match():
    a, b = paired_rows(10, 0.0, seed=4)
    keep = b.window < 9
    with pytest.raises(ValueError, match="same windows"):
        paired_bootstrap(a, MetricStats(b.rows[keep], b.window[keep]), mean_of_first)


def test_seed_summary_mean_std_and_na():
    mean, std = seed_summary([{"ade": 1.0, "nll": None}, {"ade": 2.0, "nll": None}])
    assert mean == {"ade": 1.5, "nll": None}
    assert std["ade"] == pytest.approx(np.std([1.0, 2.0], ddof=1)) and std["nll"] is None
    _, one = seed_summary([{"ade": 1.0}])
    assert one == {"ade": None}


class Jitter:
    meta = ModelMeta(name="jitter", description="test")

    def predict(self, batch, *, num_samples, noise) -> Prediction:
        shape = (num_samples, batch.pred_len, 2)
        eps = noise.normal(shape, batch.mask).permute(1, 0, 2, 4, 3)  # (S, B, T, V, 2)
        return Prediction(batch.last_obs[None, :, None] + eps)


def test_evaluate_seeds_varies_only_with_the_seed():
    pos = torch.arange(40.0).reshape(20, 1, 2)
    windows = [Window(pos + i, (0,)) for i in range(4)]
    s = evaluate_seeds(Jitter(), windows, metrics=["ade", "apd"], seeds=[0, 1, 2], k=3)
    assert len(s.runs) == 3 and s.std["ade"] > 0
    again = evaluate_seeds(Jitter(), windows, metrics=["ade", "apd"], seeds=[0, 1, 2], k=3)
    assert again.mean == s.mean


def test_compare_rows_mark_the_better_model():
    from trajbench.bench.compare import compare_rows

    a, b = paired_rows(200, 0.3, seed=6)  # A has larger errors
    args = {"bootstrap": 300, "seed": 0, "level": 0.95}
    (row,) = compare_rows({"ade": a}, {"ade": b}, "synthetic", **args)
    assert row["significant"] and row["better"] == "B" and row["lo"] > 0
    (na,) = compare_rows({"nll": None}, {"nll": b}, "synthetic", **args)
    assert na["a"] is None and "diff" not in na
