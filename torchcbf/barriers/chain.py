"""The HOCBF chain by autograd, for any relative degree ``m``.

    ψ_0 = h,   ψ_i = L_f ψ_{i-1} + α_i(ψ_{i-1}),   L_f ψ = (∂ψ/∂x) f(x)

and, at the top ``φ = ψ_{m-1}`` with ``a = ∂φ/∂x``: ``L_f φ = a f``, ``L_g φ = a g``,
``a_D = a D``. An optional shrink at order ``s`` replaces ``ψ_s`` by
``ψ*_s = ψ_s - γ(ψ_s)`` and continues ``ψ*_j = L_f ψ*_{j-1} + α_j(ψ*_{j-1})``.
Gradients are per sample: every function is evaluated row-wise, so the gradient of
the batch sum is the batch of gradients.

Fast path (``m = 2``, ``h`` of ``q`` only, ``x = [q, q']`` with ``f = [q'; a]``,
``g = [0; B]``, ``D = [0; I]``): ``ψ_1 = ∇_q h·q' + α_1(h)``,
``a = [∂ψ_1/∂q, ∇_q h]``, ``L_f ψ_1 = a_q·q' + ∇_q h·a``, ``L_g ψ_1 = ∇_q h B``,
``a_D = ∇_q h``: autograd runs over the kinematics only, never the dynamics.

Analytic path (the same structure, no autograd over the robot): when the system
provides ``second_order_terms(x)`` (drift acceleration, ``B`` and site
kinematics from one pass, e.g. :meth:`~torchcbf.robots.Panda.second_order_terms`)
and the barrier ``analytic_terms`` (``h``, ``∇_q h`` and ``∂ḣ/∂q`` with
``ḣ = ∇_q h·q'``), then with ``ψ*_1 = F(h, ḣ)``:
``a_q = F_h ∇_q h + F_ḣ ∂ḣ/∂q``, ``a_q' = F_ḣ ∇_q h``. Unshrunk, ``F = ḣ + α_1(h)``;
shrunk at order 0, ``F = (1 − γ'(h)) ḣ + α_1(h − γ(h))``.

Vector barriers (``h.num_rows = K``, e.g. :class:`~torchcbf.barriers.CellBarrier`):
``h`` `(..., K)`, one chain per row, on the analytic path only (the autograd
paths differentiate a sum and would mix the rows); every output gains a row
axis before its last (``psi`` `(..., K, m)`, ``lie_g`` `(..., K, s)`).
"""

from __future__ import annotations

from collections.abc import Callable, Sequence
from typing import NamedTuple

import torch

from torchcbf import _linalg
from torchcbf.barriers.protocols import AnalyticBarrier
from torchcbf.errors import ConfigurationError, RelativeDegreeError
from torchcbf.systems.protocols import SecondOrderSystem

__all__ = [
    "CHAIN_PATHS",
    "ChainResult",
    "ChainShrink",
    "analytic_chain_applies",
    "check_fast_structure",
    "fast_chain_applies",
    "barrier_rows",
    "hocbf_chain",
    "resolve_chain_path",
]


class ChainShrink(NamedTuple):
    """Shrink ``ψ*_s = ψ_s - γ(ψ_s)`` at ``order`` ``s`` (``γ'`` given analytically).

    Example:
        A constant shrink ``γ = 0.1`` of ``h = 1 - p`` on a double integrator
        (``x = [p, v]``): ``ψ*_0 = h - 0.1``, and the next order is built on it.

        >>> import torch
        >>> from torchcbf import ControlAffineSystem, Linear
        >>> from torchcbf.barriers import ChainShrink, hocbf_chain
        >>> class DoubleIntegrator(ControlAffineSystem):
        ...     def f(self, x):
        ...         return torch.stack([x[..., 1], torch.zeros_like(x[..., 1])], -1)
        ...     def g(self, x):
        ...         return torch.tensor([[0.0], [1.0]]).to(x).expand(*x.shape[:-1], 2, 1)
        >>> shrink = ChainShrink(0, lambda p: torch.full_like(p, 0.1), torch.zeros_like)
        >>> x = torch.tensor([[0.5, 0.2]], dtype=torch.float64)
        >>> out = hocbf_chain(
        ...     lambda x: 1.0 - x[..., 0], DoubleIntegrator(), [Linear(1.0)] * 2, x,
        ...     shrink=shrink,
        ... )
        >>> out.psi.round(decimals=6).tolist(), out.psi_star.round(decimals=6).tolist()
        ([[0.5, 0.3]], [[0.4, 0.2]])
    """

    order: int
    gamma: Callable[[torch.Tensor], torch.Tensor]
    gamma_derivative: Callable[[torch.Tensor], torch.Tensor]


