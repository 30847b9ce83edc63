"""Scenes and their split files: ETH/UCY's five, SDD, and any described dataset.

``SCENES`` stays the five ETH/UCY leave-one-out scenes of the paper's tables (for scene S,
``test/`` holds S's own recordings and ``train/``, ``val/`` the parts of every other
recording, the Social-GAN / Social-STGCNN split). Where any scene's files are, and how
they are read, comes from its dataset's description (``datasets.registry``).
"""

from __future__ import annotations

import difflib
import os
from collections.abc import Iterable
from pathlib import Path

from trajbench.datasets import registry
from trajbench.datasets.cache import cached_window_table, file_sha256
from trajbench.datasets.fetch import unlisted
from trajbench.datasets.registry import resolve_data_root
from trajbench.datasets.window import OBS_LEN, PRED_LEN, Window
from trajbench.datasets.windows import WindowParams

SCENES = ("eth", "hotel", "univ", "zara1", "zara2")
SPLITS = ("train", "val", "test")
ETH_UCY_DIR = "eth_ucy"
__all__ = ["SCENES", "SPLITS", "ETH_UCY_DIR", "resolve_data_root", "split_files", "load_split",
           "data_checksums"]  # fmt: skip


def _check_name(value: str, allowed: tuple[str, ...], what: str) -> None:
    if value not in allowed:
        close = difflib.get_close_matches(value, allowed, n=1)
        hint = f"did you mean {close[0]!r}? " if close else ""
        raise ValueError(f"unknown {what} {value!r}; {hint}expected one of {', '.join(allowed)}")


def split_files(root: str | os.PathLike, scene: str, split: str) -> list[Path]:
    """The sorted ``.txt`` files of one scene's split; a missing or empty folder is an error,
    and so is an entry that is not a regular file. Where the folder holds manifest files,
    a ``.txt`` the manifest does not list is an error too (a custom data set, with none of
    the manifest's files, is read as it is)."""
    _check_name(split, SPLITS, "split")
    dataset, folder = registry.split_folder(root, scene, split)
    if not folder.is_dir():
        raise FileNotFoundError(
            f"missing split folder {folder}; expected the layout "
            f"{dataset.layout_hint()} under {root} ({dataset.description.source}): "
            f"{registry._HOW_TO_GET_DATA}, and check it with `trajbench data verify`"
        )
    files = sorted(folder.glob("*.txt"))
    for p in files:
        if not p.is_file():  # a directory, FIFO, dangling or looping link: never skipped
            raise ValueError(
                f"{p} is not a regular file; expected only trajectory files in {folder}"
            )
    # a manifest data root's split is exactly the manifest's files: a stray copy next to
    # them would otherwise be read as more data (issue 16)
    rel = folder.relative_to(root).as_posix()
    extra = unlisted(folder, rel, [p.name for p in files])
    if extra:
        raise ValueError(
            f"{folder} holds {', '.join(extra)}, not in the data manifest; expected only the "
            f"manifest's files of {scene}/{split} (`trajbench data verify` lists extra files); "
            "move the extra file(s) out of the data root"
        )
    if not files:
        raise FileNotFoundError(
            f"split folder {folder} has no .txt files; expected the trajectory files of "
            f"{scene}/{split} (`trajbench data verify` lists what should be there)"
        )
    return files


def load_split(
    root: str | os.PathLike,
    scene: str,
    split: str,
    *,
    strict: bool = False,
    min_agents: int = 2,
    use_cache: bool = True,
    rebuild_cache: bool = False,
    obs_len: int = OBS_LEN,
    pred_len: int = PRED_LEN,
) -> list[Window]:
    """All windows of a split: files in sorted order, each file's windows in frame order.

    Each window's ``source`` is its file's path relative to ``root``.
    """
    params = WindowParams(obs_len, pred_len, min_agents, strict)
    root = Path(root)
    windows: list[Window] = []
    delimiter = registry.find_scene(scene, root).description.delimiter
    for path in split_files(root, scene, split):
        table = cached_window_table(
            path, params, use_cache=use_cache, rebuild=rebuild_cache, delimiter=delimiter
        )
        windows.extend(table.to_windows(path.relative_to(root).as_posix()))
    return windows


def data_checksums(
    paths: Iterable[str | os.PathLike], root: str | os.PathLike | None = None
) -> dict[str, str]:
    """sha256 per file for provenance; keys are relative to ``root`` when it is given."""
    out: dict[str, str] = {}
    for p in paths:
        p = Path(p)
        name = p.relative_to(root).as_posix() if root is not None else p.as_posix()
        out[name] = file_sha256(p)
    return out
