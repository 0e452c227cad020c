"""``visionpad <command>``: every subcommand explains itself with ``--help``."""

from __future__ import annotations

import argparse
import importlib
import logging
import sys

from visionpad import __version__
from visionpad.cli import INVOCATION
from visionpad.safe_paths import redact_text
from visionpad.train.tasks import finetune_task_names

_DOWNSTREAM = ", ".join(finetune_task_names())  # the registry's names: listing them imports no task
# subcommand -> (module in visionpad.cli, one-line help). A module defines add_arguments(parser) and
# run(args) -> int, and is imported only when its subcommand runs: `visionpad --help` imports no torch.
COMMANDS = {
    "synth": ("synth", "write the synthetic world in nuScenes layout"),
    "prep": ("prep", "nuScenes -> Arrow shards"),
    "shards": ("shards", "verify / info / dump a shard folder"),
    "pretrain": ("pretrain", "self-supervised pre-training"),
    "finetune": ("finetune", f"fine-tune on a downstream task ({_DOWNSTREAM}) with a label fraction"),
    "evaluate": ("evaluate", f"a checkpoint's metrics: depth / image / velocity of pre-training, or a downstream task's "
                             f"({_DOWNSTREAM})"),
    "render": ("render", "export rendered RGB and depth"),
    "view": ("view", "a scene (and a checkpoint's renders, Gaussians, velocity) as a Rerun recording"),
    "export": ("export", "a pre-trained encoder as safetensors + a model card, for finetune --init"),
    "demo": ("demo", "synth -> prep -> pretrain -> evaluate -> report.md"),
    "data-efficiency": ("data_efficiency", f"pre-trained vs scratch ({_DOWNSTREAM}) at 10/25/50/100 %% of the labels"),
    "config": ("config", "show every config key of a preset with its value and meaning"),
}


def build_parser(command: str | None = None) -> argparse.ArgumentParser:
    """The parser, with the arguments of ``command`` only (the others list their names and help)."""
    p = argparse.ArgumentParser(
        prog="visionpad",
        description="VisionPAD toolkit: synthetic nuScenes world, nuScenes -> Arrow shards, "
                    f"self-supervised 3D Gaussian pre-training, fine-tuning on {_DOWNSTREAM}.")
    p.add_argument("-v", "--verbose", action="store_true", help="debug logging")
    p.add_argument("--version", action="version", version=f"visionpad {__version__}")
    sub = p.add_subparsers(dest="command", metavar="COMMAND")
    for name, (mod, help_) in COMMANDS.items():
        if name != command:
            sub.add_parser(name, help=help_)
            continue
        m = importlib.import_module(f"visionpad.cli.{mod}")
        sp = sub.add_parser(name, help=help_, description=m.__doc__,
                            formatter_class=HelpFormatter)
        m.add_arguments(sp)
        _show_defaults(sp)
        sp.set_defaults(_run=m.run)
    return p


class HelpFormatter(argparse.RawDescriptionHelpFormatter):
    """Module docstrings as written, and every option's default in its help."""

    def _get_help_string(self, action):
        h = action.help or ""
        if action.option_strings and action.default not in (None, False, argparse.SUPPRESS) and "%(default)" not in h:
            h += (" " if h else "") + "(default: %(default)s)"
        return h


def _show_defaults(parser: argparse.ArgumentParser) -> None:
    """Options written without help still show their default (argparse prints help text only when there is some)."""
    for a in parser._actions:
        if a.help is None and a.option_strings and a.default not in (None, False, argparse.SUPPRESS):
            a.help = "(default: %(default)s)"


class TqdmLogHandler(logging.StreamHandler):
    """Log lines written through tqdm, so that they never break a progress bar."""

    def emit(self, record):
        try:
            from tqdm import tqdm

            tqdm.write(redact_text(self.format(record)), file=sys.stderr)
        except Exception:  # noqa: BLE001 - logging must never raise
            self.handleError(record)


def _command_of(argv) -> str | None:
    for a in argv:
        if not a.startswith("-"):
            return a if a in COMMANDS else None
    return None


def refuse_repeated(sub: argparse.ArgumentParser, words: list[str]) -> None:
    """An option that takes one value given twice (``--out A --out B``) is an error naming it: argparse
    would keep the last and drop the others without a word. Repeatable options (``--arm``) are not counted."""
    seen: dict = {}
    for w in words:
        if not w.startswith("--"):
            continue
        a = sub._option_string_actions.get(w.split("=", 1)[0])
        if a is not None and isinstance(a, (argparse._StoreAction, argparse._StoreTrueAction,
                                             argparse._StoreFalseAction, argparse._StoreConstAction)):
            seen.setdefault(a.dest, []).append(w.split("=", 1)[0])
    twice = {d: ws for d, ws in seen.items() if len(ws) > 1}
    if twice:
        ws = next(iter(twice.values()))
        sub.error(f"{ws[0]} given {len(ws)} times: give it once (a repeated option is never dropped silently)")


def parse(argv: list[str]) -> tuple[argparse.ArgumentParser, argparse.Namespace]:
    """(parser, arguments) of a command line. A subcommand's options and its positionals (``key=value`` overrides
    among them) are read wherever they stand (argparse's intermixed parsing): requeue scripts write them in every
    order. Only a subcommand with subcommands of its own (``config show``) is read by the plain parser."""
    command = _command_of(argv)
    parser = build_parser(command)
    if command is None:
        return parser, parser.parse_args(argv)
    sub = next(a for a in parser._actions if isinstance(a, argparse._SubParsersAction)).choices[command]
    if any(isinstance(a, argparse._SubParsersAction) for a in sub._actions):
        return parser, parser.parse_args(argv)
    i = argv.index(command)
    top = parser.parse_args(argv[:i])  # the options before the subcommand: -v
    refuse_repeated(sub, argv[i + 1:])
    args = sub.parse_intermixed_args(argv[i + 1:])
    args.verbose, args.command = top.verbose, command
    INVOCATION["argv"] = argv[i + 1:]  # the subcommand's own words, as given (data-efficiency --plan repeats them)
    return parser, args


def main(argv=None) -> int:
    argv = sys.argv[1:] if argv is None else list(argv)
    parser, args = parse(argv)
    handler = TqdmLogHandler()
    handler.setFormatter(logging.Formatter("%(asctime)s %(levelname)s %(name)s: %(message)s"))
    logging.basicConfig(level=logging.DEBUG if args.verbose else logging.INFO, handlers=[handler])
    if not getattr(args, "_run", None):
        parser.print_help()
        return 2
    try:
        return int(args._run(args) or 0)
    except Exception as e:  # noqa: BLE001 - the project's own errors, and a full disk, are one line
        line = one_line_error(e)
        if line is None:
            raise
        print(f"error: {redact_text(line)}", file=sys.stderr)
        return 2


def one_line_error(e: BaseException) -> str | None:
    """The message of an error this toolkit raised on purpose (its own exception classes: bad input, a corrupt
    file, a refused resume), or of a full disk; None for anything else (a bug: its traceback is shown)."""
    import errno

    if isinstance(e, OSError) and e.errno == errno.ENOSPC:
        return (f"no space left on device while writing {e.filename or 'a file'}; "
                "files already written were not changed (every write is temp + rename)")
    if type(e).__module__.startswith("visionpad."):
        return str(e)
    return None


if __name__ == "__main__":
    sys.exit(main())
