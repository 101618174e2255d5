"""What the filter checks and reports on every call: non-finite inputs and
parameters, mixed dtypes, inference mode, the grad-mode path, solver fallbacks,
uncertified answers, repaired rows, warnings at the caller's line."""

from __future__ import annotations

import warnings

import pytest
import torch

import torchcbf as tc
from torchcbf.errors import (
    FallbackWarning,
    InfeasibleQPWarning,
    NonFiniteError,
    NumericalWarning,
    ShapeError,
)

f64 = torch.float64


def _gp(seed: int = 0, M: int = 40) -> tc.DisturbanceGP:
    g = torch.Generator().manual_seed(seed)
    X = torch.randn(M, 4, generator=g, dtype=f64)
    Y = 0.1 * torch.sin(X[:, :2])
    return tc.DisturbanceGP(X, Y, lengthscale=1.0, noise_bound=0.01, rkhs_bound=1.0)


def _filter(toys, gp=None, epsilon=None, *, u_lim=5.0, alphas=(2.0, 2.0)):
    sys = toys.DoubleIntegrator2D()
    h = tc.Barrier(lambda x: (x[..., :2] ** 2).sum(-1) - 0.5**2)
    gp = _gp() if gp is None else gp
    cbf = tc.GPPHOCBF(h, sys, gp, alphas=alphas, eta_bar=0.2, epsilon=epsilon)
    return tc.SafetyFilter([cbf], u_min=-u_lim, u_max=u_lim)


def _states(B: int, seed: int = 1) -> torch.Tensor:
    g = torch.Generator().manual_seed(seed)
    p = 0.8 + 0.4 * torch.rand(B, 2, generator=g, dtype=f64)
    v = -1.5 * p + 0.2 * torch.randn(B, 2, generator=g, dtype=f64)  # towards it
    return torch.cat([p, v], -1)


def test_non_finite_state_raises_on_every_call(toys):
    filt = _filter(toys)
    x, u = _states(8), torch.zeros(8, 2, dtype=f64)
    filt(x, u)  # the first, validated call
    for _ in range(3):  # later calls too, each time
        bad = x.clone()
        bad[3, 1] = float("nan")
        with pytest.raises(NonFiniteError, match=r"`x` holds 1 .*index \(3, 1\)"):
            filt(bad, u)
        bad_u = u.clone()
        bad_u[5, 0] = float("inf")
        with pytest.raises(NonFiniteError, match=r"`u_nom` .*index \(5, 0\): inf"):
            filt(x, bad_u)
    # constraints() on its own checks too
    with pytest.raises(NonFiniteError, match="`x`"):
        filt.constraint_modules[0].constraints(bad)


def test_non_finite_parameter_raises_naming_it(toys):
    eps = tc.ExpEpsilon(1.0, 0.5, learnable=True)
    filt = _filter(toys, epsilon=eps)
    x, u = _states(4), torch.zeros(4, 2, dtype=f64)
    filt(x, u)
    with torch.no_grad():
        for p in eps.parameters():
            p.fill_(float("nan"))
            break
    with pytest.raises(NonFiniteError, match=r"GPPHOCBF\.epsilon\."):
        filt(x, u)


def test_mixed_dtypes_refused(toys):
    filt = _filter(toys)
    x = _states(4)
    with pytest.raises(TypeError, match="`u_nom` of the dtype and device of `x`"):
        filt(x, torch.zeros(4, 2, dtype=torch.float32))


def test_inference_mode_equals_no_grad(assert_close, toys):
    filt = _filter(toys)
    x, u = _states(16), torch.zeros(16, 2, dtype=f64)
    with torch.no_grad():
        ref, ref_info = filt(x, u)
    with torch.inference_mode():
        out, info = filt(x, u)
    assert_close(out, ref, "exact")
    assert torch.equal(info.feasible, ref_info.feasible)


def test_gp_parameters_do_not_force_a_graph(toys):
    """GPyTorch's raw_lengthscale requires grad but the mean never reads it:
    a grad-mode call with plain inputs needs no graph (the compiled step
    applies); a learnable gain does need one."""
    gp = _gp()
    assert any(p.requires_grad for p in gp.parameters())
    filt = _filter(toys, gp)
    cbf = filt.constraint_modules[0]
    x = _states(4)
    assert torch.is_grad_enabled()
    assert not cbf.needs_graph(x)
    assert not any(p.requires_grad for _, p in cbf.row_parameters())
    assert cbf.needs_graph(x.requires_grad_(True))
    learn = tc.GPPHOCBF(
        cbf.h,
        cbf.system,
        gp,
        alphas=(tc.Linear(2.0, learnable=True), 2.0),
        eta_bar=0.2,
    )
    assert learn.needs_graph(x.detach())


