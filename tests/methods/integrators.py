"""Closed forms of the methods' rows on chains of integrators (``Integrator1D``)
with a linear barrier ``h = C (p - P_LIM)``, and the sympy reference of the
triple integrator, shared by the methods' test modules."""

from __future__ import annotations

import sympy as sp
import torch

C, P_LIM, K1, K2, K3, ETA = 1.5, 0.4, 2.0, 3.0, 1.7, 0.7
EPS0, LAM = 0.8, 0.5


def h_lin(x):
    return C * (x[..., 0] - P_LIM)


def integrator_states(order, shape=(3, 4)):
    g = torch.Generator().manual_seed(1)
    return torch.randn(*shape, order, generator=g, dtype=torch.float64)


def norm(A, b):
    n = A.abs()
    return A / n, b / n


def scalar_rows(method, x):
    """``A``, ``b`` of a one-input method as `(...,)` and the diagnostics."""
    A, b, diag, _ = method.constraints(x)
    assert A.shape == x.shape[:-1] + (1, 1) and b.shape == x.shape[:-1] + (1,)
    return A[..., 0, 0], b[..., 0], diag


def sympy_rows(m, ks, s):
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


def triple_integrator_case(toys, assert_close, make_method):
    """Rows of ``make_method(system, gp, ks)`` on the triple integrator equal
    the sympy reference of ``make_method.shrink`` (``None``: HOCBF)."""
    ks = (K1, K2, K3)
    sys = toys.Integrator1D(3)
    x = 0.5 * integrator_states(3, (5,))
    method = make_method(sys, toys.StubGP(), ks)
    s = getattr(method, "shrink_order", None)
    A, b, _ = scalar_rows(method, x)
    ref = sympy_rows(3, ks, s)
    mu = toys.stub_mean(x)
    rows = [ref(tuple(xi.tolist()), float(mi)) for xi, mi in zip(x, mu, strict=True)]
    A_ref, b_ref = norm(
        *(torch.tensor(r, dtype=torch.float64) for r in zip(*rows, strict=True))
    )
    assert_close(A, A_ref, "exact")
    assert_close(b, b_ref, "exact", rel=True)


def unshrunk_rows_case(cases, di, assert_close):
    """Rows of methods that do not shrink (``{method: closed-form b}``) on the
    double integrator ``di``: ``A = C`` normalised, ``ψ* = ψ``, ``h* = h``."""
    sys, x, p, v, h, psi1, mu = di
    for method, b_raw in cases.items():
        A, b, diag = scalar_rows(method, x)
        A_ref, b_ref = norm(torch.full_like(p, C), b_raw)
        assert_close(A, A_ref, "exact", msg=method.name)
        assert_close(b, b_ref, "exact", rel=True, msg=method.name)
        assert_close(diag.psi, torch.stack([h, psi1], -1), "exact")
        # no shrinking in these methods: ψ* and h* are the closed-form ψ and h
        # (not the code's own ψ, which the code copies into ψ*)
        assert_close(diag.psi_star, torch.stack([h, psi1], -1), "exact")
        assert_close(diag.h_star, h, "exact")
