"""Checks that a path made from a name (a spec row, a job, a run) stays where it belongs.

A leaf utility like ``trajbench.atomic``: every layer may use it. The check is lexical
(``..`` and absolute parts are resolved, symbolic links are not), so a ``reports/runs``
that is a link to other storage still counts as inside ``reports``.
"""

from __future__ import annotations

import os
import re
from pathlib import Path

# what a name that becomes a file or folder name may hold: no separator, no "..", and no
# leading dot (``runs/.retired`` and the like are the tools' own folders)
NAME_PATTERN = re.compile(r"[A-Za-z0-9_][A-Za-z0-9_.-]*")


class OutsideRootError(ValueError):
    """A path made from a name would lie outside the folder it must be written in."""


def name_problem(name: object) -> str | None:
    """Why ``name`` cannot name a file or folder, or None when it can."""
    if not isinstance(name, str) or not name:
        return "expected a non-empty string"
    if not NAME_PATTERN.fullmatch(name) or ".." in name:
        return (
            "expected letters, digits, '_', '.' and '-' only, not starting with '.', with no '..'"
        )
    return None


def inside(path: str | os.PathLike, root: str | os.PathLike, what: str = "path") -> Path:
    """``path``, refused with ``OutsideRootError`` unless it lies inside ``root``."""
    p, r = os.path.abspath(path), os.path.abspath(root)
    if os.path.commonpath([p, r]) != r or p == r:
        raise OutsideRootError(f"{what} {path} lies outside {root}; refusing to write there")
    return Path(path)


def under(root: str | os.PathLike, *names: str, what: str = "path") -> Path:
    """``root/names[0]/names[1]/...``, each name one plain path component: a name holding
    a separator, ``..`` or an absolute path would put the file elsewhere (issue 27: a
    spec row named ``../robot/constant_velocity`` overwrote another table's result)."""
    for name in names:
        n = str(name)
        if not n or n in (".", "..") or "/" in n or os.sep in n or (os.altsep or "/") in n:
            raise OutsideRootError(
                f"{what} under {root}: {n!r} is not a plain file or folder name; refusing "
                "to write outside that folder"
            )
    return inside(Path(root).joinpath(*map(str, names)), root, what)
