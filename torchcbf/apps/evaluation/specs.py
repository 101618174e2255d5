"""The methods an evaluation runs, from names, :class:`MethodSpec` s or a
comma-separated string."""

from __future__ import annotations

from torchcbf.errors import ConfigurationError
from torchcbf.experiments.config import MethodSpec
from torchcbf.experiments.evaluation_methods import DEFAULT_METHODS, EVALUATION_METHODS

__all__ = ["method_specs"]


def _spec(name: str | MethodSpec, params) -> MethodSpec:
    if isinstance(name, MethodSpec):
        return name
    if name == "gp-p-hocbf-tuned":  # its parameters come from a file
        if params is None:
            raise ConfigurationError(
                "method 'gp-p-hocbf-tuned' needs `params`, the tuned.pt "
                "written by `torchcbf tune` (--params DIR/tuned.pt)"
            )
        from torchcbf.tuning.params import tuned_spec

        return tuned_spec(params)
    if name in EVALUATION_METHODS:
        return EVALUATION_METHODS[name]
    raise ConfigurationError(
        f"unknown method {name!r} in `methods`; expected one of "
        f"{', '.join(EVALUATION_METHODS)} (or a MethodSpec)"
    )


def method_specs(methods, params=None) -> list[MethodSpec]:
    """The :class:`MethodSpec` s of ``methods`` (default
    :data:`DEFAULT_METHODS`); ``params``: the ``tuned.pt`` of
    ``gp-p-hocbf-tuned``. Labels must be unique."""
    if methods is None:
        methods = DEFAULT_METHODS
    if isinstance(methods, str):
        methods = [m.strip() for m in methods.split(",") if m.strip()]
    specs = [_spec(m, params) for m in methods]
    if not specs:
        raise ConfigurationError("expected at least one method in `methods`")
    labels = [s.label for s in specs]
    if len(set(labels)) != len(labels):
        raise ConfigurationError(f"method labels in `methods` must be unique: {labels}")
    return specs
