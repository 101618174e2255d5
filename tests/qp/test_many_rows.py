"""Many-row exact QP (qp/many_rows.py) against Clarabel, qpth, gradcheck.

5,000 random problems in the default run, in families: random feasible,
degenerate (duplicated rows, positive multiples of a row, zero rows, rows
through a box corner where the solution sits), redundant (nonnegative
combinations of other rows, weakly or strictly implied) and infeasible
(contradictory rows, a row the box cannot meet, a zero row with b > 0, rows
each feasible alone but not together in the box). Each goes through the public
path (``solve_cbf_qp_with_report``, backend ``"exact"``); Clarabel solves each
problem alone at tolerances 1e-12 (at its defaults it is only ~1e-4 accurate).
"""

from __future__ import annotations

import numpy as np
import pytest
import torch

from torchcbf.errors import FallbackWarning
from torchcbf.qp import many_rows, native
from torchcbf.qp.solve import solve_cbf_qp, solve_cbf_qp_with_report

clarabel = pytest.importorskip("clarabel")
sparse = pytest.importorskip("scipy.sparse")

f64 = torch.float64
U = 2.0  # box |u_i| <= U
RHO = 1e6  # the default slack penalty


@pytest.fixture
def torch_loop(monkeypatch):
    """The torch loop of many_rows.py instead of the compiled op (the tests
    of its eager compaction and its traced form)."""
    monkeypatch.setattr(native, "active_set_op", lambda like: None)


def _unit(g, *shape):
    a = torch.randn(*shape, generator=g, dtype=f64)
    return a / a.norm(dim=-1, keepdim=True)


def feasible_family(B, r, s, seed):
    """Rows met by a point inside the box; the nominal pushed against about
    half of them, so that several bind (unit-ish rows of norm 0.5 to 1.5)."""
    g = torch.Generator().manual_seed(seed)
    A = _unit(g, B, r, s) * (0.5 + torch.rand(B, r, 1, generator=g, dtype=f64))
    u_feas = 0.9 * U * (2 * torch.rand(B, s, generator=g, dtype=f64) - 1)
    b = (A @ u_feas[..., None]).squeeze(-1)
    b = b - 0.3 * torch.rand(B, r, generator=g, dtype=f64)
    c = 2 * torch.rand(B, r, generator=g, dtype=f64)
    c = c * (torch.rand(B, r, generator=g) < 0.5)
    u_nom = u_feas - (A.transpose(-1, -2) @ c[..., None]).squeeze(-1)
    u_nom = u_nom + 1.5 * torch.randn(B, s, generator=g, dtype=f64)
    return u_nom, A, b


def _corner(g, A, b, u_nom, i, r, s):
    """Rows through a box point ``v`` with some coordinates at a bound, the
    nominal beyond it in their normal cone: the solution is ``v`` with more
    active constraints than unknowns."""
    fix = torch.randperm(s, generator=g)[
        : int(torch.randint(1, s + 1, (1,), generator=g))
    ]
    held = torch.zeros(s, dtype=torch.bool)
    held[fix] = True
    sign = torch.sign(torch.randn(s, generator=g, dtype=f64))
    v = torch.where(held, U * sign, 0.5 * torch.randn(s, generator=g, dtype=f64))
    m = min(r, s + 2)
    A[i, :m] = _unit(g, m, s)
    b[i, :m] = A[i, :m] @ v
    b[i, m:] = A[i, m:] @ v - 0.5 - torch.rand(r - m, generator=g, dtype=f64)
    push = torch.where(held, sign * torch.rand(s, generator=g, dtype=f64), 0.0)
    u_nom[i] = v - A[i, :m].T @ torch.rand(m, generator=g, dtype=f64) + push


