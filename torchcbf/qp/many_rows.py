"""Exact QP for many rows and a box: a dual active-set method in fixed shapes.

Problem (per element): ``min ½‖z − z_nom‖²  s.t.  A z ≥ b,  lb ≤ z ≤ ub`` with
``A`` `r x n`. The ``m = r + 2n`` constraints (rows, lower and upper bounds)
are handled alike, as ``n_kᵀz ≥ c_k``. The method is Goldfarb and Idnani's
dual active-set method for the identity Hessian: start at the clipped nominal
(the violated bounds in the working set), then add the most violated constraint,
dropping working constraints whose multiplier would turn negative, until none
is violated. Every working set is linearly independent, so at most ``n`` of
them sit in ``n`` slots; the inverse of their Gram matrix is kept by rank-one
updates (no factorisation in the loop), and a fixed number of iterations with
masks (no data-dependent Python branch) keeps it traceable by ``torch.compile``
and ``torch.export``.

The relaxed problem ``min ½‖z − z_nom‖² + ½ρ‖σ‖²  s.t.  A z ≥ b − σ`` is the
same method on ``(z, √ρ σ)``: its rows gain a unit slack direction of their own,
which adds ``q = 1/ρ`` to their Gram diagonal and makes them always independent
(so its working set can exceed ``n``: it gets ``n + r`` slots; with a large
``ρ`` many rows end up violated by a hair at once).

Most elements of a batch are done after a few iterations and a few need many:
once at most :data:`COMPACT_SHARE` of the batch still iterates, the loop goes
on with those elements alone (eagerly after any round; traced, the hard
problem in a second loop of fixed size, see :func:`_traced_loop`). Elements
never mix, so each takes the iterations it would take in the whole batch.

On the CPU the loop is a compiled op (``active_set.cpp``, loaded by
:mod:`torchcbf.qp.native`): the same method step for step, each element
iterating alone until it is done, on its active slots only. The torch loop
here is the reference it is tested against and the loop on other devices
or where the op cannot be built.

The answer is then recomputed by the closed form on the final working set
(a small solve, the only step autograd sees; for the relaxed problem an
``n x n`` one, its slacks eliminated), and certified by its KKT residual.
Infeasibility is proven by a Farkas certificate (the loop's dual ray, or the
relaxed slacks), feasibility by a certified hard solution.
"""

from __future__ import annotations

import math
from typing import NamedTuple

import torch

from torchcbf import _linalg
from torchcbf.qp import _common as C
from torchcbf.qp import native

__all__ = ["ManyRowSolution", "solve_many_rows"]

# Selection threshold: a constraint whose normalised violation is below
# ``-SELECT_TOL * scale`` enters; far under the certificate's KKT_TOL, so a
# finished element certifies.
SELECT_TOL = 1e-12
# A normal whose part orthogonal to the working set has squared norm below
# ``INDEP_TOL`` of its own is taken as dependent (GI's ``z = 0`` case).
INDEP_TOL = 1e-10
# Dual direction entries below this fraction of the largest count as zero in
# the ratio test (rounding noise must not block an infeasibility verdict).
RATIO_TOL = 1e-11
# Reciprocal condition estimate of the final Gram matrix below which the
# closed form is refused (``ok`` False).
COND_TOL = 1e-13
# Margin over the relaxed KKT residual's rounding floor (see solve_relaxed).
RELAXED_ROUNDING = 8.0
# Iterations between two exact recomputations of the working set's inverse
# Gram matrix (see :func:`_refresh`).
REFRESH_EVERY = 4
# Share of the batch still iterating at or below which the loop goes on with
# those elements alone (a gather of the state costs less than a round on the
# finished ones); the traced loop's second part takes this share of the batch.
COMPACT_SHARE = 0.5
# Smallest static batch whose traced loop is compacted: below it a round on
# the whole batch costs little more than one on a part, and the second loop
# adds one to two minutes to the export (the cell: 165 -> 297 s at B = 4096).
COMPACT_MIN_BATCH = 64


def default_iterations(n: int, r: int) -> int:
    """Iteration cap of the active-set loop for ``n`` unknowns and ``r`` rows.

    Each iteration adds or drops one constraint; a solution has at most ``n``
    working constraints, but the most violated constraint first is not always
    one of them, and drops follow. Measured on the adversarial family of
    tests/qp/problems.py (nominal pushed against every row, about ``n`` rows
    active at the solution): at most 37 iterations for ``n = 7, r = 42`` and
    42 for ``r = 64``; the cap (61 there, rounded up to whole rounds) leaves
    room for harder cases, which otherwise come back uncertified.
    """
    return 3 * n + 12 + min(r, 4 * n)


class _Constraints(NamedTuple):
    """All constraints ``n_kᵀz ≥ c_k`` of a flat batch: ``normals`` `N x m x n`
    (rows, then ``e_j``, then ``−e_j``), ``rhs`` `N x m`, ``inv_norms`` `N x r`
    (1 for a zero row), the problem's ``A``, ``b``, ``lb``, ``ub`` and ``q``
    (``1/ρ`` on the rows of the relaxed problem, else 0)."""

    normals: torch.Tensor
    rhs: torch.Tensor
    inv_norms: torch.Tensor
    A: torch.Tensor
    b: torch.Tensor
    lb: torch.Tensor
    ub: torch.Tensor
    q: float


