"""The Panda controller's exported library with the export's default
inductor options and with each of them turned the other way, timed
alternately in one process (at one thread and at torch's default threads):
what the stack, memory planning, pointwise concatenation, the realization
threshold and the deeper split of loops across threads buy, at B = 1 and
B = 256; the Panda filter's step alone at B = 1024 with and without that
threshold; and the cell's many-row step at B = 1024 with and without the
deeper split. Writes
``benchmarks/export_options_ab.json``.

    python scripts/export_options_ab.py [--out benchmarks/export_options_ab.json]

Fourteen exports (about a minute each on a fast host, several on a slow one). The
host's speed drifts between processes by tens of percent, so the libraries are
compared only within this one run.
"""

from __future__ import annotations

import argparse
import json
import statistics
import sys
import tempfile
from pathlib import Path

import torch

from torchcbf.experiments.reproduce import torch_threads
from torchcbf.fastpath.exported import STACK_ALLOCATION as STACK

#: inductor's own threshold (its CPU default) instead of REALIZE_OPCOUNT
INDUCTOR_REALIZE = {"realize_opcount_threshold": None}
#: inductor's split of loops across threads at torch's thread count (its
#: defaults) instead of PARALLEL_DEPTH_THREADS_FACTOR times it
INDUCTOR_PARALLEL = {
    "cpp.threads": -1,
    "cpp.dynamic_threads": False,
    "cpp.min_chunk_size": 512,
}

#: per batch: the variants timed, as inductor options over the defaults
VARIANTS = {
    1: {
        "default": {},
        "pools instead of the stack": {
            STACK: False,
            "memory_planning": True,
            "force_pointwise_cat": True,
        },
        "pools, all threads (the default before the stack)": {
            STACK: False,
            "memory_planning": True,
            "force_pointwise_cat": True,
            "cpp.threads": -1,
        },
        "heap (neither stack nor pools)": {STACK: False},
        "without pointwise cat": {"force_pointwise_cat": False},
        "inductor's realization threshold": INDUCTOR_REALIZE,
    },
    256: {
        "default": {},
        "with pointwise cat": {"force_pointwise_cat": True},
        "inductor's realization threshold": INDUCTOR_REALIZE,
        "inductor's parallel depth": INDUCTOR_PARALLEL,
    },
}
#: the Panda filter's step alone (SafetyFilter.export, info=False), per batch
FILTER_VARIANTS = {
    1024: {"default": {}, "inductor's realization threshold": INDUCTOR_REALIZE},
}
#: the cell's many-row step (the benchmark's cell section), per batch
CELL_VARIANTS = {
    1024: {"default": {}, "inductor's parallel depth": INDUCTOR_PARALLEL},
}


def _example(rt, batch: int, gen: torch.Generator) -> list[torch.Tensor]:
    from torchcbf.sim.trajectory import PANDA_Q0

    q0 = torch.tensor(PANDA_Q0, dtype=torch.float64).expand(batch, 7)
    q0 = q0 + 0.01 * torch.randn(batch, 7, generator=gen, dtype=torch.float64)
    return rt._states_and_reference(q0)


def _filter_example(panda, batch: int, gen: torch.Generator) -> list[torch.Tensor]:
    from torchcbf.sim.trajectory import PANDA_Q0

    q0 = torch.tensor(PANDA_Q0, dtype=torch.float64).expand(batch, 7)
    q = q0 + 0.1 * torch.randn(batch, 7, generator=gen, dtype=torch.float64)
    qd = 0.3 * torch.randn(batch, 7, generator=gen, dtype=torch.float64)
    return [torch.cat([q, qd], -1), panda.bias(q, qd)]


