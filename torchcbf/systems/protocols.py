"""What a system may offer beyond ``f``, ``g`` and ``D``, declared as Protocols.

The barrier chain and the simulation loop read these capabilities; a system
declares them by having the attributes and methods (structural typing), and
the first validated call of a constraint method checks what was declared.
"""

from __future__ import annotations

from typing import Any, Protocol, runtime_checkable

import torch

__all__ = ["SecondOrderSystem", "SharedPassSystem", "shared_terms"]


@runtime_checkable
class SecondOrderSystem(Protocol):
    """``x = [q, q']`` with ``f = [q'; a(x)]``, ``g = [0; B(x)]``, ``D = [0; I]``,
    and one kinematics pass giving ``a``, ``B`` and the site kinematics.

    Attributes:
        second_order: ``True`` (the declaration the chain's cheaper paths need).
        nq: size of ``q``.

    Example:
        A system declares the capability by having it (``runtime_checkable``):

        >>> from types import SimpleNamespace
        >>> import torch
        >>> from torchcbf.systems import SecondOrderSystem
        >>> class UnitMass:  # q'' = u: a = 0, B = I
        ...     second_order, nq = True, 1
        ...     def second_order_terms(self, x):
        ...         zero = torch.zeros_like(x[..., 1:])
        ...         return SimpleNamespace(acc=zero, B=torch.ones_like(zero)[..., None])
        >>> isinstance(UnitMass(), SecondOrderSystem), isinstance(object(), SecondOrderSystem)
        (True, False)
        >>> UnitMass().second_order_terms(torch.zeros(4, 2)).B.shape
        torch.Size([4, 1, 1])
    """

    second_order: bool
    nq: int

    def second_order_terms(self, x: torch.Tensor) -> Any:
        """The pass at ``x`` `(..., 2 nq)`: an object with ``acc`` `(..., nq)`,
        ``B`` `(..., nq, s)` and what the system's barriers read (e.g. the
        Panda's ``ee`` site kinematics)."""
        ...


@runtime_checkable
class SharedPassSystem(Protocol):
    """A system that keeps its last kinematics pass for reuse (the nominal,
    every constraint and the simulation loop share one pass per state).

    Example:
        >>> import torch
        >>> from torchcbf.systems import SharedPassSystem, shared_terms
        >>> class Cached:
        ...     def __init__(self):
        ...         self.last = None  # (x, its pass)
        ...     def terms(self, x):
        ...         self.last = (x, x.sum())
        ...         return self.last[1]
        ...     def cached_terms(self, x):
        ...         return self.last[1] if self.last and self.last[0] is x else None
        >>> system, x = Cached(), torch.ones(3)
        >>> isinstance(system, SharedPassSystem)
        True
        >>> _ = system.terms(x)
        >>> shared_terms(system, x), shared_terms(system, x.clone())
        (tensor(3.), None)
        >>> shared_terms(object(), x) is None  # keeps no pass
        True
    """

    def cached_terms(self, x: torch.Tensor) -> Any:
        """The pass made on this very tensor ``x`` (unchanged since), or None."""
        ...


def shared_terms(system, x: torch.Tensor):
    """The kinematics pass ``system`` already made at this very ``x``, to reuse
    instead of recomputing it; ``None`` when the system keeps none
    (:class:`SharedPassSystem`) or has none for ``x``."""
    if torch.compiler.is_compiling():
        return None  # a traced graph keeps no Python-side cache (tensor versions)
    if isinstance(system, SharedPassSystem):
        return system.cached_terms(x)
    return None