class ChainResult(NamedTuple):
    """Chain values at a batch of states ``x`` `(..., n)`.

    A vector barrier of ``K`` rows (:func:`barrier_rows`) gives every
    attribute a row axis before its last (``psi`` `(..., K, m)`, ``phi``
    `(..., K)`, ``lie_g`` `(..., K, s)`).

    Attributes:
        psi: `(..., m)` original ``ψ_0..ψ_{m-1}``.
        psi_star: `(..., m)` the chain the top row is built on (``= psi`` unshrunk).
        phi: `(...,)` top function ``psi_star[..., m-1]``.
        grad: `(..., n)` ``a = ∂φ/∂x``.
        lie_f: `(...,)` ``a f(x)``.
        lie_g: `(..., s)` ``a g(x)``.
        grad_D: `(..., p)` ``a D(x)``, or ``None`` when not asked for.

    Example:
        ``h = 1 - p`` on a double integrator ``x = [p, v]``, ``α_i(s) = s``:
        ``ψ_1 = -v + 1 - p`` and ``a = ∂ψ_1/∂x = [-1, -1]``.

        >>> import torch
        >>> from torchcbf import ControlAffineSystem, Linear
        >>> from torchcbf.barriers import hocbf_chain
        >>> class DoubleIntegrator(ControlAffineSystem):
        ...     def f(self, x):
        ...         return torch.stack([x[..., 1], torch.zeros_like(x[..., 1])], -1)
        ...     def g(self, x):
        ...         return torch.tensor([[0.0], [1.0]]).to(x).expand(*x.shape[:-1], 2, 1)
        >>> x = torch.tensor([[0.5, 0.2]], dtype=torch.float64)
        >>> out = hocbf_chain(
        ...     lambda x: 1.0 - x[..., 0], DoubleIntegrator(), [Linear(1.0)] * 2, x
        ... )
        >>> out.psi.round(decimals=6).tolist(), out.phi.round(decimals=6).tolist()
        ([[0.5, 0.3]], [0.3])
        >>> out.grad.tolist(), out.lie_f.round(decimals=6).tolist(), out.lie_g.tolist()
        ([[-1.0, -1.0]], [-0.2], [[-1.0]])
        >>> out.grad_D.tolist()  # D = I by default
        [[-1.0, -1.0]]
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


def _check_enters(grad, lie_g, mat, m, name) -> None:
    """Raise when the control input enters no checked state's top row
    (``|∂ψ_{m-1}/∂x · g| = 0`` relative to ``‖∂ψ_{m-1}/∂x‖ ‖g‖``): the barrier's
    relative degree is above the ``m`` declared, and its rows would be
    ``0 · u >= b``, no constraint on ``u`` at all. States where the gradient
    itself vanishes (a critical point of the chain) say nothing and are left
    out; the check raises only when every other state agrees."""
    with torch.no_grad():
        prod = lie_g.abs().amax(-1)
        scale = grad.norm(dim=-1) * mat.flatten(-2).norm(dim=-1)
        tiny = torch.finfo(grad.dtype).tiny
        informative = scale > tiny
        zero = prod <= torch.finfo(grad.dtype).eps ** 0.5 * scale
    n = int(informative.sum())
    if n and bool(zero[informative].all()):
        raise RelativeDegreeError(
            f"barrier `{name}`: the control input does not enter at order {m} "
            f"(|∂ψ_{m - 1}/∂x · g| = 0 at all {n} states checked), i.e. the "
            f"relative degree is above the m = {m} declared (one alpha per "
            f"order): the rows would not constrain u; declare one alpha per "
            f"order up to the relative degree"
        )


def fast_chain_applies(h, system, m: int, shrink: ChainShrink | None = None) -> bool:
    """Whether :func:`hocbf_chain` can take the second-order, position-only path.

    Needs ``m = 2``, ``h.position_only``, ``system.second_order`` with an integer
    ``system.nq`` and no shrink or a shrink of order 0.
    """
    nq = getattr(system, "nq", None)
    return (
        m == 2
        and bool(getattr(h, "position_only", False))
        and bool(getattr(system, "second_order", False))
        and isinstance(nq, int)
        and not isinstance(nq, bool)
        and (shrink is None or shrink.order == 0)
    )


def analytic_chain_applies(
    h, system, m: int, shrink: ChainShrink | None = None
) -> bool:
    """Whether :func:`hocbf_chain` can take the analytic path: the fast path
    applies, ``system`` is a :class:`~torchcbf.systems.SecondOrderSystem` and
    ``h`` an :class:`~torchcbf.barriers.protocols.AnalyticBarrier` that
    applies to it."""
    return (
        fast_chain_applies(h, system, m, shrink)
        and isinstance(system, SecondOrderSystem)
        and isinstance(h, AnalyticBarrier)
        and bool(h.analytic_applies(system))
    )


CHAIN_PATHS = ("auto", "generic", "second-order", "analytic")


def barrier_rows(h) -> int | None:
    """``K`` for a vector barrier (one that declares ``num_rows``: ``h(x)``
    `(..., K)`), ``None`` for a scalar one."""
    k = getattr(h, "num_rows", None)
    if k is None:
        return None
    if isinstance(k, bool) or not isinstance(k, int) or k < 1:
        raise ConfigurationError(
            f"barrier `{getattr(h, 'name', h)}` declares num_rows={k!r}; "
            f"expected a positive int (or no num_rows for a scalar barrier)"
        )
    return k


def resolve_chain_path(h, system, m: int, path: str = "auto") -> str:
    """The chain's path for ``h`` on ``system`` at relative degree ``m``, decided
    once (a constraint method does it at construction):

    - ``"analytic"``: closed-form derivatives, no autograd over the robot;
    - ``"second-order"``: autograd over the kinematics only;
    - ``"generic"``: autograd over ``h``, ``f``, ``g``, ``D`` (the reference).

    ``"auto"`` takes the first that the declarations allow; a named path that
    they do not allow raises. The declarations themselves are tested on the
    first validated call (:func:`check_fast_structure`).

    Raises:
        ConfigurationError: unknown ``path``, or one the declarations rule out.
    """
    if path not in CHAIN_PATHS:
        raise ConfigurationError(
            f"unknown chain path `chain`={path!r}; choose one of {CHAIN_PATHS}"
        )
    if barrier_rows(h) is not None:
        return _resolve_vector_path(h, system, m, path)
    allowed = ["generic"]
    if fast_chain_applies(h, system, m):
        allowed.append("second-order")
        if analytic_chain_applies(h, system, m):
            allowed.append("analytic")
    if path == "auto":
        return allowed[-1]
    if path not in allowed:
        raise ConfigurationError(
            f"chain path {path!r} does not apply to barrier `{getattr(h, 'name', h)}` "
            f"on {type(system).__name__} at m = {m} (allowed: {allowed}): "
            f"'second-order' needs m = 2, h.position_only and system.second_order "
            f"with nq; 'analytic' also needs the barrier's analytic_terms for "
            f"this system"
        )
    return path


def _resolve_vector_path(h, system, m: int, path: str) -> str:
    """A vector barrier's path: ``"analytic"`` or a :class:`ConfigurationError`."""
    if path in ("auto", "analytic") and analytic_chain_applies(h, system, m):
        return "analytic"
    why = (
        "the autograd paths are for scalar barriers"
        if path in ("generic", "second-order")
        else "the analytic path does not apply here (it needs m = 2, "
        "h.position_only, a SecondOrderSystem with nq and the barrier's "
        "analytic_terms for this system)"
    )
    raise ConfigurationError(
        f"barrier `{getattr(h, 'name', h)}` is vector-valued ({barrier_rows(h)} "
        f"rows) and needs chain path 'analytic' (asked: {path!r}): {why}"
    )