def _time_variants(module, example, variants, rounds, tmp, timed) -> dict:
    """``module``: a Controller or a SafetyFilter, exported command-only."""
    runs = {}
    for name, options in variants.items():
        print(f"B = {example[0].shape[0]}: exporting ({name})", flush=True)
        exported = module.export(
            *example,
            info=False,
            package_path=Path(tmp) / f"{len(runs)}.pt2",
            inductor_configs=options,
        )
        runs[name] = torch._inductor.aoti_load_package(exported.package_path).loader.run
    first = next(iter(runs.values()))(example)[0]
    diff = {n: float((run(example)[0] - first).abs().max()) for n, run in runs.items()}
    calls = max(20, 1000 // example[0].shape[0])
    us = {name: [] for name in runs}
    us_all = {name: [] for name in runs}
    for _ in range(rounds):
        for name, run in runs.items():
            with torch_threads(1):
                times = timed(lambda run=run: run(example), calls, 5)
            us[name].append(1e6 * statistics.median(times))
            times = timed(lambda run=run: run(example), calls, 5)
            us_all[name].append(1e6 * statistics.median(times))
    return {
        "options": variants,
        "calls_per_round": calls,
        "library_us_per_round": us,
        "median_us": {name: statistics.median(v) for name, v in us.items()},
        "library_us_per_round_default_threads": us_all,
        "median_us_default_threads": {
            name: statistics.median(v) for name, v in us_all.items()
        },
        "max_abs_diff_vs_default": diff,
    }


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument(
        "--out", type=Path, default=Path("benchmarks/export_options_ab.json")
    )
    p.add_argument("--rounds", type=int, default=8)
    args = p.parse_args(argv)

    from torchcbf.apps.benchmark import realtime as rt
    from torchcbf.apps.benchmark.cell import _draw, cell_filter, cell_robot
    from torchcbf.apps.benchmark.panda import panda_context
    from torchcbf.apps.benchmark.sizes import BenchmarkSizes
    from torchcbf.apps.benchmark.timing import timed
    from torchcbf.experiments.reproduce import machine_info
    from torchcbf.fastpath.exported import (
        PARALLEL_DEPTH_THREADS_FACTOR,
        POINTWISE_CAT_MAX_BATCH,
        REALIZE_OPCOUNT,
    )

    gen = torch.Generator().manual_seed(0)
    ctx = panda_context(BenchmarkSizes(), gen)
    controller = rt._controller(ctx)
    report = {
        "what": "Controller.export(info=False) of the benchmark's Panda controller, "
        "library call alone (loader.run), at one thread and at torch's default "
        f"threads ({torch.get_num_threads()}); median µs per call in each round, "
        "the variants alternating within a round; filter_B1024: the Panda "
        "filter's step alone (SafetyFilter.export(info=False)) the same way; "
        "cell_B1024: the cell section's many-row step the same way",
        "pointwise_cat_max_batch": POINTWISE_CAT_MAX_BATCH,
        "realize_opcount": REALIZE_OPCOUNT,
        "parallel_depth_threads_factor": PARALLEL_DEPTH_THREADS_FACTOR,
        "host_aten_add_us": {"before": rt.aten_add_us()},
    }
    with tempfile.TemporaryDirectory() as tmp:
        for batch, variants in VARIANTS.items():
            example = _example(rt, batch, gen)
            report[f"B{batch}"] = _time_variants(
                controller, example, variants, args.rounds, tmp, timed
            )
            print(json.dumps(report[f"B{batch}"]["median_us"]), flush=True)
        _, filt = ctx["make_filter"](ctx["panda"])
        for batch, variants in FILTER_VARIANTS.items():
            example = _filter_example(ctx["panda"], batch, gen)
            report[f"filter_B{batch}"] = _time_variants(
                filt, example, variants, args.rounds, tmp, timed
            )
            print(json.dumps(report[f"filter_B{batch}"]["median_us"]), flush=True)
        robot = cell_robot()
        cell = cell_filter(robot, ctx["gp"])
        for batch, variants in CELL_VARIANTS.items():
            example = list(_draw(robot, batch, gen))
            report[f"cell_B{batch}"] = _time_variants(
                cell, example, variants, args.rounds, tmp, timed
            )
            print(json.dumps(report[f"cell_B{batch}"]["median_us"]), flush=True)
    report["host_aten_add_us"]["after"] = rt.aten_add_us()
    report["machine"] = machine_info()
    args.out.write_text(json.dumps(report, indent=2) + "\n")
    return 0


if __name__ == "__main__":
    sys.exit(main())
