"""The five constraint methods: rows ``A u ≥ b`` of the safety-filter QP.

With ``a = ∂φ/∂x`` of the top function ``φ`` (``ψ_{m-1}`` unless shrunk), drift
``L_f φ``, ``a_D = a D`` and the GP mean ``μ``:

- ``hocbf``:      ``a(f + g u) + α_m(φ) ≥ 0``
- ``gp-hocbf``:   ``a(f + g u + Dμ) + α_m(φ) ≥ 0``
- ``gp-rhocbf``:  ``a(f + g u + Dμ) - ‖a_D‖ η̄ + α_m(φ) ≥ 0``
- ``issf-hocbf``: ``a(f + g u + Dμ) - ‖a_D‖²/ε + α_m(φ) ≥ 0``
- ``gp-p-hocbf``: shrink ``ψ*_s = ψ_s - γ_{s+1}(ψ_s)``, ``γ_i = ε(ψ) η̄²/(4 k_i⋯k_m)``,
  chain on, then ``a(f + g u + Dμ) - ‖a_D‖²/ε(ψ_s) + k_m φ ≥ 0`` on ``φ = ψ*_{m-1}``.

Rows with ``ε`` are multiplied by a positive factor (``min(ε, 1)``, or ``e^{-|log ε|}``
for ``s = m-1``) before normalising, so they stay finite where ``1/ε`` overflows;
where ``ε`` underflows a row reads ``0·u ≥ b > 0``: infeasible, honestly.
Every row is scaled to unit ``‖A‖`` (when ``‖A‖ > 0``).
"""

from __future__ import annotations

import copy
import math
from typing import ClassVar

import torch
from torch import nn

from torchcbf._compile import compile_fn
from torchcbf._validation import check_finite, check_last_dim, check_tensor
from torchcbf.barriers.barrier import as_barrier
from torchcbf.barriers.chain import (
    ChainShrink,
    check_fast_structure,
    hocbf_chain,
    resolve_chain_path,
)
from torchcbf.barriers.epsilon import Epsilon, ExpEpsilon, as_epsilon
from torchcbf.classk import ClassK, Linear, as_class_k
from torchcbf.errors import ConfigurationError, ShapeError
from torchcbf.systems.protocols import shared_terms

__all__ = [
    "ConstraintMethod",
    "HOCBF",
    "GPHOCBF",
    "GPRHOCBF",
    "ISSfHOCBF",
    "GPPHOCBF",
    "METHOD_NAMES",
    "method_from_name",
    "normalise_rows",
    "normalise_rows_flagged",
]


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
    norm = torch.linalg.vector_norm(A, dim=-1)
    safe = torch.where(norm > 0, norm, torch.ones_like(norm))
    cap = math.sqrt(torch.finfo(b.dtype).max)
    b = b / safe
    repaired = bad | (b.abs() > cap)
    return A / safe.unsqueeze(-1), b.clamp(-cap, cap), repaired


def _check_eta_bar(eta_bar) -> torch.Tensor:
    """η̄ as a scalar tensor; a `(...,)` torch.Tensor gives one η̄ per batch element
    (e.g. environments whose GPs differ), broadcast against the states' batch."""
    per_element = isinstance(eta_bar, torch.Tensor) and eta_bar.dim() >= 1
    t = torch.as_tensor(eta_bar, dtype=torch.float64).detach().clone()
    if t.numel() != 1 and not (per_element and t.numel() > 0):
        raise ConfigurationError(
            f"expected `eta_bar` a scalar (η̄, not squared) or a tensor of one η̄ "
            f"per batch element, got shape {tuple(t.shape)}"
        )
    if t.numel() == 1 and not per_element:
        t = t.reshape(())
    if not (bool(torch.isfinite(t).all()) and bool((t > 0.0).all())):
        got = t.tolist() if t.dim() else float(t)
        raise ConfigurationError(f"expected `eta_bar` > 0 and finite, got {got}")
    return t


