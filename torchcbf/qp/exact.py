"""Exact dual solver for CBF-QPs with a few rows and a box.

For one row, ``u(ν) = clip(u_nom + ν a, lb, ub)`` and ``φ(ν) = aᵀu(ν) − b`` is
piecewise linear and nondecreasing on ``ν ≥ 0``: sorting its ``2s`` breakpoints
gives the root exactly. For ``r`` rows, dual coordinate ascent (each step the
one-row root) finds the active set, a primal-dual active-set step and a KKT
certificate make it exact. The answer is then recomputed by the closed form on
that active set, so autograd gives the exact gradients.
"""

from __future__ import annotations

import torch

from torchcbf.qp import _common as C

_SWEEPS_PER_ROUND = 5
_MAX_ROUNDS = 16
_PDAS_STEPS = 3


@torch.no_grad()
def row_root(c, a, b, lb, ub) -> torch.Tensor:
    """Smallest ``ν ≥ 0`` with ``aᵀ clip(c + ν a, lb, ub) ≥ b``, `N`.

    ``c, a, lb, ub`` `N x s`, ``b`` `N`. Where no such ``ν`` exists (the row
    cannot be met in the box) the last breakpoint is returned.
    """
    nz = a != 0
    a_safe = torch.where(nz, a, torch.ones_like(a))
    bp = torch.cat([(lb - c) / a_safe, (ub - c) / a_safe], -1)
    bp = torch.where(torch.cat([nz, nz], -1), bp, torch.zeros_like(bp)).clamp(min=0.0)
    bp = torch.cat([bp.new_zeros(bp.shape[0], 1), bp], -1).sort(-1).values
    w = c.unsqueeze(-2) + bp.unsqueeze(-1) * a.unsqueeze(-2)
    phi = (a.unsqueeze(-2) * C.clip(w, lb.unsqueeze(-2), ub.unsqueeze(-2))).sum(-1)
    phi = phi - b.unsqueeze(-1)
    K = bp.shape[-1]
    k = (phi < 0).sum(-1)
    hi = k.clamp(max=K - 1).unsqueeze(-1)
    lo = (k - 1).clamp(min=0).unsqueeze(-1)
    nu_lo, nu_hi = bp.gather(-1, lo).squeeze(-1), bp.gather(-1, hi).squeeze(-1)
    phi_lo, phi_hi = phi.gather(-1, lo).squeeze(-1), phi.gather(-1, hi).squeeze(-1)
    denom = phi_hi - phi_lo
    t = torch.where(denom > 0, -phi_lo / torch.where(denom > 0, denom, 1.0), 0.0)
    nu = nu_lo + t.clamp(0.0, 1.0) * (nu_hi - nu_lo)
    return torch.where(k == 0, torch.zeros_like(nu), nu)


@torch.no_grad()
def _coordinate_sweeps(z_nom, A, b, lb, ub, nu, sweeps):
    """Dual coordinate ascent: each row's multiplier set to its one-row root."""
    nu = nu.clone()
    for _ in range(sweeps):
        for i in range(A.shape[1]):
            a = A[:, i]
            c = z_nom + C.rmatvec(A, nu) - a * nu[:, i : i + 1]
            nu[:, i] = row_root(c, a, b[:, i], lb, ub)
    return nu


@torch.no_grad()
def find_active_set(z_nom, A, b, lb, ub, tol):
    """Active set ``(rows, free, at_upper, ν)`` and a certified mask, `N`.

    One row: the breakpoint root. Several rows: rounds of coordinate sweeps,
    each followed by primal-dual active-set steps, until every element is
    certified or the rounds run out.
    """
    N, r, _ = A.shape
    if r == 1:
        nu = row_root(z_nom, A[:, 0], b[:, 0], lb, ub).unsqueeze(-1)
        rows, free, at_upper = C.sets_from_dual(z_nom, A, b, lb, ub, nu)
        z, nu_cf, ok = C.closed_form(z_nom, A, b, lb, ub, rows, free, at_upper, nu)
        good = C.certify(z, nu_cf, ok, z_nom, A, b, lb, ub, tol)
        return (rows, free, at_upper, nu), good
    nu = A.new_zeros(N, r)
    best = list(C.sets_from_dual(z_nom, A, b, lb, ub, nu) + (nu,))
    good = torch.zeros(N, dtype=torch.bool, device=A.device)
    pend = torch.arange(N, device=A.device)  # uncertified elements still iterated
    for _ in range(_MAX_ROUNDS):
        p = (z_nom[pend], A[pend], b[pend], lb[pend], ub[pend])
        nu_p = _coordinate_sweeps(*p, nu[pend], _SWEEPS_PER_ROUND)
        nu[pend] = nu_p
        cand = nu_p
        done = torch.zeros(pend.numel(), dtype=torch.bool, device=A.device)
        for _ in range(_PDAS_STEPS):
            sets = C.sets_from_dual(*p, cand)
            z, nu_cf, ok = C.closed_form(*p, *sets, cand)
            new = C.certify(z, nu_cf, ok, *p, tol[pend]) & ~done
            if bool(new.any()):
                for k, v in enumerate((*sets, cand)):
                    best[k][pend[new]] = v[new]
                done |= new
            cand = torch.where(ok.unsqueeze(-1), nu_cf, cand)
        good[pend[done]] = True
        pend = pend[~done]
        if not pend.numel():
            break
    return tuple(best), good


