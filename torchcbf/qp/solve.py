"""The CBF-QP ``u* = argmin ‖u − u_nom‖²  s.t.  A u ≥ b,  u_min ≤ u ≤ u_max``.

Batched over any leading dims. When no ``u`` in the box meets every row, the
relaxed problem ``min ‖u − u_nom‖² + ρ‖σ‖²  s.t.  A u ≥ b − σ, σ ≥ 0`` (box kept
hard) is solved instead and reported as ``feasible=False`` with
``slack = maxᵢ σᵢ``. Infeasibility is returned, not warned about: the caller
(e.g. :class:`~torchcbf.SafetyFilter`) decides how loud to be.

One row with the exact backend (a single CBF and the input limits, the common
case) takes :func:`~torchcbf.qp.one_row.solve_one_row`, a fixed handful of tensor
ops on the broadcast inputs; everything else the general path (flatten, screen
the inactive elements, backend on the rest).
"""

from __future__ import annotations

import functools
import math
from dataclasses import dataclass, field
from typing import NamedTuple

import torch

from torchcbf._validation import check_finite, check_positive, check_tensor
from torchcbf.errors import ConfigurationError, ShapeError
from torchcbf.qp import _common as C
from torchcbf.qp.exact import solve_exact, solve_plain
from torchcbf.qp.many_rows import solve_many_rows
from torchcbf.qp.one_row import certify_one_row, solve_one_row
from torchcbf.qp.qpth_backend import solve_qpth

BACKENDS = ("auto", "exact", "qpth")
# "auto" uses the exact solver up to this many rows (the active-set solver of
# qp/many_rows.py is tested against Clarabel up to 64 rows), else qpth
EXACT_MAX_ROWS = 64
_F64 = torch.float64


class QPSolution(NamedTuple):
    """Solution of a batch of CBF-QPs.

    Attributes:
        u: `... x s` minimiser (of the relaxed problem where infeasible).
        feasible: `...` bool, whether the hard problem has a feasible point.
        slack: `...` largest row slack ``maxᵢ σᵢ`` (0 where feasible).

    Example:
        Three 2-input problems in ``|u_i| ≤ 2``: ``u_0 ≤ 0.5`` (active, then
        inactive), and ``u_0 ≥ 3`` (infeasible: relaxed by a slack of 1):

        >>> import torch
        >>> from torchcbf.qp import solve_cbf_qp
        >>> u_nom = torch.tensor([[1.0, 0.0], [-1.0, 0.0], [0.0, 0.0]], dtype=torch.float64)
        >>> A = torch.tensor([[[-1.0, 0.0]], [[-1.0, 0.0]], [[1.0, 0.0]]], dtype=torch.float64)
        >>> b = torch.tensor([[-0.5], [-0.5], [3.0]], dtype=torch.float64)
        >>> sol = solve_cbf_qp(u_nom, A, b, -2.0, 2.0)  # A u >= b
        >>> sol.u.round(decimals=6).tolist()
        [[0.5, 0.0], [-1.0, 0.0], [2.0, 0.0]]
        >>> sol.feasible.tolist(), sol.slack.round(decimals=3).tolist()
        ([True, True, False], [0.0, 0.0, 1.0])
    """

    u: torch.Tensor
    feasible: torch.Tensor
    slack: torch.Tensor


@dataclass
class SolveReport:
    """Diagnostics of one :func:`solve_cbf_qp` call (internal, for tests and tools).

    ``reliable`` `...` bool: False where no certified answer was found.
    ``fallback`` `...` bool: True where another solver than ``backend``
    answered (exact → qpth for uncertified or infeasible several-row elements,
    qpth → exact where qpth's answer failed its check). ``stats`` holds the
    backend's counts, e.g. ``n_check_failed`` (qpth answers the KKT check caught).
    """

    backend: str
    reliable: torch.Tensor
    n_active: int
    stats: dict = field(default_factory=dict)
    fallback: torch.Tensor | None = None


class Box(NamedTuple):
    """Input bounds prepared once for the solvers (float64, ``lb ≤ ub`` checked).

    ``lb``, ``ub`` `... x s`; ``lohi`` `... x 2 x s` (``lb`` over ``ub``);
    ``lb_row``, ``ub_row`` `... x 1 x s`; ``absmax`` ``max |bound|`` `... x 1`
    (a float for float bounds, whose tensors are `1` wide and broadcast).
    Finiteness is left to the solve's own check. ``batch`` is the bounds' batch
    shape.
    """

    lb: torch.Tensor
    ub: torch.Tensor
    lohi: torch.Tensor
    lb_row: torch.Tensor
    ub_row: torch.Tensor
    absmax: torch.Tensor | float
    batch: tuple