def degenerate_family(B, r, s, seed):
    """Feasible problems with a quarter of the rows made degenerate."""
    g = torch.Generator().manual_seed(seed)
    u_nom, A, b = feasible_family(B, r, s, seed + 1)
    k = max(r // 4, 1)
    dst = torch.arange(r - k, r)
    for i in range(B):
        kind = int(torch.randint(0, 4, (1,), generator=g))
        src = torch.randint(0, r - k, (k,), generator=g)
        if kind == 0:  # exact duplicates
            A[i, dst], b[i, dst] = A[i, src], b[i, src]
        elif kind == 1:  # positive multiples: the same constraint
            c = 0.5 + 2 * torch.rand(k, 1, generator=g, dtype=f64)
            A[i, dst], b[i, dst] = c * A[i, src], c[:, 0] * b[i, src]
        elif kind == 2:  # zero rows, met (b <= 0, half of them b = 0)
            A[i, dst] = 0.0
            keep = torch.rand(k, generator=g) < 0.5
            b[i, dst] = -torch.rand(k, generator=g, dtype=f64) * keep
        else:
            _corner(g, A, b, u_nom, i, r, s)
    return u_nom, A, b


def redundant_family(B, r, s, seed):
    """A quarter of the rows nonnegative combinations of the others; half of
    them weakly implied (active together with the rows they combine)."""
    g = torch.Generator().manual_seed(seed)
    u_nom, A, b = feasible_family(B, r, s, seed + 3)
    k = max(r // 4, 1)
    w = torch.rand(B, k, r - k, generator=g, dtype=f64)
    w = w * (torch.rand(B, k, r - k, generator=g) < 0.3)
    A[:, r - k :] = w @ A[:, : r - k]
    margin = 0.1 * torch.rand(B, k, generator=g, dtype=f64)
    margin = margin * (torch.rand(B, k, generator=g) < 0.5)
    b[:, r - k :] = (w @ b[:, : r - k, None]).squeeze(-1) - margin
    return u_nom, A, b


def infeasible_family(B, r, s, seed):
    """Feasible problems made infeasible, four ways (r >= 5)."""
    g = torch.Generator().manual_seed(seed)
    u_nom, A, b = feasible_family(B, r, s, seed + 2)
    for i in range(B):
        kind = int(torch.randint(0, 4, (1,), generator=g))
        if kind == 0:  # a u >= beta and a u <= beta - gap
            j = int(torch.randint(1, r, (1,), generator=g))
            A[i, j] = -A[i, 0]
            b[i, j] = -b[i, 0] + 0.05 + torch.rand(1, generator=g, dtype=f64)
        elif kind == 1:  # a row beyond what the box allows
            b[i, 0] = (A[i, 0].abs() * U).sum() + 0.01
            b[i, 0] += torch.rand(1, generator=g, dtype=f64)[0]
        elif kind == 2:  # a zero row with b > 0
            A[i, 0] = 0.0
            b[i, 0] = 0.01 + torch.rand(1, generator=g, dtype=f64)[0]
        else:  # three rows each met somewhere in the box, their sum not
            parts = _unit(g, s) + 0.3 * torch.randn(3, s, generator=g, dtype=f64)
            A[i, :3] = parts
            b[i, :3] = 0.8 * (parts.abs() * U).sum(-1)
            A[i, 3] = -parts.sum(0)
            b[i, 3] = -0.5 * b[i, :3].sum()
    return u_nom, A, b


FAMILIES = {
    "feasible": feasible_family,
    "degenerate": degenerate_family,
    "redundant": redundant_family,
    "infeasible": infeasible_family,
}


def clarabel_qp(u_nom, A, b, rho=None):
    """One problem with Clarabel at 1e-12: ``(status, u)``; with ``rho`` the
    relaxed problem on ``(u, t = √ρ σ)`` (identity Hessian: better scaled
    than ``σ`` with Hessian ``ρ``)."""
    r, s = A.shape
    n = s + (r if rho is not None else 0)
    rows = [-A]
    if rho is not None:
        rows = [np.hstack([-A, -(rho**-0.5) * np.eye(r)])]
    box = np.eye(s, n)
    G = np.vstack([*rows, box, -box])
    h = np.concatenate([-b, np.full(s, U), np.full(s, U)])
    if rho is not None:
        G = np.vstack([G, -np.eye(r, n, s)])
        h = np.concatenate([h, np.zeros(r)])
    q = np.zeros(n)
    q[:s] = -u_nom
    settings = clarabel.DefaultSettings()
    settings.verbose = False
    settings.tol_gap_abs = settings.tol_gap_rel = 1e-12
    settings.tol_feas = settings.tol_ktratio = 1e-12
    settings.max_iter = 400
    solver = clarabel.DefaultSolver(
        sparse.eye(n, format="csc"),
        q,
        sparse.csc_matrix(G),
        h,
        [clarabel.NonnegativeConeT(G.shape[0])],
        settings,
    )
    sol = solver.solve()
    return str(sol.status), np.asarray(sol.x[:s])


def relaxed_objective(u, u_nom, A, b, rho):
    """``‖u − u_nom‖² + ρ‖(b − Au)₊‖²`` per element (numpy)."""
    sigma = np.maximum(b - np.einsum("...rs,...s->...r", A, u), 0.0)
    return ((u - u_nom) ** 2).sum(-1) + rho * (sigma**2).sum(-1)


# (family, rows, inputs, problems): 5,000 in all
# 5,000 problems in all; the 64-row ones (600) run with -m slow (CI's budget)
SLOW = pytest.mark.slow
CASES = [
    ("feasible", 42, 7, 1100),
    pytest.param("feasible", 64, 12, 300, marks=SLOW),
    ("feasible", 8, 7, 400),
    ("feasible", 2, 3, 300),
    ("degenerate", 42, 7, 700),
    ("degenerate", 16, 7, 400),
    pytest.param("degenerate", 64, 12, 200, marks=SLOW),
    ("redundant", 42, 7, 500),
    ("redundant", 8, 4, 300),
    ("infeasible", 42, 7, 400),
    ("infeasible", 8, 7, 300),
    pytest.param("infeasible", 64, 12, 100, marks=SLOW),
]


def test_cases_hold_5000_problems():
    sizes = [(c.values if hasattr(c, "values") else c)[-1] for c in CASES]
    assert sum(sizes) == 5000


@pytest.mark.parametrize(("family", "r", "s", "B"), CASES)
def test_matches_clarabel(family, r, s, B):
    u_nom, A, b = FAMILIES[family](B, r, s, seed=100 * r + s)
    sol, rep = solve_cbf_qp_with_report(u_nom, A, b, -U, U, backend="exact")
    assert bool(torch.isfinite(sol.u).all()) and bool((sol.u.abs() <= U).all())
    ref = [clarabel_qp(u_nom[i].numpy(), A[i].numpy(), b[i].numpy()) for i in range(B)]
    status = np.array([st for st, _ in ref])
    assert set(status) <= {"Solved", "PrimalInfeasible"}, set(status)
    feasible = torch.from_numpy(status == "Solved")
    assert torch.equal(sol.feasible, feasible)  # feasibility agrees everywhere
    assert bool(rep.reliable.all())  # every answer certified
    assert not bool(rep.fallback.any())  # none handed to qpth
    u_ref = torch.from_numpy(np.stack([u for _, u in ref]))
    err = (sol.u - u_ref).abs().amax(-1)[feasible]
    assert float(err.max()) <= 1e-7 if err.numel() else True
    if family == "infeasible":
        assert not bool(feasible.any())
        assert bool((sol.slack > 1e-3).all())
    else:
        assert bool(feasible.all()) and bool((sol.slack == 0).all())


@pytest.mark.parametrize(
    ("r", "s"), [(42, 7), (8, 7), pytest.param(64, 12, marks=pytest.mark.slow)]
)
def test_relaxed_solution_is_clarabels_optimum(r, s):
    """Infeasible members: the relaxed optimum, to 1e-7 at ρ = 100. At
    ρ = 1e6 the rows' multipliers are ρσ ~ 1e6 and double precision leaves
    ``u`` about 1e-10 off along the stiff directions (projected gradient
    ~1e-4; Clarabel, with its iterative refinement, ~1e-8): the objective
    agrees to 1e-9 relative and the point to 1e-5 (measured 8e-7)."""
    B = 40
    u_nom, A, b = infeasible_family(B, r, s, seed=7 + r)
    for rho, point_tol in ((RHO, 1e-5), (100.0, 1e-7)):
        sol, rep = solve_cbf_qp_with_report(
            u_nom, A, b, -U, U, backend="exact", slack_penalty=rho
        )
        assert not bool(sol.feasible.any()) and bool(rep.reliable.all())
        assert not bool(rep.fallback.any())
        args = (u_nom.numpy(), A.numpy(), b.numpy())
        ref = [clarabel_qp(*(x[i] for x in args), rho=rho)[1] for i in range(B)]
        ref = np.stack(ref)
        ours = relaxed_objective(sol.u.numpy(), *args, rho)
        theirs = relaxed_objective(ref, *args, rho)
        assert (ours <= theirs * (1 + 1e-9) + 1e-9).all()
        assert np.abs(sol.u.numpy() - ref).max() <= point_tol
        # the slack is the relaxed optimum's largest row violation
        viol = (b - (A @ sol.u[..., None]).squeeze(-1)).clamp(min=0).amax(-1)
        assert torch.allclose(sol.slack, viol, rtol=0, atol=1e-12)


def test_agrees_with_qpth_on_a_subset(assert_close):
    u_nom, A, b = feasible_family(80, 8, 7, seed=31)
    u_i, A_i, b_i = infeasible_family(20, 8, 7, seed=32)
    u_nom, A, b = torch.cat([u_nom, u_i]), torch.cat([A, A_i]), torch.cat([b, b_i])
    ex, rep = solve_cbf_qp_with_report(u_nom, A, b, -U, U, backend="exact")
    qp = solve_cbf_qp(u_nom, A, b, -U, U, backend="qpth")
    assert bool(rep.reliable.all())
    assert torch.equal(ex.feasible, qp.feasible)
    assert int((~ex.feasible).sum()) == 20
    assert_close(ex.u[:80], qp.u[:80], 1e-6)
    assert_close(ex.u[80:], qp.u[80:], 1e-5)  # qpth on the relaxed problem


@pytest.mark.parametrize("loop", ["compiled", "torch"])
def test_traced_path_equals_eager(monkeypatch, loop):
    """What torch.compile / torch.export trace (both problems on every element,
    the loop as the compiled op or as ``torch.while_loop``, the small Cholesky
    solves elementwise) gives the eager answer: the same verdicts, and the same solution to
    rounding (amplified by the relaxed problem's ρ = 1e6). The multipliers are
    certified on both paths but are compared only where unique: on degenerate
    problems a rounding difference can end the loop on another working set of
    the same optimum."""
    if loop == "torch":
        monkeypatch.setattr(native, "active_set_op", lambda like: None)
    parts = [FAMILIES[name](20, 42, 7, seed=k) for k, name in enumerate(FAMILIES, 50)]
    u_nom, A, b = (torch.cat(x) for x in zip(*parts, strict=True))
    lb, ub = torch.full_like(u_nom, -U), torch.full_like(u_nom, U)
    eager = many_rows.solve_many_rows(u_nom, A, b, lb, ub, rho=RHO)
    monkeypatch.setattr(torch.compiler, "is_compiling", lambda: True)
    monkeypatch.setattr(torch, "while_loop", _python_while_loop)
    monkeypatch.setattr(torch, "cond", _python_cond)
    traced = many_rows.solve_many_rows(u_nom, A, b, lb, ub, rho=RHO)
    assert torch.equal(eager.feasible, traced.feasible)
    assert torch.equal(eager.certified, traced.certified)
    assert float((eager.u - traced.u).abs().amax()) <= 1e-10 * U
    assert float((eager.slack - traced.slack).abs().amax()) <= 1e-10
    unique = slice(0, 20)  # the family "feasible": no degenerate vertex
    assert float((eager.nu - traced.nu)[unique].abs().amax()) <= 1e-10
    assert bool(eager.certified.all()) and int((~eager.feasible).sum()) == 20
    # a batch the hard problem certifies whole (the relaxed loop skips every
    # element): the same answer
    feasible = slice(0, 20)
    alone = many_rows.solve_many_rows(
        u_nom[feasible], A[feasible], b[feasible], lb[feasible], ub[feasible], rho=RHO
    )
    assert torch.equal(alone.u, traced.u[feasible]) and bool(alone.certified.all())
    assert not bool(alone.slack.any())
    # a batch of one, a feasible and an infeasible element
    for k in (0, 60):  # a feasible element, an infeasible one
        one = slice(k, k + 1)
        single = many_rows.solve_many_rows(
            u_nom[one], A[one], b[one], lb[one], ub[one], rho=RHO
        )
        assert float((single.u - traced.u[one]).abs().amax()) <= 1e-10 * U
        assert torch.equal(single.feasible, eager.feasible[one])
        assert bool(single.certified.all())


def test_eager_loop_dropping_finished_elements_changes_no_answer(
    monkeypatch, torch_loop
):
    """The eager loop goes on with the unfinished elements alone once few are
    left: every element takes the iterations it takes in the whole batch, so
    the answers are those of the loop that keeps every element (compaction
    off), on every family, for the hard and the relaxed problem: the same
    verdicts, the same solution to rounding (a batched product's rounding
    depends on the batch's size), the multipliers where they are unique (a
    rounding difference can end a degenerate problem on another working set
    of the same optimum)."""
    parts = [FAMILIES[name](60, 42, 7, seed=k) for k, name in enumerate(FAMILIES, 70)]
    u_nom, A, b = (torch.cat(x) for x in zip(*parts, strict=True))
    lb, ub = torch.full_like(u_nom, -U), torch.full_like(u_nom, U)
    rounds = []
    real_round = many_rows._round

    def counted(cons, st, z_nom, tol):
        rounds.append(st.z.shape[0])
        return real_round(cons, st, z_nom, tol)

    monkeypatch.setattr(many_rows, "_round", counted)
    compacted = many_rows.solve_many_rows(u_nom, A, b, lb, ub, rho=RHO)
    sizes = rounds.copy()
    monkeypatch.setattr(many_rows, "COMPACT_SHARE", 0.0)
    rounds.clear()
    whole = many_rows.solve_many_rows(u_nom, A, b, lb, ub, rho=RHO)
    assert len(set(rounds)) <= 2  # the hard batch, the relaxed one: never less
    assert min(sizes) < min(rounds)  # the compacted loop did shrink
    assert torch.equal(compacted.feasible, whole.feasible)
    assert torch.equal(compacted.certified, whole.certified)
    assert bool(whole.certified.all()) and int((~whole.feasible).sum()) == 60
    assert float((compacted.u - whole.u).abs().amax()) <= 1e-12 * U
    assert float((compacted.slack - whole.slack).abs().amax()) <= 1e-12
    unique = slice(0, 60)  # the family "feasible": no degenerate vertex
    assert float((compacted.nu - whole.nu)[unique].abs().amax()) <= 1e-12


def _counting_while_loop(trips: list):
    """``torch.while_loop``'s semantics eagerly, appending ``(batch, trips)``
    of every loop run to ``trips``."""

    def while_loop(cond, body, carried):
        n = 0
        while bool(cond(*carried)):
            carried = body(*carried)
            n += 1
        trips.append((carried[1].shape[0], n))  # carried[1]: the state's z
        return carried

    return while_loop


def test_every_traced_loop_runs_at_least_once(monkeypatch, torch_loop):
    """AOTInductor (torch 2.13) returns a wrong carried value from a
    ``while_loop`` that runs zero times, so no traced loop may: the hard
    problem's parts and the relaxed problem's (a feasible batch, whose
    elements all skip it, one infeasible element among feasible ones, and a
    whole infeasible batch), at a batch below and at one above
    COMPACT_MIN_BATCH."""
    trips = []
    monkeypatch.setattr(torch.compiler, "is_compiling", lambda: True)
    monkeypatch.setattr(torch, "while_loop", _counting_while_loop(trips))
    monkeypatch.setattr(torch, "cond", _python_cond)
    for B in (30, many_rows.COMPACT_MIN_BATCH):
        feas = FAMILIES["feasible"](B, 42, 7, seed=3)
        infeas = FAMILIES["infeasible"](B, 42, 7, seed=4)
        one_bad = [torch.cat([a[1:], c[:1]]) for a, c in zip(feas, infeas, strict=True)]
        for u_nom, A, b in (feas, one_bad, infeas):
            trips.clear()
            lb, ub = torch.full_like(u_nom, -U), torch.full_like(u_nom, U)
            sol = many_rows.solve_many_rows(u_nom, A, b, lb, ub, rho=RHO)
            assert bool(sol.certified.all())
            assert trips and min(n for _, n in trips) >= 1, trips


def test_traced_loop_in_two_parts_changes_no_answer(monkeypatch, torch_loop):
    """Traced at B >= COMPACT_MIN_BATCH, the hard problem's loop runs on the
    whole batch until at most half is left, then on those alone (a second
    ``while_loop`` of fixed size behind a ``torch.cond``): the answers of the
    one loop over the whole batch."""
    parts = [FAMILIES[name](20, 42, 7, seed=k) for k, name in enumerate(FAMILIES, 90)]
    u_nom, A, b = (torch.cat(x) for x in zip(*parts, strict=True))
    lb, ub = torch.full_like(u_nom, -U), torch.full_like(u_nom, U)
    B = u_nom.shape[0]
    assert B >= many_rows.COMPACT_MIN_BATCH
    trips = []
    monkeypatch.setattr(torch.compiler, "is_compiling", lambda: True)
    monkeypatch.setattr(torch, "while_loop", _counting_while_loop(trips))
    monkeypatch.setattr(torch, "cond", _python_cond)
    two = many_rows.solve_many_rows(u_nom, A, b, lb, ub, rho=RHO)
    part = many_rows._compact_size(B)
    # the hard problem in two parts, then the relaxed one in one
    assert [size for size, _ in trips] == [B, part, B], trips
    monkeypatch.setattr(many_rows, "COMPACT_MIN_BATCH", 10**9)
    trips.clear()
    one = many_rows.solve_many_rows(u_nom, A, b, lb, ub, rho=RHO)
    assert [size for size, _ in trips] == [B, B]
    assert torch.equal(two.feasible, one.feasible)
    assert torch.equal(two.certified, one.certified) and bool(one.certified.all())
    assert float((two.u - one.u).abs().amax()) <= 1e-12 * U
    assert float((two.slack - one.slack).abs().amax()) <= 1e-12
    unique = slice(0, 20)  # the family "feasible": no degenerate vertex
    assert float((two.nu - one.nu)[unique].abs().amax()) <= 1e-12


def _python_cond(pred, true_fn, false_fn, operands):
    """``torch.cond``'s semantics, run eagerly."""
    return true_fn(*operands) if bool(pred) else false_fn(*operands)


def _python_while_loop(cond, body, carried):
    """``torch.while_loop``'s semantics, run eagerly (the real one refuses to
    run outside a trace when ``is_compiling`` is patched)."""
    while bool(cond(*carried)):
        carried = body(*carried)
    return carried


# rows scaled by 1e4 or 1e-6 are beyond the certificates' scale (rows of
# size O(1)): qpth's fallback fails its check there too, and warns
@pytest.mark.filterwarnings("ignore::torchcbf.errors.NumericalWarning")
@pytest.mark.parametrize("r", [1, 2, 8, 42])
def test_rows_the_whole_box_meets_change_no_answer(r):
    """Two rows every point of the box meets, with ``b = -4.6e18`` (a
    normalised row of a near-zero ``A``: a link point on a joint axis), added
    to feasible problems: the same answers, certified. They used to set the
    tolerances' scale, so the nominal came back certified while it broke the
    other rows."""
    u_nom, A, b = feasible_family(64, r, 7, seed=7)
    g = torch.Generator().manual_seed(1)
    A2 = torch.cat([A, _unit(g, 64, 2, 7)], 1)
    b2 = torch.cat([b, torch.full((64, 2), -4.6e18, dtype=f64)], 1)
    sol, _ = solve_cbf_qp_with_report(u_nom, A, b, -U, U, backend="exact")
    got, rep = solve_cbf_qp_with_report(u_nom, A2, b2, -U, U, backend="exact")
    assert bool(rep.reliable.all()) and not bool(rep.fallback.any())
    assert bool(got.feasible.all())
    assert float((got.u - sol.u).abs().max()) <= 1e-12
    gap = (A @ got.u[..., None]).squeeze(-1) - b
    assert float(gap.min()) >= -1e-12


def test_no_nan_on_hostile_inputs():
    """Zero rows, huge and tiny rows, duplicated contradictory rows, a box of
    zero width in one coordinate: finite answers, flags consistent."""
    g = torch.Generator().manual_seed(5)
    B, r, s = 64, 12, 5
    A = torch.randn(B, r, s, generator=g, dtype=f64)
    A[:8] = 0.0
    A[8:16] *= 1e4
    A[16:24] *= 1e-6
    A[24:32, 1] = -A[24:32, 0]
    b = torch.randn(B, r, generator=g, dtype=f64)
    u_nom = 3 * torch.randn(B, s, generator=g, dtype=f64)
    lo = torch.full((s,), -U, dtype=f64)
    lo[2] = 0.5
    hi = torch.full((s,), U, dtype=f64)
    hi[2] = 0.5
    sol, rep = solve_cbf_qp_with_report(u_nom, A, b, lo, hi, backend="exact")
    assert bool(torch.isfinite(sol.u).all()) and bool(torch.isfinite(sol.slack).all())
    assert bool(((sol.u >= lo) & (sol.u <= hi)).all())
    gap = (A @ sol.u[..., None]).squeeze(-1) - b
    tol = 1e-9 * (1 + b.abs().amax(-1) + A.abs().amax((-1, -2)) * U)
    met = sol.feasible & rep.reliable
    assert bool((gap.amin(-1)[met] >= -tol[met]).all())
    assert bool((sol.slack[~sol.feasible] > 0).all())


def _nondegenerate(B, r, s, seed, margin=1e-2):
    """Feasible problems whose solution is strictly complementary by
    ``margin`` in every row and bound (so the active set is locally fixed)."""
    u_nom, A, b = feasible_family(B, r, s, seed)
    lb, ub = torch.full_like(u_nom, -U), torch.full_like(u_nom, U)
    sol = many_rows.solve_many_rows(u_nom, A, b, lb, ub, rho=RHO)
    gap = (A @ sol.u[..., None]).squeeze(-1) - b
    rows_ok = ((sol.nu > margin) & (gap.abs() < 1e-12)) | (
        (sol.nu == 0) & (gap > margin)
    )
    w = u_nom + (A.transpose(-1, -2) @ sol.nu[..., None]).squeeze(-1)
    box_ok = ((w - lb).abs() > margin) & ((w - ub).abs() > margin)
    keep = sol.certified & rows_ok.all(-1) & box_ok.all(-1)
    active = (sol.nu > 0).sum(-1) >= 2
    idx = torch.nonzero(keep & active).flatten()
    return u_nom[idx], A[idx], b[idx]


@pytest.mark.parametrize(
    ("r", "s", "fast"),
    [
        (3, 2, False),
        (42, 7, True),
        pytest.param(6, 3, False, marks=pytest.mark.slow),
        pytest.param(42, 7, False, marks=pytest.mark.slow),
    ],
)
def test_gradcheck(r, s, fast):
    """Exact gradients w.r.t. u_nom, A and b through the closed form on the
    active set (at least two active rows at each problem). Full mode perturbs
    every input entry (two solves each): 22 solves at 3 rows and 2 inputs;
    beyond that it is slow, and the default run checks a random projection
    of the Jacobian (fast mode: a wrong gradient still fails it)."""
    u_nom, A, b = _nondegenerate(2000, r, s, seed=9)
    k = 1 if r <= 3 else 2
    assert u_nom.shape[0] >= k
    args = tuple(x[:k].clone().requires_grad_() for x in (u_nom, A, b))

    def f(u_nom, A, b):
        return solve_cbf_qp(u_nom, A, b, -U, U, backend="exact").u

    assert torch.autograd.gradcheck(f, args, eps=1e-6, atol=1e-7, fast_mode=fast)


@pytest.mark.parametrize("fast", [True, pytest.param(False, marks=pytest.mark.slow)])
def test_gradcheck_relaxed(fast):
    """The relaxed solution (infeasible elements) is differentiable too."""
    u_nom, A, b = infeasible_family(40, 5, 3, seed=11)
    sol = solve_cbf_qp(u_nom, A, b, -U, U, backend="exact", slack_penalty=10.0)
    gap = (A @ sol.u[..., None]).squeeze(-1) - b
    inside = (sol.u.abs() < U - 1e-2).all(-1) & (gap.abs() > 1e-3).all(-1)
    idx = torch.nonzero(inside & ~sol.feasible).flatten()[:2]
    assert idx.numel() == 2
    args = tuple(x[idx].clone().requires_grad_() for x in (u_nom, A, b))

    def f(u_nom, A, b):
        out = solve_cbf_qp(u_nom, A, b, -U, U, backend="exact", slack_penalty=10.0)
        return out.u, out.slack

    assert torch.autograd.gradcheck(f, args, eps=1e-6, atol=1e-7, fast_mode=fast)


def test_iteration_cap_leaves_elements_uncertified_not_wrong():
    """Stopped early (two rounds), the solver certifies only what it finished;
    the public path hands the rest to checked qpth and flags them."""
    u_nom, A, b = feasible_family(200, 42, 7, seed=13)
    lb, ub = torch.full_like(u_nom, -U), torch.full_like(u_nom, U)
    sol = many_rows.solve_many_rows(u_nom, A, b, lb, ub, rho=RHO, iters=8)
    full = many_rows.solve_many_rows(u_nom, A, b, lb, ub, rho=RHO)
    assert 0 < int(sol.certified.sum()) < 200 and bool(full.certified.all())
    good = sol.certified
    assert torch.equal(sol.u[good], full.u[good])


def test_the_compiled_loop_is_what_runs_on_the_cpu():
    """On the CPU (with the C++ compiler torch.compile needs) the loop is the
    compiled op, not silently the torch loop."""
    u_nom, A, b = feasible_family(8, 42, 7, seed=21)
    lb, ub = torch.full_like(u_nom, -U), torch.full_like(u_nom, U)
    many_rows.solve_many_rows(u_nom, A, b, lb, ub, rho=RHO)
    assert native.status() == "compiled"
    assert native.active_set_op(u_nom) is torch.ops.torchcbf.active_set


@pytest.mark.parametrize(("r", "s"), [(42, 7), (8, 3), (64, 12), (4, 2)])
def test_compiled_loop_equals_the_torch_loop(monkeypatch, r, s):
    """The op is the torch loop's method step for step: on every family, the
    same working set where the optimum's is unique (the family "feasible"),
    the same verdicts and certificates, the same solution to rounding, for
    the hard and the relaxed problem (the infeasible elements)."""
    names = [n for n in FAMILIES if r >= 5 or n != "infeasible"]
    parts = [FAMILIES[n](30, r, s, seed=k) for k, n in enumerate(names, 120)]
    u_nom, A, b = (torch.cat(x) for x in zip(*parts, strict=True))
    lb, ub = torch.full_like(u_nom, -U), torch.full_like(u_nom, U)
    tol = many_rows.SELECT_TOL * many_rows.C.problem_scale(u_nom, A, b, lb, ub)
    op_ws = many_rows.active_set(u_nom, A, b, lb, ub, tol=tol)
    op = many_rows.solve_many_rows(u_nom, A, b, lb, ub, rho=RHO)
    monkeypatch.setattr(native, "active_set_op", lambda like: None)
    torch_ws = many_rows.active_set(u_nom, A, b, lb, ub, tol=tol)
    ref = many_rows.solve_many_rows(u_nom, A, b, lb, ub, rho=RHO)
    unique = slice(0, 30)  # the family "feasible": no degenerate vertex
    for name in ("idx", "act", "done", "infeasible", "overflow"):
        assert torch.equal(
            getattr(op_ws, name)[unique], getattr(torch_ws, name)[unique]
        )
    assert float((op_ws.z - torch_ws.z)[unique].abs().amax()) <= 1e-12 * U
    assert torch.equal(op.feasible, ref.feasible)
    assert torch.equal(op.certified, ref.certified) and bool(op.certified.all())
    assert float((op.u - ref.u).abs().amax()) <= 1e-10 * U
    assert float((op.slack - ref.slack).abs().amax()) <= 1e-10
    assert float((op.nu - ref.nu)[unique].abs().amax()) <= 1e-10


def test_compiled_loop_in_float32_and_on_skipped_elements():
    """float32 problems (the op's other dtype) give the float64 answer to
    float32 rounding; skipped elements come back untouched: the clipped
    nominal, done, no iteration."""
    u_nom, A, b = feasible_family(40, 12, 5, seed=23)
    lb, ub = torch.full_like(u_nom, -U), torch.full_like(u_nom, U)
    tol = many_rows.SELECT_TOL * many_rows.C.problem_scale(u_nom, A, b, lb, ub)
    ws64 = many_rows.active_set(u_nom, A, b, lb, ub, tol=tol)
    f32 = [t.float() for t in (u_nom, A, b, lb, ub)]
    ws32 = many_rows.active_set(*f32, tol=tol.float() * 1e6)
    assert ws32.z.dtype == torch.float32 and bool(ws32.done.all())
    assert float((ws32.z.double() - ws64.z).abs().amax()) <= 1e-4
    skip = torch.arange(40) % 2 == 0
    ws = many_rows.active_set(u_nom, A, b, lb, ub, tol=tol, skip=skip)
    assert torch.equal(ws.z[skip], u_nom[skip].clamp(-U, U))
    assert bool(ws.done[skip].all())
    assert torch.equal(ws.z[~skip], ws64.z[~skip])


def test_an_op_that_cannot_be_built_falls_back_visibly(monkeypatch, tmp_path):
    """No compiler: a FallbackWarning naming the failed build, the torch
    loop's answers, and status() saying which loop runs."""
    monkeypatch.setattr(native, "_loaded", {"op": None, "error": None})
    monkeypatch.setenv("TORCHCBF_NATIVE_CACHE", str(tmp_path))
    monkeypatch.setenv("CXX", str(tmp_path / "no-such-compiler"))
    u_nom, A, b = feasible_family(20, 8, 7, seed=25)
    lb, ub = torch.full_like(u_nom, -U), torch.full_like(u_nom, U)
    with pytest.warns(FallbackWarning, match="compiled active-set loop"):
        sol = many_rows.solve_many_rows(u_nom, A, b, lb, ub, rho=RHO)
    assert native.status().startswith("torch loop (")
    assert bool(sol.certified.all())
    monkeypatch.setattr(
        native, "_loaded", {"op": torch.ops.torchcbf.active_set, "error": None}
    )
    again = many_rows.solve_many_rows(u_nom, A, b, lb, ub, rho=RHO)
    assert float((again.u - sol.u).abs().amax()) <= 1e-12 * U


def test_qpth_failing_its_first_factorisation_is_polished_not_a_crash():
    # 70 rows (over the exact backend's 64: qpth's turn) of which 10 are
    # `a·u >= -3e18`, always met but beyond what qpth's first KKT factorisation
    # survives: qpth returns no iterate at all, and the elements go to the exact
    # solver; the answer is Clarabel's on the problem without those rows
    g = torch.Generator().manual_seed(0)
    r, s = 70, 6
    A = _unit(g, 1, r, s)
    b = -torch.rand(1, r, generator=g, dtype=f64)
    b[0, :10] = -3e18
    u_nom = 3.0 * torch.randn(1, s, generator=g, dtype=f64)
    sol, rep = solve_cbf_qp_with_report(u_nom, A, b, -U, U)
    assert rep.backend == "qpth" and bool(rep.fallback.all())
    assert bool(sol.feasible.all()) and bool(torch.isfinite(sol.u).all())
    status, u_ref = clarabel_qp(u_nom[0].numpy(), A[0, 10:].numpy(), b[0, 10:].numpy())
    assert status == "Solved"
    assert float((sol.u[0] - torch.from_numpy(u_ref)).abs().max()) <= 1e-8


def test_qpth_returning_no_iterate_is_polished_not_a_crash(monkeypatch):
    # qpth returns None when its first KKT factorisation fails (seen on a
    # whole-arm cell's 120 rows, of which 15 had |b| ~ 1e18): every element
    # then goes to the exact solver; with no exact solver (polish=None) the
    # answer is flagged unreliable and finite, never NaN
    import qpth.qp

    import torchcbf.qp.qpth_backend as qb

    class NoIterate:
        def __init__(self, *args, **kwargs):
            pass

        def __call__(self, *args):
            return None

    monkeypatch.setattr(qpth.qp, "QPFunction", NoIterate)
    u_nom, A, b = feasible_family(3, 70, 6, seed=4)
    sol, rep = solve_cbf_qp_with_report(u_nom, A, b, -U, U)
    assert rep.backend == "qpth" and bool(rep.fallback.any())
    for k in range(3):
        status, u_ref = clarabel_qp(u_nom[k].numpy(), A[k].numpy(), b[k].numpy())
        assert status == "Solved"
        assert float((sol.u[k] - torch.from_numpy(u_ref)).abs().max()) <= 1e-8
    res = qb.solve_qpth(u_nom, A, b, -U * torch.ones(3, 6, dtype=f64),
                        U * torch.ones(3, 6, dtype=f64), rho=RHO)  # fmt: skip
    assert bool(torch.isfinite(res.u).all()) and not bool(res.reliable.any())


@pytest.mark.slow
def test_compiled_step_with_the_box_in_the_graph_equals_eager():
    # the rows of a 3-joint arm's whole-arm cell (2 spheres, a floor, joint
    # limits: 24 rows) at 8 states, element 3 infeasible. With the box
    # expanded inside the graph (as the filter's compiled and exported steps
    # do), torch 2.13 compiled the closed form's torch.cond wrong: element 3
    # came back 37 N·m off, certified
    from pathlib import Path

    from torchcbf.fastpath.compiled import compile_fn
    from torchcbf.qp.solve import make_box, solve_step

    data = torch.load(Path(__file__).with_name("data") / "cell_rows_infeasible.pt")
    A, b, u_nom = data["A"], data["b"], data["u"]
    box = make_box(data["u_min"], data["u_max"], u_nom.shape[-1], A.device)

    def step(u_nom, A, b):
        sol = solve_step(u_nom, A, b, box, RHO)
        return sol.u, sol.feasible, sol.certified

    with torch.no_grad():
        ref = step(u_nom, A, b)
        out = compile_fn(step, {})(u_nom, A, b)
    assert not bool(ref[1].all())  # an infeasible element among them
    assert float((out[0] - ref[0]).abs().max()) <= 1e-10
    assert torch.equal(out[1], ref[1]) and torch.equal(out[2], ref[2])
