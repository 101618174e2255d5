"""Barriers for robots with configuration ``q`` and state ``x = [q, q']``.

- :class:`SphereBarrier`: ``h(x) = ‖p_ee(q) - p_0‖² - r²`` (keep the end effector
  outside a sphere), relative degree 2 for a second-order robot.

Joint limits are in :mod:`torchcbf.barriers.joint_limits`.
"""

from __future__ import annotations

import torch

from torchcbf._validation import check_finite, check_positive
from torchcbf.barriers.barrier import Barrier
from torchcbf.errors import ShapeError

__all__ = ["SphereBarrier"]


class SphereBarrier(Barrier):
    """``h(x) = ‖p_ee(q) - p_0‖² - r²`` with ``q = x[..., :robot.nq]``.

    Args:
        robot: exposes ``nq`` and ``ee_position(q)`` `(..., nq)` -> `(..., 3)`.
        center: ``p_0``, 3 numbers or a `(3,)` tensor, or a `(..., 3)` tensor of
            one centre per batch element (broadcast against ``x``'s leading
            dims, e.g. `(N, 3)` for `(N, n)` states); stored as a buffer.
        radius: ``r > 0`` (a buffer).
        relative_degree: 2 for ``x = [q, q']`` with torque input.

    Raises:
        ShapeError: ``center`` is not `(..., 3)`.
        NonFiniteError: ``center`` holds NaN/inf.
        ConfigurationError: ``radius`` is not > 0.

    Example:
        >>> import torch
        >>> from torchcbf.robots import Panda
        >>> from torchcbf.sim import PANDA_Q0
        >>> panda = Panda()
        >>> x = torch.cat([torch.tensor(PANDA_Q0, dtype=torch.float64), torch.zeros(7, dtype=torch.float64)])
        >>> from torchcbf.barriers import SphereBarrier
        >>> round(SphereBarrier(panda, [0.43, 0.0, 0.3], 0.1)(x).item(), 4)  # ‖p - c‖² - r²
        0.0866
    """

    def __init__(self, robot, center, radius: float, *, relative_degree: int = 2):
        super().__init__(
            relative_degree=relative_degree, name="sphere", position_only=True
        )
        self.robot = robot
        c = torch.as_tensor(center, dtype=torch.float64).detach().clone()
        if c.dim() < 1 or c.shape[-1] != 3:
            raise ShapeError(
                f"expected `center` of shape (3,) or (..., 3), got {tuple(c.shape)}"
            )
        check_finite(c, "center")
        self.register_buffer("center", c)
        self.register_buffer(
            "radius",
            torch.tensor(check_positive(float(radius), "radius"), dtype=torch.float64),
        )

    def barrier(self, x: torch.Tensor) -> torch.Tensor:
        q = x[..., : self.robot.nq]
        d = self.robot.ee_position(q) - self.center.to(dtype=x.dtype, device=x.device)
        return (d * d).sum(-1) - self.radius.to(dtype=x.dtype, device=x.device) ** 2

    def analytic_applies(self, system) -> bool:
        """The analytic chain applies on the robot this barrier was built on."""
        return system is self.robot

    def analytic_terms(self, terms, q, qd):
        """With ``d = p − p_0``: ``∇_q h = 2 Jᵀ d``,
        ``∂ḣ/∂q_k = 2 J_k·(J q') + 2 d·∂(J q')/∂q_k``."""
        ee = terms.ee
        d = ee.p - self.center.to(dtype=q.dtype, device=q.device)
        r = self.radius.to(dtype=q.dtype, device=q.device)
        h = (d * d).sum(-1) - r * r
        dh = 2.0 * (ee.J * d.unsqueeze(-2)).sum(-1)
        dhd = 2.0 * (
            (ee.J * ee.v.unsqueeze(-2)).sum(-1) + (ee.dv_dq * d.unsqueeze(-2)).sum(-1)
        )
        return h, dh, dhd