def _check_vector_terms(h, psi0, dh, dhd, nq: int) -> None:
    """The analytic terms of a vector barrier have its ``K`` rows."""
    k = barrier_rows(h)
    if psi0.shape[-1:] != (k,) or dh.shape[-2:] != (k, nq) or dhd.shape != dh.shape:
        raise ConfigurationError(
            f"barrier `{getattr(h, 'name', h)}` declares {k} rows but its "
            f"analytic_terms gave h {tuple(psi0.shape)}, ∇h {tuple(dh.shape)}, "
            f"∂ḣ/∂q {tuple(dhd.shape)}; expected (..., {k}), (..., {k}, {nq}) "
            f"twice (were the robot's points changed after it was built?)"
        )


def _derivative(fn, s: torch.Tensor, create_graph: bool) -> torch.Tensor:
    """``d fn/ds`` of an elementwise ``fn`` by autograd (graph kept if asked);
    forward mode (``torch.func.jvp`` with unit tangents) under ``torch.compile``."""
    if torch.compiler.is_compiling():
        return torch.func.jvp(fn, (s,), (torch.ones_like(s),))[1]
    with torch.enable_grad():
        keep = create_graph and s.requires_grad
        s_ = s if keep else s.detach().requires_grad_(True)
        y = fn(s_)
        if not y.requires_grad:
            return torch.zeros_like(s)
        (d,) = torch.autograd.grad(
            y.sum(), s_, create_graph=create_graph, allow_unused=True
        )
    return torch.zeros_like(s) if d is None else d