def test_wrong_state_size_names_x(toys):
    filt = _filter(toys)
    with pytest.raises(ShapeError, match=r"`x`.*\(3, 5\)"):
        filt(torch.zeros(3, 5, dtype=f64), torch.zeros(3, 2, dtype=f64))


def test_gp_on_another_input_size_names_the_gp(toys):
    g = torch.Generator().manual_seed(0)
    X = torch.randn(30, 2, generator=g, dtype=f64)  # trained on p alone
    gp = tc.DisturbanceGP(X, 0.1 * X, noise_bound=0.01, rkhs_bound=1.0)
    filt = _filter(toys, gp)
    with pytest.raises(ShapeError, match="GP of GPPHOCBF takes inputs of size 2"):
        filt(_states(3), torch.zeros(3, 2, dtype=f64))


def test_second_order_without_D_says_to_define_D():
    class Arm(tc.ControlAffineSystem):
        second_order = True
        nq = 2

        def __init__(self):
            super().__init__(4, 2)

        def f(self, x):
            return torch.cat([x[..., 2:], torch.zeros_like(x[..., 2:])], -1)

        def g(self, x):
            gx = torch.zeros(4, 2, dtype=x.dtype)
            gx[2:] = torch.eye(2, dtype=x.dtype)
            return gx.expand(*x.shape[:-1], 4, 2)

    h = tc.Barrier(lambda x: (x[..., :2] ** 2).sum(-1) - 0.25, position_only=True)
    filt = tc.SafetyFilter([tc.HOCBF(h, Arm(), alphas=(1.0, 1.0))], u_min=-1, u_max=1)
    with pytest.raises(tc.errors.ConfigurationError, match=r"define Arm\.D\(x\)"):
        filt(_states(2), torch.zeros(2, 2, dtype=f64))


def test_infeasible_warning_points_at_the_caller_once_per_line(toys):
    filt = _filter(toys, u_lim=0.01)
    x, u = _states(8), torch.zeros(8, 2, dtype=f64)
    filt(x, u)
    with warnings.catch_warnings(record=True) as caught:
        warnings.simplefilter("default")
        for _ in range(3):
            _, info = filt(x, u)  # one call site, three calls
    infeasible = [w for w in caught if w.category is InfeasibleQPWarning]
    assert len(infeasible) == 1
    assert infeasible[0].filename == __file__
    assert "info.slack" in str(infeasible[0].message)
    assert 0 < info.infeasible_fraction <= 1
    assert info.infeasible_fraction == float((~info.feasible).double().mean())


def test_training_through_the_filter_sees_infeasibility_and_a_slack_gradient(toys):
    """Where the QP is infeasible the command is a box corner (no gradient in
    u_nom), but the slack is differentiable in the learnable gains: a loss on
    it moves them and lowers the infeasible fraction."""
    k1 = tc.Linear(5.0, learnable=True)
    k2 = tc.Linear(10.0, learnable=True)
    sys = toys.DoubleIntegrator2D()
    h = tc.Barrier(lambda x: (x[..., :2] ** 2).sum(-1) - 0.5**2)
    cbf = tc.GPPHOCBF(h, sys, _gp(), alphas=(k1, k2), eta_bar=0.2)
    filt = tc.SafetyFilter([cbf], u_min=-0.3, u_max=0.3, warn_infeasible=False)
    x, u_nom = _states(64), torch.zeros(64, 2, dtype=f64)
    opt = torch.optim.Adam(filt.parameters(), lr=0.05)
    fractions = []
    for _ in range(40):
        u, info = filt(x, u_nom.requires_grad_(True))
        fractions.append(info.infeasible_fraction)
        loss = info.slack.sum()
        opt.zero_grad()
        loss.backward()
        if info.infeasible_fraction > 0:  # the slack carries a gradient
            assert float(k1.log_k.grad.abs() + k2.log_k.grad.abs()) > 0
        opt.step()
    assert fractions[0] > 0.3
    assert fractions[-1] < 0.5 * fractions[0]


def _many_rows(B: int, r: int, seed: int):
    g = torch.Generator().manual_seed(seed)
    A = torch.randn(B, r, 3, generator=g, dtype=f64)
    b = torch.randn(B, r, generator=g, dtype=f64) + 2.0
    return A, b


class FixedRows(torch.nn.Module):
    def __init__(self, A, b):
        super().__init__()
        self.A, self.b = A, b

    def constraints(self, x):
        return self.A, self.b, {}


