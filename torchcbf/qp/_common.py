"""Pieces shared by the QP backends, on flat batches.

Problem (per element): ``min ½‖z − z_nom‖²  s.t.  A z ≥ b,  lb ≤ z ≤ ub``.
KKT: ``ν ≥ 0``, ``z = clip(z_nom + Aᵀν, lb, ub)``, ``A z ≥ b``, ``νᵢ (A z − b)ᵢ = 0``.
Given the active rows ``S`` and the free coordinates ``F`` the solution is a
closed form (a small linear solve), which is what autograd differentiates.
The relaxed problem ``min ‖u − u_nom‖² + ρ‖σ‖²  s.t.  A u ≥ b − σ,  σ ≥ 0`` is
the same kind of problem on ``z = (u, √ρ σ)`` (:func:`augment`).
"""

from __future__ import annotations

from dataclasses import dataclass, field

import torch

from torchcbf import _linalg

# Tolerances relative to the problem scale (see :func:`problem_scale`).
KKT_TOL = 1e-9  # certificate of an exact (closed-form) solution
FEAS_TOL = 1e-10  # Farkas margin above which a problem counts as infeasible


@dataclass
class FlatResult:
    """What a backend returns for a flat batch of ``N`` problems.

    ``u`` `N x s`, ``feasible`` and ``reliable`` `N` bool; ``stats`` counts
    (e.g. how many qpth answers the KKT check caught); ``fallback`` `N` bool,
    the elements another solver than this backend answered (None: none).
    """

    u: torch.Tensor
    feasible: torch.Tensor
    reliable: torch.Tensor
    stats: dict = field(default_factory=dict)
    fallback: torch.Tensor | None = None


def clip(w: torch.Tensor, lb: torch.Tensor, ub: torch.Tensor) -> torch.Tensor:
    """``min(max(w, lb), ub)``, differentiable in all three."""
    return torch.maximum(torch.minimum(w, ub), lb)


def matvec(A: torch.Tensor, v: torch.Tensor) -> torch.Tensor:
    """``A v`` for `N x r x s` and `N x s`."""
    return (A @ v.unsqueeze(-1)).squeeze(-1)


def rmatvec(A: torch.Tensor, v: torch.Tensor) -> torch.Tensor:
    """``Aᵀ v`` for `N x r x s` and `N x r` (:func:`torchcbf._linalg.rmatvec`)."""
    return _linalg.rmatvec(A, v)


def box_max(A: torch.Tensor, lb: torch.Tensor, ub: torch.Tensor) -> torch.Tensor:
    """``max_{lb ≤ z ≤ ub} A z`` row-wise, `N x r`."""
    return torch.maximum(A * lb.unsqueeze(-2), A * ub.unsqueeze(-2)).sum(-1)


def box_min(A: torch.Tensor, lb: torch.Tensor, ub: torch.Tensor) -> torch.Tensor:
    """``min_{lb ≤ z ≤ ub} A z`` row-wise, `N x r`."""
    return torch.minimum(A * lb.unsqueeze(-2), A * ub.unsqueeze(-2)).sum(-1)


def problem_scale(z_nom, A, b, lb, ub) -> torch.Tensor:
    """``1 + max(|z_nom|, |b|, |lb|, |ub|)`` per element, `N` (rows are O(1)).

    Rows that every point of the box satisfies (``b ≤ min_box A z``) are left
    out of ``|b|``: they are never active and add nothing to the KKT
    residual's rounding, and a normalised row of a near-zero ``A`` (a link
    point on a joint axis: ``b ~ -1e18``) would otherwise make every
    tolerance of the element that large, certifying a nominal that breaks
    the other rows."""
    parts = [z_nom.abs().amax(-1), lb.abs().amax(-1), ub.abs().amax(-1)]
    if b.shape[-1]:
        redundant = b <= box_min(A, lb, ub)  # NaN (0 * inf) counts as live
        parts.append(torch.where(redundant, 0.0, b.abs()).amax(-1))
    return 1.0 + torch.stack(parts, -1).amax(-1).detach()


def augment(u_nom, A, b, lb, ub, rho: float):
    """The relaxed problem as a plain one on ``z = (u, t)``, ``t = √ρ σ``.

    Rows become ``A u + t/√ρ ≥ b``, ``t ∈ [0, t_max]``; ``t_max`` is never
    active (``σᵢ ≤ bᵢ − min_box Aᵢu`` at the optimum). Objective
    ``½‖u − u_nom‖² + ½‖t‖²`` is half of ``‖u − u_nom‖² + ρ‖σ‖²``.
    """
    N, r, _ = A.shape
    eye = torch.eye(r, dtype=A.dtype, device=A.device).expand(N, r, r)
    A_aug = torch.cat([A, eye * rho**-0.5], -1)
    zeros = torch.zeros(N, r, dtype=A.dtype, device=A.device)
    t_max = rho**0.5 * (b - box_min(A, lb, ub)).detach().clamp(min=0.0) + 1.0
    return (
        torch.cat([u_nom, zeros], -1),
        A_aug,
        b,
        torch.cat([lb, zeros], -1),
        torch.cat([ub, t_max], -1),
    )


