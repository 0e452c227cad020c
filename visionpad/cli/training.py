"""What the training subcommands share: a progress bar per step and one-line errors (not a subcommand)."""

from __future__ import annotations

import sys


def train_with_bar(desc: str, keys, train) -> int:
    """Run ``train(on_step) -> summary`` under a tqdm bar showing ``keys`` of each step's record; the
    project's own errors print as one line and exit 2."""
    from tqdm import tqdm

    from visionpad.config import ConfigError
    from visionpad.train.checkpoint import ResumeError
    from visionpad.train.init import InitError
    from visionpad.train.loop import NonFiniteError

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
    bar.close()
    print(f"done: {summary['steps']} steps, final loss {summary['final'].get('total', float('nan')):.4f}, "
          f"checkpoints in {summary['out']}/checkpoints")
    return 0
