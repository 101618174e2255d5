"""Exact backend: references, infeasibility, gradients, properties."""

from __future__ import annotations

import pytest
import torch
from hypothesis import given, settings
from hypothesis import strategies as st
from problems import U_MAX, random_problems, ref_one_row, ref_rows

from torchcbf.errors import ConfigurationError, NonFiniteError, ShapeError
from torchcbf.qp import QPSolution, solve_cbf_qp
from torchcbf.qp.solve import solve_cbf_qp_with_report

f64 = torch.float64


def test_one_row_matches_bisection(assert_close):
    u_nom, A, b, _ = random_problems(4000, 1, seed=1)
    sol, rep = solve_cbf_qp_with_report(u_nom, A, b, -U_MAX, U_MAX, backend="exact")
    assert rep.n_active > 2500 and bool(sol.feasible.all())
    assert_close(sol.u, ref_one_row(u_nom, A[:, 0], b[:, 0]), 1e-9)
    assert bool(rep.reliable.all())


# The reference is one scipy dual solve per problem (about 20 ms each): 250
# problems in the default run, the full 1000 (with the 4000 one-row problems,
# the README's 5,000) under -m slow.
@pytest.mark.parametrize("n", [250, pytest.param(1000, marks=pytest.mark.slow)])
def test_three_rows_match_dual_reference(n, assert_close):
    u_nom, A, b, _ = random_problems(n, 3, seed=2)
    sol, rep = solve_cbf_qp_with_report(u_nom, A, b, -U_MAX, U_MAX, backend="exact")
    ref, ok = ref_rows(u_nom, A, b)
    assert bool(ok.all()) and bool(sol.feasible.all())
    assert_close(sol.u, ref, 1e-9)
    n_act = ((A @ sol.u[..., None]).squeeze(-1) - b < 1e-9).sum(-1)
    assert int((n_act >= 2).sum()) > n // 5  # many problems with several active rows


# three rows under -m slow: tests/qp/test_many_rows.py checks several-row
# infeasible problems against Clarabel in the default run
@pytest.mark.parametrize("r", [1, pytest.param(3, marks=pytest.mark.slow)])
def test_infeasible_members_flagged_and_do_not_spoil(r, assert_close):
    u_nom, A, b, bad = random_problems(300, r, seed=3, infeasible_frac=0.2)
    sol = solve_cbf_qp(u_nom, A, b, -U_MAX, U_MAX, backend="exact")
    assert torch.equal(sol.feasible, ~bad)
    good = ~bad
    ref = (
        ref_one_row(u_nom[good], A[good, 0], b[good, 0])
        if r == 1
        else ref_rows(u_nom[good], A[good], b[good])[0]
    )
    assert_close(sol.u[good], ref, 1e-9)
    assert bool((sol.slack[good] == 0).all()) and bool((sol.slack[bad] > 0.4).all())
    assert bool((sol.u.abs() <= U_MAX).all()) and bool(torch.isfinite(sol.u).all())


def test_one_row_infeasible_slack_is_relaxed_optimum(assert_close):
    # a = e_1, box ±1, b = 3: relaxed min (u1-0)^2 + rho s^2, u1 + s >= 3 -> u1 = 1
    u_nom = torch.zeros(1, 3, dtype=f64)
    A = torch.tensor([[[1.0, 0.0, 0.0]]], dtype=f64)
    sol = solve_cbf_qp(u_nom, A, torch.tensor([[3.0]], dtype=f64), -1.0, 1.0)
    assert not bool(sol.feasible[0])
    assert_close(sol.u, torch.tensor([[1.0, 0.0, 0.0]], dtype=f64))
    assert_close(sol.slack, torch.tensor([2.0], dtype=f64))
    # box not binding: u1 = 3 rho / (1 + rho), slack = 3 / (1 + rho)
    sol = solve_cbf_qp(
        u_nom, A, torch.tensor([[3.0]], dtype=f64), -1.0, 1.0, slack_penalty=1.0
    )
    assert_close(sol.u[0, 0], torch.tensor(1.0, dtype=f64))
    sol = solve_cbf_qp(
        u_nom, A, torch.tensor([[3.0]], dtype=f64), -5.0, 5.0, slack_penalty=2.0
    )
    assert bool(sol.feasible[0])  # feasible: the penalty plays no part


def test_zero_row(assert_close):
    u_nom = torch.ones(2, 3, dtype=f64)
    A = torch.zeros(2, 1, 3, dtype=f64)
    b = torch.tensor([[-1.0], [1.0]], dtype=f64)
    sol = solve_cbf_qp(u_nom, A, b, -2.0, 2.0)
    assert sol.feasible.tolist() == [True, False]
    assert_close(sol.u, u_nom)
    assert_close(sol.slack, torch.tensor([0.0, 1.0], dtype=f64))


