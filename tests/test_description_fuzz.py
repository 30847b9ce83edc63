"""Fuzzing the ``dataset.toml`` parser (issue 24), in the style of test_parse_fuzz.

Descriptions are drawn valid in varied formatting, then changed (a value, a key, a
character). Each parse must equal an independent reading (tomllib plus the rules written
out here), or raise a ``DataFormatError`` naming the file and, for a bad key, the line it
is written on; never another exception.
"""

from __future__ import annotations

import math
import re
import sys

import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from trajbench.datasets.description import parse_description
from trajbench.datasets.errors import DataFormatError

if sys.version_info >= (3, 11):
    import tomllib
else:  # pragma: no cover
    import tomli as tomllib

SOURCE = "lab/dataset.toml"
SETTINGS = settings(max_examples=100, deadline=None)
REF_NAME = re.compile(r"[a-z][a-z0-9_]*", re.ASCII)
REQUIRED = {"name", "layout", "frame_step", "frame_rate", "units", "delimiter"}
ALL_KEYS = REQUIRED | {"description", "scenes"}

names = st.from_regex(r"[a-z][a-z0-9_]{0,12}", fullmatch=True).filter(
    lambda s: s not in ("all", "train", "val", "test")
)


def toml_value(value) -> str:
    if isinstance(value, str):
        return '"' + value.replace("\\", "\\\\").replace('"', '\\"') + '"'
    if isinstance(value, bool):
        return "true" if value else "false"
    if isinstance(value, list):
        return "[" + ", ".join(toml_value(v) for v in value) + "]"
    if isinstance(value, float):
        return repr(value) if math.isfinite(value) else ("nan" if value != value else "inf")
    return str(value)


@st.composite
def descriptions(draw) -> dict:
    d = {
        "name": draw(names),
        "layout": draw(st.sampled_from(["leave_one_out", "fixed_split"])),
        "frame_step": draw(st.integers(1, 100)),
        "frame_rate": draw(st.one_of(st.integers(1, 60), st.floats(0.1, 120.0))),
        "units": draw(st.sampled_from(["m", "px"])),
        "delimiter": draw(st.sampled_from(["whitespace", "tab", "space", "comma"])),
    }
    if draw(st.booleans()):
        # TOML strings hold no control characters unescaped
        printable = st.characters(min_codepoint=32, blacklist_categories=("Cc", "Cs"))
        d["description"] = draw(st.text(alphabet=printable, max_size=20))
    if d["layout"] == "leave_one_out":
        others = names.filter(lambda s: s != d["name"])
        d["scenes"] = draw(st.lists(others, min_size=2, max_size=4, unique=True))
    return d


@st.composite
def written(draw, d: dict) -> str:
    """``d`` as TOML, keys in any order, with comments, blank lines and odd spacing."""
    keys = draw(st.permutations(list(d)))
    lines = []
    for k in keys:
        if draw(st.booleans()):
            lines.append("# " + draw(st.text(alphabet="abc =#", max_size=10)))
        pad = draw(st.sampled_from(["", " ", "\t", "  "]))
        lines.append(f"{pad}{k}{pad}={pad}{toml_value(d[k])}")
    return "\n".join(lines) + draw(st.sampled_from(["", "\n", "\n\n"]))


def reference(text: str) -> dict | None:
    """What a valid description reads as, or None where it must be refused."""
    try:
        t = tomllib.loads(text)
    except tomllib.TOMLDecodeError:
        return None
    if set(t) - ALL_KEYS or REQUIRED - set(t):
        return None

    def name_ok(v) -> bool:
        return isinstance(v, str) and len(v) <= 40 and bool(REF_NAME.fullmatch(v)) and v != "all"

    if not name_ok(t["name"]):
        return None
    if t["layout"] not in ("leave_one_out", "fixed_split") or t["units"] not in ("m", "px"):
        return None
    if t["delimiter"] not in ("whitespace", "tab", "space", "comma"):
        return None
    if "description" in t and not isinstance(t["description"], str):
        return None
    step, rate = t["frame_step"], t["frame_rate"]
    if type(step) is not int or not 1 <= step < 2**31:
        return None
    if type(rate) not in (int, float) or not (0 < rate <= 1e6):  # nan fails both
        return None
    if t["layout"] == "leave_one_out":
        s = t.get("scenes")
        if not isinstance(s, list) or len(s) < 2 or len(set(map(repr, s))) != len(s):
            return None
        if not all(name_ok(x) and x not in ("train", "val", "test", t["name"]) for x in s):
            return None
        scenes = tuple(s)
    else:
        if "scenes" in t:
            return None
        scenes = (t["name"],)
    return {**t, "scenes": scenes, "frame_rate": float(rate)}


