"""An ahead-of-time compiled filter step (AOTInductor) for fixed shapes.

:meth:`SafetyFilter.export <torchcbf.SafetyFilter.export>` exports the whole
no-grad step (rows and the exact QP, as :meth:`~torchcbf.SafetyFilter.compile`)
with ``torch.export`` and compiles it with AOTInductor into a shared library.
Calling it skips dynamo's guards and Python dispatch: the input and QP checks
run inside the compiled code and come back as one flag; a flagged call is
redone by the filter itself, which raises the precise error (or returns its
own result). The library holds a snapshot of the filter's tensors; a call
after a parameter or buffer was changed or replaced raises.
"""

from __future__ import annotations

import contextlib
import functools
import hashlib
import json
import operator
import subprocess
import sys
import tempfile
import types
import warnings
import zipfile
from pathlib import Path

import torch
from torch import nn

from torchcbf import __version__ as torchcbf_version
from torchcbf._captured import is_library_tensor
from torchcbf._validation import check_finite, check_tensor
from torchcbf.errors import (
    ConfigurationError,
    FallbackWarning,
    InfeasibleQPWarning,
    ShapeError,
)
from torchcbf.fastpath.batching import (
    DYNAMIC_MIN_BATCH,
    cache_bytes,
    chunk_for_cache,
    largest_intermediate_bytes,
    run_in_chunks,
)
from torchcbf.fastpath.compiled import tracing_autograd
from torchcbf.fastpath.trace_memo import close_trace, open_trace
from torchcbf.info import FilterStep, step_info
from torchcbf.qp import native
from torchcbf.rows import (
    ConstraintRows,
    NamedRowDiagnostics,
    RowChecks,
    RowDiagnostics,
)

__all__ = [
    "ExportedController",
    "ExportedFilter",
    "export_controller",
    "export_filter",
    "fingerprint",
]

_RERUN = 1  # flag bit: non-finite input or QP check, or an ε check failed
_REPORT = 2  # flag bit: some element infeasible, uncertified or with a repaired row


class _OwnerStep(nn.Module):
    """``owner.step`` on the given inputs and the owner's extras (those of
    :meth:`Controller.step_and_extras <torchcbf.Controller.step_and_extras>`;
    a filter has none)."""

    def __init__(self, owner, box) -> None:
        super().__init__()
        self.owner = owner
        self.box = box
        self.with_extras = hasattr(type(owner), "step_and_extras")  # a controller

    def forward(self, *args: torch.Tensor):
        open_trace()  # one kinematics pass and GP mean per x in the graph
        try:
            if not self.with_extras:
                return self.owner.step(*args, box=self.box), ()
            return self.owner.step_and_extras(*args, box=self.box)
        finally:
            close_trace()


def _as_tuple(extras) -> tuple:
    return tuple(extras) if isinstance(extras, (tuple, list)) else (extras,)


class _Step(nn.Module):
    """The step of ``owner`` (:meth:`SafetyFilter.step
    <torchcbf.SafetyFilter.step>`, or :meth:`Controller.step
    <torchcbf.Controller.step>` with its nominal) as flat tensors, its checks
    folded into ``stats`` = ``[flag, infeasible, uncertified, repaired, largest
    slack]`` (float64; the middle three are counts of elements). The last
    ``len(live)`` inputs are the values of the owner's ``live`` tensors
    (names as in ``named_buffers()``), used in their place."""

    def __init__(self, owner, box, info: bool, live: tuple = ()) -> None:
        super().__init__()
        self.call = _OwnerStep(owner, box)
        self.info = info
        self.live = tuple(f"owner.{name}" for name in live)

    def forward(self, *args: torch.Tensor):
        n = len(args) - len(self.live)
        if self.live:  # the live tensors' values are inputs, not constants
            values = dict(zip(self.live, args[n:], strict=True))
            step, extras = torch.func.functional_call(self.call, values, args[:n])
        else:
            step, extras = self.call(*args)
        finite = torch.stack([torch.isfinite(a).all() for a in args]).all()
        rerun = ~(finite & torch.isfinite(step.check).all())
        if step.rows.checks.gamma_violated is not None:
            rerun = rerun | step.rows.checks.gamma_violated.any()
        repaired = step.rows.checks.rows_repaired
        counts = [(~step.feasible).sum(), (~step.certified).sum(), repaired.sum()]
        flag = rerun.long() * _RERUN + (sum(counts) > 0).long() * _REPORT
        stats = torch.stack([flag, *counts]).to(step.slack.dtype)
        stats = torch.cat([stats, step.slack.amax().reshape(1)])
        if not self.info:
            return (step.u, *extras, stats)
        return (step.u, *_flatten(step), *extras, stats)


def _flatten(step: FilterStep) -> tuple:
    """The tensors of a step's :class:`FilterInfo`, in the order
    :func:`_unflatten` reads them (the library's outputs)."""
    rows = step.rows
    d = rows.diagnostics
    return (
        step.feasible,
        step.slack,
        step.active,
        step.certified,
        rows.A,
        rows.b,
        d.psi,
        d.psi_star,
        d.h_star,
        rows.checks.rows_repaired,
    )


def _unflatten(u, outputs, row_names=None) -> FilterStep:
    """The :class:`FilterStep` of the library's outputs; ``row_names`` those
    of a vector barrier's rows (the constraint's ``row_names``), else None."""
    feasible, slack, active, certified, A, b, psi, psi_star, h_star, repaired = outputs
    if row_names is None:
        diagnostics = RowDiagnostics(psi, psi_star, psi[..., 0], h_star)
    else:
        diagnostics = NamedRowDiagnostics(
            psi, psi_star, psi[..., 0], h_star, tuple(row_names)
        )
    rows = ConstraintRows(A, b, diagnostics, RowChecks(repaired))
    return FilterStep(u, None, feasible, slack, active, certified, rows)


_VERSION = operator.attrgetter("_version")
# How a refusal names a tensor that a function captured (dynamo's name for it).
CAPTURED_NOTE = " (captured by a function: neither a parameter nor a buffer)"

# What a lean call compares in one go per input: a plain CPU float64 tensor of
# the exported shape, no grad asked (a tensor asking for grad takes the full
# check, which accepts it under no_grad).
_SIGNATURE = operator.attrgetter(
    "__class__", "shape", "dtype", "is_cpu", "requires_grad"
)
_CONTIGUOUS = torch.Tensor.is_contiguous


def _trailing_signature(a: torch.Tensor) -> tuple:
    """:data:`_SIGNATURE` without the batch: what a library with a dynamic
    batch compares."""
    return (a.__class__, a.shape[1:], a.dtype, a.is_cpu, a.requires_grad)


def _signature(shapes) -> list:
    """What :data:`_SIGNATURE` (or, for shapes with a dynamic batch ``None``,
    :func:`_trailing_signature`) reads from inputs that need no checking."""
    dims = [s if not s or s[0] is not None else s[1:] for s in shapes]
    return [(torch.Tensor, torch.Size(d), torch.float64, True, False) for d in dims]


