"""Training losses shared by the Gaussian-output predictors."""

from __future__ import annotations

import math

import torch

from trajbench.models.base import BivariateGaussian


def bivariate_nll(g: BivariateGaussian, target: torch.Tensor, mask: torch.Tensor) -> torch.Tensor:
    """Per-window NLL (B,) of target displacements (B, T, V, 2), as upstream computes it.

    Upstream evaluates the density, clamps it below at 1e-20 and takes -log, then averages
    over (t, agent). Only component 0 of ``g`` is used; padded agents are excluded.
    """
    mu, sigma, rho = g.mu[0], g.sigma[0], g.rho[0]
    nx = target[..., 0] - mu[..., 0]
    ny = target[..., 1] - mu[..., 1]
    sx, sy = sigma[..., 0], sigma[..., 1]
    z = (nx / sx) ** 2 + (ny / sy) ** 2 - 2 * rho * nx * ny / (sx * sy)
    neg_rho = 1 - rho * rho
    density = torch.exp(-z / (2 * neg_rho)) / (2 * math.pi * sx * sy * torch.sqrt(neg_rho))
    nll = -torch.log(density.clamp_min(1e-20))  # (B, T, V)
    m = mask[:, None, :].to(nll.dtype).expand_as(nll)
    return (nll * m).sum((1, 2)) / m.sum((1, 2)).clamp_min(1)