def make_box(u_min, u_max, s: int, device) -> Box | None:
    """A :class:`Box` from ``u_min``, ``u_max`` (floats or `... x s` tensors).

    Returns None where the bounds are not plainly valid (wrong type or shape,
    ``u_min > u_max``, NaN); the general path then raises the precise error.
    """
    if isinstance(u_min, (int, float)) and isinstance(u_max, (int, float)):
        lo, hi = float(u_min), float(u_max)
        if not (math.isfinite(lo) and math.isfinite(hi) and lo <= hi):
            return None
        lohi = torch.tensor([[lo], [hi]], dtype=_F64, device=device)
        absmax = max(abs(lo), abs(hi))
        lb, ub = lohi[0], lohi[1]
        return Box(lb, ub, lohi, lb, ub, absmax, ())
    bounds = []
    for t in (u_min, u_max):
        if isinstance(t, (int, float)):
            t = torch.tensor(float(t), dtype=_F64, device=device)
        if not isinstance(t, torch.Tensor) or not t.is_floating_point():
            return None
        if t.dim() == 0:
            t = t.expand(s)
        if t.shape[-1] != s:
            return None
        bounds.append(t if t.dtype == _F64 else t.to(_F64))
    lb, ub = bounds
    if lb.shape != ub.shape:
        try:
            lb, ub = torch.broadcast_tensors(lb, ub)
        except RuntimeError:
            return None
    if not bool((lb <= ub).all()):
        return None
    lohi = torch.stack((lb, ub), -2)
    absmax = torch.linalg.vector_norm(lohi, math.inf, dim=(-2, -1)).unsqueeze(-1)
    lb_row, ub_row = lb.unsqueeze(-2), ub.unsqueeze(-2)
    return Box(lb, ub, lohi, lb_row, ub_row, absmax, lb.shape[:-1])


def _bound(value, name: str, s: int, ref: torch.Tensor) -> torch.Tensor:
    if isinstance(value, (int, float)):
        value = torch.tensor(float(value), dtype=torch.float64, device=ref.device)
    check_tensor(value, name)
    if value.dim() == 0:
        value = value.expand(s)
    if value.shape[-1] != s:
        raise ShapeError(
            f"expected `{name}` of shape (..., {s}), got {tuple(value.shape)}"
        )
    check_finite(value, name)
    return value


def _validate(u_nom, A, b, u_min, u_max, backend, slack_penalty):
    if backend not in BACKENDS:
        raise ConfigurationError(
            f"unknown `backend` {backend!r}; choose one of {BACKENDS}"
        )
    check_positive(slack_penalty, "slack_penalty")
    check_tensor(u_nom, "u_nom")
    if u_nom.dim() < 1:
        raise ShapeError(
            f"expected `u_nom` of shape (..., s), got {tuple(u_nom.shape)}"
        )
    s = u_nom.shape[-1]
    check_tensor(A, "A")
    if A.dim() < 2 or A.shape[-1] != s:
        raise ShapeError(f"expected `A` of shape (..., r, {s}), got {tuple(A.shape)}")
    r = A.shape[-2]
    check_tensor(b, "b")
    if b.dim() < 1 or b.shape[-1] != r:
        raise ShapeError(f"expected `b` of shape (..., {r}), got {tuple(b.shape)}")
    lb = _bound(u_min, "u_min", s, u_nom)
    ub = _bound(u_max, "u_max", s, u_nom)
    for t, name in ((u_nom, "u_nom"), (A, "A"), (b, "b")):
        check_finite(t, name)
    try:
        batch = torch.broadcast_shapes(
            u_nom.shape[:-1], A.shape[:-2], b.shape[:-1], lb.shape[:-1], ub.shape[:-1]
        )
    except RuntimeError as e:
        raise ShapeError(
            "batch shapes do not broadcast: `u_nom` "
            f"{tuple(u_nom.shape)}, `A` {tuple(A.shape)}, `b` {tuple(b.shape)}, "
            f"`u_min` {tuple(lb.shape)}, `u_max` {tuple(ub.shape)}"
        ) from e
    if bool((lb > ub).any()):
        raise ConfigurationError("expected `u_min` <= `u_max` elementwise")
    return batch, s, r, lb, ub


