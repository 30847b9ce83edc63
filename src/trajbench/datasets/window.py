"""One 8+12 scene window: every agent present in all frames, ordered by id."""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np
import torch

OBS_LEN = 8
PRED_LEN = 12
SEQ_LEN = OBS_LEN + PRED_LEN
DT = 0.4  # seconds between frames at 2.5 Hz


def displacements_from(positions: torch.Tensor | np.ndarray) -> torch.Tensor:
    """Per-frame displacements (T, V, 2) float32 taken upstream's way; frame 0 is zero.

    Upstream Social-STGCNN subtracts the float64 (rounded) positions and casts the result
    to float32 once. Subtracting float32 positions instead gives agents whose float64
    displacements are equal values about 1e-7 apart, and the graph an edge of weight ~1e7
    where upstream has none (docs/architecture.md, "Displacements and graphs"). Pass the
    float64 positions; float32 ones give the same as subtracting in float32.
    """
    p = torch.as_tensor(positions).to(torch.float64)
    rel = torch.zeros_like(p)
    rel[1:] = p[1:] - p[:-1]
    return rel.to(torch.float32)


@dataclass(frozen=True)
class Window:
    """Absolute positions of the agents of one window, time-major.

    ``positions`` has shape (SEQ_LEN, V, 2) in metres (float32). ``scored`` marks the
    agents whose future counts in metrics (False for a robot, which the model sees as a
    graph node). ``source`` names the file and ``start_frame`` the first frame number, for
    tracing a number back to the raw data.

    ``displacements`` (SEQ_LEN, V, 2) float32 are the per-frame displacements as upstream
    computes them, from the float64 positions before their cast to float32 (see
    :func:`displacements_from`); the data loaders always pass them. Left out, ``rel``
    derives them from ``positions``. A ``dataclasses.replace`` that changes ``positions``
    must pass new ``displacements`` (or ``None``), or ``rel`` keeps the old ones.

    ``positions64`` (SEQ_LEN, V, 2) float64 are the positions as the file has them, not
    rounded to 4 decimals: what a model that reads float64 input sees (Social-Implicit,
    ``ModelMeta.input_dtype``; ``batch.collate(dtype=torch.float64)``). The ETH/UCY
    loaders pass them; left out, ``positions`` stand in for them.
    """

    positions: torch.Tensor
    agent_ids: tuple[int, ...]
    source: str = ""
    start_frame: float = 0.0
    scored: torch.Tensor | None = field(default=None)
    obs_len: int = OBS_LEN
    displacements: torch.Tensor | None = field(default=None, repr=False)
    positions64: torch.Tensor | None = field(default=None, repr=False)

    def __post_init__(self) -> None:
        if self.positions.ndim != 3 or self.positions.shape[-1] != 2:
            raise ValueError(f"positions must be (T, V, 2), got {tuple(self.positions.shape)}")
        d = self.displacements
        if d is not None and (d.shape != self.positions.shape or d.dtype != torch.float32):
            raise ValueError(
                f"displacements must be float32 {tuple(self.positions.shape)} like positions, "
                f"got {d.dtype} {tuple(d.shape)}"
            )
        p64 = self.positions64
        if p64 is not None and (p64.shape != self.positions.shape or p64.dtype != torch.float64):
            raise ValueError(
                f"positions64 must be float64 {tuple(self.positions.shape)} like positions, "
                f"got {p64.dtype} {tuple(p64.shape)}"
            )
        if len(self.agent_ids) != self.positions.shape[1]:
            raise ValueError("agent_ids must name every agent of positions")
        if self.scored is None:
            object.__setattr__(
                self, "scored", torch.ones(self.positions.shape[1], dtype=torch.bool)
            )

    @property
    def num_agents(self) -> int:
        return self.positions.shape[1]

    @property
    def obs(self) -> torch.Tensor:
        return self.positions[: self.obs_len]

    @property
    def fut(self) -> torch.Tensor:
        return self.positions[self.obs_len :]

    def positions_as(self, dtype: torch.dtype) -> torch.Tensor:
        """The positions for a model reading ``dtype``: float64 ones unrounded."""
        if dtype == torch.float64:
            return self.positions64 if self.positions64 is not None else self.positions.double()
        return self.positions.to(dtype)

    def rel_as(self, dtype: torch.dtype) -> torch.Tensor:
        """Per-frame displacements for a model reading ``dtype``: in float64, those of
        ``positions_as(float64)``, subtracted in float64 (Social-Implicit's loader)."""
        if dtype == torch.float32:
            return self.rel
        p = self.positions_as(dtype)
        rel = torch.zeros_like(p)
        rel[1:] = p[1:] - p[:-1]
        return rel

    @property
    def rel(self) -> torch.Tensor:
        """Per-frame displacement (float32); the first frame is zero, as upstream."""
        if self.displacements is not None:
            return self.displacements
        return displacements_from(self.positions)
