"""Robot-centric logs: frame transform, ingestion, bad input, and the shipped example."""

from __future__ import annotations

import importlib.util
import os
from pathlib import Path

import numpy as np
import pytest
import torch
from hypothesis import given, settings
from hypothesis import strategies as st
from hypothesis.extra.numpy import arrays

from trajbench.datasets.errors import DataFormatError
from trajbench.datasets.pamela import load_pamela
from trajbench.datasets.robot_log import (
    load_robot_log,
    read_odometry,
    robot_to_world,
    world_to_robot,
)

EXAMPLE = Path(__file__).resolve().parents[1] / "examples" / "robot_log"
coords = arrays(np.float64, (5, 2), elements=st.floats(-100, 100))
yaws = arrays(np.float64, (5,), elements=st.floats(-20, 20))


@settings(max_examples=80, deadline=None)
@given(points=coords, robot=coords, yaw=yaws)
def test_world_robot_world_round_trip(points, robot, yaw) -> None:
    local = world_to_robot(points, robot, yaw)
    np.testing.assert_allclose(robot_to_world(local, robot, yaw), points, atol=1e-9)
    np.testing.assert_allclose(
        world_to_robot(robot_to_world(points, robot, yaw), robot, yaw), points, atol=1e-9
    )
    dist = np.hypot(*(points - robot).T)
    np.testing.assert_allclose(np.hypot(*local.T), dist, atol=1e-9)  # a rigid motion


def test_robot_frame_convention() -> None:
    # A robot at (1, 2) facing +y sees the world point (1, 3) one metre straight ahead.
    local = world_to_robot(
        np.array([[1.0, 3.0], [0.0, 2.0]]), np.array([[1.0, 2.0]] * 2), np.full(2, np.pi / 2)
    )
    np.testing.assert_allclose(local, [[1.0, 0.0], [0.0, 1.0]], atol=1e-12)


