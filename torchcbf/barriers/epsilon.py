"""Designed functions ``ε(ψ) > 0`` of the ISSf / GP-P-HOCBF constraints.

The constraint carries ``‖a_D‖²/ε(ψ)`` and the shrink ``γ = ε(ψ) η̄² / (4 k ⋯ k_m)``;
the paper asks ``dε/dψ ≤ 0``. Every ε is defined through ``log ε`` so that rows
can be formed without overflow of ``1/ε = exp(-log ε)``:

- :class:`ConstantEpsilon`: ``ε = ε_0``;
- :class:`ExpEpsilon`: ``ε = ε_0 exp(-λψ)`` (the paper's choice);
- :class:`BoundedExpEpsilon`: ``ε = ε_min + (ε_0 - ε_min) exp(-λψ)``;
- :class:`MonotoneSigmoidEpsilon`: ``ε = ε_min + Σ_j a_j σ((c_j - ψ)/s)``, a
  flexible learnable shape.

Learnable parameters are stored in an unconstrained form (``log ε_0``,
``λ = softplus(lam_raw)``, ``log ε_min``, ``log(ε_0 - ε_min)``, ``log a_j``), so
that every value an optimiser can reach gives a positive, non-increasing ε with
``ε_min < ε_0``. Then GP-P-HOCBF's ``∂γ/∂ψ = K ε'(ψ) ≤ 0 < 1`` holds for every
parameter value and :meth:`Epsilon.never_increases` is ``True`` by construction.
A non-finite parameter (an optimiser step from a NaN gradient) is reported by
:meth:`Epsilon.check_finite`.

A user ε subclasses :class:`Epsilon` and implements :meth:`Epsilon.log_value`
(``log_derivative`` defaults to autograd).
"""

from __future__ import annotations

import math
from collections.abc import Sequence

import torch
from torch import nn

from torchcbf._validation import check_positive
from torchcbf.classk import all_finite, check_finite_tensors
from torchcbf.errors import ConfigurationError

__all__ = [
    "Epsilon",
    "ConstantEpsilon",
    "ExpEpsilon",
    "BoundedExpEpsilon",
    "MonotoneSigmoidEpsilon",
    "as_epsilon",
]

#: Where a learnable λ passed as 0 starts. λ = softplus(lam_raw) reaches 0 only
#: as a limit, and near it dλ/dlam_raw ≈ λ: a start at λ = 1e-12 would leave a
#: gradient below Adam's ``eps`` (1e-8) and λ frozen; from 1e-3 Adam (lr 0.1)
#: lifts λ past 0.5 in about 50 steps.
LEARNABLE_LAM_START = 1e-3


def _store(module: nn.Module, name: str, value, learnable: bool) -> None:
    t = torch.as_tensor(value, dtype=torch.float64).clone()
    if learnable:
        setattr(module, name, nn.Parameter(t))
    else:
        module.register_buffer(name, t)


def _softplus(x: torch.Tensor) -> torch.Tensor:
    # log(1 + e^x) without overflow and without the kink that
    # F.softplus's threshold leaves at x = 20
    return torch.logaddexp(x, torch.zeros_like(x))


def _softplus_inverse(y: float) -> float:
    # x with softplus(x) = y > 0: log(e^y - 1) = y + log(1 - e^{-y})
    return y + math.log(-math.expm1(-y))


def _check_lam(lam) -> float:
    lam = float(lam)
    if not (lam >= 0.0 and math.isfinite(lam)):
        raise ConfigurationError(f"expected `lam` >= 0 and finite, got {lam}")
    return lam


