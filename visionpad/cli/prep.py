"""Convert nuScenes-format dataroots into Arrow IPC shards through the real nuscenes-devkit (several dataroots, or
a collection of them, become one shard folder).

Per camera image (key frames and sweeps): tokens, channel, timestamp, prev/next of the same camera
and the gaps, K (OpenCV pixel-centre convention), T_ego_cam and T_global_ego from the image's own
records, and the JPEG bytes. Per key frame: the LiDAR points (--lidar, one channel or several merged; LIDAR_TOP
by default), annotation boxes and, with --occ-root, the Occ3D-nuScenes labels (gts/<scene>/<sample_token>/labels.npz,
checked: a malformed file is an error; key frames without one are listed in occupancy_missing.jsonl, an error with
--strict). index.json is
written last; every file atomically. Re-running resumes: shards whose hash verifies are kept. A remote --out
(s3://bucket/prefix) is written in a local staging folder, then uploaded object by object, index.json last.

Exit codes: 0 ok, 2 bad input (dataroot, version, split, missing files, --strict rejections).
"""

from __future__ import annotations

import logging
import sys

from tqdm import tqdm

from visionpad.prep import PrepError, PrepOptions, run_prep
from visionpad.safe_paths import redact, redact_text
from visionpad.prep.run import format_summary, parse_image_size


def add_arguments(p):
    p.add_argument("--dataroot", action="append", default=[], metavar="PATH[:VERSION]",
                   help="a dataroot (repeatable: several become one shard folder, each recorded in index.json as a "
                        "source); PATH:VERSION gives its own version, else --version")
    p.add_argument("--collection", default=None, metavar="ROOT",
                   help="a folder of datasets found by layout, three levels deep: D/<version>/scene.json (nuScenes) "
                        "or <dataset>/<version>/annotation/scene.json (TIER IV T4), all into the one shard folder")
    p.add_argument("--version", default="v1.0-mini", help="the version of a --dataroot given without one")
    p.add_argument("--out", required=True,
                   help="shard folder to write, or an object-store URI (s3://bucket/prefix; credentials and endpoint "
                        "from the usual AWS_* variables, see the README)")
    p.add_argument("--staging", default=None,
                   help="local folder a remote --out is written in before upload (default: under $VISIONPAD_CACHE)")
    p.add_argument("--split", default=None, help="devkit split (mini_train, val, ...) or a name in splits.json")
    p.add_argument("--workers", type=int, default=1, help="processes writing shards in parallel")
    p.add_argument("--executor", choices=("local", "ray"), default="local",
                   help="local: --workers processes on this machine; ray: one Ray task per shard (visionpad[ray])")
    p.add_argument("--ray-address", default=None,
                   help="--executor ray: the Ray cluster to join (default: $RAY_ADDRESS, else a local instance)")
    p.add_argument("--image-size", default="original", help="'original' (bytes passed through) or WxH (re-encoded)")
    p.add_argument("--shard-size-mb", type=float, default=512.0, help="target shard size (whole scenes per shard)")
    p.add_argument("--shard-max-images", type=int, default=PrepOptions.shard_max_images,
                   help="at most this many images per shard, unless one scene has more (bounds the memory of "
                        "prep's driver and of each task where images are small)")
    p.add_argument("--occ-root", default=None,
                   help="Occ3D gts folder (or its parent) holding <scene>/<sample_token>/labels.npz")
    p.add_argument("--strict", action="store_true",
                   help="fail on any rejected image (or key frame without Occ3D labels) instead of listing it")
    p.add_argument("--check-decode", action="store_true", help="fully decode every JPEG while checking")
    p.add_argument("--follow-links", action="store_true",
                   help="follow symbolic links that lead out of the dataroot (a dataroot whose folders live on other "
                        "disks; by default such a link is refused, since it could copy any file of this machine "
                        "into the shards)")
    p.add_argument("--lidar", default=None, metavar="CH[,CH]",
                   help="the LiDAR channel(s) of every key frame; several (Lyft's three, LIDAR_TOP,LIDAR_FRONT_LEFT) are "
                        "merged into the first one's frame at the key frame through each sweep's own calibration and "
                        "ego pose (default: LIDAR_TOP when sensor.json has it, else its only lidar sensor; a dataset "
                        "without one gets a notice, and its depth is not scored against LiDAR)")
    p.add_argument("--cameras", default=None,
                   help="comma-separated camera channels to take (default: every camera sensor of sensor.json, "
                        "nuScenes six first, then others by name)")


def run(args) -> int:
    try:
        if not args.dataroot and not args.collection:
            raise PrepError("give --dataroot PATH[:VERSION] (repeatable) or --collection ROOT")
        first, *more = args.dataroot or [""]
        opt = PrepOptions(dataroot=first, dataroots=tuple(more), collection=args.collection, out=args.out,
                          version=args.version, split=args.split,
                          workers=args.workers, image_size=parse_image_size(args.image_size),
                          shard_size_mb=args.shard_size_mb,
                          shard_max_images=args.shard_max_images, strict=args.strict, check_decode=args.check_decode,
                          occ_root=args.occ_root, staging=args.staging, executor=args.executor,
                          ray_address=args.ray_address, follow_links=args.follow_links, lidar=args.lidar,
                          cameras=tuple(c.strip() for c in args.cameras.split(",")) if args.cameras else None)
        with tqdm(desc="prep images", unit="img") as bar:
            summary = run_prep(opt, progress=bar.update)
    except PrepError as e:
        logging.getLogger("visionpad.prep").error("%s", e)
        print(f"error: {redact_text(str(e))}", file=sys.stderr)
        return 2
    out = redact(args.out)
    print(redact_text(f"prep: {format_summary(summary)}"))
    if args.occ_root:
        print(f"occupancy: {summary['occ_labelled']} key frame(s) labelled, {summary['occ_missing']} without labels"
              + (f" (see {out}/occupancy_missing.jsonl)" if summary["occ_missing"] else ""))
    if summary["rejected"]:
        print(f"{summary['rejected']} image(s) rejected: see {out}/rejected.jsonl")
    return 0
