"""This rasterizer against hbb1/torch-splatting, the public pure-PyTorch 3DGS renderer, on the same scene (results:
benchmarks/results/rendering.md, "Against a public PyTorch renderer").

  python -m benchmarks.peer --peer PATH   # PATH: a checkout of https://github.com/hbb1/torch-splatting

Scene: 32x32x5 = 5,120 voxel-anchored Gaussians with the paper's activations, opacity a sigmoid so that all are
kept (the paper's no-filter ablation; ``--filtered``: tanh, those <= 0 removed, ~half), the nuScenes rig's six
cameras at 160x90; one step = render all six cameras, colour + depth + alpha loss, backward;
each renderer in a fresh process (peak = RSS growth), 5 timed steps after a warm-up, median.

The peer runs unmodified except for what it needs to run on a CPU, applied to the text at load time (nothing of
it is stored here): its hard-coded ``'cuda'`` device strings become ``'cpu'``; its unused ``einops`` import is
dropped; its ``utils/sh_utils.py`` is loaded by path (its package ``__init__`` imports ``imageio``, which
rendering does not use). It takes one camera per call and needs every Gaussian it is given in front of that
camera (its projection mask is applied to the means but not to the covariances), so each camera gets the
Gaussians at camera z >= 0.25 m (its own cut is 0.2 m), selected inside the timed step. Its principal point is
the image centre and its canvas a fixed 256x256, so images <= 256 px; colours are degree-0 SH coefficients that
reproduce the same RGB.
"""

from __future__ import annotations

import argparse
import importlib.util
import json
import statistics
import sys
import time
import types
from pathlib import Path

import torch

from benchmarks.common import decode, machine, peak_rss_mb, rig_cameras, rss_mb, run_isolated, voxel_gaussians

DIMS, W, H = (32, 32, 5), 160, 90
REQUIRED_TEXT = ("from einops import reduce\n", "from .utils.sh_utils import eval_sh", "'cuda'")


def _module_from_path(name: str, path: Path):
    spec = importlib.util.spec_from_file_location(name, path)
    module = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(module)
    return module


def load_peer(root: Path):
    """(gauss_render module, camera_utils module) of a torch-splatting checkout, patched to run on CPU."""
    src = root / "gaussian_splatting"
    render_py = src / "gauss_render.py"
    if not render_py.is_file():
        raise SystemExit(f"{render_py}: not found (expected a checkout of hbb1/torch-splatting)")
    text = render_py.read_text()
    missing = [t for t in REQUIRED_TEXT if t not in text]
    if missing:
        raise SystemExit(f"{render_py}: expected text {missing[0]!r} not found (a different version of the peer)")
    sh = _module_from_path("peer_sh_utils", src / "utils" / "sh_utils.py")
    cams = _module_from_path("peer_camera_utils", src / "utils" / "camera_utils.py")
    text = (text.replace("from einops import reduce\n", "")
            .replace("from .utils.sh_utils import eval_sh", "eval_sh = _peer_eval_sh")
            .replace("'cuda'", "'cpu'").replace('"cuda"', '"cpu"'))
    module = types.ModuleType("peer_gauss_render")
    module.__dict__["_peer_eval_sh"] = sh.eval_sh
    exec(compile(text, str(render_py), "exec"), module.__dict__)  # noqa: S102 - the peer's own source, patched above
    return module, cams, sh.C0


class _Points:
    """The attributes of the peer's Gaussian model that its renderer reads."""

    def __init__(self, means, opac, scales, quats, shs):
        self.get_xyz, self.get_opacity, self.get_scaling, self.get_rotation, self.get_features = \
            means, opac[:, None], scales, quats, shs


def _kept(centres, raw, filtered: bool):
    """The decoded scene: every Gaussian with sigmoid opacity (the paper's no-filter ablation), or with tanh opacity
    and those <= 0 removed (the model's rule)."""
    m, q, s, o, c = decode(centres, raw, opacity_filter=filtered)
    keep = o > 0
    return m[keep], q[keep], s[keep], o[keep], c[keep]