class Epsilon(nn.Module):
    """Base class of ``ε(ψ) > 0``; subclasses implement :meth:`log_value`.

    Example:
        ``ε(ψ) = 1/(1 + e^ψ)``, through ``log ε = -softplus(ψ)``; the
        derivative defaults to autograd:

        >>> import torch
        >>> from torchcbf.barriers import Epsilon
        >>> class Logistic(Epsilon):
        ...     def log_value(self, psi):
        ...         return -torch.nn.functional.softplus(psi)
        >>> eps = Logistic()
        >>> psi = torch.tensor([0.0, 1.0], dtype=torch.float64)
        >>> eps(psi).round(decimals=4).tolist()
        [0.5, 0.2689]
        >>> eps.log_derivative(psi).round(decimals=4).tolist()  # -σ(ψ)
        [-0.5, -0.7311]
        >>> eps.never_increases()  # not known: a subclass may say so
        False
    """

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

    def all_finite(self) -> torch.Tensor:
        """A 0-d bool tensor: every parameter and buffer is finite. No host
        synchronisation, so a compiled step can carry it out of its graph."""
        return all_finite(self)

    def check_finite(self, name: str = "epsilon") -> None:
        """Raise if a parameter or buffer holds NaN or inf (one synchronisation).

        Args:
            name: how the caller calls this ε in the message.

        Raises:
            NonFiniteError: naming ``name.<parameter>``, e.g. "`epsilon.lam_raw`
                is nan; expected a finite value".
        """
        check_finite_tensors(self, name, getattr(self, "_meaning", {}))

    def _p(self, name: str, like: torch.Tensor) -> torch.Tensor:
        return getattr(self, name).to(dtype=like.dtype, device=like.device)


class ConstantEpsilon(Epsilon):
    """``ε(ψ) = ε_0``.

    Never increases for every value of ``log ε_0``.

    Args:
        eps: ``ε_0 > 0``.
        learnable: make ``log ε_0`` an ``nn.Parameter``.

    Example:
        >>> import torch
        >>> from torchcbf import ConstantEpsilon
        >>> eps = ConstantEpsilon(0.5)
        >>> psi = torch.tensor([-1.0, 0.0, 2.0], dtype=torch.float64)
        >>> eps(psi).round(decimals=12).tolist(), eps.derivative(psi).tolist()
        ([0.5, 0.5, 0.5], [0.0, 0.0, 0.0])
        >>> eps.never_increases()
        True
    """

    def __init__(self, eps: float = 1.0, *, learnable: bool = False) -> None:
        super().__init__()
        _store(self, "log_eps0", math.log(check_positive(eps, "eps")), learnable)

    @property
    def eps0(self) -> torch.Tensor:
        """``ε_0`` as a 0-d tensor."""
        return self.log_eps0.exp()

    def log_value(self, psi):
        return self._p("log_eps0", psi).expand_as(psi)

    def log_derivative(self, psi):
        return torch.zeros_like(psi)

    def never_increases(self) -> bool:
        return True

    def extra_repr(self) -> str:
        return f"eps={math.exp(float(self.log_eps0.detach())):g}"


class _LamMixin:
    """λ ≥ 0 stored as ``lam_raw`` (``λ = softplus(lam_raw)``, a Parameter) when
    learnable, or as the buffer ``lam_fixed`` holding λ itself (so that fixed
    instances compute exactly what they were given). The names differ so that a
    state_dict of one kind does not load silently into the other."""

    def _store_lam(self, lam: float, learnable: bool) -> None:
        if learnable:
            start = lam if lam > 0.0 else LEARNABLE_LAM_START
            _store(self, "lam_raw", _softplus_inverse(start), True)
        else:
            _store(self, "lam_fixed", lam, False)

    @property
    def learnable(self) -> bool:
        """Whether the parameters are ``nn.Parameter``s (unconstrained storage)."""
        return "lam_raw" in self._parameters

    @property
    def lam(self) -> torch.Tensor:
        """``λ ≥ 0`` as a 0-d tensor (differentiable when learnable)."""
        if self.learnable:
            return _softplus(self.lam_raw)
        return self.lam_fixed

    def _lam(self, like: torch.Tensor) -> torch.Tensor:
        return self.lam.to(dtype=like.dtype, device=like.device)

    def _lam_never_negative(self) -> bool:
        # softplus(·) ≥ 0 for every lam_raw; only a fixed buffer edited in place
        # can hold λ < 0 (a NaN reads as not-known-monotone)
        return self.learnable or bool(self.lam_fixed.detach() >= 0)


_LAM_MEANING = {"lam_raw": "λ = softplus(lam_raw)", "lam_fixed": "λ"}


