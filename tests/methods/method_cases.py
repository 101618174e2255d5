"""The shared test case of the constraint methods (torchcbf/methods).

A method's test class subclasses :class:`ConstraintMethodCases` and defines the
``make`` fixture: a factory ``make(dtype=torch.float64, h=disc)`` that builds
the method on the planar double integrator (``toys.DoubleIntegrator2D``, a
disc obstacle, relative degree 2) with :class:`PlanarGP` where it takes a GP.
The case then checks, for every method alike:

- rows of shape `(..., 1, 2)` / `(..., 1)`, finite, ``‖A‖ = 1``, none repaired;
- a `(B1, B2, n)` batch equals the loop over its elements (to 1e-12);
- float32 rows equal float64 rows to float32 precision (``supports_float32``);
- ``torch.autograd.gradcheck`` of ``A`` and ``b`` w.r.t. ``x`` and the
  parameters the rows depend on, at states where the row is active;
- the validation errors: bad ``x``, a non-finite parameter, the wrong relative
  degree (and ``validate=False`` skipping it), a GP mean of the wrong shape;
- (``-m slow``, ``fast_paths``) the compiled rows and the exported filter equal
  the eager ones to 1e-10.

The default run compiles once elsewhere
(tests/fastpath/test_exported.py::test_compiled_autograd_chain_equals_eager),
so every compile and export here is ``slow``.
"""

from __future__ import annotations

import math
import warnings
from typing import ClassVar

import pytest
import torch
from torch import nn

from torchcbf.errors import (
    InfeasibleQPWarning,
    NonFiniteError,
    RelativeDegreeError,
    ShapeError,
)
from torchcbf.filter import SafetyFilter

F64, F32 = torch.float64, torch.float32
P0, R = (1.0, -0.5), 0.5
# float32 rows: within ~100 float32 ulps (2^-23 ≈ 1.2e-7) of the float64 ones
F32_TOL = 1e-5
U_LIM = 3.0


def disc(x):
    """A disc obstacle of radius ``R`` at ``P0``: relative degree 2."""
    p0 = torch.tensor(P0, dtype=x.dtype, device=x.device)
    return ((x[..., :2] - p0) ** 2).sum(-1) - R**2


def speed(x):
    """``v_x - 0.1``: the control enters ``ψ_0``'s derivative (degree 1)."""
    return x[..., 2] - 0.1


class PlanarGP(nn.Module):
    """A smooth GP mean `(..., 4)` -> `(..., 2)` with a learnable weight."""

    def __init__(self, dtype=F64) -> None:
        super().__init__()
        self.w = nn.Parameter(torch.tensor([0.3, 0.1], dtype=dtype))

    def mean(self, x):
        w = self.w.to(x.dtype)
        return torch.stack(
            [
                w[0] * torch.sin(x[..., 0]) + 0.2 * x[..., 3],
                w[1] * torch.cos(x[..., 1]) - 0.2 * x[..., 2],
            ],
            -1,
        )


class WrongShapeGP(nn.Module):
    """A GP mean of one output where the double integrator has two."""

    def mean(self, x):
        return x[..., :1]


def states(shape=(2, 3), dtype=F64, seed=0):
    """States outside the disc (``0.15 ≤ h ≤ 0.6``) moving towards it, where
    the row is active: ``b > 0`` cuts off ``u = 0``."""
    g = torch.Generator().manual_seed(seed)
    n = math.prod(shape)
    theta = 2 * math.pi * torch.rand(n, generator=g, dtype=F64)
    r = R + 0.15 + 0.35 * torch.rand(n, generator=g, dtype=F64)
    out = torch.stack([theta.cos(), theta.sin()], -1)
    p = torch.tensor(P0, dtype=F64) + r.unsqueeze(-1) * out
    v = -out + 0.2 * torch.randn(n, 2, generator=g, dtype=F64)
    return torch.cat([p, v], -1).reshape(*shape, 4).to(dtype)


def nominal(x):
    """A nominal command towards the obstacle (the row cuts it)."""
    return -2.0 * (x[..., :2] - torch.tensor(P0, dtype=x.dtype)) - x[..., 2:]


def assert_same_rows(assert_close, got, ref, tol, msg=""):
    """``A``, ``b`` and every diagnostic of two :class:`ConstraintRows`."""
    assert_close(got.A, ref.A, tol, msg=f"A {msg}")
    assert_close(got.b, ref.b, tol, rel=True, msg=f"b {msg}")
    for key in ref.diagnostics._fields:
        a, b = getattr(got.diagnostics, key), getattr(ref.diagnostics, key)
        assert_close(a, b, tol, rel=True, msg=f"{key} {msg}")