def _analytic_chain(
    h, system, alphas, x, shrink, disturbance, create_graph, terms=None
):
    """The analytic path of :func:`hocbf_chain` (see the module docstring);
    ``terms``: the system's pass at ``x`` when already made (not used when a
    graph is kept: it carries none)."""
    nq = int(system.nq)
    ctx = torch.enable_grad() if create_graph else torch.no_grad()
    with ctx:
        xx = x if (create_graph or not x.requires_grad) else x.detach()
        q, qd = xx[..., :nq], xx[..., nq:]
        if terms is None or create_graph:
            terms = system.second_order_terms(xx)
        psi0, dh, dhd = h.analytic_terms(terms, q, qd)
        vector = barrier_rows(h) is not None
        if vector:  # one row per barrier row: q' and the drift gain a row axis
            _check_vector_terms(h, psi0, dh, dhd, nq)
            qd = qd.unsqueeze(-2)
        hd = (dh * qd).sum(-1)
        alpha = alphas[0]
        psi1 = hd + alpha(psi0)
        if shrink is None:
            star0, star1 = psi0, psi1
            a_qd = dh
            a_q = alpha.derivative(psi0).unsqueeze(-1) * dh + dhd
        else:  # order 0: ψ*_1 = (1 − γ'(h)) ḣ + α_1(h − γ(h))
            g1 = shrink.gamma_derivative(psi0)
            g2 = _derivative(shrink.gamma_derivative, psi0, create_graph)
            star0 = psi0 - shrink.gamma(psi0)
            star1 = (1.0 - g1) * hd + alpha(star0)
            F_h = alpha.derivative(star0) * (1.0 - g1) - g2 * hd
            a_qd = (1.0 - g1).unsqueeze(-1) * dh
            a_q = F_h.unsqueeze(-1) * dh + (1.0 - g1).unsqueeze(-1) * dhd
        acc = terms.acc.to(x.dtype)
        out = _second_order_result(
            (psi0, psi1, star0, star1),
            a_q,
            a_qd,
            qd,
            acc.unsqueeze(-2) if vector else acc,
            terms.B.to(x.dtype),
            disturbance,
            vector,
        )
    return out


