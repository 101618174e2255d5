"""Random CBF-QPs and independent float64 references for the QP tests."""

from __future__ import annotations

import numpy as np
import torch
from scipy.optimize import minimize

S = 7
U_MAX = 2.0


def random_problems(B, r, *, seed=0, infeasible_frac=0.0):
    """Feasible-by-construction problems with active rows (unit rows, box ±2).

    A point ``u_feas`` inside the box meets every row (so the problem is
    feasible); the nominal is pushed against the rows so that most of them
    bind. ``infeasible_frac`` of the elements get one row raised beyond what
    the box allows.
    """
    g = torch.Generator().manual_seed(seed)
    f64 = torch.float64
    A = torch.randn(B, r, S, generator=g, dtype=f64)
    A = A / A.norm(dim=-1, keepdim=True)
    u_feas = 1.8 * (2 * torch.rand(B, S, generator=g, dtype=f64) - 1)
    b = (A @ u_feas[..., None]).squeeze(-1) - 0.2 * torch.rand(
        B, r, generator=g, dtype=f64
    )
    c = 2 * torch.rand(B, r, generator=g, dtype=f64)
    u_nom = u_feas - (A.transpose(-1, -2) @ c[..., None]).squeeze(-1)
    u_nom = u_nom + 1.5 * torch.randn(B, S, generator=g, dtype=f64)
    bad = torch.rand(B, generator=g) < infeasible_frac
    if bad.any():
        boxmax = (A[bad, 0].abs() * U_MAX).sum(-1)
        b[bad, 0] = boxmax + 0.5 + torch.rand(int(bad.sum()), generator=g, dtype=f64)
    return u_nom, A, b, bad


def ref_one_row(u_nom, a, b, lo=-U_MAX, hi=U_MAX):
    """One row + box by bisection on ν to 1e-14 (numpy, per element)."""
    u_nom, a, b = u_nom.numpy(), a.numpy(), b.numpy()
    out = np.empty_like(u_nom)
    for k in range(u_nom.shape[0]):

        def phi(nu, ak=a[k], uk=u_nom[k], bk=b[k]):
            return ak @ np.clip(uk + nu * ak, lo, hi) - bk

        if phi(0.0) >= 0:
            out[k] = np.clip(u_nom[k], lo, hi)
            continue
        l, h = 0.0, 1.0
        while phi(h) < 0:
            h *= 2
        for _ in range(200):
            m = 0.5 * (l + h)
            l, h = (m, h) if phi(m) < 0 else (l, m)
            if h - l < 1e-14 * max(1.0, h):
                break
        out[k] = np.clip(u_nom[k] + 0.5 * (l + h) * a[k], lo, hi)
    return torch.from_numpy(out)


def ref_rows(u_nom, A, b, lo=-U_MAX, hi=U_MAX):
    """Several rows + box: dual L-BFGS-B, then a KKT solve on the found active set.

    Dual ``max_ν≥0 min_box ½‖u − u_nom‖² − νᵀ(Au − b)``; its active set is
    re-solved exactly (numpy least squares) and the KKT conditions verified.
    Returns ``(u, verified)``.
    """
    u_nom, A, b = u_nom.numpy(), A.numpy(), b.numpy()
    out = np.empty_like(u_nom)
    ok = np.zeros(u_nom.shape[0], dtype=bool)
    for k in range(u_nom.shape[0]):
        Ak, bk, un = A[k], b[k], u_nom[k]

        def neg_dual(nu, Ak=Ak, bk=bk, un=un):
            u = np.clip(un + Ak.T @ nu, lo, hi)
            val = 0.5 * np.sum((u - un) ** 2) - nu @ (Ak @ u - bk)
            return -val, Ak @ u - bk

        res = minimize(
            neg_dual,
            np.zeros(len(bk)),
            jac=True,
            method="L-BFGS-B",
            bounds=[(0, None)] * len(bk),
            options={"ftol": 1e-15, "gtol": 1e-13, "maxiter": 5000},
        )
        nu = res.x
        for _ in range(5):  # active-set refinement
            w = un + Ak.T @ nu
            free = (w > lo) & (w < hi)
            uc = np.clip(w, lo, hi)
            act = (nu > 1e-12) | (Ak @ uc - bk < 0)
            Aa = Ak[act][:, free]
            rhs = bk[act] - Ak[act][:, ~free] @ uc[~free] - Aa @ un[free]
            nu_a = np.linalg.lstsq(Aa @ Aa.T, rhs, rcond=None)[0] if act.any() else []
            nu = np.zeros(len(bk))
            nu[act] = nu_a
            u = uc.copy()
            u[free] = un[free] + Ak[:, free].T @ nu
            kkt = max(
                np.max(np.abs(u - np.clip(un + Ak.T @ nu, lo, hi))),
                max(0.0, -np.min(nu)),
                max(0.0, np.max(bk - Ak @ u)),
            )
            if kkt < 1e-10:
                ok[k] = True
                break
            nu = np.maximum(nu, 0)
        out[k] = u
    return torch.from_numpy(out), torch.from_numpy(ok)
