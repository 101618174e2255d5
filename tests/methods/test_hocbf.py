"""HOCBF and GP-HOCBF (torchcbf/methods/hocbf.py): the shared method case and
the rows against closed forms on the double integrator and sympy on the
triple integrator."""

from __future__ import annotations

import pytest
from integrators import K1, K2, C, h_lin, triple_integrator_case, unshrunk_rows_case
from method_cases import F64, ConstraintMethodCases, PlanarGP, disc

import torchcbf.methods as tm
from torchcbf.classk import Linear


class TestHOCBF(ConstraintMethodCases):
    @pytest.fixture
    def make(self, toys):
        def make(dtype=F64, h=disc):
            alphas = (1.0, Linear(2.0, learnable=True))
            return tm.HOCBF(h, toys.DoubleIntegrator2D(), alphas)

        return make


class TestGPHOCBF(ConstraintMethodCases):
    @pytest.fixture
    def make(self, toys):
        def make(dtype=F64, h=disc):
            alphas = (Linear(1.0, learnable=True), 2.0)
            return tm.GPHOCBF(h, toys.DoubleIntegrator2D(), PlanarGP(dtype), alphas)

        return make


def test_double_integrator_hocbf_and_gp_hocbf(di, assert_close, toys):
    sys, x, p, v, h, psi1, mu = di
    lf = K1 * C * v
    cases = {
        tm.HOCBF(h_lin, sys, (K1, K2)): -(lf + K2 * psi1),
        tm.GPHOCBF(h_lin, sys, toys.StubGP(), (K1, K2)): -(lf + C * mu + K2 * psi1),
    }
    unshrunk_rows_case(cases, di, assert_close)


def test_triple_integrator_hocbf(assert_close, toys):
    def make(sys, gp, ks):
        return tm.HOCBF(h_lin, sys, ks)

    triple_integrator_case(toys, assert_close, make)