def _second_order_result(
    chain, a_q, a_qd, qd, acc, B, disturbance, vector=False
) -> ChainResult:
    """The rows of ``ψ*_1`` for ``x = [q, q']``, ``f = [q'; acc]``, ``g = [0; B]``:
    ``L_f = a_q·q' + a_q'·acc``, ``L_g = a_q' B``, ``a_D = a_q'`` (``vector``:
    ``a_q``, ``a_q'`` `(..., K, nq)`, ``qd`` and ``acc`` `(..., 1, nq)`)."""
    psi0, psi1, star0, star1 = chain
    return ChainResult(
        torch.stack([psi0, psi1], -1),
        torch.stack([star0, star1], -1),
        star1,
        torch.cat([a_q, a_qd], -1),
        (a_q * qd).sum(-1) + (a_qd * acc).sum(-1),
        _linalg.matmul(a_qd, B) if vector else _row_times(a_qd, B),
        a_qd if disturbance else None,
    )


def _dynamics_terms(system, x):
    terms = getattr(system, "dynamics_terms", None)
    return terms(x) if terms is not None else (system.f(x), system.g(x))


def check_fast_structure(h, system, x: torch.Tensor, name: str = "h") -> None:
    """Test the declarations the fast path relies on, at the states ``x``.

    ``∂h/∂q' = 0`` (``h.position_only``) and ``f[..., :nq] = q'``,
    ``g[..., :nq, :] = 0``, ``D = [0; I_nq]`` (``system.second_order``).

    Raises:
        ConfigurationError: naming the declaration that does not hold.
    """
    nq = int(system.nq)
    with torch.enable_grad():
        xg = x.detach().requires_grad_(True)
        d = _grad(h(xg), xg, False)
    with torch.no_grad():
        xd = x.detach()
        fx, gx = _dynamics_terms(system, xd)
        fx, gx = fx.to(x.dtype), gx.to(x.dtype)
        Dx = system.D(xd).to(x.dtype)
        rtol = torch.finfo(x.dtype).eps ** 0.5
        tiny = torch.finfo(x.dtype).tiny
        vel = d[..., nq:].abs().amax(-1)
        if bool((vel > rtol * d.abs().amax(-1) + tiny).any()):
            raise ConfigurationError(
                f"barrier `{name}` declares `position_only` but depends on q' "
                f"(|∂h/∂q'| up to {float(vel.max()):.3e}); set position_only=False"
            )
        eye = torch.eye(nq, dtype=x.dtype, device=x.device)
        D_ref = torch.cat([torch.zeros_like(eye), eye], -2)
        sys_name = type(system).__name__
        d_hint = (
            f"define {sys_name}.D(x) to return [0; I_nq] of shape (..., {2 * nq}, "
            f"{nq}) (the default D is I_n)"
        )
        checks = (
            ("f[..., :nq] = q'", fx[..., :nq] - xd[..., nq:], xd[..., nq:], None),
            ("g[..., :nq, :] = 0", gx[..., :nq, :], gx, None),
            (
                "D = [0; I]",
                Dx - D_ref if Dx.shape[-2:] == D_ref.shape else None,
                Dx,
                d_hint,
            ),
        )
        for what, err, ref, hint in checks:
            if err is None or bool(
                (err.abs().amax() > rtol * (1.0 + ref.abs().amax())).item()
            ):
                fix = f"{hint}, or set" if hint else "fix it or set"
                raise ConfigurationError(
                    f"{sys_name} declares `second_order` (nq = {nq}) but "
                    f"{what} does not hold; {fix} second_order=False"
                )