def farkas_margin(y, A, b, lb, ub) -> torch.Tensor:
    """``yᵀb − max_box yᵀA z`` for ``y ≥ 0`` normalised; > 0 proves infeasibility."""
    y = y.clamp(min=0.0)
    y = y / y.norm(dim=-1, keepdim=True).clamp(min=1e-300)
    c = rmatvec(A, y).unsqueeze(-2)
    return (y * b).sum(-1) - box_max(c, lb, ub).squeeze(-1)


def sets_from_dual(z_nom, A, b, lb, ub, nu):
    """Active rows, free coordinates and upper-clipped coordinates at ``ν``."""
    w = z_nom + rmatvec(A, nu)
    free = (w > lb) & (w < ub)
    at_upper = w >= ub
    rows = (nu > 0) | (matvec(A, clip(w, lb, ub)) < b)
    return rows, free, at_upper


def sets_from_primal(z, A, b, lb, ub, tol):
    """Active rows, free and upper coordinates read off a primal point ``z``."""
    t = tol.unsqueeze(-1)
    rows = matvec(A, z) - b <= t
    at_upper = ub - z <= t
    free = (z - lb > t) & ~at_upper
    return rows, free, at_upper


def closed_form(z_nom, A, b, lb, ub, rows, free, at_upper, nu_hint=None):
    """Solution and multipliers on a given active set, differentiably.

    ``ν_S = (A_SF A_SFᵀ)⁻¹ (b_S − A_SC z_C − A_SF z_nom,F)``,
    ``z_F = z_nom,F + A_SFᵀ ν_S``, ``z_C`` at its bound. Active rows with no
    free support keep ``nu_hint`` (they do not move ``z``). Elements whose
    system is singular get the identity instead (``ok`` False) so that no NaN
    enters the graph.

    Returns:
        ``(z `N x s`, ν `N x r`, ok `N` bool)``.
    """
    f = free.to(A.dtype)
    z_clip = torch.where(at_upper, ub, lb)
    Af = A * f.unsqueeze(-2)
    with torch.no_grad():
        support = (Af**2).sum(-1) > 1e-24
        S = rows & support
        sm = S.to(A.dtype)
        M0 = (Af @ Af.transpose(-1, -2)) * sm.unsqueeze(-1) * sm.unsqueeze(-2)
        M0 = M0 + torch.diag_embed(1.0 - sm)
        # reciprocal condition number through the eigenvalues of the SPD matrix
        ev = torch.linalg.eigvalsh(M0) if M0.shape[-1] else M0.new_ones(M0.shape[0], 1)
        ok = ev.amin(-1) > 1e-12 * ev.amax(-1).clamp(min=1.0)
    M = (Af @ Af.transpose(-1, -2)) * sm.unsqueeze(-1) * sm.unsqueeze(-2)
    M = M + torch.diag_embed(1.0 - sm)
    eye = torch.eye(M.shape[-1], dtype=M.dtype, device=M.device)
    M = torch.where(ok[:, None, None], M, eye)
    rhs = sm * (b - matvec(A, (1.0 - f) * z_clip) - matvec(Af, z_nom))
    nu = torch.linalg.solve(M, rhs)
    z = f * (z_nom + rmatvec(A, nu)) + (1.0 - f) * z_clip
    if nu_hint is not None:
        keep = (rows & ~support).to(A.dtype)
        nu = nu + keep * nu_hint.detach()
    return z, nu, ok


@torch.no_grad()
def kkt_residual(z, nu, z_nom, A, b, lb, ub) -> torch.Tensor:
    """Largest KKT violation per element, `N` (primal, dual, stationarity, compl.)."""
    g = matvec(A, z) - b
    parts = [
        (-g).clamp(min=0.0).amax(-1) if g.shape[-1] else g.new_zeros(g.shape[0]),
        (-nu).clamp(min=0.0).amax(-1) if g.shape[-1] else g.new_zeros(g.shape[0]),
        torch.minimum(nu.clamp(min=0.0), g.abs()).amax(-1)
        if g.shape[-1]
        else g.new_zeros(g.shape[0]),
        (z - clip(z_nom + rmatvec(A, nu), lb, ub)).abs().amax(-1),
        torch.maximum(lb - z, z - ub).clamp(min=0.0).amax(-1),
    ]
    return torch.stack(parts, -1).amax(-1)


def certify(z, nu, ok, z_nom, A, b, lb, ub, tol) -> torch.Tensor:
    """Elements whose ``(z, ν)`` satisfy the KKT conditions within ``tol``, `N`."""
    res = kkt_residual(
        z.detach(),
        nu.detach(),
        z_nom.detach(),
        A.detach(),
        b.detach(),
        lb.detach(),
        ub.detach(),
    )
    return ok & torch.isfinite(res) & (res <= tol)
