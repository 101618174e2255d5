"""Chain checks, validation errors, batching, overflow safety and gradients."""

from __future__ import annotations

import math

import pytest
import torch

import torchcbf.barriers as tb
import torchcbf.methods as tm
from torchcbf.classk import ClassK, Linear
from torchcbf.errors import ConfigurationError, RelativeDegreeError, ShapeError
from torchcbf.systems import ControlAffineSystem

ETA = 0.7


def _h(x):
    return 1.5 * (x[..., 0] - 0.4)


def _x(*shape, n=2, seed=0):
    g = torch.Generator().manual_seed(seed)
    return torch.randn(*shape, n, generator=g, dtype=torch.float64)


def _cbrt(s):
    return torch.sign(s) * s.abs() ** (1.0 / 3.0)


ALL = ["hocbf", "gp-hocbf", "gp-rhocbf", "issf-hocbf", "gp-p-hocbf"]


def _make(toys, name, **kw):
    kw.setdefault("epsilon", tb.ExpEpsilon(0.8, 0.5) if name == "gp-p-hocbf" else None)
    return tm.method_from_name(
        name,
        _h,
        toys.Integrator1D(2),
        toys.StubGP(),
        alphas=(2.0, 3.0),
        eta_bar=ETA,
        **kw,
    )


def test_control_enters_early_raises(toys):
    m = tm.HOCBF(lambda x: x[..., 1], toys.Integrator1D(2), (1.0, 1.0))
    with pytest.raises(RelativeDegreeError, match="control input enters at order 1"):
        m.constraints(_x(5))


def test_control_entering_later_than_declared_raises(toys):
    # one alpha for a position barrier of relative degree 2: the row would be
    # 0 · u >= b, no constraint at all, so the first call refuses it
    m = tm.HOCBF(_h, toys.Integrator1D(2), (1.0,))
    with pytest.raises(RelativeDegreeError, match="does not enter at order 1"):
        m.constraints(_x(5))
    # a state where the chain's gradient itself vanishes says nothing
    crit = tm.HOCBF(lambda x: x[..., 1] ** 2, toys.Integrator1D(2), (1.0,))
    crit.constraints(torch.zeros(1, 2, dtype=torch.float64))


def test_disturbance_enters_early_raises_for_gp_methods_only(toys):
    class PosDisturbed(toys.Integrator1D):
        def D(self, x):  # δ acts on the position: relative degree 1 for δ
            return torch.ones(*x.shape[:-1], 2, 1, dtype=x.dtype)

    sys = PosDisturbed(2)
    tm.HOCBF(_h, sys, (1.0, 1.0)).constraints(_x(5))  # HOCBF ignores D
    m = tm.GPHOCBF(_h, sys, toys.StubGP(), (1.0, 1.0))
    with pytest.raises(RelativeDegreeError, match="disturbance enters at order 1"):
        m.constraints(_x(5))


def test_third_order_error_names_order_two(toys):
    m = tm.HOCBF(_h, toys.Integrator1D(2), (1.0, 1.0, 1.0))
    with pytest.raises(RelativeDegreeError, match="order 2"):
        m.constraints(_x(4))


def test_increasing_epsilon_raises(toys):
    class Growing(tb.Epsilon):
        def log_value(self, psi):
            return 30.0 * psi  # autograd log_derivative = 30 > 0

    m = tm.GPPHOCBF(_h, toys.Integrator1D(2), toys.StubGP(), (2.0, 3.0), ETA, Growing())
    with pytest.raises(ConfigurationError, match="epsilon"):
        m.constraints(torch.tensor([[1.0, 1.0]], dtype=torch.float64))


def test_never_increasing_epsilon_skips_only_a_needless_check(toys):
    """ExpEpsilon / BoundedExpEpsilon with λ ≥ 0 cannot fail the ∂γ/∂ψ < 1 check;
    a fixed λ edited negative in place (a learnable one cannot go below 0) is
    checked again and raises."""
    assert tb.ExpEpsilon(1.0, 3.0).never_increases()
    assert tb.BoundedExpEpsilon(1.0, 3.0, 0.1).never_increases()
    assert tb.ExpEpsilon(1.0, 3.0, learnable=True).never_increases()
    eps = tb.ExpEpsilon(1.0, 3.0)
    m = tm.GPPHOCBF(_h, toys.Integrator1D(2), toys.StubGP(), (2.0, 3.0), ETA, eps)
    x = torch.tensor([[1.0, 1.0]], dtype=torch.float64)
    m.constraints(x)
    with torch.no_grad():
        eps.lam_fixed.fill_(-30.0)
    assert not eps.never_increases()
    with pytest.raises(ConfigurationError, match="epsilon"):
        m.constraints(x)


