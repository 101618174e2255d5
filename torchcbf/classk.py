"""Class-K functions ``α`` used by the HOCBF chain ``ψ_i = L_f ψ_{i-1} + α_i(ψ_{i-1})``.

An (extended) class-K function is continuous, strictly increasing and ``α(0) = 0``;
the chain applies it to negative arguments too, so functions are checked on a
symmetric grid. Each carries its inverse (the GP-P-HOCBF shrink functions compose
inverses) and its derivative.

Add your own either by subclassing :class:`ClassK` (implement ``forward`` and
``inverse``; ``derivative`` defaults to autograd) or with
:meth:`ClassK.from_functions`. Both are checked once, on a grid, when a constraint
method receives them (or at once for ``from_functions``).
"""

from __future__ import annotations

import math
from collections.abc import Callable

import numpy as np
import torch
from torch import nn

from torchcbf._captured import captured_modules
from torchcbf._validation import check_positive
from torchcbf.errors import ConfigurationError, NonFiniteError

__all__ = ["ClassK", "Linear", "as_class_k"]

_GRID = (-5.0, 5.0, 201)


def _named_tensors(module: nn.Module) -> list[tuple[str, torch.Tensor]]:
    return [*module.named_parameters(), *module.named_buffers()]


def all_finite(module: nn.Module) -> torch.Tensor:
    """A 0-d bool tensor: every floating parameter and buffer of ``module`` is
    finite. Builds no graph and does not synchronise with the device."""
    flags = [
        torch.isfinite(t.detach()).all()
        for _, t in _named_tensors(module)
        if t.is_floating_point()
    ]
    if not flags:
        return torch.tensor(True)
    device = flags[0].device
    return torch.stack([f.to(device) for f in flags]).all()


def check_finite_tensors(
    module: nn.Module, name: str, meaning: dict[str, str] | None = None
) -> None:
    """Raise :class:`NonFiniteError` naming the first non-finite parameter or
    buffer of ``module`` as ``name.<attribute>`` (one synchronisation when all
    are finite).

    Args:
        module: the module whose parameters and buffers are checked.
        name: how the caller calls ``module``.
        meaning: optional ``{attribute: what it sets}`` added to the message,
            e.g. ``{"lam_raw": "λ = softplus(lam_raw)"}``.
    """
    if bool(all_finite(module)):
        return
    meaning = meaning or {}
    for attr, t in _named_tensors(module):
        if not t.is_floating_point():
            continue
        bad = ~torch.isfinite(t.detach())
        if not bool(bad.any()):
            continue
        first = float(t.detach()[bad].reshape(-1)[0])
        what = f" (it sets {meaning[attr]})" if attr in meaning else ""
        if t.numel() == 1:
            state = f"is {first}"
        else:
            state = f"holds {int(bad.sum())} non-finite entries (first: {first})"
        raise NonFiniteError(f"`{name}.{attr}`{what} {state}; expected a finite value")


