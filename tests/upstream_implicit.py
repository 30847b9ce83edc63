"""Social-Implicit as the paper describes it, laid out as the authors' module (test-only).

One window at a time, no padding, float64, written from the paper's description of a
Social-Cell (Mohamed et al., ECCV 2022, Sec. 3) and the checkpoint's tensor names: the
input is upstream's (1, 2, T_obs, N) displacement graph, each zone's cell sees the
agents of its zone only, and the noise is one 2-vector per sample. The package never
imports it; ``tests/test_social_implicit.py`` holds trajbench's batched port to it.
"""

from __future__ import annotations

import torch
from torch import nn


class RefLocal(nn.Module):
    """The per-pedestrian stream: Conv1d over time (x/y as channels), then Conv1d over
    the x/y axis (time steps as channels), each plus a 1x1 highway."""

    def __init__(self):
        super().__init__()
        self.feat = nn.Conv1d(2, 2, 3, padding=1)
        self.highway_input = nn.Conv1d(2, 2, 1)
        self.highway = nn.Conv1d(8, 12, 1)
        self.tpcnn = nn.Conv1d(8, 12, 3, padding=1)

    def forward(self, v):  # (K, 2, 8, N) -> (K, 2, 12, N)
        k, _, _, n = v.shape
        outs = []
        for s in range(k):
            per_ped = []
            for i in range(n):
                x = v[s, :, :, i][None]  # (1, 2, 8)
                x = torch.relu(self.feat(x)) + self.highway_input(x)
                x = x.transpose(1, 2)  # (1, 8, 2)
                x = self.tpcnn(x) + self.highway(x)  # (1, 12, 2)
                per_ped.append(x[0].T)  # (2, 12)
            outs.append(torch.stack(per_ped, -1))
        return torch.stack(outs)


class RefCell(nn.Module):
    """The scene stream: the same two stages as 3x3 Conv2d over (time, pedestrian) and
    (x/y, pedestrian), mixed with the local stream by two learnt scalars."""

    def __init__(self, noise_weight):
        super().__init__()
        self.feat = nn.Conv2d(2, 2, 3, padding=1)
        self.highway_input = nn.Conv2d(2, 2, 1)
        self.highway = nn.Conv2d(8, 12, 1)
        self.tpcnn = nn.Conv2d(8, 12, 3, padding=1)
        self.noise_w = nn.Parameter(torch.zeros(1))
        self.global_w = nn.Parameter(torch.zeros(1))
        self.local_w = nn.Parameter(torch.zeros(1))
        self.ped = RefLocal()
        self.noise_weight = noise_weight

    def forward(self, v, noise, zone):  # v (1, 2, 8, N), noise (K, 2) -> (K, 2, 12, N)
        v = v + self.noise_w * self.noise_weight[zone] * noise[:, :, None, None]
        local = self.ped(v)
        g = torch.relu(self.feat(v)) + self.highway_input(v)
        g = g.permute(0, 2, 1, 3)
        g = self.tpcnn(g) + self.highway(g)
        return self.global_w * g.permute(0, 2, 1, 3) + self.local_w * local


class RefSocialImplicit(nn.Module):
    def __init__(self, noise_weight=(0.05, 1, 4, 8), bins=(0, 0.01, 0.1, 1.2)):
        super().__init__()
        self.bins = list(bins)
        self.implicit_cells = nn.ModuleList(RefCell(list(noise_weight)) for _ in bins)

    def forward(self, v, noise):
        """v (1, 2, 8, N) observed displacements; noise (K, 2). Displacements (K, 2, 12, N)."""
        out = torch.zeros(noise.shape[0], 2, 12, v.shape[-1], dtype=v.dtype)
        speed = v[0, :, 0, :].abs().max(0).values  # step 0's infinity norm per pedestrian
        zones = torch.tensor([sum(s >= b for b in self.bins) - 1 for s in speed.tolist()])
        for z, cell in enumerate(self.implicit_cells):
            sel = zones == z
            if sel.any():
                out[..., sel] = cell(v[..., sel], noise, z)
        return out


def ref_samples(model: RefSocialImplicit, obs: torch.Tensor, noise: torch.Tensor):
    """Absolute samples (K, 12, N, 2) of one window from its observed positions
    obs (8, N, 2) float64 and the noise (K, 2), as upstream's test scripts rebuild them
    (each step the sum of the displacements so far plus the last observed position)."""
    rel = torch.zeros_like(obs)
    rel[1:] = obs[1:] - obs[:-1]
    disp = model(rel.permute(2, 0, 1)[None], noise)  # (K, 2, 12, N)
    disp = disp.permute(0, 2, 3, 1)
    steps = [disp[:, : t + 1].sum(1) for t in range(disp.shape[1])]
    return torch.stack(steps, 1) + obs[-1]
