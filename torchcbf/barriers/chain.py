"""The HOCBF chain by autograd, for any relative degree ``m``.

    ψ_0 = h,   ψ_i = L_f ψ_{i-1} + α_i(ψ_{i-1}),   L_f ψ = (∂ψ/∂x) f(x)

and, at the top ``φ = ψ_{m-1}`` with ``a = ∂φ/∂x``: ``L_f φ = a f``, ``L_g φ = a g``,
``a_D = a D``. An optional shrink at order ``s`` replaces ``ψ_s`` by
``ψ*_s = ψ_s - γ(ψ_s)`` and continues ``ψ*_j = L_f ψ*_{j-1} + α_j(ψ*_{j-1})``.
Gradients are per sample: every function is evaluated row-wise, so the gradient of
the batch sum is the batch of gradients.
"""

from __future__ import annotations

from collections.abc import Callable, Sequence
from typing import NamedTuple

import torch

from torchcbf.errors import RelativeDegreeError

__all__ = ["ChainResult", "ChainShrink", "hocbf_chain"]


class ChainShrink(NamedTuple):
    """Shrink ``ψ*_s = ψ_s - γ(ψ_s)`` at ``order`` ``s`` (``γ'`` given analytically)."""

    order: int
    gamma: Callable[[torch.Tensor], torch.Tensor]
    gamma_derivative: Callable[[torch.Tensor], torch.Tensor]


class ChainResult(NamedTuple):
    """Chain values at a batch of states ``x`` `(..., n)`.

    Attributes:
        psi: `(..., m)` original ``ψ_0..ψ_{m-1}``.
        psi_star: `(..., m)` the chain the top row is built on (``= psi`` unshrunk).
        phi: `(...,)` top function ``psi_star[..., m-1]``.
        grad: `(..., n)` ``a = ∂φ/∂x``.
        lie_f: `(...,)` ``a f(x)``.
        lie_g: `(..., s)` ``a g(x)``.
        grad_D: `(..., p)` ``a D(x)``, or ``None`` when not asked for.
    """

    psi: torch.Tensor
    psi_star: torch.Tensor
    phi: torch.Tensor
    grad: torch.Tensor
    lie_f: torch.Tensor
    lie_g: torch.Tensor
    grad_D: torch.Tensor | None


def _grad(
    y: torch.Tensor, x: torch.Tensor, create_graph: bool, retain_graph: bool = False
) -> torch.Tensor:
    (d,) = torch.autograd.grad(
        y.sum(),
        x,
        create_graph=create_graph,
        retain_graph=create_graph or retain_graph,
        allow_unused=True,
    )
    return torch.zeros_like(x) if d is None else d


def _row_times(a: torch.Tensor, mat: torch.Tensor) -> torch.Tensor:
    return (a.unsqueeze(-2) @ mat).squeeze(-2)


def _check_vanishes(grad, mat, order, m, what, name) -> None:
    """Raise unless ``grad @ mat`` is zero relative to ``‖grad‖ ‖mat‖``."""
    with torch.no_grad():
        prod = _row_times(grad, mat).abs().amax(-1)
        rtol = torch.finfo(grad.dtype).eps ** 0.5
        scale = grad.norm(dim=-1) * mat.flatten(-2).norm(dim=-1)
        tiny = torch.finfo(grad.dtype).tiny
        bad = prod > rtol * scale + tiny
    if bool(bad.any()):
        worst = float(prod.max())
        raise RelativeDegreeError(
            f"barrier `{name}`: the {what} enters at order {order} "
            f"(|∂ψ_{order - 1}/∂x · {'g' if what == 'control input' else 'D'}| = "
            f"{worst:.3e} ≠ 0 at {int(bad.sum())} states), i.e. relative degree "
            f"{order}, but m = {m} was declared (one alpha per order); declare "
            f"m = {order} or use a barrier of relative degree {m}"
        )


