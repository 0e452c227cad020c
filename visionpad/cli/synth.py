"""Write the embedded synthetic world as a nuScenes v1.0 dataroot.

The real nuscenes-devkit loads it (NuScenes(version, dataroot)); semantic occupancy is written in the
Occ3D-nuScenes layout (gts/<scene>/<sample_token>/labels.npz, for `visionpad prep --occ-root`), the street map
as the nuScenes map expansion v1.3 (maps/expansion/<location>.json, read by the devkit's NuScenesMap); ground
truth that none of these has (metric depth, velocity) is written beside the tables in visionpad_gt/.
Deterministic for a seed.
"""

from __future__ import annotations

from tqdm import tqdm

from visionpad.synth import SynthOptions, generate
from visionpad.synth.rig import RIGS


def add_arguments(p):
    d = SynthOptions(out="")
    p.add_argument("--out", required=True, help="dataroot to write")
    p.add_argument("--version", default=d.version)
    p.add_argument("--scenes", type=int, default=d.scenes, help="number of scenes (official scene names)")
    p.add_argument("--seconds", type=float, default=d.seconds, help="seconds per scene")
    p.add_argument("--width", type=int, default=d.width)
    p.add_argument("--height", type=int, default=d.height)
    p.add_argument("--seed", type=int, default=d.seed)
    p.add_argument("--drop-prob", type=float, default=d.drop_prob, help="probability of a dropped camera sweep")
    p.add_argument("--supersample", type=int, default=d.supersample, help="anti-aliasing factor per axis")
    p.add_argument("--cross-traffic", type=int, default=d.cross_traffic,
                   help="vehicles per scene crossing ahead on a side street (motion a monocular loss can see)")
    p.add_argument("--all-classes", action="store_true",
                   help="add trucks, buses, trailers, construction vehicles, cycles and cones (all 10 detection classes)")
    p.add_argument("--val-fraction", type=float, default=d.val_fraction,
                   help="v1.0-trainval: share of scenes named from the devkit's val split")
    p.add_argument("--scene-offset", type=int, default=d.scene_offset,
                   help="v1.0-trainval: write the generator's scenes N.. (named from the devkit's train split after "
                        "its first N names): unlabelled scenes disjoint from any world of N scenes")
    p.add_argument("--side-streets", type=float, default=d.side_streets,
                   help="share of the scenes with a side street, its intersection, zebra crossings and stop lines")
    p.add_argument("--no-map-expansion", action="store_true",
                   help="do not write maps/expansion/*.json (a dataroot without the map expansion)")
    p.add_argument("--no-occ3d", action="store_true",
                   help="skip the Occ3D labels (gts/): they cost ~1.3 s per key frame")
    p.add_argument("--placeholder-images", nargs="?", const="tiny", default=None, choices=("tiny", "real"),
                   help="no rendering, no visionpad_gt, no Occ3D labels: the full tables with placeholder files. tiny "
                        "(the flag alone): every image and LIDAR_TOP file a hard link to one placeholder (metadata "
                        "scale: a trainval-sized world, --version v1.0-trainval --scenes 850 --seconds 20, in "
                        "minutes); real: every camera JPEG its own file of nuScenes' size (~150 KB at --width 1600 "
                        "--height 900: start-up, verification, prep and loading at real bytes)")
    p.add_argument("--rig", default=d.rig, choices=list(RIGS),
                   help="sensor rig: " + "; ".join(f"{r.name}: {r.about}" for r in RIGS.values()))
    p.add_argument("--workers", type=int, default=1)


def run(args) -> int:
    opt = SynthOptions(out=args.out, version=args.version, scenes=args.scenes, seconds=args.seconds,
                       width=args.width, height=args.height, seed=args.seed, drop_prob=args.drop_prob,
                       supersample=args.supersample, cross_traffic=args.cross_traffic,
                       all_classes=args.all_classes, val_fraction=args.val_fraction, occ3d=not args.no_occ3d,
                       scene_offset=args.scene_offset,
                       side_streets=args.side_streets, map_expansion=not args.no_map_expansion, workers=args.workers,
                       placeholder=args.placeholder_images is not None,
                       placeholder_bytes=args.placeholder_images or "tiny", rig=args.rig)
    with tqdm(total=opt.scenes, desc="synth scenes", unit="scene") as bar:
        generate(opt, progress=lambda: bar.update(1))
    if opt.rig == "t4":
        print(f"wrote {opt.scenes} T4-layout datasets (one per scene) to {opt.out}: visionpad prep --collection "
              f"{opt.out} --out SHARDS")
    else:
        print(f"wrote {opt.scenes} scenes to {opt.out} ({opt.version})")
    return 0
