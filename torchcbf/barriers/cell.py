"""All the barriers of a robot cell as one vector barrier (one row each).

:class:`CellBarrier` keeps the spheres at an arm's points (``Manipulator``
``points=``, e.g. :meth:`~torchcbf.robots.Manipulator.collision_points`) out
of sphere obstacles and on the right side of half-spaces (a table, walls),
and its joints inside their limits, with ``K`` rows

- sphere ``m`` vs point ``k``: ``h = ‖p_k − c_m‖² − (r_m + ρ_k)²``,
- half-space ``j`` (``n_j·p ≥ d_j``, ``‖n_j‖ = 1``) vs point ``k``:
  ``h = n_j·p_k − d_j − ρ_k``,
- joint ``i``: ``q_max,i − q_i`` and ``q_i − q_min,i`` (finite limits only),

in that order (points major, obstacles minor), all relative degree 2 for
torque input, with the closed-form chain terms of every row from the robot's
one kinematics pass (``second_order_terms(x).points``), batched over points ×
obstacles.
"""

from __future__ import annotations

import math
from collections.abc import Mapping

import torch

from torchcbf._validation import check_finite, check_tensor
from torchcbf.barriers.barrier import Barrier
from torchcbf.errors import ConfigurationError, ShapeError

__all__ = ["CellBarrier"]


def _named(items, what: str, default: str) -> list[tuple[str, object, object]]:
    """``(name, a, b)`` from a mapping ``name -> (a, b)``, a sequence of
    pairs, or a pair of stacked tensors ``((M, 3), (M,))``."""
    if items is None:
        return []
    if isinstance(items, Mapping):
        return [(str(k), *_pair(v, f"{what}[{k!r}]")) for k, v in items.items()]
    if (
        isinstance(items, tuple)
        and len(items) == 2
        and isinstance(items[0], torch.Tensor)
        and items[0].dim() == 2
    ):
        a, b = items[0], torch.as_tensor(items[1]).reshape(-1)
        if a.shape[-1] != 3 or b.numel() != a.shape[0]:
            raise ShapeError(
                f"expected `{what}` as tensors (M, 3) and (M,), got "
                f"{tuple(a.shape)} and {tuple(b.shape)}"
            )
        return [(f"{default}{i}", a[i], b[i]) for i in range(a.shape[0])]
    return [(f"{default}{i}", *_pair(v, f"{what}[{i}]")) for i, v in enumerate(items)]


def _pair(v, where: str):
    if not isinstance(v, (tuple, list)) or len(v) != 2:
        raise ConfigurationError(f"expected `{where}` a pair, got {v!r}")
    return v[0], v[1]


def _vector3(v, where: str) -> torch.Tensor:
    t = torch.as_tensor(v, dtype=torch.float64).detach().clone()
    if t.shape != (3,):
        raise ShapeError(f"expected `{where}` of shape (3,), got {tuple(t.shape)}")
    return check_finite(t, where)


def _number(v, where: str) -> float:
    t = torch.as_tensor(v, dtype=torch.float64).detach()
    if t.numel() != 1:
        raise ShapeError(f"expected `{where}` a number, got shape {tuple(t.shape)}")
    return float(check_finite(t.reshape(()), where))


def _spheres(spheres):
    names, centers, radii = [], [], []
    for name, c, r in _named(spheres, "spheres", "sphere"):
        centers.append(_vector3(c, f"spheres[{name!r}] center"))
        radius = _number(r, f"spheres[{name!r}] radius")
        if not radius > 0.0:
            raise ConfigurationError(
                f"expected `spheres[{name!r}]` radius > 0, got {radius}"
            )
        names.append(name)
        radii.append(radius)
    return names, _stack(centers), torch.tensor(radii, dtype=torch.float64)


def _half_spaces(half_spaces):
    names, normals, offsets = [], [], []
    for name, n, d in _named(half_spaces, "half_spaces", "plane"):
        n = _vector3(n, f"half_spaces[{name!r}] normal")
        d = _number(d, f"half_spaces[{name!r}] offset")
        norm = float(torch.linalg.vector_norm(n))
        if not norm > 0.0:
            raise ConfigurationError(
                f"expected `half_spaces[{name!r}]` a non-zero normal, got {n.tolist()}"
            )
        names.append(name)
        normals.append(n / norm)  # n·p ≥ d as a signed distance
        offsets.append(d / norm)
    return names, _stack(normals), torch.tensor(offsets, dtype=torch.float64)


def _stack(rows: list[torch.Tensor]) -> torch.Tensor:
    return torch.stack(rows) if rows else torch.zeros(0, 3, dtype=torch.float64)


