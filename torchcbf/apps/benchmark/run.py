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
from torchcbf.apps.benchmark.panda import panda_context, section_panda
from torchcbf.apps.benchmark.peer import section_peer
from torchcbf.apps.benchmark.qp import section_qp
from torchcbf.apps.benchmark.realtime import section_realtime
from torchcbf.apps.benchmark.rl import section_rl
from torchcbf.apps.benchmark.sizes import BenchmarkSizes
from torchcbf.apps.benchmark.startup import section_startup
from torchcbf.errors import ConfigurationError
from torchcbf.experiments.reproduce import machine_info

__all__ = ["PANDA_SECTIONS", "SECTION_NAMES", "check_sections", "run_benchmark"]


# The sections that run on the Panda problem of the Panda section, in order:
# (JSON key, section(sizes, ctx, log) -> dict). A new one is one more entry.
PANDA_SECTIONS = [
    ("closed_loop", section_sim),
    ("realtime", section_realtime),
    ("rl", section_rl),
]


#: Every section's key in the JSON, in the order a full run measures them.
SECTION_NAMES = (
    "startup",
    "panda_filter",
    "qp_backends",
    *(key for key, _ in PANDA_SECTIONS),
    "gp",
    "peer_problem",
    "cell",
)


def check_sections(only) -> tuple[str, ...] | None:
    """``only`` as a tuple of known section names (None: every section).

    Raises:
        ConfigurationError: an unknown name (the message lists the known ones).
    """
    if only is None:
        return None
    names = tuple(only)
    unknown = [n for n in names if n not in SECTION_NAMES]
    if unknown or not names:
        raise ConfigurationError(
            f"unknown benchmark section(s) {unknown or names!r}; choose from "
            f"{', '.join(SECTION_NAMES)}"
        )
    return names


def _sections(sizes: BenchmarkSizes, gen, log, only=None) -> dict:
    """The sections' results, in the order they are measured (the Panda's
    problem is reused by the closed loop and the GP); ``only`` the names of
    those to run (the Panda problem is built either way)."""

    def want(key: str) -> bool:
        return only is None or key in only

    out = {}
    if want("startup"):
        # Fresh processes: what this one has imported does not count there.
        out["startup"] = section_startup(sizes, log)
    if want("panda_filter"):
        out["panda_filter"], ctx = section_panda(sizes, gen, log)
    else:
        ctx = panda_context(sizes, gen)
    if want("qp_backends"):
        out["qp_backends"] = section_qp(sizes, gen, log)
    for key, section in PANDA_SECTIONS:
        if want(key):
            out[key] = section(sizes, ctx, log)
    if want("gp"):
        out["gp"] = section_gp(sizes, ctx, gen, log)
    if want("peer_problem"):
        out["peer_problem"] = section_peer(sizes, gen, log)
    if want("cell"):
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
    only=None,
) -> dict:
    """Run every section (or those in ``only``) once, write the JSON and
    return it.

    Args:
        out_path: JSON file to write (parents are created).
        quick: use :meth:`BenchmarkSizes.quick` of ``sizes`` (or of the defaults).
        progress: print the section being measured.
        sizes: problem sizes and repeats; default :class:`BenchmarkSizes`.
        only: names of the sections to run (see ``SECTION_NAMES``); default all.

    Returns:
        The results dict (also written to ``out_path``).
    """
    only = check_sections(only)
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
        "sections": list(only) if only is not None else list(SECTION_NAMES),
        "dtype": "float64",
        "timing": "median (p99 where given) of time.perf_counter, after warm-up, "
        "under torch.no_grad() except QP backward",
    }
    with warnings.catch_warnings(record=True) as caught, torch.no_grad():
        warnings.simplefilter("always")
        results.update(_sections(sizes, gen, log, only))
    results["warnings"] = _warning_counts(caught)
    results["total_wall_s"] = time.perf_counter() - t0
    out_path.parent.mkdir(parents=True, exist_ok=True)
    out_path.write_text(json.dumps(results, indent=2))
    return results
