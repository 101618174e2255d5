"""One computation per input object within one export trace.

``torch.export`` traces Python. A nominal controller, a safety filter and a
controller's extras that each ask the robot for its kinematics pass (or the GP
for its mean) at the same ``x`` would trace it once each, and AOTInductor
(without freezing, which the exported steps cannot take) does not merge the
copies. Between :func:`open_trace` and :func:`close_trace`, which the exported
step calls around its trace, :func:`once` returns what ``owner`` already
computed for this very ``x`` in that trace. Outside it (eager calls,
``torch.compile``) it computes every time: the eager caches stay the systems'
own (``SharedPassSystem``).
"""

from __future__ import annotations

from collections.abc import Callable

import torch

__all__ = ["close_trace", "once", "open_trace"]


class _Open:
    """The entries ``(owner, x, value)`` of the trace in progress, or None."""

    entries: list | None = None


_OPEN = _Open()


def open_trace() -> None:
    """Start sharing: called first in the traced forward of an exported step."""
    _OPEN.entries = []


def close_trace() -> None:
    """Stop sharing (in a ``finally`` of the same forward): nothing traced is kept."""
    _OPEN.entries = None


def once(owner, x: torch.Tensor, compute: Callable[[], object]):
    """``compute()``, or inside an open trace the value ``owner`` computed for
    this very ``x`` object in it.

    Example:
        >>> import torch
        >>> from torchcbf.fastpath.trace_memo import once
        >>> calls = []
        >>> x = torch.ones(2)
        >>> _ = once("gp", x, lambda: calls.append(1)), once("gp", x, lambda: calls.append(1))
        >>> len(calls)  # no trace open: computed each time
        2
    """
    entries = _OPEN.entries
    if entries is None or not torch.compiler.is_compiling():
        return compute()
    for known, seen, value in entries:
        if known is owner and seen is x:
            return value
    value = compute()
    entries.append((owner, x, value))
    return value
