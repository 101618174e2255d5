"""The filter's pure step with many rows: the exact QP in fixed shapes
(``solve_step``) equals the eager filter, refuses what it cannot take, and
hands uncertified answers back; compiled and exported under ``-m slow``."""

from __future__ import annotations

import importlib.util
from pathlib import Path

import pytest
import torch

import torchcbf as tc
import torchcbf.barriers as tb
import torchcbf.methods as tm
from torchcbf import robots
from torchcbf.errors import ConfigurationError
from torchcbf.qp import solve_cbf_qp
from torchcbf.qp.solve import EXACT_MAX_ROWS, make_box, solve_step
from torchcbf.sim import PANDA_Q0

F64 = torch.float64
SPHERES = {
    "ball": ([0.55, 0.25, 0.45], 0.1),
    "box": ([0.45, -0.3, 0.6], 0.08),
    "lamp": ([-0.35, 0.3, 0.8], 0.1),
}
TABLE = {"table": ((0.0, 0.0, 1.0), 0.05)}


def _problems():
    path = Path(__file__).parents[1] / "qp" / "problems.py"
    spec = importlib.util.spec_from_file_location("torchcbf_test_qp_problems", path)
    module = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(module)
    return module


@pytest.fixture(scope="module")
def cell_filter(toys):
    """GP-P-HOCBF on a Panda cell: 10 points × 3 spheres + a table + 14 joint
    rows = 54 rows."""
    arm = robots.Panda()
    arm.set_points(arm.collision_points(per_link=1))
    cell = tb.CellBarrier(arm, spheres=SPHERES, half_spaces=TABLE, joint_limits=True)
    method = tm.GPPHOCBF(cell, arm, toys.PandaGP(), (5.0, 10.0), toys.PANDA_ETA)
    lim = arm.torque_limits
    return tc.SafetyFilter([method], u_min=-lim, u_max=lim)


def cell_inputs(B: int, seed: int):
    g = torch.Generator().manual_seed(seed)
    q = torch.tensor(PANDA_Q0, dtype=F64) + 0.15 * torch.randn(
        B, 7, generator=g, dtype=F64
    )
    x = torch.cat([q, 0.5 * torch.randn(B, 7, generator=g, dtype=F64)], -1)
    lim = robots.Panda().torque_limits
    sign = torch.randn(B, 7, generator=g, dtype=F64).sign()
    return x, 0.8 * lim * sign


def test_step_equals_the_eager_filter(cell_filter, assert_close):
    x, u_nom = cell_inputs(8, seed=3)
    with torch.no_grad():
        u, info = cell_filter(x, u_nom)
        _, _, box = cell_filter.bounds(F64, 7)
        step = cell_filter.step(x, u_nom, box)
    assert cell_filter.step_compilable()
    assert info.A.shape == (8, 54, 7)
    assert bool(torch.isfinite(step.check).all())
    assert_close(step.u, u, 1e-12)
    assert torch.equal(step.feasible, info.feasible)
    assert torch.equal(step.active, info.active)
    assert bool(step.certified.all())


def test_solve_step_matches_the_solver_on_hard_problems(assert_close):
    """Random 12-row problems, a quarter infeasible: solve_step gives what
    solve_cbf_qp gives, with the infeasible ones flagged and relaxed."""
    problems = _problems()
    u_nom, A, b, bad = problems.random_problems(64, 12, seed=4, infeasible_frac=0.25)
    U = problems.U_MAX
    box = make_box(-U, U, A.shape[-1], A.device)
    ref = solve_cbf_qp(u_nom, A, b, -U, U, backend="exact")
    out = solve_step(u_nom, A, b, box, 1e6)
    assert bool(bad.any()) and torch.equal(out.feasible, ~bad)
    assert torch.equal(out.feasible, ref.feasible)
    assert_close(out.u, ref.u, 1e-9)
    assert_close(out.slack, ref.slack, 1e-9)
    gap = (A @ out.u.unsqueeze(-1)).squeeze(-1) - b
    assert_close(out.gap, gap, 1e-12)


def test_uncertified_answers_are_handed_back(monkeypatch):
    """Where the active-set loop stops short, the step's check is not finite
    (so the compiled and exported steps redo the call eagerly)."""
    problems = _problems()
    u_nom, A, b, _ = problems.random_problems(16, 20, seed=6)
    U = problems.U_MAX
    box = make_box(-U, U, A.shape[-1], A.device)
    from torchcbf.qp import many_rows

    monkeypatch.setattr(many_rows, "default_iterations", lambda n, r: 2)
    out = solve_step(u_nom, A, b, box, 1e6)
    assert bool((~out.certified).any())
    assert torch.equal(torch.isfinite(out.check), out.certified)


def test_row_counts_beyond_the_exact_qp_are_refused():
    problems = _problems()
    r = EXACT_MAX_ROWS + 1
    u_nom, A, b, _ = problems.random_problems(2, r, seed=7)
    U = problems.U_MAX
    box = make_box(-U, U, A.shape[-1], A.device)
    with pytest.raises(
        ConfigurationError, match=f"at most {EXACT_MAX_ROWS} rows, got {r}"
    ):
        solve_step(u_nom, A, b, box, 1e6)
    with pytest.raises(ConfigurationError, match="'exact' backend takes at most"):
        solve_cbf_qp(u_nom, A, b, -U, U, backend="exact")


