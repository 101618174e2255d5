"""Toy systems, stub GPs and the Panda set-up shared by the tests of the
barriers, methods, fast path and filter.

Tests take this module through the ``toys`` fixture (tests/conftest.py), not
by importing it."""

from __future__ import annotations

import torch

import torchcbf.barriers as tb
from torchcbf.systems import ControlAffineSystem

# the Panda's sphere obstacle (centre, radius) and the η̄ of its GP methods
PANDA_CENTER, PANDA_RADIUS, PANDA_ETA = (0.295, 0.038, 0.458), 0.02, 3.56


class Integrator1D(ControlAffineSystem):
    """Chain of ``order`` integrators ``x = [p, p', ...]``; u and δ enter the last
    state. ``g`` and ``D`` are float32 on purpose (the chain casts them)."""

    def __init__(self, order: int = 2) -> None:
        super().__init__(order, 1, 1)
        self.order = order

    def f(self, x):
        return torch.cat([x[..., 1:], torch.zeros_like(x[..., :1])], -1)

    def _last(self, x):
        e = torch.zeros(self.order, 1)
        e[-1, 0] = 1.0
        return e.expand(*x.shape[:-1], self.order, 1)

    def g(self, x):
        return self._last(x)

    def D(self, x):
        return self._last(x)


class DoubleIntegrator2D(ControlAffineSystem):
    """``x = [p (2), v (2)]``, ``u`` = acceleration, ``D = [0; I]``."""

    def __init__(self) -> None:
        super().__init__(4, 2, 2)

    def f(self, x):
        return torch.cat([x[..., 2:], torch.zeros_like(x[..., 2:])], -1)

    def g(self, x):
        gx = torch.zeros(4, 2, dtype=x.dtype, device=x.device)
        gx[2:] = torch.eye(2, dtype=x.dtype)
        return gx.expand(*x.shape[:-1], 4, 2)

    D = g


class StubGP:
    """``μ(x) = 0.3 sin(x_0) + 0.2 x_1`` (p = 1), a known smooth mean."""

    def mean(self, x):
        return (0.3 * torch.sin(x[..., 0]) + 0.2 * x[..., 1]).unsqueeze(-1)


def stub_mean(x):
    return 0.3 * torch.sin(x[..., 0]) + 0.2 * x[..., 1]


def random_panda_states(panda, n: int, seed: int) -> torch.Tensor:
    """`(n, 14)` Panda states: q inside the middle 80 % of each joint range,
    q' ~ N(0, 0.5²)."""
    g = torch.Generator().manual_seed(seed)
    lo, hi = panda.q_min, panda.q_max
    q = lo + (hi - lo) * (
        0.1 + 0.8 * torch.rand(n, 7, generator=g, dtype=torch.float64)
    )
    qd = 0.5 * torch.randn(n, 7, generator=g, dtype=torch.float64)
    return torch.cat([q, qd], -1)


class PandaGP:
    """A smooth stub GP mean for the Panda (p = 7)."""

    def mean(self, x):
        return 0.2 * torch.tanh(x[..., 7:]) + 0.1 * torch.sin(x[..., :7])


def panda_barriers(panda):
    """The Panda's two barriers: a sphere obstacle (analytic chain) and a
    joint limit."""
    return {
        "sphere": tb.SphereBarrier(panda, PANDA_CENTER, PANDA_RADIUS),
        "joint": tb.JointLimitBarrier(3, float(panda.q_max[3]) - 0.1),
    }
