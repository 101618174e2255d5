"""Checked qpth backend: agreement with references and the exact backend, gradients."""

from __future__ import annotations

import pytest
import torch
from problems import U_MAX, random_problems, ref_one_row, ref_rows

import torchcbf.qp.qpth_backend as qb
from torchcbf.qp import solve_cbf_qp
from torchcbf.qp.solve import solve_cbf_qp_with_report

f64 = torch.float64


def test_one_row_matches_bisection_and_exact(assert_close):
    u_nom, A, b, _ = random_problems(1200, 1, seed=11)
    sol, rep = solve_cbf_qp_with_report(u_nom, A, b, -U_MAX, U_MAX, backend="qpth")
    assert bool(rep.reliable.all()) and bool(sol.feasible.all())
    assert_close(sol.u, ref_one_row(u_nom, A[:, 0], b[:, 0]), 1e-6)
    exact = solve_cbf_qp(u_nom, A, b, -U_MAX, U_MAX, backend="exact")
    assert_close(sol.u, exact.u, 1e-6)


def test_three_rows_match_dual_reference(assert_close):
    # 80 problems (one scipy dual solve each for the reference); the 5000-problem
    # study below runs under -m slow
    u_nom, A, b, _ = random_problems(80, 3, seed=12)
    sol, rep = solve_cbf_qp_with_report(u_nom, A, b, -U_MAX, U_MAX, backend="qpth")
    ref, ok = ref_rows(u_nom, A, b)
    assert bool(ok.all()) and bool(sol.feasible.all())
    assert_close(sol.u, ref, 1e-6)


@pytest.mark.parametrize("r", [1, 3])
def test_infeasible_members_do_not_spoil_feasible(r, assert_close):
    u_nom, A, b, bad = random_problems(200, r, seed=13, infeasible_frac=0.25)
    sol = solve_cbf_qp(u_nom, A, b, -U_MAX, U_MAX, backend="qpth")
    ex = solve_cbf_qp(u_nom, A, b, -U_MAX, U_MAX, backend="exact")
    assert torch.equal(sol.feasible, ~bad) and torch.equal(ex.feasible, ~bad)
    assert_close(sol.u[~bad], ex.u[~bad], 1e-6)
    assert_close(sol.u[bad], ex.u[bad], 1e-5)  # relaxed problem: qpth less accurate
    assert_close(sol.slack, ex.slack, 1e-5)
    assert bool((sol.u.abs() <= U_MAX).all())


# Full mode: one qpth solve per perturbed input entry (164 solves at r = 3,
# about a minute); the default run checks a random projection of the Jacobian
# (fast mode: a wrong gradient still fails it), the full Jacobian is slow.
@pytest.mark.parametrize(
    ("r", "fast"),
    [(1, True), (3, True), (1, False), pytest.param(3, False, marks=pytest.mark.slow)],
)
def test_gradcheck_qpth_and_agreement(r, fast, assert_close):
    # qpth's backward clamps multipliers and slacks at 1e-8: tolerance 1e-4
    u_nom, A, b, _ = random_problems(4, r, seed=14)
    u_nom.requires_grad_()
    b.requires_grad_()

    def f(backend):
        return lambda u, bb: solve_cbf_qp(u, A, bb, -U_MAX, U_MAX, backend=backend).u

    assert torch.autograd.gradcheck(
        f("qpth"), (u_nom, b), eps=1e-6, atol=1e-4, fast_mode=fast
    )
    w = torch.randn(4, 7, dtype=f64, generator=torch.Generator().manual_seed(0))
    g_q = torch.autograd.grad((f("qpth")(u_nom, b) * w).sum(), (u_nom, b))
    g_e = torch.autograd.grad((f("exact")(u_nom, b) * w).sum(), (u_nom, b))
    for gq, ge in zip(g_q, g_e, strict=True):
        assert_close(gq, ge, 1e-4)


@pytest.mark.parametrize("r", [1, 3])
def test_kkt_check_catches_a_wrong_answer(r, monkeypatch, assert_close):
    """qpth's first answer is spoiled for two members (moved by 1e-3 along u_1):
    the KKT check counts exactly those two, the re-solve fixes them, and the
    returned command equals the exact backend's."""
    u_nom, A, b, _ = random_problems(40, r, seed=15)
    original, spoiled = qb._qpth, [2, 17]
    calls = {"n": 0}

    def first_call_wrong(z_nom, A_, b_, lb, ub):
        z = original(z_nom, A_, b_, lb, ub)
        calls["n"] += 1
        if calls["n"] == 1:  # the batched solve: spoil two members
            z = z.clone()
            z[spoiled, 0] += 1e-3
        return z

    monkeypatch.setattr(qb, "_qpth", first_call_wrong)
    sol, rep = solve_cbf_qp_with_report(u_nom, A, b, -U_MAX, U_MAX, backend="qpth")
    assert rep.stats["n_check_failed"] == len(spoiled)
    assert rep.stats["n_fixed_by_retry"] == len(spoiled)
    assert calls["n"] == (2 if r > 1 else 1) + len(spoiled)
    assert bool(rep.reliable.all()) and bool(sol.feasible.all())
    exact = solve_cbf_qp(u_nom, A, b, -U_MAX, U_MAX, backend="exact")
    assert_close(sol.u, exact.u, 1e-6)


@pytest.mark.slow
@pytest.mark.parametrize("r", [1, 3])
def test_qpth_5000_problems_against_references(r, capsys, assert_close):
    # The full-size study (not in the default run: the 3-row reference
    # is a per-problem dual solve). Run with `pytest -m slow`.
    u_nom, A, b, _ = random_problems(5000, r, seed=21 + r)
    sol, rep = solve_cbf_qp_with_report(u_nom, A, b, -U_MAX, U_MAX, backend="qpth")
    exact = solve_cbf_qp(u_nom, A, b, -U_MAX, U_MAX, backend="exact")
    if r == 1:
        ref = ref_one_row(u_nom, A[:, 0], b[:, 0])
    else:
        ref, ok = ref_rows(u_nom, A, b)
        assert bool(ok.all())
    with capsys.disabled():
        print(
            f"\n{r} row(s), 5000 problems: qpth answers caught by the KKT check "
            f"{rep.stats['n_check_failed']} of {rep.stats['n_qpth']} solved; "
            f"max |qpth - ref| = {(sol.u - ref).abs().max():.2e}, "
            f"max |exact - ref| = {(exact.u - ref).abs().max():.2e}"
        )
    assert bool(rep.reliable.all()) and bool(sol.feasible.all())
    assert_close(sol.u, ref, 1e-6)
    assert_close(exact.u, ref, 1e-9)