@pytest.mark.parametrize(
    "kwargs, match",
    [
        (dict(alphas=(1.0,)), "relative degree 2"),
        (dict(alphas=(1.0, -2.0)), "alphas"),
        (dict(eta_bar=-1.0), "eta_bar"),
        (dict(eta_bar=(1.0, 2.0)), "eta_bar"),
        (dict(shrink_order=2), "shrink_order"),
        (
            dict(alphas=(1.0, ClassK.from_functions(lambda s: s**3, _cbrt))),
            "alphas",
        ),
    ],
)
def test_configuration_errors(kwargs, match, toys):
    h = tb.Barrier(_h, relative_degree=2)
    kw = dict(alphas=(1.0, 2.0), eta_bar=ETA, shrink_order=None) | kwargs
    with pytest.raises(ConfigurationError, match=match):
        tm.GPPHOCBF(h, toys.Integrator1D(2), toys.StubGP(), **kw)


def test_unknown_method_lists_choices(toys):
    with pytest.raises(ConfigurationError, match="gp-p-hocbf"):
        tm.method_from_name("cbf", _h, toys.Integrator1D(2), alphas=(1.0, 1.0))


def test_barrier_shape_error(toys):
    m = tm.HOCBF(lambda x: x[..., :1], toys.Integrator1D(2), (1.0, 1.0))
    with pytest.raises(ShapeError, match="expected h"):
        m.constraints(_x(3))
    with pytest.raises(ShapeError, match=r"\(\.\.\., 2\)"):
        tm.HOCBF(_h, toys.Integrator1D(2), (1.0, 1.0)).constraints(_x(3, n=3))


@pytest.mark.parametrize("name", ALL)
@pytest.mark.parametrize("shape", [(), (7,), (2, 3)])
def test_batched_equals_loop(name, shape, assert_close, toys):
    m = _make(toys, name)
    x = _x(*shape)
    A, b, diag, _ = m.constraints(x)
    assert A.shape == (*shape, 1, 1) and b.shape == (*shape, 1)
    assert diag.psi.shape == (*shape, 2) and diag.h_star.shape == shape
    xf = x.reshape(-1, 2)
    for i in range(xf.shape[0]):
        Ai, bi, di, _ = m.constraints(xf[i])
        assert_close(Ai, A.reshape(-1, 1, 1)[i], "exact")
        assert_close(bi, b.reshape(-1, 1)[i], "exact")
        assert_close(di.psi_star, diag.psi_star.reshape(-1, 2)[i], "exact")


@pytest.mark.parametrize("s", [0, 1])
@pytest.mark.parametrize("eps_cls", ["exp", "bounded"])
def test_rows_finite_for_huge_lambda_psi(s, eps_cls, toys):
    eps = (
        tb.ExpEpsilon(1.0, 100.0)
        if eps_cls == "exp"
        else tb.BoundedExpEpsilon(1.0, 100.0, 0.1)
    )
    m = tm.GPPHOCBF(_h, toys.Integrator1D(2), toys.StubGP(), (2.0, 3.0), ETA, eps, s)
    # ψ_s ≈ ±10, so λψ ≈ ±1e3: 1/ε or ε overflows in float64
    p = torch.tensor([7.0, -6.0, 0.5, 0.41])
    v = torch.tensor([0.0, 0.0, 8.0, -8.0])
    x = torch.stack([p, v], -1).double()
    A, b, _, _ = m.constraints(x)
    assert bool(torch.isfinite(A).all() & torch.isfinite(b).all())
    norms = A.norm(dim=-1)[..., 0]
    assert bool(((norms - 1).abs() < 1e-12).logical_or(norms == 0).all())
    if eps_cls == "exp":
        # far inside the set ε underflows: 0·u ≥ positive, reported infeasible
        far = m.constraints(torch.tensor([[30.0, 0.0]], dtype=torch.float64))
        assert float(far[0].abs().max()) == 0.0 and float(far[1].min()) > 0.0


def test_no_graph_unless_needed(toys):
    m = _make(toys, "gp-p-hocbf")
    x = _x(4)
    A, b, _, _ = m.constraints(x)
    assert not A.requires_grad and not b.requires_grad
    with torch.no_grad():
        A, b, _, _ = m.constraints(x.requires_grad_(True))
    assert not A.requires_grad
    A, b, _, _ = m.constraints(x)
    assert A.requires_grad and b.requires_grad


