"""schedule=converge: a long fixed budget, validated on held-out train scenes, and whether a run's curve flattened."""

from __future__ import annotations

import json
from pathlib import Path

from visionpad.shards.splits import HOLDOUT

from .. import build
from ..checkpoint import load_checkpoint
from ..tasks import get_task

# a run has converged when the held-out validations of its last CONVERGED_SHARE of steps lie within the task's
# tolerance of each other (``converged_tol``: the curve has flattened), in its validator's metric
CONVERGED_SHARE = 0.2


def validation_curve(metrics_path: Path, key: str) -> list:
    """[(step, value)] of the validations logged in a run's metrics.jsonl."""
    rows = [json.loads(line) for line in Path(metrics_path).read_text().splitlines() if line]
    return [(int(r["step"]), float(r[key])) for r in rows if key in r]


def flattened(curve: list, steps: int, tol: float) -> bool:
    """Whether the validations in the last CONVERGED_SHARE of ``steps`` span less than ``tol`` (at least two)."""
    tail = [v for s, v in curve if s >= (1 - CONVERGED_SHARE) * steps]
    return len(tail) >= 2 and max(tail) - min(tail) < tol


def converge_values(steps: int, eval_every: int, patience: int, holdout: int) -> dict:
    """The fine-tune keys of schedule=converge: a long fixed budget (cosine over it), validated every ``eval_every``
    steps on ``holdout`` train scenes held out of the fine-tune (best.pt chosen on them), early stopping."""
    return {"max_steps": steps, "schedule_steps": steps, "eval_every": eval_every, "eval_split": "holdout",
            "holdout_scenes": holdout, "early_stop_patience": patience}


def converge_record(task: str, cfg, shards: str, run_dir: Path, summary: dict) -> dict:
    """What a converged run reports beside its val metrics: the held-out curve, the chosen step (best.pt), whether
    it stopped early and whether its curve flattened (the task's ``converged_tol``), and the held-out scenes."""
    t = get_task(task)
    curve = validation_curve(Path(run_dir) / "metrics.jsonl", t.validator.metric)
    best = load_checkpoint(Path(run_dir) / "checkpoints" / "best.pt")
    with build.holdout_split(cfg, shards):  # how many key frames the selection rests on
        frames = build.dataset(cfg, shards, "evaluate", fields=t.dataset_fields(cfg), split=HOLDOUT).num_samples
    return {"best_step": int(best["step"]), "stopped_early": summary["stopped_early"], "val_curve": curve,
            "converged": flattened(curve, summary["steps"], t.converged_tol),
            "holdout": build.holdout_names(cfg, shards), "holdout_frames": int(frames)}