class ConstraintMethod(nn.Module):
    """Shared machinery of the methods: the chain, validation, normalisation.

    Args:
        h: a :class:`~torchcbf.barriers.Barrier` or a callable `(..., n)` -> `(...,)`.
        system: a ``ControlAffineSystem``.
        alphas: ``α_1..α_m`` (numbers become :class:`~torchcbf.classk.Linear`);
            ``m = len(alphas)`` is the relative degree.
        validate: check the relative degree on the first call (and ``∂γ/∂ψ < 1``
            on every call for GP-P-HOCBF); ``False`` for hot loops.
        chain: the chain's path, ``"auto"`` (the cheapest the declarations
            allow), ``"generic"`` (autograd over everything, the reference),
            ``"second-order"`` (``m = 2``, ``h.position_only``,
            ``system.second_order``: autograd over the kinematics only) or
            ``"analytic"`` (also the barrier's closed-form terms on a
            :class:`~torchcbf.systems.SecondOrderSystem`); resolved once here
            (:func:`~torchcbf.barriers.chain.resolve_chain_path`), the
            declarations tested on the first validated call.

    Attributes:
        chain_path: the resolved path.

    Raises:
        ConfigurationError: bad ``alphas`` or a length that contradicts
            ``h.relative_degree``.
    """

    name: ClassVar[str] = ""
    uses_gp: ClassVar[bool] = True

    def __init__(
        self, h, system, alphas, *, validate: bool = True, chain: str = "auto"
    ) -> None:
        super().__init__()
        self.h = as_barrier(h)
        self.system = system
        if isinstance(alphas, (int, float, ClassK)):
            alphas = (alphas,)
        alphas = list(alphas)
        if not alphas:
            raise ConfigurationError(
                "expected at least one alpha in `alphas` (relative degree m >= 1)"
            )
        self.alphas = nn.ModuleList(
            as_class_k(a, f"alphas[{i}]") for i, a in enumerate(alphas)
        )
        rd = self.h.relative_degree
        if rd is not None and rd != len(self.alphas):
            raise ConfigurationError(
                f"barrier `{self.h.name}` has relative degree {rd}, but "
                f"{len(self.alphas)} were given in `alphas` (one per order, α_1..α_m)"
            )
        self.validate = bool(validate)
        self.chain_path = resolve_chain_path(
            self.h, system, self.relative_degree, chain
        )
        self._checked = False
        self._compiled = None
        self._row_parameters = None

    def with_chain(self, chain: str) -> ConstraintMethod:
        """This method with its chain on another path (``"generic"``,
        ``"second-order"``, ``"analytic"``), sharing every parameter, buffer,
        barrier and GP: the way to compare a path with the reference.

        Raises:
            ConfigurationError: ``chain`` does not apply (see ``chain`` above).
        """
        other = copy.copy(self)  # a new attribute dict; modules and tensors shared
        other.chain_path = resolve_chain_path(
            self.h, self.system, self.relative_degree, chain
        )
        return other

    @property
    def relative_degree(self) -> int:
        """``m``."""
        return len(self.alphas)

    def row_parameters(self) -> list:
        """The parameters the rows depend on, named: every parameter of this
        method but those of a GP that declares its mean depends on none
        (:meth:`DisturbanceGP.mean_parameters
        <torchcbf.gp.DisturbanceGP.mean_parameters>`: GPyTorch's
        ``raw_lengthscale`` is a reference copy the mean never reads).

        Collected once, on the first call (walking the module tree costs tens
        of µs, more than a compiled step's checks may): optimisers,
        ``load_state_dict`` and ``.to()`` update parameters in place and keep
        them; after assigning a new parameter or module, call
        :meth:`refresh_parameters`."""
        if self._row_parameters is None:
            self._row_parameters = self._collect_row_parameters()
        return self._row_parameters

    def refresh_parameters(self) -> None:
        """Collect :meth:`row_parameters` again (after a parameter or module
        of this method was replaced)."""
        self._row_parameters = None

    def _collect_row_parameters(self) -> list:
        gp = getattr(self, "gp", None)
        declared = getattr(gp, "mean_parameters", None)
        out = [(n, p) for n, p in self._parameters.items() if p is not None]
        for name, child in self.named_children():
            if child is gp and callable(declared):
                # the GP's module tree is not walked (it is large: GPyTorch)
                out += [(f"{name}.mean_parameter{i}", p) for i, p in enumerate(declared())]
            else:
                out += [(f"{name}.{n}", p) for n, p in child.named_parameters()]
        return out

    def needs_graph(self, x: torch.Tensor) -> bool:
        """Whether rows at ``x`` need an autograd graph: grad mode is on and
        ``x`` or a parameter the rows depend on (:meth:`row_parameters`)
        requires grad."""
        if not torch.is_grad_enabled():
            return False
        return x.requires_grad or any(p.requires_grad for _, p in self.row_parameters())

    def check_parameters(self) -> None:
        """Raise :class:`~torchcbf.errors.NonFiniteError` naming the first
        parameter the rows use that holds NaN or inf (e.g. after a diverged
        optimiser step); one synchronising read for all of them."""
        params = self.row_parameters()
        if not params:
            return
        finite = torch.stack([torch.isfinite(p.detach()).all() for _, p in params])
        if not bool(finite.all()):
            name, p = params[int((~finite).nonzero()[0, 0])]
            check_finite(p, f"{type(self).__name__}.{name}")

    def _chain(self, x, graph, check, shrink=None, terms=None):
        return hocbf_chain(
            self.h,
            self.system,
            self.alphas,
            x,
            shrink=shrink,
            disturbance=self.uses_gp,
            create_graph=graph,
            check=check,
            name=self.h.name,
            path=self.chain_path,
            terms=terms,
        )

    def _mean(self, x, graph, grad_D):
        d = getattr(self.gp, "input_dim", None)
        if isinstance(d, int) and d != x.shape[-1]:
            raise ShapeError(
                f"the GP of {type(self).__name__} takes inputs of size {d} (its "
                f"train_x is M x {d}), but the constraint passes it the state `x` "
                f"of size {x.shape[-1]}; train the GP on the full state "
                f"(train_x of shape (M, {x.shape[-1]})) or give an object whose "
                f"mean(x) takes the state"
            )
        if graph:
            mu = self.gp.mean(x)
        else:
            with torch.no_grad():
                mu = self.gp.mean(x.detach())
        if tuple(mu.shape) != tuple(grad_D.shape):
            raise ShapeError(
                f"expected `gp.mean(x)` of shape {tuple(grad_D.shape)} "
                f"(..., p with p = D(x).shape[-1]), got {tuple(mu.shape)}"
            )
        return mu.to(grad_D.dtype)

    def _drift(self, chain, x, graph):
        mu = self._mean(x, graph, chain.grad_D)
        return chain.lie_f + (chain.grad_D * mu).sum(-1)

    def _rows(self, x, graph, check, sink=None, terms=None):
        """Return unnormalised ``A`` `(..., s)`, ``b`` `(...,)`, ``psi``, ``psi_star``,
        ``h_star``."""
        raise NotImplementedError

    def _validation_due(self, validate: bool | None) -> bool:
        """Whether this call validates: ``validate``, or by default the first
        call of a method built with ``validate=True``."""
        return (self.validate and not self._checked) if validate is None else validate

    def hot_path_applies(self, x: torch.Tensor, validate: bool | None = None) -> bool:
        """Whether :meth:`constraints` at ``x`` (with ``validate``) would take the
        compiled no-grad path (after :meth:`compile`): no validation due, no
        graph needed. Runs the checks of every call first (the compiled graph
        runs none)."""
        self._check_call(x)
        return not (self._validation_due(validate) or self.needs_graph(x))

    def constraints(
        self, x: torch.Tensor, *, validate: bool | None = None
    ) -> tuple[torch.Tensor, torch.Tensor, dict[str, torch.Tensor]]:
        """Rows ``A u ≥ b`` at the states ``x``.

        Differentiable w.r.t. ``x`` and parameters when grad mode is on and either
        requires grad; otherwise no graph is kept (call under ``torch.no_grad()``
        for the cheapest path).

        Args:
            x: states `(..., n)`.
            validate: force (``True``) or skip (``False``) the relative-degree check;
                by default it runs on the first call when the method was built
                with ``validate=True``.

        Returns:
            ``A`` `(..., 1, s)`, ``b`` `(..., 1)` (unit-norm rows, finite) and ``diag``
            with detached ``"psi"`` `(..., m)`, ``"psi_star"`` `(..., m)`, ``"h"`` and
            ``"h_star"`` `(...,)`.

        Raises:
            ShapeError: ``x`` is not `(..., n)`.
            RelativeDegreeError: control or disturbance enters below order ``m``.
            ConfigurationError: (GP-P-HOCBF) ``∂γ/∂ψ ≥ 1`` at some state.
        """
        check_tensor(x, "x")
        if torch.is_inference_mode_enabled() or x.is_inference():
            # the chain runs autograd, which inference tensors refuse: a
            # normal copy, no graph kept
            with torch.inference_mode(False), torch.no_grad():
                return self.constraints(x.clone(), validate=validate)
        if self._compiled is not None and self.hot_path_applies(x, validate):
            sink: list = []
            A, b, psi, psi_star, h_star, repaired = self._compiled(
                x, sink, shared_terms(self.system, x)
            )
            for bad, value in sink:
                self._raise_gamma(bad, value)
        else:
            self._check_call(x)
            check = self._validation_due(validate)
            if check:
                self.system.ensure_validated(x)
                if self.chain_path != "generic":
                    check_fast_structure(self.h, self.system, x, self.h.name)
            graph = self.needs_graph(x)
            A, b, psi, psi_star, h_star = self._rows(x, graph, bool(check))
            if check:
                self._checked = True
            A, b, repaired = normalise_rows_flagged(A, b)
        diag = {
            "psi": psi.detach(),
            "psi_star": psi_star.detach(),
            "h": psi[..., 0].detach(),
            "h_star": h_star.detach(),
            "rows_repaired": repaired,
        }
        return A.unsqueeze(-2), b.unsqueeze(-1), diag

    def _check_call(self, x: torch.Tensor) -> None:
        """The checks of every call: ``x`` a finite `(..., n)` floating
        tensor, every parameter the rows use finite."""
        check_tensor(x, "x")
        if self.system.state_dim is not None:
            check_last_dim(x, self.system.state_dim, "x")
        check_finite(x, "x")
        self.check_parameters()

    def forward(self, x: torch.Tensor):
        """Same as :meth:`constraints`."""
        return self.constraints(x)

    def compile(self, **options) -> ConstraintMethod:
        """Run the hot path through ``torch.compile`` (CPU: generated C++ loops).

        The hot path is every call after the validated first one that keeps no
        graph (no grad needed); calls that validate or need gradients stay
        eager. The compiled rows equal the eager ones to rounding (tested to
        1e-10). Compiling takes tens of seconds on first use and again for each
        new batch shape unless ``dynamic=True``; it needs a C++ compiler.

        Args:
            options: ``torch.compile`` options (e.g. ``dynamic=True``), on top
                of torchcbf's defaults (:func:`torchcbf._compile.compile_fn`).

        Returns:
            ``self``.
        """
        self._compiled = compile_fn(self._hot_rows, options)
        return self

    def _hot_rows(self, x: torch.Tensor, sink: list, terms=None):
        A, b, psi, psi_star, h_star = self._rows(x, False, False, sink, terms)
        A, b, repaired = normalise_rows_flagged(A, b)
        return A, b, psi, psi_star, h_star, repaired


