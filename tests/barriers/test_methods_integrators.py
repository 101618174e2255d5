"""Every method's rows against closed forms on double and triple integrators."""

from __future__ import annotations

import math

import pytest
import sympy as sp
import torch
from barrier_toys import Integrator1D, StubGP, stub_mean
from helpers import assert_close

import torchcbf.barriers as tb
import torchcbf.methods as tm

C, P_LIM, K1, K2, K3, ETA = 1.5, 0.4, 2.0, 3.0, 1.7, 0.7
EPS0, LAM = 0.8, 0.5


def _h(x):
    return C * (x[..., 0] - P_LIM)


def _states(order, shape=(3, 4)):
    g = torch.Generator().manual_seed(1)
    return torch.randn(*shape, order, generator=g, dtype=torch.float64)


def _norm(A, b):
    n = A.abs()
    return A / n, b / n


def _rows(method, x):
    A, b, diag, _ = method.constraints(x)
    assert A.shape == x.shape[:-1] + (1, 1) and b.shape == x.shape[:-1] + (1,)
    return A[..., 0, 0], b[..., 0], diag


@pytest.fixture
def di():
    sys = Integrator1D(2)
    x = _states(2)
    p, v = x[..., 0], x[..., 1]
    h = C * (p - P_LIM)
    psi1 = C * v + K1 * h
    return sys, x, p, v, h, psi1, stub_mean(x)


def test_double_integrator_hocbf_family(di):
    sys, x, p, v, h, psi1, mu = di
    gp = StubGP()
    lf = K1 * C * v
    cases = {
        tm.HOCBF(_h, sys, (K1, K2)): -(lf + K2 * psi1),
        tm.GPHOCBF(_h, sys, gp, (K1, K2)): -(lf + C * mu + K2 * psi1),
        tm.GPRHOCBF(_h, sys, gp, (K1, K2), ETA): -(lf + C * mu - C * ETA + K2 * psi1),
        tm.ISSfHOCBF(_h, sys, gp, (K1, K2), ETA, 0.6): -(
            lf + C * mu - C**2 / 0.6 + K2 * psi1
        ),
    }
    for method, b_raw in cases.items():
        A, b, diag = _rows(method, x)
        A_ref, b_ref = _norm(torch.full_like(p, C), b_raw)
        assert_close(A, A_ref, "exact", msg=method.name)
        assert_close(b, b_ref, "exact", rel=True, msg=method.name)
        assert_close(diag.psi, torch.stack([h, psi1], -1), "exact")
        # no shrinking in these methods: ψ* and h* are the closed-form ψ and h
        # (not the code's own ψ, which the code copies into ψ*)
        assert_close(diag.psi_star, torch.stack([h, psi1], -1), "exact")
        assert_close(diag.h_star, h, "exact")


def test_double_integrator_gpphocbf_s1(di):
    sys, x, p, v, h, psi1, mu = di
    eps = EPS0 * torch.exp(-LAM * psi1)
    K = ETA**2 / (4 * K2)
    gam, dgam = K * eps, -LAM * K * eps
    A_raw = (1 - dgam) * C
    b_raw = -((1 - dgam) * (K1 * C * v + C * mu) - A_raw**2 / eps + K2 * (psi1 - gam))
    m = tm.GPPHOCBF(_h, sys, StubGP(), (K1, K2), ETA, tb.ExpEpsilon(EPS0, LAM))
    A, b, diag = _rows(m, x)
    A_ref, b_ref = _norm(A_raw, b_raw)
    assert_close(A, A_ref, "exact")
    assert_close(b, b_ref, "exact", rel=True)
    assert_close(diag.psi_star, torch.stack([h, psi1 - gam], -1), "exact")
    K0 = ETA**2 / (4 * K1 * K2)
    assert_close(diag.h_star, h - K0 * EPS0 * torch.exp(-LAM * h), "exact")


