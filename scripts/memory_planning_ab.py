"""The Panda controller's exported library at B = 1 with and without memory
planning, timed alternately in one process (one thread): what the export's
default ``memory_planning`` buys. Writes ``benchmarks/memory_planning_ab.json``.

    python scripts/memory_planning_ab.py [--out benchmarks/memory_planning_ab.json]

Two exports (minutes each). The host's speed drifts between processes by tens
of percent, so the two libraries are compared only within this one run.
"""

from __future__ import annotations

import argparse
import json
import statistics
import sys
import tempfile
from pathlib import Path

import torch


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument(
        "--out", type=Path, default=Path("benchmarks/memory_planning_ab.json")
    )
    p.add_argument("--rounds", type=int, default=10)
    args = p.parse_args(argv)

    from torchcbf.apps.benchmark import realtime as rt
    from torchcbf.apps.benchmark.panda import panda_context
    from torchcbf.apps.benchmark.sizes import BenchmarkSizes
    from torchcbf.apps.benchmark.timing import timed
    from torchcbf.experiments.reproduce import machine_info
    from torchcbf.sim.trajectory import PANDA_Q0

    torch.set_num_threads(1)
    ctx = panda_context(BenchmarkSizes(), torch.Generator().manual_seed(0))
    controller = rt._controller(ctx)
    example = rt._states_and_reference(
        torch.tensor(PANDA_Q0, dtype=torch.float64)[None]
    )
    with tempfile.TemporaryDirectory() as tmp:
        libraries = {}
        for name, planning in (("without", False), ("with", True)):
            print(f"exporting {name} memory planning", flush=True)
            exported = controller.export(
                *example,
                package_path=Path(tmp) / f"{name}.pt2",
                inductor_configs={"memory_planning": planning},
            )
            libraries[name] = torch._inductor.aoti_load_package(
                exported.package_path
            ).loader.run
        us = {name: [] for name in libraries}
        for _ in range(args.rounds):
            for name, run in libraries.items():
                times = timed(lambda run=run: run(example), 1000, 50)
                us[name].append(1e6 * statistics.median(times))
    medians = {name: statistics.median(v) for name, v in us.items()}
    report = {
        "what": "Controller.export(info=False) of the benchmark's Panda controller, "
        "B = 1, library call alone (loader.run), one thread; median µs of 1000 "
        "calls per round, rounds alternating",
        "library_us_per_round": us,
        "median_us": medians,
        "speedup": medians["without"] / medians["with"],
        "host_aten_add_us": rt.aten_add_us(),
        "machine": machine_info(),
    }
    args.out.write_text(json.dumps(report, indent=2) + "\n")
    print(json.dumps(medians), f"speed-up {report['speedup']:.2f}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
