"""What a constraint method returns (:class:`ConstraintRows`): its rows
``A u ≥ b`` with their diagnostics and the checks computed with them.

The rows are scaled to unit ``‖A‖`` (:func:`normalise_rows_flagged`); rows
that could not be formed in floating point are replaced and flagged, never
returned as NaN.
"""

from __future__ import annotations

import math
from typing import NamedTuple

import torch

__all__ = [
    "ConstraintRows",
    "RowChecks",
    "RowDiagnostics",
    "NamedRowDiagnostics",
    "normalise_rows",
    "normalise_rows_flagged",
    "as_constraint_rows",
]


class RowDiagnostics(NamedTuple):
    """The chain's values at the states, detached.

    Attributes:
        psi: `(..., m)` ``ψ_0 = h, ψ_1, …, ψ_{m-1}``.
        psi_star: `(..., m)` the functions the top row is built on (``ψ`` with
            the shrunk ones replaced; equal to ``psi`` without a shrink).
        h: `(...,)` ``h = ψ_0``.
        h_star: `(...,)` the shrunk barrier ``h − γ_1(h)`` (GP-P-HOCBF) or ``h``.

    A vector barrier's rows come with :class:`NamedRowDiagnostics` instead
    (the same tensors with a row axis, and the rows' names).

    Example:
        >>> import torch
        >>> from torchcbf.rows import RowDiagnostics
        >>> psi = torch.tensor([[0.5, -0.2]])
        >>> d = RowDiagnostics(psi, psi, psi[..., 0], psi[..., 0])
        >>> d.h.tolist()
        [0.5]
    """

    psi: torch.Tensor
    psi_star: torch.Tensor
    h: torch.Tensor
    h_star: torch.Tensor

    @property
    def row_names(self) -> None:
        """One unnamed row (see :class:`NamedRowDiagnostics`)."""
        return None


class NamedRowDiagnostics(NamedTuple):
    """:class:`RowDiagnostics` of a vector barrier's ``K`` rows (e.g.
    :class:`~torchcbf.barriers.CellBarrier`), with the rows' names.

    A type of its own, so that code walking ``RowDiagnostics._fields`` (all
    tensors) keeps working.

    Attributes:
        psi, psi_star: `(..., K, m)`.
        h, h_star: `(..., K)`.
        row_names: the ``K`` row names, in the rows' order.

    Example:
        >>> import torch
        >>> from torchcbf.rows import NamedRowDiagnostics
        >>> psi = torch.tensor([[[0.5, -0.2], [0.25, 0.3]]])  # one state, K = 2
        >>> d = NamedRowDiagnostics(psi, psi, psi[..., 0], psi[..., 0], ("a|ball", "q0_max"))
        >>> dict(zip(d.row_names, d.h[0].tolist()))
        {'a|ball': 0.5, 'q0_max': 0.25}
    """

    psi: torch.Tensor
    psi_star: torch.Tensor
    h: torch.Tensor
    h_star: torch.Tensor
    row_names: tuple[str, ...] = ()


class RowChecks(NamedTuple):
    """The checks computed with the rows, as tensors, so that a compiled or
    exported graph returns them and the caller raises afterwards.

    Attributes:
        rows_repaired: `(...,)` bool, a row of the element was not formable
            in floating point (replaced by ``0·u ≥ 1``) or had ``|b|`` capped;
            ``None`` before normalisation.
        gamma_violated: `(...,)` bool, ``∂γ/∂ψ ≥ 1`` at the element
            (GP-P-HOCBF with an ε that may increase), or ``None`` when the
            method has nothing to check.
        gamma_log_slope: `(...,)` ``log ∂γ/∂ψ`` where it was checked (for the
            error message), or ``None``.

    Example:
        >>> import torch
        >>> from torchcbf.rows import RowChecks
        >>> RowChecks(torch.tensor([False])).gamma_violated is None
        True
    """

    rows_repaired: torch.Tensor | None = None
    gamma_violated: torch.Tensor | None = None
    gamma_log_slope: torch.Tensor | None = None


