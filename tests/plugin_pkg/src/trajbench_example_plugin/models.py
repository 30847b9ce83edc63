"""Two predictors written from scratch against trajbench's plugin interface.

``example_drift`` is sample-only: the last observed velocity plus Gaussian noise that
grows along the horizon. ``example_mlp`` is trainable: one small MLP per agent from
its observed displacements to a bivariate Gaussian per future step. Agents are
independent, so padded agents (``batch.mask`` False) cannot leak into real ones; their
outputs are ignored by every metric, so whatever is computed for them is fine.
"""

from __future__ import annotations

from importlib.metadata import PackageNotFoundError, version

import torch
from torch import nn

from trajbench.models.base import (
    BivariateGaussian,
    ModelMeta,
    Prediction,
    sample_displacements,
    to_absolute,
)
from trajbench.models.losses import bivariate_nll

try:
    VERSION = version("trajbench-example-plugin")
except PackageNotFoundError:  # imported from a source tree that was not installed
    VERSION = "0+unknown"
SOURCE = "trajbench/tests/plugin_pkg"


class Drift:
    """Constant velocity with isotropic noise of ``noise`` m per step, random-walk style;
    ``noise_scale`` multiplies it: the sampling temperature that spread-matched
    evaluation chooses on validation (``temperature_option``)."""

    temperature_option = "noise_scale"

    def __init__(self, noise: float, noise_scale: float = 1.0):
        self.noise = noise * noise_scale
        self.meta = ModelMeta(
            name="example_drift",
            description=f"constant velocity + random-walk noise {noise:g} m/step",
            version=VERSION,
            source=SOURCE,
            license="MIT",
            variant={"noise": noise},
        )

    def predict(self, batch, *, num_samples: int, noise) -> Prediction:
        vel = batch.obs_rel[:, -1]  # (B, V, 2) last observed displacement
        # each window's normals from its own stream: (B, S, T, 2, V) -> (S, B, T, V, 2)
        eps = noise.normal((num_samples, batch.pred_len, 2), batch.mask).permute(1, 0, 2, 4, 3)
        disp = vel[None, :, None] + eps * self.noise
        return Prediction(samples=to_absolute(disp, batch.last_obs))


class TinyMLP(nn.Module):
    def __init__(self, hidden: int, obs_len: int = 8, pred_len: int = 12):
        super().__init__()
        self.pred_len = pred_len
        self.net = nn.Sequential(
            nn.Linear(obs_len * 2, hidden), nn.Tanh(), nn.Linear(hidden, pred_len * 5)
        )
        self.meta = ModelMeta(
            name="example_mlp",
            description=f"per-agent MLP to per-step Gaussians (hidden={hidden})",
            trainable=True,
            has_gaussian=True,
            version=VERSION,
            source=SOURCE,
            license="MIT",
            variant={"hidden": hidden},
        )

    def gaussian(self, batch) -> BivariateGaussian:
        x = batch.obs_rel.permute(0, 2, 1, 3).flatten(2)  # (B, V, obs_len * 2)
        raw = self.net(x).view(*x.shape[:2], self.pred_len, 5).transpose(1, 2)  # (B, T, V, 5)
        return BivariateGaussian.from_raw(raw.unsqueeze(0))

    def predict(self, batch, *, num_samples: int, noise) -> Prediction:
        g = self.gaussian(batch)
        disp = sample_displacements(g, num_samples, noise, batch.mask)
        return Prediction(samples=to_absolute(disp, batch.last_obs), gaussian=g)

    def training_loss(self, batch, *, epoch: int, generator: torch.Generator):
        # the mean over windows of each window's mean NLL over (t, real agent)
        nll = bivariate_nll(self.gaussian(batch), batch.fut_rel, batch.mask).mean()
        return nll, {"nll": float(nll.detach())}


def make_drift(noise: float = 0.05, noise_scale: float = 1.0) -> Drift:
    """No ``weights`` parameter: there is nothing to load."""
    return Drift(noise, noise_scale)


def make_mlp(hidden: int = 16) -> TinyMLP:
    """No ``weights`` parameter: trajbench builds the model with the checkpoint's stored
    options and loads its state_dict."""
    return TinyMLP(hidden)
