"""``make gpu-check``: everything CUDA in the toolkit, in one command on one GPU machine, written to
benchmarks/gpu_check.json and benchmarks/gpu_check.md:

1. the CUDA tests (gsplat parity against the PyTorch rasterizer, bf16 autocast, the paper forward on the GPU);
2. nccl: an all-reduce in one process, and in one process per GPU present;
3. the render benchmark's paper-scale row (180x180x5 voxels, 6 cameras at 640x360, fwd+bwd): the PyTorch path and
   gsplat, seconds and ``torch.cuda.max_memory_allocated``, beside the paper's 70 ms / 134 MB on an A100;
4. one `light` and one `paper` pre-training step (time, peak memory, samples/s) on a small synthetic world;
5. a 100-step `paper`-preset pre-training of that world, which must lower its loss.

Without a GPU it says so in one line and exits 2. Each part has a time budget so the whole check stays under
8 minutes on one GPU; a part that fails is recorded as failed and the others still run.

  python -m benchmarks.gpu_check [--out benchmarks/gpu_check] [--steps 100]
"""

from __future__ import annotations

import argparse
import json
import os
import re
import subprocess
import sys
import tempfile
import time
from pathlib import Path

PAPER_RENDER = {"seconds": 0.070, "peak_mb": 134}  # the paper's rasterizer at its scale, A100


def _run(cmd: list[str], timeout: int, env=None) -> tuple[int, str, float]:
    t = time.time()
    try:
        r = subprocess.run(cmd, capture_output=True, text=True, timeout=timeout, env={**os.environ, **(env or {})})
        return r.returncode, r.stdout + r.stderr, time.time() - t
    except subprocess.TimeoutExpired as e:
        return 124, f"timed out after {timeout} s\n{(e.stdout or b'')[-4000:]!r}", time.time() - t


def cuda_tests(res: dict) -> None:
    rc, out, s = _run([sys.executable, "-m", "pytest", "-q", "-rs", "tests/render/test_gsplat.py",
                       "tests/render/test_rasterize.py", "tests/model/test_model.py", "tests/train/test_amp.py",
                       "-k", "cuda or gpu or gsplat or bf16"], timeout=240)
    summary = re.findall(r"(\d+) (passed|failed|skipped|error)", out.splitlines()[-1] if out.strip() else "")
    res["cuda_tests"] = {"returncode": rc, "seconds": round(s, 1), **{k: int(n) for n, k in summary},
                         "tail": out[-3000:]}


NCCL = """
import os, torch, torch.distributed as dist
dist.init_process_group("nccl")
r = dist.get_rank(); torch.cuda.set_device(int(os.environ["LOCAL_RANK"]))
t = torch.full((1024,), float(r + 1), device="cuda"); dist.all_reduce(t)
w = dist.get_world_size(); assert float(t[0]) == w * (w + 1) / 2, float(t[0])
print("nccl ok", w); dist.destroy_process_group()
"""


def nccl(res: dict) -> None:
    import torch

    script = Path(tempfile.mkdtemp()) / "nccl_check.py"
    script.write_text(NCCL)
    out = {}
    for n in sorted({1, torch.cuda.device_count()}):
        rc, log, s = _run([sys.executable, "-m", "torch.distributed.run", "--standalone", "--nproc_per_node", str(n),
                           str(script)], timeout=120)
        out[f"{n}_process"] = {"returncode": rc, "ok": rc == 0 and "nccl ok" in log, "seconds": round(s, 1),
                               "tail": log[-1500:]}
    res["nccl"] = out


def render_paper_scale(res: dict) -> None:
    rc, out, s = _run([sys.executable, "-m", "benchmarks.render", "--table", "8"], timeout=240)
    rows = {}
    for line in out.splitlines():
        m = re.match(r"\|\s*\|\s*(\w+)\s*\|\s*([\d.]+)\s*\|\s*(\d+)\s*\|\s*(\d+)\s*\|", line)
        if m:
            rows[m.group(1)] = {"seconds": float(m.group(2)), "peak_mb": int(m.group(3)),
                                "gaussians_kept": int(m.group(4))}
    res["render_paper_scale"] = {"returncode": rc, "rows": rows, "paper_a100": PAPER_RENDER, "tail": out[-2000:]}


def small_world(root: Path) -> Path:
    """A 3-scene synthetic world at 320x180 and its shards (the steps read it at each preset's input size)."""
    from visionpad.prep import PrepOptions, run_prep
    from visionpad.synth import SynthOptions, generate

    generate(SynthOptions(out=str(root / "synth"), scenes=3, seconds=3.0, width=320, height=180, seed=0, occ3d=False,
                          workers=8))
    run_prep(PrepOptions(dataroot=str(root / "synth"), out=str(root / "shards"), workers=4))
    return root / "shards"


def train_steps(res: dict, shards: Path) -> None:
    rc, out, s = _run([sys.executable, "-m", "benchmarks.train_step", "--shards", str(shards), "--preset", "light",
                       "--preset", "paper", "--steps", "3"], timeout=240)
    rows = {}
    for line in out.splitlines():
        cells = [c.strip() for c in line.strip().strip("|").split("|")]
        if len(cells) == 12 and cells[0] in ("light", "paper"):
            total = float(cells[10])
            rows[cells[0]] = {"backend": cells[1], "device": cells[2], "step_s": total, "peak_mb": float(cells[11]),
                              "samples_per_s": round(1.0 / total, 3)}
    res["train_steps"] = {"returncode": rc, "rows": rows, "tail": out[-2000:]}


