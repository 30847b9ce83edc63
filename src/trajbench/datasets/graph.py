"""Social-STGCNN's graph: inverse-distance kernel, self loops, normalised Laplacian.

Upstream builds ``a_ij = 1 / ||x_i - x_j||`` (0 where the norm is 0) with ``a_ii = 1`` and
multiplies its features by networkx's ``normalized_laplacian_matrix``:
``L = I - D^-1/2 A D^-1/2`` with D the row sums including the self loop. Upstream's ``x``
is the per-frame *displacement*, not the position; ``kernel="position"`` offers the latter.
"""

from __future__ import annotations

from typing import Literal

import torch

Kernel = Literal["displacement", "position"]


def inverse_distance_adjacency(x: torch.Tensor, mask: torch.Tensor | None = None) -> torch.Tensor:
    """Adjacency (..., V, V) from node features x (..., V, 2); padded nodes get no edges.

    Upstream's ``anorm`` gets float32 tensors: it subtracts, squares and sums in float32,
    then ``math.sqrt`` and ``1 / norm`` are float64. The same steps here, in x's dtype and
    then float64, give upstream's weights and its exact-zero test bit for bit.
    """
    diff = x.unsqueeze(-2) - x.unsqueeze(-3)
    sq = (diff[..., 0] * diff[..., 0] + diff[..., 1] * diff[..., 1]).to(torch.float64)
    norm = sq.sqrt()
    a = torch.where(norm > 0, 1.0 / norm.clamp_min(1e-300), 0.0)
    a.diagonal(dim1=-2, dim2=-1).fill_(1.0)
    if mask is not None and not bool(mask.all()):  # all real: the products change nothing
        m = mask.to(a.dtype)
        a = a * m.unsqueeze(-1) * m.unsqueeze(-2)
    return a


def normalized_laplacian(a: torch.Tensor) -> torch.Tensor:
    """``I - D^-1/2 A D^-1/2`` on rows with positive degree, 0 on isolated (padded) rows."""
    d = a.sum(-1)
    inv_sqrt = torch.where(d > 0, d.clamp_min(1e-300).rsqrt(), 0.0)
    eye = torch.diag_embed((d > 0).to(a.dtype))
    return eye - inv_sqrt.unsqueeze(-1) * a * inv_sqrt.unsqueeze(-2)


def build_laplacian(
    rel: torch.Tensor,
    positions: torch.Tensor | None = None,
    mask: torch.Tensor | None = None,
    kernel: Kernel = "displacement",
) -> torch.Tensor:
    """Laplacians (..., T, V, V) for frames of shape (..., T, V, 2), in float32.

    ``mask`` (..., V) marks real agents; it is broadcast over time.
    """
    if kernel == "displacement":
        x = rel
    elif kernel == "position":
        if positions is None:
            raise ValueError("kernel='position' needs positions")
        x = positions
    else:
        raise ValueError(f"unknown kernel {kernel!r}; expected 'displacement' or 'position'")
    m = None if mask is None else mask.unsqueeze(-2).expand(x.shape[:-1])
    return normalized_laplacian(inverse_distance_adjacency(x, m)).to(torch.float32)
