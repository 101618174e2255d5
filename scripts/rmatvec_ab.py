"""The many-row QP's ``Aᵀ v`` compiled with and without the column padding
of :func:`torchcbf._linalg.rmatvec`, timed alternately in one process at one
thread and at two. Writes ``benchmarks/rmatvec_ab.json``.

    python scripts/rmatvec_ab.py [--out benchmarks/rmatvec_ab.json]

Unpadded, inductor (torch 2.13) runs the sum over the rows as a parallel
region inside the serial loop over the batch (one region per element).
About a minute.
"""

from __future__ import annotations

import argparse
import json
import statistics
import sys
import time
from pathlib import Path

import torch

from torchcbf import _linalg
from torchcbf.experiments.reproduce import machine_info, torch_threads

#: the cell's many-row QP at a chunk of the benchmark's batch
N, ROWS, COLS = 1024, 42, 7


def _plain(A: torch.Tensor, v: torch.Tensor) -> torch.Tensor:
    return (A * v.unsqueeze(-1)).sum(-2)


def _mean_ms(fn, args, calls: int) -> float:
    """Milliseconds per call over ``calls`` calls in a row."""
    t0 = time.perf_counter()
    for _ in range(calls):
        fn(*args)
    return 1e3 * (time.perf_counter() - t0) / calls


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--out", default="benchmarks/rmatvec_ab.json")
    parser.add_argument("--rounds", type=int, default=15)
    args = parser.parse_args(argv)
    g = torch.Generator().manual_seed(0)
    A = torch.randn(N, ROWS, COLS, dtype=torch.float64, generator=g)
    v = torch.randn(N, ROWS, dtype=torch.float64, generator=g)
    variants = {"padded (the default)": _linalg.rmatvec, "unpadded": _plain}
    opts = {"fullgraph": True, "options": {"cpp_wrapper": True}}
    compiled = {name: torch.compile(fn, **opts) for name, fn in variants.items()}
    ref = (A.transpose(-1, -2) @ v.unsqueeze(-1)).squeeze(-1)
    report = {
        "what": f"A^T v, A ({N}, {ROWS}, {COLS}) float64, torch.compile "
        f"(cpp_wrapper); median of {args.rounds} rounds of 20 calls, the "
        f"variants alternating",
        "machine": machine_info(),
        "max_abs_diff_vs_bmm": {},
        "ms": {},
    }
    with torch.no_grad():
        for name, fn in compiled.items():
            report["max_abs_diff_vs_bmm"][name] = float((fn(A, v) - ref).abs().max())
        for threads in (1, 2):
            with torch_threads(threads):
                res = {name: [] for name in compiled}
                for _ in range(args.rounds):
                    for name, fn in compiled.items():
                        res[name].append(_mean_ms(fn, (A, v), 20))
            report["ms"][f"{threads}_threads"] = {
                name: statistics.median(t) for name, t in res.items()
            }
    Path(args.out).write_text(json.dumps(report, indent=1) + "\n")
    print(json.dumps(report["ms"], indent=1))
    return 0


if __name__ == "__main__":
    sys.exit(main())