class HOCBF(ConstraintMethod):
    """Nominal HOCBF, ignores the disturbance: ``a(f + g u) + α_m(φ) ≥ 0``.

    Only ``L_g ψ_i = 0`` (``i < m-1``) is checked, not ``∂ψ_i/∂x D``.
    """

    name = "hocbf"
    uses_gp = False

    def __init__(
        self, h, system, alphas, *, validate: bool = True, chain: str = "auto"
    ) -> None:
        super().__init__(h, system, alphas, validate=validate, chain=chain)

    def _rows(self, x, graph, check, sink=None, terms=None):
        c = self._chain(x, graph, check, terms=terms)
        b = -(c.lie_f + self.alphas[-1](c.phi))
        return c.lie_g, b, c.psi, c.psi_star, c.psi[..., 0]


class GPHOCBF(ConstraintMethod):
    """GP mean only: ``a(f + g u + Dμ) + α_m(φ) ≥ 0``.

    Args:
        gp: any object with ``mean(x)`` `(..., n)` -> `(..., p)`.
    """

    name = "gp-hocbf"

    def __init__(
        self, h, system, gp, alphas, *, validate: bool = True, chain: str = "auto"
    ) -> None:
        super().__init__(h, system, alphas, validate=validate, chain=chain)
        self.gp = gp

    def _rows(self, x, graph, check, sink=None, terms=None):
        c = self._chain(x, graph, check, terms=terms)
        b = -(self._drift(c, x, graph) + self.alphas[-1](c.phi))
        return c.lie_g, b, c.psi, c.psi_star, c.psi[..., 0]


