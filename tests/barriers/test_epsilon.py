"""ε(ψ): fixed values equal the former formulas; every learnable value is valid.

The learnable classes store unconstrained numbers; these tests draw those raw
numbers (extreme ones included), push an optimiser against every bound, and
check that ε stays positive, finite, non-increasing and ordered.
"""

from __future__ import annotations

import io
import math

import pytest
import torch
from hypothesis import given, settings
from hypothesis import strategies as st

import torchcbf.barriers as tb
import torchcbf.methods as tm
from torchcbf.barriers.epsilon import LEARNABLE_LAM_START, MonotoneSigmoidEpsilon
from torchcbf.errors import ConfigurationError, NonFiniteError

F64 = torch.float64
ETA = 0.7


def _psi(n=257, scale=3.0, seed=0, dtype=F64):
    g = torch.Generator().manual_seed(seed)
    return scale * torch.randn(n, generator=g, dtype=dtype)


# --- the formulas of the former implementation, written out -----------------


def _old_exp(eps0, lam, psi):
    log_value = math.log(eps0) - lam * psi
    return log_value, torch.full_like(psi, -lam)


def _old_bounded(eps0, lam, eps_min, psi):
    l0 = torch.tensor(math.log(eps0), dtype=psi.dtype)
    lm = torch.tensor(math.log(eps_min), dtype=psi.dtype)
    excess = l0 + torch.log1p(-torch.exp(lm - l0)) - lam * psi
    log_value = torch.logaddexp(lm.expand_as(psi), excess)
    return log_value, -lam * torch.exp(excess - log_value)


def _f(t: torch.Tensor) -> float:
    return float(t.detach())


def _rel_close(actual, expected, rtol):
    torch.testing.assert_close(actual, expected, rtol=rtol, atol=0.0)


@pytest.mark.parametrize(
    "eps0, lam", [(0.8, 2.0), (1.0, 0.0), (1.0, 10.0), (3.0, 100.0)]
)
def test_fixed_exp_equals_former_formula(eps0, lam):
    e = tb.ExpEpsilon(eps0, lam)
    psi = _psi()
    ref_value, ref_deriv = _old_exp(eps0, lam, psi)
    _rel_close(e.log_value(psi), ref_value, 1e-14)
    _rel_close(e.log_derivative(psi), ref_deriv, 1e-14)
    assert _f(e.lam) == lam and _f(e.eps0) == pytest.approx(eps0, rel=1e-15)


@pytest.mark.parametrize(
    "eps0, lam, eps_min", [(1.0, 10.0, 0.1), (0.8, 2.0, 0.1), (1.0, 100.0, 0.1)]
)
def test_fixed_bounded_equals_former_formula(eps0, lam, eps_min):
    e = tb.BoundedExpEpsilon(eps0, lam, eps_min)
    psi = _psi(scale=0.5)  # λψ up to ~150: both forms stay well inside float64
    ref_value, ref_deriv = _old_bounded(eps0, lam, eps_min, psi)
    _rel_close(e.log_value(psi), ref_value, 1e-14)
    _rel_close(e.log_derivative(psi), ref_deriv, 1e-14)
    assert _f(e.eps0) == pytest.approx(eps0, rel=1e-14)
    assert _f(e.eps_min) == pytest.approx(eps_min, rel=1e-15)


def test_fixed_constant_equals_former_formula():
    psi = _psi()
    e = tb.ConstantEpsilon(0.5)
    _rel_close(e.log_value(psi), torch.full_like(psi, math.log(0.5)), 1e-14)
    assert bool((e.log_derivative(psi) == 0).all())


def test_bounded_derivative_finite_where_lambda_psi_overflows():
    # λψ = -inf would make the former ratio inf - inf; the log excess is clamped
    e = tb.BoundedExpEpsilon(1.0, 1e10, 0.1)
    psi = torch.tensor([-1e300, -1e10, 0.0, 1e300], dtype=F64)
    assert bool(torch.isfinite(e.log_value(psi)).all())
    d = e.log_derivative(psi)
    assert bool(torch.isfinite(d).all()) and bool((d <= 0).all())
    assert float(d[0]) == -1e10  # ratio 1 far inside


# --- learnable: the initial values are what was passed ------------------------