def pose(t: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Linear in time, turning through +-pi twice within the log."""
    return np.stack([1 + 0.3 * t, -2 + 0.1 * t], -1), 2.5 + 0.9 * t


A0 = {4: (0.0, 1.0), 7: (3.0, -1.0), 9: (-2.0, 0.5)}
VEL = {4: (0.5, 0.2), 7: (-0.3, 0.4), 9: (0.1, -0.6)}


def world(agent: int, t: np.ndarray) -> np.ndarray:
    return np.array(A0[agent]) + np.array(VEL[agent]) * t[:, None]


def csv_rows(*columns: np.ndarray) -> str:
    """Rows of exact (repr) floats; integer columns stay integers."""
    return "".join(
        ",".join(repr(v.item()) for v in row) + "\n" for row in zip(*columns, strict=True)
    )


def write_log(tmp: Path, agents: dict[int, np.ndarray], odo_t: np.ndarray) -> tuple[Path, Path]:
    """Agents at their (irregular) timestamps, moved into the robot frame exactly."""
    t = np.concatenate(list(agents.values()))
    ids = np.concatenate([np.full(len(v), a) for a, v in agents.items()])
    local = np.concatenate([world_to_robot(world(a, v), *pose(v)) for a, v in agents.items()])
    order = np.lexsort((ids, t))
    agents_csv, odo_csv = tmp / "agents.csv", tmp / "odometry.csv"
    agents_csv.write_text(
        "timestamp,agent_id,x,y\n" + csv_rows(t[order], ids[order], *local[order].T)
    )
    xy, yaw = pose(odo_t)
    wrapped = np.arctan2(np.sin(yaw), np.cos(yaw))
    odo_csv.write_text("yaw, x ,y,timestamp\n" + csv_rows(wrapped, *xy.T, odo_t))  # any order
    return agents_csv, odo_csv


def irregular(lo: float, hi: float, seed: int) -> np.ndarray:
    rng = np.random.default_rng(seed)
    t = lo + np.concatenate([[0], np.cumsum(rng.uniform(0.05, 0.3, 200))])
    return t[t <= hi]


def test_ingest_irregular_log_recovers_world_frame(tmp_path: Path) -> None:
    agents = {4: irregular(0.5, 11.0, 0), 7: irregular(0.6, 11.5, 1), 9: irregular(3.0, 6.0, 2)}
    agents_csv, odo_csv = write_log(tmp_path, agents, np.arange(0.0, 12.05, 0.1))
    log = load_robot_log(agents_csv, odo_csv, robot_id=-1)
    t0 = 0.5  # the first agent timestamp anchors the grid
    first = np.ceil((max(agents[4][0], agents[7][0]) - t0) / 0.4)
    last = np.floor((min(agents[4][-1], agents[7][-1]) - t0) / 0.4)
    assert len(log.windows) == last - first - 18 > 0
    for w in log.windows:
        tk = w.start_frame + 0.4 * np.arange(20)
        assert w.agent_ids == (-1, 4, 7) and w.scored.tolist() == [False, True, True]
        assert abs((w.start_frame - t0) / 0.4 - round((w.start_frame - t0) / 0.4)) < 1e-9
        want = np.stack([pose(tk)[0], world(4, tk), world(7, tk)], 1)
        np.testing.assert_allclose(w.positions.numpy(), want, atol=1e-5)
    c = log.counts  # agent 9: 3 s long, shorter than one 8 s window
    assert (c.tracks, c.tracks_used, c.tracks_too_short) == (3, 2, 1)
    assert c.robot_windows == c.windows and c.partial_agent_windows > 0
    without = load_robot_log(agents_csv, odo_csv, include_robot=False)
    assert [w.agent_ids for w in without.windows] == [(4, 7)] * len(log.windows)


def test_yaw_unwrapped_before_interpolation(tmp_path: Path) -> None:
    path = tmp_path / "odometry.csv"
    path.write_text("timestamp,x,y,yaw\n0,0,0,3.04\n1,0,0,-3.04\n")
    _, yaw = read_odometry(path).pose_at(np.array([0.5]))
    assert abs(np.cos(yaw[0]) + 1) < 1e-9  # half way is pi, not 0


def test_track_split_at_gap(tmp_path: Path) -> None:
    t = np.concatenate([irregular(0.0, 9.0, 3), irregular(10.5, 20.0, 4)])
    agents_csv, odo_csv = write_log(tmp_path, {4: t, 7: t}, np.arange(0.0, 20.05, 0.1))
    log = load_robot_log(agents_csv, odo_csv, include_robot=False, max_gap=1.0)
    assert log.counts.tracks == 4 and log.windows
    for w in log.windows:  # no window spans the 9.0-10.5 s gap
        assert w.start_frame + 0.4 * 19 <= 9.0 or w.start_frame >= 10.5 - 1e-9
    bridged = load_robot_log(agents_csv, odo_csv, include_robot=False, max_gap=2.0)
    assert bridged.counts.tracks == 2 and len(bridged.windows) > len(log.windows)


GOOD_ODO = "timestamp,x,y,yaw\n0,0,0,0\n1,1,0,0\n2,2,0,0\n"


@pytest.mark.parametrize(
    ("agents", "odometry", "bad", "line", "problem"),
    [
        ("timestamp,agent_id,x,y\n0.5,1,0,0\n0.4,2,0,0\n", GOOD_ODO, "a", 3, "back in time"),
        ("timestamp,agent_id,x,y,z\n0,1,0,0,0\n", GOOD_ODO, "a", 1, "unknown \\['z'\\]"),
        ("timestamp,agent_id,x\n0,1,0\n", GOOD_ODO, "a", 1, "missing \\['y'\\]"),
        ("timestamp,agent_id,x,x\n0,1,0,0\n", GOOD_ODO, "a", 1, "repeated \\['x'\\]"),
        ("timestamp,agent_id,x,y\n0,1,0,0\n0.1,1,nan,0\n", GOOD_ODO, "a", 3, "x = 'nan'"),
        ("timestamp,agent_id,x,y\n0,1,0,0\n0.1,1,,0\n", GOOD_ODO, "a", 3, "x = ''"),
        ("timestamp,agent_id,x,y\n0,1,0,0\n0.1,1,0\n", GOOD_ODO, "a", 3, "3 fields"),
        ("timestamp,agent_id,x,y\n0,1.5,0,0\n", GOOD_ODO, "a", 2, "not an integer"),
        ("timestamp,agent_id,x,y\n0,1,0,0\n0,1,1,0\n", GOOD_ODO, "a", 3, "second row"),
        ("timestamp,agent_id,x,y\n1,1,0,0\n2.5,1,0,0\n", GOOD_ODO, "a", 3, "outside"),
        ("timestamp,agent_id,x,y\n0,-1,0,0\n", GOOD_ODO, "a", 2, "robot's id"),
        ("timestamp,agent_id,x,y\n", GOOD_ODO, "a", None, "no data rows"),
        (
            "timestamp,agent_id,x,y\n0,1,0,0\n",
            "timestamp,x,y,yaw\n0,0,0,0\n0,1,0,0\n",
            "o",
            3,
            "strictly increasing",
        ),
        (
            "timestamp,agent_id,x,y\n0,1,0,0\n",
            "timestamp,x,y,yaw\n0,0,0,0\n",
            "o",
            None,
            "one odometry row",
        ),
        (
            "timestamp,agent_id,x,y\n0,1,0,0\n1.5,1,0,0\n",
            "timestamp,x,y,yaw\n0,0,0,0\n1,0,0,0\n3,0,0,0\n",
            "a",
            3,
            "odometry gap of 2 s",
        ),
    ],
)
def test_bad_input(tmp_path, agents, odometry, bad, line, problem) -> None:
    (tmp_path / "a.csv").write_text(agents)
    (tmp_path / "o.csv").write_text(odometry)
    with pytest.raises(DataFormatError, match=problem) as err:
        load_robot_log(tmp_path / "a.csv", tmp_path / "o.csv")
    assert err.value.path == str(tmp_path / f"{bad}.csv") and err.value.line == line


def test_example_ingests() -> None:
    log = load_robot_log(EXAMPLE / "agents.csv", EXAMPLE / "odometry.csv", robot_id=1)
    assert len(log.windows) == 31 and log.counts.tracks == 27
    assert all(w.agent_ids[0] == 1 and not w.scored[0] and w.scored[1:].all() for w in log.windows)
    assert sum(f.stat().st_size for f in EXAMPLE.glob("*.csv")) < 300_000


def data_root() -> Path:
    root = Path(os.environ.get("TRAJBENCH_DATA", "/nonexistent"))
    if not (root / "pamela").is_dir():
        pytest.skip("needs TRAJBENCH_DATA with pamela/")
    return root


@pytest.mark.data
def test_example_gives_back_pamela_world_windows() -> None:
    log = load_robot_log(EXAMPLE / "agents.csv", EXAMPLE / "odometry.csv", robot_id=1)
    pamela = load_pamela(data_root() / "pamela", scenarios=("S4",)).windows["S4/run1"]
    assert len(pamela) > len(log.windows)  # the example is the first 20 s of the run
    for got, want in zip(log.windows, pamela, strict=False):
        assert got.agent_ids == want.agent_ids
        assert torch.equal(got.scored, want.scored)
        assert abs(got.start_frame * 12.5 - want.start_frame) < 1e-6
        torch.testing.assert_close(got.positions, want.positions, atol=1e-4, rtol=0)


@pytest.mark.data
def test_make_example_regenerates_the_files(tmp_path: Path) -> None:
    spec = importlib.util.spec_from_file_location("make_example", EXAMPLE / "make_example.py")
    module = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(module)
    module.main(["--data-root", str(data_root()), "--out", str(tmp_path)])
    for name in ("agents.csv", "odometry.csv"):
        assert (tmp_path / name).read_bytes() == (EXAMPLE / name).read_bytes()
