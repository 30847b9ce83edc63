"""Issue 16 items 5-6: values are checked as they will be used, numbers read strictly.

A value that overflows float32 (or its squared distances) is a parse error with its line,
not an inf ADE later; a frame or id that is not a whole number in int32 is an error; a
number must look like one (no "1_0.5", full-width digits or Unicode spaces); a UTF-8
BOM is accepted in both formats.
"""

from __future__ import annotations

import codecs
from pathlib import Path

import numpy as np
import pytest

from trajbench.datasets.errors import DataFormatError
from trajbench.datasets.pamela import read_traj
from trajbench.datasets.parse import read_trajectory_file

GOOD = ["780\t1\t8.46\t3.59", "790\t1\t8.48\t3.60", "790\t2\t1.0\t2.0"]
PAMELA_HEAD = "# ids = 2\n# Robot id = -1\n"
PAMELA_ROWS = ["1 0 0.5 0.5 0", "1 1 0.6 0.5 0", "2 0 1.0 1.0 0"]


def _eth(tmp_path: Path, bad: str, data: bytes | None = None) -> Path:
    path = tmp_path / "scene.txt"
    path.write_bytes(data if data is not None else "\n".join([*GOOD, bad]).encode() + b"\n")
    return path


@pytest.mark.parametrize(
    "bad, words",
    [
        ("800\t1\t1e39\t3.6", "x is '1e39'"),  # inf in float32
        ("800\t1\t8.5\t1e20", "y is '1e20'"),  # finite, but its squared distance is not
        ("30.5\t1\t8.5\t3.6", "frame is '30.5'"),
        ("800\t1e20\t8.5\t3.6", "id is '1e20'"),  # was INT64_MIN after the cast
        ("800\t1\t1_0.5\t3.6", "x = '1_0.5' is not a plain number"),
        ("800\t1\t\uff11\uff10\t3.6", "is not a plain number"),  # full-width digits
        ("800\t1\t\u00a08.5\t3.6", "is not a plain number"),  # a leading no-break space
        ("800\t1\tnan\t3.6", "is not a plain number"),
    ],
)
def test_eth_ucy_bad_values_name_their_line(tmp_path: Path, bad: str, words: str) -> None:
    path = _eth(tmp_path, bad)
    with pytest.raises(DataFormatError) as info:
        read_trajectory_file(path)
    assert info.value.line == 4 and words in str(info.value), str(info.value)
    assert str(info.value).startswith(f"{path}:4: ")


def test_a_utf8_bom_is_accepted_in_eth_ucy_files(tmp_path: Path) -> None:
    plain = read_trajectory_file(_eth(tmp_path, GOOD[0].replace("780", "800")))
    data = codecs.BOM_UTF8 + ("\n".join([*GOOD, GOOD[0].replace("780", "800")]) + "\n").encode()
    np.testing.assert_array_equal(read_trajectory_file(_eth(tmp_path, "", data)), plain)


def _pamela(tmp_path: Path, text: str, bom: bool = False) -> Path:
    path = tmp_path / "traj.txt"
    path.write_bytes((codecs.BOM_UTF8 if bom else b"") + text.encode())
    return path


@pytest.mark.parametrize(
    "bad, words",
    [
        ("2 1 1e39 1.0 0", "x is '1e39'"),
        ("2 1 1.0 1e20 0", "y is '1e20'"),
        ("2 1.5 1.0 1.0 0", "frame is '1.5'"),
        ("2 1e11 1.0 1.0 0", "frame is '1e11'"),  # beyond int32
        ("2 1 1_0.5 1.0 0", "is not a plain number"),
        ("2 1 \uff11 1.0 0", "is not a plain number"),
    ],
)
def test_pamela_bad_values_name_their_line(tmp_path: Path, bad: str, words: str) -> None:
    path = _pamela(tmp_path, PAMELA_HEAD + "\n".join([*PAMELA_ROWS, bad]) + "\n")
    with pytest.raises(DataFormatError) as info:
        read_traj(path)
    assert info.value.line == 6 and words in str(info.value), str(info.value)


def test_pamela_bom_is_accepted_and_bad_bytes_name_the_file(tmp_path: Path) -> None:
    text = PAMELA_HEAD + "\n".join(PAMELA_ROWS) + "\n"
    plain = read_traj(_pamela(tmp_path, text))
    with_bom = read_traj(_pamela(tmp_path, text, bom=True))
    np.testing.assert_array_equal(with_bom.xy, plain.xy)
    assert with_bom.num_ids == 2 and with_bom.robot_id is None
    path = tmp_path / "latin1.txt"
    path.write_bytes(text.encode() + "# caf\xe9\n".encode("latin-1"))
    with pytest.raises(DataFormatError, match=r"latin1.txt:6: byte 0xe9 is not UTF-8"):
        read_traj(path)
    header = _pamela(tmp_path, "# ids = \uff12\n# Robot id = -1\n" + "\n".join(PAMELA_ROWS))
    with pytest.raises(DataFormatError, match="traj.txt:1: header value"):
        read_traj(header)