@pytest.mark.parametrize("lam", [1e-6, 1e-3, 2.0, 100.0])
def test_learnable_starts_at_the_values_passed(lam):
    e = tb.ExpEpsilon(0.8, lam, learnable=True)
    assert _f(e.lam) == pytest.approx(lam, rel=1e-12)
    assert _f(e.eps0) == pytest.approx(0.8, rel=1e-15)
    b = tb.BoundedExpEpsilon(1.0, lam, 0.1, learnable=True)
    fixed = tb.BoundedExpEpsilon(1.0, lam, 0.1)
    assert _f(b.lam) == pytest.approx(lam, rel=1e-12)
    assert _f(b.eps0) == pytest.approx(1.0, rel=1e-14)
    assert _f(b.eps_min) == pytest.approx(0.1, rel=1e-14)
    psi = _psi(scale=0.5)
    torch.testing.assert_close(
        b.log_value(psi).detach(), fixed.log_value(psi), rtol=0, atol=1e-12 * 150
    )
    assert {n for n, _ in b.named_parameters()} == {
        "log_eps_min",
        "log_eps_gap",
        "lam_raw",
    }
    assert not list(fixed.parameters())


@pytest.mark.parametrize("cls", [tb.ExpEpsilon, tb.BoundedExpEpsilon])
def test_learnable_lambda_zero_starts_where_adam_can_move_it(cls):
    e = cls(1.0, 0.0, learnable=True)
    assert _f(e.lam) == pytest.approx(LEARNABLE_LAM_START, rel=1e-12)
    assert cls(1.0, 0.0).lam.item() == 0.0  # fixed: exactly what was passed
    opt = torch.optim.Adam([e.lam_raw], lr=0.1)
    for _ in range(100):
        opt.zero_grad()
        (-1e-3 * e.lam).backward()  # a weak pull towards larger λ
        opt.step()
    assert _f(e.lam) > 0.5


# --- every raw value is valid (hypothesis) -------------------------------------

RAW = st.floats(-1e3, 1e3) | st.sampled_from([-1e6, -745.0, -40.0, 0.0, 40.0, 1e6])
PSI = st.lists(st.floats(-1e3, 1e3), min_size=1, max_size=16)


def _set(module, **raw):
    with torch.no_grad():
        for name, v in raw.items():
            getattr(module, name).copy_(torch.as_tensor(v, dtype=F64))


def _autograd_log_derivative(e, psi):
    p = psi.clone().requires_grad_(True)
    (d,) = torch.autograd.grad(e.log_value(p).sum(), p)
    return d


@settings(max_examples=150, deadline=None)
@given(lam_raw=RAW, log_eps0=st.floats(-50, 50), psi=PSI)
def test_every_exp_parameter_is_valid(lam_raw, log_eps0, psi):
    e = tb.ExpEpsilon(learnable=True)
    _set(e, lam_raw=lam_raw, log_eps0=log_eps0)
    psi = torch.tensor(psi, dtype=F64)
    lv, d = e.log_value(psi).detach(), e.log_derivative(psi).detach()
    assert _f(e.lam) >= 0 and e.never_increases()
    assert bool(torch.isfinite(lv).all()) and bool(torch.isfinite(d).all())
    assert bool((d <= 0).all())
    torch.testing.assert_close(d, _autograd_log_derivative(e, psi), rtol=1e-12, atol=0)
    e.check_finite()


@settings(max_examples=150, deadline=None)
@given(
    lam_raw=RAW,
    log_eps_min=st.floats(-30, 30),
    log_eps_gap=RAW,
    psi=PSI,
)
def test_every_bounded_parameter_is_valid(lam_raw, log_eps_min, log_eps_gap, psi):
    e = tb.BoundedExpEpsilon(learnable=True)
    _set(e, lam_raw=lam_raw, log_eps_min=log_eps_min, log_eps_gap=log_eps_gap)
    psi = torch.tensor(psi, dtype=F64)
    lv, d = e.log_value(psi).detach(), e.log_derivative(psi).detach()
    lam = _f(e.lam)
    assert lam >= 0 and e.never_increases()
    assert bool(torch.isfinite(lv).all()) and bool(torch.isfinite(d).all())
    assert bool((d <= 0).all()) and bool((d >= -lam * (1 + 1e-12)).all())
    assert bool((lv >= log_eps_min).all())  # ε ≥ ε_min
    assert _f(e.eps_min) > 0
    if log_eps_gap - log_eps_min > -30:  # else ε_0 - ε_min is below float64 rounding
        assert _f(e.eps_min) < _f(e.eps0)
    else:
        assert _f(e.eps_min) <= _f(e.eps0)
    # ε is non-increasing along sorted ψ
    _assert_non_increasing(e, psi)
    moderate = psi[(psi * lam).abs() < 500]
    if moderate.numel():
        torch.testing.assert_close(
            e.log_derivative(moderate).detach(),
            _autograd_log_derivative(e, moderate),
            rtol=1e-9,
            atol=1e-300,
        )