class ClassK(nn.Module):
    """Base class of an extended class-K function ``α: R -> R``.

    Subclasses implement :meth:`forward` and :meth:`inverse`, elementwise on
    tensors of any shape.

    Example:
        ``α(s) = sinh(s)``; :meth:`derivative` defaults to autograd:

        >>> import torch
        >>> from torchcbf.classk import ClassK
        >>> class Sinh(ClassK):
        ...     def forward(self, s):
        ...         return torch.sinh(s)
        ...     def inverse(self, s):
        ...         return torch.asinh(s)
        >>> alpha = Sinh()
        >>> alpha.check()  # α(0) = 0, increasing, inverse: on a grid on [-5, 5]
        >>> s = torch.tensor([-1.0, 0.0, 2.0], dtype=torch.float64)
        >>> alpha(s).round(decimals=4).tolist()
        [-1.1752, 0.0, 3.6269]
        >>> alpha.derivative(s).round(decimals=4).tolist()  # cosh(s)
        [1.5431, 1.0, 3.7622]

        The same from plain functions, checked at once:

        >>> ClassK.from_functions(torch.sinh, torch.asinh)(s).round(decimals=4).tolist()
        [-1.1752, 0.0, 3.6269]
        >>> ClassK.from_functions(torch.cosh, torch.acosh)
        Traceback (most recent call last):
            ...
        torchcbf.errors.ConfigurationError: `alpha` is not class-K: expected alpha(0) = 0, got 1.000e+00
    """

    def forward(self, s: torch.Tensor) -> torch.Tensor:
        """``α(s)``, elementwise; `(...)` -> `(...)`."""
        raise NotImplementedError

    def inverse(self, s: torch.Tensor) -> torch.Tensor:
        """``α^{-1}(s)``, elementwise; `(...)` -> `(...)`."""
        raise NotImplementedError

    def derivative(self, s: torch.Tensor) -> torch.Tensor:
        """``dα/ds`` elementwise; the default uses autograd (sum trick)."""
        with torch.enable_grad():
            s_ = s if s.requires_grad else s.detach().requires_grad_(True)
            (d,) = torch.autograd.grad(self(s_).sum(), s_, create_graph=s.requires_grad)
        return d

    def all_finite(self) -> torch.Tensor:
        """A 0-d bool tensor: every parameter and buffer is finite (no host
        synchronisation, so a compiled step can carry it out of its graph)."""
        return all_finite(self)

    def check_finite(self, name: str = "alpha") -> None:
        """Raise if a parameter or buffer holds NaN or inf (one synchronisation).

        Args:
            name: how the caller calls this function in the message.

        Raises:
            NonFiniteError: naming ``name.<parameter>``, e.g. "`alpha.log_k`
                (it sets k = exp(log_k)) is nan; expected a finite value".
        """
        check_finite_tensors(self, name, getattr(self, "_meaning", {}))

    def check(self, name: str = "alpha") -> None:
        """Check ``α(0) = 0``, strict increase and the inverse on a grid on [-5, 5].

        Raises:
            ConfigurationError: naming ``name`` and the failed property.
        """
        lo, hi, num = _GRID
        s = torch.linspace(lo, hi, num, dtype=torch.float64)
        with torch.no_grad():
            try:
                a = self(s)
                a0 = self(torch.zeros(1, dtype=torch.float64))
                back = self.inverse(a)
            except Exception as e:  # re-raised with the argument named
                raise ConfigurationError(
                    f"`{name}`: evaluating the class-K function on a test grid "
                    f"failed: {e}"
                ) from e
        if tuple(a.shape) != tuple(s.shape):
            raise ConfigurationError(
                f"`{name}` must act elementwise: expected shape {tuple(s.shape)}, "
                f"got {tuple(a.shape)}"
            )
        if not bool(torch.isfinite(a).all()):
            raise ConfigurationError(f"`{name}` is not finite on [{lo}, {hi}]")
        if abs(float(a0.reshape(-1)[0])) > 1e-10:
            raise ConfigurationError(
                f"`{name}` is not class-K: expected alpha(0) = 0, "
                f"got {float(a0.reshape(-1)[0]):.3e}"
            )
        if not bool((a[1:] > a[:-1]).all()):
            raise ConfigurationError(
                f"`{name}` is not class-K: not strictly increasing on [{lo}, {hi}]"
            )
        err = float((back - s).abs().max())
        if not err <= 1e-8 * (1.0 + hi):
            raise ConfigurationError(
                f"`{name}`: inverse(alpha(s)) differs from s by {err:.3e} "
                f"on the test grid"
            )

    @staticmethod
    def from_functions(
        fn: Callable[[torch.Tensor], torch.Tensor],
        inverse: Callable[[torch.Tensor], torch.Tensor],
        derivative: Callable[[torch.Tensor], torch.Tensor] | None = None,
        *,
        name: str = "alpha",
    ) -> ClassK:
        """Build a class-K function from plain torch functions, checked at once.

        Args:
            fn: ``α``, elementwise torch function.
            inverse: ``α^{-1}``.
            derivative: ``dα/ds``; autograd when ``None``.
            name: used in error messages.

        Raises:
            ConfigurationError: ``fn`` is not (extended) class-K on [-5, 5] or
                ``inverse`` does not invert it.
        """
        alpha = _FunctionClassK(fn, inverse, derivative)
        alpha.check(name)
        return alpha


