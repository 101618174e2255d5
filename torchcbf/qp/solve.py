"""The CBF-QP ``u* = argmin ‖u − u_nom‖²  s.t.  A u ≥ b,  u_min ≤ u ≤ u_max``.

Batched over any leading dims. When no ``u`` in the box meets every row, the
relaxed problem ``min ‖u − u_nom‖² + ρ‖σ‖²  s.t.  A u ≥ b − σ, σ ≥ 0`` (box kept
hard) is solved instead and reported as ``feasible=False`` with
``slack = maxᵢ σᵢ``. Infeasibility is returned, not warned about: the caller
(e.g. :class:`~torchcbf.SafetyFilter`) decides how loud to be.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import NamedTuple

import torch

from torchcbf._validation import check_finite, check_positive, check_tensor
from torchcbf.errors import ConfigurationError, ShapeError
from torchcbf.qp import _common as C
from torchcbf.qp.exact import solve_exact
from torchcbf.qp.qpth_backend import solve_qpth

BACKENDS = ("auto", "exact", "qpth")
EXACT_MAX_ROWS = 3  # "auto" uses the exact solver up to this many rows


class QPSolution(NamedTuple):
    """Solution of a batch of CBF-QPs.

    Attributes:
        u: `... x s` minimiser (of the relaxed problem where infeasible).
        feasible: `...` bool, whether the hard problem has a feasible point.
        slack: `...` largest row slack ``maxᵢ σᵢ`` (0 where feasible).
    """

    u: torch.Tensor
    feasible: torch.Tensor
    slack: torch.Tensor


@dataclass
class SolveReport:
    """Diagnostics of one :func:`solve_cbf_qp` call (internal, for tests and tools).

    ``reliable`` `...` bool: False where no certified answer was found (a
    :class:`~torchcbf.errors.NumericalWarning` was issued). ``stats`` holds the
    backend's counts, e.g. ``n_check_failed`` (qpth answers the KKT check caught).
    """

    backend: str
    reliable: torch.Tensor
    n_active: int
    stats: dict = field(default_factory=dict)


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
        backend: ``"exact"`` (dual breakpoint / active-set solver, exact and
            fast for few rows; uncertified elements go to qpth), ``"qpth"``
            (interior point, KKT-checked), or ``"auto"`` (exact for
            ``r ≤ 3``, else qpth).
        slack_penalty: ``ρ > 0`` of the relaxed problem.

    Returns:
        :class:`QPSolution` ``(u `... x s`, feasible `...` bool, slack `...`)``.

    Raises:
        ShapeError: an argument's shape does not fit (the message names it).
        NonFiniteError: an argument holds NaN or inf.
        ConfigurationError: ``u_min > u_max``, unknown ``backend``, ``ρ ≤ 0``.
    """
    sol, _ = solve_cbf_qp_with_report(
        u_nom, A, b, u_min, u_max, backend=backend, slack_penalty=slack_penalty
    )
    return sol


def solve_cbf_qp_with_report(
    u_nom, A, b, u_min, u_max, *, backend="auto", slack_penalty=1e6
) -> tuple[QPSolution, SolveReport]:
    """:func:`solve_cbf_qp` plus a :class:`SolveReport` of what the backend did."""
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

    u = C.clip(un, lbn, ubn)
    feasible = torch.ones(N, dtype=torch.bool, device=un.device)
    reliable = torch.ones(N, dtype=torch.bool, device=un.device)
    stats: dict = {}
    if r:
        with torch.no_grad():
            act = torch.nonzero((C.matvec(An, u) < bn).any(-1)).squeeze(-1)
        if act.numel():
            i = (act,)
            solver = solve_exact if used == "exact" else solve_qpth
            res = solver(un[i], An[i], bn[i], lbn[i], ubn[i], rho=float(slack_penalty))
            u = u.index_put(i, res.u)
            feasible[act] = res.feasible
            reliable[act] = res.reliable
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
    report = SolveReport(used, reliable.reshape(batch), int(act.numel()), stats)
    return sol, report
