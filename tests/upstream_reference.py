"""An independent, unbatched transcription of upstream Social-STGCNN, for checking the port.

It takes one window at a time, uses plain nn.Sequential / nn.BatchNorm2d exactly as the
authors' module is laid out in the checkpoint, and builds the graph with Python loops and
networkx. Test-only: the package never imports it.
"""

from __future__ import annotations

import math

import networkx as nx
import numpy as np
import torch
from torch import nn


class RefSTGCN(nn.Module):
    def __init__(self):
        super().__init__()
        self.gcn = nn.Module()
        self.gcn.conv = nn.Conv2d(2, 5, 1)
        self.tcn = nn.Sequential(
            nn.BatchNorm2d(5),
            nn.PReLU(),
            nn.Conv2d(5, 5, (3, 1), (1, 1), (1, 0)),
            nn.BatchNorm2d(5),
            nn.Dropout(0.0),
        )
        self.residual = nn.Sequential(nn.Conv2d(2, 5, 1), nn.BatchNorm2d(5))
        self.prelu = nn.PReLU()

    def forward(self, x, a):
        res = self.residual(x)
        x = torch.einsum("nctv,tvw->nctw", self.gcn.conv(x), a)
        return self.prelu(self.tcn(x) + res)


class RefSocialSTGCNN(nn.Module):
    def __init__(self):
        super().__init__()
        self.st_gcns = nn.ModuleList([RefSTGCN()])
        self.tpcnns = nn.ModuleList(
            [nn.Conv2d(8, 12, 3, padding=1)] + [nn.Conv2d(12, 12, 3, padding=1) for _ in range(4)]
        )
        self.tpcnn_ouput = nn.Conv2d(12, 12, 3, padding=1)
        self.prelus = nn.ModuleList([nn.PReLU() for _ in range(5)])

    def forward(self, v, a):
        v = self.st_gcns[0](v, a)
        v = v.view(v.shape[0], v.shape[2], v.shape[1], v.shape[3])
        v = self.prelus[0](self.tpcnns[0](v))
        for k in range(1, 5 - 1):
            v = self.prelus[k](self.tpcnns[k](v)) + v
        v = self.tpcnn_ouput(v)
        return v.view(v.shape[0], v.shape[2], v.shape[1], v.shape[3])


def ref_graph(rel: np.ndarray) -> np.ndarray:
    """rel (T, V, 2) -> Laplacians (T, V, V) by upstream's loops and networkx."""
    t_len, v_len, _ = rel.shape
    out = np.zeros((t_len, v_len, v_len))
    for t in range(t_len):
        a = np.zeros((v_len, v_len))
        for h in range(v_len):
            a[h, h] = 1
            for k in range(h + 1, v_len):
                d = math.sqrt(((rel[t, h] - rel[t, k]) ** 2).sum())
                a[h, k] = a[k, h] = 0 if d == 0 else 1 / d
        out[t] = nx.normalized_laplacian_matrix(nx.from_numpy_array(a)).toarray()
    return out