def _assert_non_increasing(e, psi):
    """``log ε`` non-increasing along the distinct sorted ``ψ``, up to two ulps:
    torch's vectorised kernels round the same input one ulp apart depending on
    its position in the batch (equal ψ gave log ε 2.8e-17 apart at 0.25)."""
    s = torch.unique(psi)  # sorted
    lv = e.log_value(s).detach()
    ulps = 2 * torch.finfo(lv.dtype).eps * lv.abs().clamp(min=1.0)
    assert bool((lv.diff() <= ulps[1:]).all())


def _spline_from(log_amplitudes, log_eps_min, width, centres):
    e = MonotoneSigmoidEpsilon(sorted(centres), 1.0, 1.0, width=width)
    _set(e, log_amplitudes=log_amplitudes, log_eps_min=log_eps_min)
    return e


SPLINE = dict(
    log_amplitudes=st.lists(RAW, min_size=4, max_size=4),
    log_eps_min=st.floats(-30, 30),
    width=st.floats(1e-3, 10.0),
    centres=st.lists(st.floats(-10, 10), min_size=4, max_size=4, unique=True).filter(
        lambda c: min(abs(a - b) for a in c for b in c if a != b) > 1e-6
    ),
)


@settings(max_examples=150, deadline=None)
@given(**SPLINE, psi=PSI)
def test_every_spline_parameter_is_valid(
    log_amplitudes, log_eps_min, width, centres, psi
):
    e = _spline_from(log_amplitudes, log_eps_min, width, centres)
    assert e.never_increases()
    for dtype, big in ((F64, 1e300), (torch.float32, 1e30)):
        p = torch.tensor([*psi, -big, big], dtype=dtype)
        lv, d = e.log_value(p).detach(), e.log_derivative(p).detach()
        assert lv.dtype == dtype and d.dtype == dtype
        assert bool(torch.isfinite(lv).all()) and bool(torch.isfinite(d).all())
        assert bool((lv >= torch.tensor(log_eps_min, dtype=dtype)).all())
        assert bool((d <= 0).all()) and bool((d >= -(1 + 1e-5) / width).all())
        _assert_non_increasing(e, p)
    psi = torch.tensor(psi, dtype=F64)
    torch.testing.assert_close(
        e.log_derivative(psi).detach(),
        _autograd_log_derivative(e, psi),
        rtol=1e-9,
        atol=1e-12 / width,
    )


def test_spline_derivative_matches_finite_differences():
    e = MonotoneSigmoidEpsilon([-0.5, 0.0, 0.3, 1.0], [0.5, 2.0, 0.1, 1.0], 0.05)
    with torch.no_grad():
        e.log_amplitudes.add_(torch.tensor([0.3, -0.2, 0.1, 0.0], dtype=F64))
    psi = torch.linspace(-2, 2, 41, dtype=F64)
    h = 1e-6
    fd = (e.value(psi + h) - e.value(psi - h)).detach() / (2 * h)
    d = e.derivative(psi).detach()
    torch.testing.assert_close(d, fd, rtol=1e-6, atol=1e-9)
    assert bool((d < 0).all())
    # the closed form: ε = ε_min + Σ a_j σ((c_j - ψ)/s)
    a, c = e.amplitudes.detach(), e.centres
    ref = 0.05 + (a * torch.sigmoid((c - psi.unsqueeze(-1)) / e.width)).sum(-1)
    torch.testing.assert_close(e.value(psi).detach(), ref, rtol=1e-14, atol=0)


def test_spline_float32_agrees_with_float64():
    e = MonotoneSigmoidEpsilon([0.0, 0.1, 0.2, 0.4], 0.3, 0.1, width=0.05)
    psi = _psi(scale=0.5)
    torch.testing.assert_close(
        e.log_value(psi.float()).double(), e.log_value(psi), rtol=2e-6, atol=2e-6
    )
    torch.testing.assert_close(
        e.log_derivative(psi.float()).double(),
        e.log_derivative(psi),
        rtol=1e-4,
        atol=1e-4,
    )


