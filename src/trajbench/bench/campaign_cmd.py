"""``trajbench campaign``: train the paper's grid in the background, resumably."""

from __future__ import annotations

from pathlib import Path

from tabulate import tabulate

from trajbench.bench.campaign import (
    ETH_ONLY,
    FULL,
    Run,
    epochs,
    paper_grid,
    run_campaign,
    status,
    time_left,
)
from trajbench.datasets.scenes import SCENES


def register(sub) -> None:
    p = sub.add_parser("campaign", help="train the paper's grid of runs (resumable)")
    p.add_argument("action", choices=("run", "status"))
    p.add_argument("--reports", default="reports", help="reports folder holding runs/")
    p.add_argument("--seeds", type=int, default=3, help="training seeds 0..N-1")
    p.add_argument("--seed", type=int, default=None, help="only this training seed")
    p.add_argument("--jobs", type=int, default=2, help="runs at a time (one thread each)")
    p.add_argument("--models", default=None, help="comma-separated subset of models")
    p.add_argument("--scenes", default=None, help="comma-separated subset of scenes")
    p.add_argument("--data-root", default=None)
    p.add_argument("--device", default=None, help="cpu (default), cuda or cuda:N for training")
    p.set_defaults(func=run)


def select(args) -> list[Run]:
    """The grid's runs that the --seeds/--seed/--models/--scenes filters keep."""
    seeds = args.seeds if args.seed is None else max(args.seeds, args.seed + 1)
    runs = paper_grid(seeds)
    for name, field, known in (
        ("models", "model", FULL + ETH_ONLY),
        ("scenes", "scene", tuple(SCENES)),
    ):
        value = getattr(args, name)
        if not value:
            continue
        keep = set(value.split(","))
        unknown = sorted(keep - set(known))
        if unknown:
            raise SystemExit(f"--{name}: unknown {', '.join(unknown)}; expected {', '.join(known)}")
        runs = [r for r in runs if getattr(r, field) in keep]
    if args.seed is not None:
        runs = [r for r in runs if r.seed == args.seed]
    return runs


def run(args) -> int:
    reports = Path(args.reports)
    runs = select(args)
    if args.action == "status":
        print_status(runs, reports, args.jobs)
        return 0
    failed = [
        r
        for r, rc in run_campaign(
            runs, reports, jobs=args.jobs, data_root=args.data_root, device=args.device
        )
        if rc != 0
    ]
    return 1 if failed else 0


def _duration(seconds: float | None) -> str:
    if seconds is None:
        return "?"
    if seconds == 0:
        return ""
    minutes = seconds / 60
    return f"{minutes:.0f} min" if minutes < 90 else f"{minutes / 60:.1f} h"


def print_status(runs: list[Run], reports: Path, jobs: int) -> None:
    """The run table, the counts by state, and an estimate of the training left."""
    left = time_left(runs, reports)
    rows, counts = [], {}
    for r in runs:
        state, done = status(r, reports), epochs(r, reports)
        counts[state] = counts.get(state, 0) + 1
        progress = f"{done[0]}/{done[1]}" if done else ""
        rows.append([r.model, r.scene, r.seed, state, progress, _duration(left[r])])
    headers = ["model", "scene", "seed", "status", "epochs", "left"]
    print(tabulate(rows, headers=headers, tablefmt="github"))
    print(", ".join(f"{n} {state}" for state, n in sorted(counts.items())))
    known = [v for v in left.values() if v]
    unknown = sum(v is None for v in left.values())
    if known or unknown:
        total = sum(known)
        line = (
            f"training left: about {_duration(total) or '0 min'} of one core, "
            f"{_duration(total / max(jobs, 1)) or '0 min'} at --jobs {jobs} "
            "(from the epoch times in each history.jsonl)"
        )
        if unknown:
            line += f"; {unknown} run(s) have no epoch times to estimate from"
        print(line)
