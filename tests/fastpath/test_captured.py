"""What users' functions capture: networks they read (registered, so that
their parameters are the owner's and export() names them) and plain tensors
(baked into an exported library, whose calls refuse once one changes)."""

from __future__ import annotations

import functools
import types
import warnings

import pytest
import torch
from torch import nn

import torchcbf as tc
from torchcbf._captured import captured_modules
from torchcbf.errors import ConfigurationError
from torchcbf.fastpath import ExportedController, ExportedFilter
from torchcbf.systems import DoubleIntegrator

F64 = torch.float64
# A wall a barrier function reads as a global (the obstacle a user moves).
WALL = torch.tensor(1.0, dtype=F64)
GLOBAL_NET = nn.Linear(2, 1).double()


def _wall_filter():
    h = tc.Barrier(lambda x: WALL - x[..., 0], relative_degree=2)
    cbf = tc.HOCBF(h, DoubleIntegrator(), alphas=(1.0, 2.0))
    return tc.SafetyFilter([cbf], u_min=-5.0, u_max=5.0)


def _mlp(seed=0):
    torch.manual_seed(seed)
    return nn.Sequential(nn.Linear(3, 8), nn.Tanh(), nn.Linear(8, 1)).double()


class _Policy(nn.Module):
    def __init__(self):
        super().__init__()
        self.net = _mlp(1)

    def act(self, x, r):
        return self.net(torch.cat([x, r], -1))

    forward = act


def _states(n=6):
    g = torch.Generator().manual_seed(3)
    x = torch.stack(
        [0.9 * torch.rand(n, generator=g, dtype=F64), torch.randn(n, generator=g, dtype=F64)],
        -1,
    )  # fmt: skip
    return x, torch.rand(n, 1, generator=g, dtype=F64)


def test_captured_modules_follows_methods_closures_globals_and_partials():
    net, other = _mlp(0), _mlp(2)
    policy = _Policy()

    def helper(x):
        return other(x)

    def nominal(x):
        return net(x) + helper(x) + GLOBAL_NET(x[..., :2])

    found = captured_modules(nominal)
    assert sorted(map(id, found)) == sorted(map(id, [net, other, GLOBAL_NET]))
    assert captured_modules(policy.act) == [policy]
    assert captured_modules(functools.partial(helper)) == [other]
    assert captured_modules(net) == []  # a module is registered by assignment
    # several functions: each module once
    assert captured_modules(policy.act, nominal, policy.act)[0] is policy
    assert len(captured_modules(policy.act, nominal, policy.act)) == 4
    # an excluded module is skipped, a module holding it is not
    holder = nn.Sequential(net)
    assert captured_modules(lambda x: net(x), exclude=(net,)) == []
    assert captured_modules(lambda x: holder(x), exclude=(net,)) == [holder]
    # torchcbf's own constants are marked, and unmarked once gone
    from torchcbf._captured import _LIBRARY_TENSORS, is_library_tensor, library_tensor

    mine = library_tensor(torch.zeros(()))
    assert is_library_tensor(mine) and not is_library_tensor(torch.zeros(()))
    key = id(mine)
    del mine
    assert key not in _LIBRARY_TENSORS
    # library functions are not searched
    assert captured_modules(torch.nn.functional.relu) == []


def test_barrier_and_controller_own_the_networks_their_functions_read():
    net = _mlp(0)
    barrier = tc.Barrier(lambda x: net(torch.cat([x, x[..., :1]], -1))[..., 0])
    assert {id(p) for p in barrier.parameters()} == {id(p) for p in net.parameters()}
    policy = _Policy()
    ctrl = tc.Controller(policy.act, _wall_filter())
    names = {n for n, _ in ctrl.named_parameters()}
    assert "captured.0.net.0.weight" in names
    # a class-K function of a learnable gain held by a module
    gain = nn.Module()
    gain.log_k = nn.Parameter(torch.tensor(0.5, dtype=F64))
    alpha = tc.ClassK.from_functions(
        lambda s: gain.log_k.exp() * s, lambda s: s / gain.log_k.exp()
    )
    assert [p is gain.log_k for p in alpha.parameters()] == [True]
    # a nominal module is registered once, as `nominal`
    ctrl = tc.Controller(policy, _wall_filter())
    assert not hasattr(ctrl, "captured")
    assert "nominal.net.0.weight" in {n for n, _ in ctrl.named_parameters()}


def test_exported_filter_refuses_a_captured_tensor_changed_in_place(tmp_path):
    filt = _wall_filter()
    # B = 2: a library of one state is compiled in a child interpreter (the
    # stack), which only makes this test slower
    x = torch.tensor([[0.5, 1.0], [0.2, 0.0]], dtype=F64)
    u = torch.tensor([[3.0], [0.0]], dtype=F64)
    path = tmp_path / "wall.pt2"
    exported = filt.export(x, u, package_path=path)
    assert exported(x, u)[0][0, 0].item() == pytest.approx(-2.0, abs=1e-12)
    # a reloaded library cannot watch the wall: it says so
    # the wall alone: torchcbf's own constants (the one-row QP's) are not
    # counted as captured
    with pytest.warns(UserWarning, match=r"bakes in 1 tensor\(s\) .*WALL"):
        loaded = ExportedFilter.load(path, filt)
    assert loaded(x, u)[0][0, 0].item() == pytest.approx(-2.0, abs=1e-12)
    try:
        WALL.fill_(0.7)
        with torch.no_grad():
            moved = filt(x, u)[0][0, 0].item()  # the eager filter reads the new wall
        assert moved == pytest.approx(-2.6, abs=1e-12)
        with pytest.raises(ConfigurationError, match="captured by a function"):
            exported(x, u)
        with pytest.raises(ConfigurationError, match="WALL"):
            exported(x, u)  # every call, not only the first
    finally:
        WALL.fill_(1.0)


@pytest.mark.parametrize(
    "form", ["method", pytest.param("closure", marks=pytest.mark.slow)]
)  # one export each (~30 s); the closure takes the same registration path
def test_exported_controller_with_a_network_nominal(form, tmp_path):
    policy = _Policy()
    net = policy.net
    nominal = (
        policy.act if form == "method" else (lambda x, r: net(torch.cat([x, r], -1)))
    )
    ctrl = tc.Controller(nominal, _wall_filter())
    x, r = _states()
    path = tmp_path / "policy.pt2"
    exported = ctrl.export(x, r, info=False, package_path=path)
    with warnings.catch_warnings(record=True) as seen:
        warnings.simplefilter("always")
        ExportedController.load(path, ctrl)
    # the network is the controller's (watched), only the filter's wall baked
    notes = [str(w.message) for w in seen if "captured" in str(w.message)]
    assert len(notes) == 1 and "bakes in 1 tensor(s)" in notes[0] and "WALL" in notes[0]
    with torch.no_grad():
        assert torch.allclose(exported(x, r), ctrl(x, r)[0], rtol=0, atol=1e-10)
        net[0].weight.add_(0.25)  # an optimiser's step
    with pytest.raises(ConfigurationError, match="weight"):
        exported(x, r)


def test_export_names_a_network_it_cannot_reach():
    box = types.SimpleNamespace(net=_mlp(0))  # reached through a plain object
    ctrl = tc.Controller(lambda x, r: box.net(torch.cat([x, r], -1)), _wall_filter())
    x, r = _states()
    with pytest.raises(ConfigurationError, match="nn.Module"):
        ctrl.export(x, r, info=False)
