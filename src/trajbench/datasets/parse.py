"""Read raw trajectory files strictly: every problem is reported with its file and line.

Upstream's reader (``float()`` per field, ``np.asarray``) crashes or mis-shapes on bad
input; here nothing is silently dropped. Conversion and checks are vectorised, and only
the error path goes back to per-line work to name the exact line.
"""

from __future__ import annotations

import codecs
import os
import re
from collections.abc import Sequence
from pathlib import Path

import numpy as np

from trajbench.datasets.errors import DataFormatError

ETH_UCY_COLUMNS = ("frame", "id", "x", "y")
# A plain decimal or scientific number, ASCII only: float() would also take "1_0.5",
# full-width digits, "nan", "inf" and surrounding Unicode spaces (issue 16).
NUMBER = r"[+-]?(?:[0-9]+(?:\.[0-9]*)?|\.[0-9]+)(?:[eE][+-]?[0-9]+)?"
_NUMBER = re.compile(NUMBER)
# Fields joined by newlines, which no field can hold (a tab- or comma-separated field may
# hold a space, which a space join would pass as two numbers).
_NUMBERS = re.compile(rf"{NUMBER}(?:\n{NUMBER})*")
FIELD_SEP = re.compile(r"[ \t]+")
# A dataset's ``delimiter`` (datasets.description); "whitespace" is the reader ETH/UCY has
# always had, so its windows and cache entries stay what they were.
SEPARATORS = {
    "whitespace": FIELD_SEP,
    "tab": re.compile(r" *\t *"),
    "space": re.compile(r" +"),
    "comma": re.compile(r"[ \t]*,[ \t]*"),
}
_LAYOUT_SEP = {"whitespace": "tab- or space-separated", "tab": "tab-separated",
               "space": "space-separated", "comma": "comma-separated"}  # fmt: skip
BLANK = " \t\r"  # what strip() may remove: not str.strip's Unicode spaces
# Frames and ids are stored as integers: whole numbers within int32.
INT_MIN, INT_MAX = -(2**31), 2**31 - 1
# Positions are metres (the recordings span < 100 m); beyond this a float32 squared
# distance overflows or has no precision left, and an ADE of inf would come out.
MAX_COORD = 1e6


def decode(data: bytes, source: str | os.PathLike) -> str:
    """UTF-8 text of a file's bytes (a leading BOM dropped), or a DataFormatError naming
    the first bad line."""
    if data.startswith(codecs.BOM_UTF8):
        data = data[len(codecs.BOM_UTF8) :]
    try:
        return data.decode("utf-8")
    except UnicodeDecodeError as e:
        line = data[: e.start].count(b"\n") + 1
        raise DataFormatError(
            source, line, f"byte 0x{data[e.start]:02x} is not UTF-8 text", "a plain text file"
        ) from None


def split_line(raw: str, sep: re.Pattern = FIELD_SEP) -> list[str] | None:
    """The fields of one line (tabs or spaces), or None for a blank or ``#`` line."""
    stripped = raw.strip(BLANK)
    if not stripped or stripped.startswith("#"):
        return None
    return sep.split(stripped)


def check_numbers(
    rows: Sequence[Sequence[str]],
    lines: Sequence[int],
    source: str | os.PathLike,
    columns: Sequence[str],
) -> None:
    """Every field a plain number (``NUMBER``); the first other one raises with its line."""
    for fields, number in zip(rows, lines, strict=True):
        if _NUMBERS.fullmatch("\n".join(fields)):
            continue
        for c, token in enumerate(fields):
            if not _NUMBER.fullmatch(token):
                raise DataFormatError(
                    source,
                    int(number),
                    f"{columns[c]} = {token[:40]!r} is not a plain number",
                    f"a decimal or scientific number (ASCII digits, e.g. -1.5e3) in column "
                    f"{c + 1} ({columns[c]})",
                )