@pytest.mark.parametrize(
    "name, s",
    [("gp-p-hocbf", 1), ("gp-p-hocbf", 0), ("gp-rhocbf", None), ("issf-hocbf", None)],
)
def test_gradcheck_state(name, s, toys):
    eps = tb.ExpEpsilon(0.8, 0.5) if name == "gp-p-hocbf" else tb.ExpEpsilon(0.8, 0.0)
    m = _make(toys, name, shrink_order=s, epsilon=eps)
    x = _x(3).requires_grad_(True)

    def fn(x):
        A, b, _, _ = m.constraints(x)
        return A, b

    assert torch.autograd.gradcheck(fn, (x,), eps=1e-6, atol=1e-6)


@pytest.mark.parametrize("s", [0, 1])
def test_gradcheck_learnable_epsilon_and_gain(s, toys):
    eps = tb.ExpEpsilon(0.8, 0.5, learnable=True)
    m = tm.GPPHOCBF(
        _h,
        toys.Integrator1D(2),
        toys.StubGP(),
        (2.0, Linear(3.0, learnable=True)),
        ETA,
        eps,
        s,
    )
    x = _x(3).requires_grad_(True)
    names = ["epsilon.lam_raw", "epsilon.log_eps0", "alphas.1.log_k"]
    params = tuple(dict(m.named_parameters())[n].detach().clone() for n in names)
    params = tuple(p.requires_grad_(True) for p in params)

    def fn(x, *ps):
        A, b, _, _ = torch.func.functional_call(
            m, dict(zip(names, ps, strict=True)), (x,)
        )
        return A, b

    assert torch.autograd.gradcheck(fn, (x, *params), eps=1e-6, atol=1e-6)


def test_epsilon_functions(assert_close):
    psi = torch.linspace(-3, 3, 13, dtype=torch.float64)
    for e in (
        tb.ConstantEpsilon(0.5),
        tb.ExpEpsilon(0.8, 2.0),
        tb.BoundedExpEpsilon(0.8, 2.0, 0.1),
    ):
        ref = e.value(psi)
        assert_close(e.log_value(psi), ref.log(), "exact")
        d = torch.func.vmap(torch.func.grad(lambda p, e=e: e.value(p)))(psi)
        assert_close(e.derivative(psi), d, "tight", rel=True)
        assert bool((e.derivative(psi) <= 0).all())
    b = tb.BoundedExpEpsilon(0.8, 2.0, 0.1)
    assert_close(b.value(psi), 0.1 + 0.7 * torch.exp(-2.0 * psi), "exact", rel=True)
    assert math.isfinite(float(b.log_value(torch.tensor(-1e3, dtype=torch.float64))))
    for bad in (
        lambda: tb.ExpEpsilon(0.0, 1.0),
        lambda: tb.ExpEpsilon(1.0, -1.0),
        lambda: tb.BoundedExpEpsilon(1.0, 1.0, 1.0),
        lambda: tb.ConstantEpsilon(-1.0),
    ):
        with pytest.raises(ConfigurationError):
            bad()


def test_float32_system_and_float32_state(assert_close, toys):
    # g, D come back float32 from the toy; state float64: rows are float64
    A, b, _, _ = _make(toys, "gp-p-hocbf").constraints(_x(3))
    assert A.dtype == torch.float64
    A32, b32, _, _ = _make(toys, "gp-p-hocbf").constraints(_x(3).float())
    assert A32.dtype == torch.float32
    assert_close(A32, A, 1e-6)
    assert_close(b32, b, 1e-5)


class _Plane(ControlAffineSystem):
    """2-D single integrator: h(x) = x_0 has relative degree 1 (m = 1 works)."""

    def f(self, x):
        return torch.zeros_like(x)

    def g(self, x):
        return torch.eye(2, dtype=x.dtype).expand(*x.shape[:-1], 2, 2)


class _ZeroGP:
    def mean(self, x):
        return torch.zeros_like(x)


def test_relative_degree_one(assert_close):
    m = tm.GPPHOCBF(lambda x: x[..., 0], _Plane(), _ZeroGP(), 2.0, ETA)
    A, b, diag, _ = m.constraints(_x(5))
    x = _x(5)
    gam = ETA**2 / (4 * 2.0)
    assert_close(A[..., 0, :], torch.tensor([1.0, 0.0]).double().expand(5, 2), "exact")
    assert_close(b[..., 0], -(-1.0 + 2.0 * (x[..., 0] - gam)), "exact")
    assert_close(diag.h_star, x[..., 0] - gam, "exact")
