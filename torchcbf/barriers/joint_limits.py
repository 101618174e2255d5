"""Joint position limits as barriers: ``h(x) = q_max,i - q_i`` or ``q_i - q_min,i``,
relative degree 2 for a robot with state ``x = [q, q']`` and torque input."""

from __future__ import annotations

import math

import torch

from torchcbf.barriers.barrier import Barrier
from torchcbf.errors import ConfigurationError

__all__ = ["JointLimitBarrier", "joint_limit_barriers"]


class JointLimitBarrier(Barrier):
    """``h(x) = limit - q_i`` (``upper=True``) or ``q_i - limit``; relative degree 2.

    Args:
        joint: index ``i`` into ``q = x[..., :nq]``.
        limit: the joint limit.
        upper: whether ``limit`` is an upper bound.

    Example:
        >>> import torch
        >>> from torchcbf.robots import Panda
        >>> from torchcbf.sim import PANDA_Q0
        >>> panda = Panda()
        >>> x = torch.cat([torch.tensor(PANDA_Q0, dtype=torch.float64), torch.zeros(7, dtype=torch.float64)])
        >>> from torchcbf.barriers import JointLimitBarrier, joint_limit_barriers
        >>> round(JointLimitBarrier(3, -0.0698)(x).item(), 4)  # q_max - q_3
        2.2864
        >>> len(joint_limit_barriers(panda, margin=0.1))  # both limits of 7 joints
        14
    """

    def __init__(self, joint: int, limit: float, *, upper: bool = True):
        side = "max" if upper else "min"
        super().__init__(relative_degree=2, name=f"q{joint}_{side}", position_only=True)
        if isinstance(joint, bool) or not isinstance(joint, int) or joint < 0:
            raise ConfigurationError(
                f"expected `joint` a non-negative int, got {joint!r}"
            )
        if not math.isfinite(float(limit)):
            raise ConfigurationError(
                f"expected a finite `limit`, got {limit!r} (a joint without a "
                f"limit on this side needs no barrier)"
            )
        self.joint, self.upper = joint, bool(upper)
        self.register_buffer("limit", torch.tensor(float(limit), dtype=torch.float64))

    def barrier(self, x: torch.Tensor) -> torch.Tensor:
        qi = x[..., self.joint]
        lim = self.limit.to(dtype=x.dtype, device=x.device)
        return lim - qi if self.upper else qi - lim

    def analytic_applies(self, system) -> bool:
        """Any second-order system with this joint."""
        nq = getattr(system, "nq", None)
        return isinstance(nq, int) and self.joint < nq

    def analytic_terms(self, terms, q, qd):
        """``∇_q h = ∓e_i``, ``∂ḣ/∂q = 0``."""
        h = self.barrier(q)
        dh = torch.zeros_like(q)
        dh[..., self.joint] = -1.0 if self.upper else 1.0
        return h, dh, torch.zeros_like(q)


def joint_limit_barriers(robot, *, margin: float = 0.0) -> list[JointLimitBarrier]:
    """Both limits of every joint of ``robot`` (``q_min``, ``q_max`` tensors), shrunk
    by ``margin``; give each to a constraint method and the list to the filter.
    An infinite limit (a joint without a range) gives no barrier."""
    out = []
    for i in range(int(robot.nq)):
        upper, lower = float(robot.q_max[i]), float(robot.q_min[i])
        if math.isfinite(upper):
            out.append(JointLimitBarrier(i, upper - margin, upper=True))
        if math.isfinite(lower):
            out.append(JointLimitBarrier(i, lower + margin, upper=False))
    return out
