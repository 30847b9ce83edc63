"""What a predictor is: anything with ``meta`` and ``predict``."""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Protocol, runtime_checkable

import torch

from trajbench.datasets.batch import TrajBatch


@dataclass(frozen=True)
class ModelMeta:
    """Facts about a registered predictor, shown by ``trajbench list`` and in reports."""

    name: str
    description: str
    paper: str = ""
    trainable: bool = False
    has_gaussian: bool = False
    default_weights: str | None = None  # e.g. "official" for a shipped checkpoint set
    variant: dict = field(default_factory=dict)
    version: str = ""  # the model's own version (a plugin's release, a checkpoint set)
    source: str = ""  # where the code comes from: a URL, a repository, a paper's code
    license: str = ""  # e.g. "MIT"; for weights or code a user may not redistribute


@dataclass(frozen=True)
class BivariateGaussian:
    """Per-step bivariate Gaussians over *displacements*, with M mixture components.

    mu, sigma: (M, B, T, V, 2); rho: (M, B, T, V). M = 1 for a single Gaussian; a CVAE
    gives one component per decoded latent sample, equally weighted.
    """

    mu: torch.Tensor
    sigma: torch.Tensor
    rho: torch.Tensor

    @property
    def covariance(self) -> torch.Tensor:
        sx, sy = self.sigma[..., 0], self.sigma[..., 1]
        cxy = self.rho * sx * sy
        row0 = torch.stack([sx * sx, cxy], -1)
        row1 = torch.stack([cxy, sy * sy], -1)
        return torch.stack([row0, row1], -2)

    @staticmethod
    def from_raw(raw: torch.Tensor) -> BivariateGaussian:
        """From upstream's 5 outputs (mu_x, mu_y, log sigma_x, log sigma_y, rho_raw)."""
        return BivariateGaussian(raw[..., 0:2], torch.exp(raw[..., 2:4]), torch.tanh(raw[..., 4]))


@dataclass(frozen=True)
class Prediction:
    """samples: (S, B, T_pred, V, 2) absolute positions; gaussian: optional step model."""

    samples: torch.Tensor
    gaussian: BivariateGaussian | None = None


@runtime_checkable
class Predictor(Protocol):
    meta: ModelMeta

    def predict(
        self, batch: TrajBatch, *, num_samples: int, generator: torch.Generator
    ) -> Prediction: ...


def sample_displacements(
    g: BivariateGaussian, num_samples: int, generator: torch.Generator
) -> torch.Tensor:
    """Draw S displacement samples (S, B, T, V, 2) from component 0..M-1 in turn.

    Sampling is independent per (t, agent) as upstream does; with M components, sample
    s uses component s mod M.
    """
    m = g.mu.shape[0]
    idx = torch.arange(num_samples) % m
    mu, sigma, rho = g.mu[idx], g.sigma[idx], g.rho[idx]
    eps = torch.randn(mu.shape, generator=generator, dtype=mu.dtype, device=mu.device)
    x = sigma[..., 0] * eps[..., 0]
    y = sigma[..., 1] * (rho * eps[..., 0] + torch.sqrt(1 - rho * rho) * eps[..., 1])
    return mu + torch.stack([x, y], -1)


def to_absolute(displacements: torch.Tensor, last_obs: torch.Tensor) -> torch.Tensor:
    """Cumulative sum of displacements (..., B, T, V, 2) from last_obs (B, V, 2)."""
    return displacements.cumsum(-3) + last_obs.unsqueeze(-3)
