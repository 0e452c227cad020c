"""The fuzz tests of the files-from-others surfaces at a longer budget: ``python -m benchmarks.fuzz [--examples N]``
runs tests/security/test_fuzz.py with N Hypothesis cases per surface (CI runs 20) and prints how many inputs of each
kind it tried, how many ended in anything but success or a one-line refusal (a traceback or a hang: the run fails
on the first), and the process's peak memory."""

from __future__ import annotations

import argparse
import os
import resource
import sys
import time


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__)
    ap.add_argument("--examples", type=int, default=1000, help="Hypothesis cases per surface")
    a = ap.parse_args()
    os.environ["VISIONPAD_FUZZ_EXAMPLES"] = str(a.examples)
    import pytest

    from visionpad.machine import machine_description

    t = time.time()
    rc = pytest.main(["-q", "-p", "no:cacheprovider", "tests/security/test_fuzz.py"])
    tried = sys.modules["tests.security.test_fuzz"].TRIED
    print(f"\nfuzz, {a.examples} cases per surface, {machine_description()}, {time.time() - t:.0f} s, "
          f"peak RSS {resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024:.0f} MB")
    print("| surface | inputs tried |\n|---|---|")
    for k, v in sorted(tried.items()):
        print(f"| {k} | {v} |")
    print(f"tracebacks or hangs: {'0' if rc == 0 else 'see the failure above'}")
    return int(rc)


if __name__ == "__main__":
    sys.exit(main())
