"""The nominal HOCBF and the GP-mean HOCBF: no robust term.

- ``hocbf``: ``a(f + g u) + α_m(φ) ≥ 0``
- ``gp-hocbf``: ``a(f + g u + Dμ) + α_m(φ) ≥ 0``

with ``a = ∂ψ_{m-1}/∂x``, the drift ``f``, ``D`` and the GP mean ``μ``.
"""

from __future__ import annotations

from torchcbf.methods.base import ConstraintMethod

__all__ = ["HOCBF", "GPHOCBF"]


class HOCBF(ConstraintMethod):
    """Nominal HOCBF, ignores the disturbance: ``a(f + g u) + α_m(φ) ≥ 0``.

    Only ``L_g ψ_i = 0`` (``i < m-1``) is checked, not ``∂ψ_i/∂x D``.

    Example:
        >>> import torch
        >>> import torchcbf as tc
        >>> from torchcbf.systems import DoubleIntegrator
        >>> class ZeroMean:  # any object with mean(x) -> (..., p): here the GP's mean is 0
        ...     def mean(self, x):
        ...         return torch.zeros(*x.shape[:-1], 1, dtype=x.dtype)
        >>> h = tc.Barrier(lambda x: 1.0 - x[..., 0], relative_degree=2)  # keep p <= 1
        >>> x = torch.tensor([[0.5, 1.0], [0.0, 0.0]], dtype=torch.float64)
        >>> rows = tc.HOCBF(h, DoubleIntegrator(), alphas=(1.0, 2.0)).constraints(x)
        >>> rows.A.flatten().tolist(), rows.b.flatten().tolist()  # -u >= 2: u <= -2 at p = 0.5, v = 1
        ([-1.0, -1.0], [2.0, -2.0])
    """

    name = "hocbf"
    uses_gp = False

    def __init__(
        self, h, system, alphas, *, validate: bool = True, chain: str = "auto"
    ) -> None:
        super().__init__(h, system, alphas, validate=validate, chain=chain)

    def _rows(self, x, graph, check, terms=None):
        c = self._chain(x, graph, check, terms=terms)
        b = -(c.lie_f + self.alphas[-1](c.phi))
        return self._raw_rows(c.lie_g, b, c.psi, c.psi_star, c.psi[..., 0])


class GPHOCBF(ConstraintMethod):
    """GP mean only: ``a(f + g u + Dμ) + α_m(φ) ≥ 0``.

    Args:
        gp: any object with ``mean(x)`` `(..., n)` -> `(..., p)`.

    Example:
        >>> import torch
        >>> import torchcbf as tc
        >>> from torchcbf.systems import DoubleIntegrator
        >>> class ZeroMean:  # any object with mean(x) -> (..., p): here the GP's mean is 0
        ...     def mean(self, x):
        ...         return torch.zeros(*x.shape[:-1], 1, dtype=x.dtype)
        >>> h = tc.Barrier(lambda x: 1.0 - x[..., 0], relative_degree=2)  # keep p <= 1
        >>> x = torch.tensor([[0.5, 1.0], [0.0, 0.0]], dtype=torch.float64)
        >>> rows = tc.GPHOCBF(h, DoubleIntegrator(), ZeroMean(), alphas=(1.0, 2.0)).constraints(x)
        >>> rows.b.flatten().tolist()  # a zero mean: the nominal HOCBF's rows
        [2.0, -2.0]
    """

    name = "gp-hocbf"

    def __init__(
        self, h, system, gp, alphas, *, validate: bool = True, chain: str = "auto"
    ) -> None:
        super().__init__(h, system, alphas, validate=validate, chain=chain)
        self.gp = gp

    def _rows(self, x, graph, check, terms=None):
        c = self._chain(x, graph, check, terms=terms)
        b = -(self._drift(c, x, graph) + self.alphas[-1](c.phi))
        return self._raw_rows(c.lie_g, b, c.psi, c.psi_star, c.psi[..., 0])