class ExpEpsilon(_LamMixin, Epsilon):
    """``ε(ψ) = ε_0 exp(-λψ)``, ``ε_0 > 0``, ``λ ≥ 0``.

    Learnable, ``log ε_0`` and ``lam_raw`` with ``λ = softplus(lam_raw)`` are the
    ``nn.Parameter``s: every real value gives ``ε_0 > 0`` and ``λ ≥ 0``, so
    ``dε/dψ = -λ ε ≤ 0`` and :meth:`never_increases` is ``True`` whatever an
    optimiser does. ``dλ/dlam_raw = 1 - e^{-λ}`` is near 1 for λ ≳ 3, so there
    training moves λ about as a raw λ would; near 0 it is about λ. λ = 0 is a
    limit, not a value: ``lam=0`` with ``learnable=True`` starts at
    ``λ = LEARNABLE_LAM_START`` (1e-3), where Adam still moves it; any
    ``lam > 0`` starts where it was passed (to rounding). With plain SGD start
    from a larger λ (e.g. 0.1): its steps in λ shrink like λ².

    Args:
        eps0: ``ε_0``.
        lam: ``λ``.
        learnable: make ``log ε_0`` and ``lam_raw`` ``nn.Parameter``s.

    Attributes:
        log_eps0: ``log ε_0`` (Parameter or buffer).
        lam: ``λ`` (a property; stored as ``lam_raw`` or ``lam_fixed``).
        eps0: ``ε_0`` (a property).

    Raises:
        ConfigurationError: ``eps0 <= 0`` or ``lam < 0``.

    Example:
        >>> import torch
        >>> from torchcbf import ExpEpsilon
        >>> eps = ExpEpsilon(2.0, lam=1.0)
        >>> psi = torch.tensor([0.0, 1.0], dtype=torch.float64)
        >>> eps(psi).round(decimals=4).tolist()  # 2 e^{-ψ}
        [2.0, 0.7358]
        >>> eps.derivative(psi).round(decimals=4).tolist()  # -λ ε
        [-2.0, -0.7358]
        >>> tuned = ExpEpsilon(2.0, lam=1.0, learnable=True)
        >>> tuned
        ExpEpsilon(eps0=2, lam=1, learnable=True)
        >>> [name for name, _ in tuned.named_parameters()], tuned.never_increases()
        (['log_eps0', 'lam_raw'], True)
    """

    _meaning = {"log_eps0": "log ε_0", **_LAM_MEANING}

    def __init__(self, eps0: float = 1.0, lam: float = 0.0, *, learnable=False) -> None:
        super().__init__()
        lam = _check_lam(lam)
        _store(self, "log_eps0", math.log(check_positive(eps0, "eps0")), learnable)
        self._store_lam(lam, learnable)

    @property
    def eps0(self) -> torch.Tensor:
        """``ε_0`` as a 0-d tensor."""
        return self.log_eps0.exp()

    def log_value(self, psi):
        return self._p("log_eps0", psi) - self._lam(psi) * psi

    def log_derivative(self, psi):
        return (-self._lam(psi)).expand_as(psi)

    def never_increases(self) -> bool:
        return self._lam_never_negative()

    def extra_repr(self) -> str:
        text = f"eps0={math.exp(float(self.log_eps0.detach())):g}, lam={float(self.lam.detach()):g}"
        return text + (", learnable=True" if self.learnable else "")


