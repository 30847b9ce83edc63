"""Fuzzing the ETH/UCY and PAMELA parsers (issue 16).

Files are drawn as valid tables in varied formatting, then mutated (characters, tokens,
bytes). Each parse must equal an independent reference reading, or raise a
``DataFormatError`` naming the file and a line the reference also rejects; never another
exception.
"""

from __future__ import annotations

import math
import re

import numpy as np
import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from trajbench.datasets.errors import DataFormatError
from trajbench.datasets.pamela import read_traj
from trajbench.datasets.parse import read_trajectory_file

BOM = b"\xef\xbb\xbf"
# written apart from parse.NUMBER on purpose: ASCII digits, optional sign, point, exponent
REF_NUMBER = re.compile(r"[+-]?(\d+\.?\d*|\.\d+)([eE][+-]?\d+)?", re.ASCII)
INT32 = 2**31
LIMIT = 1e6
ODD_CHARS = list("0123456789.eE+-_ \t#na\r\n") + ["\xa0", "\uff11", "\u2028", "\x00", "\ufeff"]
ODD_TOKENS = ["1e39", "1e20", "30.5", "nan", "inf", "1_0", "-0", "1e999", "4294967296", "+.5",
              "5.", "1e", ".", "\uff15", "0x10", "1,5"]  # fmt: skip
SETTINGS = settings(
    max_examples=150, deadline=None, suppress_health_check=[HealthCheck.function_scoped_fixture]
)


def _fmt(value: float, style: int) -> str:
    return [repr(float(value)), f"{value:g}", f"{value:.3e}", f"+{value}" if value >= 0 else
            repr(float(value)), f"{value:.6f}"][style]  # fmt: skip


@st.composite
def rows(draw, ncol: int, int_cols: tuple[int, ...]) -> list[list[str]]:
    n = draw(st.integers(1, 8))
    out = []
    for r in range(n):
        row = []
        for c in range(ncol):
            if c in int_cols:
                row.append(str(draw(st.integers(0, 40)) if c else r * 10))
            else:
                v = draw(st.floats(-50, 50, allow_nan=False))
                row.append(_fmt(v, draw(st.integers(0, 4))))
        out.append(row)
    return out


@st.composite
def mutated(draw, lines: list[str]) -> bytes:
    sep = draw(st.sampled_from(["\n", "\r\n"]))
    text = sep.join(lines) + sep
    for _ in range(draw(st.integers(0, 3))):
        kind = draw(st.sampled_from(["char", "insert", "delete", "token"]))
        at = draw(st.integers(0, max(len(text) - 1, 0)))
        if kind == "char" and text:
            text = text[:at] + draw(st.sampled_from(ODD_CHARS)) + text[at + 1 :]
        elif kind == "insert":
            text = text[:at] + draw(st.sampled_from(ODD_CHARS)) + text[at:]
        elif kind == "delete":
            text = text[:at] + text[at + 1 :]
        else:
            tokens = re.split(r"([ \t\n]+)", text)
            i = draw(st.integers(0, len(tokens) - 1))
            tokens[i] = draw(st.sampled_from(ODD_TOKENS)) if tokens[i].strip() else tokens[i]
            text = "".join(tokens)
    data = text.encode("utf-8")
    if draw(st.booleans()):
        data = BOM + data
    if draw(st.integers(0, 9)) == 0:
        at = draw(st.integers(0, len(data)))
        data = data[:at] + draw(st.sampled_from([b"\xff", b"\xe9", b"\xc3"])) + data[at:]
    return data


# ------------------------------------------------------------------------- reference


def ref_lines(data: bytes) -> tuple[list[tuple[int, str]], int | None]:
    """(line number, text) of each line, or the first line that is not UTF-8."""
    if data.startswith(BOM):
        data = data[3:]
    try:
        text = data.decode("utf-8")
    except UnicodeDecodeError as e:
        return [], data[: e.start].count(b"\n") + 1
    return list(enumerate(text.split("\n"), start=1)), None


def ref_row(fields: list[str], ncol: int, int_cols, coord_cols) -> list[float] | None:
    if len(fields) != ncol or not all(REF_NUMBER.fullmatch(t) for t in fields):
        return None
    vals = [float(t) for t in fields]
    if not all(math.isfinite(v) for v in vals):
        return None
    if any(vals[c] != int(vals[c]) or not -INT32 <= vals[c] < INT32 for c in int_cols):
        return None
    if any(abs(vals[c]) > LIMIT for c in coord_cols):
        return None
    return vals


