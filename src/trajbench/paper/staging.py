"""Swap a set of rendered files into a folder as a whole (``trajbench paper``).

A render goes to ``<out>/.paper-render-XXXX/`` first; nothing in ``out`` changes while
it runs, so a render killed midway leaves the old set. When it is complete, the list of
its files is written to the stage (``SWAP``, atomically): from then on the new set is
committed, and the files are moved into ``out`` one ``os.replace`` each. A process
killed during those moves leaves the record behind, and the next render (``recover``)
finishes them first; a stage without the record is dropped. A reader can meet a mixed
set only during the moves themselves (milliseconds), never for the minutes of a render.
"""

from __future__ import annotations

import json
import os
import shutil
import stat
import tempfile
from pathlib import Path

from trajbench.atomic import atomic_write_json

PREFIX = ".paper-render-"
RECORD = "SWAP"


def new_stage(out: Path) -> Path:
    """A fresh empty stage in ``out`` (after finishing or dropping older ones)."""
    out.mkdir(parents=True, exist_ok=True)
    recover(out)
    return Path(tempfile.mkdtemp(dir=out, prefix=PREFIX))


def commit(stage: Path) -> list[str]:
    """Record the stage's files: the new set is committed (the moves may follow later)."""
    files = sorted(
        p.relative_to(stage).as_posix()
        for p in stage.rglob("*")
        if p.is_file() and p.name != RECORD
    )
    atomic_write_json(stage / RECORD, files)
    return files


def move_one(stage: Path, out: Path, rel: str) -> None:
    src = stage / rel
    if not src.exists():  # moved before an interruption
        return
    dst = out / rel
    if dst.is_symlink():  # like atomic writes: replace the file the link points to
        dst = Path(os.path.realpath(dst))
    dst.parent.mkdir(parents=True, exist_ok=True)
    if dst.exists():
        os.chmod(src, stat.S_IMODE(os.stat(dst).st_mode))  # keep the published file's mode
    os.replace(src, dst)


def swap_in(stage: Path, out: Path) -> None:
    """Commit the stage and move its files into ``out``; the stage is removed."""
    for rel in commit(stage):
        move_one(stage, out, rel)
    shutil.rmtree(stage)


def discard(stage: Path) -> None:
    """Drop a stage that was not committed (a failed or interrupted render)."""
    if stage.is_dir() and not (stage / RECORD).is_file():
        shutil.rmtree(stage)


def recover(out: Path) -> None:
    """Finish every committed stage in ``out``; drop the uncommitted ones."""
    for stage in sorted(out.glob(PREFIX + "*")):
        record = stage / RECORD
        if not record.is_file():
            shutil.rmtree(stage, ignore_errors=True)
            continue
        with open(record) as f:
            files = json.load(f)
        for rel in files:
            move_one(stage, out, rel)
        shutil.rmtree(stage)
