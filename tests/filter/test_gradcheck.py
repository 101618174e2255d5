"""``torch.autograd.gradcheck`` through ``SafetyFilter`` with a real constraint
method (GP-P-HOCBF, a state-dependent ε) and a real ``DisturbanceGP``, at
states where the CBF row is active and the QP feasible."""

from __future__ import annotations

import pytest
import torch

import torchcbf as tc
from torchcbf.gp import DisturbanceGP

F64 = torch.float64
CENTER = torch.tensor([1.0, 0.0], dtype=F64)
RADIUS = 0.3


@pytest.fixture
def filt(toys):
    """A disc obstacle for a planar double integrator, a GP of δ(x) = 0.3 sin(v)
    from 40 noisy samples, GP-P-HOCBF with ε(ψ) = exp(−2ψ)."""
    g = torch.Generator().manual_seed(0)
    train_x = 2 * torch.rand(40, 4, generator=g, dtype=F64) - 1
    noise = 0.01 * (2 * torch.rand(40, 2, generator=g, dtype=F64) - 1)
    train_y = 0.3 * torch.sin(train_x[:, 2:]) + noise
    gp = DisturbanceGP(train_x, train_y, noise_bound=0.01, rkhs_bound=1.0)
    barrier = tc.Barrier(
        lambda x: ((x[..., :2] - CENTER) ** 2).sum(-1) - RADIUS**2, relative_degree=2
    )
    cbf = tc.GPPHOCBF(
        barrier,
        toys.DoubleIntegrator2D(),
        gp,
        alphas=(1.0, 2.0),
        eta_bar=0.05,
        epsilon=tc.ExpEpsilon(1.0, 2.0),
    )
    return tc.SafetyFilter([cbf], u_min=-5.0, u_max=5.0)


def _states():
    """Three states left of the disc moving towards it, nominals pushing on."""
    x = torch.tensor(
        [
            [0.2, 0.05, 0.8, 0.0],
            [0.3, -0.1, 0.6, 0.2],
            [0.25, 0.15, 0.7, -0.1],
        ],
        dtype=F64,
    )
    u_nom = torch.tensor([[1.0, 0.0], [0.5, 0.3], [0.8, -0.2]], dtype=F64)
    return x, u_nom


def test_row_active_and_feasible_at_the_test_states(filt):
    x, u_nom = _states()
    with torch.no_grad():
        u, info = filt(x, u_nom)
    assert info.feasible.all() and info.active[:, 0].all()
    # the command differs from the nominal and stays inside the box
    assert bool(((u - u_nom).norm(dim=-1) > 1e-3).all())
    assert bool((u.abs() < 5.0 - 1e-3).all())
    # the row holds with equality at the command
    gap = (info.A @ u.unsqueeze(-1)).squeeze(-1) - info.b
    assert bool((gap.abs() <= 1e-9 * (1 + info.b.abs())).all())


def test_gradcheck_filter_wrt_nominal_and_state(filt):
    x, u_nom = _states()
    x.requires_grad_(True)
    u_nom.requires_grad_(True)

    def command(x_, u_):
        u, info = filt(x_, u_)
        # the active set must not change under gradcheck's perturbations
        assert bool(info.active[:, 0].all()) and bool(info.feasible.all())
        return u

    assert torch.autograd.gradcheck(command, (x, u_nom), eps=1e-6, atol=1e-7)