def test_double_integrator_gpphocbf_s0(di):
    sys, x, p, v, h, psi1, mu = di
    K0 = ETA**2 / (4 * K1 * K2)
    eps = EPS0 * torch.exp(-LAM * h)
    gam = K0 * eps
    g1, g2 = -LAM * gam, LAM**2 * gam
    star0 = h - gam
    star1 = (1 - g1) * C * v + K1 * star0
    dp = -g2 * C * C * v + K1 * (1 - g1) * C
    Lg = (1 - g1) * C
    b_raw = -(dp * v + Lg * mu - Lg**2 / eps + K2 * star1)
    m = tm.GPPHOCBF(
        _h, sys, StubGP(), (K1, K2), ETA, tb.ExpEpsilon(EPS0, LAM), shrink_order=0
    )
    A, b, diag = _rows(m, x)
    A_ref, b_ref = _norm(Lg, b_raw)
    assert_close(A, A_ref, "exact")
    assert_close(b, b_ref, "exact", rel=True)
    assert_close(diag.psi, torch.stack([h, psi1], -1), "exact")
    assert_close(diag.psi_star, torch.stack([star0, star1], -1), "exact")
    assert_close(diag.h_star, star0, "exact")


def _sympy_rows(m, ks, s):
    """Reference rows of an m-th order integrator by symbolic differentiation.

    Returns lambdas (x, mu) -> (A_raw, b_raw) for GP-P-HOCBF with shrink ``s``
    (``s=None``: plain HOCBF) with ε = ε0 exp(-λψ)."""
    xs = sp.symbols(f"x0:{m}")
    mu = sp.Symbol("mu")
    f = list(xs[1:]) + [0]

    def lie(expr):
        return sum(sp.diff(expr, xi) * fi for xi, fi in zip(xs, f, strict=True))

    eta2 = sp.Float(ETA) ** 2
    psi = C * (xs[0] - P_LIM)
    psis = [psi]
    eps_s = None
    for j in range(m):
        if s is not None and j == s:
            eps_s = EPS0 * sp.exp(-LAM * psi)
            psi = psi - eps_s * eta2 / (4 * sp.prod(ks[s:]))
        if j == m - 1:
            break
        psi = lie(psi) + ks[j] * psi
        psis.append(psi)
    grad = [sp.diff(psi, xi) for xi in xs]
    Lf, Lg = lie(psi), grad[-1]
    if s is None:
        b = -(Lf + ks[-1] * psi)
    else:
        b = -(Lf + Lg * mu - Lg**2 / eps_s + ks[-1] * psi)
    return sp.lambdify((xs, mu), [Lg, b], "math")


@pytest.mark.parametrize("s", [None, 0, 1, 2])
def test_triple_integrator(s):
    ks = (K1, K2, K3)
    sys = Integrator1D(3)
    x = 0.5 * _states(3, (5,))
    gp = StubGP()
    if s is None:
        method = tm.HOCBF(_h, sys, ks)
    else:
        method = tm.GPPHOCBF(_h, sys, gp, ks, ETA, tb.ExpEpsilon(EPS0, LAM), s)
    A, b, _ = _rows(method, x)
    ref = _sympy_rows(3, ks, s)
    mu = stub_mean(x)
    rows = [ref(tuple(xi.tolist()), float(mi)) for xi, mi in zip(x, mu, strict=True)]
    A_ref, b_ref = _norm(
        *(torch.tensor(r, dtype=torch.float64) for r in zip(*rows, strict=True))
    )
    assert_close(A, A_ref, "exact")
    assert_close(b, b_ref, "exact", rel=True)


def test_safe_top_row_matches_generic_chain(di):
    """The overflow-safe s = m-1 row equals the plain autograd shrink (moderate ε)."""
    sys, x, *_ = di
    m = tm.GPPHOCBF(_h, sys, StubGP(), (K1, K2), ETA, tb.ExpEpsilon(EPS0, LAM))
    A, b, _, _ = m.constraints(x)
    K = m.shrink_gain(1, x)
    eps = m.epsilon
    shrink = tb.ChainShrink(
        1, lambda p: K * eps.value(p), lambda p: K * eps.derivative(p)
    )
    c = tb.hocbf_chain(_h, sys, m.alphas, x, shrink=shrink)
    e = eps.value(c.psi[..., 1])
    b_raw = -(c.lie_f + c.grad_D[..., 0] * stub_mean(x) - c.grad_D[..., 0] ** 2 / e)
    b_raw = b_raw - K2 * c.phi
    A2, b2 = tm.normalise_rows(c.lie_g, b_raw)
    assert_close(A[..., 0, :], A2, "exact")
    assert_close(b[..., 0], b2, "exact", rel=True)
    assert math.isfinite(float(b.abs().max()))