def paper_pretraining(res: dict, shards: Path, steps: int) -> None:
    from visionpad.config import make_config
    from visionpad.train.pretrain import run_pretrain

    out = Path(tempfile.mkdtemp()) / "paper_run"
    cfg = make_config("paper", ["train_split=all", f"max_steps={steps}", f"schedule_steps={steps}", "warmup_steps=10",
                                "preview_every=0", "ckpt_every=0", "log_every=10"])
    t = time.time()
    s = run_pretrain(cfg, str(shards), str(out))
    losses = [json.loads(ln)["total"] for ln in (out / "metrics.jsonl").read_text().splitlines()]
    k = max(1, len(losses) // 10)
    first, last = sum(losses[:k]) / k, sum(losses[-k:]) / k
    res["paper_pretraining"] = {"steps": s["steps"], "seconds": round(time.time() - t, 1), "loss_first": first,
                                "loss_last": last, "lowered": last < first}


def markdown(res: dict) -> str:
    lines = ["# GPU check", "", f"{res['machine']}, {res['date']}, {res['seconds']:.0f} s in all.", ""]
    t = res.get("cuda_tests", {})
    lines += [f"- CUDA tests: {t.get('passed', 0)} passed, {t.get('failed', 0)} failed, {t.get('skipped', 0)} skipped"
              f" (exit {t.get('returncode')})"]
    for k, v in res.get("nccl", {}).items():
        lines.append(f"- nccl all-reduce, {k.replace('_', ' ')}: {'ok' if v['ok'] else 'FAILED'}")
    r = res.get("render_paper_scale", {}).get("rows", {})
    if r:
        lines += ["", "| paper scale, fwd+bwd | s | max_memory_allocated MB |", "|---|---|---|"]
        lines += [f"| {k} | {v['seconds']:.3f} | {v['peak_mb']} |" for k, v in r.items()]
        lines.append(f"| paper (A100) | {PAPER_RENDER['seconds']:.3f} | {PAPER_RENDER['peak_mb']} |")
    st = res.get("train_steps", {}).get("rows", {})
    if st:
        lines += ["", "| preset | step s | peak MB | samples/s |", "|---|---|---|---|"]
        lines += [f"| {k} | {v['step_s']:.3f} | {v['peak_mb']:.0f} | {v['samples_per_s']} |" for k, v in st.items()]
    p = res.get("paper_pretraining")
    if p:
        lines += ["", f"- `paper` pre-training, {p['steps']} steps in {p['seconds']:.0f} s: loss {p['loss_first']:.4f} "
                      f"-> {p['loss_last']:.4f} ({'lowered' if p['lowered'] else 'NOT lowered'})"]
    for k in ("errors",):
        for name, e in res.get(k, {}).items():
            lines.append(f"- {name}: failed: {e}")
    return "\n".join(lines) + "\n"


def main() -> int:
    ap = argparse.ArgumentParser()
    ap.add_argument("--out", default="benchmarks/gpu_check")
    ap.add_argument("--steps", type=int, default=100)
    a = ap.parse_args()
    import torch

    if not torch.cuda.is_available():
        print("gpu-check: no CUDA device here (torch.cuda.is_available() is False); it runs on a machine with a GPU",
              file=sys.stderr)
        return 2
    from benchmarks.common import machine

    t0 = time.time()
    res = {"machine": f"{machine()}, {torch.cuda.get_device_name(0)} x {torch.cuda.device_count()}",
           "date": time.strftime("%Y-%m-%d %H:%M %Z"), "torch": torch.__version__, "cuda": torch.version.cuda,
           "errors": {}}
    with tempfile.TemporaryDirectory() as tmp:
        parts = [("cuda_tests", lambda: cuda_tests(res)), ("nccl", lambda: nccl(res)),
                 ("render_paper_scale", lambda: render_paper_scale(res))]
        shards = None
        for name, fn in parts:
            try:
                fn()
            except Exception as e:  # noqa: BLE001 - record the failure, run the other parts
                res["errors"][name] = f"{type(e).__name__}: {e}"
        try:
            shards = small_world(Path(tmp))
        except Exception as e:  # noqa: BLE001
            res["errors"]["small_world"] = f"{type(e).__name__}: {e}"
        if shards is not None:
            for name, fn in (("train_steps", lambda: train_steps(res, shards)),
                             ("paper_pretraining", lambda: paper_pretraining(res, shards, a.steps))):
                try:
                    fn()
                except Exception as e:  # noqa: BLE001
                    res["errors"][name] = f"{type(e).__name__}: {e}"
    res["seconds"] = time.time() - t0
    out = Path(a.out)
    out.parent.mkdir(parents=True, exist_ok=True)
    out.with_suffix(".json").write_text(json.dumps(res, indent=1) + "\n")
    out.with_suffix(".md").write_text(markdown(res))
    print(markdown(res))
    ok = not res["errors"] and res.get("cuda_tests", {}).get("failed", 1) == 0 and \
        res.get("paper_pretraining", {}).get("lowered", False)
    return 0 if ok else 1


if __name__ == "__main__":
    sys.exit(main())
