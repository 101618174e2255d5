"""Smooth joint-space reference trajectories.

``q_d(t) = q0 + a · s(t/T) · (q_target - q0)`` with the quintic
``s(τ) = 10τ³ - 15τ⁴ + 6τ⁵`` (``s, s', s''`` = 0, 0, 0 at ``τ = 0`` and 1, 0, 0
at ``τ = 1``) and overshoot factor ``a``; held at its end value for ``t > T``.
With ``a > 1`` the path passes ``q_target`` at ``s = 1/a`` and goes on beyond it.
"""

from __future__ import annotations

import math

import torch

from torchcbf._validation import check_finite, check_positive
from torchcbf.errors import ShapeError

__all__ = ["PANDA_Q0", "PANDA_Q_MID", "QuinticReference"]

#: The paper's initial configuration ``[0, -π/4, 0, -3π/4, 0, 3π/4, π/4]``.
PANDA_Q0 = (0.0, -math.pi / 4, 0.0, -3 * math.pi / 4, 0.0, 3 * math.pi / 4, math.pi / 4)
#: Position-only IK from ``PANDA_Q0`` for the TCP at the paper's obstacle centre
#: ``(0.295, 0.038, 0.458)`` (docs/panda_model.md).
PANDA_Q_MID = (0.0658, -1.1579, 0.0648, -2.7427, 0.0222, 2.0191, 0.7854)


def _as_config(value, name: str) -> torch.Tensor:
    """A floating tensor; numbers and integer tensors become float64."""
    if not isinstance(value, torch.Tensor):
        value = torch.as_tensor(value, dtype=torch.float64)
    t = value
    if not t.is_floating_point():
        t = t.to(torch.float64)
    if t.dim() < 1:
        raise ShapeError(f"expected `{name}` of shape (..., nq), got {tuple(t.shape)}")
    return check_finite(t, name)


class QuinticReference:
    """Quintic point-to-point joint reference with overshoot.

    The defaults are the Panda scenario's trajectory (docs/panda_model.md): from the
    paper's ``q(0)`` towards ``PANDA_Q_MID`` with overshoot 1.5 over 4 s, so the
    reference passes ``PANDA_Q_MID`` (TCP at the obstacle centre) at
    ``s = 2/3``, ``t ≈ 2.364 s``.

    Args:
        q0: start configuration `(..., nq)`; default :data:`PANDA_Q0`.
        q_target: configuration scaled by the overshoot `(..., nq)`, broadcast
            with ``q0`` (e.g. `(N, nq)` for a batch of perturbed references);
            default :data:`PANDA_Q_MID`.
        duration: ``T`` in seconds (> 0).
        overshoot: ``a`` (> 0); 1 gives a plain move from ``q0`` to ``q_target``.

    Raises:
        ShapeError: ``q0`` and ``q_target`` do not broadcast or are scalars.
        ConfigurationError: ``duration`` or ``overshoot`` not > 0.

    Example:
        One joint from 0 to 1 in 2 s: half way at ``t = 1`` at the peak speed
        ``15/8 · 1/T``:

        >>> import torch
        >>> from torchcbf.sim import QuinticReference
        >>> ref = QuinticReference(q0=[0.0], q_target=[1.0], duration=2.0, overshoot=1.0)
        >>> q_d, qd_d, qdd_d = ref(1.0)
        >>> q_d.tolist(), qd_d.tolist(), qdd_d.tolist()
        ([0.5], [0.9375], [0.0])
        >>> ref(torch.tensor([0.0, 1.0, 5.0]))[0].squeeze(-1).tolist()  # held after T
        [0.0, 0.5, 1.0]

        The default is the Panda scenario's reference:

        >>> panda_ref = QuinticReference()
        >>> q_d, _, _ = panda_ref(torch.tensor([0.0, 4.0]))
        >>> q_d.shape, torch.equal(q_d[1], panda_ref.q_final)
        (torch.Size([2, 7]), True)
    """

    def __init__(
        self,
        q0: torch.Tensor | None = None,
        q_target: torch.Tensor | None = None,
        duration: float = 4.0,
        *,
        overshoot: float = 1.5,
    ) -> None:
        q0 = _as_config(PANDA_Q0 if q0 is None else q0, "q0")
        q_target = _as_config(PANDA_Q_MID if q_target is None else q_target, "q_target")
        dtype = torch.promote_types(q0.dtype, q_target.dtype)
        try:
            shape = torch.broadcast_shapes(q0.shape, q_target.shape)
        except RuntimeError as e:
            raise ShapeError(
                f"`q0` {tuple(q0.shape)} and `q_target` {tuple(q_target.shape)} "
                "do not broadcast"
            ) from e
        self.q0 = q0.to(dtype).expand(shape)
        self.q_target = q_target.to(dtype).expand(shape)
        self.duration = check_positive(duration, "duration")
        self.overshoot = check_positive(overshoot, "overshoot")

    @property
    def q_final(self) -> torch.Tensor:
        """End configuration ``q0 + a (q_target - q0)``: `(..., nq)`."""
        return self.q0 + self.overshoot * (self.q_target - self.q0)

    def phase(self, t) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
        """``s(t), s'(t), s''(t)`` for ``t`` of any shape (float or tensor)."""
        t = torch.as_tensor(t, dtype=self.q0.dtype, device=self.q0.device)
        T = self.duration
        # Clamping holds the end values; s' and s'' vanish there on their own.
        tau = (t / T).clamp(0.0, 1.0)
        s = tau**3 * (10.0 - 15.0 * tau + 6.0 * tau**2)
        ds = 30.0 * tau**2 * (1.0 - tau) ** 2 / T
        dds = 60.0 * tau * (1.0 - tau) * (1.0 - 2.0 * tau) / T**2
        return s, ds, dds

    def __call__(self, t) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
        """Reference at time ``t``.

        Args:
            t: a float or a tensor of shape `t_shape`.

        Returns:
            ``(q_d, qd_d, qdd_d)``, each `(*t_shape, *batch, nq)` where `batch`
            is the reference's batch shape (``q0`` and ``q_target`` broadcast).
        """
        s, ds, dds = self.phase(t)
        extra = (1,) * (self.q0.dim())
        s, ds, dds = (v.reshape(v.shape + extra) for v in (s, ds, dds))
        delta = self.overshoot * (self.q_target - self.q0)
        return self.q0 + s * delta, ds * delta, dds * delta