class _State(NamedTuple):
    """The active-set loop's state (``K`` slots).

    ``z`` `N x n`; ``idx`` `N x K` constraint of each slot, ``act`` `N x K`
    bool, ``lam`` `N x K` multipliers, ``H`` `N x K x K` inverse Gram matrix of
    the working set (zero outside it), ``W`` `N x n x K` working normals;
    ``p`` `N` the constraint being added, ``lam_p`` its multiplier so far,
    ``has_p``; ``done``, ``infeasible``, ``overflow`` (no free slot) `N` bool;
    ``ray`` `N x K`: where infeasible, ``n_p = Σ ray_k n_k`` with every
    ``ray_k ≤ 0`` (the dual ray that proves it, see :func:`farkas_rows`).
    """

    z: torch.Tensor
    idx: torch.Tensor
    act: torch.Tensor
    lam: torch.Tensor
    H: torch.Tensor
    W: torch.Tensor
    p: torch.Tensor
    lam_p: torch.Tensor
    has_p: torch.Tensor
    done: torch.Tensor
    infeasible: torch.Tensor
    overflow: torch.Tensor
    ray: torch.Tensor


class WorkingSet(NamedTuple):
    """What the active-set loop ends with (compiled op or torch loop):
    ``z`` `N x n`, slot constraints ``idx``, ``act``, multipliers ``lam``
    `N x K`, the constraint ``p`` `N` being added, flags ``done``,
    ``infeasible``, ``overflow`` `N` and the dual ``ray`` `N x K` (see
    :class:`_State`)."""

    z: torch.Tensor
    idx: torch.Tensor
    act: torch.Tensor
    lam: torch.Tensor
    p: torch.Tensor
    done: torch.Tensor
    infeasible: torch.Tensor
    overflow: torch.Tensor
    ray: torch.Tensor


def _constraints(A, b, lb, ub, q_rows: float) -> _Constraints:
    """Rows, lower and upper bounds as one list of constraints."""
    N, r, n = A.shape
    eye = torch.eye(n, dtype=A.dtype, device=A.device).expand(N, n, n)
    normals = torch.cat([A, eye, -eye], 1)
    rhs = torch.cat([b, lb, -ub], 1)
    row_norm = A.detach().norm(dim=-1)
    inv = torch.where(row_norm > 0, 1.0 / torch.where(row_norm > 0, row_norm, 1.0), 1.0)
    return _Constraints(normals, rhs, inv, A, b, lb, ub, float(q_rows))


def _q_of(cons: _Constraints, k: torch.Tensor) -> torch.Tensor | float:
    """The self term ``q`` of constraints ``k`` (0 for bounds)."""
    if cons.q == 0.0:
        return 0.0
    return (k < cons.b.shape[-1]).to(cons.rhs.dtype) * cons.q


def _initial_state(z_nom, lb, ub, r: int, K: int) -> _State:
    """The clipped nominal: slot ``j < n`` holds coordinate ``j``'s violated
    bound (multiplier its distance to the nominal), the others are empty."""
    N, n = z_nom.shape
    low, high = z_nom < lb, z_nom > ub
    j = torch.arange(n, device=z_nom.device)
    idx_box = torch.where(high, r + n + j, r + j)
    lam_box = torch.where(high, z_nom - ub, lb - z_nom).clamp(min=0.0)
    act_box = low | high
    pad = K - n
    idx = torch.cat([idx_box, idx_box.new_zeros(N, pad)], 1)
    act = torch.cat([act_box, act_box.new_zeros(N, pad)], 1)
    lam = torch.cat([lam_box * act_box, lam_box.new_zeros(N, pad)], 1)
    af = act.to(z_nom.dtype)
    H = torch.diag_embed(af)  # unit normals: the Gram matrix is the identity
    sign = torch.where(high, -1.0, 1.0).to(z_nom.dtype)
    W = torch.diag_embed(sign * act_box)
    W = torch.cat([W, W.new_zeros(N, n, pad)], 2)
    z = C.clip(z_nom, lb, ub)
    # four distinct flags: a traced while_loop refuses aliased loop inputs
    flags = [torch.zeros(N, dtype=torch.bool, device=z.device) for _ in range(4)]
    p, lam_p, ray = idx.new_zeros(N), z.new_zeros(N), lam.new_zeros(N, K)
    return _State(z, idx, act, lam, H, W, p, lam_p, *flags, ray)


# The loop's products: inside a compiled graph as broadcasts and sums, which
# the compiler fuses into the step's loops (a scatter or a bmm there is an
# external call with its own output buffer, every iteration); eagerly as
# scatters and bmm, which make no `N x a x b` temporaries.


def _matvec(M: torch.Tensor, v: torch.Tensor) -> torch.Tensor:
    """``M v`` for `N x a x b` and `N x b`."""
    if torch.compiler.is_compiling():
        return (M * v.unsqueeze(-2)).sum(-1)
    return (M @ v.unsqueeze(-1)).squeeze(-1)


