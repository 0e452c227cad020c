"""Moved: ``python -m benchmarks.studies.velocity_signal`` (a research study, not a performance benchmark)."""

import sys

from benchmarks.studies.velocity_signal import main

if __name__ == "__main__":
    print(f"note: python -m benchmarks.velocity_signal is deprecated; run python -m {main.__module__}", file=sys.stderr)
    main()