def check(text: str) -> None:
    ref = reference(text)
    try:
        got = parse_description(text, SOURCE)
    except DataFormatError as e:
        assert ref is None, f"refused a valid description: {e}"
        assert str(e).startswith(SOURCE) and "; expected " in str(e)
        assert e.line is None or 1 <= e.line <= text.count("\n") + 1
        return
    assert ref is not None, f"accepted an invalid description:\n{text}"
    for key in ("name", "layout", "frame_step", "frame_rate", "units", "delimiter", "scenes"):
        assert getattr(got, key) == ref[key], key
    assert got.description == ref.get("description", "")


@SETTINGS
@given(st.data())
def test_valid_descriptions_read_as_written(data):
    d = data.draw(descriptions())
    text = data.draw(written(d))
    got = parse_description(text, SOURCE)
    assert (got.name, got.layout, got.frame_step, got.units) == (
        d["name"], d["layout"], d["frame_step"], d["units"]
    )  # fmt: skip
    assert got.frame_rate == float(d["frame_rate"]) and got.delimiter == d["delimiter"]
    assert got.scenes == tuple(d.get("scenes", [d["name"]]))
    check(text)


BAD_VALUES = st.one_of(
    st.integers(-5, 0), st.floats(allow_nan=True), st.booleans(), st.text(max_size=8),
    st.lists(st.integers(0, 3), max_size=2), st.sampled_from(["fixed-split", "M", "tabs", "all"]),
)  # fmt: skip


@SETTINGS
@given(st.data())
def test_a_bad_value_names_its_line(data):
    d = data.draw(descriptions())
    key = data.draw(st.sampled_from(sorted(d)))
    d[key] = data.draw(BAD_VALUES)
    text = data.draw(written(d))
    check(text)
    if reference(text) is None:
        with pytest.raises(DataFormatError) as info:
            parse_description(text, SOURCE)
        line = info.value.line
        if line is not None:  # the line holds the key that is wrong (or a key it implies)
            assert re.match(r"[ \t]*[a-z_]+[ \t]*=", text.split("\n")[line - 1])


@SETTINGS
@given(st.data())
def test_a_missing_or_unknown_key(data):
    d = data.draw(descriptions())
    if data.draw(st.booleans()):
        del d[data.draw(st.sampled_from(sorted(REQUIRED)))]
    else:
        d[data.draw(st.sampled_from(["scene", "Name", "frame_steps", "split", "unit"]))] = 1
    text = data.draw(written(d))
    assert reference(text) is None
    with pytest.raises(DataFormatError, match=r"^lab/dataset.toml(:\d+)?: (no|unknown key)"):
        parse_description(text, SOURCE)


ODD = list("=\"'[]#\n\t ,.0123456789e-+_abcxyz") + ["\xa0", "\u2028", "\x00", "\ufeff", "é"]


@SETTINGS
@given(st.data())
def test_mutated_text_is_read_or_refused_in_one_line(data):
    text = data.draw(written(data.draw(descriptions())))
    chars = list(text)
    for _ in range(data.draw(st.integers(1, 4))):
        i = data.draw(st.integers(0, max(len(chars) - 1, 0)))
        op = data.draw(st.sampled_from(["replace", "insert", "delete"]))
        c = data.draw(st.sampled_from(ODD))
        if op == "replace" and chars:
            chars[i] = c
        elif op == "insert":
            chars.insert(i, c)
        elif chars:
            del chars[i]
    mutated = "".join(chars)
    check(mutated)
    raw = mutated.encode("utf-8", "surrogatepass")
    if data.draw(st.booleans()):  # as bytes, perhaps not UTF-8
        raw = raw[: len(raw) // 2] + b"\xff" + raw[len(raw) // 2 :]
        with pytest.raises(DataFormatError, match="is not UTF-8 text"):
            parse_description(raw, SOURCE)
