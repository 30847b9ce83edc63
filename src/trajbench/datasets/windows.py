"""8+12 windows exactly as upstream Social-STGCNN cuts them, without its Python loops.

Upstream slides over the *unique frames* of a file (stride 1, spanning gaps in frame
numbers), keeps an agent only if it is present in all 20 frames, keeps a window only if
more than ``min_ped=1`` agents remain, rounds coordinates to 4 decimals, subtracts them
in float64 for the displacements before casting both to float32, and orders agents by
ascending id. The unrounded float64 positions come along for models that read them
(Social-Implicit's loader does not round). Here every (agent, start) pair comes from run
lengths of consecutive frames per agent, so the whole file is a handful of numpy
operations.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import torch

from trajbench.datasets.window import OBS_LEN, PRED_LEN, Window, displacements_from


@dataclass(frozen=True)
class WindowParams:
    """Everything besides the file that decides which windows come out (a cache key)."""

    obs_len: int = OBS_LEN
    pred_len: int = PRED_LEN
    min_agents: int = 2
    strict: bool = False

    def __post_init__(self) -> None:
        if self.obs_len < 1 or self.pred_len < 0:
            raise ValueError(f"need obs_len >= 1 and pred_len >= 0, got {self}")
        if self.min_agents < 1:
            raise ValueError(f"min_agents must be >= 1, got {self.min_agents}")

    @property
    def seq_len(self) -> int:
        return self.obs_len + self.pred_len


DEFAULT_PARAMS = WindowParams()  # upstream's: 8 + 12, at least 2 agents, gaps spanned


@dataclass(frozen=True)
class WindowTable:
    """All windows of one file in flat arrays: what the cache stores.

    positions (T, N, 2) float32 for the N (window, agent) pairs, window-major then by id;
    agent_ids (N,) int64; counts (W,) agents per window; start_frames (W,) float64;
    rel (T, N, 2) float32 per-frame displacements, subtracted in float64 before the cast
    as upstream does (``window.displacements_from``); positions64 (T, N, 2) float64 the
    positions as the file has them, unrounded (``Window.positions64``).
    """

    positions: torch.Tensor
    agent_ids: torch.Tensor
    counts: torch.Tensor
    start_frames: torch.Tensor
    rel: torch.Tensor
    obs_len: int
    positions64: torch.Tensor | None = None

    def __len__(self) -> int:
        return self.counts.numel()

    def to_windows(self, source: str) -> list[Window]:
        """One Window per row of ``counts``, each with its own copy of its positions."""
        counts = self.counts.tolist()
        ids = self.agent_ids.tolist()
        starts = self.start_frames.tolist()
        positions = self.positions.numpy()  # numpy slicing is far cheaper per window
        rel = self.rel.numpy()
        exact = self.positions64.numpy() if self.positions64 is not None else None
        scored = torch.ones(len(ids), dtype=torch.bool).split(counts)
        out, offset = [], 0
        for flags, n, start in zip(scored, counts, starts, strict=True):
            cols = slice(offset, offset + n)
            chunk = torch.from_numpy(np.ascontiguousarray(positions[:, cols]))
            disp = torch.from_numpy(np.ascontiguousarray(rel[:, cols]))
            agents = tuple(ids[cols])
            p64 = None if exact is None else torch.from_numpy(np.ascontiguousarray(exact[:, cols]))
            out.append(Window(chunk, agents, source, start, flags, self.obs_len, disp, p64))
            offset += n
        return out


def _usual_step(frames: np.ndarray) -> float:
    steps, counts = np.unique(np.diff(frames), return_counts=True)
    return float(steps[np.argmax(counts)])


def _evenly_spaced_starts(frames: np.ndarray, seq_len: int) -> np.ndarray:
    """(F,) bool: the seq_len frames from this start are spaced by the file's usual step."""
    if seq_len < 2:
        return np.ones(len(frames), dtype=bool)
    diffs = np.diff(frames)
    step = _usual_step(frames)
    even = np.abs(diffs - step) <= 1e-9 * max(1.0, abs(step))
    ok = np.zeros(len(frames), dtype=bool)
    span = seq_len - 1
    csum = np.concatenate([[0], np.cumsum(even)])
    n_starts = len(frames) - span
    ok[:n_starts] = (csum[span : span + n_starts] - csum[:n_starts]) == span
    return ok


