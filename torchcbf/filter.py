"""The QP safety filter as an ``nn.Module``.

``u* = argmin ‖u − u_nom‖²  s.t.  A(x) u ≥ b(x),  u_min ≤ u ≤ u_max`` with the
rows of every constraint method stacked; differentiable w.r.t. ``u_nom``, ``x``
and the constraints' parameters. Infeasible elements get the relaxed solution,
``feasible=False`` and their slack, and an :class:`InfeasibleQPWarning`.
"""

from __future__ import annotations

import math

import torch
from torch import nn

from torchcbf._validation import check_finite, check_positive, check_tensor
from torchcbf.errors import (
    ConfigurationError,
    FallbackWarning,
    InfeasibleQPWarning,
    NumericalWarning,
    ShapeError,
    warn_caller,
)
from torchcbf.fastpath.compiled import CompiledStep
from torchcbf.info import FilterInfo, FilterStep
from torchcbf.qp.solve import (
    BACKENDS,
    EXACT_MAX_ROWS,
    make_box,
    solve_in_box,
    solve_step,
)
from torchcbf.rows import ConstraintRows, RowChecks, as_constraint_rows

__all__ = ["ACTIVE_TOL", "FilterInfo", "SafetyFilter", "check_inputs"]

ACTIVE_TOL = 1e-7  # a row counts as active when A u − b ≤ ACTIVE_TOL (1 + |b|)

INFEASIBLE_MESSAGE = (
    "some safety-filter QPs were infeasible; the relaxed solution was used "
    "(a box corner where the rows cannot be met, with no gradient with respect to "
    "u_nom). Read info.feasible, info.infeasible_fraction and info.slack; in a "
    "training loop add a penalty on info.slack (differentiable in the parameters "
    "and x) to keep a gradient signal, or pass warn_infeasible=False"
)
UNCERTIFIED_MESSAGE = (
    "some safety-filter QP answers failed their KKT certificate and are "
    "returned as they are (info.certified is False there)"
)
FALLBACK_MESSAGE = (
    "another QP solver than the backend's answered some elements "
    "(info.fallback is True there)"
)
REPAIRED_MESSAGE = (
    "some constraint rows could not be formed in floating point (non-finite, "
    "replaced by the infeasible row 0·u ≥ 1) or had |b| capped; "
    "info.rows_repaired is True there"
)


