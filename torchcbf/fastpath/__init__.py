"""The fast paths of the safety filter, in one place: ``torch.compile``
(:func:`compile_fn`, :class:`CompiledStep`) and ahead-of-time export with
AOTInductor (:class:`ExportedFilter`). Both run the filter's one pure step
function, :meth:`SafetyFilter.step <torchcbf.SafetyFilter.step>`."""

from torchcbf.fastpath.compiled import CompiledStep, compile_fn, tracing_autograd
from torchcbf.fastpath.exported import (
    ExportedController,
    ExportedFilter,
    export_controller,
    export_filter,
    fingerprint,
)

__all__ = [
    "CompiledStep",
    "ExportedController",
    "ExportedFilter",
    "compile_fn",
    "export_controller",
    "export_filter",
    "fingerprint",
    "tracing_autograd",
]
