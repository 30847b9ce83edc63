"""The robot set: PAMELA's pedestrian + robot recordings as 2.5 Hz 8+12 windows.

Each ``S<k>/run<r>/traj.txt`` has a header (``# ids = N``, ``# Robot id = R``, R = -1 for
no robot; other ``#`` lines are comments) and rows ``id frame x y z`` in metres at 12.5 fps.
The robot's track becomes a graph node with ``scored=False``: models see it, metrics never
count it. A window needs ``min_agents`` *scored* agents present in all 20 frames, so leaving
the robot out of the graph (``include_robot=False``) keeps exactly the same windows and the
comparison with and without it is paired. Nodes are in ascending id order (the robot in its
id's place), as ``Window`` requires; ``Window.start_frame`` is the 12.5 fps frame number.
"""

from __future__ import annotations

import os
import re
from collections.abc import Sequence
from dataclasses import dataclass, replace
from pathlib import Path
from typing import Literal

import numpy as np

from trajbench.datasets.errors import DataFormatError
from trajbench.datasets.fetch import unlisted
from trajbench.datasets.parse import (
    BLANK,
    FIELD_SEP,
    INT_MAX,
    INT_MIN,
    check_numbers,
    check_values,
    decode,
)
from trajbench.datasets.resample import (
    DEFAULT_MAX_GAP,
    Segment,
    WindowCounts,
    decimate,
    grid_windows,
    interpolate,
    stack,
)
from trajbench.datasets.window import DT, SEQ_LEN, Window

SCENARIOS = ("S1", "S2", "S3", "S4")
FPS = 12.5
_COLUMNS = ("id", "frame", "x", "y", "z")
Method = Literal["decimate", "interpolate"]
_HEADER = {
    "ids": re.compile(r"#\s*ids\s*=\s*(\S+)\s*$"),
    "robot": re.compile(r"#\s*robot\s+id\s*=\s*(\S+)\s*$", re.IGNORECASE),
}


@dataclass(frozen=True)
class PamelaTraj:
    """One parsed ``traj.txt``: rows sorted by (id, frame); ``robot_id`` None for no robot."""

    path: str
    num_ids: int
    robot_id: int | None
    ids: np.ndarray  # (N,) int64
    frames: np.ndarray  # (N,) int64
    xy: np.ndarray  # (N, 2) float64

    def tracks(self) -> list[tuple[int, np.ndarray, np.ndarray]]:
        """(id, frames, xy) per agent, ascending id."""
        cuts = np.flatnonzero(np.diff(self.ids)) + 1
        return [
            (int(i[0]), f, p)
            for i, f, p in zip(
                np.split(self.ids, cuts),
                np.split(self.frames, cuts),
                np.split(self.xy, cuts),
                strict=True,
            )
        ]


def _header_int(path: str, line: int, text: str, key: str) -> int:
    value = _HEADER[key].match(text).group(1)  # type: ignore[union-attr]
    # int() would also take "1_0" and full-width digits
    if not re.fullmatch(r"[+-]?[0-9]{1,10}", value) or not INT_MIN <= int(value) <= INT_MAX:
        raise DataFormatError(
            path, line, f"header value {value!r} is not an integer", "an integer (ASCII digits)"
        )
    return int(value)


def read_traj(path: str | os.PathLike) -> PamelaTraj:
    """Parse one PAMELA file; any malformed header or row raises ``DataFormatError``."""
    path = str(path)
    header: dict[str, tuple[int, int]] = {}  # key -> (value, line)
    rows, lines = [], []
    with open(path, "rb") as f:
        text_all = decode(f.read(), path)  # UTF-8 (a BOM is fine), else names path:line
    for n, raw in enumerate(text_all.split("\n"), start=1):
        text = raw.strip(BLANK)
        if not text:
            continue
        if text.startswith("#"):
            for key, pattern in _HEADER.items():
                if pattern.match(text):
                    if key in header:
                        raise DataFormatError(
                            path,
                            n,
                            f"second '{key}' header line",
                            "one '# ids = N' and one '# Robot id = R'",
                        )
                    header[key] = (_header_int(path, n, text, key), n)
            continue
        rows.append(FIELD_SEP.split(text))
        lines.append(n)
    for key, example in (("ids", "# ids = N"), ("robot", "# Robot id = R")):
        if key not in header:
            raise DataFormatError(
                path,
                None,
                f"no '{example}' header line",
                "a header with '# ids = N' and '# Robot id = R' (-1: none)",
            )
    if not rows:
        raise DataFormatError(path, None, "no data rows", "rows 'id frame x y z'")
    table, line_no = numeric_rows(path, rows, lines, _COLUMNS), np.array(lines)
    check_values(table, rows, line_no, path, _COLUMNS, ints=(0, 1), coords=(2, 3, 4))
    data = table[:, :4]
    order = np.lexsort((data[:, 1], data[:, 0]))
    data, line_no = data[order], line_no[order]
    ids, frames = data[:, 0].astype(np.int64), data[:, 1].astype(np.int64)
    dup = np.flatnonzero((np.diff(ids) == 0) & (np.diff(frames) == 0))
    if dup.size:
        i = dup[0] + 1
        raise DataFormatError(
            path,
            int(line_no[i]),
            f"agent {ids[i]} has a second row for frame {frames[i]}",
            "one row per (id, frame)",
        )
    return _checked(path, header, ids, frames, data[:, 2:4])


