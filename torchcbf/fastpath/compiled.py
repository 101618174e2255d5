"""One place for how torchcbf calls ``torch.compile`` and ``torch.export``."""

from __future__ import annotations

import contextlib
import functools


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

    compiled = torch.compile(fn, **opts)
    cfg = torch._dynamo.config

    @functools.wraps(fn)
    def run(*args, **kwargs):
        if cfg.trace_autograd_ops:
            return compiled(*args, **kwargs)
        with tracing_autograd():
            return compiled(*args, **kwargs)

    return run
