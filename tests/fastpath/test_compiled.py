"""``ConstraintMethod.compile()``: the torch.compile hot path equals the eager rows.

The Panda compiles build C++ for several graphs (minutes from a cold inductor
cache on a slow machine): they run under ``-m slow``; the default run's compile
test is ``test_exported.py::test_compiled_autograd_chain_equals_eager``."""

from __future__ import annotations

import pytest
import torch

import torchcbf.barriers as tb
import torchcbf.methods as tm
from torchcbf import robots
from torchcbf.errors import ConfigurationError, NonFiniteError


@pytest.fixture(scope="module")
def panda():
    return robots.Panda()


@pytest.mark.slow
def test_compiled_rows_equal_eager(panda, assert_close, toys):
    x = toys.random_panda_states(panda, 8, seed=21)
    bars = toys.panda_barriers(panda)
    eps = tb.BoundedExpEpsilon(1.0, 10.0, 0.1)
    methods = {
        "gp-p-hocbf s=1": tm.GPPHOCBF(
            bars["sphere"], panda, toys.PandaGP(), (5.0, 10.0), toys.PANDA_ETA
        ),
        "gp-p-hocbf s=0": tm.GPPHOCBF(
            bars["sphere"], panda, toys.PandaGP(), (5.0, 10.0), toys.PANDA_ETA, eps, 0
        ),
        "hocbf joint": tm.HOCBF(bars["joint"], panda, (5.0, 10.0)),
    }
    for name, m in methods.items():
        m.constraints(x[:1])  # validated, eager
        A0, b0, d0, _ = m.constraints(x)
        # the plain Python wrapper here (quicker to build); the filter test
        # below takes the default C++ wrapper
        m.compile(dynamic=False, options={"cpp_wrapper": False})
        with torch.no_grad():
            A1, b1, d1, _ = m.constraints(x.clone())
        assert_close(A1, A0, "tight", msg=name)
        assert_close(b1, b0, "tight", rel=True, msg=name)
        for key in d0._fields:
            a1, a0 = getattr(d1, key), getattr(d0, key)
            assert_close(a1, a0, "tight", rel=True, msg=f"{name} {key}")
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

    rising = tm.GPPHOCBF(
        bars["sphere"], panda, toys.PandaGP(), (5.0, 10.0), 50.0, Growing()
    )
    rising._checked = True  # skip the eager first call: the compiled graph meets ε
    rising.compile(dynamic=False, options={"cpp_wrapper": False})
    with pytest.raises(ConfigurationError, match="`epsilon`"):
        with torch.no_grad():
            rising.constraints(x.clone())