def numeric_rows(
    path: str, fields: list[list[str]], line_no: list[int], names: Sequence[str]
) -> np.ndarray:
    """(N, len(names)) float64 from split rows; the first bad value raises with its line.

    Shared with ``robot_log``: one vectorised conversion, a row-by-row scan only on failure.
    """
    for parts, n in zip(fields, line_no, strict=True):
        if len(parts) != len(names):
            raise DataFormatError(
                path, n, f"{len(parts)} fields", f"{len(names)} fields {' '.join(names)}"
            )
    check_numbers(fields, line_no, path, names)
    try:
        data = np.array(fields, dtype=np.float64).reshape(len(fields), len(names))
        if np.isfinite(data).all():
            return data
    except ValueError:
        pass
    for parts, n in zip(fields, line_no, strict=True):
        for name, value in zip(names, parts, strict=True):
            try:
                ok = bool(np.isfinite(float(value)))
            except ValueError:
                ok = False
            if not ok:
                raise DataFormatError(path, n, f"{name} = {value!r}", f"a finite number for {name}")
    return np.array([[float(v) for v in parts] for parts in fields]).reshape(-1, len(names))


def _checked(
    path: str,
    header: dict[str, tuple[int, int]],
    ids: np.ndarray,
    frames: np.ndarray,
    xy: np.ndarray,
) -> PamelaTraj:
    (num_ids, ids_line), (robot, robot_line) = header["ids"], header["robot"]
    distinct = np.unique(ids)
    if num_ids != len(distinct):
        raise DataFormatError(
            path,
            ids_line,
            f"header says {num_ids} ids, data has {len(distinct)}",
            "'# ids = N' to match the distinct ids",
        )
    if robot != -1 and robot not in distinct:
        raise DataFormatError(
            path,
            robot_line,
            f"robot id {robot} has no rows",
            "-1 (no robot) or an id present in the data",
        )
    return PamelaTraj(path, num_ids, None if robot == -1 else robot, ids, frames, xy)


