"""What the five constraint methods share: the chain, the checks of every
call, the GP mean, normalisation and the compiled no-grad path.

Each method (:mod:`torchcbf.methods.hocbf`, …) only builds its top row from
the chain; :meth:`ConstraintMethod.constraints` returns it as
:class:`~torchcbf.rows.ConstraintRows`.
"""

from __future__ import annotations

import copy
from typing import ClassVar

import torch
from torch import nn

from torchcbf._validation import check_finite, check_last_dim, check_tensor
from torchcbf.barriers.barrier import as_barrier
from torchcbf.barriers.chain import (
    barrier_rows,
    check_fast_structure,
    hocbf_chain,
    resolve_chain_path,
)
from torchcbf.classk import ClassK, as_class_k
from torchcbf.errors import ConfigurationError, ShapeError
from torchcbf.fastpath.compiled import compile_fn
from torchcbf.rows import (
    ConstraintRows,
    NamedRowDiagnostics,
    RowChecks,
    RowDiagnostics,
    normalise_rows_flagged,
)
from torchcbf.systems.protocols import shared_terms

__all__ = ["ConstraintMethod", "check_eta_bar"]


def check_eta_bar(eta_bar) -> torch.Tensor:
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


def _check_eta_bar_batch(eta_bar: torch.Tensor, batch: torch.Size) -> None:
    """A per-element η̄ must broadcast to the states' batch without growing it
    (the rows, and so ``u``, would take its shape instead)."""
    try:
        ok = torch.broadcast_shapes(eta_bar.shape, batch) == batch
    except RuntimeError:
        ok = False
    if not ok:
        raise ShapeError(
            f"expected `eta_bar` of one η̄ per batch element, broadcastable to the "
            f"states' batch {tuple(batch)}, got shape {tuple(eta_bar.shape)}"
        )


def _checks_per_element(checks: RowChecks) -> RowChecks:
    """A vector barrier's per-row checks `(..., K)` reduced to `(...,)`."""
    repaired, bad, slope = checks
    if slope is not None:  # the worst violating row's slope
        slope = slope.masked_fill(~bad, float("-inf")).amax(-1)
    return RowChecks(
        None if repaired is None else repaired.any(-1),
        None if bad is None else bad.any(-1),
        slope,
    )