@pytest.mark.slow
def test_compiled_filter_equals_eager(
    panda, assert_close, pick_feasible_infeasible, toys
):
    """``filter.compile()`` runs rows and the one-row QP as one graph: the step
    equals the eager one (command, feasibility, slack, active rows, rows,
    diagnostics) on feasible and infeasible elements; gradient calls, a NaN
    nominal and a growing ε still go the eager way or raise as eagerly."""
    from torchcbf.errors import InfeasibleQPWarning
    from torchcbf.filter import SafetyFilter

    lim = 0.05 * panda.torque_limits  # tight: some states cannot be kept safe

    def make(eps=None, eta=toys.PANDA_ETA):
        sphere = toys.panda_barriers(panda)["sphere"]
        args = () if eps is None else (eps,)
        cbf = tm.GPPHOCBF(sphere, panda, toys.PandaGP(), (5.0, 10.0), eta, *args)
        return SafetyFilter([cbf], u_min=-lim, u_max=lim, warn_infeasible=False)

    # two feasible and two infeasible states, each nominal cut by its row
    pool = toys.random_panda_states(panda, 64, seed=22)
    g = torch.Generator().manual_seed(5)
    signs = torch.sign(torch.randn(64, 7, generator=g, dtype=torch.float64))
    u_pool = 0.9 * lim * signs
    pick = pick_feasible_infeasible(make(), pool, u_pool, 2, 2)
    x, u_nom = pool[pick], u_pool[pick]

    eager, comp = make(), make()
    assert comp.compile(dynamic=False) is comp
    assert comp._compiled_step is not None
    # record each run of the compiled graph: was a shared pass handed in?
    calls = []
    compiled, graph = comp._compiled_step, comp._compiled_step._step
    compiled._step = lambda *a: (calls.append(a[-1] is not None), graph(*a))[1]
    for f in (eager, comp):
        f(x[:1], u_nom[:1])  # validated first calls (eager)
    assert not calls
    with torch.no_grad():
        u0, i0 = eager(x.clone(), u_nom)
        u1, i1 = comp(x.clone(), u_nom)
    assert calls == [False]  # the compiled step ran, computing the pass itself
    # the pass already made at this very x (by a nominal, say) is an input
    xs = x.clone()
    with torch.no_grad():
        panda.second_order_terms(xs)
        u2, i2 = comp(xs, u_nom)
    assert calls == [False, True]
    assert_close(u2, u0, "tight")
    assert torch.equal(i2.feasible, i0.feasible)
    assert_close(i2.b, i0.b, "tight", rel=True)
    assert_close(u1, u0, "tight")
    assert i0.feasible.tolist() == [True, True, False, False]
    assert torch.equal(i1.feasible, i0.feasible)
    assert torch.equal(i1.active, i0.active)
    assert_close(i1.slack, i0.slack, "tight", rel=True)
    assert_close(i1.A, i0.A, "tight")
    assert_close(i1.b, i0.b, "tight", rel=True)
    for key in i0.diag[0]._fields:
        a, b = getattr(i1.diag[0], key), getattr(i0.diag[0], key)
        assert_close(a, b, "tight", rel=True, msg=key)
    comp.warn_infeasible = True
    with (
        torch.no_grad(),
        pytest.warns(InfeasibleQPWarning, match="info.infeasible_fraction"),
    ):
        comp(x.clone(), u_nom)
    comp.warn_infeasible = False

    # a gradient call takes the eager path and differentiates
    n_calls = len(calls)
    xg = x.clone().requires_grad_(True)
    u_g, _ = comp(xg, u_nom)
    assert len(calls) == n_calls
    (gx,) = torch.autograd.grad(u_g.sum(), xg)
    xe = x.clone().requires_grad_(True)
    (ge,) = torch.autograd.grad(eager(xe, u_nom)[0].sum(), xe)
    assert_close(gx, ge, "tight", rel=True)
    # bad inputs are still caught, with the argument named
    bad_u = u_nom.clone()
    bad_u[1, 3] = float("nan")
    with torch.no_grad(), pytest.raises(NonFiniteError, match="`u_nom`"):
        comp(x.clone(), bad_u)
    bad_x = x.clone()
    bad_x[2, 0] = float("inf")
    with torch.no_grad(), pytest.raises(NonFiniteError, match="`x`"):
        comp(bad_x, u_nom)


def test_compile_defaults(monkeypatch):
    """torchcbf's torch.compile defaults: fullgraph and inductor's C++ wrapper,
    each overridable; no C++ wrapper option next to a ``mode``."""
    from torchcbf.fastpath.compiled import compile_fn

    seen = []
    monkeypatch.setattr(torch, "compile", lambda fn, **kw: seen.append(kw) or fn)
    compile_fn(len, {})
    compile_fn(len, {"dynamic": True, "options": {"cpp_wrapper": False}})
    compile_fn(len, {"mode": "max-autotune", "fullgraph": False})
    assert seen[0] == {"fullgraph": True, "options": {"cpp_wrapper": True}}
    assert seen[1] == {
        "dynamic": True,
        "fullgraph": True,
        "options": {"cpp_wrapper": False},
    }
    assert seen[2] == {"mode": "max-autotune", "fullgraph": False}