def case(name: str, peer_root: str | None, reps: int, backend: str, filtered: bool) -> dict:
    torch.manual_seed(0)
    viewmats, Ks = rig_cameras(W, H)
    centres, raw, _ = voxel_gaussians(DIMS)
    raw.requires_grad_(True)
    base = rss_mb()
    out = {}
    if name == "ours":
        from visionpad.render import rasterize

        def step():
            m, q, s, o, c = _kept(centres, raw, filtered)
            r = rasterize(m, q, s, o, c, viewmats, Ks, W, H, backend=backend)
            (r.color.mean() + r.depth.mean() * 1e-3 + r.alpha.mean()).backward()
            out.update(gaussians=int(m.shape[0]), mean_alpha=float(r.alpha.detach().mean()))
    else:
        render_mod, cam_mod, C0 = load_peer(Path(peer_root))
        renderer = render_mod.GaussRenderer(active_sh_degree=0, white_bkgd=False)
        cameras = [cam_mod.Camera(W, H, Ks[v], torch.linalg.inv(viewmats[v])) for v in range(len(viewmats))]

        def step():
            m, q, s, o, c = _kept(centres, raw, filtered)
            shs = ((c - 0.5) / C0)[:, None, :]                 # degree-0 SH giving RGB c
            loss, alpha = 0.0, []
            for v, cam in enumerate(cameras):
                with torch.no_grad():
                    z = m @ viewmats[v, 2, :3] + viewmats[v, 2, 3]
                    front = z >= 0.25
                r = renderer(camera=cam, pc=_Points(m[front], o[front], s[front], q[front], shs[front]))
                img, dep, alp = (r[k][:H, :W] for k in ("render", "depth", "alpha"))  # its canvas is 256x256
                loss = loss + img.mean() / 6 + dep.mean() * 1e-3 / 6 + alp.mean() / 6
                alpha.append(float(alp.detach().mean()))
            loss.backward()
            out.update(gaussians=int(m.shape[0]), mean_alpha=sum(alpha) / len(alpha))
    step()  # warm-up
    ts = []
    for _ in range(reps):
        t0 = time.perf_counter()
        step()
        ts.append(time.perf_counter() - t0)
    return {"case": name, "backend": backend, "seconds": statistics.median(ts), "peak_mb": peak_rss_mb() - base,
            "threads": torch.get_num_threads(), **out}


def main():
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--peer", required=True, help="a checkout of hbb1/torch-splatting")
    ap.add_argument("--case", choices=("ours", "peer"))
    ap.add_argument("--backend", default="auto", help="our rasterizer's backend (auto | torch | cpp)")
    ap.add_argument("--reps", type=int, default=5)
    ap.add_argument("--filtered", action="store_true", help="tanh opacity, <= 0 removed (default: all, sigmoid)")
    a = ap.parse_args()
    if a.case:
        print(json.dumps(case(a.case, a.peer, a.reps, a.backend, a.filtered)))
        return
    me = ["-m", "benchmarks.peer", "--peer", a.peer, "--reps", str(a.reps)] + ["--filtered"] * a.filtered
    p = run_isolated(me + ["--case", "peer"])
    rows = [("hbb1/torch-splatting", p)]
    for be in ("torch", "cpp"):
        rows.append((f"ours, {be}", run_isolated(me + ["--case", "ours", "--backend", be])))
    print(f"machine: {machine()}\n")
    rule = "tanh opacity, <= 0 removed" if a.filtered else "sigmoid opacity, all kept"
    print(f"| {DIMS[0]}x{DIMS[1]}x{DIMS[2]} voxels, {rule}: {p['gaussians']} Gaussians, 6 cams {W}x{H}, "
          "fwd+bwd | s | peak MB | mean alpha | faster than the peer | leaner than the peer |")
    print("|---|---|---|---|---|---|")
    for label, r in rows:
        print(f"| {label} | {r['seconds']:.3f} | {r['peak_mb']:.0f} | {r['mean_alpha']:.3f} | "
              f"{p['seconds'] / r['seconds']:.1f}x | {p['peak_mb'] / max(r['peak_mb'], 1):.1f}x |")


if __name__ == "__main__":
    sys.exit(main())
