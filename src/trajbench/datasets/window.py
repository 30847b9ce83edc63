"""One 8+12 scene window: every agent present in all frames, ordered by id."""

from __future__ import annotations

from dataclasses import dataclass, field

import torch

OBS_LEN = 8
PRED_LEN = 12
SEQ_LEN = OBS_LEN + PRED_LEN
DT = 0.4  # seconds between frames at 2.5 Hz


@dataclass(frozen=True)
class Window:
    """Absolute positions of the agents of one window, time-major.

    ``positions`` has shape (SEQ_LEN, V, 2) in metres. ``scored`` marks the agents whose
    future counts in metrics (False for a robot, which the model sees as a graph node).
    ``source`` names the file and ``start_frame`` the first frame number, for tracing
    a number back to the raw data.
    """

    positions: torch.Tensor
    agent_ids: tuple[int, ...]
    source: str = ""
    start_frame: float = 0.0
    scored: torch.Tensor | None = field(default=None)
    obs_len: int = OBS_LEN

    def __post_init__(self) -> None:
        if self.positions.ndim != 3 or self.positions.shape[-1] != 2:
            raise ValueError(f"positions must be (T, V, 2), got {tuple(self.positions.shape)}")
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

    @property
    def rel(self) -> torch.Tensor:
        """Per-frame displacement; the first frame is zero, as upstream."""
        rel = torch.zeros_like(self.positions)
        rel[1:] = self.positions[1:] - self.positions[:-1]
        return rel