def test_several_infeasible_rows_are_certified_by_the_exact_backend():
    # the many-row solver proves infeasibility (Farkas) itself: no fallback
    A, b = _many_rows(6, 3, 0)
    filt = tc.SafetyFilter(
        [FixedRows(A, b + 10.0)], u_min=-1.0, u_max=1.0, backend="exact",
        warn_infeasible=False,
    )  # fmt: skip
    x, u = torch.zeros(6, 1, dtype=f64), torch.zeros(6, 3, dtype=f64)
    with warnings.catch_warnings(record=True) as caught:
        warnings.simplefilter("always")
        _, info = filt(x, u)
    assert bool((~info.feasible).all()) and bool(info.certified.all())
    assert not bool(info.fallback.any())
    assert not [w for w in caught if w.category is FallbackWarning]


def test_exact_to_qpth_fallback_is_flagged_and_warned(monkeypatch):
    # an answer the many-row solver cannot certify goes to checked qpth,
    # flagged per element and warned
    import torchcbf.qp.many_rows as many_rows

    real = many_rows.solve_many_rows

    def uncertified(*args, **kwargs):
        sol = real(*args, **kwargs)
        return sol._replace(certified=torch.zeros_like(sol.certified))

    monkeypatch.setattr(many_rows, "solve_many_rows", uncertified)
    A, b = _many_rows(6, 3, 0)
    b = b + 10.0
    filt = tc.SafetyFilter([FixedRows(A, b)], u_min=-1.0, u_max=1.0, backend="exact")
    x, u = torch.zeros(6, 1, dtype=f64), torch.zeros(6, 3, dtype=f64)
    with warnings.catch_warnings(record=True) as caught:
        warnings.simplefilter("always")
        _, info = filt(x, u)
    assert bool((~info.feasible).all())
    assert bool(info.fallback.all())
    assert any(w.category is FallbackWarning for w in caught)
    # feasible one-row problems: certified, no fallback, no warning
    filt1 = tc.SafetyFilter([FixedRows(A[:, :1], b[:, :1] - 12.0)], u_min=-9, u_max=9)
    with warnings.catch_warnings(record=True) as caught:
        warnings.simplefilter("always")
        _, info1 = filt1(x, u)
    assert bool(info1.certified.all()) and not bool(info1.fallback.any())
    assert not [w for w in caught if issubclass(w.category, NumericalWarning)]


def test_unformable_rows_are_flagged():
    # ε underflows to 0 at large ψ: the row cannot be formed → 0·u ≥ 1, flagged
    huge = torch.full((1,), 1e308, dtype=f64)
    A = torch.tensor([[[float("inf"), 0.0, 0.0]]], dtype=f64)
    filt = tc.SafetyFilter([FixedRows(A, huge)], u_min=-1.0, u_max=1.0)
    from torchcbf.rows import normalise_rows_flagged

    An, bn, repaired = normalise_rows_flagged(A[:, 0], huge)
    assert bool(repaired.all()) and float(bn) == 1.0
    An, bn, repaired = normalise_rows_flagged(
        torch.tensor([[1e-300, 0.0, 0.0]], dtype=f64), torch.tensor([1e300], dtype=f64)
    )
    assert bool(repaired.all())  # |b| / ‖A‖ beyond sqrt(max): capped
    del filt


def test_a_capped_row_sends_no_nan_into_the_batch_gradients():
    # ISSf deep inside the safe set: ε = e^-505 scales the row to a norm whose
    # square underflows and its |b| is capped; the quotient rule would send
    # 0·inf = NaN into x's and ε's gradients for the whole batch
    from torchcbf.systems import DoubleIntegrator

    class ZeroMean:
        def mean(self, x):
            return torch.zeros(*x.shape[:-1], 1, dtype=x.dtype)

    h = tc.Barrier(lambda x: 1.0 - x[..., 0])
    eps = tc.ExpEpsilon(1.0, 5.0, learnable=True)
    cbf = tc.ISSfHOCBF(
        h, DoubleIntegrator(), ZeroMean(), alphas=(1.0, 2.0), epsilon=eps
    )
    filt = tc.SafetyFilter([cbf], u_min=-5.0, u_max=5.0, warn_infeasible=False)
    x = torch.tensor([[-100.0, 0.0], [0.5, 1.0]], dtype=f64, requires_grad=True)
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", NumericalWarning)
        u, info = filt(x, torch.tensor([[2.0], [1.0]], dtype=f64))
    assert info.rows_repaired.tolist() == [True, False]
    (u.sum() + info.slack.sum()).backward()
    assert torch.isfinite(x.grad).all() and x.grad[0].abs().sum() == 0.0
    grads = [p.grad for p in filt.parameters()]
    assert grads and all(bool(torch.isfinite(g).all()) for g in grads)
    # the other element's gradient is the one it has alone
    x1 = x.detach()[1:].clone().requires_grad_(True)
    u1, info1 = filt(x1, torch.tensor([[1.0]], dtype=f64))
    (u1.sum() + info1.slack.sum()).backward()
    assert torch.allclose(x.grad[1], x1.grad[0], rtol=1e-12, atol=0.0)


