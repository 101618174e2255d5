"""The methods by name, as the command line and the experiments use them."""

from __future__ import annotations

from torchcbf.errors import ConfigurationError
from torchcbf.methods.base import ConstraintMethod
from torchcbf.methods.gp_p_hocbf import GPPHOCBF
from torchcbf.methods.hocbf import GPHOCBF, HOCBF
from torchcbf.methods.robust import GPRHOCBF, ISSfHOCBF

__all__ = ["METHOD_NAMES", "method_from_name"]

METHOD_NAMES = ("hocbf", "gp-hocbf", "gp-rhocbf", "issf-hocbf", "gp-p-hocbf")


def method_from_name(
    name: str,
    h,
    system,
    gp=None,
    *,
    alphas,
    eta_bar=None,
    epsilon=None,
    shrink_order: int | None = None,
    validate: bool = True,
    chain: str = "auto",
) -> ConstraintMethod:
    """Build a constraint method from its name (one of :data:`METHOD_NAMES`).

    Options a method does not use are ignored; ``gp`` (and ``eta_bar`` where the
    method needs it) must be given for the GP methods.

    Raises:
        ConfigurationError: unknown name, or a missing ``gp`` / ``eta_bar``.
    """
    key = str(name).lower().replace("_", "-")
    if key not in METHOD_NAMES:
        raise ConfigurationError(
            f"unknown constraint method `name`={name!r}; expected one of "
            f"{', '.join(METHOD_NAMES)}"
        )
    common = {"validate": validate, "chain": chain}
    if key == "hocbf":
        return HOCBF(h, system, alphas, **common)
    if gp is None:
        raise ConfigurationError(f"method {key!r} needs `gp` (an object with mean(x))")
    if key == "gp-hocbf":
        return GPHOCBF(h, system, gp, alphas, **common)
    if key == "issf-hocbf":
        eps = 1.0 if epsilon is None else epsilon
        return ISSfHOCBF(h, system, gp, alphas, eta_bar, eps, **common)
    if eta_bar is None:
        raise ConfigurationError(f"method {key!r} needs `eta_bar` (η̄ > 0)")
    if key == "gp-rhocbf":
        return GPRHOCBF(h, system, gp, alphas, eta_bar, **common)
    return GPPHOCBF(h, system, gp, alphas, eta_bar, epsilon, shrink_order, **common)
