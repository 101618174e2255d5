"""Exact solver for CBF-QPs with a box: one row by its breakpoint root,
several rows by the dual active-set method of :mod:`torchcbf.qp.many_rows`.

For one row, ``u(ν) = clip(u_nom + ν a, lb, ub)`` and ``φ(ν) = aᵀu(ν) − b`` is
piecewise linear and nondecreasing on ``ν ≥ 0``: sorting its ``2s`` breakpoints
gives the root exactly. For ``r > 1`` rows (2 and 3 included: measured as fast
as the dual coordinate ascent this module used before, and faster from 5 rows
on) the active-set method finds the active set. Either way the answer is then
recomputed by the closed form on that active set, so autograd gives the exact
gradients, and certified by its KKT residual.
"""

from __future__ import annotations

import torch

from torchcbf.qp import _common as C
from torchcbf.qp import many_rows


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
def find_active_set(z_nom, A, b, lb, ub, tol):
    """One row's active set ``(rows, free, at_upper, ν)`` (the breakpoint
    root) and a certified mask, `N`."""
    nu = row_root(z_nom, A[:, 0], b[:, 0], lb, ub).unsqueeze(-1)
    rows, free, at_upper = C.sets_from_dual(z_nom, A, b, lb, ub, nu)
    z, nu_cf, ok = C.closed_form(z_nom, A, b, lb, ub, rows, free, at_upper, nu)
    good = C.certify(z, nu_cf, ok, z_nom, A, b, lb, ub, tol)
    return (rows, free, at_upper, nu), good


def solve_plain(z_nom, A, b, lb, ub, tol):
    """Exact solution of feasible problems, differentiable; ``(z, certified)``.

    ``tol`` `N` is the certificate's KKT tolerance (``KKT_TOL`` x scale).
    """
    if A.shape[1] > 1:
        scale = tol / C.KKT_TOL
        z, _, good, _ = many_rows.solve_hard(z_nom, A, b, lb, ub, scale)
        return z, good
    (rows, free, at_upper, nu), good = find_active_set(
        z_nom.detach(), A.detach(), b.detach(), lb.detach(), ub.detach(), tol
    )
    z, _, _ = C.closed_form(z_nom, A, b, lb, ub, rows, free, at_upper, nu)
    return z, good


def solve_exact(u_nom, A, b, lb, ub, *, rho: float, fallback=None) -> C.FlatResult:
    """Exact backend on a flat batch of active problems (any ``r ≥ 1``).

    Feasibility: one row in closed form (``max_box aᵀu ≥ b``); several rows
    from the hard solve's certificate, else a Farkas certificate read off the
    relaxed solution (:func:`~torchcbf.qp.many_rows.solve_many_rows`).
    Infeasible elements get the relaxed solution. Elements neither certificate
    settles go to ``fallback(u_nom, A, b, lb, ub, rho=rho) -> FlatResult``
    (checked qpth, passed in by :mod:`torchcbf.qp.solve`, which holds the
    policy) and are marked in the result's ``fallback``; without one they stay
    uncertified.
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
        # several rows: the active-set solver proves feasibility (certified
        # hard solution) or infeasibility (Farkas certificate, certified
        # relaxed solution); the rest goes to the fallback (checked qpth)
        sol = many_rows.solve_many_rows(u_nom, A, b, lb, ub, rho=rho)
        u, feasible, reliable = sol.u, sol.feasible.clone(), sol.certified.clone()
        idx = torch.nonzero(~sol.certified).squeeze(-1)
        stats["n_uncertified"] = int(idx.numel())
        if idx.numel() and fallback is not None:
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
