"""The differentiable rollout: gradcheck, finite differences, a toy tuning."""

from __future__ import annotations

import pytest
import torch
from torch import nn
from torch.func import functional_call

from torchcbf.errors import ConfigurationError, ShapeError
from torchcbf.experiments.config import FrankaScenario
from torchcbf.robots import Panda
from torchcbf.tuning import LossWeights, TunedParameters, simulate
from torchcbf.tuning.rollout import PandaScenarios, PandaTuningModel
from tuning.toys import toy_batch, toy_filter

ETA = 0.5


class _Rollout(nn.Module):
    """The rollout loss as a module of the parameters (for functional_call)."""

    def __init__(self, params, model, filt, x0, steps, dt, weights=None):
        super().__init__()
        self.params = params
        self.model, self.filt, self.x0 = model, filt, x0
        self.steps, self.dt, self.weights = steps, dt, weights

    def forward(self):
        r = simulate(
            self.model,
            self.filt,
            self.x0,
            dt=self.dt,
            steps=self.steps,
            alphas=self.params.alphas,
            weights=self.weights,
        )
        return r.loss


def _as_function(mod: _Rollout, names):
    def f(*tensors):
        return functional_call(mod, dict(zip(names, tensors, strict=True)), ())

    return f


def _toy(kind="bounded-exp", steps=40):
    params = TunedParameters(kind, gains=(2.0, 4.0))
    model = toy_batch(3, ETA)
    filt = toy_filter(params, ETA)
    return params, model, filt, _Rollout(params, model, filt, model.x0, steps, 0.05)


def test_toy_rollout_gradcheck_wrt_epsilon_and_gains():
    # starts close enough that the barrier row is active for part of the run:
    # a zero gradient would pass gradcheck trivially, so it is asserted nonzero
    params, model, filt, mod = _toy(steps=30)
    names = [f"params.{n}" for n, _ in params.named_parameters()]
    values = [p.detach().clone().requires_grad_(True) for p in params.parameters()]
    f = _as_function(mod, names)
    grads = torch.autograd.grad(f(*values), values)
    assert any(float(g.abs().max()) > 1e-6 for g in grads)
    assert torch.autograd.gradcheck(f, values, eps=1e-6, atol=1e-7, rtol=1e-4)


def test_panda_rollout_gradcheck_short_horizon():
    """Three 10 ms steps of the Panda with the obstacle next to the TCP."""
    panda = Panda(validate_inputs=False)
    cfg = FrankaScenario()
    q0 = torch.tensor(cfg.q0, dtype=torch.float64).expand(2, 7).clone()
    ee = panda.ee_position(q0)
    # obstacle 0.05 m from the TCP: the row is active at the start
    center = ee + torch.tensor(
        [[0.05, 0.0, 0.0], [0.0, 0.05, 0.0]], dtype=torch.float64
    )

    class GP:
        def mean(self, x):
            return 0.1 * torch.sin(x[..., 7:] + x[..., :7])

    gp = GP()
    sc = PandaScenarios(
        center,
        q0,
        torch.tensor([0.2, 0.2], dtype=torch.float64),
        torch.zeros(2, dtype=torch.int64),
        torch.tensor([2.0, 2.0], dtype=torch.float64),
        torch.tensor([1, 2]),
        torch.nn.functional.normalize(torch.ones(2, 7, dtype=torch.float64), dim=-1),
        torch.tensor([0.5, 1.0], dtype=torch.float64),
    )
    params = TunedParameters("bounded-exp")
    model = PandaTuningModel(panda, cfg, sc, [(gp, 2.0)])
    filt = params.safety_filter(
        panda, center, 0.02, model.gp, sc.eta_bar, panda.torque_limits
    )
    mod = _Rollout(params, model, filt, model.x0(), 3, 0.01)
    names = [f"params.{n}" for n, _ in params.named_parameters()]
    values = [p.detach().clone().requires_grad_(True) for p in params.parameters()]
    f = _as_function(mod, names)
    grads = torch.autograd.grad(f(*values), values)
    assert all(float(g.abs().max()) > 0 for g in grads), grads
    assert torch.autograd.gradcheck(f, values, eps=1e-6, atol=1e-8, rtol=1e-4)