def _in_working_set(idx: torch.Tensor, act: torch.Tensor, m: int) -> torch.Tensor:
    """`N x m` bool: constraint ``k`` sits in an active slot."""
    if torch.compiler.is_compiling():
        k = torch.arange(m, device=idx.device)
        return ((idx.unsqueeze(-1) == k) & act.unsqueeze(-1)).any(-2)
    in_w = torch.zeros(idx.shape[0], m, dtype=torch.float64, device=idx.device)
    return in_w.scatter_add(1, idx, act.to(torch.float64)) > 0


def _pick(cons: _Constraints, st: _State, tol):
    """The constraint to add: the pending one, else the most violated one
    (normalised); elements with none violated are done."""
    in_w = _in_working_set(st.idx, st.act, cons.rhs.shape[-1])
    z = st.z
    rows = (_matvec(cons.A, z) - cons.b) * cons.inv_norms
    viol = torch.cat([rows, z - cons.lb, cons.ub - z], 1)
    score = torch.where(in_w, torch.full_like(viol, torch.inf), viol)
    best, p_new = score.min(-1)
    start = ~st.has_p & ~st.done & (best < -tol)
    done = st.done | (~st.has_p & ~start)
    p = torch.where(st.has_p, st.p, p_new)
    return p, st.has_p | start, done


def _directions(cons: _Constraints, st: _State, p):
    """GI's primal direction ``d`` (part of ``n_p`` orthogonal to the working
    set), dual direction ``r`` and ``δ = d·n_p + q_p``, plus ``n_p``, ``c_p``."""
    n = st.z.shape[-1]
    n_p = cons.normals.gather(1, p.view(-1, 1, 1).expand(-1, 1, n)).squeeze(1)
    c_p = cons.rhs.gather(1, p.view(-1, 1)).squeeze(1)
    q_p = _q_of(cons, p)
    w = (st.W * n_p.unsqueeze(-1)).sum(-2)  # Wᵀ n_p, N x K
    r = _matvec(st.H, w)
    d = n_p - _matvec(st.W, r)
    delta = (d * n_p).sum(-1) + q_p
    return n_p, c_p, q_p, r, d, delta


def _step(cons: _Constraints, st: _State, tol) -> _State:
    """One GI iteration: a step towards meeting constraint ``p``, ending in
    adding it (full step) or dropping a working constraint (partial step)."""
    p, has_p, done = _pick(cons, st, tol)
    live = has_p & ~done
    n_p, c_p, q_p, r, d, delta = _directions(cons, st, p)
    viol_p = (n_p * st.z).sum(-1) + q_p * st.lam_p - c_p
    indep = delta > INDEP_TOL * ((n_p * n_p).sum(-1) + q_p)
    inf = torch.full_like(delta, torch.inf)
    t2 = torch.where(indep, -viol_p / torch.where(indep, delta, 1.0), inf)
    big = r.abs().amax(-1, keepdim=True)
    pos = st.act & (r > RATIO_TOL * big)
    ratio = torch.where(pos, st.lam / torch.where(pos, r, 1.0), torch.inf)
    t1, l = ratio.min(-1)
    infeasible = live & ~indep & ~pos.any(-1)
    move = live & ~infeasible
    t = torch.where(move, torch.minimum(t1, t2).clamp(min=0.0), 0.0)
    z = st.z + (t * indep).unsqueeze(-1) * d
    lam = torch.where(st.act, st.lam - t.unsqueeze(-1) * r, st.lam)
    lam_p = st.lam_p + t
    add = move & (t2 <= t1)
    drop = move & ~add
    st = st._replace(z=z, lam=lam, lam_p=lam_p, p=p, has_p=has_p, done=done)
    st = _add(st, add, n_p, r, delta)
    st = _drop(st, drop, l)
    return st._replace(
        done=st.done | infeasible,
        infeasible=st.infeasible | infeasible,
        ray=torch.where(infeasible.unsqueeze(-1), r, st.ray),
    )


def _add(st: _State, add, n_p, r, delta) -> _State:
    """Constraint ``p`` enters the first free slot (inverse Gram matrix by the
    bordering formula ``H + (r − e_j)(r − e_j)ᵀ/δ``)."""
    free = ~st.act
    has_free = free.any(-1)
    j = free.to(torch.int8).argmax(-1)
    overflow = add & ~has_free
    add = add & has_free
    e = torch.nn.functional.one_hot(j, st.act.shape[-1]).to(torch.bool) & add[:, None]
    ef = e.to(st.z.dtype)
    v = r - ef
    scale = torch.where(add, 1.0 / torch.where(add, delta, 1.0), 0.0)
    H = st.H + scale[:, None, None] * v.unsqueeze(-1) * v.unsqueeze(-2)
    return st._replace(
        idx=torch.where(e, st.p.unsqueeze(-1), st.idx),
        act=st.act | e,
        lam=torch.where(e, st.lam_p.unsqueeze(-1), st.lam),
        H=H,
        W=torch.where(e.unsqueeze(-2), n_p.unsqueeze(-1), st.W),
        lam_p=torch.where(add, 0.0, st.lam_p),
        has_p=st.has_p & ~add & ~overflow,
        done=st.done | overflow,
        overflow=st.overflow | overflow,
    )


