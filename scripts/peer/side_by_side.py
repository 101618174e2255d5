"""torchcbf's controller and CBFpy's on the shared 7-DOF problem, side by side
in one run, into ``benchmarks/peer.json``.

    make peer-venv                              # once: the CBFpy environment
    nice -n 5 python scripts/peer/side_by_side.py [--out benchmarks/peer.json]

The same measurement as the ``cbfpy_side_by_side`` part of ``torchcbf
benchmark``'s peer section (``torchcbf.apps.benchmark.peer.side_by_side``),
without the rest of the benchmark. Without the peer environment the JSON says
"peer not installed" and how to build it.
"""

from __future__ import annotations

import argparse
import json
import sys
import time
from dataclasses import asdict
from pathlib import Path

import torch

from torchcbf.apps.benchmark.peer import side_by_side
from torchcbf.apps.benchmark.sizes import BenchmarkSizes
from torchcbf.experiments.reproduce import machine_info


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--out", type=Path, default=Path("benchmarks/peer.json"))
    parser.add_argument("--batches", type=int, nargs="+", default=[1, 64, 1024, 4096])
    parser.add_argument("--steps", type=int, default=1000, help="B = 1 calls timed")
    parser.add_argument(
        "--no-export", action="store_true", help="skip the exported controller"
    )
    args = parser.parse_args(argv)
    sizes = BenchmarkSizes(
        peer_batches=tuple(args.batches),
        filter_steps=args.steps,
        exported=not args.no_export,
    )
    t0 = time.perf_counter()
    result = {
        "machine": machine_info(),
        "sizes": asdict(sizes),
        "dtype": "float64",
        "timing": "median, p10, p90 of time.perf_counter after warm-up; B = 1 "
        "one state after another, a batch one call",
    }
    result.update(
        side_by_side(
            sizes,
            torch.Generator().manual_seed(sizes.seed),
            lambda msg: print(f"[peer] {msg}", flush=True),
        )
    )
    result["total_wall_s"] = time.perf_counter() - t0
    args.out.parent.mkdir(parents=True, exist_ok=True)
    args.out.write_text(json.dumps(result, indent=2) + "\n")
    print(
        json.dumps({"answers": result["answers"], "speed": result["speed"]}, indent=1)
    )
    return 0


if __name__ == "__main__":
    sys.exit(main())