def test_full_loss_finite_differences_sigmoid_epsilon():
    """The whole loss (tracking + slack + unsafe + gain cap, gains above the
    cap so that term is live) against central differences along a random
    direction in all parameters of the sigmoid ε and the gains."""
    params, model, filt, mod = _toy("sigmoid", steps=40)
    mod.weights = LossWeights(k_max=3.0)
    loss = mod()
    loss.backward()
    g = torch.Generator().manual_seed(1)
    dirs = [
        torch.randn(p.shape, generator=g, dtype=torch.float64)
        for p in params.parameters()
    ]
    analytic = sum(
        float((p.grad * d).sum())
        for p, d in zip(params.parameters(), dirs, strict=True)
    )
    h = 1e-6
    with torch.no_grad():
        vals = []
        for sign in (1.0, -1.0):
            for p, d in zip(params.parameters(), dirs, strict=True):
                p.add_(sign * h * d)
            vals.append(float(mod()))
            for p, d in zip(params.parameters(), dirs, strict=True):
                p.sub_(sign * h * d)
    numeric = (vals[0] - vals[1]) / (2 * h)
    assert abs(analytic) > 1e-6
    assert abs(numeric - analytic) <= 1e-5 * max(1.0, abs(analytic))


def test_truncated_backprop_equals_full_for_one_window():
    params, model, filt, mod = _toy(steps=20)
    mod().backward()
    full = [p.grad.clone() for p in params.parameters()]
    params.zero_grad()
    r = simulate(
        model,
        filt,
        model.x0,
        dt=0.05,
        steps=20,
        alphas=params.alphas,
        tbptt=20,
        backward=True,
    )
    for a, b in zip(full, (p.grad for p in params.parameters()), strict=True):
        torch.testing.assert_close(a, b, rtol=1e-10, atol=1e-14)
    assert isinstance(r.loss, float)


def test_toy_tuning_lowers_the_objective_and_stays_safe():
    params, model, filt, _ = _toy("sigmoid", steps=60)
    opt = torch.optim.Adam(params.parameters(), lr=0.1)
    losses, results = [], []
    for _ in range(12):
        opt.zero_grad()
        r = simulate(
            model,
            filt,
            model.x0,
            dt=0.05,
            steps=60,
            alphas=params.alphas,
            tbptt=10,
            backward=True,
        )
        losses.append(r.loss)
        results.append(r)
        opt.step()
    final = simulate(model, filt, model.x0, dt=0.05, steps=60, alphas=params.alphas)
    assert float(final.loss) < 0.8 * losses[0]
    assert float(final.min_h.min()) >= 0.0  # safe in the sampled rollout
    assert int(final.infeasible_steps.sum()) == 0
    # ε stays a valid design for every value Adam reached
    psi = torch.linspace(-1, 2, 301, dtype=torch.float64)
    with torch.no_grad():
        v = params.epsilon.value(psi)
        assert bool((v > 0).all()) and bool((v[1:] <= v[:-1] + 1e-15).all())


def test_simulate_rejects_bad_arguments():
    params, model, filt, _ = _toy()
    with pytest.raises(ConfigurationError, match="steps"):
        simulate(model, filt, model.x0, dt=0.05, steps=0)
    with pytest.raises(ConfigurationError, match="dt"):
        simulate(model, filt, model.x0, dt=0.0, steps=3)
    with pytest.raises(ConfigurationError, match="tbptt"):
        simulate(model, filt, model.x0, dt=0.05, steps=3, tbptt=2)
    with pytest.raises(ShapeError, match="x0"):
        simulate(model, filt, model.x0[:, :3], dt=0.05, steps=3)