class SafetyFilter(nn.Module):
    """Minimally modify a nominal input so that every constraint holds.

    Args:
        constraints: modules with ``constraints(x)`` returning
            :class:`~torchcbf.rows.ConstraintRows` (``A`` `... x r_i x s`,
            ``b`` `... x r_i`, diagnostics, checks), rows meaning ``A u ≥ b``
            (the methods of :mod:`torchcbf.methods`); a module of your own may
            return ``(A, b, diag)``.
        u_min, u_max: input bounds, floats or `s` tensors (kept hard).
        backend: ``"auto"``, ``"exact"`` or ``"qpth"`` (see
            :func:`~torchcbf.qp.solve_cbf_qp`).
        slack_penalty: ``ρ`` of the relaxed problem used when infeasible.
        warn_infeasible: issue an :class:`InfeasibleQPWarning` when some
            element is infeasible.

    The bounds are prepared for the solver once per nominal dtype and reused
    until a bound buffer is replaced or modified in place; the rows and the
    nominal input are checked (shapes, finiteness) on every call.

    Raises:
        ConfigurationError: no constraint, unknown backend, ``u_min > u_max``.

    Example:
        >>> import torch
        >>> import torchcbf as tc
        >>> from torchcbf.systems import DoubleIntegrator
        >>> class ZeroMean:  # any object with mean(x) -> (..., p): here the GP's mean is 0
        ...     def mean(self, x):
        ...         return torch.zeros(*x.shape[:-1], 1, dtype=x.dtype)
        >>> h = tc.Barrier(lambda x: 1.0 - x[..., 0], relative_degree=2)  # keep p <= 1
        >>> x = torch.tensor([[0.5, 1.0], [0.0, 0.0]], dtype=torch.float64)
        >>> filt = tc.SafetyFilter(
        ...     [tc.HOCBF(h, DoubleIntegrator(), alphas=(1.0, 2.0))], u_min=-5.0, u_max=5.0)
        >>> u, info = filt(x, torch.tensor([[2.0], [2.0]], dtype=torch.float64))
        >>> u.tolist(), info.feasible.tolist(), info.path  # the first command is cut to -2
        ([[-2.0], [2.0]], [True, True], 'eager')
    """

    def __init__(
        self,
        constraints,
        *,
        u_min: float | torch.Tensor,
        u_max: float | torch.Tensor,
        backend: str = "auto",
        slack_penalty: float = 1e6,
        warn_infeasible: bool = True,
    ) -> None:
        super().__init__()
        constraints = list(constraints)
        if not constraints:
            raise ConfigurationError(
                "expected at least one module in `constraints`, got none"
            )
        for c in constraints:
            if not callable(getattr(c, "constraints", None)):
                raise ConfigurationError(
                    f"expected constraint modules with a `constraints(x)` method, "
                    f"got {type(c).__name__}"
                )
        if backend not in BACKENDS:
            raise ConfigurationError(
                f"unknown `backend` {backend!r}; choose one of {BACKENDS}"
            )
        self.constraint_modules = nn.ModuleList(constraints)
        lo = torch.as_tensor(u_min, dtype=torch.float64)
        hi = torch.as_tensor(u_max, dtype=torch.float64)
        for t, name in ((lo, "u_min"), (hi, "u_max")):
            check_finite(t, name)
            if t.dim() > 1:
                raise ShapeError(
                    f"expected `{name}` a float or of shape (s,), got {tuple(t.shape)}"
                )
        if bool((lo > hi).any()):
            raise ConfigurationError("expected `u_min` <= `u_max` elementwise")
        self.register_buffer("u_min", lo)
        self.register_buffer("u_max", hi)
        self.backend = backend
        self.slack_penalty = check_positive(slack_penalty, "slack_penalty")
        self.warn_infeasible = warn_infeasible
        self._box_cache = None
        self._compiled_step = None

    def bounds(self, dtype: torch.dtype, s: int):
        """``(u_min, u_max, box)`` in ``dtype``, rebuilt when a buffer changes.

        The buffers are rounded to ``dtype`` first, as the nominal input; the
        :func:`~torchcbf.qp.solve.make_box` is kept until a buffer is replaced
        (``.to()``, assignment) or modified in place (its version counter).
        """
        lo, hi = self.u_min, self.u_max
        key = (lo._version, hi._version, dtype, s)
        cached = self._box_cache
        if cached is not None and cached[0] is lo and cached[1] is hi:
            if cached[2] == key:
                return cached[3]
        lo_d, hi_d = lo.to(dtype), hi.to(dtype)
        bounds = (lo_d, hi_d, make_box(lo_d, hi_d, s, lo.device))
        self._box_cache = (lo, hi, key, bounds)
        return bounds

    def compile(self, **options) -> SafetyFilter:
        """``torch.compile`` the no-grad hot path.

        Every constraint that has one compiles its rows
        (:meth:`~torchcbf.barriers.ConstraintMethod.compile`; see there for what
        is compiled and what it costs). A filter of one such constraint (up to
        ``EXACT_MAX_ROWS`` = 64 rows) with the ``"exact"`` / ``"auto"``
        backend also compiles the whole step, rows and the exact QP, as one
        graph: it runs for float64 states and nominals when no gradient is
        needed and the constraint is already validated, and equals the eager
        step to rounding (tested to 1e-10). The input checks run around it; a
        step whose QP inputs are not finite, or (several rows) whose answer is
        not certified, is redone eagerly, which raises the precise error or
        hands the element to checked qpth (``info.fallback``).

        Args:
            options: ``torch.compile`` options (e.g. ``dynamic=True``), on top
                of torchcbf's defaults
                (:func:`torchcbf.fastpath.compiled.compile_fn`).

        Returns:
            ``self``.
        """
        for c in self.constraint_modules:
            if callable(getattr(c, "compile", None)):
                c.compile(**options)
        self._compiled_step = None
        if self.step_compilable():
            self._compiled_step = CompiledStep(self, options)
        return self

    def export(
        self,
        x: torch.Tensor,
        u_nom: torch.Tensor,
        *,
        chunk: int | None = None,
        info: bool = True,
        package_path=None,
        inductor_configs: dict | None = None,
        dynamic_batch: bool = False,
    ):
        """Compile the no-grad step ahead of time (``torch.export`` and
        AOTInductor) for the shapes of ``x`` and ``u_nom``.

        The returned :class:`~torchcbf.fastpath.ExportedFilter` is called like the
        filter, ``exported(x, u_nom) -> (u, FilterInfo)``, and equals its
        no-grad step (tested to 1e-10), without dynamo's guards or Python
        dispatch: the fastest step at batch 1. It takes float64 CPU inputs of
        exactly these shapes and keeps no graph; the finiteness and QP checks
        run inside it, and a flagged call is redone by this filter, which
        raises the precise error. It holds a snapshot of the filter's tensors:
        after one is changed or replaced, a call raises (export again).
        Exporting runs the filter once on ``(x, u_nom)`` (validating the
        constraint) and takes tens of seconds; it needs a C++ compiler.

        Args:
            x: `B x n` example states (the shape is fixed, the values free).
            u_nom: `B x s` example nominal inputs.
            chunk: build the library for batches of ``chunk`` (a divisor of
                ``B``) and run a batch of ``B`` chunk by chunk: faster for
                large batches whose working set leaves the CPU cache (e.g.
                ``B = 4096`` in chunks of 1024). Not for filters with
                per-element tensors (a parameter or buffer with a dimension
                ``B``). With ``dynamic_batch``: the chunk a batch runs in.
            info: ``False`` builds a library that returns the command alone
                (``exported(x, u_nom) -> u``), as a control loop uses it:
                fewer outputs, the cheapest call. Checks, the flagged-call
                fallback and the infeasibility warning are the same.
            package_path: where to keep the ``.pt2`` package (default: none
                kept); :meth:`ExportedFilter.load
                <torchcbf.fastpath.ExportedFilter.load>` reloads it without
                compiling, for this filter or an identical one.
            inductor_configs: AOTInductor options; they override the
                defaults: memory planning on except for a step with a
                ``while_loop`` (the many-row QP's torch loop, where its
                compiled loop is unavailable), which inductor cannot take,
                and pointwise concatenation for a static batch up to
                :data:`~torchcbf.fastpath.exported.POINTWISE_CAT_MAX_BATCH`.
            dynamic_batch: one library for every batch size (dimension 0 of
                ``x`` and ``u_nom`` symbolic): a batch of one runs as two
                copies (export that shape for a loop at ``B = 1``: the faster
                call), a batch runs in chunks of ``chunk``, default from this
                CPU's L2 cache and the library's largest intermediate per
                element (:mod:`torchcbf.fastpath.batching`). Refused, with the
                reason, for a step that depends on the batch size.

        Returns:
            :class:`~torchcbf.fastpath.ExportedFilter`.

        Raises:
            ConfigurationError: not one constraint method with rows, or a
                backend other than ``"exact"`` / ``"auto"``.
        """
        from torchcbf.fastpath.exported import export_filter

        return export_filter(
            self,
            x,
            u_nom,
            chunk=chunk,
            info=info,
            package_path=package_path,
            inductor_configs=inductor_configs,
            dynamic_batch=dynamic_batch,
        )

    def step_compilable(self) -> bool:
        """Whether the whole step compiles and exports (:meth:`step`): one
        constraint method with rows (``fast_rows``) and at most
        ``EXACT_MAX_ROWS`` of them, the exact/auto backend and a finite slack
        penalty."""
        if len(self.constraint_modules) != 1:
            return False
        c = self.constraint_modules[0]
        return (
            callable(getattr(c, "fast_rows", None))
            and (getattr(c, "num_rows", None) or 1) <= EXACT_MAX_ROWS
            and self.backend in ("auto", "exact")
            and math.isfinite(self.slack_penalty)
        )

    def step(self, x, u_nom, box, terms=None) -> FilterStep:
        """The filter's pure no-grad step for one constraint method: its rows
        (``fast_rows``) and the exact QP in fixed shapes
        (:func:`~torchcbf.qp.solve.solve_step`), without graph or Python checks;
        what :class:`~torchcbf.fastpath.CompiledStep` and
        :class:`~torchcbf.fastpath.ExportedFilter` compile. Call
        :meth:`forward` instead unless you compile it yourself.

        Args:
            x: `... x n` float64 states, finite.
            u_nom: `... x s` nominal inputs.
            box: :meth:`bounds` ``(dtype, s)[2]``.
            terms: the system's shared kinematics pass at ``x``, when made.

        Returns:
            :class:`~torchcbf.info.FilterStep`; ``check`` is finite exactly
            when every input of the QP is and, with several rows, the answer
            is certified (else the caller redoes the call eagerly).
        """
        rows = self.constraint_modules[0].fast_rows(x, terms)
        qp = solve_step(u_nom, rows.A, rows.b, box, self.slack_penalty)
        active = torch.add(qp.gap, rows.b.abs(), alpha=-ACTIVE_TOL) <= ACTIVE_TOL
        return FilterStep(
            qp.u, qp.check, qp.feasible, qp.slack, active, qp.certified, rows
        )

    def report(self, info: FilterInfo) -> None:
        """Warn about what ``info`` records (see :meth:`warn_about`); one
        synchronising read for every flag."""
        flags = (
            ~info.feasible,
            ~info.certified,
            info.fallback,
            info.rows_repaired,
        )
        hits = torch.stack([f.any() for f in flags]).tolist()
        self.warn_about(*hits)

    def warn_about(
        self, infeasible: bool, uncertified: bool, fallback: bool, repaired: bool
    ) -> None:
        """Warn: infeasible elements (:class:`InfeasibleQPWarning`, when
        ``warn_infeasible``), uncertified answers and repaired rows
        (:class:`NumericalWarning`), solver fallbacks
        (:class:`FallbackWarning`). Each warning points at the caller's line
        and reads the same every time, so Python's default filter shows it
        once per call site; the numbers are in :class:`FilterInfo`."""
        if infeasible and self.warn_infeasible:
            warn_caller(INFEASIBLE_MESSAGE, InfeasibleQPWarning)
        if uncertified:
            warn_caller(UNCERTIFIED_MESSAGE, NumericalWarning)
        if fallback:
            warn_caller(FALLBACK_MESSAGE, FallbackWarning)
        if repaired:
            warn_caller(REPAIRED_MESSAGE, NumericalWarning)

    def rows(self, x: torch.Tensor) -> ConstraintRows:
        """Every constraint's rows at ``x``, stacked: ``A`` `... x rows x s`,
        ``b`` `... x rows`, ``diagnostics`` a list of one diagnostics object
        per constraint, ``checks.rows_repaired`` `...` (some row of the
        element was repaired)."""
        parts = [as_constraint_rows(c.constraints(x)) for c in self.constraint_modules]
        diags = [p.diagnostics for p in parts]
        batch = x.shape[:-1]
        A, b = parts[0].A, parts[0].b
        if len(parts) > 1 or A.shape[:-2] != batch or b.shape[:-1] != batch:
            A, b = _stack(parts, batch)
        repaired = _rows_repaired(parts, A.shape[:-2])
        return ConstraintRows(A, b, diags, RowChecks(repaired))

    def forward(self, x: torch.Tensor, u_nom: torch.Tensor):
        """Filter ``u_nom`` at states ``x``.

        Args:
            x: `... x n` states.
            u_nom: `... x s` nominal inputs, same leading shape and dtype as
                ``x``.

        Returns:
            ``(u `... x s`, FilterInfo)``.

        Raises:
            ShapeError: ``u_nom`` does not match ``x``'s batch or the rows' width.
            TypeError: ``x`` or ``u_nom`` not a floating tensor, or of
                different dtypes or devices.
            NonFiniteError: NaN or inf in ``x`` or ``u_nom`` (every call).
        """
        check_inputs(x, u_nom)
        if torch.is_inference_mode_enabled() or x.is_inference():
            # the barrier chain runs autograd, which inference tensors refuse:
            # normal copies, no graph kept
            with torch.inference_mode(False), torch.no_grad():
                return self.forward(x.clone(), u_nom.clone())
        if self._compiled_step is not None:
            out = self._compiled_step(x, u_nom)
            if out is not None:
                return out
        return self.eager_forward(x, u_nom)

    def eager_forward(self, x: torch.Tensor, u_nom: torch.Tensor, path="eager"):
        """:meth:`forward` without the compiled step (the exported step hands
        it the calls it flags)."""
        check_inputs(x, u_nom)
        A, b, diags, checks = self.rows(x)
        s = A.shape[-1]
        if u_nom.shape != (*x.shape[:-1], s):
            raise ShapeError(
                f"expected `u_nom` of shape {(*x.shape[:-1], s)}, "
                f"got {tuple(u_nom.shape)}"
            )
        lo, hi, box = self.bounds(u_nom.dtype, s)
        sol, active, rep = solve_in_box(
            u_nom,
            A,
            b,
            lo,
            hi,
            box,
            backend=self.backend,
            slack_penalty=self.slack_penalty,
            active_tol=ACTIVE_TOL,
            report=True,
        )
        info = FilterInfo(
            sol.feasible,
            sol.slack,
            active,
            A,
            b,
            diags,
            rep.reliable,
            rep.fallback,
            checks.rows_repaired,
            path,
        )
        self.report(info)
        return sol.u, info