def window_table(data: np.ndarray, params: WindowParams = DEFAULT_PARAMS) -> WindowTable:
    """Cut one file's ``[frame, id, x, y]`` rows into windows (see the module docstring)."""
    data = np.asarray(data, dtype=np.float64)
    if data.ndim != 2 or data.shape[1] != 4:
        raise ValueError(f"expected an (n, 4) [frame, id, x, y] array, got {data.shape}")
    seq_len = params.seq_len
    frames = np.unique(data[:, 0])
    if len(frames) < seq_len:
        return _empty_table(params)
    frame_idx = np.searchsorted(frames, data[:, 0])
    order = np.lexsort((frame_idx, data[:, 1]))  # by id, then frame
    fi, ai = frame_idx[order], data[order, 1]
    same_agent = ai[1:] == ai[:-1]
    if np.any(same_agent & (fi[1:] == fi[:-1])):
        raise ValueError("two rows share a (frame, id); parse files with read_trajectory_file")
    new_run = np.ones(len(fi), dtype=bool)
    new_run[1:] = ~same_agent | (fi[1:] != fi[:-1] + 1)
    run_starts = np.flatnonzero(new_run)
    run_ends = np.append(run_starts[1:], len(fi))
    run_id = np.cumsum(new_run) - 1
    full = run_ends[run_id] - np.arange(len(fi)) >= seq_len  # present in all seq_len frames
    if params.strict:
        full &= _evenly_spaced_starts(frames, seq_len)[fi]
    rows = np.flatnonzero(full)
    rows = rows[np.lexsort((ai[rows], fi[rows]))]  # by start frame, then id
    starts, counts = np.unique(fi[rows], return_counts=True)
    keep = counts >= params.min_agents
    rows = rows[np.repeat(keep, counts)]
    frame_rows = rows[None, :] + np.arange(seq_len)[:, None]
    xy = np.round(data[order, 2:4], 4)  # upstream: np.around(float64, 4), then float32
    positions = xy[frame_rows]
    return WindowTable(
        positions=torch.from_numpy(positions.astype(np.float32)),
        agent_ids=torch.from_numpy(ai[rows].astype(np.int64)),
        counts=torch.from_numpy(counts[keep].astype(np.int64)),
        start_frames=torch.from_numpy(frames[starts[keep]]),
        rel=displacements_from(positions),  # from the float64 positions, as upstream
        obs_len=params.obs_len,
        positions64=torch.from_numpy(np.ascontiguousarray(data[order, 2:4][frame_rows])),
    )


def _empty_table(params: WindowParams) -> WindowTable:
    return WindowTable(
        positions=torch.zeros(params.seq_len, 0, 2),
        agent_ids=torch.zeros(0, dtype=torch.int64),
        counts=torch.zeros(0, dtype=torch.int64),
        start_frames=torch.zeros(0, dtype=torch.float64),
        rel=torch.zeros(params.seq_len, 0, 2),
        obs_len=params.obs_len,
        positions64=torch.zeros(params.seq_len, 0, 2, dtype=torch.float64),
    )


def windows_from_array(
    data: np.ndarray,
    *,
    source: str,
    obs_len: int = OBS_LEN,
    pred_len: int = PRED_LEN,
    min_agents: int = 2,
    strict: bool = False,
) -> list[Window]:
    """Upstream's windows of one file, in frame order; ``strict`` refuses frame gaps."""
    params = WindowParams(obs_len, pred_len, min_agents, strict)
    return window_table(data, params).to_windows(source)
