"""Download the data files from their upstream URLs and check them against sha256 sums.

``manifest.json`` lists every file trajbench reads; a download is written (atomically)
only after its sha256 matches, so a data root holds verified bytes or nothing.
"""

from __future__ import annotations

import json
import os
from collections.abc import Callable, Iterable
from dataclasses import dataclass
from importlib import resources
from pathlib import Path

from trajbench.atomic import atomic_write_bytes
from trajbench.datasets.digest import file_sha256, sha256_bytes

GROUPS = ("eth_ucy", "pamela", "sdd")


class FetchError(RuntimeError):
    """A download that failed or did not match its checksum."""


@dataclass(frozen=True)
class ManifestEntry:
    path: str  # relative to the data root, POSIX separators
    group: str
    url: str
    sha256: str


def load_manifest(only: Iterable[str] | None = None) -> list[ManifestEntry]:
    """Manifest entries, optionally only those of the given groups."""
    text = resources.files("trajbench.datasets").joinpath("manifest.json").read_text("utf-8")
    entries = [ManifestEntry(**e) for e in json.loads(text)["files"]]
    if only is None:
        return entries
    groups = {only} if isinstance(only, str) else set(only)
    unknown = groups - set(GROUPS)
    if unknown:
        raise ValueError(f"unknown data group(s) {sorted(unknown)}; expected one of {GROUPS}")
    return [e for e in entries if e.group in groups]


def manifest_paths() -> frozenset[str]:
    """Every manifest path (relative to the data root, POSIX)."""
    return frozenset(e.path for e in load_manifest())


def unlisted(folder: Path, prefix: str, names: Iterable[str]) -> list[str]:
    """The ``names`` under ``folder`` (data-root path ``prefix``) that the manifest does not
    list, when it lists any of them; [] for a folder of none (a custom data set)."""
    listed = manifest_paths()
    rel = [f"{prefix}/{n}" for n in names]
    if not any(r in listed for r in rel):
        return []
    return [n for n, r in zip(names, rel, strict=True) if r not in listed]


def _status(root: Path, entry: ManifestEntry) -> str:
    path = root / entry.path
    if not path.is_file():
        return "missing"
    try:
        digest = file_sha256(path)
    except OSError:  # e.g. PermissionError: the loaders could not read it either
        return "unreadable"
    return "ok" if digest == entry.sha256 else "mismatch"


def _extra(root: Path, groups: Iterable[str]) -> list[tuple[str, str]]:
    """(path, "extra" | "ignored") of each entry under the groups' folders that the
    manifest does not list, sorted."""
    listed = manifest_paths()
    dirs = {str(Path(p).parent.as_posix()) for p in listed}
    dirs |= {Path(d).parents[i].as_posix() for d in list(dirs) for i in range(len(Path(d).parts))}
    out = []
    for group in groups:
        folder = root / group
        if not folder.is_dir():
            continue
        for path in folder.rglob("*"):
            rel = path.relative_to(root).as_posix()
            if rel in listed or (path.is_dir() and not path.is_symlink() and rel in dirs):
                continue
            out.append((rel, "extra" if _loader_visible(rel) else "ignored"))
    return sorted(out)


def _loader_visible(rel: str) -> bool:
    """Whether a loader would read (or refuse) this path: a split's ``*.txt`` or a PAMELA
    run; anything else (a licence file) is only listed."""
    parts = rel.split("/")
    if parts[0] == "eth_ucy":
        return len(parts) == 4 and parts[3].endswith(".txt")
    if parts[0] == "sdd":  # one fixed split: sdd/<split>/<video>.txt
        return len(parts) == 3 and parts[2].endswith(".txt")
    return parts[0] == "pamela" and len(parts) >= 3 and parts[2].startswith("run")


def verify(root: str | os.PathLike, *, only: Iterable[str] | None = None) -> list[tuple[str, str]]:
    """(path, "ok" | "missing" | "mismatch" | "unreadable") for every manifest file under
    ``root``, then every other entry in the groups' folders: "extra" where a loader would
    meet it (it refuses a split folder with unlisted files, so verify names them),
    "ignored" for the rest (a licence file)."""
    root = Path(root)
    entries = load_manifest(only)
    groups = sorted({e.group for e in entries})
    return [(e.path, _status(root, e)) for e in entries] + _extra(root, groups)


def _download(url: str, timeout: float) -> bytes:
    # the network modules cost 80 ms; only a download needs them (`data --help` does not)
    import http.client
    import urllib.request

    try:
        with urllib.request.urlopen(url, timeout=timeout) as response:
            return response.read()
    except (OSError, ValueError, http.client.HTTPException) as e:  # URLError is an OSError
        reason = getattr(e, "reason", e)
        raise FetchError(
            f"could not download {url}: {reason}. If this machine is offline, copy the data "
            "from a machine that has it and pass --data-root PATH (or set TRAJBENCH_DATA)."
        ) from e


def fetch(
    root: str | os.PathLike,
    *,
    only: Iterable[str] | None = None,
    timeout: float = 30.0,
    progress: Callable[[str, str], None] | None = None,
) -> list[tuple[str, str]]:
    """Download every missing or mismatching manifest file into ``root``.

    Returns (path, "present" | "downloaded" | "replaced"); stops at the first failure
    with a FetchError that names the URL.
    """
    root = Path(root)
    done: list[tuple[str, str]] = []
    for entry in load_manifest(only):
        before = _status(root, entry)
        if before == "ok":
            status = "present"
        else:
            data = _download(entry.url, timeout)
            got = sha256_bytes(data)
            if got != entry.sha256:
                raise FetchError(
                    f"sha256 mismatch for {entry.url}: got {got}, expected {entry.sha256}; "
                    f"nothing written to {root / entry.path}"
                )
            atomic_write_bytes(root / entry.path, data)
            status = "downloaded" if before == "missing" else "replaced"
        done.append((entry.path, status))
        if progress is not None:
            progress(entry.path, status)
    return done