def solve_cbf_qp(
    u_nom: torch.Tensor,
    A: torch.Tensor,
    b: torch.Tensor,
    u_min: float | torch.Tensor,
    u_max: float | torch.Tensor,
    *,
    backend: str = "auto",
    slack_penalty: float = 1e6,
) -> QPSolution:
    """Solve ``min ‖u − u_nom‖²  s.t.  A u ≥ b,  u_min ≤ u ≤ u_max``, batched.

    Differentiable w.r.t. ``u_nom``, ``A``, ``b``, ``u_min`` and ``u_max``.
    Elements whose clipped nominal already meets every row return it (a closed
    form, whatever the backend); the rest go to the backend. Computation is in
    float64; ``u`` and ``slack`` come back in the inputs' dtype.

    Args:
        u_nom: `... x s` nominal input.
        A: `... x r x s` rows of ``A u ≥ b``.
        b: `... x r`.
        u_min, u_max: floats, `s` or `... x s` tensors (finite).
        backend: ``"exact"`` (one-row breakpoint root, else a dual active-set
            method; exact, certified per element; uncertified elements go
            to qpth), ``"qpth"`` (interior point, KKT-checked), or ``"auto"``
            (exact for ``r ≤ EXACT_MAX_ROWS`` = 64, else qpth).
        slack_penalty: ``ρ > 0`` of the relaxed problem.

    Returns:
        :class:`QPSolution` ``(u `... x s`, feasible `...` bool, slack `...`)``.

    Raises:
        ShapeError: an argument's shape does not fit (the message names it).
        NonFiniteError: an argument holds NaN or inf.
        ConfigurationError: ``u_min > u_max``, unknown ``backend``, ``ρ ≤ 0``.
    """
    return _solve(u_nom, A, b, u_min, u_max, None, backend, slack_penalty)[0]


def solve_cbf_qp_with_report(
    u_nom, A, b, u_min, u_max, *, backend="auto", slack_penalty=1e6, one_row=True
) -> tuple[QPSolution, SolveReport]:
    """:func:`solve_cbf_qp` plus a :class:`SolveReport` of what the backend did.

    ``one_row=False`` sends one-row problems down the general path too (the
    reference the one-row solver is tested against).
    """
    sol, _, report = _solve(
        u_nom, A, b, u_min, u_max, None, backend, slack_penalty, True, one_row
    )
    return sol, report


def solve_in_box(
    u_nom: torch.Tensor,
    A: torch.Tensor,
    b: torch.Tensor,
    u_min: float | torch.Tensor,
    u_max: float | torch.Tensor,
    box: Box | None,
    *,
    backend: str = "auto",
    slack_penalty: float = 1e6,
    active_tol: float = 1e-7,
    report: bool = False,
):
    """:func:`solve_cbf_qp` with the bounds prepared once (``make_box``).

    For callers that solve many times in the same box (the filter); ``box`` is
    ``make_box(u_min, u_max, ...)`` or None. Returns ``(solution, active)``
    with which rows are active, ``A u − b ≤ active_tol (1 + |b|)``, `... x r`
    bool; ``report=True`` adds the :class:`SolveReport` (certificates and
    solver fallbacks per element).
    """
    sol, res, rep = _solve(
        u_nom, A, b, u_min, u_max, box, backend, slack_penalty, report
    )
    with torch.no_grad():
        # one row: where the row cuts the clipped nominal it is met (A u − b is
        # 0, or −σ relaxed), elsewhere u is that clipped nominal
        gap = (
            (A @ sol.u.unsqueeze(-1)).squeeze(-1) if res is None else res.value[..., :1]
        )
        gap = gap - b
        active = torch.add(gap, b.abs(), alpha=-active_tol) <= active_tol
    return (sol, active, rep) if report else (sol, active)


class StepSolution(NamedTuple):
    """The QP of one traceable filter step (:func:`solve_step`).

    ``u`` `... x s`; ``feasible``, ``slack``, ``certified`` `...`; ``gap``
    ``A u − b`` `... x r`; ``check`` finite exactly when every input of the
    QP is finite and (several rows) the answer is certified.
    """

    u: torch.Tensor
    check: torch.Tensor
    feasible: torch.Tensor
    slack: torch.Tensor
    certified: torch.Tensor
    gap: torch.Tensor


