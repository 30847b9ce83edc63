"""Windows as upstream cuts them, on hand-built scenes and (marked ``data``) real ETH."""

from __future__ import annotations

import math
import os
from pathlib import Path

import numpy as np
import pytest
import torch

from trajbench.datasets.parse import read_trajectory_file
from trajbench.datasets.scenes import SCENES, SPLITS, load_split, split_files
from trajbench.datasets.windows import windows_from_array


def track(agent: int, frames, x0: float = 0.0) -> list[list[float]]:
    return [[f, agent, x0 + 0.1 * k, -0.05 * k] for k, f in enumerate(frames)]


def scene(*tracks) -> np.ndarray:
    return np.array([row for t in tracks for row in t], dtype=np.float64)


FRAMES = list(range(0, 200, 10))  # exactly 20 unique frames


def test_one_window_per_unique_frame_stride_one():
    frames = list(range(0, 250, 10))  # 25 frames -> 6 windows
    ws = windows_from_array(scene(track(1, frames), track(2, frames, 5.0)), source="s")
    assert [w.start_frame for w in ws] == [0, 10, 20, 30, 40, 50]
    assert all(w.positions.shape == (20, 2, 2) and w.obs_len == 8 for w in ws)
    assert ws[1].positions[0, 0, 0].item() == pytest.approx(0.1)
    assert all(w.source == "s" for w in ws)


def test_gap_spanned_by_default_refused_in_strict_mode():
    frames = list(range(0, 100, 10)) + list(range(400, 500, 10))  # 20 unique, one gap
    data = scene(track(1, frames), track(2, frames, 3.0))
    ws = windows_from_array(data, source="s")
    assert len(ws) == 1 and ws[0].start_frame == 0
    assert windows_from_array(data, source="s", strict=True) == []


def test_strict_keeps_evenly_spaced_windows():
    frames = list(range(0, 210, 10)) + [800] + list(range(810, 1010, 10))  # 21 + 1 + 20
    data = scene(track(1, frames), track(2, frames, 3.0))
    loose = windows_from_array(data, source="s")
    strict = windows_from_array(data, source="s", strict=True)
    assert len(loose) == len(frames) - 19
    assert [w.start_frame for w in strict] == [0, 10, 800, 810]


def test_agent_missing_one_frame_is_excluded():
    holes = FRAMES[:5] + FRAMES[6:]
    ws = windows_from_array(
        scene(track(1, FRAMES), track(2, FRAMES, 2.0), track(3, holes, 4.0)), source="s"
    )
    assert len(ws) == 1 and ws[0].agent_ids == (1, 2)


def test_agent_outside_the_window_is_excluded():
    ws = windows_from_array(
        scene(track(1, FRAMES), track(2, FRAMES, 2.0), track(3, FRAMES[3:], 4.0)), source="s"
    )
    assert [w.agent_ids for w in ws] == [(1, 2)]


def test_single_agent_window_dropped_unless_asked():
    data = scene(track(1, FRAMES), track(2, FRAMES[:10], 2.0))
    assert windows_from_array(data, source="s") == []
    ws = windows_from_array(data, source="s", min_agents=1)
    assert [w.agent_ids for w in ws] == [(1,)]


def test_agents_ordered_by_id_whatever_the_file_order():
    data = scene(track(7, FRAMES, 7.0), track(3, FRAMES, 3.0), track(5, FRAMES, 5.0))
    data = data[np.random.default_rng(0).permutation(len(data))]
    (w,) = windows_from_array(data, source="s")
    assert w.agent_ids == (3, 5, 7)
    torch.testing.assert_close(w.positions[0, :, 0], torch.tensor([3.0, 5.0, 7.0]))


def test_rounding_to_four_decimals_then_float32():
    data = scene(track(1, FRAMES, 1.23456789), track(2, FRAMES, 2.00004999))
    (w,) = windows_from_array(data, source="s")
    expected = np.round(data[:, 2:4], 4).astype(np.float32).reshape(2, 20, 2).transpose(1, 0, 2)
    assert w.positions.dtype == torch.float32
    np.testing.assert_array_equal(w.positions.numpy(), expected)
    assert w.positions[0, 1, 0].item() == np.float32(2.0)


def test_lengths_and_short_files():
    data = scene(track(1, FRAMES), track(2, FRAMES, 1.0))
    ws = windows_from_array(data, source="s", obs_len=4, pred_len=6)
    assert len(ws) == 11 and ws[0].positions.shape[0] == 10 and ws[0].obs_len == 4
    assert windows_from_array(data[:30], source="s") == []


