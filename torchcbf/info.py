"""What a safety-filter call reports: :class:`FilterInfo`, and
:class:`FilterStep`, the output of the filter's pure step function that the
compiled and exported steps run."""

from __future__ import annotations

from dataclasses import dataclass
from typing import TYPE_CHECKING, NamedTuple

import torch

if TYPE_CHECKING:
    from torchcbf.rows import ConstraintRows

__all__ = ["FilterInfo", "FilterStep", "step_info"]


@dataclass(frozen=True)
class FilterInfo:
    """What the filter did, per batch element.

    Attributes:
        feasible: `...` bool, whether the hard QP had a feasible point.
        slack: `...` largest row slack of the relaxed problem (0 if feasible);
            differentiable, a training loss can penalise it.
        active: `... x rows` bool, rows met with equality (within tolerance).
        A: `... x rows x s` the stacked rows (a single constraint's own
            tensor when it needs no broadcasting).
        b: `... x rows` the stacked right-hand sides (likewise).
        diag: one diagnostics object per constraint
            (:class:`~torchcbf.rows.RowDiagnostics` for the library's methods:
            ``psi``, ``psi_star``, ``h``, ``h_star``).
        certified: `...` bool, the answer met the QP's KKT conditions within
            tolerance (a :class:`~torchcbf.errors.NumericalWarning` where not).
        fallback: `...` bool, another solver than the backend's answered
            (a :class:`~torchcbf.errors.FallbackWarning` where so).
        rows_repaired: `...` bool, some row of the element was not formable
            in floating point (replaced by ``0·u ≥ 1``) or had ``|b|`` capped.
        path: which step ran: ``"eager"``, ``"compiled"`` or ``"exported"``.

    Example:
        >>> import torch
        >>> from torchcbf import FilterInfo
        >>> info = FilterInfo(
        ...     feasible=torch.tensor([True, False]), slack=torch.tensor([0.0, 0.3]),
        ...     active=torch.tensor([[True], [True]]), A=torch.ones(2, 1, 1),
        ...     b=torch.zeros(2, 1), diag=[])
        >>> info.infeasible_fraction
        0.5
    """

    feasible: torch.Tensor
    slack: torch.Tensor
    active: torch.Tensor
    A: torch.Tensor
    b: torch.Tensor
    diag: list
    certified: torch.Tensor | None = None
    fallback: torch.Tensor | None = None
    rows_repaired: torch.Tensor | None = None
    path: str = "eager"

    @property
    def infeasible_fraction(self) -> float:
        """The fraction of batch elements whose hard QP was infeasible."""
        n = self.feasible.numel()
        return float((~self.feasible).sum()) / n if n else 0.0


class FilterStep(NamedTuple):
    """The output of :meth:`SafetyFilter.step <torchcbf.SafetyFilter.step>`:
    one constraint's rows and the exact QP, as tensors only.

    Attributes:
        u: `... x s` the command.
        check: finite exactly when every input of the QP was.
        feasible, slack, certified: `...` as in :class:`FilterInfo`.
        active: `... x 1` as in :class:`FilterInfo`.
        rows: the constraint's :class:`~torchcbf.rows.ConstraintRows`.

    Example:
        >>> from torchcbf.info import FilterStep
        >>> FilterStep._fields[:3]
        ('u', 'check', 'feasible')
    """

    u: torch.Tensor
    check: torch.Tensor
    feasible: torch.Tensor
    slack: torch.Tensor
    active: torch.Tensor
    certified: torch.Tensor
    rows: ConstraintRows


def step_info(step: FilterStep, path: str) -> FilterInfo:
    """The :class:`FilterInfo` of a :class:`FilterStep` (the compiled and the
    exported step; one solver, so no fallback)."""
    rows = step.rows
    no_fallback = torch.zeros_like(step.feasible)
    return FilterInfo(
        step.feasible,
        step.slack,
        step.active,
        rows.A,
        rows.b,
        [rows.diagnostics],
        step.certified,
        no_fallback,
        rows.checks.rows_repaired,
        path,
    )