def _lean_ok(args, signature, dynamic: bool) -> bool:
    """Whether ``args`` pass the lean call's one comparison per input: the
    exported class, shape (dynamic: trailing shape and one batch), dtype and
    device, contiguous."""
    if dynamic:
        B = args[0].shape[0]
        same = list(map(_trailing_signature, args)) == signature and B >= 1
        same = same and all(a.shape[0] == B for a in args)
    else:
        same = list(map(_SIGNATURE, args)) == signature
    return same and all(map(_CONTIGUOUS, args))


def _check_shape(value, name: str, shape, batch: int, who: str) -> None:
    """Raise unless ``value`` has ``shape`` (a ``None`` batch: any batch of
    at least one, equal to ``batch``, that of ``x``)."""
    got = tuple(value.shape)
    if shape[0] is None:
        if got == (batch, *shape[1:]) and batch >= 1:
            return
        want = "(B, " + ", ".join(map(str, shape[1:])) + ")"
        raise ShapeError(
            f"{who} takes `{name}` of shape {want} with one batch B >= 1 for every "
            f"input (B = {batch} from `x`), got {got}"
        )
    if got != tuple(shape):
        raise ShapeError(
            f"{who} takes `{name}` of shape {tuple(shape)}, got {got}; export "
            f"again for another shape (or with dynamic_batch=True)"
        )


class _Snapshot:
    """The parameters and buffers an exported library baked in, with their
    versions: :meth:`stale` says whether one was modified in place or replaced
    since. Every call runs it: it reads every version and dict entry (54
    tensors on the Panda controller, ~10 µs on a 2-core AMD EPYC), and
    compares every ``nn.Parameter``'s values with a copy: an edit through
    ``.data`` (``p.data.copy_(...)``, an optimiser's or a soft target
    update's idiom) moves no version counter, and parameters are what such
    code edits. Buffers and captured tensors are compared by version only."""

    def __init__(
        self, module: nn.Module, skip: tuple = (), captured: dict | None = None
    ) -> None:
        # skip: (store, name) pairs the library reads at every call (live);
        # captured: the tensors functions captured (captured_tensors), held
        # in a dict of their own (none is replaced there: only versions move)
        skipped = {(id(store), name) for store, name in skip}
        self.stores, self.names, self.tensors, self.labels = [], [], [], []
        for prefix, mod in module.named_modules():
            for store in (mod._parameters, mod._buffers):
                for name, t in store.items():
                    if t is not None and (id(store), name) not in skipped:
                        self.stores.append(store)
                        self.names.append(name)
                        self.tensors.append(t)
                        self.labels.append(_dotted(prefix, name))
        self.captured = captured = dict(captured or {})
        for name, t in captured.items():
            self.stores.append(captured)
            self.names.append(name)
            self.tensors.append(t)
            self.labels.append(f"`{name}`{CAPTURED_NOTE}")
        self.versions = list(map(_VERSION, self.tensors))
        # the module tree: a submodule replaced (a new barrier, a new
        # constraint method) brings tensors the library never saw
        self.module_stores, self.module_names, self.children = [], [], []
        self.module_labels = []
        for prefix, mod in module.named_modules():
            for name, child in mod._modules.items():
                self.module_stores.append(mod._modules)
                self.module_names.append(name)
                self.children.append(child)
                self.module_labels.append(_dotted(prefix, name))
        # the settings the library bakes in besides tensors
        self.filters = [m for m in module.modules() if hasattr(m, "slack_penalty")]
        self.settings = [_settings(m) for m in self.filters]
        at = [i for i, t in enumerate(self.tensors) if isinstance(t, nn.Parameter)]
        self.parameters = [self.tensors[i] for i in at]
        self.parameter_labels = [self.labels[i] for i in at]
        self.values = [t.detach().clone() for t in self.parameters]

    def stale(self) -> str | None:
        """The first tensor modified or replaced, named in backticks (with a
        note for one a function captured), or ``None``."""
        if (
            list(map(_VERSION, self.tensors)) == self.versions
            and all(
                map(operator.is_, map(dict.get, self.stores, self.names), self.tensors)
            )
            and all(map(torch.equal, self.parameters, self.values))
            and all(
                map(
                    operator.is_,
                    map(dict.get, self.module_stores, self.module_names),
                    self.children,
                )
            )
            and list(map(_settings, self.filters)) == self.settings
        ):
            return None
        for store, name, child, label in zip(
            self.module_stores,
            self.module_names,
            self.children,
            self.module_labels,
            strict=True,
        ):
            if store.get(name) is not child:
                return f"{label} (a submodule)"
        for filt, before in zip(self.filters, self.settings, strict=True):
            if _settings(filt) != before:
                return "`slack_penalty` or `backend` (a setting of the filter)"
        for store, name, t, version, label in zip(
            self.stores,
            self.names,
            self.tensors,
            self.versions,
            self.labels,
            strict=True,
        ):
            if store.get(name) is not t or t._version != version:
                return label
        for t, value, label in zip(
            self.parameters, self.values, self.parameter_labels, strict=True
        ):
            if not torch.equal(t, value):
                return label
        return None  # changed back between the two reads: nothing to refuse


def _dotted(prefix: str, name: str) -> str:
    """A tensor's or submodule's full name in backticks (``prefix.name``)."""
    return f"`{prefix}.{name}`" if prefix else f"`{name}`"


def _settings(filt) -> tuple:
    """The filter's settings an exported library bakes in (not tensors)."""
    return (getattr(filt, "backend", None), float(filt.slack_penalty))


def _answer(out, stats, filt, info: bool, rerun):
    """What an exported call returns from the library's outputs: a flagged
    call redone by ``rerun()`` (the eager step, which raises the precise
    error), else ``u`` or ``(u, FilterInfo)``, warning about what ``stats``
    counts."""
    counts = stats.tolist()  # one call: cheaper than indexing the tensor
    code = int(counts[0])
    if code & _RERUN:
        with torch.no_grad():
            u, full = rerun()
        return (u, full) if info else u
    if not info:
        if code & _REPORT:
            n_infeasible, n_uncertified, n_repaired = counts[1:4]
            filt.warn_about(n_infeasible > 0, n_uncertified > 0, False, n_repaired > 0)
        return out[0]
    row_names = getattr(filt.constraint_modules[0], "row_names", None)
    full = step_info(_unflatten(out[0], out[1:], row_names), "exported")
    if code & _REPORT:
        filt.report(full)
    return out[0], full


def fingerprint(filt, owner: nn.Module | None = None, live: tuple = ()) -> str:
    """SHA-256 of what an exported step bakes in: torch's and torchcbf's
    versions, ``filt``'s backend and slack penalty, and the classes and every
    parameter and buffer (name, dtype, shape, values) of ``owner`` (the
    exported module: ``filt`` itself, or the controller holding it); of the
    ``live`` ones (read at every call) the name, dtype and shape only.
    Tensors that are neither (e.g. captured by a barrier's closure, or a
    nominal's plain attributes) are not covered."""
    owner = filt if owner is None else owner
    digest = hashlib.sha256()
    parts = [
        torch.__version__,
        torchcbf_version,
        filt.backend,
        repr(float(filt.slack_penalty)),
        *(type(m).__qualname__ for m in owner.modules()),
    ]
    # the functions the modules hold (a nominal, a barrier's h): their code,
    # constants and scalar defaults and closures, so that another function
    # (other gains in a PD law) is another controller
    for m in owner.modules():
        for value in vars(m).values():
            parts.extend(_function_parts(value))
    for part in parts:
        digest.update(part.encode() + b"\0")
    named = [*owner.named_parameters(), *owner.named_buffers()]
    for name, t in sorted(named, key=lambda item: item[0]):
        shape = tuple(t.shape)
        t = t.detach().cpu().contiguous().reshape(-1)
        digest.update(f"{name}:{t.dtype}:{shape}".encode() + b"\0")
        if name in live:
            continue
        digest.update(t.view(torch.uint8).numpy().tobytes() if t.numel() else b"")
    return digest.hexdigest()


