"""One place for how torchcbf calls ``torch.compile``."""

from __future__ import annotations

import torch


def compile_fn(fn, options: dict):
    """``torch.compile(fn, **options)`` with torchcbf's defaults: ``fullgraph=True``
    and, unless a ``mode`` is given, inductor's C++ wrapper (``cpp_wrapper``),
    which calls the generated kernels from C++ instead of Python (about 1.5×
    faster at batch 1, the same on large batches; compiling takes longer).
    Pass ``options={"cpp_wrapper": False}`` for the Python wrapper."""
    opts = dict(options)
    opts.setdefault("fullgraph", True)
    if "mode" not in opts:
        inner = dict(opts.get("options") or {})
        inner.setdefault("cpp_wrapper", True)
        opts["options"] = inner
    return torch.compile(fn, **opts)
