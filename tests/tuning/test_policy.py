"""The policy trained through the filter: its command is the filter's answer to
the MLP's nominal, the gradient reaches the MLP through the QP, training lowers
the imitation loss, non-finite inputs are refused."""

from __future__ import annotations

import pytest
import torch

import torchcbf as tc
from torchcbf.errors import NonFiniteError
from torchcbf.tuning import (
    FilteredPolicy,
    NominalMLP,
    PandaTuningModel,
    TunedParameters,
    collect_imitation_data,
    draw_scenarios,
    imitation_filter,
    train_policy,
)

F64 = torch.float64


class ZeroGP:
    """``μ ≡ 0`` on the Panda's 7 disturbed rows."""

    def mean(self, x):
        return torch.zeros(*x.shape[:-1], 7, dtype=x.dtype)


class Row(torch.nn.Module):
    """One fixed row ``a·u ≥ b`` (whatever ``x``)."""

    def __init__(self, a, b):
        super().__init__()
        self.a = torch.as_tensor(a, dtype=F64)
        self.b = float(b)

    def constraints(self, x):
        A = self.a.expand(*x.shape[:-1], 1, 7)
        return A, torch.full((*x.shape[:-1], 1), self.b, dtype=x.dtype), {}


@pytest.fixture(scope="module")
def panda():
    from torchcbf.robots import Panda

    return Panda(validate_inputs=False)


@pytest.fixture(scope="module")
def problem(panda):
    """Two scenarios of the Franka experiment, the bounded-ε GP-P-HOCBF with a
    zero GP, and 40 rollout steps of the expert through it."""
    from torchcbf.experiments.config import FrankaScenario
    from torchcbf.experiments.randomisation import Randomisation

    scenario = FrankaScenario()
    gps = [(ZeroGP(), 0.5)]
    sc = draw_scenarios(
        2, scenario, Randomisation(), gps, seed=5, mode_fractions=(1, 0, 0)
    )
    model = PandaTuningModel(panda, scenario, sc, gps)
    params = TunedParameters("bounded-exp").requires_grad_(False)
    limits = panda.torque_limits
    r = scenario.obstacle_radius
    filt = params.safety_filter(panda, sc.center, r, model.gp, sc.eta_bar, limits)
    # 50 ms steps to 2 s, every 4th kept: the arm reaches the obstacle, so some
    # rows bind
    data = collect_imitation_data(model, filt, dt=0.05, steps=40, stride=4)
    return params, gps, data, r, limits


def _states(n, seed=0):
    g = torch.Generator().manual_seed(seed)
    return torch.randn(n, 14, generator=g, dtype=F64), torch.randn(
        n, 21, generator=g, dtype=F64
    )


def test_command_is_the_filter_applied_to_the_mlp_nominal(panda, problem):
    params, gps, data, r, limits = problem
    mlp = NominalMLP(limits, hidden=(16, 16), seed=1)
    mlp.fit_normalisation(data.x, data.ref, data.u_expert)
    for cache in (False, True):  # the cached rows answer exactly as the filter
        filt = imitation_filter(params, panda, r, data, gps, limits, cache=cache)
        u, info = FilteredPolicy(mlp, filt)(data.x, data.ref)
        plain = imitation_filter(params, panda, r, data, gps, limits, cache=False)
        u_ref, info_ref = plain(data.x, mlp(data.x, data.ref))
        torch.testing.assert_close(u, u_ref, rtol=0, atol=1e-12)
        assert torch.equal(info.feasible, info_ref.feasible)
    # the rollout reached the obstacle: the filter changed some commands
    assert bool((data.u_expert - data.u_nominal).abs().amax(-1).gt(1e-6).any())


def test_gradient_reaches_the_mlp_through_an_active_row():
    a = torch.tensor([1.0, 1.0, 0, 0, 0, 0, 0], dtype=F64)
    filt = tc.SafetyFilter([Row(a, 120.0)], u_min=-87.0, u_max=87.0, backend="exact")
    mlp = NominalMLP(torch.full((7,), 87.0), hidden=(8,), seed=0)
    policy = FilteredPolicy(mlp, filt)
    x, ref = _states(4)
    u, info = policy(x, ref)
    assert bool(info.active.all())  # u_nom is O(87): a·u >= 120 binds
    torch.testing.assert_close(u @ a, torch.full((4,), 120.0, dtype=F64))
    # along the row the QP holds a·u = b: no gradient reaches the weights
    (u @ a).sum().backward()
    g_normal = torch.cat([p.grad.flatten() for p in mlp.parameters()])
    assert g_normal.abs().max() < 1e-9
    # across it the gradient goes through the projection, finite and nonzero
    mlp.zero_grad()
    u, _ = policy(x, ref)
    (u[:, 0] - u[:, 1] + u[:, 2]).sum().backward()
    grads = [p.grad for p in mlp.parameters()]
    assert all(bool(torch.isfinite(g).all()) for g in grads)
    assert sum(float(g.abs().sum()) for g in grads) > 1e-3


def test_training_lowers_the_imitation_loss(panda, problem):
    params, gps, data, r, limits = problem
    mlp = NominalMLP(limits, hidden=(16, 16), seed=0)
    mlp.fit_normalisation(data.x, data.ref, data.u_expert)
    policy = FilteredPolicy(mlp, imitation_filter(params, panda, r, data, gps, limits))
    losses = train_policy(policy, data, iterations=30, lr=1e-2, seed=0, progress=False)
    assert all(torch.isfinite(torch.tensor(losses)))
    assert losses[-1] < 0.5 * losses[0]
    again = NominalMLP(limits, hidden=(16, 16), seed=0)
    again.fit_normalisation(data.x, data.ref, data.u_expert)
    rerun = FilteredPolicy(again, imitation_filter(params, panda, r, data, gps, limits))
    assert train_policy(rerun, data, iterations=30, lr=1e-2, progress=False) == losses


def test_non_finite_input_is_refused():
    filt = tc.SafetyFilter(
        [Row(torch.eye(7, dtype=F64)[0], 0.0)], u_min=-87.0, u_max=87.0
    )
    policy = FilteredPolicy(NominalMLP(torch.full((7,), 87.0), hidden=(8,)), filt)
    x, ref = _states(3)
    x[1, 4] = float("nan")
    with pytest.raises(NonFiniteError, match="`x`"):
        policy(x, ref)
    x, ref = _states(3)
    ref[2, 0] = float("inf")
    with pytest.raises(NonFiniteError, match="`ref`"):
        policy(x, ref)