_SCALARS = (bool, int, float, str, type(None))


def _function_parts(fn, depth: int = 3) -> list[str]:
    """What identifies a Python function for :func:`fingerprint`: its name,
    bytecode, constants (nested code objects by their own bytecode, not their
    address), scalar defaults and scalar closure values; a bound method's
    function and its owner's class; a ``functools.partial``'s function and
    scalar arguments. Empty for anything else (modules are hashed by their
    tensors)."""
    if depth == 0 or isinstance(fn, nn.Module):
        return []
    if isinstance(fn, functools.partial):
        args = [
            repr(a)
            for a in (*fn.args, *fn.keywords.values())
            if isinstance(a, _SCALARS)
        ]
        return ["partial", *args, *_function_parts(fn.func, depth - 1)]
    if isinstance(fn, types.MethodType):
        return [type(fn.__self__).__qualname__, *_function_parts(fn.__func__, depth)]
    if not isinstance(fn, types.FunctionType):
        return []
    cells = [c.cell_contents for c in fn.__closure__ or () if _filled(c)]
    return [
        fn.__qualname__,
        *_code_parts(fn.__code__),
        repr([d for d in fn.__defaults__ or () if isinstance(d, _SCALARS)]),
        repr([c for c in cells if isinstance(c, _SCALARS)]),
        *(p for c in cells for p in _function_parts(c, depth - 1)),
    ]


def _code_parts(code: types.CodeType) -> list[str]:
    consts = [c for c in code.co_consts if not isinstance(c, types.CodeType)]
    nested = [
        p
        for c in code.co_consts
        if isinstance(c, types.CodeType)
        for p in _code_parts(c)
    ]
    return [code.co_code.hex(), repr(consts), *nested]


def _filled(cell) -> bool:
    try:
        _ = cell.cell_contents
    except ValueError:  # an empty cell (a name bound later)
        return False
    return True


def _require_float64_cpu(value, name: str, who: str) -> None:
    if value.dtype != torch.float64 or value.device.type != "cpu":
        raise TypeError(
            f"{who} takes float64 CPU `{name}`, got {value.dtype} on {value.device}"
        )


def _warn_captured(meta: dict, path: str) -> None:
    """Warn that a loaded library cannot watch the tensors that functions
    captured: they are not the filter's, so nothing ties them to the objects
    of this process (an export holds and watches them)."""
    names = [n for n in meta.get("torchcbf_captured", "").split(";") if n]
    if names:
        warnings.warn(
            f"the package {path!r} bakes in {len(names)} tensor(s) that functions "
            f"captured ({', '.join(names)}); a loaded library cannot see them "
            f"change: export again after modifying one",
            UserWarning,
            stacklevel=3,
        )


def _shape_text(shape, dynamic: bool = False) -> str:
    """``"4,7"``; with a dynamic batch ``"*,7"``."""
    dims = ["*" if dynamic and k == 0 else str(int(d)) for k, d in enumerate(shape)]
    return ",".join(dims)


def _parse_shape(text: str) -> tuple:
    return tuple(None if d == "*" else int(d) for d in text.split(",") if d)


def _chunk_of(meta: dict, chunk: int | None) -> int | None:
    """The chunk a dynamic library runs in: ``chunk`` if given, else from this
    machine's cache and the library's largest intermediate per element."""
    if chunk is not None:
        return chunk
    per_element = int(meta.get("torchcbf_bytes_per_element", "0"))
    return chunk_for_cache(per_element, cache_bytes()[0])


def _check_chunk(chunk) -> None:
    if chunk is not None and (
        isinstance(chunk, bool) or not isinstance(chunk, int) or chunk < 1
    ):
        raise ConfigurationError(f"expected `chunk` a positive int, got {chunk!r}")


def _load_package(package_path, writer: str):
    """``(runner, metadata, path)`` of a ``.pt2`` package written by torchcbf
    (``writer`` names the call that writes one, for the error)."""
    path = Path(package_path)
    if not path.is_file():
        raise ConfigurationError(
            f"`package_path` {str(path)!r} is not a file; export with "
            f"package_path= first"
        )
    if _calls_active_set(path) and native.load() is None:
        raise ConfigurationError(
            f"`package_path` {str(path)!r} calls torchcbf's compiled active-set "
            f"loop, which is unavailable here ({native.status()}); export "
            f"again on this machine"
        )
    runner = torch._inductor.aoti_load_package(str(path))
    meta = runner.get_metadata()
    if "torchcbf_fingerprint" not in meta:
        raise ConfigurationError(
            f"`package_path` {str(path)!r} is not a package written by {writer}"
        )
    return runner, meta, str(path)


