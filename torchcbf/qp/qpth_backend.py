"""General differentiable backend: qpth's batched interior point, checked.

qpth solves ``min ½zᵀQz + pᵀz  s.t.  Gz ≤ h`` for the whole batch at once and
reports no status, so this module: solves in float64 with
every tensor expanded to the batch; decides feasibility first and solves
feasible and infeasible (relaxed) members in separate calls; then certifies
each answer (active set read off ``z``, closed form, KKT test, agreement with
``z``) and re-solves the elements that fail, alone, then with ``polish`` (the
exact solver, passed in by :mod:`torchcbf.qp.solve`, which holds the policy).
"""

from __future__ import annotations

import warnings

import torch

from torchcbf.errors import NumericalWarning
from torchcbf.qp import _common as C

ID_TOL = 1e-7  # active-set identification from a qpth point (× problem scale)
AGREE_TOL = 1e-7  # qpth point vs its certified polish (× problem scale)
# qpth is less accurate on the relaxed problem (slack coordinates of size √ρ σ):
# measured up to 4e-6 × scale against a certified polish.
AGREE_TOL_RELAXED = 1e-5


def _qpth(z_nom, A, b, lb, ub) -> torch.Tensor:
    """One qpth call on `N` problems ``min ½‖z − z_nom‖², A z ≥ b, box``."""
    from qpth.qp import QPFunction

    N, _, n = A.shape
    eye = torch.eye(n, dtype=A.dtype, device=A.device).expand(N, n, n)
    G = torch.cat([-A, eye, -eye], 1)
    h = torch.cat([-b, ub, -lb], 1)
    empty = torch.empty(0, dtype=A.dtype, device=A.device)
    fn = QPFunction(verbose=-1)
    z = fn(eye.contiguous(), -z_nom, G, h, empty, empty)
    if z is None:
        # qpth's first KKT factorisation failed (e.g. rows |b| ~ 1e18 beside
        # unit ones): it has no iterate to return. NaN fails every element's
        # check, so each is retried alone and then polished by the exact solver.
        return z_nom.new_full((N, n), float("nan"))
    return z


@torch.no_grad()
def _check(z, z_nom, A, b, lb, ub, scale, weight, agree=AGREE_TOL):
    """Elements whose qpth answer is certified optimal within tolerance, `N`.

    ``scale`` `N` is the original problem's scale; ``weight`` `n` converts
    coordinates to its units (``1/√ρ`` on the slack coordinates ``t``).
    """
    rows, free, at_upper = C.sets_from_primal(z, A, b, lb, ub, ID_TOL * scale)
    zp, nu, ok = C.closed_form(z_nom, A, b, lb, ub, rows, free, at_upper)
    good = C.certify(zp, nu, ok, z_nom, A, b, lb, ub, C.KKT_TOL * scale)
    return good & (((z - zp).abs() * weight).amax(-1) <= agree * scale)


def _solve_checked(z_nom, A, b, lb, ub, stats, polish, rho=None):
    """qpth on a batch, then the check; returns ``(z, reliable, by_exact)``
    (``by_exact`` `N` bool: answered by ``polish`` after qpth failed).

    With ``rho`` the problem is an augmented (relaxed) one, ``z = (u, t)``.
    """
    N, r, n = A.shape
    s = n - r if rho is not None else n
    weight = z_nom.new_ones(n)
    weight[s:] = rho**-0.5 if rho is not None else 1.0
    with torch.no_grad():
        scale = C.problem_scale(z_nom[:, :s], A[..., :s], b, lb[:, :s], ub[:, :s])
    z = _qpth(z_nom, A, b, lb, ub)
    args = (z_nom.detach(), A.detach(), b.detach(), lb.detach(), ub.detach())
    agree = AGREE_TOL if rho is None else AGREE_TOL_RELAXED
    good = _check(z.detach(), *args, scale, weight, agree)
    bad = torch.nonzero(~good).squeeze(-1)
    stats["n_qpth"] += z.shape[0]
    stats["n_check_failed"] += int(bad.numel())
    reliable = good.clone()
    by_exact = torch.zeros_like(good)
    for j in bad.tolist():  # rare: a Python loop over the failures only
        i = slice(j, j + 1)
        zj = _qpth(z_nom[i], A[i], b[i], lb[i], ub[i])
        if bool(_check(zj.detach(), *(x[i] for x in args), scale[i], weight, agree)):
            stats["n_fixed_by_retry"] += 1
        elif polish is not None:
            tol = C.KKT_TOL * scale[i]
            zj, ok = polish(z_nom[i], A[i], b[i], lb[i], ub[i], tol)
            if not bool(ok):
                continue
            stats["n_fixed_by_exact"] += 1
            by_exact[j] = True
        else:
            continue
        z = z.index_put((torch.tensor([j], device=z.device),), zj)
        reliable[j] = True
    if not bool(torch.isfinite(z).all()):
        # qpth failed on an element nothing fixed: its answer stays flagged
        # unreliable, and is the nominal clipped to the box, never NaN
        z = torch.where(torch.isfinite(z), z, C.clip(z_nom, lb, ub))
    return z, reliable, by_exact


