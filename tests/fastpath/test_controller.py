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


class _FakeLibrary:
    """Stands in for the AOTInductor runner of a controller (no export: minutes
    on the development host): ``run(args)`` gives the eager command and the
    library's flag, set when an input is not finite, as the compiled step does."""

    def __init__(self, ctrl):
        self.loader = self
        self.ctrl = ctrl
        self.calls = 0

    def run(self, args):
        self.calls += 1
        with torch.no_grad():
            u, _ = self.ctrl.eager_forward(*args)
        finite = all(bool(torch.isfinite(a).all()) for a in args)
        stats = torch.tensor([0.0 if finite else 1.0, 0.0, 0.0, 0.0, 0.0], dtype=F64)
        return [u, stats]


def _lean(n=4):
    from torchcbf.fastpath.exported import ExportedController

    ctrl = tc.Controller(_track, _filter())
    x, p, k = _states(n)
    library = _FakeLibrary(ctrl)
    lean = ExportedController(ctrl, [x.shape, p.shape, k.shape], library, info=False)
    return lean, library, ctrl, (x, p, k)


def test_lean_call_returns_the_command():
    lean, library, ctrl, (x, p, k) = _lean()
    u = lean(x, p, k)
    with torch.no_grad():
        u_ref, _ = ctrl(x, p, k)
    assert torch.equal(u, u_ref) and library.calls == 1
    # a non-contiguous input of the right shape is copied, not refused
    x_t = torch.stack([x[:, 0], x[:, 1]]).T
    assert not x_t.is_contiguous()
    assert torch.equal(lean(x_t, p, k), u_ref)
    # an input asking for grad passes under no_grad (nothing to differentiate)
    with torch.no_grad():
        assert torch.equal(lean(x.clone().requires_grad_(), p, k), u_ref)


def test_lean_call_keeps_every_check_that_protects():
    lean, library, ctrl, (x, p, k) = _lean()
    with pytest.raises(ShapeError, match="inputs\\[1\\]"):
        lean(x, p, k[:2])
    with pytest.raises(TypeError, match="float64"):
        lean(x, p.float(), k)
    with pytest.raises(TypeError, match="takes 3 tensors"):
        lean(x, p)
    with pytest.raises(ConfigurationError, match="requires grad"):
        lean(x.clone().requires_grad_(), p, k)
    assert library.calls == 0  # refused before the library ran
    with pytest.raises(NonFiniteError, match="x"):  # flagged: redone eagerly
        lean(x.clone().fill_(float("nan")), p, k)
    with torch.no_grad():
        ctrl.filter.u_max.add_(0.0)  # in place: the version moves, the library is stale
    with pytest.raises(ConfigurationError, match="u_max.*modified or replaced"):
        lean(x, p, k)


def test_lean_call_refuses_a_replaced_parameter():
    lean, _, ctrl, (x, p, k) = _lean()
    lean(x, p, k)
    ctrl.filter.u_min = ctrl.filter.u_min.clone()  # a buffer replaced, same values
    with pytest.raises(ConfigurationError, match="u_min"):
        lean(x, p, k)


@pytest.mark.slow
def test_exported_controller_loads_from_its_package(tmp_path):
    ctrl = tc.Controller(_track, _filter())
    x, p, k = _states(4)
    path = tmp_path / "controller.pt2"
    exported = ctrl.export(x, p, k, package_path=path)
    loaded = type(exported).load(path, ctrl)
    assert loaded.shapes == exported.shapes and not loaded.info
    assert torch.equal(loaded(x, p, k), exported(x, p, k))
    other = tc.Controller(_track, _filter())
    with torch.no_grad():
        other.filter.u_max.fill_(4.0)
    with pytest.raises(ConfigurationError, match="differs"):
        type(exported).load(path, other)
    with pytest.raises(ConfigurationError, match="controller, not a filter"):
        tc.fastpath.ExportedFilter.load(path, ctrl.filter)
