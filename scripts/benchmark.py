"""Time the torchcbf pipeline and compare with the peers (see torchcbf.apps.benchmark).

Same as ``torchcbf benchmark``:
    python scripts/benchmark.py [--out benchmarks/latest.json] [--quick] [--no-progress]
"""

from __future__ import annotations

import sys

from torchcbf.cli import main

if __name__ == "__main__":
    raise SystemExit(main(["benchmark", *sys.argv[1:]]))