def _drop(st: _State, drop, l) -> _State:
    """Working constraint ``l`` leaves (``H − h hᵀ/h_l``, ``h`` its column)."""
    K = st.act.shape[-1]
    e = torch.nn.functional.one_hot(l, K).to(torch.bool) & drop[:, None]
    ef = e.to(st.z.dtype)
    h = (st.H * ef.unsqueeze(-2)).sum(-1)
    hl = (h * ef).sum(-1)
    scale = torch.where(drop, 1.0 / torch.where(drop, hl, 1.0), 0.0)
    H = st.H - scale[:, None, None] * h.unsqueeze(-1) * h.unsqueeze(-2)
    keep = (~e).to(st.z.dtype)
    H = H * keep.unsqueeze(-1) * keep.unsqueeze(-2)
    return st._replace(
        act=st.act & ~e,
        lam=torch.where(e, 0.0, st.lam),
        H=H,
        W=st.W * keep.unsqueeze(-2),
    )


@torch.no_grad()
def farkas_rows(st: WorkingSet, r: int) -> torch.Tensor:
    """The row part `N x r` of the infeasibility ray ``y = e_p − Σ ray_k e_k``
    (the bounds' parts dropped: :func:`~torchcbf.qp._common.farkas_margin`
    maximises over the box itself); zero where no ray was found."""
    N = st.p.shape[0]
    y = st.ray.new_zeros(N, r + 1)
    rows = st.act & (st.idx < r) & st.infeasible.unsqueeze(-1)
    y = y.scatter_add(1, torch.where(rows, st.idx, r), -st.ray * rows)
    p_row = (st.infeasible & (st.p < r)).unsqueeze(-1)
    y = y.scatter_add(1, torch.where(p_row, st.p.unsqueeze(-1), r), p_row.to(y.dtype))
    return y[:, :r]


