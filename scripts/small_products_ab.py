"""The many-row step's small batched products compiled the way
:mod:`torchcbf._linalg` writes them inside graphs and the plain way, timed
alternately in one process at one thread and at two. Writes
``benchmarks/small_products_ab.json``.

    python scripts/small_products_ab.py [--out benchmarks/small_products_ab.json]

- ``Aᵀ v`` (:func:`torchcbf._linalg.rmatvec`): unpadded, inductor (torch
  2.13) runs the sum over the rows as a parallel region inside the serial
  loop over the batch (one region per element).
- ``A B`` and ``W Wᵀ`` of 7-wide matrices (:func:`torchcbf._linalg.matmul`):
  as ``@`` each is one call of MKL's batched product, whose cost per
  7 x 7 matrix is more than its arithmetic.

About a minute.
"""

from __future__ import annotations

import argparse
import json
import statistics
import sys
from pathlib import Path

import torch

from torchcbf import _linalg
from torchcbf.apps.benchmark.timing import timed
from torchcbf.experiments.reproduce import machine_info, torch_threads

#: the cell's many-row step at a chunk of the benchmark's batch: 42 rows,
#: 7 joints
N, ROWS, COLS = 1024, 42, 7


def _unpadded_rmatvec(A: torch.Tensor, v: torch.Tensor) -> torch.Tensor:
    return (A * v.unsqueeze(-1)).sum(-2)


def _plain_matmul(a: torch.Tensor, b: torch.Tensor) -> torch.Tensor:
    return a @ b


def _gram(W: torch.Tensor) -> torch.Tensor:
    return _linalg.matmul(W, W.transpose(-1, -2))


def _plain_gram(W: torch.Tensor) -> torch.Tensor:
    return W @ W.transpose(-1, -2)


def _cases(g: torch.Generator) -> dict:
    """Each product: its inputs, the eager reference and the two variants
    (``torchcbf``'s first)."""

    def randn(*shape):
        return torch.randn(*shape, dtype=torch.float64, generator=g)

    A, v = randn(N, ROWS, COLS), randn(N, ROWS)
    B, W = randn(N, COLS, COLS), randn(N, COLS, COLS)
    return {
        f"A^T v, A ({N}, {ROWS}, {COLS})": (
            (A, v),
            (A.transpose(-1, -2) @ v.unsqueeze(-1)).squeeze(-1),
            {"padded (the default)": _linalg.rmatvec, "unpadded": _unpadded_rmatvec},
        ),
        f"A B, A ({N}, {ROWS}, {COLS}), B ({N}, {COLS}, {COLS})": (
            (A, B),
            A @ B,
            {"fused (the default)": _linalg.matmul, "bmm": _plain_matmul},
        ),
        f"W W^T, W ({N}, {COLS}, {COLS})": (
            (W,),
            W @ W.transpose(-1, -2),
            {"fused (the default)": _gram, "bmm": _plain_gram},
        ),
    }


def _time_case(inputs, ref, variants: dict, rounds: int) -> dict:
    """One product's variants compiled, checked against ``ref`` and timed in
    alternating rounds at one and two threads."""
    opts = {"fullgraph": True, "options": {"cpp_wrapper": True}}
    compiled = {name: torch.compile(fn, **opts) for name, fn in variants.items()}
    out = {"max_abs_diff_vs_eager": {}, "ms": {}}
    for name, fn in compiled.items():
        out["max_abs_diff_vs_eager"][name] = float((fn(*inputs) - ref).abs().max())
    for threads in (1, 2):
        with torch_threads(threads):
            res = {name: [] for name in compiled}
            for _ in range(rounds):
                for name, fn in compiled.items():
                    times = timed(lambda fn=fn: fn(*inputs), 20, 0)
                    res[name].append(1e3 * statistics.mean(times))
        out["ms"][f"{threads}_threads"] = {
            name: statistics.median(t) for name, t in res.items()
        }
    return out


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--out", default="benchmarks/small_products_ab.json")
    parser.add_argument("--rounds", type=int, default=15)
    args = parser.parse_args(argv)
    report = {
        "what": "float64, torch.compile (cpp_wrapper); median of "
        f"{args.rounds} rounds of 20 calls, the variants alternating",
        "machine": machine_info(),
        "products": {},
    }
    with torch.no_grad():
        cases = _cases(torch.Generator().manual_seed(0))
        for name, (inputs, ref, variants) in cases.items():
            report["products"][name] = _time_case(inputs, ref, variants, args.rounds)
    Path(args.out).write_text(json.dumps(report, indent=1) + "\n")
    print(json.dumps(report["products"], indent=1))
    return 0


if __name__ == "__main__":
    sys.exit(main())
