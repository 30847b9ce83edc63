"""Resampling onto the 0.4 s grid and windowing the grid, on synthetic tracks."""

from __future__ import annotations

import numpy as np
import pytest
import torch
from hypothesis import given, settings
from hypothesis import strategies as st

from trajbench.datasets.resample import (
    Segment,
    WindowCounts,
    decimate,
    grid_windows,
    interpolate,
    split_at_gaps,
    stack,
)

P0, V = np.array([1.5, -2.0]), np.array([0.7, 1.3])


def line(t: np.ndarray) -> np.ndarray:
    return P0 + V * np.asarray(t)[:, None]


def test_decimate_exact_on_linear_motion() -> None:
    frames = np.arange(3, 101)
    (seg,) = decimate(7, frames, line(frames / 12.5), step=5)
    assert seg.agent_id == 7 and seg.start == 1 and seg.stop == 21  # frames 5..100
    np.testing.assert_allclose(seg.xy, line(0.4 * np.arange(1, 21)), atol=1e-12)


def test_interpolate_exact_on_linear_motion_irregular() -> None:
    rng = np.random.default_rng(0)
    t = np.sort(rng.uniform(0.1, 10.0, 60))
    (seg,) = interpolate(3, t, line(t), t0=0.0, max_gap=2.0)
    k = np.arange(seg.start, seg.stop)
    assert 0.4 * k[0] >= t[0] and 0.4 * k[-1] <= t[-1]
    assert 0.4 * (k[0] - 1) < t[0] and 0.4 * (k[-1] + 1) > t[-1]
    np.testing.assert_allclose(seg.xy, line(0.4 * k), atol=1e-12)


def test_interpolate_equals_decimate_on_regular_frames() -> None:
    frames = np.arange(0, 120)
    xy = np.random.default_rng(1).normal(size=(120, 2)).cumsum(0)
    (d,) = decimate(1, frames, xy)
    (i,) = interpolate(1, frames / 12.5, xy)
    assert (d.start, d.stop) == (i.start, i.stop)
    np.testing.assert_allclose(d.xy, i.xy, atol=1e-12)


def test_gap_longer_than_max_gap_splits() -> None:
    t = np.concatenate([np.arange(0, 4.01, 0.1), np.arange(6.0, 9.0, 0.1)])
    segs = interpolate(1, t, line(t), max_gap=0.8)
    assert [(s.start, s.stop) for s in segs] == [(0, 11), (15, 23)]
    for s in segs:  # nothing invented inside the gap (4.0 s, 6.0 s)
        np.testing.assert_allclose(s.xy, line(0.4 * np.arange(s.start, s.stop)), atol=1e-9)


def test_gap_within_max_gap_is_bridged_and_limit_configurable() -> None:
    t = np.array([0.0, 0.4, 1.2, 1.6])
    assert len(interpolate(1, t, line(t), max_gap=0.8)) == 1
    assert len(interpolate(1, t, line(t), max_gap=0.5)) == 2


def test_decimate_splits_on_missing_grid_frame() -> None:
    frames = np.array([0, 1, 5, 10, 20, 25])
    segs = decimate(1, frames, line(frames / 12.5))
    assert [(s.start, s.stop) for s in segs] == [(0, 3), (4, 6)]


def test_split_at_gaps_and_bad_input() -> None:
    assert split_at_gaps(np.array([0.0, 1.0, 5.0]), 2.0) == [slice(0, 2), slice(2, 3)]
    with pytest.raises(ValueError, match="increasing"):
        interpolate(1, np.array([0.0, 0.0]), np.zeros((2, 2)))
    with pytest.raises(ValueError, match="max_gap"):
        interpolate(1, np.array([0.0, 1.0]), np.zeros((2, 2)), max_gap=0)


