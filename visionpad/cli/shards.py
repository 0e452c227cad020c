"""Inspect a shard folder.

  visionpad shards verify S      re-hash every file, check schema and row counts; exit 1 on any problem
  visionpad shards info S        summary table
  visionpad shards dump S [--format jsonl|csv]   one line per camera image (no JPEG bytes)
"""

from __future__ import annotations

import sys

from visionpad.safe_paths import redact, redact_text
from visionpad.shards.dump import dump_csv, dump_jsonl, info_rows
from visionpad.shards.errors import ShardError
from visionpad.shards.verify import verify


def add_arguments(p):
    p.add_argument("action", choices=["verify", "info", "dump"])
    p.add_argument("folder")
    p.add_argument("--format", default="jsonl", choices=["jsonl", "csv"],
                   help="dump: JSON lines, or CSV with a header (matrices as JSON text)")
    p.add_argument("--jsonl", action="store_true", help="deprecated spelling of --format jsonl")
    p.add_argument("--no-hash", action="store_true", help="verify: skip re-hashing (sizes and schema only)")


def run(args) -> int:
    if args.jsonl:
        print("note: --jsonl is deprecated; use --format jsonl (the default)", file=sys.stderr)
        args.format = "jsonl"
    try:
        if args.action == "verify":
            problems = verify(args.folder, hashes=not args.no_hash)
            for p in problems:
                print(redact_text(p), file=sys.stderr)
            print(f"{len(problems)} problem(s)" if problems else f"{redact(args.folder)}: ok")
            return 1 if problems else 0
        if args.action == "info":
            idx, rows = info_rows(args.folder)
            total = {"shard": "total", "scenes": idx.num_scenes, "images": idx.num_images,
                     "keyframes": idx.num_keyframes, "MB": round(sum(r["MB"] for r in rows), 2)}
            cols = ["shard", "scenes", "images", "keyframes", "MB"]
            table = [cols] + [[f"{r[c]:.2f}" if c == "MB" else str(r[c]) for c in cols] for r in rows + [total]]
            widths = [max(len(row[i]) for row in table) for i in range(len(cols))]
            show = lambda line: print(redact_text(line))  # noqa: E731 - index.json's strings are others'
            for row in table:  # first column left-aligned, numbers right-aligned
                show("  ".join(v.ljust(w) if i == 0 else v.rjust(w) for i, (v, w) in enumerate(zip(row, widths))))
            src = idx.source
            show(f"schema {idx.schema_version}  source {src.version}, "
                 f"{'split ' + src.split if src.split else 'all scenes'}  rejected images {idx.num_rejected}")
            for k, s in enumerate(idx.sources):   # prepared from several dataroots
                n = sum(len(sh.scene_names) for sh in idx.shards if sh.source == k)
                show(f"  source {k}: {s.version}, {n} scene(s), dataroot {s.dataroot_id or s.dataroot}")
            occ = idx.occupancy
            show(f"occupancy: {occ.labelled_keyframes} labelled key frame(s), {occ.missing_keyframes} without "
                 f"labels ({occ.format}, from {occ.root})" if occ else "occupancy: none (prep without --occ-root)")
            mp = idx.map
            show(f"map: {mp.labelled_keyframes} key frame(s) with vectors (+-{mp.patch_half_m:g} m patches of "
                 f"{', '.join(mp.locations) or 'no location'}), {mp.missing_keyframes} without"
                 + (f" (missing {', '.join(mp.missing)})" if mp.missing else "") if mp else "map: none")
            return 0
        try:
            dump_jsonl(args.folder, sys.stdout) if args.format == "jsonl" else dump_csv(args.folder, sys.stdout)
        except BrokenPipeError:  # `| head` closed the pipe: not an error
            sys.stderr.close()
        return 0
    except ShardError as e:
        print(f"error: {e}", file=sys.stderr)
        return 1