class ConstraintMethod(nn.Module):
    """Shared machinery of the methods: the chain, validation, normalisation.

    Args:
        h: a :class:`~torchcbf.barriers.Barrier` or a callable `(..., n)` -> `(...,)`.
        system: a ``ControlAffineSystem``.
        alphas: ``α_1..α_m`` (numbers become :class:`~torchcbf.classk.Linear`);
            ``m = len(alphas)`` is the relative degree.
        validate: check the relative degree on the first call (and ``∂γ/∂ψ < 1``
            on every call for GP-P-HOCBF); ``False`` for hot loops. A barrier
            with a ``check_start(x)`` (:class:`~torchcbf.barriers.CellBarrier`:
            no obstacle may hold a point of the arm) has it run on that first
            validated call too.
        chain: the chain's path, ``"auto"`` (the cheapest the declarations
            allow), ``"generic"`` (autograd over everything, the reference),
            ``"second-order"`` (``m = 2``, ``h.position_only``,
            ``system.second_order``: autograd over the kinematics only) or
            ``"analytic"`` (also the barrier's closed-form terms on a
            :class:`~torchcbf.systems.SecondOrderSystem`); resolved once here
            (:func:`~torchcbf.barriers.chain.resolve_chain_path`), the
            declarations tested on the first validated call.

    A vector barrier (``h.num_rows = K``, e.g.
    :class:`~torchcbf.barriers.CellBarrier`) gives ``K`` rows, one per
    barrier row, on the analytic path: every term of a method's row (ε, γ,
    the robust terms, the normalisation) is applied per row.

    Attributes:
        chain_path: the resolved path.
        num_rows: ``K`` for a vector barrier, ``None`` for a scalar one (one row).
        row_names: the ``K`` row names of a vector barrier, else ``None``.

    Raises:
        ConfigurationError: bad ``alphas`` or a length that contradicts
            ``h.relative_degree``.

    Example:
        >>> import torch
        >>> import torchcbf as tc
        >>> from torchcbf.systems import DoubleIntegrator
        >>> class ZeroMean:  # any object with mean(x) -> (..., p): here the GP's mean is 0
        ...     def mean(self, x):
        ...         return torch.zeros(*x.shape[:-1], 1, dtype=x.dtype)
        >>> h = tc.Barrier(lambda x: 1.0 - x[..., 0], relative_degree=2)  # keep p <= 1
        >>> x = torch.tensor([[0.5, 1.0], [0.0, 0.0]], dtype=torch.float64)
        >>> method = tc.HOCBF(h, DoubleIntegrator(), alphas=(1.0, 2.0))
        >>> rows = method.constraints(x)  # A u >= b, unit-norm rows
        >>> rows.A.shape, rows.b.squeeze(-1).tolist(), method.chain_path
        (torch.Size([2, 1, 1]), [2.0, -2.0], 'generic')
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
        self.num_rows = barrier_rows(self.h)
        self.row_names = (
            None if self.num_rows is None else tuple(map(str, self.h.row_names))
        )
        if self.row_names is not None and len(self.row_names) != self.num_rows:
            raise ConfigurationError(
                f"barrier `{self.h.name}` declares {self.num_rows} rows but "
                f"{len(self.row_names)} row_names"
            )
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
                out += [
                    (f"{name}.mean_parameter{i}", p) for i, p in enumerate(declared())
                ]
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
        eta_bar = getattr(self, "eta_bar", None)
        if isinstance(eta_bar, torch.Tensor) and eta_bar.dim():
            _check_eta_bar_batch(eta_bar, x.shape[:-1])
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

    def _per_row(self, t: torch.Tensor) -> torch.Tensor:
        """A per-element `(...,)` tensor (e.g. η̄) broadcast over the rows of a
        vector barrier (`(..., 1)`); unchanged for a scalar barrier or a
        scalar ``t``."""
        if self.num_rows is None or t.dim() == 0:
            return t
        return t.unsqueeze(-1)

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
        else:  # the very x where it needs no detaching: a trace shares its mean
            with torch.no_grad():
                mu = self.gp.mean(x.detach() if x.requires_grad else x)
        want = tuple(grad_D.shape)
        if self.num_rows is not None:  # grad_D (..., K, p): one mean per state
            want = want[:-2] + want[-1:]
        if tuple(mu.shape) != want:
            raise ShapeError(
                f"expected `gp.mean(x)` of shape {want} "
                f"(..., p with p = D(x).shape[-1]), got {tuple(mu.shape)}"
            )
        return mu.to(grad_D.dtype)

    def _drift(self, chain, x, graph):
        mu = self._mean(x, graph, chain.grad_D)
        if self.num_rows is not None:
            mu = mu.unsqueeze(-2)
        return chain.lie_f + (chain.grad_D * mu).sum(-1)

    def _rows(self, x, graph, check, terms=None) -> ConstraintRows:
        """The method's one row before normalisation: ``A`` `(..., s)`, ``b``
        `(...,)` (a vector barrier: ``K`` rows, `(..., K, s)`, `(..., K)`),
        the diagnostics (not yet detached) and the checks computed with it
        (see :meth:`_raw_rows`)."""
        raise NotImplementedError

    @staticmethod
    def _raw_rows(A, b, psi, psi_star, h_star, checks=None) -> ConstraintRows:
        """:meth:`_rows`'s result from its parts (no checks unless given)."""
        diagnostics = RowDiagnostics(psi, psi_star, psi[..., 0], h_star)
        return ConstraintRows(A, b, diagnostics, checks or RowChecks())

    def _finish(self, raw: ConstraintRows) -> ConstraintRows:
        """Normalised rows of shape `(..., 1, s)`, `(..., 1)` (a vector
        barrier: `(..., K, s)`, `(..., K)`, each row normalised on its own,
        the row names in the diagnostics), diagnostics detached, the checks
        per element (``rows_repaired``: some row of the element)."""
        A, b, repaired = normalise_rows_flagged(raw.A, raw.b)
        d = raw.diagnostics
        detached = (d.psi, d.psi_star, d.h, d.h_star)
        diagnostics = RowDiagnostics(*(t.detach() for t in detached))
        checks = raw.checks._replace(rows_repaired=repaired)
        if self.num_rows is None:
            return ConstraintRows(A.unsqueeze(-2), b.unsqueeze(-1), diagnostics, checks)
        diagnostics = NamedRowDiagnostics(*diagnostics, self.row_names)
        checks = _checks_per_element(checks)
        return ConstraintRows(A, b, diagnostics, checks)

    def raise_failed_checks(self, checks: RowChecks) -> None:
        """Raise what the checks computed with the rows found (the compiled
        and exported paths compute them inside the graph and call this after).

        Raises:
            ConfigurationError: ``∂γ/∂ψ ≥ 1`` at some state.
        """
        bad = checks.gamma_violated
        if bad is not None and bool(bad.any()):
            worst = float(checks.gamma_log_slope[bad].max().exp())
            raise ConfigurationError(self._gamma_error(worst, int(bad.sum())))

    def _gamma_error(self, worst: float, count: int) -> str:
        return (
            f"`epsilon` makes the shrunk function decrease: ∂γ/∂ψ = {worst:.3g} ≥ 1 "
            f"at {count} states; use an ε with dε/dψ ≤ 0 (or a smaller slope)"
        )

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
    ) -> ConstraintRows:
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
            :class:`~torchcbf.rows.ConstraintRows`: ``A`` `(..., 1, s)`,
            ``b`` `(..., 1)` (unit-norm rows, finite), the detached diagnostics
            (``psi``, ``psi_star``, ``h``, ``h_star``) and the checks
            (``rows_repaired``); a vector barrier of ``K`` rows: ``A``
            `(..., K, s)`, ``b`` `(..., K)`, ``psi`` `(..., K, m)`, ``h``
            `(..., K)`, ``row_names`` set.

        Raises:
            ShapeError: ``x`` is not `(..., n)`.
            NonFiniteError: NaN or inf in ``x`` or a parameter the rows use.
            RelativeDegreeError: control or disturbance enters below order ``m``,
                or the control enters at no checked state's order ``m``.
            ConfigurationError: (GP-P-HOCBF) ``∂γ/∂ψ ≥ 1`` at some state.
        """
        check_tensor(x, "x")
        if torch.is_inference_mode_enabled() or x.is_inference():
            # the chain runs autograd, which inference tensors refuse: a
            # normal copy, no graph kept
            with torch.inference_mode(False), torch.no_grad():
                return self.constraints(x.clone(), validate=validate)
        if self._compiled is not None and self.hot_path_applies(x, validate):
            rows = self._compiled(x, shared_terms(self.system, x))
        else:
            rows = self._eager_rows(x, validate)
        self.raise_failed_checks(rows.checks)
        return rows

    def _eager_rows(self, x: torch.Tensor, validate: bool | None) -> ConstraintRows:
        self._check_call(x)
        check = self._validation_due(validate)
        if check and not self._checked:
            start = getattr(self.h, "check_start", None)
            if callable(start):  # e.g. CellBarrier: no obstacle holds the arm
                start(x)
        if check:
            self.system.ensure_validated(x)
            if self.chain_path != "generic":
                check_fast_structure(self.h, self.system, x, self.h.name)
        raw = self._rows(x, self.needs_graph(x), bool(check))
        if self.num_rows is not None:
            self.raise_failed_checks(_checks_per_element(raw.checks))
        else:
            self.raise_failed_checks(raw.checks)
        if check:
            self._checked = True
        return self._finish(raw)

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
        graph (no grad needed): :meth:`fast_rows`; calls that validate or need
        gradients stay eager. The compiled rows equal the eager ones to
        rounding (tested to 1e-10). Compiling takes tens of seconds on first
        use and again for each new batch shape unless ``dynamic=True``; it
        needs a C++ compiler.

        Args:
            options: ``torch.compile`` options (e.g. ``dynamic=True``), on top
                of torchcbf's defaults
                (:func:`torchcbf.fastpath.compiled.compile_fn`).

        Returns:
            ``self``.
        """
        self._compiled = compile_fn(self.fast_rows, options)
        return self

    def fast_rows(self, x: torch.Tensor, terms=None) -> ConstraintRows:
        """:meth:`constraints` without a graph and without the checks that run
        in Python: the pure function the compiled and exported steps trace.
        Its checks come back in ``rows.checks`` (pass them to
        :meth:`raise_failed_checks`); the caller runs :meth:`hot_path_applies`
        first.

        Args:
            x: states `(..., n)`.
            terms: the system's shared kinematics pass at ``x``, when already
                made (:func:`~torchcbf.systems.protocols.shared_terms`).
        """
        return self._finish(self._rows(x, False, False, terms))
