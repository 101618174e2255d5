"""One-row solver: equal to the general exact path, qpth and bisection; gradients.

The general path (``one_row=False``) is the reference: flatten, screen, dual
breakpoint root, closed form on the active set. The one-row solver must match
it to 1e-10 on values and gradients, whatever the problem looks like.
"""

from __future__ import annotations

import pytest
import torch
from problems import U_MAX, random_problems, ref_one_row

from torchcbf.errors import ConfigurationError, NonFiniteError, ShapeError
from torchcbf.qp import one_row as one_row_module
from torchcbf.qp import solve_cbf_qp
from torchcbf.qp.solve import make_box, solve_cbf_qp_with_report, solve_in_box

f64 = torch.float64


def _hard_problems(B, s, seed):
    """Random rows with zero entries (±0), zero rows, row scales over two decades,
    nominals on their bounds, zero-width boxes and infeasible rows."""
    g = torch.Generator().manual_seed(seed)
    A = torch.randn(B, 1, s, generator=g, dtype=f64)
    A = A * (torch.rand(B, 1, s, generator=g) > 0.25)
    A = torch.where(torch.rand(B, 1, s, generator=g) < 0.1, -0.0, A)
    A[torch.rand(B, generator=g) < 0.05] = 0.0
    A = A * 10 ** (2 * torch.rand(B, 1, 1, generator=g, dtype=f64) - 1)
    lo = -0.5 - 3 * torch.rand(B, s, generator=g, dtype=f64)
    hi = lo + 4 * torch.rand(B, s, generator=g, dtype=f64)
    hi = torch.where(torch.rand(B, s, generator=g) < 0.05, lo, hi)  # lb = ub
    u = 4 * torch.randn(B, s, generator=g, dtype=f64)
    on = torch.rand(B, s, generator=g)
    u = torch.where(on < 0.05, lo, torch.where(on > 0.95, hi, u))
    b = 3 * torch.randn(B, 1, generator=g, dtype=f64)
    return u, A, b, lo, hi


def _both(*args, **kw):
    fast, rf = solve_cbf_qp_with_report(*args, backend="exact", **kw)
    ref, rr = solve_cbf_qp_with_report(*args, backend="exact", one_row=False, **kw)
    return fast, ref, rf, rr


def _assert_same(assert_close, fast, ref, tol="tight"):
    assert torch.equal(fast.feasible, ref.feasible)
    assert fast.u.shape == ref.u.shape and fast.u.dtype == ref.u.dtype
    assert fast.slack.shape == ref.slack.shape and fast.slack.dtype == ref.slack.dtype
    assert_close(fast.u, ref.u, tol)
    assert_close(fast.slack, ref.slack, tol)


@pytest.fixture(params=["direct", "clamped"])
def value_form(request, monkeypatch):
    """Run a test with each of the two forms of ``aᵀu(ν)`` at the breakpoints."""
    monkeypatch.setattr(
        one_row_module, "_SMALL", 10**12 if request.param == "direct" else 0
    )
    return request.param


@pytest.mark.parametrize("s", [1, 2, 7, 12])
@pytest.mark.parametrize("rho", [1.0, 1e6])
def test_equals_general_path(s, rho, value_form, assert_close):
    for seed in range(4):
        u, A, b, lo, hi = _hard_problems(400, s, seed + 10 * s)
        fast, ref, rf, rr = _both(u, A, b, lo, hi, slack_penalty=rho)
        _assert_same(assert_close, fast, ref)
        assert rf.n_active == rr.n_active and rf.n_active > 100
        assert torch.equal(rf.reliable, rr.reliable)
        assert 20 < int((~fast.feasible).sum()) < 300
        box = (fast.u >= lo) & (fast.u <= hi)
        assert bool(box.all()) and bool(torch.isfinite(fast.u).all())


