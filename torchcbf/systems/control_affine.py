"""Control-affine systems ``x' = f(x) + g(x) u + D(x) δ(x)``.

``f: (..., n)``, ``g: (..., n, s)``, ``D: (..., n, p)``. Subclasses implement
``f`` and ``g`` (and ``D`` when the disturbance does not enter every state);
the dimensions are read off a first call when not given.
"""

from __future__ import annotations

import torch
from torch import nn

from torchcbf._validation import check_finite, check_last_dim
from torchcbf.errors import ShapeError


class ControlAffineSystem(nn.Module):
    """Base class of a control-affine system with a disturbance map.

    Args:
        state_dim: ``n``; inferred from the first validated call if ``None``.
        input_dim: ``s``; inferred from ``g`` if ``None``.
        disturbance_dim: ``p``; inferred from ``D`` if ``None`` (default ``D = I_n``).

    Subclasses override :meth:`f`, :meth:`g` and optionally :meth:`D`.

    Attributes:
        second_order: ``True`` declares ``x = [q, q']`` with ``q`` of size ``nq``,
            ``f = [q'; a(x)]``, ``g = [0; B(x)]`` and ``D = [0; I_nq]``; the barrier
            chain then takes a cheaper path for barriers of ``q`` alone (checked
            on the first validated call).
        nq: size of ``q`` when ``second_order``.

    Example:
        A double integrator ``x = [p, v]``, ``p'' = u + δ``:

        >>> import torch
        >>> from torchcbf import ControlAffineSystem
        >>> class DoubleIntegrator(ControlAffineSystem):
        ...     def f(self, x):
        ...         return torch.stack([x[..., 1], torch.zeros_like(x[..., 1])], -1)
        ...     def g(self, x):
        ...         return torch.tensor([[0.0], [1.0]]).to(x).expand(*x.shape[:-1], 2, 1)
        ...     def D(self, x):
        ...         return self.g(x)
        >>> system = DoubleIntegrator()
        >>> x = torch.tensor([[0.0, 1.0], [1.0, -1.0]], dtype=torch.float64)
        >>> system.validate(x)  # fills in the dimensions
        >>> system.state_dim, system.input_dim, system.disturbance_dim
        (2, 1, 1)
        >>> u = torch.tensor([[2.0], [0.0]], dtype=torch.float64)
        >>> system.dynamics(x, u, delta=torch.full((2, 1), 0.5, dtype=torch.float64))
        tensor([[ 1.0000,  2.5000],
                [-1.0000,  0.5000]], dtype=torch.float64)
    """

    second_order: bool = False
    nq: int | None = None

    def __init__(
        self,
        state_dim: int | None = None,
        input_dim: int | None = None,
        disturbance_dim: int | None = None,
    ) -> None:
        super().__init__()
        self.state_dim = state_dim
        self.input_dim = input_dim
        self.disturbance_dim = disturbance_dim
        self._validated = False

    def f(self, x: torch.Tensor) -> torch.Tensor:
        """Drift ``f(x)``: `(..., n)` -> `(..., n)`."""
        raise NotImplementedError

    def g(self, x: torch.Tensor) -> torch.Tensor:
        """Input gain ``g(x)``: `(..., n)` -> `(..., n, s)`."""
        raise NotImplementedError

    def dynamics_terms(self, x: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        """``(f(x), g(x))``; override to share work between the two."""
        return self.f(x), self.g(x)

    def D(self, x: torch.Tensor) -> torch.Tensor:
        """Disturbance map ``D(x)``: `(..., n)` -> `(..., n, p)`; default ``I_n``."""
        n = x.shape[-1]
        eye = torch.eye(n, dtype=x.dtype, device=x.device)
        return eye.expand(*x.shape[:-1], n, n)

    def dynamics(
        self, x: torch.Tensor, u: torch.Tensor, delta: torch.Tensor | None = None
    ) -> torch.Tensor:
        """``x' = f(x) + g(x) u (+ D(x) δ)``, batched; returns `(..., n)`."""
        xdot = self.f(x) + (self.g(x) @ u.unsqueeze(-1)).squeeze(-1)
        if delta is not None:
            xdot = xdot + (self.D(x) @ delta.unsqueeze(-1)).squeeze(-1)
        return xdot

    def validate(self, x: torch.Tensor) -> None:
        """Check ``f``, ``g``, ``D`` shapes on a test state ``x`` `(..., n)`.

        Fills in dimensions left as ``None``. Raises :class:`ShapeError` naming
        the function whose output has the wrong shape.
        """
        if self.state_dim is not None:
            check_last_dim(x, self.state_dim, "x")
        check_finite(x, "x")
        n = x.shape[-1]
        batch = tuple(x.shape[:-1])
        name = type(self).__name__
        maps = {}
        with torch.no_grad():
            for key in ("f", "g", "D"):
                try:
                    maps[key] = getattr(self, key)(x)
                except (RuntimeError, IndexError) as e:
                    raise ShapeError(
                        f"{name}.{key} failed on `x` of shape {tuple(x.shape)}: {e}; "
                        f"is `x` of the state size {name} expects?"
                    ) from e
        fx, gx, Dx = maps["f"], maps["g"], maps["D"]
        if tuple(fx.shape) != batch + (n,):
            hint = ""
            if tuple(fx.shape[:-1]) == batch:
                hint = (
                    f"; f gives {fx.shape[-1]} entries per state, so either `x` "
                    f"(last size {n}) is not the state {name} expects or f is wrong"
                )
            raise ShapeError(
                f"{name}.f: expected output of the shape of `x` {batch + (n,)}, "
                f"got {tuple(fx.shape)}{hint}"
            )
        for key, out, last in (("g", gx, "s"), ("D", Dx, "p")):
            if out.dim() != len(batch) + 2 or tuple(out.shape[:-1]) != batch + (n,):
                raise ShapeError(
                    f"{name}.{key}: expected output of shape {batch + (n, last)} "
                    f"for `x` of shape {tuple(x.shape)}, got {tuple(out.shape)}; "
                    f"is `x` of the state size {name} expects?"
                )
        for name, dim, got in (
            ("input_dim", self.input_dim, gx.shape[-1]),
            ("disturbance_dim", self.disturbance_dim, Dx.shape[-1]),
        ):
            if dim is not None and dim != got:
                raise ShapeError(
                    f"{type(self).__name__}: declared {name}={dim} but the map returns {got}"
                )
        self.state_dim = n
        self.input_dim = int(gx.shape[-1])
        self.disturbance_dim = int(Dx.shape[-1])
        self._validated = True

    def ensure_validated(self, x: torch.Tensor) -> None:
        """Run :meth:`validate` once, on the first state seen."""
        if not self._validated:
            self.validate(x)
