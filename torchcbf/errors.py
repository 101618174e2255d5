"""Exceptions and warnings raised by torchcbf.

Every user-facing error derives from :class:`TorchCBFError`; shape and value
problems also derive from :class:`ValueError` so generic handlers still work.

Example:
    >>> import torch
    >>> from torchcbf import Barrier
    >>> from torchcbf.errors import ShapeError, TorchCBFError
    >>> try:
    ...     Barrier(lambda x: x)(torch.zeros(3, 2))  # h must map (..., n) -> (...,)
    ... except ShapeError as err:
    ...     print(isinstance(err, TorchCBFError), isinstance(err, ValueError))
    True True
"""

from __future__ import annotations


class TorchCBFError(Exception):
    """Base class of every torchcbf error."""


class ShapeError(TorchCBFError, ValueError):
    """A tensor argument has the wrong shape."""


class NonFiniteError(TorchCBFError, ValueError):
    """A tensor argument holds NaN or inf."""


class ConfigurationError(TorchCBFError, ValueError):
    """An option is out of range or inconsistent (e.g. a non-positive noise bound)."""


class RelativeDegreeError(TorchCBFError, ValueError):
    """Control or disturbance enters a barrier below its declared relative degree."""


class ModelError(TorchCBFError, ValueError):
    """A robot model (MJCF) is missing, unreadable or lacks a named element."""


class ModelWarning(UserWarning):
    """A robot model has something the library's dynamics leave out (e.g.
    passive joint forces that MuJoCo applies)."""


class InfeasibleQPWarning(UserWarning):
    """A safety-filter QP had no feasible point; the relaxed solution was used."""


class NumericalWarning(UserWarning):
    """A numerical safeguard changed a result (e.g. jitter added to a Cholesky)."""


class FallbackWarning(UserWarning):
    """A faster or intended path was not taken: the compiled step ran eagerly
    (a gradient was needed), or another QP solver answered some elements."""


def warn_caller(message: str, category: type[Warning]) -> None:
    """``warnings.warn`` pointing at the first frame outside torchcbf and
    ``torch.nn``'s module call machinery: the user's line, so that the default
    warning filter shows it once per call site."""
    import os
    import sys
    import warnings

    package = os.path.dirname(os.path.abspath(__file__))
    level, frame = 1, sys._getframe(1)
    while frame is not None:
        name = os.path.abspath(frame.f_code.co_filename)
        internal = name.startswith(package + os.sep) or (
            os.sep.join(("torch", "nn", "modules")) in name
        )
        if not internal:
            break
        level, frame = level + 1, frame.f_back
    warnings.warn(message, category, stacklevel=level + 1)