@settings(max_examples=60, deadline=None)
@given(
    start=st.floats(-50, 50),
    p0=st.tuples(st.floats(-100, 100), st.floats(-100, 100)),
    v=st.tuples(st.floats(-3, 3), st.floats(-3, 3)),
    steps=st.lists(st.floats(0.01, 0.79), min_size=2, max_size=80),
)
def test_property_random_linear_tracks(start, p0, v, steps) -> None:
    t = start + np.concatenate([[0.0], np.cumsum(steps)])
    xy = np.array(p0) + np.array(v) * (t - start)[:, None]
    segs = interpolate(0, t, xy, t0=0.0, max_gap=0.8)
    assert len(segs) <= 1
    for s in segs:
        tk = 0.4 * np.arange(s.start, s.stop)
        assert tk[0] >= t[0] - 1e-6 and tk[-1] <= t[-1] + 1e-6
        expected = np.array(p0) + np.array(v) * (tk - start)[:, None]
        np.testing.assert_allclose(s.xy, expected, atol=1e-8)


def seg(agent: int, start: int, n: int, offset: float = 0.0) -> Segment:
    k = np.arange(start, start + n, dtype=float)
    return Segment(agent, start, np.stack([k + offset, 2 * k + agent], -1))


def test_grid_windows_policy_and_counts() -> None:
    segments = [
        seg(1, 0, 30),  # full: 11 windows
        seg(2, 0, 30),
        seg(3, 5, 10),  # too short for any window
        seg(9, 0, 30),  # the robot
        seg(4, 0, 22),  # partially observed in windows 3..10
    ]
    grid = stack(segments, times=100 + 5 * np.arange(30))
    windows, counts = grid_windows(grid, source="x", unscored_ids={9})
    assert len(windows) == 11
    w = windows[3]
    assert w.agent_ids == (1, 2, 9) and w.scored.tolist() == [True, True, False]
    assert w.start_frame == 115.0 and w.positions.shape == (20, 3, 2)
    np.testing.assert_allclose(w.positions[:, 0].numpy(), grid.positions[3:23, 0], atol=1e-6)
    assert windows[0].agent_ids == (1, 2, 4, 9)
    assert counts == WindowCounts(
        windows=11,
        scored_agents=25,
        robot_windows=11,
        tracks=4,
        tracks_used=3,
        tracks_too_short=1,
        tracks_unused=0,
        partial_agent_windows=8 + 11,
        windows_too_few_agents=0,
    )


def test_robot_does_not_count_towards_min_agents() -> None:
    grid = stack([seg(1, 0, 20), seg(9, 0, 20)], times=np.arange(20))
    kept, counts = grid_windows(grid, source="x", unscored_ids={9}, min_scored=2)
    assert kept == [] and counts.windows_too_few_agents == 1 and counts.tracks_unused == 1
    kept, _ = grid_windows(grid, source="x", unscored_ids={9}, min_scored=1)
    assert len(kept) == 1 and kept[0].scored.tolist() == [True, False]


def test_stride_and_crop_and_counts_add() -> None:
    grid = stack([seg(1, -3, 30), seg(2, 0, 40)], times=np.arange(25))
    assert grid.positions.shape == (25, 2, 2) and not np.isnan(grid.positions).any()
    windows, counts = grid_windows(grid, source="x", stride=2)
    assert [w.start_frame for w in windows] == [0.0, 2.0, 4.0]
    assert (counts + counts).windows == 6 == WindowCounts.total([counts, counts]).windows
    assert counts.as_dict()["scored_agents"] == 6


def test_grid_windows_take_displacements_in_float64() -> None:
    grid = stack([seg(1, 0, 20), seg(2, 0, 20)], times=np.arange(20))
    grid.positions[:, 1] += 123.456789  # far from the origin: float32 positions lose digits
    (w,), _ = grid_windows(grid, source="x")
    step = np.diff(grid.positions, axis=0).astype(np.float32)
    assert np.array_equal(w.rel[1:].numpy(), step) and torch.all(w.rel[0] == 0)