def hocbf_chain(
    h: Callable[[torch.Tensor], torch.Tensor],
    system,
    alphas: Sequence[Callable[[torch.Tensor], torch.Tensor]],
    x: torch.Tensor,
    *,
    shrink: ChainShrink | None = None,
    disturbance: bool = True,
    create_graph: bool = False,
    check: bool = False,
    name: str = "h",
) -> ChainResult:
    """Build ``ψ_0..ψ_{m-1}`` and the top-order row quantities by autograd.

    Args:
        h: barrier, `(..., n)` -> `(...,)`.
        system: a ``ControlAffineSystem`` (``f``, ``g``, ``D``).
        alphas: ``α_1..α_m`` (``m = len(alphas)``; ``α_m`` is not used here).
        x: states `(..., n)`.
        shrink: optional shrink of order ``0 ≤ s ≤ m-1``.
        disturbance: also return ``a D`` and (with ``check``) test ``∂ψ_i/∂x D = 0``.
        create_graph: keep the graph so outputs are differentiable w.r.t. ``x`` and
            parameters; otherwise every output is detached.
        check: test that ``L_g ψ_i`` (and ``∂ψ_i/∂x D``) vanish for ``i < m-1``.
        name: barrier name for messages.

    Returns:
        :class:`ChainResult`.

    Raises:
        RelativeDegreeError: control or disturbance enters below order ``m``.
    """
    m = len(alphas)
    s = None if shrink is None else shrink.order
    with torch.enable_grad():
        xg = (
            x if (create_graph and x.requires_grad) else x.detach().requires_grad_(True)
        )
        fx = system.f(xg).to(xg.dtype)
        psi_j = h(xg)
        star_j = psi_j
        if s == 0:
            star_j = psi_j - shrink.gamma(psi_j)
        psis, stars = [psi_j], [star_j]
        for j in range(m - 1):
            if s is None or j < s:
                d = _grad(psi_j, xg, True)
                d_star = d
            elif j == s:
                d = _grad(psi_j, xg, True)
                d_star = (1.0 - shrink.gamma_derivative(psi_j)).unsqueeze(-1) * d
            else:
                d_star = _grad(star_j, xg, True)
                # the original chain above s serves the diagnostics only
                d = _grad(psi_j, xg, j + 1 < m - 1, retain_graph=True)
            if check:
                gx = system.g(xg).detach().to(xg.dtype)
                _check_vanishes(d_star, gx, j + 1, m, "control input", name)
                if disturbance:
                    Dx = system.D(xg).detach().to(xg.dtype)
                    _check_vanishes(d_star, Dx, j + 1, m, "disturbance", name)
            alpha = alphas[j]
            psi_next = (d * fx).sum(-1) + alpha(psi_j)
            if s is None or j + 1 < s:
                star_next = psi_next
            elif j + 1 == s:
                star_next = psi_next - shrink.gamma(psi_next)
            else:
                star_next = (d_star * fx).sum(-1) + alpha(star_j)
            psi_j, star_j = psi_next, star_next
            psis.append(psi_j)
            stars.append(star_j)
        if s == m - 1:
            d = _grad(psi_j, xg, create_graph)
            a = (1.0 - shrink.gamma_derivative(psi_j)).unsqueeze(-1) * d
        else:
            a = _grad(star_j, xg, create_graph)
        ctx = torch.enable_grad() if create_graph else torch.no_grad()
        with ctx:
            gx = system.g(xg).to(xg.dtype)
            lie_f = (a * fx).sum(-1)
            lie_g = _row_times(a, gx)
            grad_D = _row_times(a, system.D(xg).to(xg.dtype)) if disturbance else None
    out = ChainResult(
        torch.stack(psis, -1),
        torch.stack(stars, -1),
        star_j,
        a,
        lie_f,
        lie_g,
        grad_D,
    )
    if not create_graph:
        out = ChainResult(*(None if t is None else t.detach() for t in out))
    return out
