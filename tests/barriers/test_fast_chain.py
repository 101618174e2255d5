"""The second-order, position-only fast path of the chain against the generic one."""

from __future__ import annotations

import pytest
import torch

import torchcbf.barriers as tb
import torchcbf.methods as tm
from torchcbf import robots
from torchcbf.classk import Linear
from torchcbf.errors import ConfigurationError

N_STATES = 100


class PlanarGP:
    def mean(self, x):
        return 0.3 * torch.sin(x[..., :2]) + 0.1 * x[..., 2:]


def _disc(x):
    return (x[..., 0] - 1.0) ** 2 + 2.0 * (x[..., 1] + 0.5) ** 2 - 0.25


def _methods(h, system, gp, eta):
    """Every method (and GP-P-HOCBF variant) the fast path must reproduce."""
    out = {
        "hocbf": tm.HOCBF(h, system, (5.0, 10.0)),
        "gp-hocbf": tm.GPHOCBF(h, system, gp, (5.0, 10.0)),
        "gp-rhocbf": tm.GPRHOCBF(h, system, gp, (5.0, 10.0), eta),
        "issf-hocbf": tm.ISSfHOCBF(
            h, system, gp, (5.0, 10.0), eta, tb.ExpEpsilon(1.0, 10.0)
        ),
    }
    for s in (0, 1):
        for lam in (0.0, 10.0, 100.0):
            out[f"gpp-s{s}-lam{lam:g}"] = tm.GPPHOCBF(
                h, system, gp, (5.0, 10.0), eta, tb.ExpEpsilon(1.0, lam), s
            )
        out[f"gpp-s{s}-bounded"] = tm.GPPHOCBF(
            h, system, gp, (5.0, 10.0), eta, tb.BoundedExpEpsilon(1.0, 10.0, 0.1), s
        )
    return out


@pytest.fixture(scope="module")
def panda():
    return robots.Panda()


@pytest.fixture(scope="module")
def panda_states(panda, toys):
    return toys.random_panda_states(panda, N_STATES, seed=11)


@pytest.fixture(scope="module")
def second_order_di(toys):
    """The planar double integrator declared second order (``q = p``)."""

    class SecondOrderDI(toys.DoubleIntegrator2D):
        second_order = True
        nq = 2

    return SecondOrderDI


@pytest.fixture(scope="module")
def di_states():
    g = torch.Generator().manual_seed(3)
    return torch.randn(N_STATES, 4, generator=g, dtype=torch.float64)


def _compare(assert_close, m, x):
    m.constraints(x[:1])  # the validated first call (generic path)
    assert m.chain_path != "generic"
    A0, b0, d0, _ = m.with_chain("generic").constraints(x)
    A1, b1, d1, _ = m.constraints(x)
    assert_close(A1, A0, "tight")
    assert_close(b1, b0, "tight", rel=True)
    for key in d0._fields:
        a1, a0 = getattr(d1, key), getattr(d0, key)
        assert_close(a1, a0, "tight", rel=True, msg=key)


@pytest.mark.parametrize("barrier", ["sphere", "joint"])
def test_fast_equals_generic_panda(panda, panda_states, barrier, assert_close, toys):
    h = toys.panda_barriers(panda)[barrier]
    for name, m in _methods(h, panda, toys.PandaGP(), toys.PANDA_ETA).items():
        assert tb.fast_chain_applies(m.h, m.system, m.relative_degree), name
        _compare(assert_close, m, panda_states)


def test_fast_equals_generic_double_integrator(
    di_states, assert_close, toys, second_order_di
):
    h = tb.Barrier(_disc, relative_degree=2, position_only=True)
    for m in _methods(h, second_order_di(), PlanarGP(), toys.PANDA_ETA).values():
        _compare(assert_close, m, di_states)


def test_chain_result_fast_equals_generic(panda, panda_states, assert_close, toys):
    h = toys.panda_barriers(panda)["sphere"]
    alphas = (Linear(5.0), Linear(10.0))
    shrink = tb.ChainShrink(
        0, lambda p: 0.3 * torch.tanh(p), lambda p: 0.3 / p.cosh() ** 2
    )
    for sh in (None, shrink):
        ref = tb.hocbf_chain(h, panda, alphas, panda_states, shrink=sh, path="generic")
        got = tb.hocbf_chain(h, panda, alphas, panda_states, shrink=sh)
        for a, b in zip(got, ref, strict=True):
            assert_close(a, b, "tight", rel=True)


