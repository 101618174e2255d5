"""GP-P-HOCBF, the paper's method: shrink ``ψ_s`` by ``γ_{s+1}(ψ_s)``, chain on,
and add the ‖a_D‖²/ε(ψ_s) term (see ``docs/method.md``).

The row is multiplied by a positive factor (``e^{-|log ε|}`` for ``s = m-1``,
``min(ε, 1)`` otherwise) before normalising, so it stays finite as ``ε → 0``
or ``∞``; where ``ε`` underflows it reads ``0·u ≥ b > 0``: infeasible, honestly.
"""

from __future__ import annotations

import torch

from torchcbf.barriers.chain import ChainShrink
from torchcbf.barriers.epsilon import Epsilon, ExpEpsilon, as_epsilon
from torchcbf.classk import Linear
from torchcbf.errors import ConfigurationError
from torchcbf.methods.base import ConstraintMethod, check_eta_bar
from torchcbf.rows import RowChecks

__all__ = ["GPPHOCBF"]


class GPPHOCBF(ConstraintMethod):
    """GP-based parameterized HOCBF (the paper), shrink order ``s``.

    ``ψ_j`` original for ``j < s``; ``ψ*_s = ψ_s - γ_{s+1}(ψ_s)``;
    ``ψ*_j = L_f ψ*_{j-1} + k_j ψ*_{j-1}`` for ``j > s``; top row on ``φ = ψ*_{m-1}``:
    ``a(f + g u + Dμ) - ‖a_D‖²/ε(ψ_s) + k_m φ ≥ 0``, with
    ``γ_i(ψ) = ε(ψ) η̄²/(4 k_i⋯k_m)``. ``diag["h_star"] = h - γ_1(h)`` for every ``s``.

    Args:
        gp: any object with ``mean(x)`` `(..., p)`.
        alphas: linear gains ``k_1..k_m`` (``α*_i = α_i``).
        eta_bar: ``η̄ > 0`` (not squared); a float, or a `(...,)` torch.Tensor of
            one ``η̄`` per batch element.
        epsilon: an :class:`~torchcbf.barriers.Epsilon` (default ``ε ≡ 1``).
        shrink_order: ``s`` in ``0..m-1`` (default ``m-1``, the paper's QP).

    Raises:
        ConfigurationError: a non-linear alpha, ``s`` out of range, bad ``eta_bar``;
            at call time, ``∂γ/∂ψ ≥ 1`` at some state (``epsilon`` grows too fast).

    Example:
        >>> import torch
        >>> import torchcbf as tc
        >>> from torchcbf.systems import DoubleIntegrator
        >>> class ZeroMean:  # any object with mean(x) -> (..., p): here the GP's mean is 0
        ...     def mean(self, x):
        ...         return torch.zeros(*x.shape[:-1], 1, dtype=x.dtype)
        >>> h = tc.Barrier(lambda x: 1.0 - x[..., 0], relative_degree=2)  # keep p <= 1
        >>> x = torch.tensor([[0.5, 1.0], [0.0, 0.0]], dtype=torch.float64)
        >>> eps = tc.BoundedExpEpsilon(1.0, 1.0, 0.1)  # ε(ψ) = max(e^{-ψ}, 0.1)-like
        >>> method = tc.GPPHOCBF(
        ...     h, DoubleIntegrator(), ZeroMean(), alphas=(1.0, 2.0), eta_bar=0.5, epsilon=eps)
        >>> rows = method.constraints(x)
        >>> rows.b.flatten().round(decimals=4).tolist(), rows.diagnostics.h_star.round(decimals=4).tolist()
        ([2.7109, 0.3908], [0.4798, 0.9865])
    """

    name = "gp-p-hocbf"

    def __init__(
        self,
        h,
        system,
        gp,
        alphas,
        eta_bar,
        epsilon: Epsilon | float | None = None,
        shrink_order: int | None = None,
        *,
        validate: bool = True,
        chain: str = "auto",
    ) -> None:
        super().__init__(h, system, alphas, validate=validate, chain=chain)
        for i, a in enumerate(self.alphas):
            if not isinstance(a, Linear):
                raise ConfigurationError(
                    f"GP-P-HOCBF needs linear alphas (α*_i(s) = k_i s); alphas[{i}] is "
                    f"{type(a).__name__}"
                )
        m = self.relative_degree
        s = m - 1 if shrink_order is None else shrink_order
        if isinstance(s, bool) or not isinstance(s, int) or not 0 <= s <= m - 1:
            raise ConfigurationError(
                f"expected `shrink_order` an int in 0..{m - 1}, got {shrink_order!r}"
            )
        self.shrink_order = s
        self.gp = gp
        self.register_buffer("eta_bar", check_eta_bar(eta_bar))
        self.epsilon = ExpEpsilon(1.0, 0.0) if epsilon is None else as_epsilon(epsilon)

    def shrink_gain(self, order: int, like: torch.Tensor) -> torch.Tensor:
        """``η̄² / (4 k_{i+1}⋯k_m)``, so that ``γ_{i+1}(ψ) = ε(ψ)·shrink_gain(i)``."""
        alphas = tuple(self.alphas)[order:]  # slicing a ModuleList builds a new one
        prod = torch.stack([a.k for a in alphas]).prod()
        return (self.eta_bar**2 / (4.0 * prod)).to(dtype=like.dtype, device=like.device)

    def _gamma_checks(self, K, log_eps, dlog_eps) -> RowChecks:
        """``∂γ/∂ψ ≥ 1`` per state, as tensors (raised by
        :meth:`raise_failed_checks` after the rows, so that a compiled graph
        can compute it too); nothing to check when built with
        ``validate=False`` or, eagerly, when ε never increases."""
        # ∂γ/∂ψ = K ε r with r = d log ε/dψ; only r > 0 can reach 1
        if not self.validate:
            return RowChecks()
        # never_increases() reads parameter values: a traced graph computes
        # the check instead (its outputs are fixed, the values are not)
        if not torch.compiler.is_compiling() and self.epsilon.never_increases():
            return RowChecks()
        with torch.no_grad():
            r = dlog_eps.detach()
            pos = r > 0
            lg = torch.log(torch.where(pos, K.detach() * r, torch.ones_like(r)))
            log_slope = lg + log_eps.detach()
            return RowChecks(None, pos & (log_slope >= 0), log_slope)

    def _gamma_error(self, worst: float, count: int) -> str:
        s = self.shrink_order
        return (
            f"`epsilon` makes the shrunk function decrease: ∂γ_{s + 1}/∂ψ_{s} = "
            f"{worst:.3g} ≥ 1 at {count} states; "
            f"use an ε with dε/dψ ≤ 0 (or a smaller slope)"
        )

    def _h_star(self, psi0):
        K0 = self._per_row(self.shrink_gain(0, psi0))
        return psi0 - K0 * self.epsilon.value(psi0)

    def _rows(self, x, graph, check, terms=None):
        m, s = self.relative_degree, self.shrink_order
        km = self.alphas[-1].gain(x)
        K = self._per_row(self.shrink_gain(s, x))  # γ per row of a vector h
        eps = self.epsilon
        if s == m - 1:
            c = self._chain(x, graph, check, terms=terms)
            psi = c.phi
            L, r = eps.log_value(psi), eps.log_derivative(psi)
            checks = self._gamma_checks(K, L, r)
            absL = L.abs()
            # the row times e^{-|log ε|}: every term stays O(1) as ε → 0 or ∞
            p1 = torch.exp(-absL) - K * r * torch.exp(L - absL)
            q = torch.exp(-0.5 * (absL + L)) - K * r * torch.exp(0.5 * (L - absL))
            drift = self._drift(c, x, graph)
            b = -(
                p1 * drift
                - q.pow(2) * c.grad_D.pow(2).sum(-1)
                + km * (torch.exp(-absL) * psi - K * torch.exp(L - absL))
            )
            A = p1.unsqueeze(-1) * c.lie_g
            top_star = psi - K * torch.exp(L)
            psi_star = torch.cat([c.psi[..., :-1], top_star.unsqueeze(-1)], -1)
            h_star = self._h_star(c.psi[..., 0])
            return self._raw_rows(A, b, c.psi, psi_star, h_star, checks)
        shrink = ChainShrink(
            s,
            lambda p: K * eps.value(p),
            lambda p: K * eps.derivative(p),
        )
        c = self._chain(x, graph, check, shrink, terms)
        psi_s = c.psi[..., s]
        L = eps.log_value(psi_s)
        checks = self._gamma_checks(K, L, eps.log_derivative(psi_s))
        lo = torch.clamp(L, max=0.0)  # the row times min(ε, 1)
        penalty = torch.exp(lo - L) * c.grad_D.pow(2).sum(-1)
        scale = torch.exp(lo)
        b = -(scale * (self._drift(c, x, graph) + km * c.phi) - penalty)
        A = scale.unsqueeze(-1) * c.lie_g
        h_star = self._h_star(c.psi[..., 0])
        return self._raw_rows(A, b, c.psi, c.psi_star, h_star, checks)
