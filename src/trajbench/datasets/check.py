"""``trajbench data verify`` for a described dataset that no manifest lists: every split
file must parse with the description's delimiter and keep its ``frame_step``."""

from __future__ import annotations

import os
from pathlib import Path

import numpy as np

from trajbench.datasets.description import SPLITS
from trajbench.datasets.errors import DataFormatError
from trajbench.datasets.parse import ETH_UCY_COLUMNS, check_unique_keys, decode, parse_table
from trajbench.datasets.registry import Dataset
from trajbench.datasets.scenes import split_files


def check_frame_step(
    table: np.ndarray, lines: np.ndarray, source: str | os.PathLike, step: int
) -> None:
    """Frame numbers ``step`` apart, or a multiple of it where a frame has nobody in it."""
    frames = table[:, 0]
    order = np.argsort(frames, kind="stable")
    sorted_frames = frames[order]
    gaps = np.diff(sorted_frames)
    bad = np.flatnonzero((gaps != 0) & (np.mod(gaps, step) != 0))
    if bad.size:
        i = int(bad[0]) + 1
        line = int(lines[order][i])
        raise DataFormatError(
            source,
            line,
            f"frame {sorted_frames[i]:g} is {gaps[i - 1]:g} after frame {sorted_frames[i - 1]:g}",
            f"frame numbers a multiple of frame_step = {step} apart (dataset.toml)",
        )


def check_file(path: Path, delimiter: str, step: int) -> None:
    """Parse one file as the loaders do and check its frame step; DataFormatError if not."""
    text = decode(path.read_bytes(), path)
    table, lines = parse_table(
        text, path, ETH_UCY_COLUMNS, ints=(0, 1), coords=(2, 3), delimiter=delimiter
    )
    check_unique_keys(table, lines, path, frame_col=0, id_col=1)
    check_frame_step(table, lines, path, step)


def check_dataset(root: str | os.PathLike, dataset: Dataset) -> list[tuple[str, str, str]]:
    """(path under ``root``, "ok" | "invalid" | "missing", why) for each split of each scene
    of ``dataset`` and each of their files."""
    root = Path(root)
    desc = dataset.description
    rows = []
    for scene in desc.scenes:
        for split in SPLITS:
            folder = dataset.split_folder(root, scene, split)
            try:
                files = split_files(root, scene, split)
            except (OSError, ValueError) as e:
                rows.append((folder.relative_to(root).as_posix(), "missing", str(e)))
                continue
            for path in files:
                rel = path.relative_to(root).as_posix()
                try:
                    check_file(path, desc.delimiter, desc.frame_step)
                except DataFormatError as e:
                    rows.append((rel, "invalid", str(e)))
                except OSError as e:
                    rows.append((rel, "invalid", f"{path}: cannot be read ({e})"))
                else:
                    rows.append((rel, "ok", ""))
    return rows
