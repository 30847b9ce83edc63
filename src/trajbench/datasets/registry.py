"""Which datasets a data root holds, and where a scene's split folders are.

A dataset is a folder ``<root>/<folder>/`` described by a ``dataset.toml``
(``datasets.description``). The descriptions of ETH/UCY (``eth_ucy/``) and SDD (``sdd/``)
ship with trajbench, because data roots made by ``trajbench data fetch`` (and the
read-only shared one) hold only the trajectory files; a ``dataset.toml`` in the folder
itself is read instead. Any other folder with a ``dataset.toml`` is a user's dataset.

Scene names are global: every scene (a fixed-split dataset's one scene is its name) and
every dataset name must be unique across a root's datasets, so ``--scenes sdd`` or
``--scene mylab`` needs no dataset prefix. Names given without a root (``--scenes`` is
checked before any data is read) are looked up in the data root this process resolved
last (``resolve_data_root``: the command's ``--data-root``), the default one
(``$TRAJBENCH_DATA``, else ``./data``) and the shipped descriptions.
"""

from __future__ import annotations

import difflib
import os
from dataclasses import dataclass
from functools import lru_cache
from importlib import resources
from pathlib import Path

from trajbench.datasets.description import (
    FILE_NAME,
    DatasetDescription,
    key_line,
    parse_description,
    read_description,
)
from trajbench.datasets.errors import DataFormatError

_HOW_TO_GET_DATA = (
    "pass --data-root PATH or set TRAJBENCH_DATA to a folder holding eth_ucy/, "
    "or download the data with `trajbench data fetch`"
)
_last_root: list[Path] = []  # the data root resolved last, for names checked before loading


@dataclass(frozen=True)
class Dataset:
    """A description and the folder (under a data root) it describes."""

    description: DatasetDescription
    folder: str  # the folder's name under the data root
    shipped: bool  # the description is trajbench's own, not a file in the folder

    @property
    def name(self) -> str:
        return self.description.name

    @property
    def scenes(self) -> tuple[str, ...]:
        return self.description.scenes

    def split_folder(self, root: str | os.PathLike, scene: str, split: str) -> Path:
        return Path(root) / self.folder / self.description.split_dir(scene, split)

    def layout_hint(self) -> str:
        """The folder layout, for error messages."""
        if self.description.layout == "leave_one_out":
            return f"<root>/{self.folder}/<scene>/{{train,val,test}}/*.txt"
        return f"<root>/{self.folder}/{{train,val,test}}/*.txt"


def resolve_data_root(value: str | os.PathLike | None = None, *, must_exist: bool = True) -> Path:
    """The data root: ``value`` (``--data-root``), else ``$TRAJBENCH_DATA``, else ``./data``."""
    root, origin = _locate(value)
    if must_exist and not root.is_dir():
        raise FileNotFoundError(
            f"data root {root} (from {origin}) is not a folder; {_HOW_TO_GET_DATA}"
        )
    if root.is_dir():
        _last_root[:] = [root]
    return root


def _locate(value: str | os.PathLike | None) -> tuple[Path, str]:
    if value:
        root, origin = Path(value), "--data-root"
    elif os.environ.get("TRAJBENCH_DATA"):
        root, origin = Path(os.environ["TRAJBENCH_DATA"]), "TRAJBENCH_DATA"
    else:
        root, origin = Path("data"), "the default ./data"
    return root.expanduser(), origin


@lru_cache(maxsize=1)
def shipped() -> tuple[Dataset, ...]:
    """trajbench's own descriptions (package data ``descriptions/<folder>.toml``)."""
    folder = resources.files("trajbench.datasets").joinpath("descriptions")
    out = []
    for entry in sorted(folder.iterdir(), key=lambda e: e.name):
        if entry.name.endswith(".toml"):
            source = f"trajbench/datasets/descriptions/{entry.name}"
            desc = parse_description(entry.read_text("utf-8"), source)
            out.append(Dataset(desc, entry.name[: -len(".toml")], shipped=True))
    # ETH/UCY first: its scenes lead every list of names, as SCENES always did
    return tuple(sorted(out, key=lambda d: d.folder != "eth_ucy"))


