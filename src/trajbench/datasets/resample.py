"""Put tracks on the 2.5 Hz grid the predictors expect, and cut that grid into 8+12 windows.

Two ways onto the grid. Decimation, for fixed-rate data whose rate is a multiple of 2.5 Hz
(PAMELA's 12.5 fps -> every 5th frame), invents no values. Linear interpolation, for
timestamped (possibly irregular) data such as an onboard sensor, never bridges a gap longer
than ``max_gap`` seconds: the track is split there, because a straight line across a long
gap is a guess, not a measurement.
"""

from __future__ import annotations

import math
from collections.abc import Collection, Iterable
from dataclasses import dataclass, fields

import numpy as np
import torch

from trajbench.datasets.window import DT, SEQ_LEN, Window, displacements_from

DEFAULT_MAX_GAP = 0.8  # seconds: interpolation may invent at most one missing 0.4 s step
_EPS = 1e-6  # in grid steps: a timestamp this close to a grid time counts as on it


@dataclass(frozen=True)
class Segment:
    """A gap-free piece of one agent's track: positions ``xy`` (n, 2) at grid steps start..."""

    agent_id: int
    start: int
    xy: np.ndarray

    @property
    def stop(self) -> int:
        return self.start + len(self.xy)


def split_at_gaps(t: np.ndarray, max_gap: float) -> list[slice]:
    """Slices of sorted ``t`` that contain no step longer than ``max_gap``."""
    cuts = np.flatnonzero(np.diff(t) > max_gap) + 1
    bounds = np.concatenate(([0], cuts, [len(t)]))
    return [slice(int(a), int(b)) for a, b in zip(bounds[:-1], bounds[1:], strict=True) if b > a]


def _check_increasing(t: np.ndarray, what: str) -> None:
    if t.ndim != 1 or np.any(np.diff(t) <= 0):
        raise ValueError(f"{what} of one track must be strictly increasing")


def decimate(
    agent_id: int, frames: np.ndarray, xy: np.ndarray, *, step: int = 5, origin: int = 0
) -> list[Segment]:
    """Keep the frames with ``(frame - origin) % step == 0``; a missing kept frame splits."""
    frames = np.asarray(frames, dtype=np.int64)
    _check_increasing(frames, "frames")
    if frames.size and frames[0] < origin:
        raise ValueError(f"frame {frames[0]} is before the grid origin {origin}")
    keep = (frames - origin) % step == 0
    idx, pts = (frames[keep] - origin) // step, np.asarray(xy, dtype=np.float64)[keep]
    return [Segment(agent_id, int(idx[s.start]), pts[s]) for s in split_at_gaps(idx, 1)]


def interpolate(
    agent_id: int,
    t: np.ndarray,
    xy: np.ndarray,
    *,
    dt: float = DT,
    t0: float = 0.0,
    max_gap: float = DEFAULT_MAX_GAP,
) -> list[Segment]:
    """Linear interpolation at the grid times ``t0 + k * dt`` inside each gap-free piece."""
    if max_gap <= 0:
        raise ValueError(f"max_gap must be positive, got {max_gap}")
    t = np.asarray(t, dtype=np.float64)
    xy = np.asarray(xy, dtype=np.float64)
    _check_increasing(t, "timestamps")
    out = []
    for s in split_at_gaps(t, max_gap):
        ts, ps = t[s], xy[s]
        k0 = math.ceil((ts[0] - t0) / dt - _EPS)
        k1 = math.floor((ts[-1] - t0) / dt + _EPS)
        if k1 < k0:
            continue
        tk = t0 + dt * np.arange(k0, k1 + 1)  # np.interp holds end values within _EPS
        pos = np.stack([np.interp(tk, ts, ps[:, 0]), np.interp(tk, ts, ps[:, 1])], axis=-1)
        out.append(Segment(agent_id, k0, pos))
    return out


@dataclass(frozen=True)
class Grid:
    """Resampled tracks as one dense array, the form windowing wants.

    ``positions`` (T, A, 2) float64 is NaN where an agent is absent; ``agent_ids`` (A,)
    ascending; ``times`` (T,) labels each step (a frame number or seconds) for
    ``Window.start_frame``; ``segments`` keeps the pieces, for the track counts.
    """

    positions: np.ndarray
    agent_ids: np.ndarray
    times: np.ndarray
    segments: tuple[Segment, ...]


