"""docs/cli.md: every subcommand's ``--help``, generated (``python -m visionpad.cli.reference > docs/cli.md``; a
test keeps the page equal to this output)."""

from __future__ import annotations

import argparse
import os

from visionpad.cli.main import COMMANDS, build_parser

WIDTH = 110  # the help's line width on the page (argparse reads COLUMNS)


def _subparser(command: str) -> argparse.ArgumentParser:
    p = build_parser(command)
    return next(a for a in p._actions if isinstance(a, argparse._SubParsersAction)).choices[command]


def markdown() -> str:
    old = os.environ.get("COLUMNS")
    os.environ["COLUMNS"] = str(WIDTH)
    try:
        out = ["# Command line", "",
               "Generated from the commands' own help (`python -m visionpad.cli.reference > docs/cli.md`): "
               "`visionpad --help` and `visionpad COMMAND --help` print the same. The training commands also take config "
               "`key=value` overrides ([configuration](configuration.md)); a command's options and overrides are read "
               "wherever they stand on the line.",
               "", "| command | what it does |", "|---|---|"]
        out += [f"| [`{name}`](#visionpad-{name}) | {help_.replace('%%', '%')} |" for name, (_, help_) in COMMANDS.items()]
        for name in COMMANDS:
            text = _subparser(name).format_help()
            out += ["", f"## visionpad {name}", "", "```text", text.rstrip(), "```"]
        return "\n".join(out) + "\n"
    finally:
        if old is None:
            os.environ.pop("COLUMNS", None)
        else:
            os.environ["COLUMNS"] = old


if __name__ == "__main__":
    print(markdown(), end="")
