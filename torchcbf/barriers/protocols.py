"""What a barrier may offer beyond ``h(x)``, declared as a Protocol."""

from __future__ import annotations

from typing import Any, Protocol, runtime_checkable

import torch

__all__ = ["AnalyticBarrier"]


@runtime_checkable
class AnalyticBarrier(Protocol):
    """A barrier of ``q`` alone with closed-form chain derivatives on some
    :class:`~torchcbf.systems.protocols.SecondOrderSystem` (no autograd over
    the robot: the chain's ``"analytic"`` path).

    Attributes:
        position_only: ``True``: ``h`` depends on ``q = x[..., :nq]`` only.

    Example:
        >>> import torch
        >>> from torchcbf.robots import Panda
        >>> from torchcbf.sim import PANDA_Q0
        >>> panda = Panda()
        >>> x = torch.cat([torch.tensor(PANDA_Q0, dtype=torch.float64), torch.zeros(7, dtype=torch.float64)])
        >>> from torchcbf.barriers import SphereBarrier
        >>> from torchcbf.barriers.protocols import AnalyticBarrier
        >>> sphere = SphereBarrier(panda, [0.43, 0.0, 0.3], 0.1)
        >>> isinstance(sphere, AnalyticBarrier), sphere.analytic_applies(panda)
        (True, True)
    """

    position_only: bool

    def analytic_applies(self, system: Any) -> bool:
        """Whether :meth:`analytic_terms` holds for ``system``'s pass."""
        ...

    def analytic_terms(self, terms: Any, q: torch.Tensor, qd: torch.Tensor):
        """``(h, ∇_q h, ∂ḣ/∂q)`` `(...,)`, `(..., nq)`, `(..., nq)` from
        ``system.second_order_terms(x)``, with ``ḣ = ∇_q h·q'``."""
        ...
