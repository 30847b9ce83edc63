"""Typed, padded batches of windows."""

from __future__ import annotations

from collections.abc import Iterator, Sequence
from dataclasses import dataclass, fields, replace

import torch

from trajbench.datasets.graph import Kernel, build_laplacian
from trajbench.datasets.window import DT, OBS_LEN, Window


@dataclass(frozen=True)
class TrajBatch:
    """B windows padded to V agents.

    positions, rel: (B, T, V, 2) absolute positions and per-frame displacements
    (rel[:, 0] = 0). laplacian: (B, T, V, V) per-frame graph over all T frames (the
    observed part feeds predictors, the full one a CVAE's recognition network).
    mask: (B, V) real agents. scored: (B, V) agents whose future is scored.
    """

    positions: torch.Tensor
    rel: torch.Tensor
    laplacian: torch.Tensor
    mask: torch.Tensor
    scored: torch.Tensor
    obs_len: int = OBS_LEN
    dt: float = DT

    @property
    def batch_size(self) -> int:
        return self.positions.shape[0]

    @property
    def max_agents(self) -> int:
        return self.positions.shape[2]

    @property
    def pred_len(self) -> int:
        return self.positions.shape[1] - self.obs_len

    @property
    def num_agents(self) -> torch.Tensor:
        return self.mask.sum(-1)

    @property
    def obs(self) -> torch.Tensor:
        return self.positions[:, : self.obs_len]

    @property
    def fut(self) -> torch.Tensor:
        return self.positions[:, self.obs_len :]

    @property
    def obs_rel(self) -> torch.Tensor:
        return self.rel[:, : self.obs_len]

    @property
    def fut_rel(self) -> torch.Tensor:
        return self.rel[:, self.obs_len :]

    @property
    def obs_laplacian(self) -> torch.Tensor:
        return self.laplacian[:, : self.obs_len]

    @property
    def last_obs(self) -> torch.Tensor:
        return self.positions[:, self.obs_len - 1]

    def to(self, device: torch.device | str) -> TrajBatch:
        moved = {
            f.name: getattr(self, f.name).to(device)
            for f in fields(self)
            if isinstance(getattr(self, f.name), torch.Tensor)
        }
        return replace(self, **moved)

    def observed(self) -> ObsBatch:
        """What ``predict`` may see: the observed frames only, as copies (no view of the
        future frames' storage)."""
        o = self.obs_len
        return ObsBatch(
            positions=self.positions[:, :o].clone(),
            rel=self.rel[:, :o].clone(),
            laplacian=self.laplacian[:, :o].clone(),
            mask=self.mask.clone(),
            scored=self.scored.clone(),
            pred_len=self.pred_len,
            obs_len=o,
            dt=self.dt,
        )


class FutureAccessError(AttributeError):
    """A predictor asked an observation-only batch for its future."""


@dataclass(frozen=True)
class ObsBatch:
    """The observation-only batch ``predict`` gets: B windows padded to V agents.

    positions, rel: (B, T_obs, V, 2); laplacian: (B, T_obs, V, V) (the observed graphs);
    mask, scored: (B, V); ``pred_len`` frames are to be predicted. Nothing of the future
    frames is reachable from it; ``fut``/``fut_rel`` raise ``FutureAccessError``.
    """

    positions: torch.Tensor
    rel: torch.Tensor
    laplacian: torch.Tensor
    mask: torch.Tensor
    scored: torch.Tensor
    pred_len: int
    obs_len: int = OBS_LEN
    dt: float = DT

    @property
    def batch_size(self) -> int:
        return self.positions.shape[0]

    @property
    def max_agents(self) -> int:
        return self.positions.shape[2]

    @property
    def num_agents(self) -> torch.Tensor:
        return self.mask.sum(-1)

    @property
    def obs(self) -> torch.Tensor:
        return self.positions

    @property
    def obs_rel(self) -> torch.Tensor:
        return self.rel

    @property
    def obs_laplacian(self) -> torch.Tensor:
        return self.laplacian

    @property
    def last_obs(self) -> torch.Tensor:
        return self.positions[:, -1]

    def _no_future(self, name: str):
        raise FutureAccessError(
            f"predict gets an observation-only batch (ObsBatch): {name} is the future, "
            "which only training_loss sees (on a TrajBatch)"
        )

    fut = property(lambda self: self._no_future("fut"))
    fut_rel = property(lambda self: self._no_future("fut_rel"))

    def observed(self) -> ObsBatch:
        return self

    def to(self, device: torch.device | str) -> ObsBatch:
        moved = {
            f.name: getattr(self, f.name).to(device)
            for f in fields(self)
            if isinstance(getattr(self, f.name), torch.Tensor)
        }
        return replace(self, **moved)


def collate(
    windows: Sequence[Window],
    kernel: Kernel = "displacement",
    graph_frames: int | None = None,
    dtype: torch.dtype = torch.float32,
) -> TrajBatch:
    """Pad windows to the largest agent count and build their graphs in one pass.

    ``graph_frames`` limits the graph to the first frames (evaluation needs only the
    observed ones); by default every frame gets one, as a CVAE's recognition net needs.
    ``dtype`` float64 gives the windows' unrounded positions and their float64
    displacements (``Window.positions_as``), for a model that reads float64
    (``ModelMeta.input_dtype``); the graphs stay float32.
    """
    if not windows:
        raise ValueError("collate needs at least one window")
    obs_len = windows[0].obs_len
    seq_len = windows[0].positions.shape[0]
    for w in windows:
        if w.positions.shape[0] != seq_len or w.obs_len != obs_len:
            raise ValueError(f"window from {w.source} has a different length than the first")
    b, v = len(windows), max(w.num_agents for w in windows)
    if all(w.num_agents == v for w in windows):  # evaluation's groups: no padding
        # one stack per field rather than four copies per window (issue 23)
        positions = torch.stack([w.positions_as(dtype) for w in windows]).to(dtype)
        rel = torch.stack([w.rel_as(dtype) for w in windows])
        mask = torch.ones(b, v, dtype=torch.bool)
        scored = torch.stack([w.scored for w in windows]).bool()
    else:
        positions = torch.zeros(b, seq_len, v, 2, dtype=dtype)
        rel = torch.zeros(b, seq_len, v, 2, dtype=dtype)
        mask = torch.zeros(b, v, dtype=torch.bool)
        scored = torch.zeros(b, v, dtype=torch.bool)
        for i, w in enumerate(windows):
            n = w.num_agents
            positions[i, :, :n] = w.positions_as(dtype)
            rel[i, :, :n] = w.rel_as(dtype)  # float32: upstream's float64-then-float32 values
            mask[i, :n] = True
            scored[i, :n] = w.scored
    t = seq_len if graph_frames is None else graph_frames
    laplacian = build_laplacian(rel[:, :t], positions[:, :t], mask, kernel)
    return TrajBatch(positions, rel, laplacian, mask, scored, obs_len=obs_len)


def iter_batches(
    windows: Sequence[Window], batch_size: int, kernel: Kernel = "displacement"
) -> Iterator[TrajBatch]:
    """Batches in the given order; windows are sorted by the caller if padding matters."""
    for start in range(0, len(windows), batch_size):
        yield collate(windows[start : start + batch_size], kernel)
