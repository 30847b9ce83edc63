"""Robot-centric logs, as an onboard sensor writes them, turned into world-frame windows.

Two CSV files with a header row. Agents: ``timestamp, agent_id, x, y`` in the robot frame
(x forward, y left, metres), rows in time order, timestamps possibly irregular. Odometry:
``timestamp, x, y, yaw`` of the robot in the world frame (yaw in radians, any wrapping),
strictly increasing timestamps covering every agent timestamp. The pose is interpolated at
each agent timestamp (yaw unwrapped first, so a turn through +-pi interpolates the short
way; consecutive odometry samples must differ by less than pi), agents are moved to the
world frame, then interpolated onto the 0.4 s grid (anchored at the first agent timestamp,
never across a gap over ``max_gap``) and windowed as in ``trajbench.datasets.pamela``.

Policy: an agent enters a window only if observed for all 20 steps of it; shorter and
partially observed tracks are dropped and reported in ``WindowCounts``. The robot's own
odometry track can join the graph as an unscored node (``include_robot``).
``Window.start_frame`` is the window's first grid time in the log's seconds.
"""

from __future__ import annotations

import os
from dataclasses import dataclass

import numpy as np

from trajbench.datasets.errors import DataFormatError
from trajbench.datasets.pamela import numeric_rows
from trajbench.datasets.resample import (
    DEFAULT_MAX_GAP,
    WindowCounts,
    grid_windows,
    interpolate,
    stack,
)
from trajbench.datasets.window import DT, Window

AGENT_COLUMNS = ("timestamp", "agent_id", "x", "y")
ODOMETRY_COLUMNS = ("timestamp", "x", "y", "yaw")


def _read_csv(path: str | os.PathLike, columns: tuple[str, ...]) -> tuple[np.ndarray, np.ndarray]:
    """Columns in ``columns`` order and each row's 1-based line, any column order on disk."""
    path = str(path)
    with open(path) as f:
        lines = [(n, line.strip()) for n, line in enumerate(f, start=1) if line.strip()]
    if not lines:
        raise DataFormatError(path, None, "empty file", f"a header row {','.join(columns)}")
    head_line, head = lines[0]
    names = [c.strip() for c in head.split(",")]
    unknown = [c for c in names if c not in columns]
    missing = [c for c in columns if c not in names]
    repeated = sorted({c for c in names if names.count(c) > 1})
    if unknown or missing or repeated:
        problem = f"columns {names}"
        for what, cols in (("unknown", unknown), ("missing", missing), ("repeated", repeated)):
            problem += f", {what} {cols}" if cols else ""
        raise DataFormatError(path, head_line, problem, f"each of {list(columns)} once")
    fields = [[v.strip() for v in text.split(",")] for _, text in lines[1:]]
    line_no = np.array([n for n, _ in lines[1:]], dtype=np.int64)
    if not fields:
        raise DataFormatError(path, None, "no data rows", f"rows {','.join(columns)}")
    data = numeric_rows(path, fields, list(line_no), names)
    return data[:, [names.index(c) for c in columns]], line_no


