"""Designed functions ``ε(ψ) > 0`` of the ISSf / GP-P-HOCBF constraints.

The constraint carries ``‖a_D‖²/ε(ψ)`` and the shrink ``γ = ε(ψ) η̄² / (4 k ⋯ k_m)``;
the paper asks ``dε/dψ ≤ 0``. Every ε is defined through ``log ε`` so that rows
can be formed without overflow of ``1/ε = exp(-log ε)``:

- :class:`ConstantEpsilon`: ``ε = ε_0``;
- :class:`ExpEpsilon`: ``ε = ε_0 exp(-λψ)`` (the paper's choice);
- :class:`BoundedExpEpsilon`: ``ε = ε_min + (ε_0 - ε_min) exp(-λψ)``.

A user ε subclasses :class:`Epsilon` and implements :meth:`Epsilon.log_value`
(``log_derivative`` defaults to autograd).
"""

from __future__ import annotations

import math

import torch
from torch import nn

from torchcbf._validation import check_positive
from torchcbf.errors import ConfigurationError

__all__ = [
    "Epsilon",
    "ConstantEpsilon",
    "ExpEpsilon",
    "BoundedExpEpsilon",
    "as_epsilon",
]


def _store(module: nn.Module, name: str, value: float, learnable: bool) -> None:
    t = torch.tensor(float(value), dtype=torch.float64)
    if learnable:
        setattr(module, name, nn.Parameter(t))
    else:
        module.register_buffer(name, t)


class Epsilon(nn.Module):
    """Base class of ``ε(ψ) > 0``; subclasses implement :meth:`log_value`."""

    def log_value(self, psi: torch.Tensor) -> torch.Tensor:
        """``log ε(ψ)`` elementwise, finite for every finite ``ψ``."""
        raise NotImplementedError

    def value(self, psi: torch.Tensor) -> torch.Tensor:
        """``ε(ψ)``; may overflow or underflow, prefer :meth:`log_value`."""
        return self.log_value(psi).exp()

    def log_derivative(self, psi: torch.Tensor) -> torch.Tensor:
        """``d log ε / dψ = ε'(ψ)/ε(ψ)`` elementwise; default by autograd."""
        with torch.enable_grad():
            p = psi if psi.requires_grad else psi.detach().requires_grad_(True)
            (d,) = torch.autograd.grad(
                self.log_value(p).sum(), p, create_graph=torch.is_grad_enabled()
            )
        return d

    def derivative(self, psi: torch.Tensor) -> torch.Tensor:
        """``dε/dψ`` elementwise."""
        return self.value(psi) * self.log_derivative(psi)

    def forward(self, psi: torch.Tensor) -> torch.Tensor:
        return self.value(psi)

    def never_increases(self) -> bool:
        """Whether ``dε/dψ ≤ 0`` everywhere for the current parameters (then the
        shrink ``ψ − γ(ψ)`` is increasing and GP-P-HOCBF may skip its per-call
        check); ``False`` when unknown."""
        return False

    def _p(self, name: str, like: torch.Tensor) -> torch.Tensor:
        return getattr(self, name).to(dtype=like.dtype, device=like.device)


class ConstantEpsilon(Epsilon):
    """``ε(ψ) = ε_0``.

    Args:
        eps: ``ε_0 > 0``.
        learnable: make ``log ε_0`` an ``nn.Parameter``.
    """

    def __init__(self, eps: float = 1.0, *, learnable: bool = False) -> None:
        super().__init__()
        _store(self, "log_eps0", math.log(check_positive(eps, "eps")), learnable)

    def log_value(self, psi):
        return self._p("log_eps0", psi).expand_as(psi)

    def log_derivative(self, psi):
        return torch.zeros_like(psi)

    def never_increases(self) -> bool:
        return True

    def extra_repr(self) -> str:
        return f"eps={math.exp(float(self.log_eps0)):g}"


