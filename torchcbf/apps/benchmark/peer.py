"""Section 5: the shared 7-DOF peer problem of ``docs/peer_problem.md``
(:class:`Arm7`, its barrier and filter), timed here, next to the peers'
figures (:data:`PEER_RESULTS`, measured elsewhere)."""

from __future__ import annotations

import time
from functools import partial

import torch

import torchcbf as tc
from torchcbf.apps.benchmark.panda import F64
from torchcbf.apps.benchmark.sizes import BenchmarkSizes
from torchcbf.apps.benchmark.timing import adaptive, stats

__all__ = ["PEER_RESULTS", "Arm7", "peer_problem", "section_peer"]

#: The peers on the shared 7-DOF problem, as given in docs/peer_problem.md
#: (medians, states/s; measured elsewhere on this machine kind, NOT in this run).
PEER_RESULTS = {
    "source": "docs/peer_problem.md",
    "note": (
        "measured elsewhere on this machine kind (2 cores, float64), not in this "
        "run; the machine is shared, runs vary by about ±30%"
    ),
    "rows": [
        {
            "library": "CBFpy 0.1.0, JAX 0.4.30, qpax, hard QP, jit",
            "what": "whole controller",
            "states_per_s": {"1": 31.5e3, "64": 31e3, "1024": 50e3, "4096": 38e3},
        },
        {
            "library": "CBFpy 0.1.0, JAX 0.10.2, elastiqp, jit",
            "what": "whole controller",
            "states_per_s": {"1": 8.2e3, "64": 100e3, "1024": 91e3, "4096": 76e3},
            "range_low": {"1": 5.7e3, "64": 60e3, "1024": 70e3, "4096": 70e3},
        },
        {
            "library": "cbftorch 0.1.1 (torch, autograd + qpth)",
            "what": "HOCBF + box QP",
            "states_per_s": {"1": 101.0, "64": 2.9e3, "1024": 3.4e3, "4096": 3.7e3},
        },
        {
            "library": "cbftorch 0.1.1",
            "what": "HOCBF + closed form, box NOT enforced",
            "states_per_s": {"1": 778.0, "64": 36e3, "1024": 393e3, "4096": 555e3},
        },
        {
            "library": "cbftorch 0.1.1",
            "what": "HOCBF and Lie derivatives only",
            "states_per_s": {"1": 1.2e3, "64": 64e3, "1024": 434e3, "4096": 580e3},
        },
    ],
    "nominal_violation_fraction": 0.59,
}


class Arm7(tc.ControlAffineSystem):  # n = 14, s = 7 (docs/peer_problem.md)
    """The peer problem's 7-DOF arm: ``x = [q, q']``, ``f = [q'; 0]``, ``g = [0; I_7]``.

    Example:
        >>> import torch
        >>> from torchcbf.apps.benchmark.peer import Arm7, peer_problem
        >>> arm = Arm7()
        >>> arm.second_order, arm.nq
        (True, 7)
        >>> x = torch.cat([torch.zeros(1, 7), torch.ones(1, 7)], -1).double()
        >>> arm.f(x)[0].tolist() == [1.0] * 7 + [0.0] * 7  # f = [q'; 0]
        True
        >>> arm.g(x).shape  # g = [0; I_7]
        torch.Size([1, 14, 7])
        >>> filt, X, U = peer_problem(4, torch.Generator().manual_seed(0))
        >>> u, info = filt(X, U)  # the HOCBF filter on Arm7, 4 states
        >>> X.shape, u.shape, bool(info.feasible.all())
        (torch.Size([4, 14]), torch.Size([4, 7]), True)
    """

    # x = [q, q'], f = [q'; 0], g = [0; I]: declared, so the chain differentiates
    # the kinematics only (checked on the filter's first, validated call)
    second_order = True
    nq = 7

    def f(self, x):
        return torch.cat([x[..., 7:], torch.zeros_like(x[..., 7:])], -1)

    def g(self, x):
        return torch.cat([torch.zeros(7, 7), torch.eye(7)]).expand(*x.shape[:-1], 14, 7)

    def D(self, x):  # no disturbance in this problem; the declared second-order map
        return self.g(x)


