"""``shards verify`` against sha256's limit on this CPU (results: benchmarks/results/data.md).

  python -m benchmarks.verify --shards S

  sha256 limit   hashlib over the same number of bytes already in memory: one thread, and one thread per core
                 (hashlib releases the GIL on large buffers)
  verify         ``visionpad.shards.verify.verify`` of the folder (sha256 of every file + Arrow's full validation +
                 row counts), page cache warm, one file at a time and every core
"""

from __future__ import annotations

import argparse
import hashlib
import os
import time
from concurrent.futures import ThreadPoolExecutor

from benchmarks.common import machine

from visionpad.shards.index import read_index
from visionpad.shards.verify import verify

CHUNK = 8 << 20


def sha_limit(total: int, threads: int) -> float:
    buf = os.urandom(CHUNK)
    per = max(1, total // CHUNK // threads)

    def one(_):
        h = hashlib.sha256()
        for _ in range(per):
            h.update(buf)
        return h.hexdigest()

    t = time.perf_counter()
    with ThreadPoolExecutor(threads) as ex:
        list(ex.map(one, range(threads)))
    return per * CHUNK * threads / (time.perf_counter() - t) / 1e9


def main():
    ap = argparse.ArgumentParser()
    ap.add_argument("--shards", required=True)
    a = ap.parse_args()
    total = sum(f.bytes for _, _, f in read_index(a.shards).files())
    cores = os.cpu_count() or 1
    assert verify(a.shards, workers=1) == []            # warms the page cache
    rows = []
    for workers in (1, cores):
        t = time.perf_counter()
        assert verify(a.shards, workers=workers) == []
        rows.append((workers, total / (time.perf_counter() - t) / 1e9, sha_limit(total, workers)))
    print(f"machine: {machine()}; {a.shards}: {total / 1e6:.0f} MB in {len(read_index(a.shards).shards)} shards")
    print("| workers | shards verify GB/s | sha256 limit GB/s (bytes in memory) | verify / limit |")
    print("|---|---|---|---|")
    for w, v, lim in rows:
        print(f"| {w} | {v:.2f} | {lim:.2f} | {v / lim:.2f} |")
    print(f"\nevery core / one: verify {rows[-1][1] / rows[0][1]:.2f}x, sha256 {rows[-1][2] / rows[0][2]:.2f}x")


if __name__ == "__main__":
    main()
