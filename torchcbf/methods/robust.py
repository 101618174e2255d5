"""The two robust baselines that do not shrink the set.

- ``gp-rhocbf``: ``a(f + g u + Dμ) - ‖a_D‖ η̄ + α_m(φ) ≥ 0`` (full compensation)
- ``issf-hocbf``: ``a(f + g u + Dμ) - ‖a_D‖²/ε + α_m(φ) ≥ 0`` (input-to-state safe)

with ``a_D = a D``. Rows with ``ε`` are multiplied by ``min(ε, 1)`` before
normalising, so they stay finite where ``1/ε`` overflows.
"""

from __future__ import annotations

import torch

from torchcbf.barriers.epsilon import as_epsilon
from torchcbf.methods.base import ConstraintMethod, check_eta_bar

__all__ = ["GPRHOCBF", "ISSfHOCBF"]


class GPRHOCBF(ConstraintMethod):
    """Robust, full compensation: ``a(f + g u + Dμ) - ‖a_D‖ η̄ + α_m(φ) ≥ 0``.

    Args:
        gp: any object with ``mean(x)`` `(..., p)`.
        eta_bar: ``η̄ > 0`` (the bound itself, not squared); a float, or a `(...,)`
            torch.Tensor of one ``η̄`` per batch element.

    Example:
        >>> import torch
        >>> import torchcbf as tc
        >>> from torchcbf.systems import DoubleIntegrator
        >>> class ZeroMean:  # any object with mean(x) -> (..., p): here the GP's mean is 0
        ...     def mean(self, x):
        ...         return torch.zeros(*x.shape[:-1], 1, dtype=x.dtype)
        >>> h = tc.Barrier(lambda x: 1.0 - x[..., 0], relative_degree=2)  # keep p <= 1
        >>> x = torch.tensor([[0.5, 1.0], [0.0, 0.0]], dtype=torch.float64)
        >>> method = tc.GPRHOCBF(
        ...     h, DoubleIntegrator(), ZeroMean(), alphas=(1.0, 2.0), eta_bar=0.5)
        >>> method.constraints(x).b.flatten().tolist()  # each row tighter by ‖a_D‖ η̄ = 0.5
        [2.5, -1.5]
    """

    name = "gp-rhocbf"

    def __init__(
        self, h, system, gp, alphas, eta_bar, *, validate: bool = True, chain="auto"
    ):
        super().__init__(h, system, alphas, validate=validate, chain=chain)
        self.gp = gp
        self.register_buffer("eta_bar", check_eta_bar(eta_bar))

    def _rows(self, x, graph, check, terms=None):
        c = self._chain(x, graph, check, terms=terms)
        eta = self._per_row(self.eta_bar.to(x.dtype))  # per row of a vector h
        robust = torch.linalg.vector_norm(c.grad_D, dim=-1) * eta
        b = -(self._drift(c, x, graph) - robust + self.alphas[-1](c.phi))
        return self._raw_rows(c.lie_g, b, c.psi, c.psi_star, c.psi[..., 0])


class ISSfHOCBF(ConstraintMethod):
    """Input-to-state safe HOCBF: ``a(f + g u + Dμ) - ‖a_D‖²/ε + α_m(φ) ≥ 0``.

    No shrink: the guarantee is for a set enlarged by ``O(ε η̄²)``. ``ε`` is
    evaluated at ``ψ_{m-1}`` (a number means :class:`ConstantEpsilon`).

    Args:
        gp: any object with ``mean(x)`` `(..., p)`.
        eta_bar: ``η̄ > 0``, recorded for reporting (not used in the row).
        epsilon: ``ε > 0`` or an :class:`~torchcbf.barriers.Epsilon`.

    Example:
        >>> import torch
        >>> import torchcbf as tc
        >>> from torchcbf.systems import DoubleIntegrator
        >>> class ZeroMean:  # any object with mean(x) -> (..., p): here the GP's mean is 0
        ...     def mean(self, x):
        ...         return torch.zeros(*x.shape[:-1], 1, dtype=x.dtype)
        >>> h = tc.Barrier(lambda x: 1.0 - x[..., 0], relative_degree=2)  # keep p <= 1
        >>> x = torch.tensor([[0.5, 1.0], [0.0, 0.0]], dtype=torch.float64)
        >>> method = tc.ISSfHOCBF(
        ...     h, DoubleIntegrator(), ZeroMean(), alphas=(1.0, 2.0), epsilon=0.5)
        >>> method.constraints(x).b.flatten().tolist()  # the row times ε = 0.5, minus ‖a_D‖²
        [4.0, -0.0]
    """

    name = "issf-hocbf"

    def __init__(
        self,
        h,
        system,
        gp,
        alphas,
        eta_bar=None,
        epsilon=1.0,
        *,
        validate=True,
        chain="auto",
    ) -> None:
        super().__init__(h, system, alphas, validate=validate, chain=chain)
        self.gp = gp
        if eta_bar is not None:
            self.register_buffer("eta_bar", check_eta_bar(eta_bar))
        else:
            self.eta_bar = None
        self.epsilon = as_epsilon(epsilon)

    def _rows(self, x, graph, check, terms=None):
        c = self._chain(x, graph, check, terms=terms)
        log_eps = self.epsilon.log_value(c.phi)
        lo = torch.clamp(log_eps, max=0.0)  # the row is multiplied by min(ε, 1)
        penalty = torch.exp(lo - log_eps) * c.grad_D.pow(2).sum(-1)
        top = self._drift(c, x, graph) + self.alphas[-1](c.phi)
        scale = torch.exp(lo)
        b = -(scale * top - penalty)
        return self._raw_rows(
            scale.unsqueeze(-1) * c.lie_g, b, c.psi, c.psi_star, c.psi[..., 0]
        )
