"""``trajbench check``: run the metric and timing regression gates with a readable report."""

from __future__ import annotations

import json
from pathlib import Path

from tabulate import tabulate

from trajbench.atomic import atomic_write_json
from trajbench.bench.gates import (
    evaluate_case,
    load_cases,
    metric_gate,
    save_cases,
    timing_gate,
    timing_ratios,
)
from trajbench.datasets.scenes import resolve_data_root

METRIC_FILE = "metric_gate.json"
TIMING_FILE = "timing_bounds.json"


def register(sub) -> None:
    p = sub.add_parser("check", help="metric and inference-time regression gates")
    p.add_argument("--gates", default="reports/gates", help="folder of the gate files")
    p.add_argument("--data-root", default=None)
    p.add_argument("--skip-timing", action="store_true")
    p.add_argument(
        "--update", action="store_true", help="re-measure and store expected metric values"
    )
    p.set_defaults(func=run)


def run(args) -> int:
    data_root = resolve_data_root(args.data_root)
    gates = Path(args.gates)
    cases, tol = load_cases(gates / METRIC_FILE)
    if args.update:
        for c in cases:
            c.expected = evaluate_case(c, data_root)
        save_cases(gates / METRIC_FILE, cases, tol)
        print(f"updated {gates / METRIC_FILE}")
    results = metric_gate(cases, tol, data_root)
    if not args.skip_timing:
        with open(gates / TIMING_FILE) as f:
            bounds = json.load(f)
        ratios = timing_ratios(data_root)
        atomic_write_json(gates / "last_timing_ratios.json", ratios)
        results += timing_gate(ratios, bounds)
    rows = [
        [r.name, "PASS" if r.passed else "FAIL", f"{r.measured:.4f}", r.bound, r.detail]
        for r in results
    ]
    print(tabulate(rows, headers=["gate", "result", "measured", "expected", ""], tablefmt="github"))
    failed = [r for r in results if not r.passed]
    print(f"\n{len(results) - len(failed)} passed, {len(failed)} failed")
    return 1 if failed else 0