def stack(segments: Iterable[Segment], times: np.ndarray) -> Grid:
    """Dense grid over ``len(times)`` steps; pieces outside it are cropped."""
    num_steps = len(times)
    segs = []
    for s in segments:
        lo, hi = max(s.start, 0), min(s.stop, num_steps)
        if hi > lo:
            segs.append(Segment(s.agent_id, lo, s.xy[lo - s.start : hi - s.start]))
    ids = np.array(sorted({s.agent_id for s in segs}), dtype=np.int64)
    col = {int(a): i for i, a in enumerate(ids)}
    positions = np.full((num_steps, len(ids), 2), np.nan)
    for s in segs:
        positions[s.start : s.stop, col[s.agent_id]] = s.xy
    return Grid(positions, ids, np.asarray(times, dtype=np.float64), tuple(segs))


@dataclass(frozen=True)
class WindowCounts:
    """What windowing kept and what it dropped; additive, so runs sum to a scenario.

    Track counts are over pedestrian (scored) track pieces after resampling. A piece shorter
    than one window can never be fully observed: ``tracks_too_short``. A long enough piece
    that only meets windows with too few agents: ``tracks_unused``. An agent seen in part of
    a kept window is left out of it: ``partial_agent_windows``.
    """

    windows: int = 0
    scored_agents: int = 0  # scored nodes summed over windows (agent-windows)
    robot_windows: int = 0  # windows with an unscored (robot) node
    tracks: int = 0  # = tracks_used + tracks_too_short + tracks_unused
    tracks_used: int = 0  # pedestrian track pieces in at least one window
    tracks_too_short: int = 0
    tracks_unused: int = 0
    partial_agent_windows: int = 0
    windows_too_few_agents: int = 0

    def __add__(self, other: WindowCounts) -> WindowCounts:
        return WindowCounts(
            **{f.name: getattr(self, f.name) + getattr(other, f.name) for f in fields(self)}
        )

    @staticmethod
    def total(counts: Iterable[WindowCounts]) -> WindowCounts:
        return sum(counts, WindowCounts())

    def as_dict(self) -> dict[str, int]:
        return {f.name: getattr(self, f.name) for f in fields(self)}


def grid_windows(
    grid: Grid,
    *,
    source: str,
    unscored_ids: Collection[int] = (),
    min_scored: int = 2,
    seq_len: int = SEQ_LEN,
    stride: int = 1,
) -> tuple[list[Window], WindowCounts]:
    """Every ``stride``-th window of agents present in all ``seq_len`` steps.

    A window is kept with at least ``min_scored`` scored agents; unscored (robot) nodes do not
    count, so the same windows exist with and without the robot in the graph. Nodes are in
    ascending id order, the robot in its id's place, as ``Window`` requires.
    """
    present = ~np.isnan(grid.positions[..., 0])  # (T, A)
    scored = ~np.isin(grid.agent_ids, np.fromiter(unscored_ids, np.int64, len(unscored_ids)))
    num_starts = max(len(grid.times) - seq_len + 1, 0)
    csum = np.concatenate([np.zeros((1, present.shape[1]), np.int64), present.cumsum(0)])
    seen = csum[seq_len : seq_len + num_starts] - csum[:num_starts]  # (S, A) frames present
    full, partial = seen == seq_len, (seen > 0) & (seen < seq_len)
    starts = np.zeros(num_starts, bool)
    starts[::stride] = True
    n_scored = (full & scored).sum(1)
    kept = starts & (n_scored >= min_scored)
    windows = []
    for s in np.flatnonzero(kept):
        cols = np.flatnonzero(full[s])
        xy = grid.positions[s : s + seq_len, cols]
        windows.append(
            Window(
                torch.from_numpy(xy).float(),
                tuple(int(a) for a in grid.agent_ids[cols]),
                source=source,
                start_frame=float(grid.times[s]),
                scored=torch.from_numpy(scored[cols]),
                displacements=displacements_from(xy),  # float64, then float32, as upstream
            )
        )
    return windows, _counts(grid, scored, full, partial, kept, starts, seq_len)


def _counts(
    grid: Grid,
    scored: np.ndarray,
    full: np.ndarray,
    partial: np.ndarray,
    kept: np.ndarray,
    starts: np.ndarray,
    seq_len: int,
) -> WindowCounts:
    col = {int(a): i for i, a in enumerate(grid.agent_ids)}
    peds = [s for s in grid.segments if scored[col[s.agent_id]]]
    kcum = np.concatenate([[0], np.cumsum(kept)])
    long = [s for s in peds if len(s.xy) >= seq_len]
    used = sum(kcum[s.stop - seq_len + 1] > kcum[s.start] for s in long)
    k = kept[:, None]
    return WindowCounts(
        windows=int(kept.sum()),
        scored_agents=int((full & scored & k).sum()),
        robot_windows=int((full & ~scored & k).any(1).sum()),
        tracks=len(peds),
        tracks_used=int(used),
        tracks_too_short=len(peds) - len(long),
        tracks_unused=len(long) - int(used),
        partial_agent_windows=int((partial & scored & k).sum()),
        windows_too_few_agents=int((starts & ~kept).sum()),
    )