@pytest.mark.parametrize(
    "kwargs, match",
    [
        (dict(centres=[]), "centres"),
        (dict(centres=[0.0, 0.0]), "centres"),
        (dict(centres=[1.0, 0.0]), "centres"),
        (dict(centres=[0.0, float("nan")]), "centres"),
        (dict(centres=[0.0, 1.0], amplitudes=[1.0, 0.0]), "amplitudes"),
        (dict(centres=[0.0, 1.0], amplitudes=[1.0, 2.0, 3.0]), "amplitudes"),
        (dict(centres=[0.0, 1.0], eps_min=0.0), "eps_min"),
        (dict(centres=[0.0, 1.0], width=-1.0), "width"),
    ],
)
def test_spline_rejects_bad_arguments(kwargs, match):
    with pytest.raises(ConfigurationError, match=match):
        MonotoneSigmoidEpsilon(**kwargs)


def test_spline_fit_follows_a_bounded_exponential():
    target = tb.BoundedExpEpsilon(1.0, 10.0, 0.1)
    centres = torch.linspace(-0.3, 1.0, 27, dtype=F64).tolist()
    e = MonotoneSigmoidEpsilon.fit(target, centres, width=0.025)
    psi = torch.linspace(-0.3, 1.0, 1001, dtype=F64)
    err = (e.value(psi) / target.value(psi) - 1).abs().max()
    assert _f(err) < 0.01
    assert _f(e.eps_min) == pytest.approx(0.1, rel=1e-14)
    assert e.learnable and e.never_increases()


# --- an optimiser pushed against every bound stays valid ----------------------


def _assert_valid(e, psi):
    lv, d = e.log_value(psi).detach(), e.log_derivative(psi).detach()
    assert bool(torch.isfinite(lv).all()) and bool(torch.isfinite(d).all())
    assert bool((d <= 0).all()) and e.never_increases()
    e.check_finite()


def test_adam_against_exp_bounds():
    e = tb.ExpEpsilon(1.0, 0.5, learnable=True)
    opt = torch.optim.Adam(e.parameters(), lr=0.1)
    psi = _psi(scale=0.5)
    for _ in range(300):
        opt.zero_grad()
        (e.lam + e.log_eps0).backward()  # rewards λ → -∞ and ε_0 → 0
        opt.step()
        assert _f(e.lam) >= 0
        _assert_valid(e, psi)
    assert _f(e.lam) < 0.01 * 0.5  # it was pushed hard against λ = 0


def test_adam_against_bounded_bounds():
    e = tb.BoundedExpEpsilon(1.0, 10.0, 0.1, learnable=True)
    opt = torch.optim.Adam(e.parameters(), lr=0.1)
    psi = _psi(scale=0.5)
    for _ in range(300):
        opt.zero_grad()
        # rewards λ → -∞ and ε_min → ε_0 (the former storage then made ε NaN)
        (e.lam + e.log_eps0 - e.log_eps_min).backward()
        opt.step()
        assert _f(e.lam) >= 0
        assert 0 < _f(e.eps_min) < _f(e.eps0)
        _assert_valid(e, psi)
        assert bool((e.log_value(psi) >= e.log_eps_min).all())
    assert _f(e.eps0) / _f(e.eps_min) - 1 < 0.01 * 9.0  # from ε_0/ε_min = 10


def test_adam_against_spline_bounds():
    e = MonotoneSigmoidEpsilon(torch.linspace(-1, 1, 9).tolist(), 0.5, 0.1)
    opt = torch.optim.Adam(e.parameters(), lr=0.2)
    psi = _psi(scale=1.0)
    for _ in range(200):
        opt.zero_grad()
        # rewards ε increasing in ψ and ε → 0
        (e.log_derivative(psi).sum() * -1 + e.log_value(psi).mean()).backward()
        opt.step()
        _assert_valid(e, psi)
        assert bool((e.log_value(psi) >= e.log_eps_min).all())


def test_adam_through_gp_p_hocbf_keeps_the_shrink_valid(toys):
    """The user-level failure: λ pushed negative through the filter's rows used
    to reach ∂γ_2/∂ψ_1 ≥ 1 and raise; now every step is valid."""
    for shrink_order in (0, 1):
        eps = tb.BoundedExpEpsilon(1.0, 3.0, 0.1, learnable=True)
        m = tm.GPPHOCBF(
            lambda x: 1.5 * (x[..., 0] - 0.4),
            toys.Integrator1D(2),
            toys.StubGP(),
            (2.0, 3.0),
            ETA,
            eps,
            shrink_order,
        )
        x = _psi(32, scale=1.0).reshape(16, 2)
        opt = torch.optim.Adam(eps.parameters(), lr=0.2)
        for _ in range(100):
            opt.zero_grad()
            A, b, _, _ = m.constraints(x)
            (
                eps.lam + eps.log_eps0 - eps.log_eps_min + 1e-3 * b.pow(2).mean()
            ).backward()
            opt.step()
            assert bool(torch.isfinite(A).all()) and bool(torch.isfinite(b).all())
            eps.check_finite()
        assert _f(eps.lam) < 0.05 * 3.0


