"""Rasterizer benchmarks, every comparison in one run on this machine (results: benchmarks/results/rendering.md).

  python -m benchmarks.render            # all tables (each case in a fresh process for peak RSS)
  python -m benchmarks.render --table 4  # one table (4: scaling, 5: compositing loop before / now,
                                         # 6: the PyTorch vs the compiled CPU path, 7: time per stage,
                                         # 8: the paper-scale scene with each backend of this device)
  python -m benchmarks.render --case X   # one case, prints one JSON line
"""

from __future__ import annotations

import argparse
import dataclasses
import functools
import json
import statistics
import time

import torch

from benchmarks.common import decode, machine, peak_rss_mb, rig_cameras, rss_mb, run_isolated, voxel_gaussians
from benchmarks.nerf_baseline import TinyField, volume_render

from visionpad.render import rasterize
from visionpad.render.reference import rasterize_with, render_reference

LO, HI = (-54.0, -54.0, -5.0), (54.0, 54.0, 3.0)


def timed(fn, reps):
    ts = []
    for _ in range(reps):
        t = time.perf_counter()
        fn()
        ts.append(time.perf_counter() - t)
    return statistics.median(ts)


def case(name, W, H, dims, filt=True, reps=3, chunk_backward="analytic", tile_buckets=True, tile=8, backend="torch",
         device="cpu"):
    torch.manual_seed(0)
    viewmats, Ks = rig_cameras(W, H)
    centres, raw, volume = voxel_gaussians(dims)
    if device != "cpu":
        viewmats, Ks, centres, raw = (t.to(device) for t in (viewmats, Ks, centres, raw))
    base = rss_mb()
    stats = {}
    render = functools.partial(rasterize, backend=backend) if (chunk_backward, tile_buckets) == ("analytic", True) \
        else functools.partial(rasterize_with, chunk_backward=chunk_backward, tile_buckets=tile_buckets)  # oracles
    if name == "ours":
        raw.requires_grad_(True)

        def step():
            m, q, s, o, c = decode(centres, raw)
            if not filt:
                # ablation: Gaussians with opacity <= 0 zeroed but kept, as the public code does; the
                # renderer skips such invisible ones (opacity < 1/255) itself, before any projection
                o = torch.where(o > 0, o, torch.full_like(o, 1e-9))
            out = render(m, q, s, o, c, viewmats, Ks, W, H, tile_size=tile)
            stats.update(dataclasses.asdict(out.counts))  # the counts of one call
            (out.color.mean() + out.depth.mean() * 1e-3 + out.alpha.mean()).backward()
    elif name == "nerf":
        field = TinyField(volume.shape[1])
        volume.requires_grad_(True)

        def step():
            rgb, d = volume_render(volume, field, viewmats, Ks, W, H, LO, HI)
            (rgb.mean() + d.mean() * 1e-3).backward()
    elif name == "reference":
        raw.requires_grad_(True)

        def step():
            m, q, s, o, c = decode(centres, raw)
            out = render_reference(m, q, s, o, c, viewmats, Ks, W, H)
            (out[0].mean() + out[2].mean()).backward()
    elif name == "ours_small":
        raw.requires_grad_(True)

        def step():
            m, q, s, o, c = decode(centres, raw)
            out = rasterize(m, q, s, o, c, viewmats, Ks, W, H)
            (out.color.mean() + out.alpha.mean()).backward()
    elif name == "stages":
        return stage_times(W, H, dims, reps, tile, backend, centres, raw, viewmats, Ks)
    else:
        raise SystemExit(f"unknown case {name}")
    if device != "cpu":  # GPU: synchronised timing, peak allocated device memory
        def synced():
            step()
            torch.cuda.synchronize()
        synced()  # warm-up
        torch.cuda.reset_peak_memory_stats()
        start = torch.cuda.memory_allocated()
        sec = timed(synced, reps)
        peak = (torch.cuda.max_memory_allocated() - start) / 2**20
    else:
        step()  # warm-up
        sec = timed(step, reps)
        peak = peak_rss_mb() - base
    return {"case": name, "W": W, "H": H, "dims": list(dims), "filter": filt, "chunk_backward": chunk_backward,
            "tile_buckets": tile_buckets, "backend": backend, "device": device, "seconds": sec, "peak_mb": peak,
            **stats}