class ConstraintRows(NamedTuple):
    """Rows ``A u ≥ b`` of the safety-filter QP at a batch of states.

    Attributes:
        A: `(..., r, s)` unit-norm rows (finite).
        b: `(..., r)` right-hand sides (finite).
        diagnostics: :class:`RowDiagnostics` (detached).
        checks: :class:`RowChecks`.

    Example:
        >>> import torch
        >>> import torchcbf as tc
        >>> class Integrator(tc.ControlAffineSystem):  # p' = v, v' = u
        ...     def __init__(self):
        ...         super().__init__(2, 1)
        ...     def f(self, x):
        ...         return torch.stack([x[..., 1], torch.zeros_like(x[..., 1])], -1)
        ...     def g(self, x):
        ...         return torch.tensor([[0.0], [1.0]], dtype=x.dtype).expand(
        ...             *x.shape[:-1], 2, 1)
        >>> method = tc.HOCBF(lambda x: 1.0 - x[..., 0], Integrator(), alphas=(1.0, 1.0))
        >>> rows = method.constraints(torch.tensor([[0.5, 1.0]], dtype=torch.float64))
        >>> rows.A.shape, rows.b.shape, rows.diagnostics.h.tolist()
        (torch.Size([1, 1, 1]), torch.Size([1, 1]), [0.5])
    """

    A: torch.Tensor
    b: torch.Tensor
    diagnostics: RowDiagnostics
    checks: RowChecks = RowChecks()


def normalise_rows(
    A: torch.Tensor, b: torch.Tensor
) -> tuple[torch.Tensor, torch.Tensor]:
    """Scale ``A u ≥ b`` to unit ``‖A‖`` where ``‖A‖ > 0``; always finite.

    See :func:`normalise_rows_flagged`, which also says which rows it repaired.

    Args:
        A: `(..., s)`; b: `(...,)`.

    Returns:
        ``(A, b)`` of the same shapes.
    """
    A, b, _ = normalise_rows_flagged(A, b)
    return A, b


def normalise_rows_flagged(A: torch.Tensor, b: torch.Tensor):
    """:func:`normalise_rows` and ``repaired`` `(...,)` bool: the rows changed
    beyond scaling.

    A row that could not be formed in floating point (non-finite entries, e.g.
    ``1/ε`` overflowing) becomes ``0·u ≥ 1`` (infeasible); ``|b|`` is capped at
    ``sqrt(finfo.max)`` so that the QP can square it. Both are flagged, so that
    the filter can report them (``FilterInfo.rows_repaired``).
    """
    bad = ~(torch.isfinite(A).all(-1) & torch.isfinite(b))
    A = torch.where(bad.unsqueeze(-1), torch.zeros_like(A), A)
    b = torch.where(bad, torch.ones_like(b), b)
    finfo = torch.finfo(b.dtype)
    cap = math.sqrt(finfo.max)
    norm = torch.linalg.vector_norm(A.detach(), dim=-1)
    capped = (
        b.detach() / torch.where(norm > 0, norm, torch.ones_like(norm))
    ).abs() > cap
    # a row whose norm squares to 0 (or whose b is capped) would send inf/NaN
    # back through the quotient rule (d(v/n)/dn = -v/n²) into the whole
    # batch's gradients: its division runs on detached inputs
    cut = capped | ((norm > 0) & (norm < math.sqrt(finfo.tiny)))
    A = torch.where(cut.unsqueeze(-1), A.detach(), A)
    b = torch.where(cut, b.detach(), b)
    norm = torch.linalg.vector_norm(A, dim=-1)
    safe = torch.where(norm > 0, norm, torch.ones_like(norm))
    repaired = bad | capped
    return A / safe.unsqueeze(-1), (b / safe).clamp(-cap, cap), repaired


def as_constraint_rows(out) -> ConstraintRows:
    """A constraint module's output as :class:`ConstraintRows`: a
    :class:`ConstraintRows` as it is, or a user module's ``(A, b, diag)``
    (``diag`` any object) without checks.

    Raises:
        TypeError: anything else.
    """
    if isinstance(out, ConstraintRows):
        return out
    if isinstance(out, tuple) and len(out) == 3:
        return ConstraintRows(out[0], out[1], out[2], RowChecks())
    raise TypeError(
        f"expected a constraint module's `constraints(x)` to return "
        f"ConstraintRows or (A, b, diag), got {type(out).__name__}"
    )