@dataclass(frozen=True)
class Odometry:
    """Robot poses in the world frame; ``yaw`` unwrapped so it interpolates linearly."""

    t: np.ndarray
    xy: np.ndarray
    yaw: np.ndarray

    def pose_at(self, t: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Interpolated (xy (N, 2), yaw (N,)) at times inside the odometry's range."""
        xy = np.stack([np.interp(t, self.t, self.xy[:, i]) for i in range(2)], axis=-1)
        return xy, np.interp(t, self.t, self.yaw)


def read_odometry(path: str | os.PathLike) -> Odometry:
    """At least two poses, strictly increasing in time; yaw is unwrapped on reading."""
    data, line_no = _read_csv(path, ODOMETRY_COLUMNS)
    if len(data) < 2:
        raise DataFormatError(path, None, "one odometry row", "at least two poses")
    back = np.flatnonzero(np.diff(data[:, 0]) <= 0)
    if back.size:
        i = back[0] + 1
        raise DataFormatError(
            path,
            int(line_no[i]),
            f"timestamp {data[i, 0]} after {data[i - 1, 0]}",
            "strictly increasing odometry timestamps",
        )
    return Odometry(data[:, 0], data[:, 1:3], np.unwrap(data[:, 3]))


@dataclass(frozen=True)
class AgentLog:
    """Agent detections in the robot frame, in file order, with each row's line."""

    t: np.ndarray
    ids: np.ndarray
    xy: np.ndarray
    line_no: np.ndarray


def read_agents(path: str | os.PathLike) -> AgentLog:
    """Rows in time order, integer ids, one row per (timestamp, agent_id)."""
    data, line_no = _read_csv(path, AGENT_COLUMNS)
    t, ids = data[:, 0], data[:, 1]
    checks = [
        (np.diff(t, prepend=t[0]) < 0, "timestamp goes back in time", "non-decreasing time"),
        (ids != np.round(ids), "agent_id is not an integer", "integer agent ids"),
    ]
    order = np.lexsort((t, ids))
    dup = np.zeros(len(t), bool)
    dup[order[1:]] = (np.diff(ids[order]) == 0) & (np.diff(t[order]) == 0)
    checks.append((dup, "second row for this (timestamp, agent_id)", "one row per agent"))
    for bad, problem, expected in checks:
        if bad.any():
            i = int(np.flatnonzero(bad)[0])
            raise DataFormatError(path, int(line_no[i]), problem, expected)
    return AgentLog(t, ids.astype(np.int64), data[:, 2:4], line_no)


def _rotation(yaw: np.ndarray) -> np.ndarray:
    c, s = np.cos(yaw), np.sin(yaw)
    return np.stack([np.stack([c, -s], -1), np.stack([s, c], -1)], -2)  # (..., 2, 2)


def robot_to_world(xy: np.ndarray, robot_xy: np.ndarray, yaw: np.ndarray) -> np.ndarray:
    """Robot-frame points (N, 2) to world, each with its own pose (N, 2), (N,)."""
    return np.einsum("nij,nj->ni", _rotation(yaw), xy) + robot_xy


def world_to_robot(xy: np.ndarray, robot_xy: np.ndarray, yaw: np.ndarray) -> np.ndarray:
    """Inverse of ``robot_to_world``: world points seen from the robot at that pose."""
    return np.einsum("nji,nj->ni", _rotation(yaw), xy - robot_xy)


def _check_pose_gaps(
    agents: AgentLog, odom: Odometry, path: str | os.PathLike, max_gap: float
) -> None:
    """A pose interpolated across a long odometry gap is a guess: refuse it, as for agents."""
    right = np.clip(np.searchsorted(odom.t, agents.t), 1, len(odom.t) - 1)
    gap = odom.t[right] - odom.t[right - 1]
    on_sample = (odom.t[right] == agents.t) | (odom.t[right - 1] == agents.t)
    bad = (gap > max_gap) & ~on_sample
    if bad.any():
        i = int(np.flatnonzero(bad)[0])
        raise DataFormatError(
            path,
            int(agents.line_no[i]),
            f"timestamp {agents.t[i]} falls in an odometry gap of {gap[i]:.3g} s",
            f"odometry gaps of at most max_gap = {max_gap} s around agent timestamps",
        )


@dataclass(frozen=True)
class RobotLog:
    """The log's windows (world frame) and what windowing kept and dropped."""

    windows: list[Window]
    counts: WindowCounts


def load_robot_log(
    agents_csv: str | os.PathLike,
    odometry_csv: str | os.PathLike,
    *,
    include_robot: bool = True,
    robot_id: int = -1,
    max_gap: float = DEFAULT_MAX_GAP,
    min_agents: int = 2,
    stride: int = 1,
) -> RobotLog:
    """World-frame 8+12 windows of one log (rules in the module docstring).

    The robot node, if kept, gets the id ``robot_id`` (default -1, so it sorts first) and
    ``scored=False``; like PAMELA, ``min_agents`` counts scored agents only.
    """
    agents, odom = read_agents(agents_csv), read_odometry(odometry_csv)
    outside = (agents.t < odom.t[0]) | (agents.t > odom.t[-1])
    if outside.any():
        i = int(np.flatnonzero(outside)[0])
        raise DataFormatError(
            agents_csv,
            int(agents.line_no[i]),
            f"timestamp {agents.t[i]} outside the odometry's [{odom.t[0]}, {odom.t[-1]}]",
            "agent timestamps within the odometry's time range",
        )
    _check_pose_gaps(agents, odom, agents_csv, max_gap)
    if include_robot and np.any(agents.ids == robot_id):
        i = int(np.flatnonzero(agents.ids == robot_id)[0])
        raise DataFormatError(
            agents_csv,
            int(agents.line_no[i]),
            f"agent_id {robot_id} is the robot's id",
            "agent ids other than robot_id",
        )
    world = robot_to_world(agents.xy, *odom.pose_at(agents.t))
    t0 = float(agents.t[0])
    order = np.lexsort((agents.t, agents.ids))
    ids, t, world = agents.ids[order], agents.t[order], world[order]
    cuts = np.flatnonzero(np.diff(ids)) + 1
    segments = []
    for a, ta, pa in zip(
        np.split(ids, cuts), np.split(t, cuts), np.split(world, cuts), strict=True
    ):
        segments += interpolate(int(a[0]), ta, pa, t0=t0, max_gap=max_gap)
    if include_robot:
        segments += interpolate(robot_id, odom.t, odom.xy, t0=t0, max_gap=max_gap)
    num_steps = int(np.floor((agents.t[-1] - t0) / DT + 1e-6)) + 1
    grid = stack(segments, t0 + DT * np.arange(num_steps))
    windows, counts = grid_windows(
        grid,
        source=str(agents_csv),
        unscored_ids=(robot_id,) if include_robot else (),
        min_scored=min_agents,
        stride=stride,
    )
    return RobotLog(windows, counts)