class ExportedFilter:
    """A :class:`~torchcbf.SafetyFilter` step compiled ahead of time for one
    shape of ``x`` and ``u_nom`` (float64, CPU). Built by
    :meth:`SafetyFilter.export <torchcbf.SafetyFilter.export>`.

    ``exported(x, u_nom)`` returns ``(u, FilterInfo)`` equal to the filter's
    no-grad step (tested to 1e-10), or ``u`` alone when exported with
    ``info=False``. It keeps no graph: for gradients call the
    filter. Inputs of another shape, dtype or device raise; so does a call
    after a parameter or buffer of the filter was modified in place or
    replaced (export again).

    Attributes:
        filter: the filter it was exported from (its eager step handles
            flagged calls).
        x_shape, u_shape: the shapes it takes.
        chunk: the batch its library was built for, when it runs chunks; for
            a library exported with ``dynamic_batch=True`` (``x_shape[0]`` is
            ``None``: any batch) the chunk a batch runs in.
        info: whether a call returns ``(u, FilterInfo)`` or ``u`` alone.
        package_path: the ``.pt2`` package, when one was kept (reload it with
            :meth:`load`).
        buffers: where the library keeps its intermediate buffers
            (:func:`buffer_placement`): ``"stack"`` for a library of one state
            whose graph makes no external call, else ``"pools"`` or
            ``"heap"``.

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
        >>> u_nom = torch.tensor([[2.0], [2.0]], dtype=torch.float64)
        >>> exported = filt.export(x, u_nom)  # doctest: +SKIP
        >>> exported(x, u_nom)[0].tolist()  # doctest: +SKIP
        [[-2.0], [2.0]]
    """

    def __init__(
        self,
        filt,
        x_shape,
        u_shape,
        runner,
        package_path=None,
        chunk=None,
        info=True,
        buffers="unknown",
        captured=None,
    ) -> None:
        self.filter = filt
        self.buffers = buffers
        self.info = bool(info)
        self.x_shape = tuple(x_shape)
        self.u_shape = tuple(u_shape)
        self.dynamic = self.x_shape[0] is None
        self.chunk = None if chunk is None or chunk == self.x_shape[0] else int(chunk)
        self.package_path = package_path
        self._min_batch = DYNAMIC_MIN_BATCH if self.dynamic else 1
        self._run = runner.loader.run
        self._snapshot = _Snapshot(filt, captured=captured)
        self._signature = _signature((self.x_shape, self.u_shape))

    @classmethod
    def load(cls, package_path, filt) -> ExportedFilter:
        """Load a step exported with ``package_path`` (no compiling), for
        ``filt``: the filter it was exported from or an identical one.

        Args:
            package_path: the ``.pt2`` package written by
                :meth:`SafetyFilter.export <torchcbf.SafetyFilter.export>`.
            filt: the :class:`~torchcbf.SafetyFilter` to hand flagged calls to.

        Raises:
            ConfigurationError: the file is not such a package, or ``filt``
                differs from the exported filter (:func:`fingerprint`: classes,
                backend, slack penalty, parameters and buffers) or torch's
                version does.
        """
        runner, meta, path = _load_package(package_path, "SafetyFilter.export()")
        if "torchcbf_x_shape" not in meta:
            raise ConfigurationError(
                f"`package_path` {path!r} holds an exported controller, not a "
                f"filter; load it with ExportedController.load"
            )
        if meta["torchcbf_fingerprint"] != fingerprint(filt):
            raise ConfigurationError(
                "`filt` differs from the filter this package was exported from "
                "(its classes, backend, slack penalty, parameters or buffers, or "
                "torch's version); export it again"
            )

        _warn_captured(meta, path)
        x_shape = _parse_shape(meta["torchcbf_x_shape"])
        if x_shape[0] is None:
            chunk = _chunk_of(meta, None)
        else:
            chunk = int(meta.get("torchcbf_chunk", "0")) or None
        return cls(
            filt,
            x_shape,
            _parse_shape(meta["torchcbf_u_shape"]),
            runner,
            path,
            chunk,
            meta.get("torchcbf_info", "1") == "1",
            buffer_placement(path),
        )

    def _check_inputs(self, x, u_nom) -> None:
        batch = x.shape[0] if isinstance(x, torch.Tensor) and x.dim() else 0
        for value, name, shape in (
            (x, "x", self.x_shape),
            (u_nom, "u_nom", self.u_shape),
        ):
            check_tensor(value, name)
            _check_shape(value, name, shape, batch, "this exported filter")
            _require_float64_cpu(value, name, "this exported filter")
            if value.requires_grad and torch.is_grad_enabled():
                raise ConfigurationError(
                    f"`{name}` requires grad, but an exported filter keeps no "
                    f"graph; call the filter for gradients"
                )

    def __call__(self, x: torch.Tensor, u_nom: torch.Tensor):
        """Filter ``u_nom`` at ``x``: ``(u, FilterInfo)`` as
        :meth:`SafetyFilter.forward <torchcbf.SafetyFilter.forward>`, or ``u``
        alone (``info=False``).

        Raises:
            ShapeError, TypeError: ``x`` or ``u_nom`` of another shape, dtype
                or device than exported for.
            ConfigurationError: gradients asked for, or the filter changed
                since the export.
            NonFiniteError: (from the filter) NaN/inf in ``x`` or ``u_nom``.
        """
        args = [x, u_nom]
        if not _lean_ok(args, self._signature, self.dynamic):
            self._check_inputs(x, u_nom)  # raises, naming the argument
            x, u_nom = x.contiguous(), u_nom.contiguous()
            args = [x, u_nom]
        stale = self._snapshot.stale()
        if stale is not None:
            raise ConfigurationError(
                f"the filter's tensor {stale} was modified or replaced after "
                f"export(); call export() again"
            )
        out, stats = run_in_chunks(self._run, args, self.chunk, self._min_batch)
        return _answer(
            out,
            stats,
            self.filter,
            self.info,
            lambda: self.filter.eager_forward(x, u_nom),
        )


def _chunkable(filt, x, u_nom, chunk: int) -> bool:
    """Whether the eager step on the first ``chunk`` elements gives ``chunk``
    commands (not so when a per-element tensor broadcasts against them)."""
    try:
        with torch.no_grad(), warnings.catch_warnings():
            warnings.simplefilter("ignore", InfeasibleQPWarning)
            u, _ = filt.eager_forward(x[:chunk], u_nom[:chunk])
    except (RuntimeError, ValueError):
        return False
    return tuple(u.shape) == (chunk, u_nom.shape[-1])


def export_filter(
    filt,
    x,
    u_nom,
    *,
    chunk=None,
    info=True,
    package_path=None,
    inductor_configs=None,
    dynamic_batch=False,
):
    """Export and AOT-compile ``filt``'s no-grad step at the shapes of ``x``
    and ``u_nom``; see :meth:`SafetyFilter.export <torchcbf.SafetyFilter.export>`."""
    if not filt.step_compilable():
        raise ConfigurationError(
            "export() needs a filter of one constraint method with rows "
            "(e.g. GPPHOCBF, HOCBF), the 'exact' or 'auto' backend and a finite "
            "`slack_penalty`"
        )
    for value, name in ((x, "x"), (u_nom, "u_nom")):
        check_tensor(value, name)
        _require_float64_cpu(value, name, "export()")
        if value.dim() < 2:
            raise ShapeError(
                f"expected `{name}` of shape (B, ...) with a batch dimension, got "
                f"{tuple(value.shape)}"
            )
    x = x.detach().contiguous()
    u_nom = u_nom.detach().contiguous()
    full_x, full_u = x.shape, u_nom.shape
    _check_chunk(chunk)
    if chunk is not None and not dynamic_batch:
        B = x.shape[0]
        if B % chunk:
            raise ConfigurationError(
                f"expected `chunk` to divide the batch {B}, got {chunk}"
            )
        if chunk < B and not _chunkable(filt, x, u_nom, chunk):
            raise ConfigurationError(
                f"the filter's step at a batch of `chunk` = {chunk} does not give "
                f"{chunk} commands: it holds per-element tensors (of batch {B}, "
                f"e.g. one η̄ per environment), so it cannot be chunked"
            )
    c = filt.constraint_modules[0]
    with torch.no_grad(), warnings.catch_warnings():
        warnings.simplefilter("ignore", InfeasibleQPWarning)  # only an example
        filt.eager_forward(x, u_nom)  # checks the example, validates the method
        applies = c.hot_path_applies(x)
    if not applies:
        raise ConfigurationError(
            f"the rows of {type(c).__name__} at `x` need a graph or validation; "
            f"export() needs its no-grad step"
        )
    if chunk is not None and not dynamic_batch:  # the library is built for one chunk
        x, u_nom = x[:chunk].contiguous(), u_nom[:chunk].contiguous()
    _, _, box = filt.bounds(u_nom.dtype, u_nom.shape[-1])
    metadata = {
        "torchcbf_fingerprint": fingerprint(filt),
        "torchcbf_x_shape": _shape_text(full_x, dynamic_batch),
        "torchcbf_u_shape": _shape_text(full_u, dynamic_batch),
        "torchcbf_chunk": str(0 if dynamic_batch else chunk or 0),
        "torchcbf_info": "1" if info else "0",
    }
    step = _Step(filt, box, bool(info))
    example = _example_batch([x, u_nom], dynamic_batch)
    runner, kept, buffers, captured = _aot_package(
        step, example, metadata, package_path, inductor_configs, dynamic_batch
    )
    if dynamic_batch:
        full_x, full_u = (None, *full_x[1:]), (None, *full_u[1:])
        chunk = _chunk_of(runner.get_metadata(), chunk)
    return ExportedFilter(
        filt, full_x, full_u, runner, kept, chunk, info, buffers, captured
    )


