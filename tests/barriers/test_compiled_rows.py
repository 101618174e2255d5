"""``ConstraintMethod.compile()``: the torch.compile hot path equals the eager rows."""

from __future__ import annotations

import pytest
import torch
from barrier_toys import random_panda_states
from helpers import assert_close
from test_fast_chain import ETA, PandaGP, _barriers

import torchcbf.barriers as tb
from torchcbf.errors import ConfigurationError, NonFiniteError

robots = pytest.importorskip("torchcbf.robots")


@pytest.fixture(scope="module")
def panda():
    return robots.Panda()


def test_compiled_rows_equal_eager(panda):
    x = random_panda_states(panda, 8, seed=21)
    bars = _barriers(panda)
    eps = tb.BoundedExpEpsilon(1.0, 10.0, 0.1)
    methods = {
        "gp-p-hocbf s=1": tb.GPPHOCBF(
            bars["sphere"], panda, PandaGP(), (5.0, 10.0), ETA
        ),
        "gp-p-hocbf s=0": tb.GPPHOCBF(
            bars["sphere"], panda, PandaGP(), (5.0, 10.0), ETA, eps, 0
        ),
        "hocbf joint": tb.HOCBF(bars["joint"], panda, (5.0, 10.0)),
    }
    for name, m in methods.items():
        m.constraints(x[:1])  # validated, eager
        A0, b0, d0 = m.constraints(x)
        m.compile(dynamic=False)
        with torch.no_grad():
            A1, b1, d1 = m.constraints(x.clone())
        assert_close(A1, A0, "tight", msg=name)
        assert_close(b1, b0, "tight", rel=True, msg=name)
        for key in d0:
            assert_close(d1[key], d0[key], "tight", rel=True, msg=f"{name} {key}")
    # the checks still run around the compiled graph
    m = methods["gp-p-hocbf s=1"]
    bad = x.clone()
    bad[3, 2] = float("nan")
    with pytest.raises(NonFiniteError, match="`x`"):
        m.constraints(bad)

    class Growing(tb.Epsilon):
        def log_value(self, psi):
            return 30.0 * psi

        def log_derivative(self, psi):
            return torch.full_like(psi, 30.0)

    rising = tb.GPPHOCBF(bars["sphere"], panda, PandaGP(), (5.0, 10.0), 50.0, Growing())
    rising._checked = True  # skip the eager first call: the compiled graph meets ε
    rising.compile(dynamic=False)
    with pytest.raises(ConfigurationError, match="`epsilon`"):
        with torch.no_grad():
            rising.constraints(x.clone())


def test_compiled_filter_equals_eager(panda):
    from torchcbf.filter import SafetyFilter

    x = random_panda_states(panda, 4, seed=22)
    lim = panda.torque_limits
    u_nom = 0.5 * lim * torch.linspace(-1.0, 1.0, 7, dtype=torch.float64)
    u_nom = u_nom.expand(4, 7)

    def make():
        cbf = tb.GPPHOCBF(
            _barriers(panda)["sphere"], panda, PandaGP(), (5.0, 10.0), ETA
        )
        return SafetyFilter([cbf], u_min=-lim, u_max=lim)

    eager, comp = make(), make()
    assert comp.compile(dynamic=False) is comp
    for f in (eager, comp):
        f(x[:1], u_nom[:1])  # validated first calls (eager)
    with torch.no_grad():
        u0, i0 = eager(x.clone(), u_nom)
        u1, i1 = comp(x.clone(), u_nom)
    assert_close(u1, u0, "tight")
    assert torch.equal(i1.feasible, i0.feasible)
