"""``trajbench spread-match``: best-of-K at a temperature chosen on validation.

Per scene, the model's sampling temperature (``sigma_scale`` for Social-STGCNN,
``prior_std_scale`` for the CVAEs) is chosen from ``--grid`` by ``--criterion`` on the
validation split; then ``--split`` (test by default) is evaluated once at it. The result
JSON records the grid, the criterion, every validation value and the chosen temperature
(``config.temperature``, and ``extra.temperature`` per scene).
"""

from __future__ import annotations

import argparse

from trajbench.cli.eval_cmd import add_common, result_table, spec_from_args


def register(sub) -> None:
    p = sub.add_parser(
        "spread-match",
        help="evaluate at the sampling temperature chosen on validation (spread-matched)",
        description=__doc__,
        formatter_class=argparse.RawDescriptionHelpFormatter,
    )
    add_common(p)
    p.add_argument(
        "--grid",
        default=None,
        # None: bench.temperature's DEFAULT_GRID, not imported here (it brings torch) so
        # that `--help` stays cheap (issue 23)
        help="comma-separated temperatures to choose from (default: the grid fixed in "
        "trajbench.bench.temperature, docs/cvae.md)",
    )
    p.add_argument(
        "--criterion",
        default=None,
        help="validation metric the temperature minimises (default: bench.temperature's)",
    )
    p.add_argument("--output", default=None, help="write results JSON here")
    p.set_defaults(func=run)


def run(args) -> int:
    from trajbench.bench.temperature import (
        DEFAULT_CRITERION,
        DEFAULT_GRID,
        parse_grid,
        spread_matched_eval,
    )
    from trajbench.datasets.scenes import resolve_data_root

    if args.split == "val":
        raise ValueError("spread-match chooses on the validation split; --split must be test")
    spec = spec_from_args(args)
    result = spread_matched_eval(
        spec,
        resolve_data_root(args.data_root),
        grid=parse_grid(args.grid) if args.grid is not None else DEFAULT_GRID,
        criterion=args.criterion or DEFAULT_CRITERION,
    )
    chosen = result.config["temperature"]["chosen"]
    option = result.config["temperature"]["option"]
    print(f"{spec.model}  split={spec.split}  K={spec.k}  {option} chosen on val: {chosen}")
    print(result_table(result))
    if args.output:
        result.save(args.output)
        print(f"wrote {args.output}")
    return 0