def test_duplicate_rows_refused():
    data = scene(track(1, FRAMES), track(2, FRAMES, 1.0))
    with pytest.raises(ValueError, match="share a"):
        windows_from_array(np.vstack([data, data[:1]]), source="s")


def write_split(root: Path, scene_name: str, split: str, files: dict[str, np.ndarray]) -> None:
    folder = root / "eth_ucy" / scene_name / split
    folder.mkdir(parents=True)
    for name, data in files.items():
        lines = ["\t".join(repr(float(v)) for v in row) for row in data]
        (folder / name).write_text("\n".join(lines) + "\n")


def test_load_split_sorted_files_and_sources(tmp_path, monkeypatch):
    monkeypatch.setenv("TRAJBENCH_CACHE", str(tmp_path / "cache"))
    frames = list(range(0, 210, 10))
    pair = scene(track(1, frames), track(2, frames, 1.0))
    write_split(tmp_path, "eth", "test", {"b.txt": pair, "a.txt": pair[pair[:, 0] < 200]})
    ws = load_split(tmp_path, "eth", "test")
    assert [(w.source, w.start_frame) for w in ws] == [
        ("eth_ucy/eth/test/a.txt", 0),
        ("eth_ucy/eth/test/b.txt", 0),
        ("eth_ucy/eth/test/b.txt", 10),
    ]
    assert len(load_split(tmp_path, "eth", "test", use_cache=False)) == 3


def test_split_errors(tmp_path):
    with pytest.raises(ValueError, match="did you mean 'zara1'"):
        split_files(tmp_path, "zaar1", "test")
    with pytest.raises(ValueError, match="unknown split 'testing'"):
        split_files(tmp_path, "eth", "testing")
    with pytest.raises(FileNotFoundError, match=r"missing split folder .*eth_ucy/eth/val"):
        split_files(tmp_path, "eth", "val")
    (tmp_path / "eth_ucy" / "eth" / "val").mkdir(parents=True)
    with pytest.raises(FileNotFoundError, match="has no .txt files"):
        split_files(tmp_path, "eth", "val")


def upstream_windows(data: np.ndarray, seq_len: int = 20, min_ped: int = 1) -> list:
    """Upstream's TrajectoryDataset loop (utils.py), transcribed; returns (idx, peds, seq)."""
    frames = np.unique(data[:, 0]).tolist()
    frame_data = [data[frame == data[:, 0], :] for frame in frames]
    num_sequences = int(math.ceil(len(frames) - seq_len + 1))
    out = []
    for idx in range(0, num_sequences + 1):
        curr = np.concatenate(frame_data[idx : idx + seq_len], axis=0)
        seqs, ids = [], []
        for ped_id in np.unique(curr[:, 1]):
            ped = np.around(curr[curr[:, 1] == ped_id, :], decimals=4)
            pad_front = frames.index(ped[0, 0]) - idx
            pad_end = frames.index(ped[-1, 0]) - idx + 1
            if pad_end - pad_front != seq_len:
                continue
            seqs.append(ped[:, 2:])
            ids.append(int(ped_id))
        if len(seqs) > min_ped:
            out.append((frames[idx], tuple(ids), np.stack(seqs, axis=1)))
    return out


@pytest.fixture
def data_root() -> Path:
    root = os.environ.get("TRAJBENCH_DATA")
    if not root or not (Path(root) / "eth_ucy").is_dir():
        pytest.skip("real data not available (set TRAJBENCH_DATA)")
    return Path(root)


@pytest.mark.data
def test_real_eth_test_matches_upstream_loop(data_root):
    (path,) = split_files(data_root, "eth", "test")
    data = read_trajectory_file(path)
    ours = windows_from_array(data, source=path.name)
    theirs = upstream_windows(data)
    assert len(ours) == len(theirs) == 70
    for w, (start, ids, seq) in zip(ours, theirs, strict=True):
        assert (w.start_frame, w.agent_ids) == (start, ids)
        np.testing.assert_array_equal(w.positions.numpy(), seq.astype(np.float32))


# Window counts of upstream's loader on the standard files (test counts: its test.py).
EXPECTED = {
    "eth": (2785, 660, 70),
    "hotel": (2594, 621, 301),
    "univ": (2076, 530, 947),
    "zara1": (2322, 605, 602),
    "zara2": (2112, 501, 921),
}


@pytest.mark.data
@pytest.mark.parametrize("scene_name", SCENES)
def test_real_window_counts(data_root, scene_name, tmp_path, monkeypatch):
    monkeypatch.setenv("TRAJBENCH_CACHE", str(tmp_path))
    counts = tuple(len(load_split(data_root, scene_name, s)) for s in SPLITS)
    assert counts == EXPECTED[scene_name]
