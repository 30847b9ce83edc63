"""``trajbench data fetch`` and ``trajbench data verify``.

``verify`` checks the manifest's files (ETH/UCY, PAMELA, SDD) by sha256, and every other
described dataset of the data root (a folder with a ``dataset.toml``) by reading each of
its split files as the loaders would (``datasets.check``).
"""

from __future__ import annotations

import argparse
import sys
from collections import Counter

from trajbench.datasets.fetch import GROUPS  # a light module: no numpy or torch

_ROOT_HELP = "data folder (default: $TRAJBENCH_DATA, else ./data)"


def register(sub: argparse._SubParsersAction) -> None:
    data = sub.add_parser("data", help="download and check the data files")
    data_sub = data.add_subparsers(dest="data_command", required=True, metavar="ACTION")

    p = data_sub.add_parser("fetch", help="download the data files and check their sha256")
    p.add_argument("--data-root", help=_ROOT_HELP)
    p.add_argument("--only", choices=GROUPS, help="only this data group")
    p.add_argument("--timeout", type=float, default=30.0, help="seconds per download")
    p.set_defaults(func=_fetch)

    p = data_sub.add_parser(
        "verify", help="check the data files against their sha256, and described datasets"
    )
    p.add_argument("--data-root", help=_ROOT_HELP)
    p.add_argument(
        "--only", help=f"only this data group ({', '.join(GROUPS)}) or described dataset"
    )
    p.set_defaults(func=_verify)


def _fetch(args: argparse.Namespace) -> int:
    from trajbench.datasets.fetch import FetchError, fetch
    from trajbench.datasets.scenes import resolve_data_root

    root = resolve_data_root(args.data_root, must_exist=False)
    print(f"fetching into {root}", file=sys.stderr)

    def progress(path: str, status: str) -> None:
        print(f"  {status:10s} {path}", file=sys.stderr)

    try:
        done = fetch(root, only=args.only, timeout=args.timeout, progress=progress)
    except FetchError as e:
        print(f"trajbench data fetch: error: {e}", file=sys.stderr)
        return 1
    counts = Counter(status for _, status in done)
    print(", ".join(f"{n} {status}" for status, n in sorted(counts.items())))
    return 0


def _verify(args: argparse.Namespace) -> int:
    from tabulate import tabulate

    from trajbench.datasets import registry
    from trajbench.datasets.check import check_dataset
    from trajbench.datasets.fetch import GROUPS, verify
    from trajbench.datasets.scenes import resolve_data_root

    root = resolve_data_root(args.data_root)
    # a dataset whose folder is a manifest group is checked by sha256; the others by reading
    described = [d for d in registry.datasets(root) if d.folder not in GROUPS]
    names = [d.name for d in described]
    if args.only is not None and args.only not in (*GROUPS, *names):
        raise ValueError(
            f"--only {args.only!r}: expected a data group ({', '.join(GROUPS)}) or a dataset "
            f"described under {root} ({', '.join(names) or 'none'})"
        )
    rows = verify(root, only=args.only) if args.only in (None, *GROUPS) else []
    why = []
    for d in described:
        if args.only in (None, d.name):
            for path, status, reason in check_dataset(root, d):
                rows.append((path, status))
                why += [reason] if reason else []
    print(tabulate(rows, headers=["file", "status"]))
    counts = Counter(status for _, status in rows)
    print(f"\n{root}: " + ", ".join(f"{n} {status}" for status, n in sorted(counts.items())))
    for reason in why:
        print(reason, file=sys.stderr)
    bad = counts["missing"] + counts["mismatch"] + counts["unreadable"] + counts["invalid"]
    if bad:
        print(
            f"{bad} file(s) missing, changed, unreadable or invalid; "
            f"run `trajbench data fetch --data-root {root}` (and check file permissions)",
            file=sys.stderr,
        )
    if counts["extra"]:
        print(
            f"{counts['extra']} extra file(s) not in the manifest; the loaders refuse them: "
            "move them out of the data root",
            file=sys.stderr,
        )
    return 1 if bad or counts["extra"] else 0