def test_equals_bisection_and_qpth(assert_close):
    u_nom, A, b, _ = random_problems(1500, 1, seed=31)
    sol = solve_cbf_qp(u_nom, A, b, -U_MAX, U_MAX, backend="exact")
    assert_close(sol.u, ref_one_row(u_nom, A[:, 0], b[:, 0]), 1e-9)
    u_nom, A, b, bad = random_problems(300, 1, seed=32, infeasible_frac=0.3)
    sol = solve_cbf_qp(u_nom, A, b, -U_MAX, U_MAX, backend="exact")
    qp = solve_cbf_qp(u_nom, A, b, -U_MAX, U_MAX, backend="qpth")
    assert torch.equal(sol.feasible, ~bad) and torch.equal(qp.feasible, ~bad)
    assert_close(sol.u[~bad], qp.u[~bad], 1e-6)  # qpth: an interior point
    assert_close(sol.u[bad], qp.u[bad], 1e-5)
    assert_close(sol.slack, qp.slack, 1e-5)


def test_broadcast_and_unbatched_shapes(value_form, assert_close):
    u, A, b, lo, hi = _hard_problems(24, 7, 3)
    cases = [
        (u.view(4, 6, 7), A.view(4, 6, 1, 7), b.view(4, 6, 1), lo.amin(0), hi[0]),
        (u[0], A, b, lo.amin(0), hi.amax(0)),  # one nominal, many rows
        (u, A[0], b, lo, hi),  # one row for all
        (u, A, b[0], lo.amin(0), hi),  # one b, per-element upper bound
        (u[0], A[0], b[0], lo[0], hi[0]),  # unbatched
        (u[0], A[0], b[0], -1.0, 2.0),  # float bounds
        (u.view(4, 6, 7), A.view(4, 6, 1, 7)[:1], b.view(4, 6, 1), lo[:6], hi[:6]),
    ]
    for args in cases:
        fast, ref, _, _ = _both(*args)
        _assert_same(assert_close, fast, ref)
    # float32 in, float32 out; the box rounded as given
    args32 = (u.float(), A.float(), b.float(), lo.float(), hi.float().double())
    fast, ref, _, _ = _both(*args32)
    assert fast.u.dtype == torch.float32
    _assert_same(assert_close, fast, ref)
    # a batched call equals the loop over its elements
    sol = solve_cbf_qp(u, A, b, lo, hi)
    loop = torch.stack(
        [solve_cbf_qp(u[k], A[k], b[k], lo[k], hi[k]).u for k in range(24)]
    )
    assert_close(sol.u, loop, 1e-12)


def test_borderline_feasible_stays_in_box(assert_close):
    # b just above max_box aᵀu, within the feasibility tolerance: hard problem,
    # answer the box corner that maximises aᵀu
    a = torch.tensor([[[1.0, -2.0, 0.0]]], dtype=f64)
    u_nom = torch.tensor([[0.5, 0.5, 3.0]], dtype=f64)
    b = torch.tensor([[3.0 + 1e-11]], dtype=f64)
    fast, ref, _, _ = _both(u_nom, a, b, -1.0, 1.0)
    _assert_same(assert_close, fast, ref)
    assert bool(fast.feasible[0])
    assert_close(fast.u, torch.tensor([[1.0, -1.0, 1.0]], dtype=f64), "exact")


def test_gradients_equal_general_path(value_form, assert_close):
    for seed, rho in ((0, 10.0), (1, 1e6), (2, 3.0)):
        u, A, b, lo, hi = _hard_problems(300, 7, 100 + seed)
        g = torch.Generator().manual_seed(seed)
        w_u = torch.randn(300, 7, generator=g, dtype=f64)
        w_s = torch.randn(300, generator=g, dtype=f64)
        grads = []
        for one_row in (True, False):
            leaves = [t.clone().requires_grad_() for t in (u, A, b, lo, hi)]
            sol, _ = solve_cbf_qp_with_report(
                *leaves, backend="exact", slack_penalty=rho, one_row=one_row
            )
            loss = (sol.u * w_u).sum() + (sol.slack * w_s).sum()
            grads.append(torch.autograd.grad(loss, leaves))
        for fast, ref in zip(grads[0][:3], grads[1][:3], strict=True):
            assert_close(fast, ref, 1e-10, rel=True)
        # a zero-width box with u_nom on it and a_i = 0 is a double kink: the
        # general path credits u_max, this one either bound
        wide = lo < hi
        for fast, ref in zip(grads[0][3:], grads[1][3:], strict=True):
            assert_close(fast[wide], ref[wide], 1e-10, rel=True)
        assert_close(sum(grads[0][3:]), sum(grads[1][3:]), 1e-10, rel=True)


