"""Nominal computed-torque PD controller with optional disturbance compensation.

    u = M(q) (q''_d - K_p (q - q_d) - K_d (q' - q'_d) - δ̂(x)) + C(q, q') q' + G(q)

With the true dynamics ``M q'' + C q' + G = u + τ_ext`` and the disturbance
``δ = M^{-1} τ_ext`` (``D = [0; I]``), the closed-loop tracking error obeys
``e'' + K_d e' + K_p e = δ - δ̂``: exact tracking when ``δ̂ = δ``.

The paper prints the nominal law as ``30(q - q_d) + 15(q' - q'_d)``; taken as a
torque that is positive feedback (it diverges within 0.2 s on the Panda). We
read it as a stable PD on the tracking error, ``K_p = 30``, ``K_d = 15``, acting
at acceleration level through the known model (computed torque).
"""

from __future__ import annotations

from collections.abc import Callable

import torch
from torch import nn

from torchcbf._validation import check_last_dim
from torchcbf.errors import ConfigurationError, ShapeError
from torchcbf.systems.protocols import SecondOrderSystem

__all__ = ["ComputedTorquePD"]


def _gain(value, name: str) -> torch.Tensor:
    g = torch.as_tensor(value, dtype=torch.float64)
    if g.dim() > 1 or not bool(torch.isfinite(g).all()) or not bool((g > 0).all()):
        raise ConfigurationError(
            f"expected `{name}` to be a positive float or a (nq,) tensor of "
            f"positive gains, got {value!r}"
        )
    return g


class ComputedTorquePD(nn.Module):
    """Computed-torque PD tracking of a joint reference, batched over states.

    Args:
        robot: provides ``mass_matrix(q)`` `(..., nq, nq)`, ``bias(q, qd)``
            `(..., nq)` (``C q' + G``) and ``nq``, e.g. :class:`torchcbf.robots.Panda`.
        reference: ``reference(t) -> (q_d, qd_d, qdd_d)``, each broadcastable to
            `(N, nq)` (e.g. :class:`QuinticReference`).
        kp, kd: positive gains, floats or `(nq,)` tensors.
        disturbance_model: acceleration-level disturbance estimate ``δ̂(x)``
            `(..., nq)`: an object with a ``mean(x)`` method (e.g.
            :class:`torchcbf.DisturbanceGP`) or a callable ``x -> δ̂``. ``None``:
            no compensation.

    Raises:
        ConfigurationError: non-positive or non-finite gains.

    Example:
        A unit pendulum ``q'' + 9.81 sin q = u`` held at ``q_d = 0``:
        ``u = M (-k_p q - k_d q') + 9.81 sin q``.

        >>> import torch
        >>> from torchcbf.sim import ComputedTorquePD
        >>> class Pendulum:
        ...     nq = 1
        ...     def mass_matrix(self, q):
        ...         return torch.ones(*q.shape, 1, dtype=q.dtype)
        ...     def bias(self, q, qd):
        ...         return 9.81 * torch.sin(q)
        >>> def hold(t):  # (q_d, q'_d, q''_d)
        ...     return torch.zeros(1), torch.zeros(1), torch.zeros(1)
        >>> ctrl = ComputedTorquePD(Pendulum(), hold, kp=4.0, kd=2.0)
        >>> x = torch.tensor([[0.0, 0.0], [0.5, 0.0], [0.0, 1.0]], dtype=torch.float64)
        >>> ctrl(0.0, x).round(decimals=4).tolist()  # (N, nq) torques
        [[0.0], [2.7032], [-2.0]]
    """

    def __init__(
        self,
        robot,
        reference: Callable,
        *,
        kp: float | torch.Tensor = 30.0,
        kd: float | torch.Tensor = 15.0,
        disturbance_model=None,
    ) -> None:
        super().__init__()
        self.robot = robot
        self.reference = reference
        self.nq = int(robot.nq)
        # buffers: a controller or an export sees the gains (and their changes)
        self.register_buffer("kp", _gain(kp, "kp"))
        self.register_buffer("kd", _gain(kd, "kd"))
        for name, g in (("kp", self.kp), ("kd", self.kd)):
            if g.dim() == 1 and g.shape[0] != self.nq:
                raise ConfigurationError(
                    f"expected `{name}` of shape ({self.nq},), got {tuple(g.shape)}"
                )
        if disturbance_model is not None and hasattr(disturbance_model, "mean"):
            self._delta_hat = disturbance_model.mean
        elif disturbance_model is None or callable(disturbance_model):
            self._delta_hat = disturbance_model
        else:
            raise ConfigurationError(
                "expected `disturbance_model` to have a mean(x) method or be "
                f"callable, got {type(disturbance_model).__name__}"
            )
        self.disturbance_model = disturbance_model
        # One pass for M and C q' + G where the robot offers it: the shared pass
        # of Panda.second_order_terms (a safety filter on the same x reuses it),
        # else Panda.rigid_body's fused M and bias.
        is_second_order = isinstance(robot, SecondOrderSystem)
        self._terms = robot.second_order_terms if is_second_order else None
        self._fused = getattr(robot, "mass_matrix_and_bias", None) or getattr(
            getattr(robot, "rigid_body", None), "mass_matrix_and_bias", None
        )

    def _mass_matrix_and_bias(self, x) -> tuple[torch.Tensor, torch.Tensor]:
        if self._terms is not None:
            t = self._terms(x, validate=False)  # NaN stays in its own row
            return t.mass_matrix, t.bias
        q, qd = x[..., : self.nq], x[..., self.nq :]
        if self._fused is not None:
            return self._fused(q, qd)
        return self.robot.mass_matrix(q), self.robot.bias(q, qd)

    def acceleration(self, t, x: torch.Tensor) -> torch.Tensor:
        """Commanded acceleration ``q''_d - K_p e - K_d e' - δ̂(x)``: `(..., nq)`."""
        return self.acceleration_to(x, *self.reference(t))

    def acceleration_to(self, x, q_d, qd_d, qdd_d) -> torch.Tensor:
        """:meth:`acceleration` for a reference given as tensors."""
        check_last_dim(x, 2 * self.nq, "x")
        q, qd = x[..., : self.nq], x[..., self.nq :]
        kp, kd = self.kp.to(x), self.kd.to(x)
        a = qdd_d.to(x) - kp * (q - q_d.to(x)) - kd * (qd - qd_d.to(x))
        if self._delta_hat is not None:
            delta = self._delta_hat(x)
            if delta.shape[-1] != self.nq:
                raise ShapeError(
                    f"expected the disturbance model's output of shape (..., "
                    f"{self.nq}), got {tuple(delta.shape)}"
                )
            a = a - delta.to(x)
        return a

    def torque(self, x, q_d, qd_d, qdd_d) -> torch.Tensor:
        """The torque toward a reference given as tensors ``(q_d, q'_d, q''_d)``
        (each broadcastable to `(..., nq)`): a pure function of its inputs,
        which a :class:`~torchcbf.Controller` compiles with the filter."""
        a = self.acceleration_to(x, q_d, qd_d, qdd_d)
        M, bias = self._mass_matrix_and_bias(x)
        return (M.to(x) @ a.unsqueeze(-1)).squeeze(-1) + bias.to(x)

    def forward(self, t, x: torch.Tensor) -> torch.Tensor:
        """Torque ``u = M(q) a + C q' + G`` for states ``x`` `(..., 2 nq)`.

        Args:
            t: time (float), passed to the reference.
            x: states `(..., 2 nq)`.

        Returns:
            `(..., nq)` joint torques.
        """
        return self.torque(x, *self.reference(t))
