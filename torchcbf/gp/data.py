"""Training data for the disturbance GP.

Targets from logged transitions ``(x_k, u_k, x_{k+1})`` by forward differences,
projected on the disturbance map by least squares:

    y_k = D(x_k)⁺ ((x_{k+1} - x_k)/dt - f(x_k) - g(x_k) u_k) + v_k,   |v_k|_∞ ≤ σ_v

(for ``D = [0; I]`` just the velocity rows), and subsampling of ``M`` points
that cover the visited region.
"""

from __future__ import annotations

import json
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
import torch

from torchcbf._validation import check_finite, check_positive, check_tensor
from torchcbf.errors import ConfigurationError, ShapeError

__all__ = [
    "DisturbanceDataset",
    "disturbance_targets",
    "farthest_point_indices",
    "subsample",
]

_METHODS = ("farthest", "random")


@dataclass(frozen=True)
class DisturbanceDataset:
    """Inputs and noisy disturbance targets for :class:`~torchcbf.gp.DisturbanceGP`.

    Attributes:
        x: `M x d` states.
        y: `M x p` targets ``δ(x) + v``.
        noise_bound: ``σ_v >= 0`` with ``‖v‖_∞ ≤ σ_v`` (as assumed, or as added).
        metadata: JSON-serialisable information (how the data were made).

    Example:
        >>> import torch
        >>> from torchcbf.gp import DisturbanceDataset
        >>> x = torch.linspace(-1, 1, 20, dtype=torch.float64).unsqueeze(-1)  # (M, d)
        >>> data = DisturbanceDataset(x, 0.5 * torch.sin(3 * x), 0.01, {"source": "toy"})
        >>> small = data.subsample(3)  # farthest-point: spread over the states
        >>> len(data), len(small), small.x.squeeze(-1).round(decimals=3).tolist()
        (20, 3, [-0.579, 1.0, 0.158])
        >>> small.metadata["subsample"]
        {'M': 3, 'method': 'farthest', 'seed': 0}
        >>> DisturbanceDataset(x, x[:5], 0.01)
        Traceback (most recent call last):
            ...
        torchcbf.errors.ShapeError: expected `x` and `y` with the same number of rows, got 20 and 5
    """

    x: torch.Tensor
    y: torch.Tensor
    noise_bound: float
    metadata: dict[str, Any] = field(default_factory=dict)

    def __post_init__(self) -> None:
        check_tensor(self.x, "x")
        check_tensor(self.y, "y")
        if self.x.dim() != 2 or self.y.dim() != 2:
            raise ShapeError(
                f"expected `x` (M, d) and `y` (M, p), got {tuple(self.x.shape)} "
                f"and {tuple(self.y.shape)}"
            )
        if self.x.shape[0] != self.y.shape[0]:
            raise ShapeError(
                f"expected `x` and `y` with the same number of rows, got "
                f"{self.x.shape[0]} and {self.y.shape[0]}"
            )
        if self.x.shape[0] == 0:
            raise ShapeError("`x` is empty: a dataset needs M >= 1 rows")
        check_finite(self.x, "x")
        check_finite(self.y, "y")
        nb = float(self.noise_bound)
        if not (nb >= 0.0 and np.isfinite(nb)):
            raise ConfigurationError(
                f"expected `noise_bound` >= 0, got {self.noise_bound}"
            )
        object.__setattr__(self, "noise_bound", nb)
        try:
            json.dumps(self.metadata)
        except TypeError as e:
            raise ConfigurationError("`metadata` must be JSON-serialisable") from e

    def __len__(self) -> int:
        return int(self.x.shape[0])

    def subsample(
        self, M: int, *, method: str = "farthest", seed: int = 0
    ) -> DisturbanceDataset:
        """A dataset of ``M`` rows chosen by :func:`subsample`."""
        idx = _indices(self.x, M, method, seed)
        meta = dict(
            self.metadata, subsample={"M": int(M), "method": method, "seed": seed}
        )
        return DisturbanceDataset(self.x[idx], self.y[idx], self.noise_bound, meta)

    def save(self, path: str | Path) -> None:
        """Write to ``.npz`` (numpy), else with ``torch.save`` (e.g. ``.pt``)."""
        path = Path(path)
        if not path.parent.is_dir():
            raise ConfigurationError(
                f"cannot write `path` {str(path)!r}: {str(path.parent)!r} is not a "
                "directory"
            )
        meta = json.dumps(self.metadata)
        if path.suffix == ".npz":
            np.savez(
                path,
                x=self.x.detach().cpu().numpy(),
                y=self.y.detach().cpu().numpy(),
                noise_bound=np.float64(self.noise_bound),
                metadata=np.array(meta),
            )
        else:
            torch.save(
                {
                    "x": self.x.detach().cpu(),
                    "y": self.y.detach().cpu(),
                    "noise_bound": self.noise_bound,
                    "metadata": meta,
                },
                path,
            )

    @classmethod
    def load(cls, path: str | Path) -> DisturbanceDataset:
        """Read a file written by :meth:`save`."""
        path = Path(path)
        if path.suffix == ".npz":
            with np.load(path, allow_pickle=False) as f:
                x, y = torch.from_numpy(f["x"]), torch.from_numpy(f["y"])
                nb, meta = float(f["noise_bound"]), str(f["metadata"])
        else:
            d = torch.load(path, weights_only=True)
            x, y, nb, meta = d["x"], d["y"], float(d["noise_bound"]), d["metadata"]
        return cls(x, y, nb, json.loads(meta))