class ExpEpsilon(Epsilon):
    """``ε(ψ) = ε_0 exp(-λψ)``, ``ε_0 > 0``, ``λ ≥ 0``.

    Args:
        eps0: ``ε_0``.
        lam: ``λ``.
        learnable: make ``log ε_0`` and ``λ`` ``nn.Parameter``s.

    Raises:
        ConfigurationError: ``eps0 <= 0`` or ``lam < 0``.
    """

    def __init__(self, eps0: float = 1.0, lam: float = 0.0, *, learnable=False) -> None:
        super().__init__()
        if not (float(lam) >= 0.0 and math.isfinite(float(lam))):
            raise ConfigurationError(f"expected `lam` >= 0 and finite, got {lam}")
        _store(self, "log_eps0", math.log(check_positive(eps0, "eps0")), learnable)
        _store(self, "lam", float(lam), learnable)

    def log_value(self, psi):
        return self._p("log_eps0", psi) - self._p("lam", psi) * psi

    def log_derivative(self, psi):
        return (-self._p("lam", psi)).expand_as(psi)

    def never_increases(self) -> bool:
        return bool(self.lam.detach() >= 0)

    def extra_repr(self) -> str:
        return f"eps0={math.exp(float(self.log_eps0)):g}, lam={float(self.lam):g}"


class BoundedExpEpsilon(Epsilon):
    """``ε(ψ) = ε_min + (ε_0 - ε_min) exp(-λψ)``, ``0 < ε_min < ε_0``, ``λ ≥ 0``.

    Bounded below by ``ε_min``, so ``‖a_D‖²/ε`` stays bounded far from the boundary.

    Raises:
        ConfigurationError: the parameters are out of range.
    """

    def __init__(
        self,
        eps0: float = 1.0,
        lam: float = 0.0,
        eps_min: float = 0.1,
        *,
        learnable=False,
    ) -> None:
        super().__init__()
        eps0 = check_positive(eps0, "eps0")
        eps_min = check_positive(eps_min, "eps_min")
        if not eps_min < eps0:
            raise ConfigurationError(
                f"expected 0 < `eps_min` < `eps0`, got eps_min={eps_min}, eps0={eps0}"
            )
        if not (float(lam) >= 0.0 and math.isfinite(float(lam))):
            raise ConfigurationError(f"expected `lam` >= 0 and finite, got {lam}")
        _store(self, "log_eps0", math.log(eps0), learnable)
        _store(self, "log_eps_min", math.log(eps_min), learnable)
        _store(self, "lam", float(lam), learnable)

    def _log_excess(self, psi):
        # log(ε_0 - ε_min) - λψ, the log of the decaying part
        l0, lm = self._p("log_eps0", psi), self._p("log_eps_min", psi)
        return l0 + torch.log1p(-torch.exp(lm - l0)) - self._p("lam", psi) * psi

    def log_value(self, psi):
        lm = self._p("log_eps_min", psi).expand_as(psi)
        return torch.logaddexp(lm, self._log_excess(psi))

    def log_derivative(self, psi):
        # ε'/ε = -λ (ε_0 - ε_min) e^{-λψ} / ε, in [-λ, 0]
        ratio = torch.exp(self._log_excess(psi) - self.log_value(psi))
        return -self._p("lam", psi) * ratio

    def never_increases(self) -> bool:
        return bool((self.lam.detach() >= 0) & (self.log_eps_min < self.log_eps0))

    def extra_repr(self) -> str:
        return (
            f"eps0={math.exp(float(self.log_eps0)):g}, lam={float(self.lam):g}, "
            f"eps_min={math.exp(float(self.log_eps_min)):g}"
        )


def as_epsilon(epsilon, name: str = "epsilon") -> Epsilon:
    """Numbers become :class:`ConstantEpsilon`; :class:`Epsilon` passes through."""
    if isinstance(epsilon, Epsilon):
        return epsilon
    if isinstance(epsilon, (int, float)) and not isinstance(epsilon, bool):
        try:
            return ConstantEpsilon(float(epsilon))
        except ConfigurationError as e:
            raise ConfigurationError(f"expected `{name}` > 0, got {epsilon}") from e
    raise TypeError(
        f"expected `{name}` to be a positive number or a torchcbf Epsilon, "
        f"got {type(epsilon).__name__}"
    )