class GPRHOCBF(ConstraintMethod):
    """Robust, full compensation: ``a(f + g u + Dμ) - ‖a_D‖ η̄ + α_m(φ) ≥ 0``.

    Args:
        gp: any object with ``mean(x)`` `(..., p)`.
        eta_bar: ``η̄ > 0`` (the bound itself, not squared); a float, or a `(...,)`
            torch.Tensor of one ``η̄`` per batch element.
    """

    name = "gp-rhocbf"

    def __init__(
        self, h, system, gp, alphas, eta_bar, *, validate: bool = True, chain="auto"
    ):
        super().__init__(h, system, alphas, validate=validate, chain=chain)
        self.gp = gp
        self.register_buffer("eta_bar", _check_eta_bar(eta_bar))

    def _rows(self, x, graph, check, sink=None, terms=None):
        c = self._chain(x, graph, check, terms=terms)
        robust = torch.linalg.vector_norm(c.grad_D, dim=-1) * self.eta_bar.to(x.dtype)
        b = -(self._drift(c, x, graph) - robust + self.alphas[-1](c.phi))
        return c.lie_g, b, c.psi, c.psi_star, c.psi[..., 0]


class ISSfHOCBF(ConstraintMethod):
    """Input-to-state safe HOCBF: ``a(f + g u + Dμ) - ‖a_D‖²/ε + α_m(φ) ≥ 0``.

    No shrink: the guarantee is for a set enlarged by ``O(ε η̄²)``. ``ε`` is
    evaluated at ``ψ_{m-1}`` (a number means :class:`ConstantEpsilon`).

    Args:
        gp: any object with ``mean(x)`` `(..., p)`.
        eta_bar: ``η̄ > 0``, recorded for reporting (not used in the row).
        epsilon: ``ε > 0`` or an :class:`~torchcbf.barriers.Epsilon`.
    """

    name = "issf-hocbf"

    def __init__(
        self,
        h,
        system,
        gp,
        alphas,
        eta_bar=None,
        epsilon=1.0,
        *,
        validate=True,
        chain="auto",
    ) -> None:
        super().__init__(h, system, alphas, validate=validate, chain=chain)
        self.gp = gp
        if eta_bar is not None:
            self.register_buffer("eta_bar", _check_eta_bar(eta_bar))
        else:
            self.eta_bar = None
        self.epsilon = as_epsilon(epsilon)

    def _rows(self, x, graph, check, sink=None, terms=None):
        c = self._chain(x, graph, check, terms=terms)
        log_eps = self.epsilon.log_value(c.phi)
        lo = torch.clamp(log_eps, max=0.0)  # the row is multiplied by min(ε, 1)
        penalty = torch.exp(lo - log_eps) * c.grad_D.pow(2).sum(-1)
        top = self._drift(c, x, graph) + self.alphas[-1](c.phi)
        scale = torch.exp(lo)
        b = -(scale * top - penalty)
        return scale.unsqueeze(-1) * c.lie_g, b, c.psi, c.psi_star, c.psi[..., 0]


