"""One CBF row and a box, solved with a fixed sequence of tensor ops.

``u(ν) = clip(u_nom + ν a, lb, ub)`` and ``φ(ν) = aᵀu(ν) − b`` is piecewise linear
and nondecreasing on ``ν ≥ 0``; it kinks where a coordinate meets a bound. The
sign of ``φ`` at each of these ``2s`` breakpoints tells which ones the root has
passed, hence the coordinates free at the root (``F``) and those clipped; with
``v`` the nominal clipped on that set, ``ν = (b − aᵀv) / (‖a_F‖² + q)`` and
``u = v + ν a_F``, the closed form of :func:`torchcbf.qp._common.closed_form`,
which autograd differentiates. An infeasible row (``b > max_box aᵀu``) gets the
relaxed problem, whose slack coordinate is always free and only adds ``q = 1/ρ``
to ``φ``'s slope, so ``σ = ν/ρ``. No Python loop, no data-dependent branch.
"""

from __future__ import annotations

import functools
from typing import NamedTuple

import torch

from torchcbf._captured import library_tensor
from torchcbf.qp import _common as C

# the general closed form counts ‖a_F‖² ≤ 1e-12 as singular and solves with 1
_MIN_SLOPE = 1e-12
# breakpoints x coordinates x batch up to which the direct form is the faster
# eagerly; compiled, it is one fused loop at any size (and a branch on the
# batch size would put a guard on a dynamic batch)
_SMALL = 100_000


class _Constants(NamedTuple):
    """0-dim float64 tensors: a Python number costs each op a conversion."""

    zero: torch.Tensor
    one: torch.Tensor
    min_slope: torch.Tensor
    feas_tol: torch.Tensor
    inv_rho: torch.Tensor


_CONSTANTS: dict = {}


def _constants(device, rho: float) -> _Constants:
    key = (device, rho)
    found = _CONSTANTS.get(key)
    if found is None:
        if len(_CONSTANTS) >= 64:
            _CONSTANTS.clear()
        values = [0.0, 1.0, _MIN_SLOPE, C.FEAS_TOL, 1.0 / rho]
        stacked = torch.tensor(values, dtype=torch.float64, device=device)
        found = _Constants(*map(library_tensor, stacked))
        _CONSTANTS[key] = found
    return found


class OneRowSolution(NamedTuple):
    """Result of :func:`solve_one_row`; ``...`` is the broadcast batch shape.

    ``u`` `... x s`; ``feasible``, ``active`` (the row cuts the clipped nominal)
    `... x 1` bool; ``slack`` ``σ`` (0 where feasible), ``nu`` (the multiplier,
    where ``active``), ``slope`` (``‖a_F‖² + q``, unguarded) `... x 1`; ``value``
    `... x 2s+1` ``aᵀu(ν)`` at ``ν = 0`` and the breakpoints (no gradient);
    ``check`` `... x 1`, finite exactly when every input is (up to overflow).
    """

    u: torch.Tensor
    feasible: torch.Tensor
    slack: torch.Tensor
    active: torch.Tensor
    nu: torch.Tensor
    slope: torch.Tensor
    value: torch.Tensor
    check: torch.Tensor