class BoundedExpEpsilon(_LamMixin, Epsilon):
    """``ε(ψ) = ε_min + (ε_0 - ε_min) exp(-λψ)``, ``0 < ε_min < ε_0``, ``λ ≥ 0``.

    Bounded below by ``ε_min``, so ``‖a_D‖²/ε`` stays bounded far from the boundary.

    Stored as ``log ε_min``, ``log(ε_0 - ε_min)`` and λ (``softplus(lam_raw)``
    when learnable): every real value of these gives ``0 < ε_min < ε_0`` and
    ``λ ≥ 0``, so ``dε/dψ = -λ(ε_0 - ε_min)e^{-λψ} ≤ 0`` and
    :meth:`never_increases` is ``True`` whatever an optimiser does (``ε_0`` is
    ``ε_min + e^{log_eps_gap}``: raising ``ε_min`` raises ``ε_0`` with it). As
    for :class:`ExpEpsilon`, a learnable ``lam=0`` starts at
    ``LEARNABLE_LAM_START`` (1e-3).

    Args:
        eps0: ``ε_0``.
        lam: ``λ``.
        eps_min: ``ε_min``.
        learnable: make ``log_eps_min``, ``log_eps_gap`` and ``lam_raw``
            ``nn.Parameter``s.

    Attributes:
        log_eps_min, log_eps_gap: ``log ε_min`` and ``log(ε_0 - ε_min)``.
        lam, eps0, eps_min, log_eps0: properties.

    Raises:
        ConfigurationError: the parameters are out of range.

    Example:
        >>> import torch
        >>> from torchcbf import BoundedExpEpsilon
        >>> eps = BoundedExpEpsilon(1.0, lam=10.0, eps_min=0.1)
        >>> psi = torch.tensor([0.0, 0.1, 10.0], dtype=torch.float64)
        >>> eps(psi).round(decimals=4).tolist()  # 0.1 + 0.9 e^{-10ψ}
        [1.0, 0.4311, 0.1]
        >>> BoundedExpEpsilon(1.0, eps_min=2.0)
        Traceback (most recent call last):
            ...
        torchcbf.errors.ConfigurationError: expected 0 < `eps_min` < `eps0`, got eps_min=2.0, eps0=1.0
    """

    _meaning = {
        "log_eps_min": "log ε_min",
        "log_eps_gap": "log(ε_0 - ε_min)",
        **_LAM_MEANING,
    }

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
        lam = _check_lam(lam)
        # log(ε_0 - ε_min) as the former runtime formula computed it in float64,
        # so that fixed instances keep their numbers bit for bit
        l0 = torch.tensor(math.log(eps0), dtype=torch.float64)
        lm = torch.tensor(math.log(eps_min), dtype=torch.float64)
        _store(self, "log_eps_min", lm, learnable)
        _store(self, "log_eps_gap", l0 + torch.log1p(-torch.exp(lm - l0)), learnable)
        self._store_lam(lam, learnable)

    @property
    def eps_min(self) -> torch.Tensor:
        """``ε_min`` as a 0-d tensor."""
        return self.log_eps_min.exp()

    @property
    def log_eps0(self) -> torch.Tensor:
        """``log ε_0 = log(ε_min + e^{log_eps_gap})`` as a 0-d tensor."""
        return torch.logaddexp(self.log_eps_min, self.log_eps_gap)

    @property
    def eps0(self) -> torch.Tensor:
        """``ε_0`` as a 0-d tensor."""
        return self.log_eps0.exp()

    def _log_excess(self, psi):
        # log(ε_0 - ε_min) - λψ, the log of the decaying part; clamped below the
        # largest float so that λψ → -inf gives a ratio of 1, not inf - inf
        le = self._p("log_eps_gap", psi) - self._lam(psi) * psi
        return torch.clamp(le, max=torch.finfo(psi.dtype).max)

    def log_value(self, psi):
        lm = self._p("log_eps_min", psi).expand_as(psi)
        return torch.logaddexp(lm, self._log_excess(psi))

    def log_derivative(self, psi):
        # ε'/ε = -λ (ε_0 - ε_min) e^{-λψ} / ε, in [-λ, 0]
        ratio = torch.exp(self._log_excess(psi) - self.log_value(psi))
        return -self._lam(psi) * ratio

    def never_increases(self) -> bool:
        return self._lam_never_negative()

    def extra_repr(self) -> str:
        text = (
            f"eps0={float(self.eps0.detach()):g}, lam={float(self.lam.detach()):g}, "
            f"eps_min={float(self.eps_min.detach()):g}"
        )
        return text + (", learnable=True" if self.learnable else "")