def test_batch_shapes_and_loop_consistency(assert_close):
    u_nom, A, b, _ = random_problems(24, 2, seed=4)
    sol = solve_cbf_qp(
        u_nom.view(4, 6, 7), A.view(4, 6, 2, 7), b.view(4, 6, 2), -U_MAX, U_MAX
    )
    assert isinstance(sol, QPSolution) and sol.u.shape == (4, 6, 7)
    assert sol.feasible.shape == (4, 6) and sol.slack.shape == (4, 6)
    loop = torch.stack(
        [solve_cbf_qp(u_nom[k], A[k], b[k], -U_MAX, U_MAX).u for k in range(24)]
    )
    assert_close(sol.u.reshape(24, 7), loop, 1e-12)
    # shared A and tensor bounds broadcast
    lo = -U_MAX * torch.ones(7, dtype=f64)
    s2 = solve_cbf_qp(u_nom, A[0], b, lo, -lo)
    assert s2.u.shape == (24, 7)


def test_validation_errors():
    u, A, b = (
        torch.zeros(5, 7, dtype=f64),
        torch.zeros(5, 1, 7, dtype=f64),
        torch.zeros(5, 1, dtype=f64),
    )
    with pytest.raises(
        ShapeError, match=r"expected `A` of shape \(\.\.\., r, 7\), got \(5, 1, 3\)"
    ):
        solve_cbf_qp(u, A[..., :3], b, -1.0, 1.0)
    with pytest.raises(ShapeError, match="`b`"):
        solve_cbf_qp(u, A, torch.zeros(5, 2, dtype=f64), -1.0, 1.0)
    with pytest.raises(ShapeError, match="`u_min`"):
        solve_cbf_qp(u, A, b, torch.zeros(3, dtype=f64), 1.0)
    with pytest.raises(NonFiniteError, match="`b`"):
        solve_cbf_qp(u, A, b + float("nan"), -1.0, 1.0)
    with pytest.raises(ConfigurationError, match="u_min"):
        solve_cbf_qp(u, A, b, 1.0, -1.0)
    with pytest.raises(ConfigurationError, match="auto"):
        solve_cbf_qp(u, A, b, -1.0, 1.0, backend="osqp")
    with pytest.raises(ShapeError, match="broadcast"):
        solve_cbf_qp(
            u, torch.zeros(4, 1, 7, dtype=f64), torch.zeros(4, 1, dtype=f64), -1.0, 1.0
        )


def _grad_problem(r, seed):
    u_nom, A, b, _ = random_problems(6, r, seed=seed)
    return u_nom, A, b


# Full mode at r = 3 perturbs each of 200 input entries (400 solves); the
# default run checks a random projection of the Jacobian (fast mode) there.
@pytest.mark.parametrize(
    ("r", "fast"),
    [(1, False), (3, True), pytest.param(3, False, marks=pytest.mark.slow)],
)
def test_gradcheck_exact(r, fast):
    u_nom, A, b = _grad_problem(r, 5)
    lo = torch.full((7,), -U_MAX, dtype=f64, requires_grad=True)
    hi = torch.full((7,), U_MAX, dtype=f64, requires_grad=True)
    args = (u_nom.requires_grad_(), A.requires_grad_(), b.requires_grad_(), lo, hi)

    def f(u_nom, A, b, lo, hi):
        return solve_cbf_qp(u_nom, A, b, lo, hi, backend="exact").u

    assert torch.autograd.gradcheck(f, args, eps=1e-6, atol=1e-7, fast_mode=fast)


def test_gradcheck_exact_infeasible_relaxed():
    u_nom, A, b, _ = random_problems(4, 1, seed=6, infeasible_frac=1.0)
    args = (u_nom.requires_grad_(), b.requires_grad_())

    def f(u_nom, b):
        sol = solve_cbf_qp(
            u_nom, A, b, -U_MAX, U_MAX, backend="exact", slack_penalty=10.0
        )
        return sol.u, sol.slack

    assert torch.autograd.gradcheck(f, args, eps=1e-6, atol=1e-7)


finite = st.floats(-5, 5, allow_nan=False)


@settings(max_examples=60, deadline=None)
@given(st.integers(1, 3), st.integers(0, 2**31 - 1), st.sampled_from(["exact", "auto"]))
def test_properties(r, seed, backend):
    g = torch.Generator().manual_seed(seed)
    u_nom = 3 * torch.randn(5, 7, generator=g, dtype=f64)
    A = torch.randn(5, r, 7, generator=g, dtype=f64)
    b = torch.randn(5, r, generator=g, dtype=f64)
    sol = solve_cbf_qp(u_nom, A, b, -U_MAX, U_MAX, backend=backend)
    assert bool((sol.u.abs() <= U_MAX).all())  # always in the box
    gap = (A @ sol.u[..., None]).squeeze(-1) - b
    f = sol.feasible
    assert bool((gap[f] >= -1e-9).all())
    # a nominal meeting every row and the box is returned unchanged
    u_in = u_nom.clamp(-U_MAX, U_MAX)
    b_in = (A @ u_in[..., None]).squeeze(-1) - torch.rand(5, r, generator=g, dtype=f64)
    sol2 = solve_cbf_qp(u_in, A, b_in, -U_MAX, U_MAX, backend=backend)
    assert torch.equal(sol2.u, u_in) and bool(sol2.feasible.all())