class _FunctionClassK(ClassK):
    def __init__(self, fn, inverse, derivative) -> None:
        super().__init__()
        self._fn, self._inverse, self._derivative = fn, inverse, derivative
        # the networks the functions read are this module's (torchcbf._captured)
        found = captured_modules(fn, inverse, derivative, exclude=(self,))
        if found:
            self.captured = nn.ModuleList(found)

    def forward(self, s):
        return self._fn(s)

    def inverse(self, s):
        return self._inverse(s)

    def derivative(self, s):
        if self._derivative is None:
            return super().derivative(s)
        return self._derivative(s)


class Linear(ClassK):
    """``α(s) = k s`` with ``k > 0``.

    Learnable, ``log k`` is the ``nn.Parameter``: every real value an
    optimiser can reach gives ``k > 0``, a valid class-K gain.

    Args:
        k: the gain.
        learnable: store ``log k`` as an ``nn.Parameter`` (keeps ``k > 0``).

    Raises:
        ConfigurationError: ``k`` is not a finite number > 0.

    Example:
        >>> import torch
        >>> from torchcbf import Linear
        >>> alpha = Linear(2.0)
        >>> s = torch.tensor([-1.0, 0.5], dtype=torch.float64)
        >>> alpha(s).tolist(), alpha.inverse(s).tolist()
        ([-2.0, 1.0], [-0.5, 0.25])
        >>> alpha.derivative(s).tolist()
        [2.0, 2.0]
        >>> [name for name, _ in Linear(2.0, learnable=True).named_parameters()]
        ['log_k']
    """

    _meaning = {"log_k": "k = exp(log_k)"}

    def __init__(self, k: float, *, learnable: bool = False) -> None:
        super().__init__()
        log_k = torch.tensor(math.log(check_positive(k, "k")), dtype=torch.float64)
        if learnable:
            self.log_k = nn.Parameter(log_k)
        else:
            self.register_buffer("log_k", log_k)

    @property
    def k(self) -> torch.Tensor:
        """The gain as a 0-d tensor (differentiable when learnable)."""
        return self.log_k.exp()

    def gain(self, like: torch.Tensor) -> torch.Tensor:
        """``k`` in the dtype and device of ``like``."""
        return self.k.to(dtype=like.dtype, device=like.device)

    def forward(self, s: torch.Tensor) -> torch.Tensor:
        return self.gain(s) * s

    def inverse(self, s: torch.Tensor) -> torch.Tensor:
        return s / self.gain(s)

    def derivative(self, s: torch.Tensor) -> torch.Tensor:
        return self.gain(s).expand_as(s)

    def check(self, name: str = "alpha") -> None:
        """Linear gains are valid by construction."""

    def extra_repr(self) -> str:
        return f"k={float(self.k):g}"


def as_class_k(alpha, name: str = "alpha") -> ClassK:
    """Return ``alpha`` as a :class:`ClassK`: numbers become :class:`Linear`.

    Non-linear user functions are checked with :meth:`ClassK.check`.

    Raises:
        ConfigurationError: a number <= 0, or a function that is not class-K.
        TypeError: neither a number nor a :class:`ClassK`.
    """
    if isinstance(alpha, ClassK):
        alpha.check(name)
        return alpha
    if isinstance(alpha, torch.Tensor) and alpha.requires_grad:
        # float(alpha) would freeze it silently; Linear keeps k > 0 by its own
        # parameter (k = exp(log_k)), which an optimiser cannot drive to <= 0
        raise ConfigurationError(
            f"`{name}` is a tensor that requires grad, which torchcbf would "
            f"freeze; for a learnable gain pass tc.Linear({float(alpha.detach()):g}, "
            f"learnable=True) (it learns log k, so k stays > 0)"
        )
    if isinstance(alpha, (np.floating, np.integer)):
        alpha = float(alpha)
    if isinstance(alpha, bool) or not isinstance(alpha, (int, float)):
        if isinstance(alpha, torch.Tensor) and alpha.numel() == 1:
            return Linear(check_positive(float(alpha), name), learnable=False)
        raise TypeError(
            f"expected `{name}` to be a positive number or a torchcbf.ClassK, "
            f"got {type(alpha).__name__}"
        )
    try:
        return Linear(float(alpha))
    except ConfigurationError as e:
        raise ConfigurationError(f"expected `{name}` > 0, got {alpha}") from e