def _stamp(path: Path) -> tuple[str, int, int]:
    st = path.stat()
    return (str(path), st.st_mtime_ns, st.st_size)


def datasets(root: str | os.PathLike) -> tuple[Dataset, ...]:
    """Every dataset of ``root``: the shipped ones (or their folder's own description),
    then each other ``<root>/<folder>/dataset.toml`` in folder order. Clashing names are a
    ``DataFormatError`` naming the later description."""
    root = Path(root)
    own = sorted(root.glob(f"*/{FILE_NAME}")) if root.is_dir() else []
    own = [p for p in own if p.is_file()]
    return _datasets(tuple(_stamp(p) for p in own))


@lru_cache(maxsize=32)
def _datasets(own: tuple[tuple[str, int, int], ...]) -> tuple[Dataset, ...]:
    paths = {Path(p).parent.name: Path(p) for p, _, _ in own}
    found = []
    for d in shipped():
        path = paths.pop(d.folder, None)
        found.append(d if path is None else Dataset(read_description(path), d.folder, False))
    found += [Dataset(read_description(p), folder, False) for folder, p in sorted(paths.items())]
    _check_unique(found)
    return tuple(found)


def _check_unique(found: list[Dataset]) -> None:
    seen: dict[str, Dataset] = {}
    for d in found:
        names = dict.fromkeys((d.name, *d.scenes))
        for name in names:
            other = seen.get(name)
            if other is not None:
                source = d.description.source
                key = "scenes" if name != d.name else "name"
                text = Path(source).read_text("utf-8") if not d.shipped else ""
                raise DataFormatError(
                    source,
                    key_line(text, key) if text else None,
                    f"{name!r} is already a scene or dataset of {other.description.source}",
                    "scene and dataset names unique across the datasets of a data root",
                )
            seen[name] = d


def known_datasets(root: str | os.PathLike | None) -> tuple[Dataset, ...]:
    if root is not None:
        return datasets(root)
    out: dict[str, Dataset] = {}
    default = _locate(None)[0]
    for r in dict.fromkeys([*_last_root, default]):
        for d in datasets(r):
            out.setdefault(d.name, d)
    return tuple(out.values())


def scene_names(root: str | os.PathLike | None = None) -> tuple[str, ...]:
    """Every scene name of ``root`` (else of the roots this process knows), ETH/UCY's first."""
    names: dict[str, None] = {}
    for d in known_datasets(root):
        names.update(dict.fromkeys(d.scenes))
    return tuple(names)


def find_scene(scene: str, root: str | os.PathLike | None = None) -> Dataset:
    """The dataset holding ``scene``; an unknown name is a ValueError with a hint."""
    known = known_datasets(root)
    for d in known:
        if scene in d.scenes:
            return d
    names = [s for d in known for s in d.scenes]
    close = difflib.get_close_matches(scene, names, n=1)
    hint = f"did you mean {close[0]!r}? " if close else ""
    where = f" under {root}" if root is not None else ""
    raise ValueError(
        f"unknown scene {scene!r}{where}; {hint}expected one of {', '.join(names)} "
        f"(or a folder of the data root with a {FILE_NAME}: docs/datasets.md)"
    )


def expand(name: str, root: str | os.PathLike | None = None) -> tuple[str, ...]:
    """A dataset's name as its scenes (``eth_ucy`` -> the five); a scene as itself."""
    for d in known_datasets(root):
        if name == d.name:
            return d.scenes
    find_scene(name, root)
    return (name,)


def split_folder(root: str | os.PathLike, scene: str, split: str) -> tuple[Dataset, Path]:
    """The dataset of ``scene`` under ``root`` and the folder of its ``split``."""
    d = find_scene(scene, root)
    return d, d.split_folder(root, scene, split)


def is_dataset(name: str, root: str | os.PathLike | None = None) -> bool:
    """Whether ``name`` is a dataset's name (``eth_ucy``, ``sdd``, a user's)."""
    return any(d.name == name for d in known_datasets(root))