class MonotoneSigmoidEpsilon(Epsilon):
    """``ε(ψ) = ε_min + Σ_j a_j σ((c_j - ψ)/s)``: a flexible non-increasing ε.

    A sum of ``K`` decreasing logistic steps ``σ(z) = 1/(1 + e^{-z})`` at fixed,
    strictly increasing centres ``c_j`` with a common width ``s > 0``, over a
    floor ``ε_min > 0``. ``ε`` falls from ``ε_min + Σ a_j`` (``ψ → -∞``) to
    ``ε_min`` (``ψ → ∞``); between the centres any smooth non-increasing shape
    is approached as ``K`` grows.

    The parameters are ``log_eps_min`` and ``log_amplitudes`` (``log a_j``).
    For every real value of these, ``ε`` is C^∞, ``ε ≥ ε_min > 0`` and
    ``dε/dψ = -Σ_j a_j σ_j(1 - σ_j)/s ≤ 0`` (each term is a positive number times
    a decreasing step), so :meth:`never_increases` is ``True`` and GP-P-HOCBF's
    ``∂γ/∂ψ = K ε'(ψ) ≤ 0 < 1`` holds by construction. ``a_j → 0`` is a limit
    (``log a_j → -∞``). ``log ε`` is a log-sum-exp of finite terms, so it is
    finite for every finite ψ in float32 and float64, and
    ``d log ε/dψ`` lies in ``[-1/s, 0]``: to match or beat an exponential
    ``e^{-λψ}`` pick ``s`` below ``1/λ`` (e.g. a fit of
    ``BoundedExpEpsilon(1, 10, 0.1)`` on ``ψ ∈ [-0.3, 1]`` with 27 centres is
    within 2.8 % at ``s = 0.05`` and 0.6 % at ``s = 0.025``, see :meth:`fit`).

    Args:
        centres: ``c_j``, strictly increasing, finite (``K ≥ 1``).
        amplitudes: ``a_j > 0``, one number for all or one per centre.
        eps_min: ``ε_min > 0``.
        width: ``s > 0``; default the spacing of the centres (1 for one centre).
        learnable: make ``log_eps_min`` and ``log_amplitudes``
            ``nn.Parameter``s (the centres and width stay fixed buffers).

    Raises:
        ConfigurationError: a centre, amplitude, ``eps_min`` or ``width`` out
            of range.

    Example:
        Three steps of 0.3 at ``ψ = 0, 0.5, 1`` over a floor of 0.1: ε falls
        from 1.0 to 0.1.

        >>> import torch
        >>> from torchcbf import MonotoneSigmoidEpsilon
        >>> eps = MonotoneSigmoidEpsilon([0.0, 0.5, 1.0], 0.3, eps_min=0.1, width=0.1)
        >>> psi = torch.tensor([-1.0, 0.5, 2.0], dtype=torch.float64)
        >>> eps(psi).round(decimals=4).tolist()
        [1.0, 0.55, 0.1]
        >>> eps.derivative(psi).detach().round(decimals=4).tolist()
        [-0.0001, -0.7899, -0.0001]
        >>> [name for name, _ in eps.named_parameters()]
        ['log_eps_min', 'log_amplitudes']
    """

    _meaning = {
        "log_eps_min": "log ε_min",
        "log_amplitudes": "log a_j",
        "centres": "c_j",
        "width": "s",
    }

    def __init__(
        self,
        centres: Sequence[float],
        amplitudes: float | Sequence[float] = 1.0,
        eps_min: float = 0.1,
        *,
        width: float | None = None,
        learnable: bool = True,
    ) -> None:
        super().__init__()
        c = torch.as_tensor(centres, dtype=torch.float64).reshape(-1).clone()
        if c.numel() < 1 or not bool(torch.isfinite(c).all()):
            raise ConfigurationError(
                f"expected `centres` a non-empty sequence of finite numbers, got "
                f"{centres!r}"
            )
        if not bool((c[1:] > c[:-1]).all()):
            raise ConfigurationError(
                f"expected `centres` strictly increasing, got {c.tolist()}"
            )
        a = torch.as_tensor(amplitudes, dtype=torch.float64).reshape(-1)
        if a.numel() == 1:
            a = a.expand(c.numel())
        if a.numel() != c.numel():
            raise ConfigurationError(
                f"expected `amplitudes` one number or {c.numel()} (one per centre), "
                f"got {a.numel()}"
            )
        if not bool(((a > 0) & torch.isfinite(a)).all()):
            raise ConfigurationError(
                f"expected `amplitudes` > 0 and finite, got {a.tolist()}"
            )
        if width is None:
            width = float((c[1:] - c[:-1]).min()) if c.numel() > 1 else 1.0
        width = check_positive(width, "width")
        eps_min = check_positive(eps_min, "eps_min")
        self.register_buffer("centres", c)
        self.register_buffer("width", torch.tensor(width, dtype=torch.float64))
        _store(self, "log_eps_min", math.log(eps_min), learnable)
        _store(self, "log_amplitudes", a.log(), learnable)

    @property
    def learnable(self) -> bool:
        """Whether the amplitudes and floor are ``nn.Parameter``s."""
        return "log_amplitudes" in self._parameters

    @property
    def eps_min(self) -> torch.Tensor:
        """``ε_min`` as a 0-d tensor."""
        return self.log_eps_min.exp()

    @property
    def amplitudes(self) -> torch.Tensor:
        """``a_j`` as a `(K,)` tensor."""
        return self.log_amplitudes.exp()

    def _log_terms(self, psi):
        # (..., K + 1): log ε_min and log(a_j σ((c_j - ψ)/s)), with
        # log σ(-z) = -softplus(z) finite for every finite z
        z = (psi.unsqueeze(-1) - self._p("centres", psi)) / self._p("width", psi)
        steps = self._p("log_amplitudes", psi) - _softplus(z)
        floor = self._p("log_eps_min", psi).expand(psi.shape).unsqueeze(-1)
        return torch.cat([floor, steps], -1), z

    def log_value(self, psi):
        terms, _ = self._log_terms(psi)
        return torch.logsumexp(terms, -1)

    def log_derivative(self, psi):
        # d log ε/dψ = -(1/s) Σ_j w_j (1 - σ_j), w_j = a_j σ_j / ε the softmax
        # weight of step j and 1 - σ_j = σ((ψ - c_j)/s)
        terms, z = self._log_terms(psi)
        w = torch.softmax(terms, -1)[..., 1:]
        return -(w * torch.sigmoid(z)).sum(-1) / self._p("width", psi)

    def never_increases(self) -> bool:
        return True

    @classmethod
    def fit(
        cls,
        target: Epsilon,
        centres: Sequence[float],
        eps_min: float | None = None,
        *,
        width: float | None = None,
        psi: torch.Tensor | None = None,
        steps: int = 200,
        learnable: bool = True,
    ) -> MonotoneSigmoidEpsilon:
        """A :class:`MonotoneSigmoidEpsilon` whose ``log ε`` matches ``target``'s
        on a grid in the least-squares sense, e.g. to start tuning from a
        hand-set :class:`BoundedExpEpsilon`.

        Only ``log a_j`` is fitted (L-BFGS from equal amplitudes, deterministic);
        the floor stays at ``eps_min``. Beyond the last centre the fit tends to
        ``ε_min`` and before the first to ``ε_min + Σ a_j``: an ε that grows
        without bound as ψ falls is matched on the grid only.

        Args:
            target: the ε to match.
            centres, width, learnable: as for the constructor.
            eps_min: the floor; default ``target.eps_min`` where it has one, else
                half the target's smallest value on the grid.
            psi: the grid, float64; default 201 points from the first centre to
                the last.
            steps: L-BFGS iterations.

        Returns:
            The fitted ε.
        """
        out = cls(centres, 1.0, 1.0, width=width, learnable=learnable)
        c = out.centres
        if psi is None:
            psi = torch.linspace(float(c[0]), float(c[-1]), 201, dtype=torch.float64)
        psi = psi.detach().to(torch.float64).reshape(-1)
        with torch.no_grad():
            goal = target.log_value(psi).detach()
        if eps_min is None:
            floor = getattr(target, "eps_min", None)
            if floor is None:
                eps_min = 0.5 * float(goal.exp().min())
            else:
                eps_min = float(torch.as_tensor(floor).detach())
        log_floor = math.log(check_positive(eps_min, "eps_min"))
        # equal steps that together span the target's largest excess over the floor
        drop = float((goal.exp() - eps_min).max().clamp_min(1e-12))
        v = torch.full_like(c, math.log(drop / c.numel()), requires_grad=True)
        floor_t = torch.tensor(log_floor, dtype=torch.float64)
        opt = torch.optim.LBFGS([v], max_iter=steps, line_search_fn="strong_wolfe")

        def closure():
            opt.zero_grad()
            fitted = torch.func.functional_call(
                out, {"log_amplitudes": v, "log_eps_min": floor_t}, (psi,)
            )
            loss = (fitted.log() - goal).pow(2).mean()
            loss.backward()
            return loss

        with torch.enable_grad():
            opt.step(closure)
        with torch.no_grad():
            out.log_amplitudes.copy_(v.detach())
            out.log_eps_min.fill_(log_floor)
        return out

    def extra_repr(self) -> str:
        text = (
            f"K={self.centres.numel()}, centres=[{float(self.centres[0]):g}, "
            f"{float(self.centres[-1]):g}], width={float(self.width):g}, "
            f"eps_min={float(self.eps_min.detach()):g}"
        )
        return text + (", learnable=True" if self.learnable else "")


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