def _dot3(a: torch.Tensor, b: torch.Tensor) -> torch.Tensor:
    """``(a * b).sum(-1)`` over a last axis of 3, as three products (broadcast
    elementwise work; a reduction over 3 entries is several times slower)."""
    return a[..., 0] * b[..., 0] + a[..., 1] * b[..., 1] + a[..., 2] * b[..., 2]


def _joint_rows(robot, margin: float):
    """``(names, S (J, nq), c (J,))`` with the joint rows ``h = S q + c``."""
    if not (math.isfinite(margin) and margin >= 0.0):
        raise ConfigurationError(
            f"expected `joint_margin` finite and >= 0, got {margin}"
        )
    nq = int(robot.nq)
    names, rows, consts = [], [], []
    for i in range(nq):
        lo, hi = float(robot.q_min[i]), float(robot.q_max[i])
        if math.isfinite(lo) and math.isfinite(hi) and hi - lo <= 2.0 * margin:
            raise ConfigurationError(
                f"`joint_margin` {margin} closes joint {i}'s range [{lo}, {hi}]"
            )
        for side, lim, sign in (("max", hi - margin, -1.0), ("min", lo + margin, 1.0)):
            if math.isfinite(lim):  # h = sign (q_i − lim)
                row = torch.zeros(nq, dtype=torch.float64)
                row[i] = sign
                names.append(f"q{i}_{side}")
                rows.append(row)
                consts.append(-sign * lim)
    S = torch.stack(rows) if rows else torch.zeros(0, nq, dtype=torch.float64)
    return names, S, torch.tensor(consts, dtype=torch.float64)