class ConstraintMethodCases:
    """Tests every constraint method passes; subclasses define ``make``."""

    #: float32 states give float32 rows equal to the float64 ones
    supports_float32: ClassVar[bool] = True
    #: run the gradcheck (opted out where the same classes are checked elsewhere)
    gradcheck: ClassVar[bool] = True
    #: run the (slow) compiled and exported comparisons
    fast_paths: ClassVar[bool] = True

    @pytest.fixture
    def make(self):
        """``make(dtype=torch.float64, h=disc) -> ConstraintMethod``."""
        raise NotImplementedError

    def test_rows_finite_unit_norm(self, make):
        m = make()
        x = states()
        rows = m.constraints(x)
        assert rows.A.shape == (2, 3, 1, 2) and rows.b.shape == (2, 3, 1)
        assert rows.A.dtype == F64 and rows.b.dtype == F64
        assert bool(torch.isfinite(rows.A).all() and torch.isfinite(rows.b).all())
        norm = torch.linalg.vector_norm(rows.A, dim=-1)
        assert bool(((norm - 1.0).abs() <= 1e-12).all())
        assert not bool(rows.checks.rows_repaired.any())
        d = rows.diagnostics
        assert d.psi.shape == d.psi_star.shape == (2, 3, m.relative_degree)
        assert d.h.shape == d.h_star.shape == (2, 3)
        assert not d.psi.requires_grad  # detached, even with learnable parameters
        assert bool((rows.b > 0).all())  # the states are active

    def test_batch_equals_loop(self, make, assert_close):
        m = make()
        x = states((2, 3))
        rows = m.constraints(x)
        for i in range(2):
            for j in range(3):
                one = m.constraints(x[i, j])
                assert one.A.shape == (1, 2) and one.b.shape == (1,)
                assert_close(one.A, rows.A[i, j], "exact", msg=f"A[{i}, {j}]")
                assert_close(one.b, rows.b[i, j], "exact", rel=True)
                for key in one.diagnostics._fields:
                    a = getattr(one.diagnostics, key)
                    b = getattr(rows.diagnostics, key)[i, j]
                    assert_close(a, b, "exact", rel=True, msg=key)

    def test_float32_equals_float64(self, make, assert_close):
        if not self.supports_float32:
            pytest.skip(f"{type(self).__name__} does not support float32")
        x = states((8,))
        ref = make(F64).constraints(x)
        got = make(F32).constraints(x.float())
        assert got.A.dtype == F32 and got.b.dtype == F32
        assert got.diagnostics.psi.dtype == F32
        assert_same_rows(assert_close, got, ref, F32_TOL, "float32")

    def test_gradcheck_state_and_parameters(self, make):
        if not self.gradcheck:
            pytest.skip("gradchecked in the method's own module")
        m = make()
        x = states((2,))
        m.constraints(x[:1])  # the validated first call
        named = m.row_parameters()
        names = [n for n, _ in named]
        params = [p.detach().clone().requires_grad_(True) for _, p in named]
        xg = x.clone().requires_grad_(True)

        def rows(x_, *ps):
            out = torch.func.functional_call(m, dict(zip(names, ps, strict=True)), x_)
            return out.A, out.b

        assert torch.autograd.gradcheck(rows, (xg, *params), eps=1e-6, atol=1e-6)
        # the gradients reach x and every parameter
        A, b = rows(xg, *params)
        assert bool((b > 0).all())  # the row is active at these states
        grads = torch.autograd.grad((A.sum() + b.sum()), (xg, *params))
        assert all(bool(g.abs().sum() > 0) for g in grads), names

    def test_validate_errors(self, make):
        m = make()
        x = states((4,))
        with pytest.raises(ShapeError, match="`x`"):
            m.constraints(x[:, :3])
        bad = x.clone()
        bad[2, 1] = float("nan")
        with pytest.raises(NonFiniteError, match="`x`"):
            m.constraints(bad)
        with pytest.raises(TypeError, match="`x`"):
            m.constraints(x.long())
        for name, p in m.row_parameters():
            keep = p.detach().clone()
            with torch.no_grad():
                p.fill_(float("nan"))
            with pytest.raises(NonFiniteError, match=name.split(".")[-1]):
                m.constraints(x)
            with torch.no_grad():
                p.copy_(keep)
        m.constraints(x)
        # the control enters below order m = 2: caught on the validated call
        with pytest.raises(RelativeDegreeError, match="control input enters"):
            make(h=speed).constraints(x)
        unchecked = make(h=speed)
        unchecked.constraints(x, validate=False)  # the check skipped
        if m.uses_gp:
            m.gp = WrongShapeGP()
            m.refresh_parameters()
            with pytest.raises(ShapeError, match="gp.mean"):
                m.constraints(x)

    @pytest.mark.slow
    def test_compiled_rows_equal_eager(self, make, assert_close):
        if not self.fast_paths:
            pytest.skip("compiled and exported in the method's own module")
        m = make()
        x = states((6,))
        m.constraints(x[:1])  # validated, eager
        with torch.no_grad():
            ref = m.constraints(x)
        m.compile(dynamic=False, options={"cpp_wrapper": False})
        calls = []
        compiled = m._compiled
        m._compiled = lambda *a: (calls.append(1), compiled(*a))[1]
        with torch.no_grad():
            got = m.constraints(x.clone())
        assert calls == [1]  # the compiled graph gave the rows
        assert_same_rows(assert_close, got, ref, "tight", "compiled")

    @pytest.mark.slow
    def test_exported_filter_equals_eager(self, make, assert_close):
        if not self.fast_paths:
            pytest.skip("compiled and exported in the method's own module")
        filt = SafetyFilter([make()], u_min=-U_LIM, u_max=U_LIM, warn_infeasible=False)
        x = states((4,))
        exported = filt.export(x, nominal(x))
        for seed in (0, 5):  # the example, then other values of the same shape
            xs = states((4,), seed=seed)
            with torch.no_grad():
                u0, i0 = filt(xs, nominal(xs))
            with warnings.catch_warnings():
                warnings.simplefilter("ignore", InfeasibleQPWarning)
                u1, i1 = exported(xs, nominal(xs))
            assert i1.path == "exported"
            assert_close(u1, u0, "tight", rel=True)
            assert torch.equal(i1.feasible, i0.feasible)
            assert torch.equal(i1.active, i0.active)
            assert_close(i1.slack, i0.slack, "tight", rel=True)
            assert_close(i1.A, i0.A, "tight")
            assert_close(i1.b, i0.b, "tight", rel=True)
            for key in i0.diag[0]._fields:
                a, b = getattr(i1.diag[0], key), getattr(i0.diag[0], key)
                assert_close(a, b, "tight", rel=True, msg=key)
