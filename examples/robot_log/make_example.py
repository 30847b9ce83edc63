"""Regenerate the robot-centric example (agents.csv, odometry.csv) from PAMELA S4/run1.

Usage: python examples/robot_log/make_example.py [--data-root DIR] [--out DIR]
--data-root holds pamela/ (default: $TRAJBENCH_DATA); --out defaults to this folder.
See README.md next to this file.
"""

from __future__ import annotations

import argparse
import os
from pathlib import Path

import numpy as np

from trajbench.datasets.pamela import FPS, read_traj
from trajbench.datasets.robot_log import world_to_robot

RUN = "S4/run1"
LAST_FRAME = 249  # keep frames 0..249 (20 s) so the CSVs stay small
KEEP_OFF_GRID = 0.5  # chance that a frame off the 0.4 s grid is kept: irregular timestamps
SMOOTH_FRAMES = 13  # about 1 s of centred moving average before taking the heading
MIN_SPEED = 0.05  # m/s: slower than this the heading is undefined, so the last one is held
SEED = 0


def heading(xy: np.ndarray) -> np.ndarray:
    """Yaw from the smoothed direction of motion; PAMELA records no orientation."""
    pad = SMOOTH_FRAMES // 2
    padded = np.pad(xy, ((pad, pad), (0, 0)), mode="edge")
    kernel = np.ones(SMOOTH_FRAMES) / SMOOTH_FRAMES
    smooth = np.stack([np.convolve(padded[:, i], kernel, "valid") for i in range(2)], -1)
    vel = np.gradient(smooth, axis=0) * FPS
    moving = np.hypot(vel[:, 0], vel[:, 1]) >= MIN_SPEED
    if not moving.any():
        return np.zeros(len(xy))
    held = np.maximum.accumulate(np.where(moving, np.arange(len(xy)), -1))
    held[held < 0] = np.flatnonzero(moving)[0]  # before it first moves: its first heading
    yaw = np.arctan2(vel[:, 1], vel[:, 0])[held]
    return np.round(np.arctan2(np.sin(yaw), np.cos(yaw)), 6)  # wrapped, as written


def main(argv: list[str] | None = None) -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--data-root", default=os.environ.get("TRAJBENCH_DATA"))
    parser.add_argument("--out", type=Path, default=Path(__file__).parent)
    args = parser.parse_args(argv)
    if not args.data_root:
        parser.error("pass --data-root or set TRAJBENCH_DATA")
    traj = read_traj(Path(args.data_root) / "pamela" / RUN / "traj.txt")
    keep = traj.frames <= LAST_FRAME
    ids, frames, xy = traj.ids[keep], traj.frames[keep], traj.xy[keep]

    robot = ids == traj.robot_id
    order = np.argsort(frames[robot])
    r_frames, r_xy = frames[robot][order], xy[robot][order]
    if not np.array_equal(r_frames, np.arange(LAST_FRAME + 1)):
        raise SystemExit(f"{RUN}: the robot is not tracked in every frame 0..{LAST_FRAME}")
    r_yaw = heading(r_xy)

    rng = np.random.default_rng(SEED)
    seen = ~robot & ((frames % 5 == 0) | (rng.random(len(frames)) < KEEP_OFF_GRID))
    a_ids, a_frames = ids[seen], frames[seen]
    local = world_to_robot(xy[seen], r_xy[a_frames], r_yaw[a_frames])
    rows = np.lexsort((a_ids, a_frames))

    out = args.out
    out.mkdir(parents=True, exist_ok=True)
    with open(out / "agents.csv", "w") as f:
        f.write("timestamp,agent_id,x,y\n")
        for i in rows:
            f.write(f"{a_frames[i] / FPS:.2f},{a_ids[i]},{local[i, 0]:.6f},{local[i, 1]:.6f}\n")
    with open(out / "odometry.csv", "w") as f:
        f.write("timestamp,x,y,yaw\n")
        for fr, (x, y), yaw in zip(r_frames, r_xy, r_yaw, strict=True):
            f.write(f"{fr / FPS:.2f},{x:.6f},{y:.6f},{yaw:.6f}\n")
    print(f"wrote {len(rows)} agent rows, {len(r_frames)} poses to {out}")


if __name__ == "__main__":
    main()
