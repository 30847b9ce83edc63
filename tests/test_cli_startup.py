"""The command line's help costs no heavy import (issue 23): every sub-command's module
imports torch, scipy and matplotlib only where its work starts."""

from __future__ import annotations

import subprocess
import sys

HEAVY = ("torch", "scipy", "matplotlib")

# In a fresh interpreter: every command path's --help (sub-commands' own sub-commands
# too, found from the parsers), then which heavy modules were imported on the way.
PROBE = """
import argparse, contextlib, io, sys
from trajbench.cli.cli import COMMANDS, build_parser, main

def paths(parser, prefix):
    yield prefix
    for action in parser._actions:
        if isinstance(action, argparse._SubParsersAction):
            for name, sub in action.choices.items():
                yield from paths(sub, prefix + [name])

seen = []
for argv in [[]] + [p for c in COMMANDS for p in paths(build_parser(c), [])]:
    if argv in seen:
        continue
    seen.append(argv)
    with contextlib.redirect_stdout(io.StringIO()) as out:
        try:
            main(argv + ["--help"])
        except SystemExit as e:
            assert e.code == 0, (argv, e.code)
    assert "usage:" in out.getvalue(), argv
print(len(seen), " ".join(sorted({m.split(".")[0] for m in sys.modules} & set(HEAVY))))
"""


def test_help_of_every_command_imports_nothing_heavy():
    code = f"HEAVY = {HEAVY!r}\n{PROBE}"
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, check=True)
    count, _, heavy = out.stdout.strip().partition(" ")
    from trajbench.cli.cli import COMMANDS

    assert int(count) > len(COMMANDS)  # the top level, each command, `data fetch`/`verify`
    assert heavy == "", f"--help imported {heavy}"