def disturbance_targets(
    x_k: torch.Tensor,
    u_k: torch.Tensor,
    x_next: torch.Tensor,
    dt: float,
    system,
    *,
    noise_bound: float,
    seed: int = 0,
    add_noise: bool = True,
) -> DisturbanceDataset:
    """Disturbance targets from logged transitions (forward differences).

    ``y = D(x_k)⁺ ((x_next - x_k)/dt - f(x_k) - g(x_k) u_k)``, the least-squares
    ``δ`` through the disturbance map (for ``D = [0; I]`` exactly the lower
    rows), plus, if ``add_noise``, uniform noise in ``[-σ_v, σ_v]`` from a
    seeded generator (the paper's measurement model). The forward difference
    has an ``O(dt)`` error wherever ``δ`` or the dynamics vary within a step
    (it is exact for the velocity rows of a semi-implicit Euler step); the
    error bound covers it only if ``noise_bound`` is chosen to include it.

    Args:
        x_k: `... x n` states.
        u_k: `... x s` inputs applied over the step.
        x_next: `... x n` next states.
        dt: step length ``> 0``.
        system: a :class:`~torchcbf.systems.ControlAffineSystem` (``f``, ``g``, ``D``).
        noise_bound: ``σ_v >= 0``.
        seed: seed of the added noise.
        add_noise: add the bounded noise.

    Returns:
        A :class:`DisturbanceDataset` with ``x = x_k`` flattened to `M x n`
        and ``y`` `M x p`.

    Raises:
        ShapeError, NonFiniteError, ConfigurationError: bad shapes or values.
    """
    for name, t in (("x_k", x_k), ("u_k", u_k), ("x_next", x_next)):
        check_tensor(t, name)
        if t.dim() < 1:
            raise ShapeError(f"expected `{name}` with a last dimension, got a scalar")
    if tuple(x_next.shape) != tuple(x_k.shape):
        raise ShapeError(
            f"expected `x_next` of shape {tuple(x_k.shape)} like `x_k`, "
            f"got {tuple(x_next.shape)}"
        )
    if tuple(u_k.shape[:-1]) != tuple(x_k.shape[:-1]):
        raise ShapeError(
            f"expected `u_k` of shape {tuple(x_k.shape[:-1]) + ('s',)}, "
            f"got {tuple(u_k.shape)}"
        )
    dt = check_positive(dt, "dt")
    nb = float(noise_bound)
    if not (nb >= 0.0 and np.isfinite(nb)):
        raise ConfigurationError(f"expected `noise_bound` >= 0, got {noise_bound}")
    n = x_k.shape[-1]
    x = x_k.reshape(-1, n)
    if x.shape[0] == 0:
        raise ShapeError("`x_k` is empty: expected at least one transition")
    xn = x_next.reshape(-1, n).to(x.dtype)
    u = u_k.reshape(-1, u_k.shape[-1]).to(x.dtype)
    for name, t in (("x_k", x), ("u_k", u), ("x_next", xn)):
        check_finite(t, name)
    system.ensure_validated(x[:1])
    with torch.no_grad():
        # f + g u through the system's own dynamics (one solve for the Panda)
        # in chunks: the same numbers, but cache-sized batches run 2-3x faster
        xdot = torch.cat(
            [
                system.dynamics(xc, uc).to(x.dtype)
                for xc, uc in zip(x.split(_CHUNK), u.split(_CHUNK), strict=True)
            ]
        )
        residual = (xn - x) / dt - xdot
        nq = _second_order_rows(system, x)
        if nq is not None:  # D = [0; I]: D⁺ takes the lower rows
            y = residual[..., nq:].clone()
        else:
            Dx = system.D(x).to(x.dtype)
            y = (torch.linalg.pinv(Dx) @ residual.unsqueeze(-1)).squeeze(-1)
        if add_noise and nb > 0:
            gen = torch.Generator(device="cpu").manual_seed(seed)
            v = torch.rand(y.shape, generator=gen, dtype=y.dtype).to(y.device)
            y = y + nb * (2.0 * v - 1.0)
    meta = {
        "source": "forward differences of logged transitions",
        "dt": dt,
        "system": type(system).__name__,
        "seed": int(seed),
        "noise_added": bool(add_noise and nb > 0),
    }
    return DisturbanceDataset(x.detach().clone(), y, nb, meta)