#: The largest static batch whose export writes concatenated results with
#: pointwise kernels rather than into views of one buffer: each view is a
#: tensor object made and freed on every call. The Panda controller's library
#: at B = 1 takes half the time so; at B = 256 it is a few per cent slower
#: (scripts/export_options_ab.py -> benchmarks/export_options_ab.json).
POINTWISE_CAT_MAX_BATCH = 64

#: Inductor's threshold for keeping a pointwise result in a buffer instead of
#: recomputing it inside each kernel that reads it (its CPU default: 50 ops).
#: At 50 a barrier's kinematics are recomputed in every consumer (the Panda
#: controller's library at B = 256 evaluated each joint's sine 16 times); at
#: 20 the Panda controller's library at B = 256 and the Panda filter's step
#: at B = 1024 are a tenth to a third faster, B = 1 the same
#: (scripts/export_options_ab.py -> benchmarks/export_options_ab.json). In a
#: probe the cell's rows alone were unchanged at 20 and 2.3 times slower at 10.
#: Not set for a graph with a ``while_loop`` (the many-row QP's torch loop,
#: where its compiled loop is unavailable): there a probe gave the cell's step
#: at B = 1024 10 % at two threads and 3 % at one, not in the A/B script.
REALIZE_OPCOUNT = 20


#: AOTInductor's option that places a library's buffers on the stack.
STACK_ALLOCATION = "aot_inductor.allow_stack_allocation"

#: How many times torch's thread count inductor is told it has when it
#: decides how many outer loops of a kernel to split across threads (a
#: batched export). Inductor (torch 2.13) stops at the first depth with twice
#: as many iterations as threads, and counts a loop vectorised as one masked
#: step (3 coordinates, 7 joints) at its length: the cell's 3 × 3 transposes
#: over the batch ran as 3 iterations on 2 threads, the batch loop serial.
#: Told more threads, it splits down into the batch loop; its
#: ``min_chunk_size`` shrinks by the same factor, so a kernel too small to
#: split stays serial as before, and ``dynamic_threads`` keeps the library on
#: the caller's thread count at run time. The cell's step at B = 4096 and the
#: Panda controller's library at N = 256 (scripts/export_options_ab.py ->
#: benchmarks/export_options_ab.json).
PARALLEL_DEPTH_THREADS_FACTOR = 8


