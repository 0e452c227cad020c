"""What the training subcommands share: their run arguments, one rule for flags and key=value overrides, a
progress bar per step and one-line errors (not a subcommand)."""

from __future__ import annotations

import argparse
import sys


def positive_int(text: str) -> int:
    """argparse type: an integer >= 1 (so a bad value stops before any folder or bar exists)."""
    try:
        v = int(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"expected an integer >= 1, got {text!r}") from None
    if v < 1:
        raise argparse.ArgumentTypeError(f"expected an integer >= 1, got {v}")
    return v


def add_run_arguments(p, preset_help: str = "cpu-tiny | light | paper", preset_default: str | None = "cpu-tiny") -> None:
    """--shards, --out, --preset, --max-steps, --resume, --overwrite, --threads and key=value overrides."""
    p.add_argument("--shards", required=True, action="append", metavar="S[:REPEAT]",
                   help="a shard folder; repeat it to train on several at once (streams), PATH:REPEAT for a stream's "
                        "share of an epoch (0.25: a quarter of its samples, 2: each twice), or a mixture file MIX.json "
                        "(docs/training.md, streams); validation and previews read the first")
    p.add_argument("--out", required=True)
    p.add_argument("--preset", default=preset_default, help=preset_help)
    p.add_argument("--max-steps", type=positive_int, default=None, help="stop after N optimizer steps (default: epochs decide)")
    p.add_argument("--resume", action="store_true",
                   help="continue OUT/checkpoints/last.pt exactly (on any number of ranks that divides the global "
                        "batch); --resume auto: continue it when it exists, else start (for requeued jobs)")
    p.add_argument("--overwrite", action="store_true", help="start again in an OUT that holds an earlier run")
    add_threads_argument(p)
    p.add_argument("overrides", nargs="*", help="config key=value overrides (unknown keys are errors)")


def add_threads_argument(p) -> None:
    p.add_argument("--threads", type=positive_int, default=None,
                   help="CPU threads of torch (default: the cores shared out over ranks and loader workers, or "
                        "OMP_NUM_THREADS); on a machine shared with another heavy job use 1-2: spinning OpenMP threads "
                        "slow both down many times")


def run_config(args, flags: dict, loss_preset: str | None = None, flag_names: dict | None = None):
    """The Config of a training command: preset, loss preset, then its flags as key=value (``flags``: config key ->
    the flag's value, None when not given; ``--max-steps`` and ``--threads`` are added here), then the overrides. A
    flag and an override that set one key to different values are refused: neither silently wins. ``flag_names``:
    config key -> the flag that sets it where the names differ (``subset``: ``--labels``), for the messages."""
    from visionpad.config import ConfigError, make_config, override_keys

    names = {k: f"--{k.replace('_', '-')}" for k in flags} | {"max_steps": "--max-steps", "threads": "--threads"}
    names |= flag_names or {}
    given = {k: v for k, v in {**flags, "max_steps": args.max_steps, "threads": args.threads}.items() if v is not None}
    try:
        cfg_flags = make_config(args.preset, [f"{k}={v}" for k, v in given.items()], loss_preset)
    except ConfigError as e:  # name the flag the user typed
        msg = str(e)
        for k in given:
            msg = msg.replace(f"{k!r}", f"{k!r} ({names[k]})")
        raise ConfigError(msg) from None
    cfg = make_config(args.preset, [f"{k}={v}" for k, v in given.items()] + list(args.overrides), loss_preset)
    clash = [k for k in given if k in override_keys(args.overrides) and getattr(cfg, k) != getattr(cfg_flags, k)]
    if clash:
        raise ConfigError("a flag and a key=value override disagree: " + ", ".join(
            f"{names[k]} {getattr(cfg_flags, k)} vs {k}={getattr(cfg, k)}" for k in clash))
    return cfg


def apply_threads(n) -> int:
    """Set torch's threads for a command that is not a training run (``--threads``, else the rule of
    ``visionpad.threads``) and log them; returns the number in use."""
    from visionpad import threads

    return threads.configure(0, n)


def resume_mode(args):
    """``--resume`` as run_training takes it: False, True, or "auto" for ``--resume auto`` (argparse hands the word
    ``auto`` to the overrides, since ``--resume`` alone may be followed by key=value overrides)."""
    if "auto" in args.overrides:
        if not args.resume:
            from visionpad.config import ConfigError

            raise ConfigError("'auto' is not key=value: did you mean --resume auto?")
        args.overrides = [o for o in args.overrides if o != "auto"]
        return "auto"
    return bool(args.resume)


def train_with_bar(desc: str, keys, train) -> int:
    """Run ``train(on_step) -> summary`` under a tqdm bar showing ``keys`` of each step's record; the
    project's own errors print as one line and exit 2; a run stopped by a preemption signal exits 75
    (``EXIT_PREEMPTED``) after its checkpoint is written."""
    from tqdm import tqdm

    from visionpad.config import ConfigError
    from visionpad.train.checkpoint import ResumeError
    from visionpad.train.encoder_init import InitError
    from visionpad.train.recipe import EXIT_PREEMPTED, NonFiniteError, Preempted
    from visionpad.train.run_folder import RunLocked

    bar = tqdm(desc=desc, unit="step")

    def on_step(step, total, rec):
        bar.total = total
        bar.n = step
        bar.set_postfix({k: f"{rec[k]:.4f}" for k in keys if k in rec} |
                        ({"samples/s": f"{rec['samples_per_s']:.2f}"} if "samples_per_s" in rec else {}), refresh=False)
        bar.refresh()

    try:
        summary = train(on_step)
    except Preempted as e:
        bar.close()
        print(f"preempted: {e}", file=sys.stderr)
        return EXIT_PREEMPTED
    except (ResumeError, NonFiniteError, InitError, ConfigError, RunLocked, ValueError) as e:
        bar.close()
        print(f"error: {e}", file=sys.stderr)
        return 2
    finally:
        bar.close()  # before any error line the caller prints
    print(f"done: {summary['steps']} steps, final loss {summary['final'].get('total', float('nan')):.4f}, "
          f"checkpoints in {summary['out']}/checkpoints")
    return 0
