"""The paper's ablation (Models A-D and the full model) on the synthetic world, >= 3 seeds.

  python benchmarks/ablation.py --shards S [--steps 150 --seeds 0,1,2 --out runs/ablation]

Each variant is pre-trained on the mini_train scenes with the same data and seeds, then evaluated on
the held-out mini_val scenes. Results (mean +- std over seeds) print as a Markdown table; per-run
JSON stays in OUT so an interrupted sweep continues where it stopped.
"""

from __future__ import annotations

import argparse
import json
import sys
import time
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parent))
from common import machine  # noqa: E402

from visionpad.config import make_config  # noqa: E402
from visionpad.train.evaluate import evaluate  # noqa: E402
from visionpad.train.pretrain import run_pretrain  # noqa: E402

VARIANTS = {
    "A (3DGS decoder only)": ["opacity_filter=false", "use_velocity=false", "use_photometric=false"],
    "B (+ opacity filter)": ["use_velocity=false", "use_photometric=false"],
    "C (B + velocity)": ["use_photometric=false"],
    "D (B + photometric)": ["use_velocity=false"],
    "full (B + velocity + photometric)": [],
}


def main():
    ap = argparse.ArgumentParser()
    ap.add_argument("--shards", required=True)
    ap.add_argument("--steps", type=int, default=150)
    ap.add_argument("--seeds", default="0,1,2")
    ap.add_argument("--out", default="runs/ablation")
    ap.add_argument("--loss-preset", default="released-code", help="the demo's weights by default")
    a = ap.parse_args()
    out = Path(a.out)
    seeds = [int(s) for s in a.seeds.split(",")]
    rows = {}
    for name, ov in VARIANTS.items():
        for seed in seeds:
            tag = f"{name.split()[0]}_s{seed}"
            res_path = out / f"{tag}.json"
            if not res_path.exists():
                cfg = make_config("cpu-tiny", ov + ["train_split=mini_train", f"max_steps={a.steps}",
                                                    f"schedule_steps={a.steps}", f"seed={seed}", "preview_every=0"],
                                  loss_preset=a.loss_preset)
                t = time.time()
                run_pretrain(cfg, a.shards, str(out / tag), resume=(out / tag / "checkpoints" / "last.pt").exists())
                res = evaluate(out / tag / "checkpoints" / "last.pt", a.shards, split="mini_val")
                res["train_seconds"] = time.time() - t
                res_path.write_text(json.dumps(res))
            rows.setdefault(name, []).append(json.loads(res_path.read_text()))

    def ms(vals):
        vals = [v for v in vals if v is not None]
        return f"{np.mean(vals):.3f} ± {np.std(vals):.3f}" if vals else "n/a"

    print(f"machine: {machine()}; {a.steps} steps per run, seeds {seeds}, cpu-tiny, loss preset {a.loss_preset}, "
          f"eval on mini_val\n")
    print("| model | AbsRel LiDAR | AbsRel exact GT | RMSE LiDAR m | d<1.25 LiDAR | PSNR dB | vel EPE moving m/s | vel EPE static m/s |")
    print("|---|---|---|---|---|---|---|---|")
    for name, rs in rows.items():
        g = lambda f: ms([f(r) for r in rs])
        print(f"| {name} | {g(lambda r: r['depth_lidar']['metric']['abs_rel'])} | "
              f"{g(lambda r: r.get('depth_exact', {}).get('metric', {}).get('abs_rel'))} | "
              f"{g(lambda r: r['depth_lidar']['metric']['rmse'])} | {g(lambda r: r['depth_lidar']['metric']['a1'])} | "
              f"{g(lambda r: r['image']['psnr'])} | {g(lambda r: r.get('velocity', {}).get('epe_dynamic'))} | "
              f"{g(lambda r: r.get('velocity', {}).get('epe_static'))} |")
    zero = [r["velocity"]["epe_dynamic_zero_baseline"] for rs in rows.values() for r in rs if r.get("velocity")]
    if zero:
        print(f"\nzero-velocity baseline EPE on moving voxels: {np.mean(zero):.3f} m/s")


if __name__ == "__main__":
    main()