def _parallel_depth_configs() -> dict:
    """Inductor options of :data:`PARALLEL_DEPTH_THREADS_FACTOR`."""
    from torch._inductor import config  # imported at export time only

    factor = PARALLEL_DEPTH_THREADS_FACTOR
    return {
        "cpp.threads": factor * torch.get_num_threads(),
        "cpp.dynamic_threads": True,
        "cpp.min_chunk_size": max(1, config.cpp.min_chunk_size // factor),
    }


def _default_configs(
    program: torch.export.ExportedProgram, batch: int | None, stack: bool = True
) -> dict:
    """Inductor options of an export unless the caller's say otherwise
    (``batch``: the static batch, ``None`` for a dynamic one).

    Memory planning: the library's buffers come from a few pools made per call
    instead of one allocation each (the Panda controller at B = 1: 129
    allocations down to 3). Not for a graph with subgraphs, a ``torch.cond``
    (the many-row QP's relaxed problem) or a ``while_loop`` (its torch loop,
    where the compiled one is unavailable, :mod:`torchcbf.qp.native`):
    inductor's C++ code for them then does not compile (torch 2.13).
    Pointwise concatenation up to :data:`POINTWISE_CAT_MAX_BATCH`.

    One state (``batch == 1``, a control loop's call; ``stack``): one thread,
    since forking two threads for a kernel of one state costs more than the
    kernel, and the buffers on the stack, no allocation per call at all.
    Inductor takes the stack only for a graph without an external (BLAS,
    LAPACK) call, and not together with memory planning; :func:`_aot_package`
    then compiles again with ``stack=False``. The stack is not asked for a
    graph that calls the many-row QP's compiled loop (an external call) or
    has its traced torch loop (a ``while_loop``, whose LAPACK and batched
    products keep the step off it anyway). Pointwise concatenation stays at one state: without it the
    Panda controller's library is a tenth faster, but the Panda filter's step
    and a toy controller (the slow tests of the placement) lose the stack.
    Pointwise results of more than :data:`REALIZE_OPCOUNT` ops are kept in
    buffers (a graph without a ``while_loop``). A batched graph's kernels are
    split across threads deeper (:data:`PARALLEL_DEPTH_THREADS_FACTOR`).
    All measured in benchmarks/export_options_ab.json. A library asked on the
    stack is compiled in a child process (:func:`_compile`)."""
    targets = {node.target for node in program.graph.nodes}
    has_loop = torch.ops.higher_order.while_loop in targets
    subgraphs = has_loop or torch.ops.higher_order.cond in targets
    # the many-row QP's compiled loop is an external call: never on the stack
    external = has_loop or any(native.is_op(t) for t in targets)
    if batch == 1 and stack and not external:
        configs = {"memory_planning": False, STACK_ALLOCATION: True}
    else:
        configs = {"memory_planning": not subgraphs}
    if not has_loop:
        configs["realize_opcount_threshold"] = REALIZE_OPCOUNT
    if batch == 1:
        configs["cpp.threads"] = 1
    else:
        configs.update(_parallel_depth_configs())
    if batch is not None and batch <= POINTWISE_CAT_MAX_BATCH:
        configs["force_pointwise_cat"] = True
    return configs


def _calls_active_set(package_path) -> bool:
    """Whether the library calls the many-row QP's compiled loop (named in
    its external calls' list), which must then be loaded to run it."""
    with zipfile.ZipFile(package_path) as archive:
        for name in archive.namelist():
            if name.endswith(".json") and native.OP_NAME.encode() in archive.read(name):
                return True
    return False


def buffer_placement(package_path) -> str:
    """Where the library of a ``.pt2`` package keeps its intermediate
    buffers: ``"stack"`` (nothing allocated per call), ``"pools"`` (memory
    planning: a few allocations per call), ``"heap"`` (one allocation per
    buffer) or ``"unknown"`` (no generated C++ in the package), read from
    its generated C++."""
    with zipfile.ZipFile(package_path) as archive:
        names = [n for n in archive.namelist() if n.endswith(".wrapper.cpp")]
        if not names:
            return "unknown"
        code = archive.read(names[0]).decode(errors="replace")
    if "ArrayRefTensor<" in code:
        return "stack"
    return "pools" if "_alloc_from_pool" in code else "heap"


def _aot_package(
    step, args, metadata, package_path, inductor_configs, dynamic_batch=False
):
    """``torch.export`` of ``step`` at ``args`` and AOTInductor: ``(runner,
    kept path or None, buffer placement)`` (:func:`buffer_placement`).
    ``dynamic_batch``: dimension 0 of every input is one symbolic batch (from
    :data:`DYNAMIC_MIN_BATCH` on); the metadata then records the largest
    intermediate per element, which sets the chunk."""
    native.load()  # before tracing: the many-row QP's loop is this op
    dynamic_shapes = None
    if dynamic_batch:
        batch = torch.export.Dim("batch", min=DYNAMIC_MIN_BATCH)
        dynamic_shapes = (tuple({0: batch} for _ in args),)  # forward(*args)
    with torch.no_grad(), tracing_autograd(), warnings.catch_warnings():
        # torch's own deprecation notices from inside export / AOTInductor
        warnings.filterwarnings(
            "ignore", message=".*LeafSpec.*", category=FutureWarning
        )
        warnings.filterwarnings(
            "ignore", message=".*torch.jit.*deprecated.*", category=DeprecationWarning
        )
        # dynamo's notice about functional_call swapping in the live tensors
        warnings.filterwarnings("ignore", message=".*side effects happened.*")
        try:
            program = torch.export.export(
                step, tuple(args), dynamic_shapes=dynamic_shapes, strict=True
            )
        except KeyError as e:
            # torch.export met a parameter or buffer outside the module tree
            if not _raised_in(e, "_replace_param_buffer_names"):
                raise  # a KeyError of the traced code itself
            raise ConfigurationError(
                f"export() met a parameter or buffer ({e.args[0]!r}) of an "
                f"nn.Module that a function reads but that is not part of the "
                f"filter or controller; pass the module itself (e.g. "
                f"tc.Barrier(net), tc.Controller(policy, filt)) or a function "
                f"whose closure or globals name it"
            ) from e
        except torch._dynamo.exc.UserError as e:
            if not dynamic_batch:
                raise
            reason = str(e).strip().splitlines()
            raise ConfigurationError(
                "the step cannot take a dynamic batch (it depends on the batch "
                "size, e.g. a per-element parameter or a branch on the size): "
                + " ".join(reason[:2])
                + "; export with dynamic_batch=False for one batch size"
            ) from e
        if dynamic_batch:
            metadata = {
                **metadata,
                "torchcbf_bytes_per_element": str(largest_intermediate_bytes(program)),
            }
        captured = captured_tensors(program, step)
        metadata = {**metadata, "torchcbf_captured": ";".join(captured)}
        static_batch = None if dynamic_batch else int(args[0].shape[0])
        configs = {
            **_default_configs(program, static_batch),
            **(inductor_configs or {}),
        }
        configs["aot_inductor.metadata"] = {
            **configs.get("aot_inductor.metadata", {}),
            **metadata,
        }
        with contextlib.ExitStack() as scratch:
            if package_path is None:  # none kept: built in a temporary directory
                tmp = scratch.enter_context(tempfile.TemporaryDirectory())
                target = Path(tmp) / "step.pt2"
            else:
                target = Path(package_path)
            chosen = STACK_ALLOCATION not in (inductor_configs or {})
            try:
                path = _compile(program, target, configs)
                buffers = buffer_placement(path)
                # an external call kept the buffers on the heap: pools instead
                # (unless the caller asked for the stack themselves)
                again = bool(configs.get(STACK_ALLOCATION)) and chosen
                again = again and buffers == "heap"
            except _ChildCompileError as e:
                warnings.warn(
                    f"{e}; the library is compiled here with pooled buffers "
                    f"instead (`buffers` says so)",
                    FallbackWarning,
                    stacklevel=4,
                )
                again = True  # even where the caller asked for the stack
            if again:
                configs = {
                    **_default_configs(program, static_batch, stack=False),
                    **(inductor_configs or {}),
                    STACK_ALLOCATION: False,
                    "aot_inductor.metadata": configs["aot_inductor.metadata"],
                }
                path = _compile(program, target, configs)
                buffers = buffer_placement(path)
            runner = torch._inductor.aoti_load_package(path)
    kept = None if package_path is None else str(Path(package_path))
    return runner, kept, buffers, captured


# Compiles a saved program into a package: argv = program, configs (JSON),
# package. Run by a fresh interpreter (see _compile).
_CHILD_COMPILE = (
    "import json, sys, torch; "
    "program = torch.export.load(sys.argv[1]); "
    "configs = json.load(open(sys.argv[2])); "
    "torch._inductor.aoti_compile_and_package("
    "program, package_path=sys.argv[3], inductor_configs=configs)"
)


def _compile(program, target: Path, configs: dict) -> str:
    """AOTInductor's package of ``program`` at ``target``; a library whose
    buffers are asked on the stack is compiled by a fresh interpreter.

    Why: torch 2.13 fixes its CPU wrapper code generator at a process's first
    compile (``init_backend_registration``), from that compile's stack
    option. The stack's generator then also writes every later library of
    the process, and one with an external call (a ``cumsum``, a BLAS
    product) segfaults when run; without it, no library gets the stack. A
    child process keeps this one's generator to itself (a few seconds more).
    """
    if not configs.get(STACK_ALLOCATION):
        return torch._inductor.aoti_compile_and_package(
            program, package_path=str(target), inductor_configs=configs
        )
    with tempfile.TemporaryDirectory() as tmp:
        saved, options = Path(tmp) / "program.pt2", Path(tmp) / "configs.json"
        torch.export.save(program, saved)
        options.write_text(json.dumps(configs))
        done = subprocess.run(
            [sys.executable, "-c", _CHILD_COMPILE, saved, options, target],
            capture_output=True,
            text=True,
        )
    if done.returncode != 0:
        last = (done.stderr.strip().splitlines() or ["no message"])[-1]
        raise _ChildCompileError(
            f"compiling the one-state library in a child process failed ({last})"
        )
    return str(target)


class _ChildCompileError(RuntimeError):
    """The child process of :func:`_compile` failed (the caller compiles
    here without the stack, and warns)."""


def _raised_in(error: BaseException, function: str) -> bool:
    """Whether ``error`` was raised inside a function of that name."""
    tb = error.__traceback__
    while tb is not None and tb.tb_next is not None:
        tb = tb.tb_next
    return tb is not None and tb.tb_frame.f_code.co_name == function


def captured_tensors(program, step: nn.Module) -> dict:
    """``{name: tensor}``: the tensors the library bakes in that are neither
    a parameter nor a buffer, i.e. those a function captured (``lambda x:
    wall - x[..., 0]`` with a tensor ``wall``), the step's own box and
    torchcbf's own constants (``library_tensor``) left out.
    They are the very objects the functions read, so their versions say
    whether one was modified in place after the export."""
    own = {id(t) for t in torch.utils._pytree.tree_leaves(step.call.box)}
    return {
        name: t
        for name, t in program.constants.items()
        if isinstance(t, torch.Tensor) and id(t) not in own and not is_library_tensor(t)
    }


def _example_batch(args: list, dynamic_batch: bool) -> list:
    """The example inputs an export traces: for a dynamic batch, every input
    of one batch, a batch of one tiled to :data:`DYNAMIC_MIN_BATCH`."""
    if not dynamic_batch:
        return args
    B = args[0].shape[0]
    for k, a in enumerate(args):
        if a.dim() < 1 or a.shape[0] != B:
            name = "x" if k == 0 else f"inputs[{k - 1}]"
            raise ShapeError(
                f"dynamic_batch=True takes every input with the batch of `x` "
                f"({B}) first, got `{name}` of shape {tuple(a.shape)}"
            )
    if B >= DYNAMIC_MIN_BATCH:
        return args
    return [a.expand(DYNAMIC_MIN_BATCH, *a.shape[1:]).contiguous() for a in args]


def _live_stores(module: nn.Module, names: tuple) -> list:
    """``(store, key)`` of each named parameter or buffer of ``module`` (the
    dict that holds it, so that a replaced tensor is found too)."""
    pairs = []
    for name in names:
        prefix, _, key = name.rpartition(".")
        try:
            mod = module.get_submodule(prefix)
        except AttributeError:
            mod = None
        store = None
        for candidate in () if mod is None else (mod._buffers, mod._parameters):
            if candidate.get(key) is not None:
                store = candidate
        if store is None:
            raise ConfigurationError(
                f"`live` names {name!r}, which is no parameter or buffer of the "
                f"controller; expected names as in named_buffers() or "
                f"named_parameters(), e.g. 'filter.constraint_modules.0.h.center'"
            )
        pairs.append((store, key))
    return pairs


def _extras_layout(eager_out) -> str:
    """How a controller's extras come back: ``"none"``, ``"tensor"`` or
    ``"tuple:K"`` (the library's last ``K`` outputs), from its eager output."""
    if len(eager_out) < 3:
        return "none"
    extras = eager_out[2]
    if isinstance(extras, torch.Tensor):
        return "tensor"
    if isinstance(extras, (tuple, list)) and all(
        isinstance(e, torch.Tensor) for e in extras
    ):
        return f"tuple:{len(extras)}"
    raise ConfigurationError(
        f"expected the controller's `extras` to return a tensor or a tuple of "
        f"tensors, got {type(extras).__name__}"
    )


class ExportedController:
    """A :class:`~torchcbf.Controller` compiled ahead of time as one library:
    the nominal, the shared kinematics pass, the GP mean and the filter, for
    one shape of each input (float64, CPU). Built by
    :meth:`Controller.export <torchcbf.Controller.export>`.

    ``exported(x, *inputs)`` returns ``u`` (built with ``info=False``) or
    ``(u, FilterInfo)``, equal to the controller's no-grad step. Inputs of
    another shape, dtype or device raise, and so does a call after a parameter
    or buffer of the controller changed; a call whose inputs or QP checks are
    not finite, or whose ε check fails, is redone by the controller's eager
    step, which raises the precise error. A controller with ``extras``
    returns them last; tensors exported as ``live`` are read at every call.

    Attributes:
        controller: the controller it was exported from.
        shapes: the shapes of ``(x, *inputs)`` it takes; ``None`` for the
            batch of a library exported with ``dynamic_batch=True``, which
            takes any batch (every input with the batch of ``x``).
        chunk: the chunk a dynamic library runs a batch in (``None``: one
            call; default from the cache, see :mod:`torchcbf.fastpath.batching`).
        info: whether a call returns ``(u, FilterInfo)`` or ``u`` alone.
        live: the names of the controller's tensors read at every call.
        buffers: where the library keeps its intermediate buffers, as
            :attr:`ExportedFilter.buffers`.

    Example:
        >>> import torch
        >>> import torchcbf as tc
        >>> from torchcbf.systems import DoubleIntegrator
        >>> h = tc.Barrier(lambda x: 1.0 - x[..., 0], relative_degree=2)
        >>> filt = tc.SafetyFilter(
        ...     [tc.HOCBF(h, DoubleIntegrator(), alphas=(1.0, 2.0))], u_min=-5.0, u_max=5.0)
        >>> controller = tc.Controller(lambda x, p: 4.0 * (p - x[..., :1]), filt)
        >>> x, p = torch.tensor([[0.5, 1.0]], dtype=torch.float64), torch.ones(1, 1, dtype=torch.float64)
        >>> exported = controller.export(x, p)  # doctest: +SKIP
        >>> exported(x, p).tolist()  # doctest: +SKIP
        [[-2.0]]
    """

    def __init__(
        self,
        controller,
        shapes,
        runner,
        package_path=None,
        info=False,
        chunk=None,
        live=(),
        extras="none",
        buffers="unknown",
        captured=None,
    ):
        self.controller = controller
        self.buffers = buffers
        self.shapes = tuple(tuple(s) for s in shapes)
        self.info = bool(info)
        self.package_path = package_path
        self.dynamic = self.shapes[0][0] is None
        if chunk is not None and not self.dynamic:
            raise ConfigurationError(
                "`chunk` needs a library with a dynamic batch (dynamic_batch=True)"
            )
        _check_chunk(chunk)
        self.chunk = chunk
        self.live = tuple(live)
        self._live = _live_stores(controller, self.live)
        self._extras = extras  # "none", "tensor" or "tuple:K" (the library's last K)
        self._n_extras = 0 if extras == "none" else int(extras.partition(":")[2] or 1)
        self._min_batch = DYNAMIC_MIN_BATCH if self.dynamic else 1
        self._run = runner.loader.run
        self._snapshot = _Snapshot(controller, skip=self._live, captured=captured)
        live_shapes = [tuple(store[key].shape) for store, key in self._live]
        self._all_shapes = (*self.shapes, *live_shapes)
        self._signature = _signature(self._all_shapes)
        n_inputs = len(self.shapes) - 1
        self._names = (
            "x",
            *(f"inputs[{k}]" for k in range(n_inputs)),
            *(f"live `{name}`" for name in self.live),
        )

    @classmethod
    def load(cls, package_path, controller) -> ExportedController:
        """Load a controller exported with ``package_path`` (no compiling), for
        ``controller``: the one it was exported from or an identical one.

        Args:
            package_path: the ``.pt2`` package written by
                :meth:`Controller.export <torchcbf.Controller.export>`.
            controller: the :class:`~torchcbf.Controller` to hand flagged calls
                to.

        Raises:
            ConfigurationError: the file is not such a package, or
                ``controller`` differs from the exported one
                (:func:`fingerprint`: classes, backend, slack penalty,
                parameters and buffers; plain tensors a function captured are
                not covered, and a warning names them) or torch's version does.
        """
        runner, meta, path = _load_package(package_path, "Controller.export()")
        if "torchcbf_shapes" not in meta:
            raise ConfigurationError(
                f"`package_path` {path!r} holds an exported filter, not a "
                f"controller; load it with ExportedFilter.load"
            )
        live = tuple(n for n in meta.get("torchcbf_live", "").split(";") if n)
        if meta["torchcbf_fingerprint"] != fingerprint(
            controller.filter, controller, live
        ):
            raise ConfigurationError(
                f"`controller` differs from the one exported to {path!r} (its "
                f"classes, backend, slack penalty, parameters, buffers or torch's "
                f"version); export it again"
            )
        _warn_captured(meta, path)
        shapes = [_parse_shape(text) for text in meta["torchcbf_shapes"].split(";")]
        info = meta["torchcbf_info"] == "1"
        chunk = _chunk_of(meta, None) if shapes[0][0] is None else None
        live = tuple(n for n in meta.get("torchcbf_live", "").split(";") if n)
        extras = meta.get("torchcbf_extras", "none")
        return cls(
            controller,
            shapes,
            runner,
            path,
            info,
            chunk,
            live,
            extras,
            buffer_placement(path),
        )

    def _checked(self, args, n_given: int) -> list:
        """``args`` (the ``n_given`` the caller passed, then the live
        tensors' values) checked (raises, naming the argument), contiguous."""
        if n_given != len(self.shapes):
            raise TypeError(
                f"this exported controller takes {len(self.shapes)} tensors "
                f"(x and {len(self.shapes) - 1} inputs), got {n_given}"
            )
        batch = args[0].shape[0] if args[0].dim() else 0
        for value, shape, name in zip(args, self._all_shapes, self._names, strict=True):
            check_tensor(value, name)
            _check_shape(value, name, shape, batch, "this exported controller")
            _require_float64_cpu(value, name, "this exported controller")
            if value.requires_grad and torch.is_grad_enabled():
                raise ConfigurationError(
                    f"`{name}` requires grad, but an exported controller keeps no "
                    f"graph; call the controller for gradients"
                )
        return [a if a.is_contiguous() else a.contiguous() for a in args]

    def __call__(self, x: torch.Tensor, *inputs: torch.Tensor):
        """The command (``info=False``) or ``(u, FilterInfo)`` at ``x``; with
        the controller's ``extras``, those last.

        The lean path of a control loop: inputs of the exported type, shape,
        dtype and device, contiguous, pass one comparison; the stale-parameter
        check reads every parameter's version; the library's checks (non-finite
        inputs or QP checks, the ε check) come back as one flag.

        Raises:
            ShapeError, TypeError: an input of another shape, dtype, device
                or count than exported for.
            ConfigurationError: gradients asked for, or the controller changed
                since the export.
            NonFiniteError: (from the controller) NaN/inf in an input.
        """
        live = [store.get(key) for store, key in self._live]
        args = [x, *inputs, *(t if t is None else t.detach() for t in live)]
        if not _lean_ok(args, self._signature, self.dynamic):
            args = self._checked(args, 1 + len(inputs))
        stale = self._snapshot.stale()
        if stale is not None:
            raise ConfigurationError(
                f"the controller's tensor {stale} was modified or replaced "
                f"after export(); call export() again"
            )
        out, stats = run_in_chunks(self._run, args, self.chunk, self._min_batch)
        if not self._n_extras and not self.info and not stats.tolist()[0]:
            return out[0]  # nothing flagged, nothing to report: the command
        return self._answer(out, stats, args[: len(args) - len(live)])

    def _answer(self, out, stats, given):
        """:func:`_answer` of the library's outputs, the extras after it (the
        eager step's, when the call was redone)."""
        ctrl = self.controller
        k = len(out) - self._n_extras
        extras = list(out[k:])

        def rerun():
            # a live tensor (e.g. an obstacle moved at reset) is the library's
            # input: NaN/inf there is named, as NaN in x is
            for (store, key), name in zip(self._live, self.live, strict=True):
                check_finite(store[key], f"live `{name}`")
            u, info, *rest = ctrl.eager_forward(*given)
            extras[:] = _as_tuple(rest[0]) if rest else []
            return u, info

        answer = _answer(out[:k], stats, ctrl.filter, self.info, rerun)
        if not self._n_extras:
            return answer
        extras = extras[0] if self._extras == "tensor" else tuple(extras)
        return (*answer, extras) if self.info else (answer, extras)


def _reusable(controller, args, package_path, info, live):
    """The controller kept at ``package_path`` if it was exported from
    ``controller`` for the shapes of ``args`` (static batch), ``info`` and
    ``live``; else ``None``."""
    if not Path(package_path).is_file():
        return None
    try:
        kept = ExportedController.load(package_path, controller)
    except (ConfigurationError, RuntimeError):  # another controller, a bad file
        return None
    shapes = tuple(tuple(a.shape) for a in args)
    same = (kept.shapes, kept.info, kept.live) == (shapes, bool(info), tuple(live))
    return kept if same else None


def export_controller(
    controller,
    x,
    inputs,
    *,
    info=False,
    package_path=None,
    inductor_configs=None,
    dynamic_batch=False,
    chunk=None,
    live=(),
    reuse=False,
) -> ExportedController:
    """Export and AOT-compile ``controller``'s no-grad step at the shapes of
    ``x`` and ``inputs``; see :meth:`Controller.export
    <torchcbf.Controller.export>`."""
    if reuse:
        if package_path is None:
            raise ConfigurationError("`reuse=True` needs a `package_path`")
        kept = _reusable(controller, (x, *inputs), package_path, info, live)
        if kept is not None:
            return kept
    filt = controller.filter
    if not filt.step_compilable():
        raise ConfigurationError(
            "export() needs a filter of one constraint method with rows "
            "(e.g. GPPHOCBF, HOCBF), the 'exact' or 'auto' backend and a finite "
            "`slack_penalty`"
        )
    args = []
    for k, value in enumerate((x, *inputs)):
        name = "x" if k == 0 else f"inputs[{k - 1}]"
        check_tensor(value, name)
        _require_float64_cpu(value, name, "export()")
        args.append(value.detach().contiguous())
    if args[0].dim() < 2:
        raise ShapeError(
            f"expected `x` of shape (B, n) with a batch dimension, got "
            f"{tuple(args[0].shape)}"
        )
    live = tuple(live)
    stores = _live_stores(controller, live)
    if live and dynamic_batch:
        raise ConfigurationError(
            "`live` tensors need a static batch (dynamic_batch=False)"
        )
    c = filt.constraint_modules[0]
    with torch.no_grad(), warnings.catch_warnings():
        warnings.simplefilter("ignore", InfeasibleQPWarning)  # only an example
        eager = controller.eager_forward(*args)  # checks, validates the method
        applies = c.hot_path_applies(args[0])
    u, extras = eager[0], _extras_layout(eager)
    if not applies:
        raise ConfigurationError(
            f"the rows of {type(c).__name__} at `x` need a graph or validation; "
            f"export() needs its no-grad step"
        )
    _check_chunk(chunk)
    if chunk is not None and not dynamic_batch:
        raise ConfigurationError(
            "`chunk` needs dynamic_batch=True for a controller (one library for "
            "every batch, run chunk by chunk)"
        )
    _, _, box = filt.bounds(u.dtype, u.shape[-1])
    metadata = {
        "torchcbf_fingerprint": fingerprint(filt, controller, live),
        "torchcbf_shapes": ";".join(_shape_text(a.shape, dynamic_batch) for a in args),
        "torchcbf_info": "1" if info else "0",
        "torchcbf_live": ";".join(live),
        "torchcbf_extras": extras,
    }
    step = _Step(controller, box, bool(info), live)
    values = [store[key].detach().contiguous() for store, key in stores]
    example = _example_batch(args, dynamic_batch) + values
    runner, kept, buffers, captured = _aot_package(
        step, example, metadata, package_path, inductor_configs, dynamic_batch
    )
    shapes = [(None, *a.shape[1:]) if dynamic_batch else a.shape for a in args]
    if dynamic_batch:
        chunk = _chunk_of(runner.get_metadata(), chunk)
    return ExportedController(
        controller, shapes, runner, kept, info, chunk, live, extras, buffers, captured
    )