def test_repaired_rows_reach_filter_info(toys):
    # a barrier whose value overflows the row: inf in b
    sys = toys.DoubleIntegrator2D()
    h = tc.Barrier(lambda x: 1e200 * (x[..., :2] ** 2).sum(-1) - 1.0)
    cbf = tc.HOCBF(h, sys, alphas=(1e200, 1e200))
    filt = tc.SafetyFilter([cbf], u_min=-1.0, u_max=1.0)
    x = _states(4)
    with warnings.catch_warnings(record=True) as caught:
        warnings.simplefilter("always")
        _, info = filt(x, torch.zeros(4, 2, dtype=f64))
    assert bool(info.rows_repaired.all())
    assert bool((~info.feasible).all())
    assert any(
        w.category is NumericalWarning and "rows_repaired" in str(w.message)
        for w in caught
    )
    with pytest.warns(InfeasibleQPWarning):
        filt(x, torch.zeros(4, 2, dtype=f64))


@pytest.mark.slow
def test_compiled_filter_in_grad_mode_takes_the_compiled_step(assert_close, toys):
    filt = _filter(toys)
    x, u = _states(8), torch.zeros(8, 2, dtype=f64)
    with torch.no_grad():
        ref, _ = filt(x, u)
    filt.compile()
    with warnings.catch_warnings():
        warnings.simplefilter("error", FallbackWarning)
        out, info = filt(x, u)  # grad mode on, nothing requires grad
    assert info.path == "compiled"
    assert_close(out, ref)
    bad = x.clone()
    bad[0, 0] = float("nan")
    with pytest.raises(NonFiniteError, match="`x`"):
        filt(bad, u)
    with pytest.warns(FallbackWarning, match="gradient is needed"):
        _, info = filt(x, u.requires_grad_(True))
    assert info.path == "eager"


@pytest.mark.slow
def test_exported_filter_raises_on_a_non_finite_state(toys):
    filt = _filter(toys)
    x, u = _states(4), torch.zeros(4, 2, dtype=f64)
    step = filt.export(x, u)
    out, info = step(x, u)
    assert info.path == "exported"
    for _ in range(2):
        bad = x.clone()
        bad[2, 3] = float("nan")
        with pytest.raises(NonFiniteError, match=r"`x` .*index \(2, 3\)"):
            step(bad, u)
        bad_u = u.clone()
        bad_u[1, 1] = float("nan")
        with pytest.raises(NonFiniteError, match="`u_nom`"):
            step(x, bad_u)


def test_panda_gp_p_hocbf_needs_no_graph_in_grad_mode():
    """The audit's case: the scenario's GP-P-HOCBF filter on the Panda, called
    in grad mode as the README calls it, keeps no graph (so a compiled filter
    takes its compiled step) and returns a command without a grad_fn."""
    from torchcbf.experiments.config import FrankaScenario, MethodSpec
    from torchcbf.experiments.franka import build_filter

    panda = tc.robots.Panda()
    g = torch.Generator().manual_seed(0)
    X = torch.randn(30, 14, generator=g, dtype=f64)
    gp = tc.DisturbanceGP(X, 0.1 * X[:, :7], noise_bound=0.02, rkhs_bound=2.0)
    spec = MethodSpec("gp-p-hocbf", "gp-p-hocbf", lam=0.0, shrink_order=1)
    filt = build_filter(spec, FrankaScenario(), panda, gp, 3.0)
    cbf = filt.constraint_modules[0]
    q0 = torch.tensor(FrankaScenario().q0, dtype=f64)
    x = torch.cat([q0, torch.zeros(7, dtype=f64)]).expand(4, 14).clone()
    filt(x, torch.zeros(4, 7, dtype=f64))  # validated
    assert torch.is_grad_enabled() and not cbf.needs_graph(x)
    u, info = filt(x, torch.zeros(4, 7, dtype=f64))
    assert u.grad_fn is None and info.path == "eager"
