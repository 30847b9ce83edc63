"""``dataset.toml``: what a folder of trajectory files is, read strictly.

A description names the dataset, says how its frame numbers relate to time (``frame_step``
frames between annotations at ``frame_rate`` frames per second), its units, how the fields
of a line are separated, and its layout: ``leave_one_out`` (``<scene>/{train,val,test}/``
per scene, as ETH/UCY) or ``fixed_split`` (``{train,val,test}/`` once, as SDD; the dataset's
name is then its one scene). Every problem is a ``DataFormatError`` naming the file, the
line of the offending key, what is wrong and what was expected, like a bad data file.
"""

from __future__ import annotations

import difflib
import math
import os
import re
import sys
from dataclasses import dataclass
from pathlib import Path

from trajbench.datasets.errors import DataFormatError
from trajbench.datasets.parse import decode

if sys.version_info >= (3, 11):
    import tomllib
else:  # pragma: no cover
    import tomli as tomllib

LAYOUTS = ("leave_one_out", "fixed_split")
UNITS = ("m", "px")
DELIMITERS = ("whitespace", "tab", "space", "comma")
SPLITS = ("train", "val", "test")
# Lower case (``--scenes`` lower-cases what it is given), usable as a folder and run name.
NAME = re.compile(r"[a-z][a-z0-9_]{0,39}")
RESERVED = ("all",)  # ``--scenes all`` means the paper's five scenes
_NAME_RULE = "a name of 1-40 lower-case letters, digits or _, starting with a letter"
_REQUIRED = ("name", "layout", "frame_step", "frame_rate", "units", "delimiter")
_OPTIONAL = ("description", "scenes")
FILE_NAME = "dataset.toml"


@dataclass(frozen=True)
class DatasetDescription:
    """One parsed ``dataset.toml``; ``source`` is where it was read from."""

    name: str
    layout: str
    frame_step: int
    frame_rate: float
    units: str
    delimiter: str
    scenes: tuple[str, ...]  # leave_one_out: its scenes; fixed_split: (name,)
    description: str = ""
    source: str = ""

    @property
    def interval_s(self) -> float:
        """Seconds between two annotated frames (0.4 for ETH/UCY and SDD)."""
        return self.frame_step / self.frame_rate

    def split_dir(self, scene: str, split: str) -> Path:
        """The split's folder relative to the dataset's folder."""
        if scene not in self.scenes:
            raise ValueError(f"{self.source}: no scene {scene!r} in dataset {self.name!r}")
        return Path(scene, split) if self.layout == "leave_one_out" else Path(split)


def key_line(text: str, key: str) -> int | None:
    """The 1-based line where ``key = ...`` is written (a bare or quoted key), if any."""
    pattern = re.compile(
        rf"^[ \t]*(?:{re.escape(key)}|\"{re.escape(key)}\"|'{re.escape(key)}')"
        r"[ \t]*=",
        re.MULTILINE,
    )
    m = pattern.search(text)
    return None if m is None else text.count("\n", 0, m.start()) + 1


def _toml_line(message: str) -> int | None:
    m = re.search(r"at line (\d+)", message)
    return int(m.group(1)) if m else None


def _shown(value: object) -> str:
    text = repr(value)
    return text if len(text) <= 60 else text[:57] + "..."


