"""Moved: ``python -m benchmarks.studies.ablation`` (a research study, not a performance benchmark)."""

import sys

from benchmarks.studies.ablation import main

if __name__ == "__main__":
    print(f"note: python -m benchmarks.ablation is deprecated; run python -m {main.__module__}", file=sys.stderr)
    main()
