"""GP-P-HOCBF (torchcbf/methods/gp_p_hocbf.py): the shared method case for
``s = m-1`` and ``s = 0`` with exponential and bounded ε, the rows against
closed forms on the double integrator and sympy on the triple integrator."""

from __future__ import annotations

import math

import pytest
import torch
from integrators import (
    EPS0,
    ETA,
    K1,
    K2,
    LAM,
    C,
    h_lin,
    norm,
    scalar_rows,
    triple_integrator_case,
)
from method_cases import F64, ConstraintMethodCases, PlanarGP, disc

import torchcbf.barriers as tb
import torchcbf.methods as tm
from torchcbf.classk import Linear


def _epsilon(kind):
    if kind == "exp":
        return tb.ExpEpsilon(1.0, 1.0, learnable=True)
    return tb.BoundedExpEpsilon(1.0, 2.0, 0.1, learnable=True)


class TestGPPHOCBF(ConstraintMethodCases):
    @pytest.fixture(
        params=[(1, "exp"), (1, "bounded"), (0, "exp"), (0, "bounded")],
        ids=lambda p: f"s{p[0]}-{p[1]}",
    )
    def make(self, request, toys):
        s, kind = request.param

        def make(dtype=F64, h=disc):
            alphas = (Linear(1.0, learnable=True), 2.0)
            return tm.GPPHOCBF(
                h, toys.DoubleIntegrator2D(), PlanarGP(dtype), alphas, 0.3,
                _epsilon(kind), s,
            )  # fmt: skip

        return make

    @pytest.mark.slow
    def test_exported_filter_equals_eager(self, make, assert_close, request):
        if request.node.callspec.id.startswith("s0"):
            # Known: AOTInductor fails on the generic chain with the s = 0
            # shrink ("data is not allocated yet" while compiling the exported
            # program); compile() of the same method passes. strict: a torch
            # or torchcbf change that fixes it makes this test fail until the
            # marker is removed.
            request.applymarker(
                pytest.mark.xfail(
                    strict=True,
                    reason="AOTInductor: GP-P-HOCBF s=0 on the generic chain",
                )
            )
        super().test_exported_filter_equals_eager(make, assert_close)


def test_double_integrator_gpphocbf_s1(di, assert_close, toys):
    sys, x, p, v, h, psi1, mu = di
    eps = EPS0 * torch.exp(-LAM * psi1)
    K = ETA**2 / (4 * K2)
    gam, dgam = K * eps, -LAM * K * eps
    A_raw = (1 - dgam) * C
    b_raw = -((1 - dgam) * (K1 * C * v + C * mu) - A_raw**2 / eps + K2 * (psi1 - gam))
    m = tm.GPPHOCBF(h_lin, sys, toys.StubGP(), (K1, K2), ETA, tb.ExpEpsilon(EPS0, LAM))
    A, b, diag = scalar_rows(m, x)
    A_ref, b_ref = norm(A_raw, b_raw)
    assert_close(A, A_ref, "exact")
    assert_close(b, b_ref, "exact", rel=True)
    assert_close(diag.psi_star, torch.stack([h, psi1 - gam], -1), "exact")
    K0 = ETA**2 / (4 * K1 * K2)
    assert_close(diag.h_star, h - K0 * EPS0 * torch.exp(-LAM * h), "exact")


def test_double_integrator_gpphocbf_s0(di, assert_close, toys):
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
        h_lin, sys, toys.StubGP(), (K1, K2), ETA, tb.ExpEpsilon(EPS0, LAM),
        shrink_order=0,
    )  # fmt: skip
    A, b, diag = scalar_rows(m, x)
    A_ref, b_ref = norm(Lg, b_raw)
    assert_close(A, A_ref, "exact")
    assert_close(b, b_ref, "exact", rel=True)
    assert_close(diag.psi, torch.stack([h, psi1], -1), "exact")
    assert_close(diag.psi_star, torch.stack([star0, star1], -1), "exact")
    assert_close(diag.h_star, star0, "exact")


@pytest.mark.parametrize("s", [0, 1, 2])
def test_triple_integrator(s, assert_close, toys):
    def make(sys, gp, ks):
        return tm.GPPHOCBF(h_lin, sys, gp, ks, ETA, tb.ExpEpsilon(EPS0, LAM), s)

    triple_integrator_case(toys, assert_close, make)


def test_safe_top_row_matches_generic_chain(di, assert_close, toys):
    """The overflow-safe s = m-1 row equals the plain autograd shrink (moderate ε)."""
    sys, x, *_ = di
    m = tm.GPPHOCBF(h_lin, sys, toys.StubGP(), (K1, K2), ETA, tb.ExpEpsilon(EPS0, LAM))
    A, b, _, _ = m.constraints(x)
    K = m.shrink_gain(1, x)
    eps = m.epsilon
    shrink = tb.ChainShrink(
        1, lambda p: K * eps.value(p), lambda p: K * eps.derivative(p)
    )
    c = tb.hocbf_chain(h_lin, sys, m.alphas, x, shrink=shrink)
    e = eps.value(c.psi[..., 1])
    mu = toys.stub_mean(x)
    b_raw = -(c.lie_f + c.grad_D[..., 0] * mu - c.grad_D[..., 0] ** 2 / e)
    b_raw = b_raw - K2 * c.phi
    A2, b2 = tm.normalise_rows(c.lie_g, b_raw)
    assert_close(A[..., 0, :], A2, "exact")
    assert_close(b[..., 0], b2, "exact", rel=True)
    assert math.isfinite(float(b.abs().max()))