def solve_plain(z_nom, A, b, lb, ub, tol):
    """Exact solution of feasible problems, differentiable; ``(z, certified)``."""
    (rows, free, at_upper, nu), good = find_active_set(
        z_nom.detach(), A.detach(), b.detach(), lb.detach(), ub.detach(), tol
    )
    z, _, _ = C.closed_form(z_nom, A, b, lb, ub, rows, free, at_upper, nu)
    return z, good


def solve_exact(u_nom, A, b, lb, ub, *, rho: float, fallback=None) -> C.FlatResult:
    """Exact backend on a flat batch of active problems (any ``r ≥ 1``).

    Feasibility: one row in closed form (``max_box aᵀu ≥ b``); several rows
    from the hard solve's certificate, else a Farkas certificate read off the
    relaxed solution. Infeasible elements get the relaxed solution. Elements
    the dual method cannot certify, and infeasible ones with several rows, go
    to ``fallback(u_nom, A, b, lb, ub, rho=rho) -> FlatResult`` (checked qpth,
    passed in by :mod:`torchcbf.qp.solve`, which holds the policy) and are
    marked in the result's ``fallback``; without one they stay uncertified.
    """
    N, r, s = A.shape
    tol = C.KKT_TOL * C.problem_scale(u_nom, A, b, lb, ub)
    u = u_nom.new_zeros(N, s)
    feasible = torch.ones(N, dtype=torch.bool, device=A.device)
    reliable = torch.ones(N, dtype=torch.bool, device=A.device)
    handed = torch.zeros(N, dtype=torch.bool, device=A.device)
    stats = {"n": N, "n_infeasible": 0, "n_uncertified": 0, "n_to_qpth": 0}
    with torch.no_grad():
        feas_tol = (C.FEAS_TOL / C.KKT_TOL) * tol
        margin_rows = b - C.box_max(A, lb, ub)
        row_infeasible = (margin_rows > feas_tol.unsqueeze(-1)).any(-1)
    if r == 1:
        # one row: feasibility in closed form, both problems solved exactly
        for mask, relaxed in ((~row_infeasible, False), (row_infeasible, True)):
            idx = torch.nonzero(mask).squeeze(-1)
            if not idx.numel():
                continue
            i = (idx,)
            prob = (u_nom[i], A[i], b[i], lb[i], ub[i])
            if relaxed:
                z, good = solve_plain(*C.augment(*prob, rho), tol[i])
                z = z[:, :s]
            else:
                z, good = solve_plain(*prob, tol[i])
            u = u.index_put(i, z)
            reliable[idx] = good
        feasible = ~row_infeasible
        stats["n_infeasible"] = int(row_infeasible.sum())
    else:
        # several rows: a certified hard solve proves feasibility; the rest
        # (infeasible or uncertified) are decided and solved by checked qpth
        hard = torch.nonzero(~row_infeasible).squeeze(-1)
        rest = row_infeasible.clone()
        if hard.numel():
            i = (hard,)
            z, good = solve_plain(u_nom[i], A[i], b[i], lb[i], ub[i], tol[i])
            u = u.index_put(i, z)
            rest[hard[~good]] = True
            stats["n_uncertified"] = int((~good).sum())
        idx = torch.nonzero(rest).squeeze(-1)
        if idx.numel() and fallback is None:
            reliable[idx] = False
        elif idx.numel():
            i = (idx,)
            sub = fallback(u_nom[i], A[i], b[i], lb[i], ub[i], rho=rho)
            u = u.index_put(i, sub.u)
            feasible[idx] = sub.feasible
            reliable[idx] = sub.reliable
            handed[idx] = True
            stats["n_to_qpth"] = int(idx.numel())
            stats["qpth"] = sub.stats
        stats["n_infeasible"] = int((~feasible).sum())
    stats["n_unreliable"] = int((~reliable).sum())
    return C.FlatResult(u, feasible, reliable, stats, handed)
