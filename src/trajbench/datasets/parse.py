"""Read raw trajectory files strictly: every problem is reported with its file and line.

Upstream's reader (``float()`` per field, ``np.asarray``) crashes or mis-shapes on bad
input; here nothing is silently dropped. Conversion and checks are vectorised, and only
the error path goes back to per-line work to name the exact line.
"""

from __future__ import annotations

import os
from collections.abc import Sequence
from pathlib import Path

import numpy as np

from trajbench.datasets.errors import DataFormatError

ETH_UCY_COLUMNS = ("frame", "id", "x", "y")


def decode(data: bytes, source: str | os.PathLike) -> str:
    """UTF-8 text of a file's bytes, or a DataFormatError naming the first bad line."""
    try:
        return data.decode("utf-8")
    except UnicodeDecodeError as e:
        line = data[: e.start].count(b"\n") + 1
        raise DataFormatError(
            source, line, f"byte 0x{data[e.start]:02x} is not UTF-8 text", "a plain text file"
        ) from None


def parse_table(
    text: str, source: str | os.PathLike, columns: Sequence[str]
) -> tuple[np.ndarray, np.ndarray]:
    """Numeric table (n, len(columns)) float64 and the 1-based line number of each row.

    Fields are separated by tabs or spaces; blank lines and lines starting with ``#``
    carry no data and are skipped. Rejects wrong column counts, non-numeric fields,
    NaN/inf and a file without data rows.
    """
    ncol = len(columns)
    layout = f"{ncol} tab- or space-separated numbers ({' '.join(columns)})"
    rows: list[list[str]] = []
    line_numbers: list[int] = []
    for number, raw in enumerate(text.split("\n"), start=1):
        stripped = raw.strip()
        if not stripped or stripped.startswith("#"):
            continue
        fields = stripped.split()
        if len(fields) != ncol:
            raise DataFormatError(
                source, number, f"{len(fields)} columns in {stripped[:80]!r}", layout
            )
        rows.append(fields)
        line_numbers.append(number)
    if not rows:
        raise DataFormatError(source, None, "no data rows (empty or only comments)", layout)
    lines = np.asarray(line_numbers, dtype=np.int64)
    try:
        table = np.array(rows, dtype=np.float64)
    except ValueError:
        _raise_first_non_numeric(rows, lines, source, columns)
        table = np.array([[float(t) for t in fields] for fields in rows], dtype=np.float64)
    bad = ~np.isfinite(table)
    if bad.any():
        r, c = np.argwhere(bad)[0]
        raise DataFormatError(
            source,
            int(lines[r]),
            f"{columns[c]} is {rows[r][c]!r}",
            f"a finite number (no NaN or inf) in column {c + 1} ({columns[c]})",
        )
    return table, lines


def _raise_first_non_numeric(
    rows: list[list[str]], lines: np.ndarray, source: str | os.PathLike, columns: Sequence[str]
) -> None:
    for r, fields in enumerate(rows):
        for c, token in enumerate(fields):
            try:
                float(token)
            except ValueError:
                raise DataFormatError(
                    source,
                    int(lines[r]),
                    f"non-numeric {columns[c]} field {token[:40]!r}",
                    f"a number in column {c + 1} ({columns[c]})",
                ) from None


def check_unique_keys(
    table: np.ndarray, lines: np.ndarray, source: str | os.PathLike, *, frame_col: int, id_col: int
) -> None:
    """Reject two rows for the same (frame, id), naming both lines."""
    frame, ident = table[:, frame_col], table[:, id_col]
    order = np.lexsort((lines, ident, frame))
    same = (frame[order][1:] == frame[order][:-1]) & (ident[order][1:] == ident[order][:-1])
    if not same.any():
        return
    pairs = np.flatnonzero(same)
    later = lines[order][pairs + 1]
    k = pairs[np.argmin(later)]
    first, second = int(lines[order][k]), int(lines[order][k + 1])
    row = order[k]
    raise DataFormatError(
        source,
        second,
        f"duplicate (frame {frame[row]:g}, id {ident[row]:g}), also at line {first}",
        "one row per (frame, id)",
    )


def check_whole_ids(
    table: np.ndarray, lines: np.ndarray, source: str | os.PathLike, *, id_col: int
) -> None:
    """Agent ids must be whole numbers: windows carry them as ints, never truncated."""
    ids = table[:, id_col]
    bad = np.flatnonzero(ids != np.round(ids))
    if bad.size:
        r = bad[0]
        raise DataFormatError(
            source, int(lines[r]), f"id {float(ids[r]):g} is not a whole number", "an integer id"
        )


def parse_trajectory(data: bytes | str, source: str | os.PathLike) -> np.ndarray:
    """``frame id x y`` rows of one ETH/UCY file as (n, 4) float64, in file order."""
    text = decode(data, source) if isinstance(data, bytes) else data
    table, lines = parse_table(text, source, ETH_UCY_COLUMNS)
    check_whole_ids(table, lines, source, id_col=1)
    check_unique_keys(table, lines, source, frame_col=0, id_col=1)
    return table


def read_trajectory_file(path: str | os.PathLike) -> np.ndarray:
    """Read one ETH/UCY trajectory file: (n, 4) float64 ``[frame, id, x, y]``."""
    path = Path(path)
    return parse_trajectory(path.read_bytes(), path)
