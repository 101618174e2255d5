"""Small input checks shared by every module; messages name the argument."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import torch

from torchcbf.errors import ConfigurationError, NonFiniteError, ShapeError


def check_tensor(value, name: str) -> torch.Tensor:
    """Return ``value`` if it is a floating tensor, else raise naming ``name``."""
    if not isinstance(value, torch.Tensor):
        raise TypeError(
            f"expected `{name}` to be a torch.Tensor, got {type(value).__name__}"
        )
    if not value.is_floating_point():
        raise TypeError(
            f"expected `{name}` to be a floating tensor, got dtype {value.dtype}"
        )
    return value


def check_last_dim(value: torch.Tensor, size: int, name: str) -> torch.Tensor:
    """Check that ``value`` has shape ``(..., size)``."""
    check_tensor(value, name)
    if value.dim() < 1 or value.shape[-1] != size:
        raise ShapeError(
            f"expected `{name}` of shape (..., {size}), got {tuple(value.shape)}"
        )
    return value


def check_finite(value: torch.Tensor, name: str) -> torch.Tensor:
    """Raise :class:`NonFiniteError` if ``value`` holds NaN or inf."""
    if not bool(torch.isfinite(value).all()):
        raise_non_finite(value, name)
    return value


def raise_non_finite(value: torch.Tensor, name: str):
    """Raise :class:`NonFiniteError` naming ``name``, the count of bad entries
    and the first one (index and value); ``value`` must hold one."""
    mask = ~torch.isfinite(value.detach())
    first = tuple(int(i) for i in torch.nonzero(mask)[0]) if value.dim() else ()
    where = f" at index {first}" if first else ""
    raise NonFiniteError(
        f"`{name}` holds {int(mask.sum())} NaN/inf entries (first{where}: "
        f"{float(value.detach()[first])}); expected finite values"
    )


def check_positive(value: float, name: str) -> float:
    """Raise :class:`ConfigurationError` unless ``value`` is a finite number > 0."""
    v = float(value)
    if not (v > 0.0 and v < float("inf")):
        raise ConfigurationError(f"expected `{name}` > 0 and finite, got {value}")
    return v


def check_positive_int(value, name: str) -> int:
    """Raise :class:`ConfigurationError` unless ``value`` is an int >= 1 (not a
    bool, not a float that would be truncated)."""
    if isinstance(value, bool) or not isinstance(value, (int, np.integer)) or value < 1:
        raise ConfigurationError(f"expected `{name}` a positive int, got {value!r}")
    return int(value)


def check_non_negative(value: float, name: str) -> float:
    """Raise :class:`ConfigurationError` unless ``value`` is a finite number >= 0."""
    v = float(value)
    if not (v >= 0.0 and v < float("inf")):
        raise ConfigurationError(f"expected `{name}` >= 0 and finite, got {value}")
    return v


def ensure_writable_dir(path, name: str) -> Path:
    """Create directory ``path`` if needed and check it can be written."""
    path = Path(path)
    try:
        path.mkdir(parents=True, exist_ok=True)
        probe = path / ".torchcbf_write_test"
        probe.write_text("")
        probe.unlink()
    except OSError as e:
        raise ConfigurationError(f"cannot write to `{name}` {str(path)!r}: {e}") from e
    return path
