"""Raw-file parsing: exact round trips, and every class of bad input named by file and line."""

from __future__ import annotations

import math

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from trajbench.datasets.errors import DataFormatError
from trajbench.datasets.parse import read_trajectory_file

# positions beyond ±MAX_COORD (1e6 m) are rejected: float32 distances would overflow
finite = st.floats(-1e6, 1e6, allow_nan=False, allow_infinity=False, width=64)
key = st.tuples(st.integers(0, 10**6), st.integers(0, 10**4))


@st.composite
def tables(draw) -> np.ndarray:
    keys = draw(st.lists(key, min_size=1, max_size=30, unique=True))
    xy = draw(st.lists(st.tuples(finite, finite), min_size=len(keys), max_size=len(keys)))
    return np.array(
        [[f, i, x, y] for (f, i), (x, y) in zip(keys, xy, strict=True)], dtype=np.float64
    )


def render(table: np.ndarray, sep: str, comments: list[int] = ()) -> list[str]:
    lines = [
        sep.join([f"{r[0]:g}", f"{r[1]:g}", repr(float(r[2])), repr(float(r[3]))]) for r in table
    ]
    for at in sorted(comments, reverse=True):
        lines.insert(min(at, len(lines)), "# a comment")
    return lines


def write(tmp_path_factory, lines: list[str]):
    path = tmp_path_factory.mktemp("parse") / "scene.txt"
    path.write_text("\n".join(lines) + "\n")
    return path


@settings(max_examples=60, deadline=None)
@given(
    table=tables(),
    sep=st.sampled_from(["\t", " ", "  ", " \t"]),
    comments=st.lists(st.integers(0, 40), max_size=3),
)
def test_round_trip(tmp_path_factory, table, sep, comments):
    path = write(tmp_path_factory, render(table, sep, comments))
    np.testing.assert_array_equal(read_trajectory_file(path), table)


def corrupt(fields: list[str], kind: str, earlier: list[str] | None) -> str:
    if kind == "too_few":
        return "\t".join(fields[:3])
    if kind == "too_many":
        return "\t".join([*fields, "1.0"])
    if kind == "non_numeric":
        return "\t".join([fields[0], fields[1], "abc", fields[3]])
    if kind in ("nan", "inf", "-inf"):
        return "\t".join([fields[0], fields[1], fields[2], kind])
    if kind == "comma":
        return ",".join(fields)
    if kind == "duplicate":
        return "\t".join([*earlier[:2], fields[2], fields[3]])
    raise AssertionError(kind)


KINDS = ["too_few", "too_many", "non_numeric", "nan", "inf", "-inf", "comma", "duplicate"]


@settings(max_examples=80, deadline=None)
@given(table=tables(), kind=st.sampled_from(KINDS), data=st.data())
def test_every_bad_line_is_named(tmp_path_factory, table, kind, data):
    lines = render(table, "\t", comments=[0])  # line 1 is a comment
    data_lines = list(range(1, len(lines)))
    if kind == "duplicate":
        if len(data_lines) < 2:
            return
        bad = data.draw(st.sampled_from(data_lines[1:]))
        first = data.draw(st.sampled_from([i for i in data_lines if i < bad]))
        earlier = lines[first].split("\t")
    else:
        bad, first, earlier = data.draw(st.sampled_from(data_lines)), None, None
    lines[bad] = corrupt(lines[bad].split("\t"), kind, earlier)
    path = write(tmp_path_factory, lines)
    with pytest.raises(DataFormatError) as info:
        read_trajectory_file(path)
    err = info.value
    assert err.path == str(path) and err.line == bad + 1
    assert str(err).startswith(f"{path}:{bad + 1}: ") and "; expected " in str(err)
    if kind == "duplicate":
        assert f"line {first + 1}" in str(err)


@pytest.mark.parametrize(
    "text, line, words",
    [
        ("1\t2\t3.0\n", 1, ["3 columns", "4 tab- or space-separated"]),
        ("1\t2\t3\t4\n\n1\t2\t3\t4\t5\n", 3, ["5 columns"]),
        ("1\t2\tx1\t4\n", 1, ["x = 'x1' is not a plain number"]),
        ("1\t2\t3\tNaN\n", 1, ["y = 'NaN' is not a plain number"]),
        ("1\t2\tinf\t4\n", 1, ["x = 'inf' is not a plain number"]),
        ("1\t2\t1e999\t4\n", 1, ["x is '1e999'", "finite"]),
        (
            "# h\n10\t1\t0\t0\n10\t2\t0\t0\n10\t1\t5\t5\n",
            4,
            ["duplicate (frame 10, id 1)", "line 2"],
        ),
        ("10\t1.5\t0\t0\n", 1, ["id is '1.5'", "whole number"]),
    ],
)
def test_messages(tmp_path, text, line, words):
    path = tmp_path / "bad.txt"
    path.write_text(text)
    with pytest.raises(DataFormatError, match=rf"^{path}:{line}: ") as info:
        read_trajectory_file(path)
    for w in words:
        assert w in str(info.value)


@pytest.mark.parametrize("text", ["", "\n\n", "# only\n# comments\n"])
def test_empty_file(tmp_path, text):
    path = tmp_path / "empty.txt"
    path.write_text(text)
    with pytest.raises(DataFormatError, match="no data rows") as info:
        read_trajectory_file(path)
    assert str(info.value).startswith(f"{path}: ") and info.value.line is None


def test_not_text(tmp_path):
    path = tmp_path / "bin.txt"
    path.write_bytes(b"1\t2\t3\t4\n\xff\xfe\n")
    with pytest.raises(DataFormatError, match=rf"^{path}:2: .*UTF-8"):
        read_trajectory_file(path)


def test_error_is_a_value_error_and_pickles():
    import pickle

    err = pickle.loads(pickle.dumps(DataFormatError("f.txt", 3, "bad", "good")))
    assert isinstance(err, ValueError) and (err.path, err.line) == ("f.txt", 3)
    assert str(err) == "f.txt:3: bad; expected good"


def test_crlf_and_mixed_separators(tmp_path):
    path = tmp_path / "crlf.txt"
    path.write_bytes(b"780\t1.0\t8.46\t3.59\r\n790 1.0  9.57\t3.79\r\n")
    out = read_trajectory_file(path)
    assert out.shape == (2, 4) and out.dtype == np.float64 and math.isclose(out[1, 2], 9.57)
