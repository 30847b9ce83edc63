"""``trajbench campaign``: train the paper's grid in the background, resumably."""

from __future__ import annotations

from pathlib import Path

from tabulate import tabulate

from trajbench.bench.campaign import epochs, paper_grid, run_campaign, status


def register(sub) -> None:
    p = sub.add_parser("campaign", help="train the paper's grid of runs (resumable)")
    p.add_argument("action", choices=("run", "status"))
    p.add_argument("--reports", default="reports", help="reports folder holding runs/")
    p.add_argument("--seeds", type=int, default=3)
    p.add_argument("--jobs", type=int, default=2, help="runs at a time (one thread each)")
    p.add_argument("--models", default=None, help="comma-separated subset of models")
    p.add_argument("--data-root", default=None)
    p.set_defaults(func=run)


def run(args) -> int:
    reports = Path(args.reports)
    runs = paper_grid(args.seeds)
    if args.models:
        keep = set(args.models.split(","))
        runs = [r for r in runs if r.model in keep]
    if args.action == "status":
        rows, counts = [], {}
        for r in runs:
            state, done = status(r, reports), epochs(r, reports)
            counts[state] = counts.get(state, 0) + 1
            progress = f"{done[0]}/{done[1]}" if done else ""
            rows.append([r.model, r.scene, r.seed, state, progress])
        headers = ["model", "scene", "seed", "status", "epochs"]
        print(tabulate(rows, headers=headers, tablefmt="github"))
        print(", ".join(f"{n} {state}" for state, n in sorted(counts.items())))
        return 0
    failed = [
        r
        for r, rc in run_campaign(runs, reports, jobs=args.jobs, data_root=args.data_root)
        if rc != 0
    ]
    return 1 if failed else 0
