"""See a scene of a shard folder in Rerun (the optional extra ``view``: rerun-sdk): every camera image over time with
its pinhole (intrinsics and pose, so the viewer projects it into 3D), the key frames' LiDAR points, annotated boxes
with their categories, the ego trajectory and the map layers in the ground plane; with --checkpoint (pre-training)
also the rendered image and depth of every camera, the Gaussians as coloured points with their opacity, and the
velocity head's field where it moves. Timelines: time (every image at its own timestamp) and keyframe.

  visionpad view --shards S --scene scene-0001 --out scene-0001.rrd     then: rerun scene-0001.rrd
  visionpad view --shards S --scene scene-0001 --checkpoint runs/pt/checkpoints/last.pt --spawn
"""

from __future__ import annotations

from tqdm import tqdm


def add_arguments(p):
    p.add_argument("--shards", required=True, help="a shard folder (local or a URI)")
    p.add_argument("--scene", default=None, help="a scene name (default: the folder's first scene)")
    p.add_argument("--samples", default=None,
                   help="comma-separated sample tokens: only these key frames (default: every key frame)")
    p.add_argument("--keyframes-only", action="store_true", help="key-frame images only, not the sweeps between")
    p.add_argument("--checkpoint", default=None, help="a pre-training checkpoint: renders, Gaussians and velocity")
    where = p.add_mutually_exclusive_group(required=True)
    where.add_argument("--out", default=None, help="write a recording FILE.rrd (open it with: rerun FILE.rrd)")
    where.add_argument("--spawn", action="store_true", help="stream into a native viewer started on this machine")
    where.add_argument("--serve", action="store_true",
                       help="serve a web viewer from this machine (its address is printed) until interrupted")


def run(args) -> int:
    import time

    from visionpad.train.viewer import ViewOptions, write_view

    opts = ViewOptions(shards=args.shards, scene=args.scene,
                       samples=tuple(s for s in (args.samples or "").split(",") if s),
                       keyframes_only=args.keyframes_only, checkpoint=args.checkpoint, out=args.out,
                       spawn=args.spawn, serve=args.serve)
    with tqdm(desc="view", unit="key frame", delay=2) as bar:  # no bar before a one-line error
        n = write_view(opts, progress=lambda: bar.update(1))
    what = f"{n['images']} images and {n['keyframes']} key frames of {n['scene']}"
    if n["model_keyframes"]:
        what += f", the model's outputs at {n['model_keyframes']}"
    print(f"{'wrote' if args.out else 'sent'} {what}" + (f" to {args.out}" if args.out else ""))
    if args.serve:
        print("serving the web viewer (its address is in the log above); Ctrl-C stops it")
        try:
            while True:
                time.sleep(3600)
        except KeyboardInterrupt:
            pass
    return 0