def solve_one_row(u_nom, A, b, box, rho: float) -> OneRowSolution:
    """``min ‖u − u_nom‖²  s.t.  aᵀu ≥ b,  lb ≤ u ≤ ub`` (relaxed if infeasible).

    Args:
        u_nom: `... x s` float64.
        A: `... x 1 x s` float64, the row.
        b: `... x 1` float64.
        box: a :class:`~torchcbf.qp.solve.Box` (float64, ``lb ≤ ub``).
        rho: slack penalty ``ρ > 0``.

    Returns:
        :class:`OneRowSolution`. Gradients reach ``u_nom``, ``A``, ``b`` and the
        box through ``u`` and ``slack``.
    """
    lb, ub = box.lb, box.ub
    s = A.shape[-1]
    k = _constants(A.device, rho)
    a = A.squeeze(-2)
    w0 = C.clip(u_nom, lb, ub)  # the answer where the row is inactive
    with torch.no_grad():
        # ν = 0, then where each u_i + ν a_i enters the box and where it leaves
        # (crosses its first and its last bound). Where a_i = ±0 the division
        # gives -inf (crossed, ν = 0) or +inf (never crossed), or NaN with u_nom
        # on a bound, replaced by the other crossing: that coordinate keeps
        # u_nom's sets, as in the general path
        un = u_nom.unsqueeze(-2)
        t_lb, t_ub = ((box.lohi - un) / A).unbind(-2)
        enter, leave = torch.fmin(t_lb, t_ub), torch.fmax(t_lb, t_ub)
        start = k.zero.expand(*t_lb.shape[:-1], 1)
        t = torch.cat((start, enter, leave), -1).clamp_(min=k.zero)
        # aᵀu(ν) at every breakpoint, `... x 2s+1`
        if torch.compiler.is_compiling() or t.numel() * s <= _SMALL:
            w = torch.addcmul(un, t.unsqueeze(-1), A).clamp_(box.lb_row, box.ub_row)
            value = torch.linalg.vecdot(w, A)
        else:  # one pass less: aᵀu + Σ a_i² clamp(ν, enter_i, leave_i), matmul
            lo_i = enter.nan_to_num(0.0, 0.0, 0.0).unsqueeze(-2)
            hi_i = leave.nan_to_num(0.0, 0.0, 0.0).unsqueeze(-2)
            nu_i = torch.clamp(t.unsqueeze(-1), lo_i, hi_i)
            value = (nu_i @ (a * a).unsqueeze(-1)).squeeze(-1)
            value = value + (a * u_nom).sum(-1, keepdim=True)
        falling = torch.signbit(a)  # with the sign of zero, as the division
        box_max = (a * torch.where(falling, lb, ub)).sum(-1, keepdim=True)
        scale = torch.clamp(u_nom.abs().amax(-1, keepdim=True), min=box.absmax)
        scale = torch.maximum(scale, b.abs())
        # infeasible: max_box aᵀu falls short of b by more than the tolerance
        check = torch.add(box_max, scale, alpha=C.FEAS_TOL)
        feasible = check >= b - k.feas_tol
        q = torch.where(feasible, k.zero, k.inv_rho)
        # NaN / +inf breakpoints are never passed (q·∞ is NaN or +∞)
        passed = torch.addcmul(value, q, t) < b
        active, entered, left = passed.split_with_sizes((1, s, s), -1)
        # at the root: free once in, then at the bound it left by (ub if a ≥ 0),
        # before that at the bound it enters by (lb if a ≥ 0)
        free = entered ^ left
        upper = left != falling
    v = torch.where(free, u_nom, torch.where(upper, ub, lb))
    a_free = a * free
    slope = (a_free * a).sum(-1, keepdim=True) + q
    guarded = torch.where(slope > k.min_slope, slope, k.one)
    nu = (b - (a * v).sum(-1, keepdim=True)) / guarded
    u = torch.where(active, torch.addcmul(v, a_free, nu), w0)
    return OneRowSolution(u, feasible, q * nu, active, nu, slope, value, check)


@torch.no_grad()
def certify_one_row(sol: OneRowSolution, u_nom, A, b, box) -> torch.Tensor:
    """Elements whose answer meets the KKT conditions within ``KKT_TOL``, `...`.

    The relaxed problem's conditions, written in ``u`` alone (its slack
    coordinate ``σ = qν`` is free): ``g = aᵀu + σ − b ≥ 0``, ``ν ≥ 0``,
    ``ν g = 0``, ``u = clip(u_nom + ν a)``, ``u`` in the box. Inactive elements
    are exact by construction.
    """
    lb, ub, a = box.lb, box.ub, A.squeeze(-2)
    scale = torch.clamp(u_nom.abs().amax(-1, keepdim=True), min=box.absmax)
    scale = 1.0 + torch.maximum(scale, b.abs())
    nu = torch.where(sol.active, sol.nu, 0.0)
    slope = sol.slope.detach()
    g = (a * sol.u).sum(-1, keepdim=True) + sol.slack - b
    parts = (
        (-g).clamp(min=0.0),
        (-nu).clamp(min=0.0),
        torch.minimum(nu.clamp(min=0.0), g.abs()),
        (sol.u - C.clip(u_nom + nu * a, lb, ub)).abs().amax(-1, keepdim=True),
        torch.maximum(lb - sol.u, sol.u - ub).clamp(min=0.0).amax(-1, keepdim=True),
    )
    res = functools.reduce(torch.maximum, parts)
    # as the general closed form: singular only with support, ‖a_F‖² in (1e-24, 1e-12]
    ok = ~sol.active | (slope > _MIN_SLOPE) | (slope <= 1e-24)
    return (ok & torch.isfinite(res) & (res <= C.KKT_TOL * scale)).squeeze(-1)
