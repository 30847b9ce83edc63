"""Issue 16 item 8: PAMELA windowing memory follows the data, not the largest frame."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest
from test_pamela import write_traj

from trajbench.datasets.pamela import read_traj, traj_windows
from trajbench.datasets.resample import decimate, grid_windows, stack


def _one_grid(traj, stride: int):
    """The reference: one dense grid from the first to the last frame."""
    origin, last = int(traj.frames.min()), int(traj.frames.max())
    segs = [s for a, f, p in traj.tracks() for s in decimate(a, f, p, step=5, origin=origin)]
    times = origin + 5 * np.arange((last - origin) // 5 + 1)
    unscored = () if traj.robot_id is None else (traj.robot_id,)
    return grid_windows(stack(segs, times), source=traj.path, unscored_ids=unscored,
                        stride=stride)  # fmt: skip


@pytest.mark.parametrize("stride", [1, 3])
def test_stretches_give_the_windows_and_counts_of_one_grid(tmp_path: Path, stride: int):
    tracks = {1: range(0, 150), 2: range(0, 150), 3: range(1000, 1200), 4: range(1005, 1200),
              5: range(1300, 1420)}  # fmt: skip
    traj = read_traj(write_traj(tmp_path / "traj.txt", tracks, robot=5))
    got_w, got_c = traj_windows(traj, stride=stride)
    want_w, want_c = _one_grid(traj, stride)
    assert got_c == want_c
    assert [(w.start_frame, w.agent_ids) for w in got_w] == [
        (w.start_frame, w.agent_ids) for w in want_w
    ]
    for a, b in zip(got_w, want_w, strict=True):
        assert (a.positions == b.positions).all()


def test_a_huge_frame_number_does_not_allocate_a_huge_grid(tmp_path: Path):
    import tracemalloc

    late = 10_000_000  # one grid: 2e6 steps x 4 agents x 2 float64 = 128 MB
    tracks = {1: range(0, 150), 2: range(0, 150), 3: range(late, late + 150),
              4: range(late, late + 150)}  # fmt: skip
    traj = read_traj(write_traj(tmp_path / "traj.txt", tracks))
    tracemalloc.start()
    try:
        windows, counts = traj_windows(traj)
        peak = tracemalloc.get_traced_memory()[1]
    finally:
        tracemalloc.stop()
    assert peak < 16 * 2**20, f"peak {peak / 2**20:.0f} MiB"
    assert len(windows) == 2 * 11 and counts.windows == 22
    assert counts.windows_too_few_agents == (late + 149) // 5 + 1 - 19 - 22
