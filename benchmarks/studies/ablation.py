"""The paper's ablation (Models A-D and the full model) on the synthetic world, >= 3 seeds, judged by
rendered depth and, with --downstream F, by detection NDS/mAP after fine-tuning (the paper's measure).

  python -m benchmarks.studies.ablation --shards S [--steps 150 --seeds 0,1,2 --out runs/ablation]
  python -m benchmarks.studies.ablation --shards S --downstream 0.25 [--finetune-epochs 3]   # + detection
  python -m benchmarks.studies.ablation --shards S --inputs [--downstream 0.25]   # the paper's CS and C+L rows
  python -m benchmarks.studies.ablation --shards S --downstream 0.25 --converge   # fine-tunes run to convergence

Each variant is pre-trained on the train scenes of the shards' version (mini_train / train) with the
same data and seeds, then evaluated on the held-out val scenes (mini_val / val). --downstream F then
fine-tunes detection from each pre-trained encoder with the fraction F of the labelled train scenes
(same schedule, same seed) and scores it with the devkit on the val scenes; two more variants run
with ``vel_isolated=false`` (the public code: L_vel also trains the volume), because under the
paper's isolation L_vel cannot change the encoder. Results (mean +- std over seeds) print as Markdown
tables; per-run JSON stays in OUT so an interrupted sweep continues where it stopped.

--inputs runs, instead of Models A-D, the full model against its two input/supervision variants of the paper's
detection table: three input frames (the current one and two historical camera sweeps, "CS") and LiDAR depth
supervision during pre-training ("C+L", ``w_lidar_depth``); the fine-tune keeps the pre-trained model's
``input_frames``.
"""

from __future__ import annotations

import argparse
import time
from pathlib import Path

import numpy as np

from benchmarks.common import machine

from visionpad.config import make_config
from visionpad.train.tasks.pretrain.evaluation import evaluate
from visionpad.shards.splits import default_splits
from visionpad.io_utils import cached_json
from visionpad.train.pretrain import run_pretrain
from visionpad.train.data_efficiency import ExperimentOptions, converge_record, converge_values
from visionpad.train.recipe import NonFiniteError

VARIANTS = {
    "A (3DGS decoder only)": ["opacity_filter=false", "use_velocity=false", "use_photometric=false"],
    "B (+ opacity filter)": ["use_velocity=false", "use_photometric=false"],
    "C (B + velocity)": ["use_photometric=false"],
    "D (B + photometric)": ["use_velocity=false"],
    "full (B + velocity + photometric)": [],
}
LIDAR_WEIGHT = 0.05  # the C+L term is an L1 in metres against image terms of ~0.1: this puts it at their scale
INPUT_VARIANTS = {
    "full (1 frame, camera only)": [],
    "full + CS (3 input frames)": ["input_frames=3"],
    f"full + C+L (w_lidar_depth={LIDAR_WEIGHT})": [f"w_lidar_depth={LIDAR_WEIGHT}"],
}
RENDERER_VARIANTS = {  # --renderers: the paper's Table 5 (Gaussian primitives) and Table 7 (renderers), each row one
    # pre-training config (the data-efficiency experiment's recipe: DEMO_RECIPE, its loss preset); the volume rows
    # last (12x the cost per step)
    "VisionPAD Gaussians (T7 27.3/26.5; T5 offsets s=0.25, scale [0.1,0.5])": [],
    "absolute means (T5 26.8/25.9)": ["gs_mean=absolute"],
    "offsets s=0.5 (T5 27.2/26.5)": ["offset_scale=0.5"],
    "fixed scale 0.4 (T5 26.9/25.3)": ["gs_scale=fixed", "gs_fixed_scale=0.4"],
    "scale [0.2,0.8] (T5 26.8/26.1)": ["scale_min=0.2", "scale_max=0.8"],
    "fixed identity rotation (T5 27.2/26.7)": ["gs_rotation=fixed"],
    "2 Gaussians per anchor (T5 NDS -0.1)": ["gs_per_anchor=2"],
    "UniPAD-style volume rendering, image only (T7 22.3/18.3)": [
        "decoder=volume", "use_velocity=false", "use_photometric=false", "w_smooth=0"],
    "volume + voxel velocity + photometric (T7 25.6/23.3)": ["decoder=volume"],
}
SHARED_GRADIENT_VARIANTS = {  # --downstream only: L_vel reaches the volume and the decoder
    "C' (C, vel_isolated=false)": ["use_photometric=false", "vel_isolated=false"],
    "full' (full, vel_isolated=false)": ["vel_isolated=false"],
}