def solve_qpth(u_nom, A, b, lb, ub, *, rho: float, polish=None):
    """qpth backend on a flat batch of active problems.

    ``polish(z_nom, A, b, lb, ub, tol) -> (z, certified)``, when given, answers
    the elements whose qpth answer fails its check even after a re-solve
    (:func:`~torchcbf.qp.solve.solve_cbf_qp` passes the exact solver); they are
    marked in the result's ``fallback``.

    Feasibility: one row in closed form; several rows by a Farkas certificate
    read off a first, relaxed qpth solve (always feasible, so it cannot spoil
    the batch). Feasible members are then solved hard, in their own call.
    """
    N, r, s = A.shape
    stats = {"n_qpth": 0, "n_check_failed": 0, "n_fixed_by_retry": 0}
    stats["n_fixed_by_exact"] = 0
    scale = C.problem_scale(u_nom, A, b, lb, ub)
    feas_tol = C.FEAS_TOL * scale
    with torch.no_grad():
        infeasible = ((b - C.box_max(A, lb, ub)) > feas_tol.unsqueeze(-1)).any(-1)
    u = u_nom.new_zeros(N, s)
    reliable = torch.ones(N, dtype=torch.bool, device=A.device)
    fallback = torch.zeros(N, dtype=torch.bool, device=A.device)
    relaxed = None
    if r > 1:
        aug = C.augment(u_nom, A, b, lb, ub, rho)
        z, rel_ok, rel_exact = _solve_checked(*aug, stats, polish, rho)
        with torch.no_grad():
            sigma = z.detach()[:, s:] * rho**-0.5
            infeasible |= C.farkas_margin(sigma, A, b, lb, ub) > feas_tol
        relaxed = (z[:, :s], rel_ok, rel_exact)
    hard = torch.nonzero(~infeasible).squeeze(-1)
    if hard.numel():
        i = (hard,)
        z, ok, by_exact = _solve_checked(
            u_nom[i], A[i], b[i], lb[i], ub[i], stats, polish
        )
        u = u.index_put(i, z)
        reliable[hard] = ok
        fallback[hard] = by_exact
    soft = torch.nonzero(infeasible).squeeze(-1)
    if soft.numel():
        i = (soft,)
        if relaxed is not None:
            u = u.index_put(i, relaxed[0][i])
            reliable[soft] = relaxed[1][i]
            fallback[soft] = relaxed[2][i]
        else:
            aug = C.augment(u_nom[i], A[i], b[i], lb[i], ub[i], rho)
            z, ok, by_exact = _solve_checked(*aug, stats, polish, rho)
            u = u.index_put(i, z[:, :s])
            reliable[soft] = ok
            fallback[soft] = by_exact
    # an interior point lands a hair outside the box: put it back (`where`, not
    # `clamp`, so that a point on the bound keeps its full gradient)
    u = torch.where(u > ub, ub, torch.where(u < lb, lb, u))
    stats["n_unreliable"] = int((~reliable).sum())
    if stats["n_unreliable"]:
        warnings.warn(
            f"qpth returned {stats['n_unreliable']} of {N} QP solutions that fail the "
            "KKT check even after re-solving; they are returned as they are (the "
            "nominal clipped to the box where qpth gave no finite answer)",
            NumericalWarning,
            stacklevel=3,
        )
    return C.FlatResult(u, ~infeasible, reliable, stats, fallback)
