"""GP-RHOCBF and ISSf-HOCBF (torchcbf/methods/robust.py): the shared method
case and the rows against closed forms on the double integrator."""

from __future__ import annotations

import pytest
from integrators import ETA, K1, K2, C, h_lin, unshrunk_rows_case
from method_cases import F64, ConstraintMethodCases, PlanarGP, disc

import torchcbf.barriers as tb
import torchcbf.methods as tm
from torchcbf.classk import Linear


class TestGPRHOCBF(ConstraintMethodCases):
    @pytest.fixture
    def make(self, toys):
        def make(dtype=F64, h=disc):
            alphas = (Linear(1.0, learnable=True), 2.0)
            sys = toys.DoubleIntegrator2D()
            return tm.GPRHOCBF(h, sys, PlanarGP(dtype), alphas, 0.3)

        return make


class TestISSfHOCBF(ConstraintMethodCases):
    @pytest.fixture
    def make(self, toys):
        def make(dtype=F64, h=disc):
            alphas = (1.0, Linear(2.0, learnable=True))
            eps = tb.ExpEpsilon(0.5, 1.0, learnable=True)
            sys = toys.DoubleIntegrator2D()
            return tm.ISSfHOCBF(h, sys, PlanarGP(dtype), alphas, 0.3, eps)

        return make


def test_double_integrator_robust_rows(di, assert_close, toys):
    sys, x, p, v, h, psi1, mu = di
    gp = toys.StubGP()
    lf = K1 * C * v
    cases = {
        tm.GPRHOCBF(h_lin, sys, gp, (K1, K2), ETA): -(
            lf + C * mu - C * ETA + K2 * psi1
        ),
        tm.ISSfHOCBF(h_lin, sys, gp, (K1, K2), ETA, 0.6): -(
            lf + C * mu - C**2 / 0.6 + K2 * psi1
        ),
    }
    unshrunk_rows_case(cases, di, assert_close)


def test_per_element_eta_bar_must_match_the_batch(toys):
    # one η̄ per element broadcasts over the batch; a shape that would grow
    # the batch (the filter's u would take it) or does not broadcast is refused
    import torch

    from torchcbf.errors import ShapeError

    sys = toys.DoubleIntegrator2D()
    x = torch.randn(4, 4, generator=torch.Generator().manual_seed(0), dtype=F64)
    for eta in (torch.full((4,), 0.3, dtype=F64), torch.full((1,), 0.3, dtype=F64)):
        rows = tm.GPRHOCBF(disc, sys, PlanarGP(F64), (1.0, 2.0), eta).constraints(x)
        assert rows.A.shape[0] == 4 and rows.b.shape[0] == 4
    for shape in ((7, 4), (5,)):
        m = tm.GPRHOCBF(disc, sys, PlanarGP(F64), (1.0, 2.0), torch.full(shape, 0.3))
        with pytest.raises(ShapeError, match=r"`eta_bar`.*\(4,\)"):
            m.constraints(x)