def test_fast_path_skips_dynamics_graph(panda, panda_states, toys):
    """After validation the fast path never calls ``f`` (only dynamics_terms)."""
    m = tm.GPPHOCBF(
        toys.panda_barriers(panda)["sphere"],
        panda,
        toys.PandaGP(),
        (5.0, 10.0),
        toys.PANDA_ETA,
    )
    m.constraints(panda_states[:1])

    class NoF(type(panda)):
        def f(self, x):
            raise AssertionError("generic path taken")

    m.system.__class__ = NoF
    try:
        A, b, _, _ = m.constraints(panda_states)
    finally:
        m.system.__class__ = robots.Panda
    assert torch.isfinite(A).all() and torch.isfinite(b).all()


def test_fast_batched_equals_loop(panda, panda_states, assert_close, toys):
    m = tm.GPPHOCBF(
        toys.panda_barriers(panda)["sphere"],
        panda,
        toys.PandaGP(),
        (5.0, 10.0),
        toys.PANDA_ETA,
        tb.ExpEpsilon(1.0, 10.0),
        0,
    )
    x = panda_states[:6].reshape(2, 3, 14)
    A, b, diag, _ = m.constraints(x)
    for i in range(2):
        for j in range(3):
            Ai, bi, di, _ = m.constraints(x[i, j])
            assert_close(Ai, A[i, j], "exact")
            assert_close(bi, b[i, j], "tight", rel=True)
            assert_close(di.psi_star, diag.psi_star[i, j], "tight", rel=True)


@pytest.mark.parametrize("s", [0, 1])
def test_fast_gradcheck(panda, panda_states, s, assert_close, toys):
    # λ = 1: with λ = 10 the second state's ε^{-1} ~ e^{53} saturates the row
    # normalisation and central differences fail on either path
    m = tm.GPPHOCBF(
        toys.panda_barriers(panda)["sphere"],
        panda,
        toys.PandaGP(),
        (5.0, 10.0),
        toys.PANDA_ETA,
        tb.ExpEpsilon(1.0, 1.0),
        s,
    )
    m.constraints(panda_states[:1])
    x = panda_states[:2].clone().requires_grad_(True)

    def rows(y):
        A, b, _, _ = m.constraints(y)
        return A, b

    assert torch.autograd.gradcheck(rows, (x,), eps=1e-6, atol=1e-5, rtol=1e-4)
    # and the fast gradients equal the generic ones
    fast, generic = row_gradients(m, panda_states[:8], ("analytic", "generic"))
    assert_close(fast, generic, "tight", rel=True)


def row_gradients(m, x, paths) -> list[torch.Tensor]:
    """``∂(Σ A + b)/∂x`` of ``m``'s rows with its chain on each of ``paths``."""
    grads = []
    for path in paths:
        xs = x.clone().requires_grad_(True)
        A, b, _, _ = m.with_chain(path).constraints(xs)
        grads.append(torch.autograd.grad((A.sum(-1) + b).sum(), xs)[0])
    return grads


def test_learnable_gain_keeps_graph(panda, panda_states, assert_close, toys):
    """A parameter that requires grad keeps the fast path's outputs differentiable."""
    k1 = Linear(5.0, learnable=True)
    m = tm.HOCBF(toys.panda_barriers(panda)["sphere"], panda, (k1, 10.0))
    m.constraints(panda_states[:1])
    grads = []
    for path in ("analytic", "generic"):
        _, b, _, _ = m.with_chain(path).constraints(panda_states[:4])
        grads.append(torch.autograd.grad(b.sum(), k1.log_k)[0])
    assert_close(grads[0], grads[1], "tight", rel=True)


def test_wrong_declarations_raise(di_states, second_order_di):
    vel = tb.Barrier(lambda x: x[..., 0] - 0.1 * x[..., 2], position_only=True)
    with pytest.raises(ConfigurationError, match="position_only"):
        tm.HOCBF(vel, second_order_di(), (1.0, 1.0)).constraints(di_states[:3])

    class NotSecondOrder(second_order_di):
        def D(self, x):
            return torch.ones(*x.shape[:-1], 4, 2, dtype=x.dtype)

    h = tb.Barrier(_disc, position_only=True)
    with pytest.raises(ConfigurationError, match="second_order"):
        tm.GPHOCBF(h, NotSecondOrder(), PlanarGP(), (1.0, 1.0)).constraints(
            di_states[:3]
        )