@torch.no_grad()
def active_set(
    z_nom, A, b, lb, ub, *, q_rows=0.0, slots=None, iters=None, tol, skip=None
):
    """Run the active-set loop (the compiled op where
    :func:`~torchcbf.qp.native.active_set_op` gives one, else the torch
    loop); the final :class:`WorkingSet` (no gradient).

    ``q_rows`` 0 for the hard problem, ``1/ρ`` for the relaxed one; ``slots``
    defaults to ``n`` (hard) or ``n + r`` (relaxed), enough for any answer;
    ``iters`` to :func:`default_iterations` (rounded up to whole rounds of
    ``REFRESH_EVERY``). ``tol`` `N` is the selection threshold. Elements
    where ``skip`` `N` bool is True start done (no iteration). The loop stops
    once every element is done (the op: each element by itself; the torch
    loop eagerly one host read per round, traced the condition of a
    ``torch.while_loop``).
    """
    N, r, n = A.shape
    if slots is None:
        slots = n if q_rows == 0.0 else n + r
    if iters is None:
        iters = default_iterations(n, r) + (slots - n)
    rounds = -(-iters // REFRESH_EVERY)
    op = native.active_set_op(z_nom)
    if op is not None:
        if skip is None:
            skip = torch.zeros(N, dtype=torch.bool, device=z_nom.device)
        tol = tol.to(z_nom.dtype)
        out = op(
            z_nom, A, b, lb, ub, tol, skip, float(q_rows), slots, rounds,
            REFRESH_EVERY, INDEP_TOL, RATIO_TOL,
        )  # fmt: skip
        return WorkingSet(*out)
    cons = _constraints(A, b, lb, ub, q_rows)
    st = _initial_state(z_nom, lb, ub, r, slots)
    if skip is not None:
        st = st._replace(done=st.done | skip)
    if torch.compiler.is_compiling():
        st = _traced_loop(cons, st, z_nom, tol, rounds)
    else:
        st = _eager_loop(cons, st, z_nom, tol, rounds)
    return WorkingSet(
        st.z, st.idx, st.act, st.lam, st.p, st.done, st.infeasible, st.overflow, st.ray
    )


def _eager_loop(cons: _Constraints, st: _State, z_nom, tol, rounds: int) -> _State:
    """The rounds eagerly, on the elements not yet done: once at most
    :data:`COMPACT_SHARE` of the batch still iterates, the loop goes on with
    those alone and writes them back at the end. Every element takes the same
    iterations as in the whole batch (the elements never mix); at B = 4096
    on the cell's 42 rows a quarter is left after the first round and under
    1 % after the second, so the later rounds cost a fraction of the first."""
    full, where = st, None  # ``where``: the batch indices of ``st``'s elements
    for _ in range(rounds):
        st = _round(cons, st, z_nom, tol)
        live = ~st.done
        n_live = int(live.sum())  # eagerly: stop once every element is done
        if n_live == 0:
            break
        if n_live <= COMPACT_SHARE * live.shape[0]:
            full = _put(full, where, st)
            keep = live.nonzero().squeeze(-1)
            where = keep if where is None else where[keep]
            st, cons = _take(st, keep), _take(cons, keep)
            z_nom, tol = z_nom[keep], tol[keep]
    return _put(full, where, st)


def _take(fields: tuple, keep: torch.Tensor) -> tuple:
    """The elements ``keep`` of every batch field (``_State`` or
    ``_Constraints``; a float, ``q``, is shared)."""
    return type(fields)(*(f[keep] if torch.is_tensor(f) else f for f in fields))


def _put(full: _State, where: torch.Tensor | None, st: _State) -> _State:
    """``full`` with the elements ``where`` replaced by ``st``'s (``st``
    itself when it is the whole batch)."""
    if where is None:
        return st
    return _State(*(f.index_copy(0, where, s) for f, s in zip(full, st, strict=True)))


def _round(cons: _Constraints, st: _State, z_nom, tol) -> _State:
    """``REFRESH_EVERY`` iterations, then the exact recomputation."""
    for _ in range(REFRESH_EVERY):
        st = _step(cons, st, tol)
    return _refresh(cons, st, z_nom)


def _traced_loop(cons: _Constraints, st: _State, z_nom, tol, rounds: int) -> _State:
    """The rounds as ``torch.while_loop``: traced once (an unrolled loop costs
    ``torch.export`` seconds per iteration), and it still stops once every
    element is done.

    The shapes are fixed, so the eager loop's compaction takes two loops here
    (the hard problem at a static batch of at least
    :data:`COMPACT_MIN_BATCH`): the whole batch until at most
    :func:`_compact_size` elements still iterate, then those (padded with done
    ones, which do not move) alone. No loop may run zero times: AOTInductor
    (torch 2.13) returns a wrong carried value from a ``while_loop`` that
    does (``scripts/aoti_zero_trip_while_loop.py`` shows it). So every loop's
    condition takes its first trip (a round on elements that are all done,
    as the relaxed problem's in a certified batch, changes none of them);
    the second loop sits behind a ``torch.cond`` that takes it only when an
    element is left and rounds remain.
    """
    k0 = torch.zeros((), dtype=torch.long, device=z_nom.device)
    size = _compact_size(st.z.shape[0]) if cons.q == 0.0 else None
    if size is None:
        return _while(cons, st, z_nom, tol, rounds, k0, size=0)[1]
    k, st = _while(cons, st, z_nom, tol, rounds, k0, size=size)
    keep = torch.sort(st.done.to(torch.uint8), stable=True).indices[:size]
    cons_p, st_p, z_p, tol_p = (
        _take(cons, keep),
        _take(st, keep),
        z_nom[keep],
        tol[keep],
    )

    # the part's constraints, nominal and tolerance reach the branches as
    # closures (lifted by torch.cond), its state as operands
    def rest(k, *fields):
        out = _while(cons_p, _State(*fields), z_p, tol_p, rounds, k, size=0)[1]
        return tuple(f.contiguous() for f in out)  # cond: equal strides

    def none_left(k, *fields):
        return tuple(f.clone().contiguous() for f in fields)

    more = (k < rounds) & ~st_p.done.all()
    sub = torch.cond(more, rest, none_left, (k, *st_p))
    return _put(st, keep, _State(*sub))


def _compact_size(batch) -> int | None:
    """Elements the traced loop's second part takes (``None``: no second
    part, for a dynamic batch or one under :data:`COMPACT_MIN_BATCH`)."""
    if type(batch) is not int or batch < COMPACT_MIN_BATCH:
        return None
    return math.ceil(COMPACT_SHARE * batch)


def _while(cons, st: _State, z_nom, tol, rounds: int, k0, size: int):
    """``(k, state)``: rounds from round ``k0`` while fewer than ``rounds``
    have run and more than ``size`` elements are not done."""

    def cond(k, *fields):
        # round 0 always runs, even where every element starts done (the
        # relaxed problem of a certified batch): AOTInductor returns a wrong
        # carried value from a loop that runs zero times (the second part of
        # a compacted loop starts later, behind a torch.cond that sees work)
        left = (~_State(*fields).done).sum() > size
        return (k < rounds) & (left | (k == 0))

    def body(k, *fields):
        return (k + 1, *_round(cons, _State(*fields), z_nom, tol))

    out = torch.while_loop(cond, body, (k0, *st))
    return out[0], _State(*out[1:])


def _refresh(cons: _Constraints, st: _State, z_nom) -> _State:
    """Recompute ``H``, ``λ`` and ``z`` from the working set (a Cholesky
    factorisation): the rank-one updates lose accuracy on ill-conditioned
    working sets (nearly parallel rows; the relaxed problem's ``q = 1/ρ``),
    by up to the condition number per drop. Elements whose Gram matrix is not
    numerically positive definite keep their state (and fail the final
    certificate if it was wrong)."""
    n, K = st.W.shape[-2:]
    af = st.act.to(st.z.dtype)
    q_w = _q_of(cons, st.idx) * af
    M = st.W.transpose(-1, -2) @ st.W + torch.diag_embed(q_w + (1.0 - af))
    L, ok = _linalg.cholesky(M)  # the identity where not ok (kept below)
    eye = torch.eye(K, dtype=M.dtype, device=M.device)
    H = (
        _linalg.cholesky_solve(eye.expand_as(M), L)
        * af.unsqueeze(-1)
        * af.unsqueeze(-2)
    )
    # the point of the working set plus the pending constraint's share so far
    n_p = cons.normals.gather(1, st.p.view(-1, 1, 1).expand(-1, 1, n)).squeeze(1)
    base = z_nom + (st.lam_p * st.has_p).unsqueeze(-1) * n_p
    c_w = cons.rhs.gather(1, st.idx) * af
    lam = _matvec(H, c_w - (st.W * base.unsqueeze(-1)).sum(-2))
    z = base + _matvec(st.W, lam)
    keep = ~ok | st.done
    return st._replace(
        z=torch.where(keep.unsqueeze(-1), st.z, z),
        lam=torch.where(keep.unsqueeze(-1), st.lam, lam),
        H=torch.where(keep[:, None, None], st.H, H),
    )


def closed_form(z_nom, A, b, lb, ub, idx, act, q_rows=0.0):
    """Solution and row multipliers on a working set, differentiably: the
    hard problem's ``K``-slot form, or the relaxed problem's ``n x n`` one.

    Returns:
        ``(z `N x n`, ν `N x r` row multipliers, ok `N` bool)``.
    """
    if q_rows == 0.0:
        return _hard_closed_form(z_nom, A, b, lb, ub, idx, act)
    return _relaxed_closed_form(z_nom, A, b, lb, ub, idx, act, 1.0 / q_rows)


def _relaxed_closed_form(z_nom, A, b, lb, ub, idx, act, rho: float):
    """The relaxed problem's solution on a working set, as an ``n x n`` solve.

    Its working set has up to ``n + r`` slots, but the slack of an active row
    is ``σᵢ = νᵢ/ρ``: eliminating it leaves ``min ½‖z − z_nom‖² +
    ½ρ Σ_R (bᵢ − aᵢz)²`` with the working bounds fixed. With ``g`` the free
    coordinates and ``A_g`` the working rows on them, ``(I + ρ A_gᵀA_g) z_g =
    g z_nom + ρ A_gᵀ (b_R − A_R z_fixed)`` and ``ν = ρ (b − A z)`` on the
    working rows: the same point and multipliers as the ``K``-slot system,
    at ``O(n³ + r n²)`` instead of ``O((n + r)³)`` (which dominated a
    compiled step, where every element runs it). The matrix's eigenvalues
    are at least 1, so ``ok`` only fails on non-finite input.
    """
    N, r, n = A.shape
    af = act.to(A.dtype)
    is_row = act & (idx < r)
    row_w = torch.zeros(N, r + 1, dtype=A.dtype, device=A.device)
    row_w = row_w.scatter_add(1, torch.where(is_row, idx, r), is_row.to(A.dtype))
    row_w = (row_w[:, :r] > 0).to(A.dtype)
    # bound slots: lower ``r + j`` fixes z_j = lb_j, upper ``r + n + j`` at ub_j
    j = (idx - r) % n
    low = act & (idx >= r) & (idx < r + n)
    high = act & (idx >= r + n)
    fixed = torch.zeros(N, n + 1, dtype=A.dtype, device=A.device)
    fixed = fixed.scatter_add(1, torch.where(low | high, j, n), af)[:, :n] > 0
    at_upper = torch.zeros(N, n + 1, dtype=A.dtype, device=A.device)
    at_upper = at_upper.scatter_add(1, torch.where(high, j, n), af)[:, :n] > 0
    g = (~fixed).to(A.dtype)
    z_fixed = torch.where(fixed, torch.where(at_upper, ub, lb), 0.0)
    Ag = A * row_w.unsqueeze(-1) * g.unsqueeze(-2)
    S = torch.eye(n, dtype=A.dtype, device=A.device) + rho * Ag.mT @ Ag
    rhs = g * z_nom + rho * C.rmatvec(Ag, row_w * (b - C.matvec(A, z_fixed)))
    L, ok = _linalg.cholesky(S)  # the identity where not ok
    zg = _linalg.cholesky_solve(rhs.unsqueeze(-1), L).squeeze(-1)
    # one step of iterative refinement (zero in exact arithmetic)
    res = (rhs - C.matvec(S, zg)).unsqueeze(-1)
    zg = zg + _linalg.cholesky_solve(res, L).squeeze(-1)
    z = zg * g + z_fixed
    nu = rho * row_w * (b - C.matvec(A, z))
    return torch.where(z > ub, ub, torch.where(z < lb, lb, z)), nu, ok


def _hard_closed_form(z_nom, A, b, lb, ub, idx, act):
    """Solution and row multipliers on the hard problem's working set.

    ``λ = M⁻¹ (c_W − N_Wᵀ z_nom)`` with ``M = N_WᵀN_W`` and
    ``z = z_nom + N_W λ`` (the projection onto the working constraints), clipped
    to the box (a hair outside by rounding; ``where`` keeps the gradient).
    Elements whose ``M`` is singular get the identity (``ok`` False), so that no
    NaN enters the graph.

    Returns:
        ``(z `N x n`, ν `N x r` row multipliers, ok `N` bool)``.
    """
    N, r, n = A.shape
    cons = _constraints(A, b, lb, ub, 0.0)
    K = idx.shape[-1]
    Wt = cons.normals.gather(1, idx.unsqueeze(-1).expand(N, K, n))  # N x K x n
    af = act.to(A.dtype)
    Wt = Wt * af.unsqueeze(-1)
    c_w = cons.rhs.gather(1, idx) * af
    M = _linalg.matmul(Wt, Wt.transpose(-1, -2)) + torch.diag_embed(1.0 - af)
    L, ok = _linalg.cholesky(M)
    with torch.no_grad():
        dg = L.diagonal(dim1=-2, dim2=-1) ** 2
        ok = ok & (dg.amin(-1) > COND_TOL * dg.amax(-1))
    eye = torch.eye(K, dtype=A.dtype, device=A.device)
    L = torch.where(ok[:, None, None], L, eye)
    rhs = c_w - C.matvec(Wt, z_nom) * af
    lam = _linalg.cholesky_solve(rhs.unsqueeze(-1), L).squeeze(-1)
    # one step of iterative refinement with the residual read off z; in
    # exact arithmetic the step is zero, so the gradient is unchanged
    z = z_nom + C.rmatvec(Wt, lam)
    res = (c_w - C.matvec(Wt, z)) * af
    lam = lam + _linalg.cholesky_solve(res.unsqueeze(-1), L).squeeze(-1)
    z = z_nom + C.rmatvec(Wt, lam)
    z = torch.where(z > ub, ub, torch.where(z < lb, lb, z))
    rows = act & (idx < r)
    nu = torch.zeros(N, r + 1, dtype=A.dtype, device=A.device)
    nu = nu.scatter_add(1, torch.where(rows, idx, r), lam * rows)
    return z, nu[:, :r], ok


class ManyRowSolution(NamedTuple):
    """Result of :func:`solve_many_rows` on a flat batch of ``N`` problems.

    Attributes:
        u: `N x s` minimiser (of the relaxed problem where infeasible).
        feasible: `N` bool; False only where a Farkas certificate (or a row
            the box cannot meet) proves the problem infeasible.
        slack: `N` largest row slack ``maxᵢ σᵢ`` (0 where feasible).
        certified: `N` bool, the answer's KKT residual is within tolerance
            (hard problem where feasible, relaxed one where infeasible) and
            the verdict is proven.
        nu: `N x r` row multipliers (of the relaxed problem where infeasible).

    Example:
        Two rows ``u_0 ≥ 1`` and ``u_0 + u_1 ≥ 2.5`` in ``|u_i| ≤ 2``:

        >>> import torch
        >>> from torchcbf.qp.many_rows import solve_many_rows
        >>> A = torch.tensor([[[1.0, 0.0], [1.0, 1.0]]], dtype=torch.float64)
        >>> b = torch.tensor([[1.0, 2.5]], dtype=torch.float64)
        >>> u_nom = torch.zeros(1, 2, dtype=torch.float64)
        >>> lb, ub = -2 * torch.ones(1, 2, dtype=torch.float64), 2 * torch.ones(1, 2, dtype=torch.float64)
        >>> sol = solve_many_rows(u_nom, A, b, lb, ub, rho=1e6)
        >>> sol.u.tolist(), sol.feasible.tolist(), sol.certified.tolist()
        ([[1.25, 1.25]], [True], [True])
    """

    u: torch.Tensor
    feasible: torch.Tensor
    slack: torch.Tensor
    certified: torch.Tensor
    nu: torch.Tensor


def solve_hard(z_nom, A, b, lb, ub, scale, iters=None):
    """The hard problem: ``(z, ν, certified, y)``.

    ``z`` is differentiable (closed form on the working set found with no
    gradient); ``y`` `N x r` is the loop's infeasibility ray on the rows (zero
    where it found none), which the caller checks as a Farkas certificate.
    """
    st = active_set(
        z_nom.detach(),
        A.detach(),
        b.detach(),
        lb.detach(),
        ub.detach(),
        iters=iters,
        tol=SELECT_TOL * scale,
    )
    z, nu, ok = closed_form(z_nom, A, b, lb, ub, st.idx, st.act)
    finished = st.done & ~st.infeasible & ~st.overflow
    good = finished & C.certify(z, nu, ok, z_nom, A, b, lb, ub, C.KKT_TOL * scale)
    return z, nu, good, farkas_rows(st, A.shape[1])


def relaxed_working_set(u_nom, A, b, lb, ub, rho: float, scale, iters=None, skip=None):
    """The relaxed problem's active-set loop (:func:`active_set` with
    ``q = 1/ρ``); where ``skip`` `N` is True it does not run."""
    return active_set(
        u_nom.detach(),
        A.detach(),
        b.detach(),
        lb.detach(),
        ub.detach(),
        q_rows=1.0 / rho,
        iters=iters,
        tol=SELECT_TOL * scale,
        skip=skip,
    )


def solve_relaxed(u_nom, A, b, lb, ub, rho: float, scale, iters=None, st=None):
    """The relaxed problem: ``(u, ν, σ, certified)`` with ``σ = ν/ρ``, on the
    working set ``st`` of :func:`relaxed_working_set` (run here if None).

    Its KKT conditions are those of the hard problem with ``b − σ`` for ``b``
    (``σ`` fixed), which is how it is certified, within ``KKT_TOL`` x scale
    plus the rounding floor of multipliers of size ``ρσ``.
    """
    q = 1.0 / rho
    if st is None:
        st = relaxed_working_set(u_nom, A, b, lb, ub, rho, scale, iters)
    u, nu, ok = closed_form(u_nom, A, b, lb, ub, st.idx, st.act, q)
    sigma = nu * q
    finished = st.done & ~st.overflow
    with torch.no_grad():
        b_eff = b - sigma
        # the residual's rounding floor: rows' multipliers are ρσ (up to ~1e7
        # for ρ = 1e6), and a backward-stable solve leaves A u + σ − b at
        # about eps·‖ν‖₁·max‖aᵢ‖² (measured: at most 0.8 of it)
        floor = RELAXED_ROUNDING * torch.finfo(A.dtype).eps * nu.abs().sum(-1)
        floor = floor * (A**2).sum(-1).amax(-1)
        tol = C.KKT_TOL * scale + floor
    good = finished & C.certify(u, nu, ok, u_nom, A, b_eff, lb, ub, tol)
    return u, nu, sigma, good


def solve_many_rows(u_nom, A, b, lb, ub, *, rho: float, iters=None):
    """Exact QP (hard, or relaxed where infeasible) on a flat batch, any ``r``.

    ``u_nom``, ``lb``, ``ub`` `N x s`, ``A`` `N x r x s`, ``b`` `N x r`, float64.
    Differentiable through the closed form on the active set. Under
    ``torch.compile`` / ``torch.export`` the shapes are fixed: the relaxed
    problem's loop and closed form run on the whole batch (certified elements
    skip the loop); eagerly they run only where the hard one is not
    certified.
    Feasibility: a certified hard solution proves it; a Farkas
    certificate (the active-set loop's dual ray, or the relaxed slacks ``σ``),
    or a row the box cannot meet, proves infeasibility. Elements with neither,
    or whose relaxed solution is not certified, are ``certified=False`` (the
    caller's fallback decides them).

    Returns:
        :class:`ManyRowSolution`.
    """
    with torch.no_grad():
        scale = C.problem_scale(u_nom, A, b, lb, ub)
        feas_tol = C.FEAS_TOL * scale
        row_bad = ((b - C.box_max(A, lb, ub)) > feas_tol.unsqueeze(-1)).any(-1)
    z, nu, good, ray = solve_hard(u_nom, A, b, lb, ub, scale, iters)
    good = good & ~row_bad
    hard = (z, nu, good, ray, row_bad, feas_tol)
    if not torch.compiler.is_compiling():
        # eagerly, only the uncertified elements (few) need the relaxed problem
        rest = torch.nonzero(~good).squeeze(-1)
        i = (rest,)
        sub = solve_relaxed(u_nom[i], A[i], b[i], lb[i], ub[i], rho, scale[i], iters)
        relaxed = (
            z.index_put(i, sub[0]),
            nu.index_put(i, sub[1]),
            torch.zeros_like(nu).index_put(i, sub[2]),
            torch.zeros_like(good).index_put(i, sub[3]),
        )
        return ManyRowSolution(*_verdicts(A, b, lb, ub, *hard, *relaxed))
    # fixed shapes: the loop and the closed form on every element (the
    # certified ones skip the loop). Not behind a torch.cond skipping the
    # closed form when every element is certified: torch 2.13's inductor
    # compiled that cond wrong when the bounds were computed in the graph
    # (the filter's box expanded to the batch), returning a wrong relaxed
    # answer, certified, for an infeasible element after the first two
    # (tests/qp/test_many_rows.py); the closed form costs ~20 % of the solve
    st = relaxed_working_set(u_nom, A, b, lb, ub, rho, scale, iters, skip=good)
    relaxed = solve_relaxed(u_nom, A, b, lb, ub, rho, scale, st=st)
    return ManyRowSolution(*_verdicts(A, b, lb, ub, *hard, *relaxed))


def _verdicts(
    A, b, lb, ub, z, nu, good, ray, row_bad, feas_tol, ur, nur, sigma, good_r
):
    """``(u, feasible, slack, certified, ν)`` from the hard problem's answer
    and the relaxed one's (``ur``, ``nur``, ``σ``, its certificate)."""
    with torch.no_grad():
        # the loop's ray, or the relaxed slacks (close to a ray for a large
        # ρ), proves infeasibility
        Ad, bd, lbd, ubd = A.detach(), b.detach(), lb.detach(), ub.detach()
        margin = torch.maximum(
            C.farkas_margin(ray, Ad, bd, lbd, ubd),
            C.farkas_margin(sigma.detach(), Ad, bd, lbd, ubd),
        )
        infeasible = ~good & (row_bad | (margin > feas_tol))
        proven = infeasible & good_r
        feasible = ~infeasible
    u = torch.where(feasible.unsqueeze(-1), z, ur)
    nu = torch.where(feasible.unsqueeze(-1), nu, nur)
    slack = torch.where(feasible, 0.0, sigma.amax(-1)).to(u.dtype)
    certified = good | proven
    return u, feasible, slack, certified, nu
