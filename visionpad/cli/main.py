"""``visionpad <command>``: every subcommand explains itself with ``--help``."""

from __future__ import annotations

import argparse
import importlib
import logging
import sys

# subcommand -> (module in visionpad.cli, one-line help). A module defines add_arguments(parser) and
# run(args) -> int, and is imported only when its subcommand runs: `visionpad --help` imports no torch.
COMMANDS = {
    "synth": ("synth", "write the synthetic world in nuScenes layout"),
    "prep": ("prep", "nuScenes -> Arrow shards"),
    "shards": ("shards", "verify / info / dump a shard folder"),
    "pretrain": ("pretrain", "self-supervised pre-training"),
    "finetune": ("finetune", "fine-tune on a downstream task (detection) with a label fraction"),
    "evaluate": ("evaluate", "depth / image / velocity metrics, or nuScenes detection NDS/mAP, of a checkpoint"),
    "render": ("render", "export rendered RGB and depth"),
    "demo": ("demo", "synth -> prep -> pretrain -> evaluate -> report.md"),
    "data-efficiency": ("data_efficiency", "pre-trained vs scratch detection at 10/25/50/100 % labels -> report.md"),
}


def build_parser(command: str | None = None) -> argparse.ArgumentParser:
    """The parser, with the arguments of ``command`` only (the others list their names and help)."""
    p = argparse.ArgumentParser(
        prog="visionpad",
        description="VisionPAD toolkit: synthetic nuScenes world, nuScenes -> Arrow shards, "
                    "self-supervised 3D Gaussian pre-training, detection fine-tuning.")
    p.add_argument("-v", "--verbose", action="store_true", help="debug logging")
    sub = p.add_subparsers(dest="command", metavar="COMMAND")
    for name, (mod, help_) in COMMANDS.items():
        if name != command:
            sub.add_parser(name, help=help_)
            continue
        m = importlib.import_module(f"visionpad.cli.{mod}")
        sp = sub.add_parser(name, help=help_, description=m.__doc__,
                            formatter_class=argparse.RawDescriptionHelpFormatter)
        m.add_arguments(sp)
        sp.set_defaults(_run=m.run)
    return p


def _command_of(argv) -> str | None:
    for a in argv:
        if not a.startswith("-"):
            return a if a in COMMANDS else None
    return None


def main(argv=None) -> int:
    argv = sys.argv[1:] if argv is None else list(argv)
    parser = build_parser(_command_of(argv))
    args = parser.parse_args(argv)
    logging.basicConfig(level=logging.DEBUG if args.verbose else logging.INFO,
                        format="%(asctime)s %(levelname)s %(name)s: %(message)s")
    if not getattr(args, "_run", None):
        parser.print_help()
        return 2
    return int(args._run(args) or 0)


if __name__ == "__main__":
    sys.exit(main())