def main():
    ap = argparse.ArgumentParser()
    ap.add_argument("--shards", required=True)
    ap.add_argument("--steps", type=int, default=150)
    ap.add_argument("--seeds", default="0,1,2")
    ap.add_argument("--out", default="runs/ablation")
    ap.add_argument("--loss-preset", default="released-code", help="the demo's weights by default")
    ap.add_argument("--downstream", type=float, default=None, help="label fraction of the detection fine-tune")
    ap.add_argument("--finetune-epochs", type=int, default=3)
    ap.add_argument("--inputs", action="store_true", help="the full model vs 3 input frames (CS) and LiDAR depth (C+L)")
    ap.add_argument("--renderers", action="store_true",
                    help="the paper's renderer comparison (Table 7: UniPAD-style volume rendering vs Gaussians) and "
                         "Gaussian-primitive variants (Table 5), with the data-efficiency experiment's recipe")
    ap.add_argument("--converge", action="store_true",
                    help="--downstream fine-tunes to convergence (the data-efficiency experiment's --schedule converge: "
                         "up to --converge-steps, validated on held-out train scenes, best.pt scored on val) instead of "
                         "--finetune-epochs")
    ap.add_argument("--converge-steps", type=int, default=ExperimentOptions.converge_steps)
    ap.add_argument("--variants", default=None,
                    help="comma-separated row numbers (0 = the first row of the chosen table) to run, e.g. to split a "
                         "sweep between processes (default: every row)")
    ap.add_argument("--pretrain-seed", type=int, default=None,
                    help="pre-train each variant once with this seed and fine-tune it with every --seeds seed "
                         "(default: one pre-training per seed)")
    a = ap.parse_args()
    out = Path(a.out)
    out.mkdir(parents=True, exist_ok=True)
    seeds = [int(s) for s in a.seeds.split(",")]
    train_split, val_split = default_splits(a.shards)
    recipe = []
    if a.inputs:
        variants = INPUT_VARIANTS
    elif a.renderers:
        from visionpad.train.demo_recipe import DEMO_RECIPE

        variants, recipe = RENDERER_VARIANTS, list(DEMO_RECIPE)
    else:
        variants = {**VARIANTS, **(SHARED_GRADIENT_VARIANTS if a.downstream else {})}
    rows, det_rows = {}, {}
    numbers = [str(i) for i in range(len(variants))]
    chosen = numbers if a.variants is None else a.variants.split(",")
    if not set(chosen) <= set(numbers):
        ap.error(f"--variants: comma-separated row numbers 0-{len(variants) - 1} expected, got {a.variants!r}")
    for row, (name, ov) in enumerate(variants.items()):
        if str(row) not in chosen:
            continue
        for seed in seeds:
            pseed = seed if a.pretrain_seed is None else a.pretrain_seed
            tag = (f"inputs{row}_s{pseed}" if a.inputs
                   else f"renderers{row}_s{pseed}" if a.renderers
                   else f"{name.split()[0].replace(chr(39), 'p')}_s{pseed}")
            dtag = (tag if a.pretrain_seed is None else f"{tag}_ft{seed}") + ("_conv" if a.converge else "")

            def pretrain_and_depth(ov=ov, seed=pseed, tag=tag):
                cfg = make_config("cpu-tiny", recipe + ov + [f"train_split={train_split}", f"max_steps={a.steps}",
                                                    f"schedule_steps={a.steps}", f"seed={seed}", "preview_every=0"],
                                  loss_preset=a.loss_preset)
                t = time.time()
                try:
                    run_pretrain(cfg, a.shards, str(out / tag),
                                 resume=(out / tag / "checkpoints" / "last.pt").exists(), overwrite=True)
                except NonFiniteError as e:  # a variant that diverges is a result: recorded, the sweep goes on
                    return {"diverged": str(e)}
                res = evaluate(out / tag / "checkpoints" / "last.pt", a.shards, split=val_split)
                res["train_seconds"] = time.time() - t
                return res

            if a.pretrain_seed is None or seed == seeds[0]:
                rows.setdefault(name, []).append(cached_json(out / f"{tag}.json", pretrain_and_depth))
            if a.downstream and "diverged" not in rows.get(name, [{}])[0]:
                def detection(seed=seed, tag=tag, dtag=dtag):
                    from visionpad.train.tasks.detection.task import evaluate_detection
                    from visionpad.train.finetune import run_finetune

                    rd = out / f"{dtag}_det{a.downstream:g}"
                    frames = [x for x in ov if x.startswith("input_frames=")]  # the encoder's inputs carry over
                    e = ExperimentOptions
                    sched = (converge_values(a.converge_steps, e.converge_eval_every, e.converge_patience,
                                             e.holdout_scenes) if a.converge else {"epochs": a.finetune_epochs})
                    cfg = make_config("cpu-tiny", frames, values=dict(
                        task="detection", init=str(out / tag / "checkpoints" / "last.pt"), subset=a.downstream,
                        seed=seed, train_split=train_split, **sched, preview_every=0, bev_rot_deg=10.0, bev_flip=True))
                    s = run_finetune(cfg, a.shards, str(rd), resume=(rd / "checkpoints" / "last.pt").exists(),
                                     overwrite=True)
                    ck = rd / "checkpoints" / ("best.pt" if a.converge else "last.pt")
                    r = evaluate_detection(ck, a.shards, val_split, pictures=0)
                    extra = {"steps": s["steps"], **converge_record("detection", cfg, a.shards, rd, s)} if a.converge else {}
                    return {"official": r["official"], "clipped": r["clipped"], **extra}

                det_rows.setdefault(name, []).append(cached_json(out / f"{dtag}_det{a.downstream:g}.json", detection))

    def ms(vals):
        vals = [v for v in vals if v is not None]
        return f"{np.mean(vals):.3f} ± {np.std(vals):.3f}" if vals else "n/a"

    print(f"machine: {machine()}; {a.steps} steps per run, seeds {seeds}, cpu-tiny, loss preset {a.loss_preset}, "
          f"eval on {val_split}\n")
    print("| model | AbsRel LiDAR | AbsRel exact GT | RMSE LiDAR m | d<1.25 LiDAR | PSNR dB | vel EPE moving m/s "
          "| vel EPE static m/s | s per pre-training step (incl. its val evaluation) |")
    print("|---|---|---|---|---|---|---|---|---|")
    for name, rs in rows.items():
        if "diverged" in rs[0]:
            print(f"| {name} | diverged: {rs[0]['diverged']} |")
            continue
        g = lambda f: ms([f(r) for r in rs])
        print(f"| {name} | {g(lambda r: r['depth_lidar']['metric']['abs_rel'])} | "
              f"{g(lambda r: r.get('depth_exact', {}).get('metric', {}).get('abs_rel'))} | "
              f"{g(lambda r: r['depth_lidar']['metric']['rmse'])} | {g(lambda r: r['depth_lidar']['metric']['a1'])} | "
              f"{g(lambda r: r['image']['psnr'])} | {g(lambda r: r.get('velocity', {}).get('epe_dynamic'))} | "
              f"{g(lambda r: r.get('velocity', {}).get('epe_static'))} | {g(lambda r: r['train_seconds'] / a.steps)} |")
    zero = [r["velocity"]["epe_dynamic_zero_baseline"] for rs in rows.values() for r in rs if r.get("velocity")]
    if zero:
        print(f"\nzero-velocity baseline EPE on moving voxels: {np.mean(zero):.3f} m/s")
    if det_rows:
        how = (f"to convergence (up to {a.converge_steps} steps, best.pt chosen on {ExperimentOptions.holdout_scenes} "
               f"held-out {train_split} scenes)" if a.converge else f"{a.finetune_epochs} epochs")
        print(f"\nDetection after fine-tuning with {a.downstream:g} of the labelled {train_split} scenes, {how}, "
              f"scored on {val_split} (devkit; ranges clipped to the grid / as defined):\n")
        print("| model | NDS clipped | mAP clipped | NDS official | mAP official | mAOE clipped rad |"
              + (" chosen step / steps run, converged |" if a.converge else ""))
        print("|---|---|---|---|---|---|" + ("---|" if a.converge else ""))
        for name, rs in det_rows.items():
            g = lambda k, m: ms([r[k][m] for r in rs])
            conv = (" " + ", ".join(f"{r['best_step']}/{r['steps']}{'' if r['converged'] else ' (not flat)'}"
                                    for r in rs) + " |") if a.converge else ""
            print(f"| {name} | {g('clipped', 'nds')} | {g('clipped', 'map')} | {g('official', 'nds')} | "
                  f"{g('official', 'map')} | {ms([r['clipped']['tp_errors']['orient_err'] for r in rs])} |" + conv)


if __name__ == "__main__":
    main()