def traj_windows(
    traj: PamelaTraj,
    *,
    include_robot: bool = True,
    method: Method = "decimate",
    max_gap: float = DEFAULT_MAX_GAP,
    min_agents: int = 2,
    stride: int = 1,
    fps: float = FPS,
) -> tuple[list[Window], WindowCounts]:
    """Windows of one parsed file (see the module docstring for the rules)."""
    step = fps * DT
    if method == "decimate" and abs(step - round(step)) > 1e-9:
        raise ValueError(f"decimation needs fps a multiple of {1 / DT} Hz, got {fps}")
    origin, last = int(traj.frames.min()), int(traj.frames.max())
    segments: list[Segment] = []
    for agent, frames, xy in traj.tracks():
        if agent == traj.robot_id and not include_robot:
            continue
        if method == "decimate":
            segments += decimate(agent, frames, xy, step=round(step), origin=origin)
        elif method == "interpolate":
            segments += interpolate(agent, frames / fps, xy, t0=origin / fps, max_gap=max_gap)
        else:
            raise ValueError(f"unknown method {method!r}; expected 'decimate' or 'interpolate'")
    num_steps = int((last - origin) // step) + 1
    unscored = () if traj.robot_id is None else (traj.robot_id,)
    windows: list[Window] = []
    counts = WindowCounts()
    aligned_starts = 0
    # one dense grid per stretch with data: memory follows the data, not the largest
    # frame number (a frame of 1e9 would otherwise allocate a grid of 2e8 steps)
    for a, b in _blocks(segments, num_steps, stride):
        block = [
            replace(seg, start=seg.start - a) for seg in segments if a <= max(seg.start, 0) < b
        ]
        w, c = grid_windows(
            stack(block, origin + step * np.arange(a, b)),
            source=traj.path,
            unscored_ids=unscored,
            min_scored=min_agents,
            stride=stride,
        )
        windows += w
        counts += c
        aligned_starts += -(-max(b - a - SEQ_LEN + 1, 0) // stride)
    # the window starts between stretches meet no agent: too few agents, as one grid says
    skipped = -(-max(num_steps - SEQ_LEN + 1, 0) // stride) - aligned_starts
    return windows, replace(counts, windows_too_few_agents=counts.windows_too_few_agents + skipped)


def _blocks(segments: Sequence[Segment], num_steps: int, stride: int) -> list[tuple[int, int]]:
    """Grid index ranges [a, b) covering every segment, split where no agent is present
    for more than a window plus a stride (no window can reach across), each ``a`` a
    multiple of ``stride`` so window starts stay where one grid would put them."""
    spans = sorted((max(s.start, 0), min(s.start + len(s.xy), num_steps)) for s in segments)
    blocks: list[list[int]] = []
    for lo, hi in spans:
        if blocks and lo < blocks[-1][1] + SEQ_LEN + stride:
            blocks[-1][1] = max(blocks[-1][1], hi)
        else:
            blocks.append([lo - lo % stride, hi])
    return [(a, b) for a, b in blocks if b > a]


@dataclass(frozen=True)
class PamelaSet:
    """Windows and counts per sub-scene ("S2/run3"), in scenario then run order."""

    windows: dict[str, list[Window]]
    counts: dict[str, WindowCounts]
    robot_ids: dict[str, int | None]

    def scenarios(self) -> list[str]:
        return list(dict.fromkeys(name.split("/")[0] for name in self.windows))

    def scenario_windows(self, scenario: str) -> list[Window]:
        return [
            w for name, ws in self.windows.items() if name.startswith(f"{scenario}/") for w in ws
        ]

    def scenario_counts(self, scenario: str) -> WindowCounts:
        return WindowCounts.total(
            c for name, c in self.counts.items() if name.startswith(f"{scenario}/")
        )


def _runs(root: Path, scenario: str) -> list[Path]:
    folder = root / scenario
    runs = sorted(folder.glob("run*"), key=lambda p: (len(p.name), p.name))
    if not runs:
        raise FileNotFoundError(f"no {scenario}/run*/traj.txt under {root}")
    for run in runs:
        if not (run / "traj.txt").is_file():  # never skipped: a run is data or an error
            raise ValueError(f"{run} has no regular traj.txt; expected {scenario}/run<r>/traj.txt")
    # a manifest data root holds exactly the manifest's runs: a copied run9 is an error
    extra = unlisted(folder, f"pamela/{scenario}", [f"{r.name}/traj.txt" for r in runs])
    if extra:
        raise ValueError(
            f"{folder} holds {', '.join(extra)}, not in the data manifest; expected only the "
            "manifest's runs (`trajbench data verify` lists extra files); move them out"
        )
    return runs


def pamela_files(root: str | os.PathLike, scenarios: Sequence[str] = SCENARIOS) -> list[Path]:
    """The ``traj.txt`` files ``load_pamela`` reads, in its order (for provenance)."""
    return [run / "traj.txt" for s in scenarios for run in _runs(Path(root), s)]


def load_pamela(
    root: str | os.PathLike,
    *,
    scenarios: Sequence[str] = SCENARIOS,
    include_robot: bool = True,
    method: Method = "decimate",
    max_gap: float = DEFAULT_MAX_GAP,
    min_agents: int = 2,
    stride: int = 1,
) -> PamelaSet:
    """Every run of ``scenarios`` under ``root`` (the ``pamela/`` folder) as windows.

    ``method="decimate"`` keeps every 5th frame and splits a track at any missing one;
    ``"interpolate"`` treats frame / 12.5 as timestamps and bridges gaps up to ``max_gap``
    seconds. PAMELA's tracks have no gaps, so the two give the same windows.
    """
    root = Path(root)
    windows, counts, robots = {}, {}, {}
    for scenario in scenarios:
        for run in _runs(root, scenario):
            name = f"{scenario}/{run.name}"
            traj = read_traj(run / "traj.txt")
            # windows name their file as ETH/UCY's do: relative to the data root
            rel = Path(root.name) / scenario / run.name / "traj.txt"
            shown = replace(traj, path=rel.as_posix())
            windows[name], counts[name] = traj_windows(
                shown,
                include_robot=include_robot,
                method=method,
                max_gap=max_gap,
                min_agents=min_agents,
                stride=stride,
            )
            robots[name] = traj.robot_id
    return PamelaSet(windows, counts, robots)
