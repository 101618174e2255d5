"""The double integrator ``p'' = u + δ``: the smallest system of relative
degree 2, for examples, tests and first experiments."""

from __future__ import annotations

import torch

from torchcbf.systems.control_affine import ControlAffineSystem

__all__ = ["DoubleIntegrator"]


class DoubleIntegrator(ControlAffineSystem):
    """``x = [p, v]`` with ``p, v`` of size ``dim``: ``f = [v; 0]``,
    ``g = D = [0; I]`` (the disturbance enters with the input).

    Args:
        dim: the number of positions (``n = 2 dim``, ``s = p = dim``).

    Example:
        >>> import torch
        >>> from torchcbf.systems import DoubleIntegrator
        >>> system = DoubleIntegrator(dim=2)
        >>> x = torch.tensor([[0.0, 0.0, 1.0, -1.0]], dtype=torch.float64)
        >>> system.dynamics(x, torch.tensor([[2.0, 0.0]], dtype=torch.float64))
        tensor([[ 1., -1.,  2.,  0.]], dtype=torch.float64)
    """

    def __init__(self, dim: int = 1) -> None:
        if isinstance(dim, bool) or not isinstance(dim, int) or dim < 1:
            raise ValueError(f"expected `dim` a positive int, got {dim!r}")
        super().__init__(2 * dim, dim, dim)
        self.dim = dim

    def f(self, x: torch.Tensor) -> torch.Tensor:
        v = x[..., self.dim :]
        return torch.cat([v, torch.zeros_like(v)], -1)

    def g(self, x: torch.Tensor) -> torch.Tensor:
        eye = torch.eye(self.dim, dtype=x.dtype, device=x.device)
        lower = torch.cat([torch.zeros_like(eye), eye], -2)
        return lower.expand(*x.shape[:-1], 2 * self.dim, self.dim)

    def D(self, x: torch.Tensor) -> torch.Tensor:
        return self.g(x)
