"""The ``nn.Module``s a user's function reaches without being one.

A barrier ``tc.Barrier(lambda x: net(x) - 0.1)`` or a nominal ``policy.act``
reads the parameters of ``net`` / ``policy``, yet neither is a submodule of the
barrier or the controller: their parameters are missing from
``parameters()`` (a training loop would not see them), and ``torch.export``
cannot name them (it fails with a ``KeyError`` deep inside). The modules that
take such functions register what :func:`captured_modules` finds.

It also marks torchcbf's own module-level constants (:func:`library_tensor`),
which an export bakes in like a tensor a user's function captured but need
no watching.
"""

from __future__ import annotations

import functools
import types
import weakref

from torch import nn

__all__ = ["captured_modules", "is_library_tensor", "library_tensor"]

# Nested functions followed from the one given (a helper that calls a helper).
DEPTH = 3
# Functions of these packages are library code: what they reach is their own
# (a torch function's globals hold no user module).
LIBRARIES = ("torch", "torchcbf", "gpytorch", "numpy")


def captured_modules(*fns, exclude: tuple = ()) -> list[nn.Module]:
    """The ``nn.Module``s the functions ``fns`` reach: the owner of a bound
    method, a ``functools.partial``'s function and arguments, a function's
    closure cells and the globals its code names, following Python functions
    found there up to :data:`DEPTH` levels. Each module once; not a function
    that is a module itself (assigning it registers it), nor one of
    ``exclude`` (those the caller registers anyway). The callers are modules
    being constructed, which no module holds yet: registering what is found
    makes no cycle."""
    found: list[nn.Module] = []
    seen = {id(m) for m in exclude}

    def visit(obj, depth: int) -> None:
        if id(obj) in seen:
            return
        seen.add(id(obj))
        if isinstance(obj, nn.Module):
            found.append(obj)
            return
        if depth == 0:
            return
        if isinstance(obj, types.MethodType):
            visit(obj.__self__, depth)
            visit(obj.__func__, depth - 1)
        elif isinstance(obj, functools.partial):
            for part in (obj.func, *obj.args, *obj.keywords.values()):
                visit(part, depth - 1)
        elif isinstance(obj, types.FunctionType) and not _library(obj):
            for cell in obj.__closure__ or ():
                try:
                    visit(cell.cell_contents, depth - 1)
                except ValueError:  # a cell not filled yet
                    pass
            for name in obj.__code__.co_names:
                if name in obj.__globals__:
                    visit(obj.__globals__[name], depth - 1)

    for fn in fns:
        if not isinstance(fn, nn.Module):
            visit(fn, DEPTH)
    return found


def _library(fn: types.FunctionType) -> bool:
    package = (getattr(fn, "__module__", None) or "").split(".")[0]
    return package in LIBRARIES


# Tensors torchcbf keeps at module level for its own use and never modifies
# (e.g. the one-row QP's cached scalars): an export bakes them in as it does a
# tensor a user's function captured, but there is nothing to watch. Keyed by
# id, holding weak references (a tensor's ``==`` is elementwise, so no set).
_LIBRARY_TENSORS: dict[int, weakref.ref] = {}


def library_tensor(t):
    """Mark ``t`` as one of torchcbf's own constants (see above); returns it.
    The entry goes when ``t`` does (before its id can be reused)."""
    key = id(t)
    _LIBRARY_TENSORS[key] = weakref.ref(t, lambda _: _LIBRARY_TENSORS.pop(key, None))
    return t


def is_library_tensor(t) -> bool:
    """Whether ``t`` was marked by :func:`library_tensor`."""
    ref = _LIBRARY_TENSORS.get(id(t))
    return ref is not None and ref() is t
