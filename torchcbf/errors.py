"""Exceptions and warnings raised by torchcbf.

Every user-facing error derives from :class:`TorchCBFError`; shape and value
problems also derive from :class:`ValueError` so generic handlers still work.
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


class InfeasibleQPWarning(UserWarning):
    """A safety-filter QP had no feasible point; the relaxed solution was used."""


class NumericalWarning(UserWarning):
    """A numerical safeguard changed a result (e.g. jitter added to a Cholesky)."""
