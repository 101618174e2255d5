"""Barrier functions ``h: (..., n) -> (...,)``; the safe set is ``{x : h(x) ≥ 0}``."""

from __future__ import annotations

from collections.abc import Callable

import torch
from torch import nn

from torchcbf._captured import captured_modules
from torchcbf._validation import check_tensor
from torchcbf.errors import ConfigurationError, ShapeError

__all__ = ["Barrier", "as_barrier"]


class Barrier(nn.Module):
    """A barrier ``h(x)`` from a batched torch function.

    Args:
        fn: ``h``, `(..., n)` -> `(...,)`, differentiable by autograd (an
            ``nn.Module`` is registered, so its parameters are seen; so are
            the modules a function reads, e.g. ``lambda x: net(x) - 0.1``, as
            ``captured``).
        relative_degree: ``m`` if known; constraint methods check that their
            ``alphas`` have this length.
        name: label used in messages and diagnostics.
        position_only: ``h`` depends on ``q = x[..., :nq]`` only, for a system
            with ``x = [q, q']`` (``system.second_order``); the chain then
            differentiates through the kinematics only. Checked on the first
            validated call of a constraint method.

    Raises:
        ConfigurationError: ``relative_degree`` is not a positive integer.

    Example:
        Stay inside the unit disk, ``h(x) = 1 - ‖x‖²``, batched over states:

        >>> import torch
        >>> from torchcbf import Barrier
        >>> h = Barrier(lambda x: 1.0 - (x**2).sum(-1), name="disk")
        >>> x = torch.tensor([[0.0, 0.0], [0.0, 1.0], [1.0, 1.0]], dtype=torch.float64)
        >>> h(x).tolist()
        [1.0, 0.0, -1.0]

        A subclass overrides :meth:`barrier` instead of passing ``fn``; a
        wrong output shape is reported:

        >>> class Wall(Barrier):
        ...     def barrier(self, x):
        ...         return 1.0 - x[..., 0]
        >>> Wall(relative_degree=2)(x).tolist()
        [1.0, 1.0, 0.0]
        >>> Barrier(lambda x: x, name="bad")(x)
        Traceback (most recent call last):
            ...
        torchcbf.errors.ShapeError: barrier `bad`: expected h(x) of shape (3,) for x of shape (3, 2), got (3, 2)
    """

    def __init__(
        self,
        fn: Callable[[torch.Tensor], torch.Tensor] | None = None,
        *,
        relative_degree: int | None = None,
        name: str | None = None,
        position_only: bool = False,
    ) -> None:
        super().__init__()
        if relative_degree is not None and (
            isinstance(relative_degree, bool)
            or not isinstance(relative_degree, int)
            or relative_degree < 1
        ):
            raise ConfigurationError(
                f"expected `relative_degree` a positive int, got {relative_degree!r}"
            )
        self.fn = fn
        # a function reading a network (``lambda x: net(x) - 0.1``): the
        # network's parameters are the barrier's (see torchcbf._captured)
        found = captured_modules(fn, exclude=(self,))
        if found:
            self.captured = nn.ModuleList(found)
        self.relative_degree = relative_degree
        self.position_only = bool(position_only)
        self.name = name or getattr(fn, "__name__", None) or type(self).__name__

    def barrier(self, x: torch.Tensor) -> torch.Tensor:
        """``h(x)``; subclasses override this instead of passing ``fn``."""
        if self.fn is None:
            raise NotImplementedError(f"{type(self).__name__} defines no barrier")
        return self.fn(x)

    def analytic_applies(self, system) -> bool:
        """Whether :meth:`analytic_terms` holds for ``system``'s
        ``second_order_terms`` (default: no analytic derivatives)."""
        return False

    def analytic_terms(self, terms, q: torch.Tensor, qd: torch.Tensor):
        """``(h, ∇_q h, ∂ḣ/∂q)`` with ``ḣ = ∇_q h·q'``: `(...,)`, `(..., nq)`,
        `(..., nq)`, from ``system.second_order_terms(x)`` (the analytic chain).
        Only called when :meth:`analytic_applies`."""
        raise NotImplementedError(f"{type(self).__name__} has no analytic terms")

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        """``h(x)``: `(..., n)` -> `(...,)`; raises :class:`ShapeError` otherwise."""
        check_tensor(x, "x")
        h = self.barrier(x)
        if not isinstance(h, torch.Tensor) or tuple(h.shape) != tuple(x.shape[:-1]):
            got = tuple(h.shape) if isinstance(h, torch.Tensor) else type(h).__name__
            raise ShapeError(
                f"barrier `{self.name}`: expected h(x) of shape {tuple(x.shape[:-1])} "
                f"for x of shape {tuple(x.shape)}, got {got}"
            )
        return h

    def extra_repr(self) -> str:
        return (
            f"name={self.name!r}, relative_degree={self.relative_degree}, "
            f"position_only={self.position_only}"
        )


def as_barrier(h) -> Barrier:
    """Wrap a plain callable in :class:`Barrier`; a :class:`Barrier` passes through."""
    if isinstance(h, Barrier):
        return h
    if callable(h):
        return Barrier(h)
    raise TypeError(
        f"expected `h` to be a Barrier or a callable, got {type(h).__name__}"
    )