def main():
    ap = argparse.ArgumentParser()
    ap.add_argument("--case")
    ap.add_argument("--W", type=int, default=160)
    ap.add_argument("--H", type=int, default=90)
    ap.add_argument("--dims", default="64,64,5")
    ap.add_argument("--no-filter", action="store_true")
    ap.add_argument("--reps", type=int, default=3)
    ap.add_argument("--chunk-backward", default="analytic")
    ap.add_argument("--no-buckets", action="store_true")
    ap.add_argument("--tile", type=int, default=8)
    ap.add_argument("--table", type=int, help="only this table")
    ap.add_argument("--backend", default="torch", help="--case: rasterizer backend (torch | cpp | gsplat | auto)")
    ap.add_argument("--device", default="cpu", help="--case: cpu or cuda")
    a = ap.parse_args()
    if a.case:
        print(json.dumps(case(a.case, a.W, a.H, tuple(int(x) for x in a.dims.split(",")), not a.no_filter, a.reps,
                              a.chunk_backward, not a.no_buckets, a.tile, a.backend, a.device)))
        return
    me = ["-m", "benchmarks.render"]
    lines = [f"machine: {machine()}", ""]
    tables = {4: scaling_table, 5: chunk_backward_table, 6: backend_table, 7: stage_table, 8: paper_scale_table}
    if a.table in tables:
        print("\n".join(lines + tables[a.table](me)))
        return
    # 1. ours vs the brute-force reference (small scene)
    r = run_isolated(me + ["--case", "reference", "--W", "24", "--H", "14", "--dims", "12,12,3", "--reps", "1"])
    o = run_isolated(me + ["--case", "ours_small", "--W", "24", "--H", "14", "--dims", "12,12,3"])
    lines += ["| 1. small scene (12x12x3 voxels, 6 cams 24x14), fwd+bwd | reference s | ours s | speed-up |",
              "|---|---|---|---|", f"| | {r['seconds']:.2f} | {o['seconds']:.4f} | {r['seconds'] / o['seconds']:.0f}x |", ""]
    # 2. ours vs NeRF-style volume rendering of the same volume
    lines += ["| 2. vs NeRF volume rendering (96 samples/ray), 6 cams, fwd+bwd | W x H | voxels | NeRF s | ours s | "
              "speed-up | NeRF peak MB | ours peak MB | memory ratio |", "|---|---|---|---|---|---|---|---|---|"]
    for W, H, dims in ((96, 54, "64,64,5"), (160, 90, "64,64,5"), (320, 180, "128,128,5")):
        n = run_isolated(me + ["--case", "nerf", "--W", str(W), "--H", str(H), "--dims", dims, "--reps", "2"])
        o = run_isolated(me + ["--case", "ours", "--W", str(W), "--H", str(H), "--dims", dims])
        if n is None:
            lines.append(f"| | {W}x{H} | {dims} | killed (out of memory, > 20 GB) | {o['seconds']:.2f} | - | > 20000 "
                         f"| {o['peak_mb']:.0f} | - |")
            continue
        lines.append(f"| | {W}x{H} | {dims} | {n['seconds']:.2f} | {o['seconds']:.2f} | {n['seconds'] / o['seconds']:.1f}x "
                     f"| {n['peak_mb']:.0f} | {o['peak_mb']:.0f} | {n['peak_mb'] / max(o['peak_mb'], 1):.1f}x |")
    lines.append("")
    # 3. opacity filter on/off
    on = run_isolated(me + ["--case", "ours", "--W", "160", "--H", "90", "--dims", "128,128,5"])
    off = run_isolated(me + ["--case", "ours", "--W", "160", "--H", "90", "--dims", "128,128,5", "--no-filter"])
    lines += ["| 3. opacity filter, 128x128x5 voxels, 6 cams 160x90, fwd+bwd | Gaussians kept | s | peak MB |",
              "|---|---|---|---|",
              f"| without filter (zeroed, kept) | {off['gaussians_kept']} | {off['seconds']:.2f} | {off['peak_mb']:.0f} |",
              f"| with filter (removed) | {on['gaussians_kept']} | {on['seconds']:.2f} | {on['peak_mb']:.0f} |",
              f"| change | | {100 * (on['seconds'] / off['seconds'] - 1):+.0f} % | "
              f"{100 * (on['peak_mb'] / off['peak_mb'] - 1):+.0f} % |", ""]
    lines += scaling_table(me)
    lines += [""] + chunk_backward_table(me)
    print("\n".join(lines))