@pytest.mark.parametrize("infeasible_frac", [0.0, 0.5, 1.0])
def test_gradcheck(infeasible_frac, value_form):
    u_nom, A, b, _ = random_problems(6, 1, seed=41, infeasible_frac=infeasible_frac)
    u_nom[0] = 0.0  # inactive: the clipped nominal
    A[1, 0, 2] = 0.0  # a zero entry
    lo = torch.full((7,), -U_MAX, dtype=f64)
    hi = torch.full((6, 7), U_MAX, dtype=f64)
    args = [t.requires_grad_() for t in (u_nom, A, b, lo, hi)]

    def f(u_nom, A, b, lo, hi):
        sol = solve_cbf_qp(u_nom, A, b, lo, hi, backend="exact", slack_penalty=10.0)
        return sol.u, sol.slack

    assert torch.autograd.gradcheck(f, args, eps=1e-6, atol=1e-7)


def test_validation_matches_general_path():
    u, A, b, lo, hi = _hard_problems(5, 7, 7)
    inf, nan = float("inf"), float("nan")

    def poke(t, idx, value):
        t = t.clone()
        t[idx] = value
        return t

    bad_calls = [
        (poke(u, (2, 3), nan), A, b, lo, hi),
        (poke(u, (0, 0), -inf), A, b, lo, hi),
        (u, poke(A, (1, 0, 4), nan), b, lo, hi),
        (u, poke(A, (4, 0, 0), inf), b, lo, hi),
        (u, A, poke(b, (3, 0), -inf), lo, hi),
        (u, A, poke(b, (0, 0), nan), lo, hi),
        (u, A, b, poke(lo, (1, 1), -inf), hi),
        (u, A, b, lo, poke(hi, (1, 1), nan)),
        (u, A, b, hi, lo - 1.0),  # u_min > u_max
        (u, A, b, float("-inf"), 1.0),
        (u, A, b, 2.0, 1.0),
        (u, A, b[:4], lo, hi),  # batch shapes do not broadcast
        (poke(u, (0, 0), nan), A, b[:4], lo, hi),  # NaN reported first
        (u, A, b, lo[:, :3], hi),
        (u.long(), A, b, lo, hi),
    ]
    for args in bad_calls:
        with pytest.raises(
            (ShapeError, NonFiniteError, ConfigurationError, TypeError)
        ) as fast:
            solve_cbf_qp(*args, backend="exact")
        with pytest.raises(type(fast.value)) as ref:
            solve_cbf_qp_with_report(*args, backend="exact", one_row=False)
        assert str(fast.value) == str(ref.value)
    with pytest.raises(ConfigurationError, match="slack_penalty"):
        solve_cbf_qp(u, A, b, lo, hi, slack_penalty=0.0)


def test_overflow_is_not_an_error():
    # aᵀu overflows in the fused check: the general path solves it instead
    u = torch.tensor([[1e308, 0.0]], dtype=f64)
    A = torch.tensor([[[1.0, 1.0]]], dtype=f64)
    b = torch.tensor([[1.7e308]], dtype=f64)
    fast, ref, _, _ = _both(u, A, b, -1e308, 1e308)
    assert torch.equal(fast.u, ref.u) and torch.equal(fast.feasible, ref.feasible)


def test_solve_in_box_reports_active_rows(assert_close):
    u, A, b, lo, hi = _hard_problems(200, 7, 9)
    box = make_box(lo, hi, 7, u.device)
    sol, active = solve_in_box(u, A, b, lo, hi, box, active_tol=1e-7)
    ref = solve_cbf_qp_with_report(u, A, b, lo, hi, one_row=False)[0]
    _assert_same(assert_close, sol, ref)
    gap = (A @ ref.u.unsqueeze(-1)).squeeze(-1) - b
    assert torch.equal(active, gap <= 1e-7 * (1.0 + b.abs()))
    assert 20 < int(active.sum()) < 200
