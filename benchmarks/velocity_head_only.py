"""Moved: ``python -m benchmarks.studies.velocity_head_only`` (a research study, not a performance benchmark)."""

import sys

from benchmarks.studies.velocity_head_only import main

if __name__ == "__main__":
    print(f"note: python -m benchmarks.velocity_head_only is deprecated; run python -m {main.__module__}", file=sys.stderr)
    main()