def _second_order_chain(h, system, alphas, x, shrink, disturbance, create_graph):
    """The fast path of :func:`hocbf_chain` (see the module docstring)."""
    nq = int(system.nq)
    with torch.enable_grad():
        if create_graph and x.requires_grad:
            q, qd = x[..., :nq], x[..., nq:]
        else:
            q = x[..., :nq].detach().requires_grad_(True)
            qd = x[..., nq:].detach()
        psi0 = h(torch.cat([q, qd], -1))
        dq = _grad(psi0, q, True)
        psi1 = (dq * qd).sum(-1) + alphas[0](psi0)
        if shrink is None:
            star0, star1, dq_star = psi0, psi1, dq
        else:  # order 0: ψ*_0 = h - γ(h) is again a function of q
            star0 = psi0 - shrink.gamma(psi0)
            dq_star = (1.0 - shrink.gamma_derivative(psi0)).unsqueeze(-1) * dq
            star1 = (dq_star * qd).sum(-1) + alphas[0](star0)
        a_q = _grad(star1, q, create_graph)
        ctx = torch.enable_grad() if create_graph else torch.no_grad()
        with ctx:
            fx, gx = _dynamics_terms(system, x if create_graph else x.detach())
            acc = fx[..., nq:].to(x.dtype)
            B = gx[..., nq:, :].to(x.dtype)
            a_qd = dq_star if create_graph else dq_star.detach()
            out = _second_order_result(
                (psi0, psi1, star0, star1), a_q, a_qd, qd, acc, B, disturbance
            )
    return out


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
    path: str = "auto",
    terms=None,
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
        path: ``"auto"``, ``"generic"``, ``"second-order"`` or ``"analytic"``
            (:func:`resolve_chain_path`; a constraint method passes the path it
            resolved at construction). A call with ``check`` runs the generic
            path whatever ``path`` says: it is the reference the checks need.
        terms: ``system.second_order_terms(x)`` already computed (no grad), for
            the analytic path without ``create_graph``; ignored otherwise.

    Returns:
        :class:`ChainResult`.

    A vector barrier (:func:`barrier_rows`) takes the analytic path, with
    ``check`` too: its relative degree 2 follows from the structure that
    :func:`check_fast_structure` tests (a constraint method runs it on its
    validated calls).

    Raises:
        RelativeDegreeError: control or disturbance enters below order ``m``.
        ConfigurationError: a vector barrier on another path than the analytic
            one, or with a shrink above order 0.
    """
    m = len(alphas)
    vector = barrier_rows(h) is not None
    if path == "auto" or (vector and path != "analytic"):
        path = resolve_chain_path(h, system, m, path)
    if shrink is not None and shrink.order != 0:
        if vector:
            raise ConfigurationError(
                f"barrier `{name}` is vector-valued: its chain shrinks at order 0 "
                f"only (asked: order {shrink.order})"
            )
        path = "generic"  # the cheaper paths shrink at order 0 only
    if path != "generic" and (vector or not check):
        if path == "analytic":
            out = _analytic_chain(
                h, system, alphas, x, shrink, disturbance, create_graph, terms
            )
        else:
            out = _second_order_chain(
                h, system, alphas, x, shrink, disturbance, create_graph
            )
        if not create_graph:
            out = ChainResult(*(None if t is None else t.detach() for t in out))
        return out
    return _generic_chain(
        h, system, alphas, x, shrink, disturbance, create_graph, check, name
    )


def _generic_chain(
    h, system, alphas, x, shrink, disturbance, create_graph, check, name
) -> ChainResult:
    """The generic path of :func:`hocbf_chain`: autograd over ``h``, ``f``,
    ``g`` and ``D`` (the reference, and the relative-degree checks)."""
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
    if check:
        _check_enters(a.detach(), lie_g.detach(), gx.detach(), m, name)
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