def test_a_filter_of_too_many_rows_is_not_step_compilable(toys):
    """104 rows: neither the compiled step nor export takes them (the eager
    filter solves them with qpth, backend 'auto')."""
    arm = robots.Panda()
    arm.set_points(arm.collision_points(per_link=1))
    spheres = {f"s{k}": ([0.5, -0.4 + 0.1 * k, 0.9], 0.03) for k in range(9)}
    cell = tb.CellBarrier(arm, spheres=spheres, joint_limits=True)
    assert cell.num_rows == 104
    method = tm.GPPHOCBF(cell, arm, toys.PandaGP(), (5.0, 10.0), toys.PANDA_ETA)
    lim = arm.torque_limits
    filt = tc.SafetyFilter([method], u_min=-lim, u_max=lim)
    assert not filt.step_compilable()
    x, u_nom = cell_inputs(2, seed=8)
    with pytest.raises(ConfigurationError, match="export"):
        filt.export(x, u_nom)


@pytest.mark.slow
def test_compiled_and_exported_cell_step_equal_eager(cell_filter, assert_close):
    """54 rows: the compiled step and the exported library (minutes each on
    2 cores) equal the eager filter to 1e-10, with the rows' names."""
    x, u_nom = cell_inputs(4, seed=9)
    with torch.no_grad():
        u, info = cell_filter.eager_forward(x, u_nom)
        exported = cell_filter.export(x, u_nom)
        u_ex, info_ex = exported(x, u_nom)
        cell_filter.compile()
        u_c, info_c = cell_filter(x, u_nom)
    assert info_c.path == "compiled" and info_ex.path == "exported"
    for other in (u_c, u_ex):
        assert_close(other, u, 1e-10)
    for other in (info_c, info_ex):
        assert torch.equal(other.feasible, info.feasible)
        assert other.diag[0].row_names == info.diag[0].row_names
    assert bool(info.feasible.all())  # the relaxed problem is skipped whole


def _fast_cell_inputs():
    """16 states moving ten times as fast: elements 0, 3, 10, 13 and 15 are
    infeasible (no torque in the box stops the arm in time)."""
    x, u_nom = cell_inputs(16, seed=9)
    x[:, 7:] *= 10.0
    return x, u_nom


@pytest.mark.slow
def test_exported_cell_step_on_infeasible_elements_equals_eager(
    cell_filter, assert_close
):
    """The exported step's relaxed problem (a torch.cond the batch takes when
    some element needs it) at B = 4 and at B = 1, where it runs on two copies
    of the element: the eager filter's answers and verdicts."""
    x, u_nom = _fast_cell_inputs()
    cell_filter.warn_infeasible = False
    with torch.no_grad():
        u, info = cell_filter.eager_forward(x, u_nom)
        assert (~info.feasible).nonzero().squeeze(-1).tolist() == [0, 3, 10, 13, 15]
        four = cell_filter.export(x[:4], u_nom[:4])
        one = cell_filter.export(x[:1], u_nom[:1])
        u4, info4 = four(x[:4], u_nom[:4])
        singles = [one(x[i : i + 1], u_nom[i : i + 1]) for i in range(4)]
    cell_filter.warn_infeasible = True
    assert info4.path == "exported" and all(i.path == "exported" for _, i in singles)
    assert_close(u4, u[:4], 1e-10)
    assert torch.equal(info4.feasible, info.feasible[:4])
    assert_close(info4.slack, info.slack[:4], 1e-10)
    for i, (u1, info1) in enumerate(singles):
        assert_close(u1, u[i : i + 1], 1e-10)
        assert torch.equal(info1.feasible, info.feasible[i : i + 1])


@pytest.mark.slow
@pytest.mark.parametrize("loop", ["compiled", "torch"])
def test_exported_cell_step_of_a_compacted_batch_equals_eager(
    cell_filter, assert_close, monkeypatch, loop
):
    """At B = COMPACT_MIN_BATCH, with the compiled loop and with the torch
    loop (where the op cannot be built: its exported hard problem's loop
    comes in two parts, the whole batch, then the elements left, behind a
    torch.cond), the infeasible elements taking the relaxed problem: the
    eager answers and verdicts, every call answered by the library."""
    from torchcbf.qp import native
    from torchcbf.qp.many_rows import COMPACT_MIN_BATCH

    if loop == "torch":
        monkeypatch.setattr(native, "active_set_op", lambda like: None)
    x, u_nom = cell_inputs(COMPACT_MIN_BATCH, seed=11)
    x[:16, 7:] *= 10.0  # some of these cannot stop in time: infeasible
    cell_filter.warn_infeasible = False
    with torch.no_grad():
        u, info = cell_filter.eager_forward(x, u_nom)
        exported = cell_filter.export(x, u_nom)
        u_ex, info_ex = exported(x, u_nom)
        u_f, info_f = exported(x[16:].repeat(4, 1)[:COMPACT_MIN_BATCH], u_nom)
    cell_filter.warn_infeasible = True
    n_infeasible = int((~info.feasible).sum())
    assert 0 < n_infeasible < 16, n_infeasible
    assert info_ex.path == "exported" and info_f.path == "exported"
    assert_close(u_ex, u, 1e-10)
    assert torch.equal(info_ex.feasible, info.feasible)
    assert_close(info_ex.slack, info.slack, 1e-10)
    assert bool(info_f.feasible.all())  # the relaxed problem skipped whole