def check_inputs(x: torch.Tensor, u_nom: torch.Tensor) -> None:
    """The checks of every filter call: floating tensors of one dtype and
    device, finite (naming the argument and the first bad element)."""
    check_tensor(x, "x")
    check_tensor(u_nom, "u_nom")
    if u_nom.dtype != x.dtype or u_nom.device != x.device:
        raise TypeError(
            f"expected `u_nom` of the dtype and device of `x` ({x.dtype} on "
            f"{x.device}), got {u_nom.dtype} on {u_nom.device}; convert one "
            f"(e.g. u_nom.to(x))"
        )
    check_finite(x, "x")
    check_finite(u_nom, "u_nom")


def _stack(parts: list[ConstraintRows], batch) -> tuple[torch.Tensor, torch.Tensor]:
    """The constraints' rows broadcast to one batch and concatenated."""
    batch = torch.broadcast_shapes(*(p.A.shape[:-2] for p in parts), batch)
    s = parts[0].A.shape[-1]
    for k, p in enumerate(parts):
        if p.A.shape[-1] != s:
            raise ShapeError(
                f"constraint {k} returned `A` of shape {tuple(p.A.shape)}; "
                f"expected (..., r, {s}) like constraint 0"
            )
    A = torch.cat([p.A.expand(*batch, *p.A.shape[-2:]) for p in parts], -2)
    b = torch.cat([p.b.expand(*batch, p.b.shape[-1]) for p in parts], -1)
    return A, b


def _rows_repaired(parts: list[ConstraintRows], batch) -> torch.Tensor:
    """`...` bool: some constraint reported a repaired row for the element."""
    out = torch.zeros(batch, dtype=torch.bool, device=parts[0].A.device)
    for p in parts:
        flag = p.checks.rows_repaired
        if flag is not None:
            out = out | flag
    return out