def check_values(
    table: np.ndarray,
    rows: Sequence[Sequence[str]],
    lines: np.ndarray,
    source: str | os.PathLike,
    columns: Sequence[str],
    *,
    ints: Sequence[int] = (),
    coords: Sequence[int] = (),
) -> None:
    """Reject, with the line, the first value that is not finite, an integer column
    (frame, id) that is not a whole number in int32, or a coordinate beyond
    ``MAX_COORD`` (what float32 distances can carry)."""
    bad = ~np.isfinite(table)
    expected = {c: f"a finite number (no NaN or inf) in column {c + 1} ({columns[c]})"
                for c in range(len(columns))}  # fmt: skip
    with np.errstate(invalid="ignore"):
        for c in ints:
            col = table[:, c]
            wrong = (col != np.round(col)) | (col < INT_MIN) | (col > INT_MAX)
            bad[:, c] |= wrong
            expected[c] = f"a whole number in [{INT_MIN}, {INT_MAX}] for {columns[c]}"
        for c in coords:
            bad[:, c] |= ~(np.abs(table[:, c]) <= MAX_COORD)
            expected[c] = f"a finite {columns[c]} within ±{MAX_COORD:g} (metres)"
    if bad.any():
        r, c = np.argwhere(bad)[0]  # row-major: the first line, then its first column
        raise DataFormatError(
            source, int(lines[r]), f"{columns[c]} is {rows[r][c][:40]!r}", expected[int(c)]
        )


def parse_table(
    text: str,
    source: str | os.PathLike,
    columns: Sequence[str],
    *,
    ints: Sequence[int] = (),
    coords: Sequence[int] = (),
    delimiter: str = "whitespace",
) -> tuple[np.ndarray, np.ndarray]:
    """Numeric table (n, len(columns)) float64 and the 1-based line number of each row.

    Fields are separated by tabs or spaces; blank lines and lines starting with ``#``
    carry no data and are skipped. Rejects wrong column counts, fields that are not
    plain numbers, NaN/inf, and (``check_values``) bad integer and coordinate columns.
    """
    ncol = len(columns)
    sep = SEPARATORS[delimiter]
    layout = f"{ncol} {_LAYOUT_SEP[delimiter]} numbers ({' '.join(columns)})"
    rows: list[list[str]] = []
    line_numbers: list[int] = []
    for number, raw in enumerate(text.split("\n"), start=1):
        fields = split_line(raw, sep)
        if fields is None:
            continue
        if len(fields) != ncol:
            shown = raw.strip(BLANK)[:80]
            raise DataFormatError(source, number, f"{len(fields)} columns in {shown!r}", layout)
        rows.append(fields)
        line_numbers.append(number)
    if not rows:
        raise DataFormatError(source, None, "no data rows (empty or only comments)", layout)
    lines = np.asarray(line_numbers, dtype=np.int64)
    check_numbers(rows, lines, source, columns)
    table = np.array(rows, dtype=np.float64)
    check_values(table, rows, lines, source, columns, ints=ints, coords=coords)
    return table, lines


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


def parse_trajectory(
    data: bytes | str, source: str | os.PathLike, delimiter: str = "whitespace"
) -> np.ndarray:
    """``frame id x y`` rows of one ETH/UCY file as (n, 4) float64, in file order."""
    text = decode(data, source) if isinstance(data, bytes) else data
    table, lines = parse_table(
        text, source, ETH_UCY_COLUMNS, ints=(0, 1), coords=(2, 3), delimiter=delimiter
    )
    check_unique_keys(table, lines, source, frame_col=0, id_col=1)
    return table


def read_trajectory_file(path: str | os.PathLike, delimiter: str = "whitespace") -> np.ndarray:
    """Read one ETH/UCY trajectory file: (n, 4) float64 ``[frame, id, x, y]``."""
    path = Path(path)
    return parse_trajectory(path.read_bytes(), path, delimiter)
