"""Time the torchcbf pipeline and compare with the peers (see torchcbf.benchmark).

Usage: python scripts/benchmark.py [--out benchmarks/latest.json] [--quick]
"""

from __future__ import annotations

import argparse
from pathlib import Path

from torchcbf.benchmark import format_table, run_benchmark


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument(
        "--out",
        type=Path,
        default=Path("benchmarks/latest.json"),
        help="JSON file to write (default benchmarks/latest.json)",
    )
    parser.add_argument(
        "--quick", action="store_true", help="fewer steps, shorter closed loop"
    )
    parser.add_argument(
        "--no-progress", action="store_true", help="do not print the section names"
    )
    args = parser.parse_args(argv)
    results = run_benchmark(args.out, quick=args.quick, progress=not args.no_progress)
    print(format_table(results))
    print(f"wrote {args.out}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
