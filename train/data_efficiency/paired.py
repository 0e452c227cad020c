"""Paired verdicts: per label fraction, pre-trained minus scratch for the same seed (the same label subset and head
initialisation), with a bootstrap interval over the val key frames and the seeds.

One bootstrap draw resamples the seeds with replacement and the val key frames with replacement (multinomial
weights, the same for every run: the arms are compared on the same drawn frames), re-scores every run of the
fraction on the drawn frames (the task's ``resampled``), and takes the mean over the drawn seeds of arm minus
scratch. The interval is the draws' central ``CONFIDENCE`` quantiles; its verdict is "helps" above 0, "hurts"
below, else no separable difference. A metric the task cannot re-score by frame (detection's NDS) rests on the
seeds alone, and says so: its interval is Student's t over the per-seed differences (a bootstrap of two or three
values would never cover 0 when they share a sign). ``frames only``: the same draws with every seed kept, the part
of the interval the val frames alone make; the report warns when it is wider than the seed spread the comparison
has to separate.
"""

from __future__ import annotations

import numpy as np

from ..tasks import get_task

DRAWS = 1000            # bootstrap draws: the 2.5 % / 97.5 % quantiles are stable to about 0.1 of a std
CONFIDENCE = 0.95
BOOTSTRAP_SEED = 0      # the draws are a function of this seed alone: the same results give the same intervals
# Student's t 97.5 % quantiles by degrees of freedom (1-30; the normal's 1.960 beyond): the seeds-only interval
T975 = (12.706, 4.303, 3.182, 2.776, 2.571, 2.447, 2.365, 2.306, 2.262, 2.228, 2.201, 2.179, 2.160, 2.145, 2.131,
        2.120, 2.110, 2.101, 2.093, 2.086, 2.080, 2.074, 2.069, 2.064, 2.060, 2.056, 2.052, 2.048, 2.045, 2.042)


def _value(x) -> float:
    return float("nan") if x is None else float(x)


def _by_seed(res: dict, frac: float, init: str) -> dict:
    return {r["seed"]: r for r in res["runs"] if r["fraction"] == frac and r["init"] == init}


def _frame_weights(frames: int, draws: int) -> np.ndarray:
    """[draws, frames] multinomial draws of the frames, a function of (BOOTSTRAP_SEED, frames, draws) alone."""
    return np.random.default_rng([BOOTSTRAP_SEED, frames]).multinomial(frames, np.full(frames, 1.0 / frames), size=draws)


def paired_difference(res: dict, key: str, metric: str, frac: float, init: str, base: str = "scratch",
                      draws: int = DRAWS, cache: dict | None = None) -> dict | None:
    """{"diff", "low", "high", "frames_low", "frames_high", "seeds", "frames", "by": "frames and seeds" |
    "seeds", "per_seed": [..]} of ``init`` minus ``base`` at ``frac`` on result view ``key``; None without a common
    seed. ``cache``: the runs' re-scored draws, shared between the comparisons of one report."""
    cache = {} if cache is None else cache
    task = get_task(res.get("options", {}).get("task", "detection"))
    a, b = _by_seed(res, frac, init), _by_seed(res, frac, base)
    seeds = sorted(set(a) & set(b))
    if not seeds:
        return None
    views = {(i, s): runs[s][key] for i, runs in ((init, a), (base, b)) for s in seeds}
    observed = {k: _value(task.table_columns(v).get(metric)) for k, v in views.items()}
    per_seed = [observed[(init, s)] - observed[(base, s)] for s in seeds]
    frames = {task.frames_of(v) for v in views.values()}
    first = next(iter(views.values()))
    by_frames = len(frames) == 1 and 0 not in frames and metric in task.resampled(first, np.ones(min(frames), np.int64))
    S, q = len(seeds), [(1 - CONFIDENCE) / 2, 1 - (1 - CONFIDENCE) / 2]
    if by_frames:
        F = frames.pop()
        weights = _frame_weights(F, draws)                                       # [draws, F]
        for k, v in views.items():
            ck = (key, metric, frac, *k, draws)
            if ck not in cache:
                cache[ck] = np.array([_value(task.resampled(v, w).get(metric)) for w in weights])
        d = np.stack([cache[(key, metric, frac, init, s, draws)] - cache[(key, metric, frac, base, s, draws)]
                      for s in seeds], 1)                                        # [draws, S] on the drawn frames
        seed_draws = np.random.default_rng([BOOTSTRAP_SEED, S]).integers(0, S, size=(draws, S))
        low, high = np.nanquantile(np.nanmean(np.take_along_axis(d, seed_draws, 1), 1), q)
        f_low, f_high = np.nanquantile(np.nanmean(d, 1), q)
    else:
        F = next(iter(frames)) if len(frames) == 1 else 0
        t = T975[S - 2] if 2 <= S <= len(T975) + 1 else 1.960
        half = t * float(np.std(per_seed, ddof=1)) / np.sqrt(S) if S > 1 else float("inf")
        low, high = float(np.mean(per_seed)) - half, float(np.mean(per_seed)) + half
        f_low = f_high = float("nan")
    return {"diff": float(np.mean(per_seed)), "low": float(low), "high": float(high), "frames_low": float(f_low),
            "frames_high": float(f_high), "seeds": S, "frames": F, "per_seed": per_seed,
            "by": "frames and seeds" if by_frames else "seeds"}


def verdict(p: dict, better: str = "helps", worse: str = "hurts") -> str:
    """"helps" (``better``) when the interval lies above 0, "hurts" (``worse``) below, else no separable difference;
    one seed gives no verdict (nothing tells the seed spread)."""
    if p["seeds"] < 2:
        return "one seed: no verdict"
    if p["low"] > 0:
        return better
    if p["high"] < 0:
        return worse
    return "no separable difference"


def frames_too_few(p: dict, spread: float) -> bool:
    """Whether the val frames alone leave an interval wider than ``spread`` (the arms' seed std added): the val
    split is then too small to separate what the seeds would."""
    return p["by"] == "frames and seeds" and (p["frames_high"] - p["frames_low"]) / 2 > spread