class GPPHOCBF(ConstraintMethod):
    """GP-based parameterized HOCBF (the paper), shrink order ``s``.

    ``ψ_j`` original for ``j < s``; ``ψ*_s = ψ_s - γ_{s+1}(ψ_s)``;
    ``ψ*_j = L_f ψ*_{j-1} + k_j ψ*_{j-1}`` for ``j > s``; top row on ``φ = ψ*_{m-1}``:
    ``a(f + g u + Dμ) - ‖a_D‖²/ε(ψ_s) + k_m φ ≥ 0``, with
    ``γ_i(ψ) = ε(ψ) η̄²/(4 k_i⋯k_m)``. ``diag["h_star"] = h - γ_1(h)`` for every ``s``.

    Args:
        gp: any object with ``mean(x)`` `(..., p)`.
        alphas: linear gains ``k_1..k_m`` (``α*_i = α_i``).
        eta_bar: ``η̄ > 0`` (not squared); a float, or a `(...,)` torch.Tensor of
            one ``η̄`` per batch element.
        epsilon: an :class:`~torchcbf.barriers.Epsilon` (default ``ε ≡ 1``).
        shrink_order: ``s`` in ``0..m-1`` (default ``m-1``, the paper's QP).

    Raises:
        ConfigurationError: a non-linear alpha, ``s`` out of range, bad ``eta_bar``;
            at call time, ``∂γ/∂ψ ≥ 1`` at some state (``epsilon`` grows too fast).
    """

    name = "gp-p-hocbf"

    def __init__(
        self,
        h,
        system,
        gp,
        alphas,
        eta_bar,
        epsilon: Epsilon | float | None = None,
        shrink_order: int | None = None,
        *,
        validate: bool = True,
        chain: str = "auto",
    ) -> None:
        super().__init__(h, system, alphas, validate=validate, chain=chain)
        for i, a in enumerate(self.alphas):
            if not isinstance(a, Linear):
                raise ConfigurationError(
                    f"GP-P-HOCBF needs linear alphas (α*_i(s) = k_i s); alphas[{i}] is "
                    f"{type(a).__name__}"
                )
        m = self.relative_degree
        s = m - 1 if shrink_order is None else shrink_order
        if isinstance(s, bool) or not isinstance(s, int) or not 0 <= s <= m - 1:
            raise ConfigurationError(
                f"expected `shrink_order` an int in 0..{m - 1}, got {shrink_order!r}"
            )
        self.shrink_order = s
        self.gp = gp
        self.register_buffer("eta_bar", _check_eta_bar(eta_bar))
        self.epsilon = ExpEpsilon(1.0, 0.0) if epsilon is None else as_epsilon(epsilon)

    def shrink_gain(self, order: int, like: torch.Tensor) -> torch.Tensor:
        """``η̄² / (4 k_{i+1}⋯k_m)``, so that ``γ_{i+1}(ψ) = ε(ψ)·shrink_gain(i)``."""
        alphas = tuple(self.alphas)[order:]  # slicing a ModuleList builds a new one
        prod = torch.stack([a.k for a in alphas]).prod()
        return (self.eta_bar**2 / (4.0 * prod)).to(dtype=like.dtype, device=like.device)

    def _check_gamma(self, K, log_eps, dlog_eps, sink=None) -> None:
        # ∂γ/∂ψ = K ε r with r = d log ε/dψ; only r > 0 can reach 1
        if sink is None and self.epsilon.never_increases():
            return  # r ≤ 0 everywhere: nothing to check
        with torch.no_grad():
            r = dlog_eps.detach()
            pos = r > 0
            lg = torch.log(torch.where(pos, K.detach() * r, torch.ones_like(r)))
            value = lg + log_eps.detach()
            bad = pos & (value >= 0)
        if sink is not None:  # compiled: raised after the graph has run
            sink.append((bad, value))
            return
        self._raise_gamma(bad, value)

    def _raise_gamma(self, bad, value) -> None:
        if bool(bad.any()):
            worst = float(value[bad].max().exp())
            s = self.shrink_order
            raise ConfigurationError(
                f"`epsilon` makes the shrunk function decrease: ∂γ_{s + 1}/∂ψ_{s} = "
                f"{worst:.3g} ≥ 1 at {int(bad.sum())} states; "
                f"use an ε with dε/dψ ≤ 0 (or a smaller slope)"
            )

    def _h_star(self, psi0):
        K0 = self.shrink_gain(0, psi0)
        return psi0 - K0 * self.epsilon.value(psi0)

    def _rows(self, x, graph, check, sink=None, terms=None):
        m, s = self.relative_degree, self.shrink_order
        km = self.alphas[-1].gain(x)
        K = self.shrink_gain(s, x)
        eps = self.epsilon
        if s == m - 1:
            c = self._chain(x, graph, check, terms=terms)
            psi = c.phi
            L, r = eps.log_value(psi), eps.log_derivative(psi)
            if self.validate:
                self._check_gamma(K, L, r, sink)
            absL = L.abs()
            # the row times e^{-|log ε|}: every term stays O(1) as ε → 0 or ∞
            p1 = torch.exp(-absL) - K * r * torch.exp(L - absL)
            q = torch.exp(-0.5 * (absL + L)) - K * r * torch.exp(0.5 * (L - absL))
            drift = self._drift(c, x, graph)
            b = -(
                p1 * drift
                - q.pow(2) * c.grad_D.pow(2).sum(-1)
                + km * (torch.exp(-absL) * psi - K * torch.exp(L - absL))
            )
            A = p1.unsqueeze(-1) * c.lie_g
            top_star = psi - K * torch.exp(L)
            psi_star = torch.cat([c.psi[..., :-1], top_star.unsqueeze(-1)], -1)
            return A, b, c.psi, psi_star, self._h_star(c.psi[..., 0])
        shrink = ChainShrink(
            s,
            lambda p: K * eps.value(p),
            lambda p: K * eps.derivative(p),
        )
        c = self._chain(x, graph, check, shrink, terms)
        psi_s = c.psi[..., s]
        L = eps.log_value(psi_s)
        if self.validate:
            self._check_gamma(K, L, eps.log_derivative(psi_s), sink)
        lo = torch.clamp(L, max=0.0)  # the row times min(ε, 1)
        penalty = torch.exp(lo - L) * c.grad_D.pow(2).sum(-1)
        scale = torch.exp(lo)
        b = -(scale * (self._drift(c, x, graph) + km * c.phi) - penalty)
        A = scale.unsqueeze(-1) * c.lie_g
        return A, b, c.psi, c.psi_star, self._h_star(c.psi[..., 0])