def solve_step(u_nom, A, b, box: Box, rho: float) -> StepSolution:
    """The exact QP in fixed shapes, for the compiled and exported step.

    One row: the breakpoint root (:func:`~torchcbf.qp.one_row.solve_one_row`);
    up to ``EXACT_MAX_ROWS`` rows: the dual active-set method
    (:func:`~torchcbf.qp.many_rows.solve_many_rows`). ``u_nom`` `... x s`,
    ``A`` `... x r x s`, ``b`` `... x r` of one batch shape, float64;
    ``box`` from :func:`make_box`. No Python branch on the data.

    Raises:
        ConfigurationError: more than ``EXACT_MAX_ROWS`` rows.
    """
    r, s = A.shape[-2], A.shape[-1]
    if r == 1:
        res = solve_one_row(u_nom, A, b, box, rho)
        certified = certify_one_row(res, u_nom, A, b, box)
        gap = res.value[..., :1] - b
        return StepSolution(
            res.u,
            res.check,
            res.feasible.squeeze(-1),
            res.slack.squeeze(-1),
            certified,
            gap,
        )
    if r > EXACT_MAX_ROWS:
        raise ConfigurationError(
            f"the exact QP of a compiled or exported step takes at most "
            f"{EXACT_MAX_ROWS} rows, got {r}; call the filter eagerly (backend "
            f"'auto' or 'qpth' solves it with qpth)"
        )
    batch = A.shape[:-2]
    flat = (-1, s)
    # copies, not views: a float box's bounds are views of one tensor, and
    # torch.while_loop refuses inputs that alias each other
    lb = box.lb.expand(*batch, s).reshape(flat).clone()
    ub = box.ub.expand(*batch, s).reshape(flat).clone()
    un, An, bn = u_nom.reshape(flat), A.reshape(-1, r, s), b.reshape(-1, r)
    sol = solve_many_rows(un, An, bn, lb, ub, rho=rho)
    # uncertified answers (the iteration cap, degenerate rows) are not
    # returned from the traced step: its caller redoes the call eagerly,
    # where checked qpth decides them and info.fallback says so
    check = un.sum(-1) + An.sum((-2, -1)) + bn.sum(-1)
    check = torch.where(sol.certified, check, math.nan)
    u = sol.u.reshape(*batch, s)
    gap = (A @ u.unsqueeze(-1)).squeeze(-1) - b
    return StepSolution(
        u,
        check.reshape(batch),
        sol.feasible.reshape(batch),
        sol.slack.reshape(batch),
        sol.certified.reshape(batch),
        gap,
    )


def _qpth_polished(u_nom, A, b, lb, ub, *, rho):
    """qpth, checked; answers that fail the check twice go to the exact solver."""
    return solve_qpth(u_nom, A, b, lb, ub, rho=rho, polish=solve_plain)


def _exact_with_qpth(u_nom, A, b, lb, ub, *, rho):
    """The exact solver; what it cannot certify (or decide, with several
    infeasible rows) goes to checked qpth, without a second hand-back."""
    fallback = functools.partial(solve_qpth, polish=None)
    return solve_exact(u_nom, A, b, lb, ub, rho=rho, fallback=fallback)


# The fallback policy between the backends, in one place: each backend hands
# what it cannot certify to the other once (and the result says so).
_BACKEND_SOLVERS = {"exact": _exact_with_qpth, "qpth": _qpth_polished}


def _one_row_case(u_nom, A, b, backend) -> bool:
    """Whether the call is one row with the exact backend (shapes, types only)."""
    return (
        (backend == "exact" or backend == "auto")
        and isinstance(u_nom, torch.Tensor)
        and isinstance(A, torch.Tensor)
        and isinstance(b, torch.Tensor)
        and u_nom.dim() >= 1
        and A.dim() >= 2
        and b.dim() >= 1
        and A.shape[-2] == 1
        and b.shape[-1] == 1
        and A.shape[-1] == u_nom.shape[-1] > 0
        and u_nom.is_floating_point()
        and A.is_floating_point()
        and b.is_floating_point()
    )


def _broadcasts(*shapes) -> bool:
    """Whether batch shapes broadcast (without a call when they are all equal)."""
    if len({sh for sh in shapes if sh}) <= 1:
        return True
    try:
        torch.broadcast_shapes(*shapes)
    except RuntimeError:
        return False
    return True


def _solve(
    u_nom, A, b, u_min, u_max, box, backend, slack_penalty, report=False, one_row=True
):
    """Dispatch: the one-row solver where it applies and passes its checks."""
    if one_row and _one_row_case(u_nom, A, b, backend):
        rho = float(slack_penalty)
        if box is None:
            box = make_box(u_min, u_max, u_nom.shape[-1], u_nom.device)
        if (
            0.0 < rho < math.inf
            and box is not None
            and _broadcasts(u_nom.shape[:-1], A.shape[:-2], b.shape[:-1], box.batch)
        ):
            out = _solve_one_row(u_nom, A, b, box, rho, report)
            if out is not None:
                return out
    return _solve_general(u_nom, A, b, u_min, u_max, backend, slack_penalty)


