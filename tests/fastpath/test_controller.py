"""tc.Controller: a nominal and a filter as one module, exported as one library."""

from __future__ import annotations

import pytest
import torch

import torchcbf as tc
from torchcbf.errors import ConfigurationError, NonFiniteError, ShapeError
from torchcbf.systems import DoubleIntegrator

F64 = torch.float64


def _filter():
    h = tc.Barrier(lambda x: 1.0 - x[..., 0], relative_degree=2)
    gp = _ConstantMean(0.3)
    cbf = tc.GPPHOCBF(
        h, DoubleIntegrator(), gp, alphas=(1.0, 2.0), eta_bar=0.5,
        epsilon=tc.BoundedExpEpsilon(1.0, 5.0, 0.1),
    )  # fmt: skip
    return tc.SafetyFilter([cbf], u_min=-5.0, u_max=5.0, warn_infeasible=False)


class _ConstantMean:
    def __init__(self, value):
        self.value = value

    def mean(self, x):
        return torch.full((*x.shape[:-1], 1), self.value, dtype=x.dtype)


def _track(x, p_ref, gain):
    return gain * (p_ref - x[..., :1]) - 2.0 * x[..., 1:]


def _states(n=16, seed=0):
    g = torch.Generator().manual_seed(seed)
    x = torch.stack(
        [
            0.9 * torch.rand(n, generator=g, dtype=F64),
            torch.randn(n, generator=g, dtype=F64),
        ],
        -1,
    )
    return x, torch.full((n, 1), 2.0, dtype=F64), torch.full((n, 1), 4.0, dtype=F64)


def test_controller_is_the_filter_applied_to_the_nominal():
    filt = _filter()
    ctrl = tc.Controller(_track, filt)
    x, p, k = _states()
    u, info = ctrl(x, p, k)
    u_ref, info_ref = filt(x, _track(x, p, k))
    assert torch.equal(u, u_ref) and torch.equal(info.feasible, info_ref.feasible)
    assert bool(info.active.any())  # the barrier cuts some commands


def test_gradient_reaches_the_nominal_module():
    mlp = torch.nn.Linear(3, 1).double()
    ctrl = tc.Controller(lambda x, p: mlp(torch.cat([x, p], -1)), _filter())
    x, p, _ = _states()
    u, _ = ctrl(x, p)
    u.sum().backward()
    assert mlp.weight.grad is not None and bool(torch.isfinite(mlp.weight.grad).all())


def test_bad_arguments():
    with pytest.raises(ConfigurationError, match="nominal"):
        tc.Controller(3.0, _filter())
    with pytest.raises(ConfigurationError, match="filter"):
        tc.Controller(_track, object())
    x, p, k = _states()
    with pytest.raises(NonFiniteError, match="x"):
        tc.Controller(_track, _filter())(x.clone().fill_(float("nan")), p, k)


@pytest.mark.slow
def test_exported_controller_equals_eager():
    ctrl = tc.Controller(_track, _filter())
    x, p, k = _states(8)
    exported = ctrl.export(x, p, k, info=True)
    x2, p2, k2 = _states(8, seed=1)
    with torch.no_grad():
        u_ref, info_ref = ctrl(x2, p2, k2)
    u, info = exported(x2, p2, k2)
    assert info.path == "exported"
    assert (u - u_ref).abs().max().item() <= 1e-10
    assert torch.equal(info.feasible, info_ref.feasible)
    # the checks: shapes, count, NaN (redone eagerly, which raises), stale parameters
    with pytest.raises(ShapeError, match="inputs\\[0\\]"):
        exported(x2, p2[:4], k2)
    with pytest.raises(TypeError, match="takes 3 tensors"):
        exported(x2, p2)
    with pytest.raises(NonFiniteError, match="x"):
        exported(x2.clone().fill_(float("nan")), p2, k2)
    with torch.no_grad():
        ctrl.filter.u_max.fill_(4.0)
    with pytest.raises(ConfigurationError, match="modified or replaced"):
        exported(x2, p2, k2)
