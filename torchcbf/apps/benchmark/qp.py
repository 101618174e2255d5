"""Section 2: the exact QP backend against qpth (through torchcbf, and raw)."""

from __future__ import annotations

from functools import partial

import torch

import torchcbf as tc
from torchcbf.apps.benchmark.panda import F64
from torchcbf.apps.benchmark.sizes import BenchmarkSizes
from torchcbf.apps.benchmark.timing import adaptive, stats, timed

__all__ = ["section_qp"]


def _random_qps(B: int, gen: torch.Generator):
    """``B`` feasible one-row + box problems (s = 7, box ±10) whose clipped
    nominal breaks the row, so every element reaches the backend."""
    s = 7
    u_nom = 15.0 * (2 * torch.rand(B, s, generator=gen, dtype=F64) - 1)
    a = torch.randn(B, s, generator=gen, dtype=F64)
    a = a / a.norm(dim=-1, keepdim=True)
    gap = 0.5 + 4.5 * torch.rand(B, generator=gen, dtype=F64)
    b = (a * u_nom.clamp(-10.0, 10.0)).sum(-1) + gap
    b = torch.minimum(b, 0.9 * 10.0 * a.abs().sum(-1))  # still reachable in the box
    return u_nom, a.unsqueeze(-2), b.unsqueeze(-1)


def _qpth_raw(u_nom, A, b, lo, hi):
    """qpth's QPFunction alone (no feasibility split, no certificate)."""
    from qpth.qp import QPFunction

    N, _, n = A.shape
    eye = torch.eye(n, dtype=F64).expand(N, n, n).contiguous()
    G = torch.cat([-A, eye, -eye], 1)
    h = torch.cat([-b, hi.expand(N, n), -lo.expand(N, n)], 1)
    empty = torch.empty(0, dtype=F64)
    return QPFunction(verbose=-1)(eye, -u_nom, G, h, empty, empty)


def _forward_backward(sizes: BenchmarkSizes, solve, u_nom, A, b, B: int) -> dict:
    fwd = adaptive(partial(solve, u_nom, A, b), sizes)
    leaves = [t.clone().requires_grad_(True) for t in (u_nom, A, b)]
    with torch.enable_grad():
        loss = solve(*leaves).sum()
    # the same graph, backward repeatedly: one (possibly slow) forward
    bwd_fn = partial(loss.backward, retain_graph=True)
    bwd = timed(
        bwd_fn,
        max(sizes.min_repeats, min(sizes.repeats, len(fwd))),
        sizes.warmup,
    )
    return {"forward": stats(fwd, batch=B), "backward": stats(bwd, batch=B)}


def section_qp(sizes: BenchmarkSizes, gen, log) -> dict:
    lo = torch.full((7,), -10.0, dtype=F64)
    hi = torch.full((7,), 10.0, dtype=F64)
    out = {}
    solvers = {
        "exact": lambda u, A, b: tc.solve_cbf_qp(u, A, b, lo, hi, backend="exact").u,
        "qpth": lambda u, A, b: tc.solve_cbf_qp(u, A, b, lo, hi, backend="qpth").u,
        "qpth_raw": lambda u, A, b: _qpth_raw(u, A, b, lo, hi),
    }
    for B in sizes.qp_batches:
        u_nom, A, b = _random_qps(B, gen)
        res = {}
        for name, solve in solvers.items():
            log(f"qp: {name}, B = {B}")
            res[name] = _forward_backward(sizes, solve, u_nom, A, b, B)
        ex = res["exact"]
        for other in ("qpth", "qpth_raw"):
            for what in ("forward", "backward"):
                res[f"{other}_over_exact_{what}"] = (
                    res[other][what]["median_ms"] / ex[what]["median_ms"]
                )
        with torch.no_grad():
            diff = solvers["exact"](u_nom, A, b) - solvers["qpth_raw"](u_nom, A, b)
        res["max_abs_diff_exact_vs_qpth_raw"] = float(diff.abs().max())
        out[str(B)] = res
    return {
        "problems": "random one row + box ±10, s = 7, clipped nominal breaks the row",
        "backward": "time of loss.backward(retain_graph=True) alone (loss = u.sum(), "
        "grads w.r.t. u_nom, A, b), repeated on one forward graph",
        "qpth": "torchcbf's qpth backend (feasibility split + KKT certificate)",
        "qpth_raw": "qpth.qp.QPFunction alone",
        "batches": out,
    }