_CHUNK = 8192  # states per dynamics call in disturbance_targets


def _second_order_rows(system, x: torch.Tensor) -> int | None:
    """``nq`` when ``system`` declares ``second_order`` and ``D(x) = [0; I_nq]``
    holds exactly at every state, else ``None`` (then ``D⁺`` by pinv)."""
    nq = getattr(system, "nq", None)
    if not getattr(system, "second_order", False) or not isinstance(nq, int):
        return None
    Dx = system.D(x)
    eye = torch.eye(nq, dtype=Dx.dtype, device=Dx.device)
    ref = torch.cat([torch.zeros_like(eye), eye], -2)
    if Dx.shape[-2:] != ref.shape or not bool((Dx == ref).all()):
        return None
    return nq


_FPS_BLOCK = 8192  # rows per block of the farthest-point distance update


def farthest_point_indices(x: torch.Tensor, M: int, *, seed: int = 0) -> torch.Tensor:
    """Greedy farthest-point sampling in the Euclidean metric of ``x``.

    Starts at a seeded random point, then repeatedly takes the point farthest
    from those chosen (a 2-approximation of the best covering radius). The
    metric is the kernel's (raw Euclidean state distance), so the chosen set
    covers the visited region as the GP sees it. O(N·M·d).

    Args:
        x: `N x d` points.
        M: number to choose, ``1 <= M <= N``.
        seed: seed of the first point.

    Returns:
        `M` indices (long), in selection order.
    """
    N = _check_subsample(x, M)
    gen = torch.Generator(device="cpu").manual_seed(seed)
    idx = torch.empty(M, dtype=torch.long)
    idx[0] = int(torch.randint(N, (1,), generator=gen))
    xd = x.detach().contiguous()
    mind = torch.empty(N, dtype=x.dtype, device=x.device)
    # Squared distances block by block into one buffer that stays in cache
    # (the same elementwise arithmetic and per-row sums as one full pass).
    block = min(_FPS_BLOCK, N)
    buf = torch.empty(block, x.shape[1], dtype=x.dtype, device=x.device)

    def update(centre: torch.Tensor, first: bool) -> None:
        for s in range(0, N, block):
            rows = xd[s : s + block]
            d = torch.sub(rows, centre, out=buf[: rows.shape[0]])
            d.mul_(d)
            if first:
                torch.sum(d, -1, out=mind[s : s + block])
            else:
                m = mind[s : s + block]
                torch.minimum(m, d.sum(-1), out=m)

    update(xd[idx[0]], True)
    for j in range(1, M):
        nxt = int(torch.argmax(mind))
        idx[j] = nxt
        update(xd[nxt], False)
    return idx.to(x.device)


def _check_subsample(x: torch.Tensor, M: int) -> int:
    check_tensor(x, "x")
    if x.dim() != 2:
        raise ShapeError(f"expected `x` of shape (N, d), got {tuple(x.shape)}")
    N = int(x.shape[0])
    if not (1 <= int(M) <= N):
        raise ConfigurationError(f"expected 1 <= `M` <= N = {N}, got {M}")
    return N


def _indices(x: torch.Tensor, M: int, method: str, seed: int) -> torch.Tensor:
    if method not in _METHODS:
        raise ConfigurationError(f"expected `method` in {_METHODS}, got {method!r}")
    if method == "farthest":
        return farthest_point_indices(x, M, seed=seed)
    N = _check_subsample(x, M)
    gen = torch.Generator(device="cpu").manual_seed(seed)
    return torch.randperm(N, generator=gen)[:M].sort().values.to(x.device)


def subsample(
    x: torch.Tensor,
    y: torch.Tensor,
    M: int,
    *,
    method: str = "farthest",
    seed: int = 0,
) -> tuple[torch.Tensor, torch.Tensor]:
    """Choose ``M`` of ``N`` data points.

    ``"farthest"`` (default): :func:`farthest_point_indices`, which spreads the
    points over the visited region (consecutive control steps are nearly
    identical states, so a random subset wastes points on dense stretches and
    leaves gaps where the state moved fast). ``"random"``: a seeded random
    subset in the original order.

    Args:
        x: `N x d` states.
        y: `N x p` targets.
        M: number of points, ``1 <= M <= N``.
        method: ``"farthest"`` or ``"random"``.
        seed: seed.

    Returns:
        ``(x_sub, y_sub)``, `M x d` and `M x p`.
    """
    check_tensor(y, "y")
    if y.dim() != 2 or x.dim() != 2 or y.shape[0] != x.shape[0]:
        raise ShapeError(
            f"expected `x` (N, d) and `y` (N, p) with equal N, got "
            f"{tuple(x.shape)} and {tuple(y.shape)}"
        )
    idx = _indices(x, M, method, seed)
    return x[idx], y[idx]
