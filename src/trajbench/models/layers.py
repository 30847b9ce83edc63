"""Graph and temporal layers shared by Social-STGCNN and the CVAEs.

Every layer takes a padding mask so that a padded batch equals one-window-at-a-time
evaluation. Tensors are (N, C, T, V) as upstream.
"""

from __future__ import annotations

import torch
from torch import nn


class WindowBatchNorm2d(nn.BatchNorm2d):
    """BatchNorm whose training statistics come from each window alone.

    Upstream trains on one window per forward pass, so BatchNorm normalises every window
    with its own mean and variance and updates the running statistics once per window.
    Here a padded batch of windows gets exactly that: per-window statistics over the
    (time, real agent) entries, and running statistics updated window after window in
    batch order (closed form of the sequential momentum update). The state_dict is that
    of ``nn.BatchNorm2d``, so upstream checkpoints load as they are.
    """

    def forward(self, x: torch.Tensor, mask: torch.Tensor | None = None) -> torch.Tensor:
        if not self.training:
            return super().forward(x)
        n, c, t, v = x.shape
        m = torch.ones(n, v, dtype=x.dtype, device=x.device) if mask is None else mask.to(x.dtype)
        w = m[:, None, None, :]  # (N, 1, 1, V)
        count = (m.sum(-1) * t).clamp_min(1)  # (N,)
        mean = (x * w).sum((2, 3)) / count[:, None]  # (N, C)
        centred = (x - mean[:, :, None, None]) * w
        var = (centred * centred).sum((2, 3)) / count[:, None]
        y = (x - mean[:, :, None, None]) * torch.rsqrt(var[:, :, None, None] + self.eps)
        y = y * self.weight[None, :, None, None] + self.bias[None, :, None, None]
        if self.track_running_stats:
            self._update_running(mean.detach(), var.detach(), count)
        return y

    @torch.no_grad()
    def _update_running(self, mean: torch.Tensor, var: torch.Tensor, count: torch.Tensor):
        n = mean.shape[0]
        mom = self.momentum if self.momentum is not None else 0.1
        unbiased = var * (count / (count - 1).clamp_min(1))[:, None]
        # after n sequential updates r <- (1-m) r + m s_i, window i has weight m (1-m)^(n-1-i)
        powers = (1 - mom) ** torch.arange(n - 1, -1, -1, dtype=mean.dtype, device=mean.device)
        wts = mom * powers
        keep = (1 - mom) ** n
        self.running_mean.mul_(keep).add_((wts[:, None] * mean).sum(0))
        self.running_var.mul_(keep).add_((wts[:, None] * unbiased).sum(0))
        self.num_batches_tracked.add_(n)


def dense_mask(mask: torch.Tensor | None) -> torch.Tensor | None:
    """None when every agent is real (one window, or equal agent counts): the masks are
    then products with 1, and skipping them, bit for bit the same, saves a bool-to-float
    conversion and a product per layer (most of a batch-1 forward)."""
    return None if mask is None or bool(mask.all()) else mask


def masked(x: torch.Tensor, mask: torch.Tensor | None) -> torch.Tensor:
    """Zero padded agents; x is (N, C, T, V) and mask (N, V)."""
    return x if mask is None else x * mask[:, None, None, :].to(x.dtype)


class ConvTemporalGraphical(nn.Module):
    """1x1 conv, then multiplication by the per-frame graph (upstream's ``gcn``)."""

    def __init__(self, in_channels: int, out_channels: int):
        super().__init__()
        self.conv = nn.Conv2d(in_channels, out_channels, kernel_size=(1, 1))

    def forward(self, x: torch.Tensor, a: torch.Tensor) -> torch.Tensor:
        x = self.conv(x)
        if a.ndim == 3:
            return torch.einsum("nctv,tvw->nctw", x, a)
        return torch.einsum("nctv,ntvw->nctw", x, a)


class TCN(nn.Sequential):
    """Upstream's ``tcn`` Sequential (BN, PReLU, temporal conv, BN, dropout), mask-aware."""

    def __init__(self, channels: int, kernel_size: int = 3, dropout: float = 0.0):
        pad = (kernel_size - 1) // 2
        super().__init__(
            WindowBatchNorm2d(channels),
            nn.PReLU(),
            nn.Conv2d(channels, channels, (kernel_size, 1), (1, 1), (pad, 0)),
            WindowBatchNorm2d(channels),
            nn.Dropout(dropout),
        )

    def forward(self, x: torch.Tensor, mask: torch.Tensor | None = None) -> torch.Tensor:
        bn0, act, conv, bn1, drop = self
        x = act(bn0(x, mask))
        return drop(bn1(conv(masked(x, mask)), mask))


class Residual(nn.Sequential):
    """Upstream's 1x1 conv + BN residual path, mask-aware."""

    def __init__(self, in_channels: int, out_channels: int):
        super().__init__(nn.Conv2d(in_channels, out_channels, 1), WindowBatchNorm2d(out_channels))

    def forward(self, x: torch.Tensor, mask: torch.Tensor | None = None) -> torch.Tensor:
        return self[1](self[0](x), mask)


class STGCNBlock(nn.Module):
    """One spatio-temporal graph block (upstream ``st_gcn``), with a conv+BN residual."""

    def __init__(
        self, in_channels: int, out_channels: int, kernel_size: int = 3, dropout: float = 0.0
    ):
        super().__init__()
        self.gcn = ConvTemporalGraphical(in_channels, out_channels)
        self.tcn = TCN(out_channels, kernel_size, dropout)
        if in_channels == out_channels:
            self.residual = None
        else:
            self.residual = Residual(in_channels, out_channels)
        self.prelu = nn.PReLU()

    def forward(self, x: torch.Tensor, a: torch.Tensor, mask: torch.Tensor | None):
        res = x if self.residual is None else self.residual(x, mask)
        x = self.tcn(masked(self.gcn(x, a), mask), mask)
        return masked(self.prelu(x + res), mask)