def _solve_one_row(u_nom, A, b, box, rho, report):
    """The one-row solver; None when its fused input check fails."""
    out_dtype = u_nom.dtype
    if A.dtype != out_dtype or b.dtype != out_dtype:
        out_dtype = torch.promote_types(
            torch.promote_types(out_dtype, A.dtype), b.dtype
        )
    un = u_nom if u_nom.dtype == _F64 else u_nom.to(_F64)
    An = A if A.dtype == _F64 else A.to(_F64)
    bn = b if b.dtype == _F64 else b.to(_F64)
    res = solve_one_row(un, An, bn, box, rho)
    # NaN / inf in any input reaches `check`; then the general path validates
    # (and raises the precise error) or, after a mere overflow, solves
    if not math.isfinite(res.check.sum()):
        return None
    u, slack = res.u, res.slack.squeeze(-1)
    if out_dtype != _F64:
        u, slack = u.to(out_dtype), slack.to(out_dtype)
    sol = QPSolution(u, res.feasible.squeeze(-1), slack)
    rep = None
    if report:
        reliable = certify_one_row(res, un, An, bn, box)
        n_active = int(res.active.sum())
        stats = {"n": n_active, "n_infeasible": int((~res.feasible).sum())}
        stats |= {"n_uncertified": 0, "n_to_qpth": 0}
        stats["n_unreliable"] = int((~reliable).sum())
        fallback = torch.zeros_like(reliable)
        rep = SolveReport(
            "exact", reliable, n_active, stats if n_active else {}, fallback
        )
    return sol, res, rep


def _solve_general(u_nom, A, b, u_min, u_max, backend, slack_penalty):
    """Flatten, screen the inactive elements, solve the rest with the backend."""
    batch, s, r, lb, ub = _validate(u_nom, A, b, u_min, u_max, backend, slack_penalty)
    out_dtype = torch.promote_types(torch.promote_types(u_nom.dtype, A.dtype), b.dtype)
    f64 = torch.float64
    N = 1
    for d in batch:
        N *= d
    un = u_nom.to(f64).expand(*batch, s).reshape(N, s)
    An = A.to(f64).expand(*batch, r, s).reshape(N, r, s)
    bn = b.to(f64).expand(*batch, r).reshape(N, r)
    lbn = lb.to(f64).expand(*batch, s).reshape(N, s)
    ubn = ub.to(f64).expand(*batch, s).reshape(N, s)
    used = (
        backend if backend != "auto" else ("exact" if r <= EXACT_MAX_ROWS else "qpth")
    )
    if used == "exact" and r > EXACT_MAX_ROWS:
        raise ConfigurationError(
            f"the 'exact' backend takes at most {EXACT_MAX_ROWS} rows, got {r} "
            f"(`A` of shape {tuple(A.shape)}); use backend 'auto' or 'qpth'"
        )

    u = C.clip(un, lbn, ubn)
    feasible = torch.ones(N, dtype=torch.bool, device=un.device)
    reliable = torch.ones(N, dtype=torch.bool, device=un.device)
    fallback = torch.zeros(N, dtype=torch.bool, device=un.device)
    stats: dict = {}
    if r:
        with torch.no_grad():
            act = torch.nonzero((C.matvec(An, u) < bn).any(-1)).squeeze(-1)
        if act.numel():
            i = (act,)
            res = _BACKEND_SOLVERS[used](
                un[i], An[i], bn[i], lbn[i], ubn[i], rho=float(slack_penalty)
            )
            u = u.index_put(i, res.u)
            feasible[act] = res.feasible
            reliable[act] = res.reliable
            if res.fallback is not None:
                fallback[act] = res.fallback
            stats = res.stats
        viol = (bn - C.matvec(An, u)).clamp(min=0.0).amax(-1)
        slack = torch.where(feasible, torch.zeros_like(viol), viol)
    else:
        act = torch.zeros(0)
        slack = u.new_zeros(N)
    sol = QPSolution(
        u.reshape(*batch, s).to(out_dtype),
        feasible.reshape(batch),
        slack.reshape(batch).to(out_dtype),
    )
    rep = SolveReport(
        used, reliable.reshape(batch), int(act.numel()), stats, fallback.reshape(batch)
    )
    return sol, None, rep