def scaling_table(me):
    lines = ["| 4. scaling, fwd+bwd | W x H (x6) | voxels | evaluated pairs | s | Mpairs/s | peak MB |",
              "|---|---|---|---|---|---|---|"]
    for W, H, dims in ((80, 45, "64,64,5"), (160, 90, "64,64,5"), (320, 180, "64,64,5"), (160, 90, "128,128,5"),
                       (160, 90, "180,180,5")):
        o = run_isolated(me + ["--case", "ours", "--W", str(W), "--H", str(H), "--dims", dims])
        lines.append(f"| | {W}x{H} | {dims} | {o['evaluated_pairs'] / 1e6:.1f}M | {o['seconds']:.2f} | "
                     f"{o['evaluated_pairs'] / 1e6 / o['seconds']:.1f} | {o['peak_mb']:.0f} |")
    return lines


def chunk_backward_table(me):
    """5. the compositing loop before (one fixed chunk per tile, checkpoint + autograd backward) and now
    (tiles bucketed by list length, hand-derived backward), with the bucketing alone in between; tile 4
    (the cpu-tiny default), fresh process per case."""
    lines = ["| 5. compositing loop, fwd+bwd, tile 4 | W x H (x6) | voxels | before s | + buckets s | + analytic backward "
             "(now) s | speed-up | before peak MB | now peak MB | evaluated pairs before / now |",
             "|---|---|---|---|---|---|---|---|---|---|"]
    for W, H, dims in ((96, 54, "48,48,4"), (160, 90, "64,64,5"), (320, 180, "128,128,5")):
        args = ["--case", "ours", "--W", str(W), "--H", str(H), "--dims", dims, "--reps", "5", "--tile", "4"]
        b = run_isolated(me + args + ["--chunk-backward", "checkpoint", "--no-buckets"])
        c = run_isolated(me + args + ["--chunk-backward", "checkpoint"])
        o = run_isolated(me + args)
        lines.append(f"| | {W}x{H} | {dims} | {b['seconds']:.3f} | {c['seconds']:.3f} | {o['seconds']:.3f} | "
                     f"{b['seconds'] / o['seconds']:.2f}x | {b['peak_mb']:.0f} | {o['peak_mb']:.0f} | "
                     f"{b['evaluated_pairs'] / 1e6:.2f}M / {o['evaluated_pairs'] / 1e6:.2f}M |")
    return lines


def backend_table(me):
    """6. the PyTorch path (the definition) vs the compiled CPU path, the table-5 scenes, tile 4."""
    lines = ["| 6. backend, fwd+bwd, tile 4 | W x H (x6) | voxels | torch s | cpp s | speed-up | torch peak MB "
             "| cpp peak MB |", "|---|---|---|---|---|---|---|---|"]
    for W, H, dims in ((96, 54, "48,48,4"), (160, 90, "64,64,5"), (320, 180, "128,128,5")):
        args = ["--case", "ours", "--W", str(W), "--H", str(H), "--dims", dims, "--reps", "5", "--tile", "4"]
        t = run_isolated(me + args + ["--backend", "torch"])
        c = run_isolated(me + args + ["--backend", "cpp"])
        lines.append(f"| | {W}x{H} | {dims} | {t['seconds']:.3f} | {c['seconds']:.3f} | "
                     f"{t['seconds'] / c['seconds']:.2f}x | {t['peak_mb']:.0f} | {c['peak_mb']:.0f} |")
    return lines