class CellBarrier(Barrier):
    """The cell's ``K`` barrier rows: ``h(x)`` `(..., K)`, with closed-form
    chain terms (the analytic chain path, which constraint methods take for
    it; ``num_rows = K`` declares it vector-valued).

    Args:
        robot: a :class:`~torchcbf.robots.Manipulator` with its points set
            (their names and radii ``ρ_k`` are read here: build the barrier
            after :meth:`~torchcbf.robots.Manipulator.set_points`).
        spheres: obstacles ``(center (3,), radius > 0)``: a sequence (named
            ``sphere0``, ``sphere1``, …), a mapping ``name -> (center,
            radius)``, or tensors ``(centers (M, 3), radii (M,))``.
        half_spaces: ``(normal (3,), offset)`` for ``n·p ≥ offset`` (a table
            of height ``z_0``: ``((0, 0, 1), z_0)``; the normal is scaled to
            unit length, the offset with it), as a sequence (``plane0``, …), a
            mapping ``name -> (normal, offset)`` or tensors ``((H, 3), (H,))``.
        joint_limits: add the rows of every finite joint limit.
        joint_margin: the joint limits shrunk by this (≥ 0).
        name: label for messages.

    Attributes:
        row_names: the ``K`` row names, ``"<point>|<obstacle>"`` and
            ``"q<i>_max"`` / ``"q<i>_min"``.
        num_rows: ``K``.

    Raises:
        NonFiniteError: NaN or inf in an obstacle (named).
        ConfigurationError: a radius ≤ 0, a zero normal, obstacles but no
            points on the robot, no row at all, a bad ``joint_margin``.
        ShapeError: a centre or normal not of shape (3,).

    The start state is checked by :meth:`check_start`, which a constraint
    method also runs on its first validated call. A row that the input
    cannot change (a point on link 1 against the table: ``L_g ψ_1 = 0``)
    reads ``0·u ≥ b`` up to rounding: scaled to unit norm, its direction is
    rounding noise and ``|b|`` huge; like the exact row it holds for every
    ``u`` when ``b < 0`` and for none when ``b > 0``. Leave such pairs out of
    a scene when they are known.

    Example:
        Two points on a UR5e, one sphere, a table at ``z = -0.5`` and the
        joint limits (the UR5e's are finite: 12 rows):

        >>> import torch
        >>> from torchcbf.robots import UR5e
        >>> from torchcbf.barriers import CellBarrier
        >>> arm = UR5e(points=["flange", ("forearm", (-0.2, 0.0, 0.0))])
        >>> cell = CellBarrier(
        ...     arm, spheres=[([0.5, 0.3, 0.2], 0.1)],
        ...     half_spaces={"table": ((0.0, 0.0, 1.0), -0.5)}, joint_limits=True)
        >>> cell.num_rows, cell.row_names[:2], cell.row_names[4]
        (16, ('flange|sphere0', 'forearm@-0.2,0,0|sphere0'), 'q0_max')
        >>> x = torch.zeros(3, 12, dtype=torch.float64)
        >>> cell(x).shape
        torch.Size([3, 16])
        >>> h, dh, dhd = cell.analytic_terms(arm.second_order_terms(x), x[:, :6], x[:, 6:])
        >>> dh.shape
        torch.Size([3, 16, 6])
        >>> cell.check_start(x)  # no point inside an obstacle
    """

    def __init__(
        self,
        robot,
        *,
        spheres=(),
        half_spaces=(),
        joint_limits: bool = False,
        joint_margin: float = 0.0,
        name: str = "cell",
    ) -> None:
        super().__init__(relative_degree=2, name=name, position_only=True)
        self.robot = robot
        s_names, centers, radii = _spheres(spheres)
        p_names, normals, offsets = _half_spaces(half_spaces)
        nq = int(robot.nq)
        j_names, S, c = (
            _joint_rows(robot, float(joint_margin))
            if joint_limits
            else ([], torch.zeros(0, nq, dtype=torch.float64), torch.zeros(0))
        )
        points = tuple(map(str, getattr(robot, "point_names", ())))
        if (s_names or p_names) and not points:
            raise ConfigurationError(
                f"barrier `{name}`: obstacles were given but {type(robot).__name__} "
                f"has no points; build it with points=robot.collision_points() "
                f"(or call robot.set_points) first"
            )
        self.point_names = points
        self.register_buffer("point_radii", robot.point_radii.detach().clone())
        self.register_buffer("centers", centers)
        self.register_buffer("radii", radii)
        self.register_buffer("normals", normals)
        self.register_buffer("offsets", offsets)
        self.register_buffer("joint_rows", S)
        self.register_buffer("joint_consts", c.to(torch.float64))
        self.row_names = (
            tuple(f"{p}|{o}" for p in points for o in s_names)
            + tuple(f"{p}|{o}" for p in points for o in p_names)
            + tuple(j_names)
        )
        self.num_rows = len(self.row_names)
        if self.num_rows == 0:
            raise ConfigurationError(
                f"barrier `{name}` has no rows: give spheres, half_spaces or "
                f"joint_limits=True"
            )

    # ------------------------------------------------------------- values
    def _buffers_as(self, like: torch.Tensor):
        kw = {"dtype": like.dtype, "device": like.device}
        return (
            self.point_radii.to(**kw),
            self.centers.to(**kw),
            self.radii.to(**kw),
            self.normals.to(**kw),
            self.offsets.to(**kw),
        )

    def _geometric(self, p: torch.Tensor, J=None, v=None, dv_dq=None):
        """Sphere and half-space rows at the points ``p`` `(..., Kp, 3)`:
        ``h`` `(..., R)` and, given the points' ``J``, ``v``, ``dv_dq``,
        ``∇_q h`` and ``∂ḣ/∂q`` `(..., R, nq)`."""
        rho, C, r, N, d = self._buffers_as(p)
        batch, hs, dhs, dhds = p.shape[:-2], [], [], []
        if C.shape[0]:
            diff = p.unsqueeze(-2) - C  # (..., Kp, M, 3)
            reach = rho.unsqueeze(-1) + r  # (Kp, M)
            hs.append((_dot3(diff, diff) - reach * reach).flatten(-2))
            if J is not None:  # ∇h = 2 Jᵀd, ∂ḣ/∂q_i = 2 J_i·v + 2 d·∂v/∂q_i
                d_, J_ = (
                    diff.unsqueeze(-2),
                    J.unsqueeze(-3),
                )  # (..., Kp, M, 1, 3), (..., Kp, 1, nq, 3)
                Jv = _dot3(J, v.unsqueeze(-2)).unsqueeze(-2)  # (..., Kp, 1, nq)
                dh = 2.0 * _dot3(J_, d_)  # (..., Kp, M, nq)
                dhd = 2.0 * (Jv + _dot3(dv_dq.unsqueeze(-3), d_))
                dhs.append(dh.flatten(-3, -2))
                dhds.append(dhd.flatten(-3, -2))
        if N.shape[0]:
            hs.append((_dot3(p.unsqueeze(-2), N) - d - rho.unsqueeze(-1)).flatten(-2))
            if J is not None:  # ∇h = J n, ∂ḣ/∂q_i = n·∂v/∂q_i
                n_ = N.unsqueeze(-2)  # (H, 1, 3)
                dhs.append(_dot3(J.unsqueeze(-3), n_).flatten(-3, -2))
                dhds.append(_dot3(dv_dq.unsqueeze(-3), n_).flatten(-3, -2))
        if not hs:
            return p.new_zeros(*batch, 0), None, None
        h = torch.cat(hs, -1)
        if J is None:
            return h, None, None
        return h, torch.cat(dhs, -2), torch.cat(dhds, -2)

    def _joints(self, q: torch.Tensor) -> torch.Tensor:
        S = self.joint_rows.to(dtype=q.dtype, device=q.device)
        return q @ S.T + self.joint_consts.to(dtype=q.dtype, device=q.device)

    def barrier(self, x: torch.Tensor) -> torch.Tensor:
        """``h(x)`` `(..., K)` from the points' positions (differentiable)."""
        q = x[..., : self.robot.nq]
        h, _, _ = self._geometric(self._positions(q))
        return torch.cat([h, self._joints(q)], -1)

    def _positions(self, q: torch.Tensor) -> torch.Tensor:
        if not self.point_names:
            return q.new_zeros(*q.shape[:-1], 0, 3)
        p = self.robot.point_positions(q)
        self._check_points(p)
        return p

    def _check_points(self, p: torch.Tensor) -> None:
        if p.shape[-2] != len(self.point_names):
            raise ConfigurationError(
                f"barrier `{self.name}` was built for {len(self.point_names)} "
                f"points, but the robot now has {p.shape[-2]}; build the barrier "
                f"again after set_points"
            )

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        """``h(x)``: `(..., n)` -> `(..., K)`."""
        check_tensor(x, "x")
        h = self.barrier(x)
        want = (*x.shape[:-1], self.num_rows)
        if tuple(h.shape) != want:
            raise ShapeError(
                f"barrier `{self.name}`: expected h(x) of shape {want}, got "
                f"{tuple(h.shape)}"
            )
        return h

    # ----------------------------------------------------------- analytic
    def analytic_applies(self, system) -> bool:
        """The analytic chain applies on the robot this barrier was built on."""
        return system is self.robot

    def analytic_terms(self, terms, q, qd):
        """``(h, ∇_q h, ∂ḣ/∂q)`` `(..., K)`, `(..., K, nq)`, `(..., K, nq)`
        from ``terms.points`` (sphere and half-space rows) and ``q`` (joint
        rows: ``∇_q h = ±e_i``, ``∂ḣ/∂q = 0``)."""
        hs, dhs, dhds = [], [], []
        if self.point_names:
            pts = terms.points
            if pts is None:
                raise ConfigurationError(
                    f"barrier `{self.name}` needs the robot's points, but its "
                    f"second_order_terms carry none (were they removed?)"
                )
            self._check_points(pts.p)
            h, dh, dhd = self._geometric(pts.p, pts.J, pts.v, pts.dv_dq)
            if dh is not None:
                hs, dhs, dhds = [h], [dh], [dhd]
        S = self.joint_rows.to(dtype=q.dtype, device=q.device)
        if S.shape[0]:
            dh = S.expand(*q.shape[:-1], *S.shape)
            hs.append(self._joints(q))
            dhs.append(dh)
            dhds.append(torch.zeros_like(dh))
        return torch.cat(hs, -1), torch.cat(dhs, -2), torch.cat(dhds, -2)

    # -------------------------------------------------------------- start
    def check_start(self, x0: torch.Tensor, *, show: int = 5) -> None:
        """Raise unless every row is ≥ 0 at the states ``x0`` `(..., n)`: no
        obstacle holds a point's sphere, no point is beyond a half-space, no
        joint is outside its (shrunk) limits.

        Raises:
            ConfigurationError: naming the ``show`` worst rows and their
                ``h``, and at how many states.
        """
        with torch.no_grad():
            h = self(x0.detach())
        bad = h < 0
        if not bool(bad.any()):
            return
        worst = h.reshape(-1, self.num_rows).amin(0)
        order = [i for i in worst.argsort().tolist() if worst[i] < 0][:show]
        rows = ", ".join(
            f"{self.row_names[i]} (h = {float(worst[i]):.3g})" for i in order
        )
        states = int(bad.reshape(-1, self.num_rows).any(-1).sum())
        raise ConfigurationError(
            f"barrier `{self.name}`: the start is outside the safe set at {states} "
            f"state(s), {int(bad.sum())} row(s) < 0: {rows}; an obstacle holds a "
            f"point of the arm (or a joint is beyond its limit): move the obstacle "
            f"or the start"
        )

    def extra_repr(self) -> str:
        return (
            f"name={self.name!r}, rows={self.num_rows} ({len(self.point_names)} "
            f"points, {self.centers.shape[0]} spheres, {self.normals.shape[0]} "
            f"half-spaces, {self.joint_rows.shape[0]} joint limits)"
        )