def ref_table(lines, ncol, int_cols, coord_cols, skip=lambda s: False):
    """(rows, line numbers, bad lines) of the data lines."""
    table, numbers, bad = [], [], set()
    for n, raw in lines:
        s = raw.strip(" \t\r")
        if not s or s.startswith("#") or skip(s):
            continue
        vals = ref_row(re.split(r"[ \t]+", s), ncol, int_cols, coord_cols)
        if vals is None:
            bad.add(n)
        else:
            table.append(vals)
            numbers.append(n)
    return table, numbers, bad


def duplicate_lines(table, numbers, key) -> set[int]:
    seen, dup = set(), set()
    for vals, n in zip(table, numbers, strict=True):
        k = key(vals)
        if k in seen:
            dup.add(n)
        seen.add(k)
    return dup


# ------------------------------------------------------------------------- ETH/UCY


@SETTINGS
@given(base=rows(4, (0, 1)), data=st.data())
def test_eth_ucy_parser_equals_the_reference_or_names_a_bad_line(tmp_path, base, data) -> None:
    raw = data.draw(mutated(["\t".join(r) for r in base]))
    path = tmp_path / "fuzz.txt"
    path.write_bytes(raw)
    lines, not_utf8 = ref_lines(raw)
    table, numbers, bad = ref_table(lines, 4, (0, 1), (2, 3))
    if not bad and not_utf8 is None:
        bad = duplicate_lines(table, numbers, lambda v: (v[0], v[1]))
    try:
        got = read_trajectory_file(path)
    except DataFormatError as e:
        assert e.path == str(path) and str(e).startswith(str(path))
        if not_utf8 is not None:
            assert e.line == not_utf8
        elif not table and not bad:
            assert e.line is None  # no data rows
        else:
            assert e.line in bad, (e, sorted(bad))
        return
    assert not_utf8 is None and not bad and table, "the parser accepted what the reference rejects"
    np.testing.assert_array_equal(got, np.array(table, dtype=np.float64))


# ------------------------------------------------------------------------- PAMELA

HEADER = re.compile(r"#\s*(ids|robot\s+id)\s*=\s*(\S+)\s*$", re.IGNORECASE)


@SETTINGS
@given(base=rows(5, (0, 1)), robot=st.integers(-1, 3), data=st.data())
def test_pamela_parser_equals_the_reference_or_raises_with_the_file(
    tmp_path, base, robot, data
) -> None:
    for r, row in enumerate(base):  # id, frame: frames per id distinct, like the recordings
        row[0], row[1] = str(r % 3), str(r)
    ids = len({row[0] for row in base})
    raw = data.draw(mutated([f"# ids = {ids}", f"# Robot id = {robot}", *map(" ".join, base)]))
    path = tmp_path / "traj.txt"
    path.write_bytes(raw)
    lines, not_utf8 = ref_lines(raw)
    table, numbers, bad = ref_table(lines, 5, (0, 1), (2, 3, 4))
    headers = {}
    header_ok = True
    for _, text in lines:
        m = HEADER.match(text.strip(" \t\r"))
        if m:
            key = m.group(1).lower().split()[0]
            value = m.group(2)
            ok = re.fullmatch(r"[+-]?[0-9]{1,10}", value) and -INT32 <= int(value) < INT32
            header_ok &= bool(ok) and key not in headers
            headers[key] = int(value) if ok else None
    if header_ok and set(headers) == {"ids", "robot"} and table and not bad:
        bad |= duplicate_lines(table, numbers, lambda v: (v[0], v[1]))
        distinct = {v[0] for v in table}
        header_ok = headers["ids"] == len(distinct) and (
            headers["robot"] == -1 or headers["robot"] in distinct
        )
    expect_ok = not_utf8 is None and header_ok and set(headers) == {"ids", "robot"}
    expect_ok = expect_ok and bool(table) and not bad
    try:
        got = read_traj(path)
    except DataFormatError as e:
        assert e.path == str(path) and str(e).startswith(str(path))
        assert e.line is None or 1 <= e.line <= len(lines) or e.line == not_utf8
        assert not expect_ok, f"the reference reads it, the parser says {e}"
        return
    assert expect_ok, "the parser accepted what the reference rejects"
    order = sorted(range(len(table)), key=lambda i: (table[i][0], table[i][1]))
    want = np.array([table[i] for i in order], dtype=np.float64)
    np.testing.assert_array_equal(got.ids, want[:, 0].astype(np.int64))
    np.testing.assert_array_equal(got.frames, want[:, 1].astype(np.int64))
    np.testing.assert_array_equal(got.xy, want[:, 2:4])


@pytest.mark.parametrize("data", [b"", BOM, b"\n\n", b"#\n", b"\xff\xfe"])
def test_degenerate_files(tmp_path, data: bytes) -> None:
    path = tmp_path / "x.txt"
    path.write_bytes(data)
    for reader in (read_trajectory_file, read_traj):
        with pytest.raises(DataFormatError) as info:
            reader(path)
        assert str(info.value).startswith(str(path))