def stage_times(W, H, dims, reps, tile, backend, centres, raw, viewmats, Ks):
    """Median seconds of each rasterizer stage (forward) and of the whole backward, one scene."""
    from visionpad.render import _torch_impl, compiled

    S = compiled.STAGES if backend == "cpp" else _torch_impl.TORCH_STAGES

    raw.requires_grad_(True)
    V = viewmats.shape[0]
    t = {k: [] for k in ("decode", "project", "bin_to_tiles", "composite_tiles", "assemble_images", "backward")}
    for i in range(reps + 1):
        t0 = time.perf_counter()
        m, q, s, o, c = decode(centres, raw)
        keep = o > 0
        m, q, s, o, c = m[keep], q[keep], s[keep], o[keep], c[keep]
        t1 = time.perf_counter()
        pr = S.project(m[None], q[None], s[None], o[None], c[None], viewmats[None], Ks[None], W, H, 0.1, 100.0)
        t2 = time.perf_counter()
        tl = S.bin_to_tiles(pr, W, H, tile, V)
        t3 = time.perf_counter()
        acc, T, _ = S.composite_tiles(pr, tl, tile, 32)
        t4 = time.perf_counter()
        color, depth, alpha = _torch_impl.assemble_images(acc, T, tl, 1, V, W, H, tile)
        t5 = time.perf_counter()
        (color.mean() + depth.mean() * 1e-3 + alpha.mean()).backward()
        t6 = time.perf_counter()
        raw.grad = None
        if i:
            for k, a, b in zip(t, (t0, t1, t2, t3, t4, t5), (t1, t2, t3, t4, t5, t6)):
                t[k].append(b - a)
    return {"case": "stages", "W": W, "H": H, "dims": list(dims), "backend": backend,
            **{k: statistics.median(v) for k, v in t.items()}}


def stage_table(me):
    """7. where the time goes: each stage's forward and the whole backward, both backends, 160x90 x6 with
    64x64x5 voxels (the table-5 middle scene), tile 4."""
    keys = ("decode", "project", "bin_to_tiles", "composite_tiles", "assemble_images", "backward")
    lines = ["| 7. stages, 160x90 x6, 64x64x5 voxels, tile 4 | backend | " + " | ".join(f"{k} s" for k in keys)
             + " | total s |", "|---|---|" + "---|" * (len(keys) + 1)]
    for be in ("torch", "cpp"):
        r = run_isolated(me + ["--case", "stages", "--W", "160", "--H", "90", "--dims", "64,64,5", "--reps", "5",
                               "--tile", "4", "--backend", be])
        lines.append(f"| | {be} | " + " | ".join(f"{r[k]:.3f}" for k in keys) + f" | {sum(r[k] for k in keys):.3f} |")
    return lines


def paper_scale_table(me):
    """8. the paper's scene size (180x180x5 voxels, 6 cameras at 640x360; the paper: 70 ms / 134 MB on an A100)
    with each backend of this machine: on CUDA the PyTorch path and gsplat (peak = allocated device memory), on
    CPU the PyTorch and the compiled path (peak = RSS growth); tile 16 on CUDA (gsplat's), 4 on CPU."""
    cuda = torch.cuda.is_available()
    device, pair, tile = ("cuda", ("torch", "gsplat"), 16) if cuda else ("cpu", ("torch", "cpp"), 4)
    lines = [f"| 8. paper scale, 180x180x5 voxels, 6 cams 640x360, fwd+bwd, {device}, tile {tile} | backend | s | "
             "peak MB | Gaussians kept |", "|---|---|---|---|---|"]
    for be in pair:
        r = run_isolated(me + ["--case", "ours", "--W", "640", "--H", "360", "--dims", "180,180,5", "--reps", "3",
                               "--tile", str(tile), "--backend", be, "--device", device])
        lines.append(f"| | {be} | {r['seconds']:.3f} | {r['peak_mb']:.0f} | {r['gaussians_kept']} |" if r else
                     f"| | {be} | failed | | |")
    return lines


if __name__ == "__main__":
    main()
