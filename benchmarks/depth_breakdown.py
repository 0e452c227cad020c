"""Moved: ``python -m benchmarks.studies.depth_breakdown`` (a research study, not a performance benchmark)."""

import sys

from benchmarks.studies.depth_breakdown import main

if __name__ == "__main__":
    print(f"note: python -m benchmarks.depth_breakdown is deprecated; run python -m {main.__module__}", file=sys.stderr)
    main()
