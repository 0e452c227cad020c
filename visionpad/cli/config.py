"""Show the configuration: every key of a preset with its value and what it means.

  visionpad config show [--preset cpu-tiny|light|paper] [--loss-preset paper|released-code] [key=value ...]

Any key can be set on the training commands as key=value (unknown keys are errors that suggest close names).
"""

from __future__ import annotations

import sys


def add_arguments(p):
    sub = p.add_subparsers(dest="action", required=True, metavar="ACTION")
    show = sub.add_parser("show", help="print every key, its value and its meaning")
    show.add_argument("--preset", default="cpu-tiny", help="cpu-tiny | light | paper")
    show.add_argument("--loss-preset", default=None, help="paper | released-code")
    show.add_argument("overrides", nargs="*", help="key=value overrides, applied as the training commands apply them")


def run(args) -> int:
    from visionpad.config import ConfigError, make_config
    from visionpad.config_doc import describe

    try:
        cfg = make_config(args.preset, args.overrides, args.loss_preset)
    except ConfigError as e:
        print(f"error: {e}", file=sys.stderr)
        return 2
    try:
        print(describe(cfg))
    except BrokenPipeError:  # `| head` closed the pipe: not an error
        sys.stderr.close()
    return 0
