"""``run_benchmark``: every section once, in one process, into one JSON."""

from __future__ import annotations

import json
import time
import warnings
from dataclasses import asdict
from pathlib import Path

import torch

from torchcbf.apps.benchmark.cell import section_cell
from torchcbf.apps.benchmark.closed_loop import section_sim
from torchcbf.apps.benchmark.gp import section_gp
from torchcbf.apps.benchmark.panda import section_panda
from torchcbf.apps.benchmark.peer import section_peer
from torchcbf.apps.benchmark.qp import section_qp
from torchcbf.apps.benchmark.realtime import section_realtime
from torchcbf.apps.benchmark.sizes import BenchmarkSizes
from torchcbf.apps.benchmark.startup import section_startup
from torchcbf.experiments.reproduce import machine_info

__all__ = ["PANDA_SECTIONS", "run_benchmark"]


# The sections that run on the Panda problem of the Panda section, in order:
# (JSON key, section(sizes, ctx, log) -> dict). A new one is one more entry.
PANDA_SECTIONS = [
    ("closed_loop", section_sim),
    ("realtime", section_realtime),
]


def _sections(sizes: BenchmarkSizes, gen, log) -> dict:
    """The sections' results, in the order they are measured (the Panda's
    problem is reused by the closed loop and the GP)."""
    out = {}
    # Fresh processes: what this one has imported does not count there.
    out["startup"] = section_startup(sizes, log)
    out["panda_filter"], ctx = section_panda(sizes, gen, log)
    out["qp_backends"] = section_qp(sizes, gen, log)
    for key, section in PANDA_SECTIONS:
        out[key] = section(sizes, ctx, log)
    out["gp"] = section_gp(sizes, ctx, gen, log)
    out["peer_problem"] = section_peer(sizes, gen, log)
    out["cell"] = section_cell(sizes, ctx, gen, log)
    return out


def _warning_counts(caught) -> dict[str, int]:
    counts: dict[str, int] = {}
    for w in caught:
        key = f"{w.category.__name__}: {str(w.message)[:120]}"
        counts[key] = counts.get(key, 0) + 1
    return counts


def run_benchmark(
    out_path: str | Path = "benchmarks/latest.json",
    *,
    quick: bool = False,
    progress: bool = True,
    sizes: BenchmarkSizes | None = None,
) -> dict:
    """Run every section once, write the JSON and return it.

    Args:
        out_path: JSON file to write (parents are created).
        quick: use :meth:`BenchmarkSizes.quick` of ``sizes`` (or of the defaults).
        progress: print the section being measured.
        sizes: problem sizes and repeats; default :class:`BenchmarkSizes`.

    Returns:
        The results dict (also written to ``out_path``).
    """
    sizes = BenchmarkSizes() if sizes is None else sizes
    if quick:
        sizes = sizes.quick()
    out_path = Path(out_path)

    def log(msg: str) -> None:
        if progress:
            print(f"[benchmark] {msg}", flush=True)

    gen = torch.Generator().manual_seed(sizes.seed)
    t0 = time.perf_counter()
    results: dict = {
        "machine": machine_info(),
        "sizes": asdict(sizes),
        "quick": bool(quick),
        "dtype": "float64",
        "timing": "median (p99 where given) of time.perf_counter, after warm-up, "
        "under torch.no_grad() except QP backward",
    }
    with warnings.catch_warnings(record=True) as caught, torch.no_grad():
        warnings.simplefilter("always")
        results.update(_sections(sizes, gen, log))
    results["warnings"] = _warning_counts(caught)
    results["total_wall_s"] = time.perf_counter() - t0
    out_path.parent.mkdir(parents=True, exist_ok=True)
    out_path.write_text(json.dumps(results, indent=2))
    return results
