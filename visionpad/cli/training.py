"""What the training subcommands share: a progress bar per step and one-line errors (not a subcommand)."""

from __future__ import annotations

import sys


def positive_int(text: str) -> int:
    """argparse type: an integer >= 1 (so a bad value stops before any folder or bar exists)."""
    import argparse

    try:
        v = int(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"expected an integer >= 1, got {text!r}") from None
    if v < 1:
        raise argparse.ArgumentTypeError(f"expected an integer >= 1, got {v}")
    return v


def add_run_arguments(p, preset_help: str = "cpu-tiny | light | paper") -> None:
    """--shards, --out, --preset, --max-steps, --resume, --overwrite and key=value overrides."""
    p.add_argument("--shards", required=True)
    p.add_argument("--out", required=True)
    p.add_argument("--preset", default="cpu-tiny", help=preset_help)
    p.add_argument("--max-steps", type=positive_int, default=None, help="stop after N optimizer steps (default: epochs decide)")
    p.add_argument("--resume", action="store_true", help="continue OUT/checkpoints/last.pt exactly")
    p.add_argument("--overwrite", action="store_true", help="start again in an OUT that holds an earlier run")
    add_threads_argument(p)
    p.add_argument("overrides", nargs="*", help="config key=value overrides (unknown keys are errors)")


def add_threads_argument(p) -> None:
    p.add_argument("--threads", type=positive_int, default=None,
                   help="CPU threads of torch (default: OMP_NUM_THREADS, else torch's own choice); on a machine "
                        "shared with another heavy job use 1-2: spinning OpenMP threads slow both down many times")


def apply_threads(n, num_workers: int = 0) -> int:
    """Record ``--threads`` for this command (None: the default rule of ``visionpad.threads``), set torch's
    threads by that rule and log them; returns the number in use."""
    from visionpad import threads

    threads.REQUESTED[:] = [n] if n is not None else []
    return threads.configure(num_workers)


def train_with_bar(desc: str, keys, train, threads=None) -> int:
    """Run ``train(on_step) -> summary`` under a tqdm bar showing ``keys`` of each step's record; the
    project's own errors print as one line and exit 2."""
    from tqdm import tqdm

    from visionpad.config import ConfigError
    from visionpad.train.checkpoint import ResumeError
    from visionpad.train.init import InitError
    from visionpad.train.loop import NonFiniteError

    from visionpad import threads as thread_budget

    thread_budget.REQUESTED[:] = [threads] if threads is not None else []  # the loop applies it (knows the workers)
    bar = tqdm(desc=desc, unit="step")

    def on_step(step, total, rec):
        bar.total = total
        bar.n = step
        bar.set_postfix({k: f"{rec[k]:.4f}" for k in keys if k in rec} |
                        ({"samples/s": f"{rec['samples_per_s']:.2f}"} if "samples_per_s" in rec else {}), refresh=False)
        bar.refresh()

    try:
        summary = train(on_step)
    except (ResumeError, NonFiniteError, InitError, ConfigError, ValueError) as e:
        bar.close()
        print(f"error: {e}", file=sys.stderr)
        return 2
    finally:
        bar.close()  # before any error line the caller prints
    print(f"done: {summary['steps']} steps, final loss {summary['final'].get('total', float('nan')):.4f}, "
          f"checkpoints in {summary['out']}/checkpoints")
    return 0
