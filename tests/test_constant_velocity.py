import math

import pytest
import torch
from helpers import random_windows

from trajbench.datasets.batch import collate
from trajbench.datasets.window import Window
from trajbench.models.registry import create_model
from trajbench.protocols.evaluate import evaluate_windows


def linear_window(n: int) -> Window:
    t = torch.arange(20.0)[:, None, None]
    start = torch.arange(n * 2, dtype=torch.float32).reshape(1, n, 2)
    vel = torch.tensor([[0.3, -0.2]]).expand(n, 2).unsqueeze(0)
    return Window(start + vel * t, tuple(range(n)))


def test_constant_velocity_is_exact_on_linear_motion():
    windows = [linear_window(2), linear_window(5)]
    ev = evaluate_windows(create_model("constant_velocity"), windows, metrics=["ade", "fde"])
    assert ev.values["ade"] == pytest.approx(0.0, abs=1e-5)
    assert ev.values["fde"] == pytest.approx(0.0, abs=1e-5)


def test_sampled_heading_noise_has_the_stated_spread():
    batch = collate([linear_window(3)])
    model = create_model("constant_velocity_sampled")
    pred = model.predict(batch, num_samples=4000, noise=torch.Generator().manual_seed(0))
    step = pred.samples[:, 0, 0] - batch.last_obs[0]  # (S, V, 2) first predicted step
    base = batch.obs_rel[0, -1]
    angle = torch.atan2(step[..., 1], step[..., 0]) - torch.atan2(base[:, 1], base[:, 0])
    angle = torch.remainder(angle + math.pi, 2 * math.pi) - math.pi
    assert math.degrees(float(angle.std())) == pytest.approx(25.0, rel=0.05)
    # speed is kept
    assert torch.allclose(step.norm(dim=-1), base.norm(dim=-1).expand(4000, -1), atol=1e-5)


def test_sampled_variant_is_seeded_and_best_of_k_improves():
    windows = random_windows([3, 4, 2])
    m = create_model("constant_velocity_sampled")
    a = evaluate_windows(m, windows, metrics=["ade", "fde"], k=20, seed=1)
    b = evaluate_windows(m, windows, metrics=["ade", "fde"], k=20, seed=1)
    one = evaluate_windows(m, windows, metrics=["ade", "fde"], k=1, seed=1)
    assert a.values == b.values
    assert a.values["fde"] < one.values["fde"]


def test_weights_rejected():
    with pytest.raises(ValueError, match="no weights"):
        create_model("constant_velocity", weights="x.pt")


class _Diverging:
    """Constant velocity, except that one agent of windows with ``n`` agents goes to inf
    (or padded agents become NaN, which must not matter)."""

    def __init__(self, n: int, padded_only: bool = False):
        self.inner, self.n, self.padded_only = create_model("constant_velocity"), n, padded_only
        self.meta = self.inner.meta

    def predict(self, batch, *, num_samples, noise):
        pred = self.inner.predict(batch, num_samples=num_samples, noise=noise)
        counts = batch.mask.sum(1)
        for b in range(batch.batch_size):
            if self.padded_only:
                pred.samples[:, b, :, int(counts[b]) :] = float("nan")
            elif int(counts[b]) == self.n:
                pred.samples[:, b, 3, 0, 1] = float("inf")
        return pred


def test_non_finite_predictions_are_an_error_naming_the_window():
    from dataclasses import replace

    from trajbench.protocols.evaluate import NonFinitePredictionError

    windows = [
        replace(linear_window(n), source=f"scene{n}.txt", start_frame=10.0 * n) for n in (2, 5)
    ]
    with pytest.raises(
        NonFinitePredictionError, match=r"1 window\(s\).*scene5.txt frame 50 \(1 agents\)"
    ):
        evaluate_windows(_Diverging(5), windows, metrics=["ade"])
    ev = evaluate_windows(_Diverging(0, padded_only=True), windows, metrics=["ade"], batch_size=2)
    assert ev.values["ade"] == pytest.approx(0.0, abs=1e-5)
