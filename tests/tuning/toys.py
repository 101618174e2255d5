"""A toy closed loop for the tuning tests: a planar double integrator that
tracks a straight reference through a disc obstacle, GP-P-HOCBF in the loop."""

from __future__ import annotations

import torch

from torchcbf import Barrier, SafetyFilter
from torchcbf.methods import GPPHOCBF
from torchcbf.systems import DoubleIntegrator

CENTER = torch.tensor([0.0, 0.0], dtype=torch.float64)
RADIUS = 0.3


class ZeroGP:
    """``μ ≡ 0`` (p = 2)."""

    def mean(self, x):
        return torch.zeros(*x.shape[:-1], 2, dtype=x.dtype)


def disc_barrier():
    return Barrier(
        lambda x: (x[..., :2] - CENTER).pow(2).sum(-1) - RADIUS**2,
        position_only=True,
    )


class ToyModel:
    """``p'' = u + δ̃``: PD on the reference ``p_d(t) = (−1 + 0.8 t, 0)``;
    ``δ̃`` a constant in the η̄ ball per element."""

    nq = 2

    def __init__(self, x0: torch.Tensor, delta: torch.Tensor) -> None:
        self.x0 = x0
        self.delta = delta

    def ref(self, t):
        p = torch.tensor([-1.0 + 0.8 * t, 0.0], dtype=torch.float64)
        v = torch.tensor([0.8, 0.0], dtype=torch.float64)
        return p, v

    def nominal(self, t, x):
        p, v = self.ref(t)
        return -4.0 * (x[:, :2] - p) - 4.0 * (x[:, 2:] - v)

    def acceleration(self, t, x, u):
        return u + self.delta

    def stage(self, t, x, u, info):
        p, _ = self.ref(t)
        h = (x[:, :2] - CENTER).pow(2).sum(-1) - RADIUS**2
        return {
            "tracking": (x[:, :2] - p).pow(2).mean(-1),
            "slack": info.slack,
            "unsafe": torch.relu(-h) / RADIUS**2,
            "h": h,
        }


def toy_filter(params, eta_bar: float, u_max: float = 20.0) -> SafetyFilter:
    cbf = GPPHOCBF(
        disc_barrier(),
        DoubleIntegrator(dim=2),
        ZeroGP(),
        tuple(params.alphas),
        eta_bar,
        params.epsilon,
        shrink_order=1,
    )
    return SafetyFilter(
        [cbf], u_min=-u_max, u_max=u_max, backend="exact", warn_infeasible=False
    )


def toy_batch(n: int = 4, eta_bar: float = 0.5, seed: int = 0):
    g = torch.Generator().manual_seed(seed)
    x0 = torch.zeros(n, 4, dtype=torch.float64)
    x0[:, 0] = -1.0
    x0[:, 1] = 0.02 + 0.05 * torch.rand(n, generator=g, dtype=torch.float64)
    x0[:, 2] = 0.8
    d = torch.randn(n, 2, generator=g, dtype=torch.float64)
    delta = eta_bar * d / d.norm(dim=-1, keepdim=True)
    return ToyModel(x0, delta)
