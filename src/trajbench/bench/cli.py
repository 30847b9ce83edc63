"""``trajbench`` command line: each sub-command lives in its own module with ``register``."""

from __future__ import annotations

import argparse
import importlib
import sys

COMMAND_MODULES = (
    "trajbench.bench.list_cmd",
    "trajbench.bench.eval_cmd",
    "trajbench.bench.data_cmd",
    "trajbench.bench.train_cmd",
    "trajbench.bench.campaign_cmd",
    "trajbench.bench.compare_cmd",
    "trajbench.bench.paper_cmd",
    "trajbench.bench.check_cmd",
)


def build_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(
        prog="trajbench", description="Benchmark harness for pedestrian trajectory predictors."
    )
    sub = parser.add_subparsers(dest="command", required=True, metavar="COMMAND")
    for name in COMMAND_MODULES:
        try:
            module = importlib.import_module(name)
        except ModuleNotFoundError as e:
            if e.name == name:
                continue
            raise
        module.register(sub)
    return parser


def main(argv: list[str] | None = None) -> int:
    args = build_parser().parse_args(argv)
    try:
        return int(args.func(args) or 0)
    except KeyboardInterrupt:
        print("interrupted", file=sys.stderr)
        return 130
    except (FileNotFoundError, ValueError, KeyError) as e:
        print(f"trajbench {args.command}: error: {e}", file=sys.stderr)
        return 2


if __name__ == "__main__":
    sys.exit(main())