def parse_description(data: bytes | str, source: str | os.PathLike) -> DatasetDescription:
    """A ``DatasetDescription`` from the text of a ``dataset.toml``."""
    text = decode(data, source) if isinstance(data, bytes) else data
    try:
        table = tomllib.loads(text)
    except tomllib.TOMLDecodeError as e:
        raise DataFormatError(
            source, _toml_line(str(e)), f"not valid TOML ({str(e)[:80]})", "a TOML file"
        ) from None

    def fail(key: str | None, problem: str, expected: str) -> DataFormatError:
        return DataFormatError(source, key_line(text, key) if key else None, problem, expected)

    allowed = _REQUIRED + _OPTIONAL
    for key in table:
        if key not in allowed:
            close = difflib.get_close_matches(key, allowed, n=1)
            hint = f" (did you mean {close[0]!r}?)" if close else ""
            raise fail(
                key, f"unknown key {key[:40]!r}{hint}", f"only the keys {', '.join(allowed)}"
            )
    for key in _REQUIRED:
        if key not in table:
            raise fail(None, f"no {key!r}", f"the keys {', '.join(_REQUIRED)}")

    def text_value(key: str, choices: tuple[str, ...] | None = None) -> str:
        value = table[key]
        if not isinstance(value, str):
            raise fail(key, f"{key} is {_shown(value)}", f"a string for {key}")
        if choices is not None and value not in choices:
            close = difflib.get_close_matches(value, choices, n=1)
            hint = f" (did you mean {close[0]!r}?)" if close else ""
            raise fail(key, f"{key} = {_shown(value)}{hint}", f"one of {', '.join(choices)}")
        return value

    def name_value(key: str, value: object) -> str:
        if not isinstance(value, str) or not NAME.fullmatch(value) or value in RESERVED:
            raise fail(key, f"{key} has {_shown(value)}", f"{_NAME_RULE}, not 'all'")
        return value

    name = name_value("name", table["name"])
    layout = text_value("layout", LAYOUTS)
    units = text_value("units", UNITS)
    delimiter = text_value("delimiter", DELIMITERS)
    description = text_value("description") if "description" in table else ""

    step = table["frame_step"]
    if isinstance(step, bool) or not isinstance(step, int) or not 1 <= step <= 2**31 - 1:
        raise fail(
            "frame_step",
            f"frame_step is {_shown(step)}",
            "a whole number of frames between two annotated frames, >= 1",
        )
    rate = table["frame_rate"]
    if (
        isinstance(rate, bool)
        or not isinstance(rate, int | float)
        or not (math.isfinite(rate) and 0 < rate <= 1e6)
    ):
        raise fail(
            "frame_rate",
            f"frame_rate is {_shown(rate)}",
            "the recording's frames per second, a number > 0",
        )

    if layout == "leave_one_out":
        if "scenes" not in table:
            raise fail(
                "layout",
                "layout leave_one_out without 'scenes'",
                "scenes = [...] naming each scene folder",
            )
        scenes = table["scenes"]
        if not isinstance(scenes, list) or len(scenes) < 2:
            raise fail(
                "scenes",
                f"scenes is {_shown(scenes)}",
                "a list of at least two scene names (one is left out at a time)",
            )
        for s in scenes:
            name_value("scenes", s)
            if s in SPLITS or s == name:  # the dataset's name stands for all its scenes
                raise fail(
                    "scenes",
                    f"scene {s!r} is a split's or the dataset's name",
                    f"scene names other than {', '.join(SPLITS)} and {name!r}",
                )
        dup = sorted({s for s in scenes if scenes.count(s) > 1})
        if dup:
            raise fail("scenes", f"scene {dup[0]!r} is listed twice", "each scene once")
        scene_names = tuple(scenes)
    else:
        if "scenes" in table:
            raise fail(
                "scenes",
                "scenes given for layout fixed_split",
                "no scenes: a fixed_split dataset is one scene, named by 'name'",
            )
        scene_names = (name,)
    return DatasetDescription(
        name=name,
        layout=layout,
        frame_step=step,
        frame_rate=float(rate),
        units=units,
        delimiter=delimiter,
        scenes=scene_names,
        description=description,
        source=str(source),
    )


def read_description(path: str | os.PathLike) -> DatasetDescription:
    """Parse the ``dataset.toml`` at ``path``."""
    path = Path(path)
    try:
        data = path.read_bytes()
    except OSError as e:
        raise DataFormatError(
            path, None, f"cannot be read ({e.strerror or e})", "a readable dataset.toml"
        ) from None
    return parse_description(data, path)