def peer_problem(n: int, gen: torch.Generator):
    """The problem's filter, ``n`` states and nominals (samples ``U[-1, 1]``)."""

    def p(q):  # planar-ish 7-link position, L = 0.3
        phi = torch.cumsum(q, -1)
        return 0.3 * torch.stack(
            [phi.cos().sum(-1), phi.sin().sum(-1), q.sin().sum(-1)], -1
        )

    p0 = torch.tensor([1.2, 0.0, 0.0], dtype=F64)
    h = tc.Barrier(
        lambda x: ((p(x[..., :7]) - p0) ** 2).sum(-1) - 0.4**2, position_only=True
    )
    filt = tc.SafetyFilter(
        [tc.HOCBF(h, Arm7(), alphas=(1.0, 1.0))], u_min=-10.0, u_max=10.0
    )
    q, qd, q_des, qd_des = (
        2 * torch.rand(n, 7, generator=gen, dtype=F64) - 1 for _ in range(4)
    )
    x = torch.cat([q, qd], -1)
    u_nom = 5 * (q_des - q) + 2 * (qd_des - qd)
    return filt, x, u_nom


def _rate(sizes: BenchmarkSizes, step, X, U, B: int) -> dict:
    """States/s of ``step`` at batch ``B``; B = 1: one state after another."""
    if B > 1:
        return stats(adaptive(partial(step, X[:B], U[:B]), sizes), batch=B)
    n_pool = min(len(X), 1000)
    for i in range(min(10, n_pool)):
        step(X[i : i + 1], U[i : i + 1])
    times = []
    for k in range(max(sizes.filter_steps, 1)):
        i = k % n_pool
        t = time.perf_counter()
        step(X[i : i + 1], U[i : i + 1])
        times.append(time.perf_counter() - t)
    return stats(times, p99=True)


def _nominal_violation(filt, X, U) -> dict:
    """How often the nominal breaks the barrier row or the box."""
    with torch.no_grad():
        rows = filt.rows(X)
        A, b = rows.A, rows.b
        row_viol = ((A @ U.unsqueeze(-1)).squeeze(-1) < b).any(-1)
        box_viol = (U.abs() > 10.0).any(-1)
    viol = row_viol | box_viol
    return {
        "states": len(X),
        "row_or_box": float(viol.double().mean()),
        "row": float(row_viol.double().mean()),
        "box": float(box_viol.double().mean()),
        "facts_say": PEER_RESULTS["nominal_violation_fraction"],
    }


def _exported(sizes: BenchmarkSizes, filt, X, U, log) -> dict:
    """The exported step per batch, and the command alone at B = 1."""
    exported, export_s = {}, {}
    for B in sizes.peer_batches:
        log(f"peer problem, exported step: B = {B}")
        t0 = time.perf_counter()
        step = filt.export(X[:B], U[:B])
        export_s[f"B{B}"] = time.perf_counter() - t0
        exported[str(B)] = _rate(sizes, step, X, U, B)
    log("peer problem, exported step returning the command alone: B = 1")
    t0 = time.perf_counter()
    command = filt.export(X[:1], U[:1], info=False)
    export_s["B1_command"] = time.perf_counter() - t0
    exported["1_command"] = _rate(sizes, command, X, U, 1)
    exported["export_seconds"] = export_s
    return exported


def section_peer(sizes: BenchmarkSizes, gen, log) -> dict:
    n_max = max(max(sizes.peer_batches), 1)
    filt, X, U = peer_problem(max(n_max, 64), gen)
    violation = _nominal_violation(filt, X, U)
    out = {}
    for B in sizes.peer_batches:
        log(f"peer problem: B = {B}")
        out[str(B)] = _rate(sizes, filt, X, U, B)
    exported = _exported(sizes, filt, X, U, log) if sizes.exported else {}
    return {
        "torchcbf_exported": exported,
        "problem": "docs/peer_problem.md: Arm7 (f = [qd, 0], g = [0; I7]), "
        "tc.Barrier h = |p(q) - p0|² - r² (position_only=True; Arm7 declares "
        "second_order, nq = 7), tc.HOCBF alphas (1, 1), "
        "tc.SafetyFilter box ±10, "
        "u_nom = 5 (q_des - q) + 2 (qd_des - qd), samples U[-1, 1]",
        "torchcbf": out,
        "nominal_violation": violation,
        "peers": PEER_RESULTS,
    }
