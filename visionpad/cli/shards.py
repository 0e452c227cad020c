"""Inspect a shard folder.

  visionpad shards verify S      re-hash every file, check schema and row counts; exit 1 on any problem
  visionpad shards info S        summary table
  visionpad shards dump S --jsonl   one JSON line per camera image (no JPEG bytes)
"""

from __future__ import annotations

import sys

from visionpad.prep.dump import dump_jsonl, info_rows
from visionpad.prep.errors import ShardError
from visionpad.prep.index import verify


def add_arguments(p):
    p.add_argument("action", choices=["verify", "info", "dump"])
    p.add_argument("folder")
    p.add_argument("--jsonl", action="store_true", help="dump: JSON lines (the only format)")
    p.add_argument("--no-hash", action="store_true", help="verify: skip re-hashing (sizes and schema only)")


def run(args) -> int:
    try:
        if args.action == "verify":
            problems = verify(args.folder, hashes=not args.no_hash)
            for p in problems:
                print(p, file=sys.stderr)
            print(f"{len(problems)} problem(s)" if problems else f"{args.folder}: ok")
            return 1 if problems else 0
        if args.action == "info":
            idx, rows = info_rows(args.folder)
            cols = ["shard", "scenes", "images", "keyframes", "MB"]
            print("  ".join(f"{c:>10}" for c in cols))
            for r in rows:
                print("  ".join(f"{r[c]:>10}" for c in cols))
            print(f"{'total':>10}  {idx['num_scenes']:>10}  {idx['num_images']:>10}  {idx['num_keyframes']:>10}  "
                  f"{sum(r['MB'] for r in rows):>10.2f}")
            print(f"schema {idx['schema_version']}  source {idx['source']['version']} split {idx['source']['split']}"
                  f"  rejected {idx['num_rejected']}")
            occ = idx.get("occupancy")
            print(f"occupancy: {occ['labelled_keyframes']} labelled key frame(s), {occ['missing_keyframes']} without "
                  f"labels ({occ['format']}, from {occ['root']})" if occ else "occupancy: none (prep without --occ-root)")
            return 0
        try:
            dump_jsonl(args.folder, sys.stdout)
        except BrokenPipeError:  # `| head` closed the pipe: not an error
            sys.stderr.close()
        return 0
    except ShardError as e:
        print(f"error: {e}", file=sys.stderr)
        return 1
