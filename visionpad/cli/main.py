"""``visionpad <command>``: every subcommand explains itself with ``--help``."""

from __future__ import annotations

import argparse
import importlib
import logging
import sys

# subcommand -> module in visionpad.cli (each defines add_arguments(parser) and run(args) -> int)
COMMANDS = {
    "synth": "synth",
    "prep": "prep",
    "shards": "shards",
    "pretrain": "pretrain",
    "finetune": "finetune",
    "evaluate": "evaluate",
    "render": "render",
    "demo": "demo",
    "data-efficiency": "data_efficiency",
}


def build_parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(
        prog="visionpad",
        description="VisionPAD toolkit: synthetic nuScenes world, nuScenes -> Arrow shards, "
                    "self-supervised 3D Gaussian pre-training.")
    p.add_argument("-v", "--verbose", action="store_true", help="debug logging")
    sub = p.add_subparsers(dest="command", metavar="COMMAND")
    for name, mod in COMMANDS.items():
        m = importlib.import_module(f"visionpad.cli.{mod}")
        sp = sub.add_parser(name, help=m.HELP, description=m.__doc__,
                            formatter_class=argparse.RawDescriptionHelpFormatter)
        m.add_arguments(sp)
        sp.set_defaults(_run=m.run)
    return p


def main(argv=None) -> int:
    parser = build_parser()
    args = parser.parse_args(argv)
    logging.basicConfig(level=logging.DEBUG if args.verbose else logging.INFO,
                        format="%(asctime)s %(levelname)s %(name)s: %(message)s")
    if not getattr(args, "_run", None):
        parser.print_help()
        return 2
    return int(args._run(args) or 0)


if __name__ == "__main__":
    sys.exit(main())