METHOD_NAMES = ("hocbf", "gp-hocbf", "gp-rhocbf", "issf-hocbf", "gp-p-hocbf")


def method_from_name(
    name: str,
    h,
    system,
    gp=None,
    *,
    alphas,
    eta_bar=None,
    epsilon=None,
    shrink_order: int | None = None,
    validate: bool = True,
    chain: str = "auto",
) -> ConstraintMethod:
    """Build a constraint method from its name (one of :data:`METHOD_NAMES`).

    Options a method does not use are ignored; ``gp`` (and ``eta_bar`` where the
    method needs it) must be given for the GP methods.

    Raises:
        ConfigurationError: unknown name, or a missing ``gp`` / ``eta_bar``.
    """
    key = str(name).lower().replace("_", "-")
    if key not in METHOD_NAMES:
        raise ConfigurationError(
            f"unknown constraint method `name`={name!r}; expected one of "
            f"{', '.join(METHOD_NAMES)}"
        )
    common = {"validate": validate, "chain": chain}
    if key == "hocbf":
        return HOCBF(h, system, alphas, **common)
    if gp is None:
        raise ConfigurationError(f"method {key!r} needs `gp` (an object with mean(x))")
    if key == "gp-hocbf":
        return GPHOCBF(h, system, gp, alphas, **common)
    if key == "issf-hocbf":
        eps = 1.0 if epsilon is None else epsilon
        return ISSfHOCBF(h, system, gp, alphas, eta_bar, eps, **common)
    if eta_bar is None:
        raise ConfigurationError(f"method {key!r} needs `eta_bar` (η̄ > 0)")
    if key == "gp-rhocbf":
        return GPRHOCBF(h, system, gp, alphas, eta_bar, **common)
    return GPPHOCBF(
        h, system, gp, alphas, eta_bar, epsilon, shrink_order, **common
    )
