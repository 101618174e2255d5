"""How torchcbf calls ``torch.compile`` (:func:`compile_fn`) and the
safety filter's step compiled as one graph (:class:`CompiledStep`)."""

from __future__ import annotations

import contextlib
import functools
import math

import torch

from torchcbf.errors import FallbackWarning, warn_caller
from torchcbf.info import step_info
from torchcbf.qp import native
from torchcbf.systems.protocols import shared_terms

__all__ = ["CompiledStep", "compile_fn", "tracing_autograd"]

GRAPH_MESSAGE = (
    "the compiled step was not taken because a gradient is needed (x, u_nom or a "
    "parameter the rows use requires grad); the eager step ran (info.path). Call "
    "under torch.no_grad() for the compiled step"
)


@contextlib.contextmanager
def tracing_autograd():
    """Let dynamo trace ``torch.autograd.grad`` into the graph (instead of a
    graph break): the autograd chain of a barrier without analytic terms then
    compiles and exports as one graph. Restores the previous setting."""
    # Imported here, not at module level: torch._dynamo takes seconds to import
    # and only the compile and export paths need it.
    import torch._dynamo

    cfg = torch._dynamo.config
    old = cfg.trace_autograd_ops
    cfg.trace_autograd_ops = True
    try:
        yield
    finally:
        cfg.trace_autograd_ops = old


def compile_fn(fn, options: dict):
    """``torch.compile(fn, **options)`` with torchcbf's defaults: ``fullgraph=True``
    and, unless a ``mode`` is given, inductor's C++ wrapper (``cpp_wrapper``),
    which calls the generated kernels from C++ instead of Python (about 1.5×
    faster at batch 1, the same on large batches; compiling takes longer).
    Pass ``options={"cpp_wrapper": False}`` for the Python wrapper.

    Each call runs with :func:`tracing_autograd` (about 4 µs), so that chains
    built by autograd trace into the graph."""
    opts = dict(options)
    opts.setdefault("fullgraph", True)
    if "mode" not in opts:
        inner = dict(opts.get("options") or {})
        inner.setdefault("cpp_wrapper", True)
        opts["options"] = inner
    import torch._dynamo  # here, not at module level: see tracing_autograd

    native.load()  # before tracing: the many-row QP's loop is this op
    compiled = torch.compile(fn, **opts)
    cfg = torch._dynamo.config

    @functools.wraps(fn)
    def run(*args, **kwargs):
        if cfg.trace_autograd_ops:
            return compiled(*args, **kwargs)
        with tracing_autograd():
            return compiled(*args, **kwargs)

    return run


class CompiledStep:
    """A filter's whole no-grad step, rows and the exact QP, compiled as one
    graph (:meth:`SafetyFilter.step <torchcbf.SafetyFilter.step>` through
    :func:`compile_fn`). Built by :meth:`SafetyFilter.compile
    <torchcbf.SafetyFilter.compile>` for a filter whose
    :meth:`~torchcbf.SafetyFilter.step_compilable` holds.

    Calling it returns ``(u, FilterInfo)``, or ``None`` where it does not
    apply (the filter's eager step then runs): a gradient is needed (a
    :class:`~torchcbf.errors.FallbackWarning` says so), the constraint still
    validates, the inputs are not float64 of matching shapes, or an input of
    the QP was not finite (the eager step then raises the precise error).

    Args:
        filt: the :class:`~torchcbf.SafetyFilter`.
        options: ``torch.compile`` options (see :func:`compile_fn`).

    Example:
        >>> import torchcbf as tc
        >>> tc.fastpath.CompiledStep.__name__  # built by SafetyFilter.compile()
        'CompiledStep'
    """

    def __init__(self, filt, options: dict) -> None:
        self.filter = filt
        self.constraint = filt.constraint_modules[0]
        self._step = compile_fn(filt.step, options)

    def applies(self, x: torch.Tensor, u_nom: torch.Tensor) -> bool:
        """Whether the compiled step runs for ``(x, u_nom)`` (after the
        constraint's checks of every call, which this runs)."""
        c = self.constraint
        return (
            x.dtype == torch.float64
            and u_nom.dtype == torch.float64
            and x.dim() >= 1
            and u_nom.shape[:-1] == x.shape[:-1]
            and u_nom.shape[-1] == getattr(c.system, "input_dim", None)
            and c.hot_path_applies(x)
            and not (torch.is_grad_enabled() and u_nom.requires_grad)
        )

    def __call__(self, x: torch.Tensor, u_nom: torch.Tensor):
        c = self.constraint
        if not self.applies(x, u_nom):
            if torch.is_grad_enabled() and (u_nom.requires_grad or c.needs_graph(x)):
                warn_caller(GRAPH_MESSAGE, FallbackWarning)
            return None
        _, _, box = self.filter.bounds(u_nom.dtype, u_nom.shape[-1])
        if box is None:
            return None
        # the system's pass already made at this x (e.g. by the nominal) is
        # an input of the graph instead of being recomputed in it
        step = self._step(x, u_nom, box, shared_terms(c.system, x))
        c.raise_failed_checks(step.rows.checks)
        if not math.isfinite(step.check.sum()):
            return None  # the eager step validates and raises the precise error
        info = step_info(step, "compiled")
        self.filter.report(info)
        return step.u, info