# --- state_dict round trip -----------------------------------------------------


def _trained(e, steps=5):
    opt = torch.optim.Adam(e.parameters(), lr=0.05)
    psi = _psi(scale=0.5)
    for _ in range(steps):
        opt.zero_grad()
        (e.log_value(psi) - 0.3 * psi).pow(2).mean().backward()
        opt.step()
    return e


@pytest.mark.parametrize(
    "make",
    [
        lambda: tb.ConstantEpsilon(0.7, learnable=True),
        lambda: tb.ExpEpsilon(0.7, 2.0, learnable=True),
        lambda: tb.BoundedExpEpsilon(0.7, 2.0, 0.05, learnable=True),
        lambda: MonotoneSigmoidEpsilon([-0.5, 0.0, 0.5], [0.2, 0.3, 0.4], 0.05),
    ],
)
def test_state_dict_round_trip(make):
    e = _trained(make())
    buf = io.BytesIO()
    torch.save(e.state_dict(), buf)
    buf.seek(0)
    fresh = make()
    fresh.load_state_dict(torch.load(buf))
    psi = _psi()
    assert torch.equal(fresh.log_value(psi), e.log_value(psi))
    assert torch.equal(fresh.log_derivative(psi), e.log_derivative(psi))


def test_learnable_state_dict_does_not_load_silently_into_fixed():
    learnt = _trained(tb.ExpEpsilon(0.7, 2.0, learnable=True))
    with pytest.raises(RuntimeError, match="lam"):
        tb.ExpEpsilon(0.7, 2.0).load_state_dict(learnt.state_dict())


# --- check_finite ---------------------------------------------------------------


@pytest.mark.parametrize(
    "make, attr, match",
    [
        (
            lambda: tb.ExpEpsilon(1.0, 2.0, learnable=True),
            "lam_raw",
            r"`epsilon\.lam_raw` \(it sets λ = softplus\(lam_raw\)\) is nan; "
            r"expected a finite value",
        ),
        (
            lambda: tb.BoundedExpEpsilon(1.0, 2.0, 0.1, learnable=True),
            "log_eps_gap",
            r"`epsilon\.log_eps_gap` \(it sets log\(ε_0 - ε_min\)\) is nan",
        ),
        (lambda: tb.ConstantEpsilon(1.0, learnable=True), "log_eps0", "log_eps0"),
        (
            lambda: MonotoneSigmoidEpsilon([0.0, 1.0, 2.0]),
            "log_amplitudes",
            r"`epsilon\.log_amplitudes` .* holds 1 non-finite entries \(first: nan\)",
        ),
    ],
)
def test_check_finite_names_the_parameter(make, attr, match):
    e = make()
    e.check_finite()
    assert bool(e.all_finite())
    with torch.no_grad():
        getattr(e, attr).view(-1)[-1] = float("nan")
    assert not bool(e.all_finite())
    with pytest.raises(NonFiniteError, match=match):
        e.check_finite()


def test_check_finite_reports_inf_of_a_fixed_buffer():
    e = tb.ExpEpsilon(1.0, 2.0)
    with torch.no_grad():
        e.lam_fixed.fill_(float("inf"))
    with pytest.raises(NonFiniteError, match=r"`eps\.lam_fixed` \(it sets λ\) is inf"):
        e.check_finite("eps")


def test_fixed_lambda_edited_negative_is_not_called_monotone():
    # fixed instances hold λ itself; an in-place edit is the one way to a λ < 0
    e = tb.ExpEpsilon(1.0, 2.0)
    assert e.never_increases()
    with torch.no_grad():
        e.lam_fixed.fill_(-1.0)
    assert not e.never_increases()


def test_repr_shows_values_and_learnable():
    assert repr(tb.ExpEpsilon(0.5, 2.0)) == "ExpEpsilon(eps0=0.5, lam=2)"
    assert "learnable=True" in repr(tb.BoundedExpEpsilon(1.0, 2.0, 0.1, learnable=True))
    assert "eps_min=0.1" in repr(tb.BoundedExpEpsilon(1.0, 2.0, 0.1))
    assert "K=3" in repr(MonotoneSigmoidEpsilon([0.0, 1.0, 2.0]))
