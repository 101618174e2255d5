"""The cluttered Panda scene: the whole arm kept out of sphere obstacles and a table.

Seven spheres on the arm (the capsule centres of links 3–7 and the hand with
each capsule's radius, and one sphere covering both fingers) against ``M ≤ 6``
sphere obstacles and the table half-space ``z ≥ z_t``, plus the 14 joint
limits: ``K = 7 (M + 1) + 14 ≤ 63`` rows of one
:class:`~torchcbf.barriers.CellBarrier` (the exact QP takes up to 64). The
reference is a joint-space quintic from the paper's ``q(0)`` to a pose whose
fingertips are 1 cm below the table top, past the obstacles placed on its path.
Links 1 and 2 (near the base) are not rows: the scene keeps every obstacle out
of the ball they can sweep (:data:`BASE_BALL`); the geometric check
(:func:`link_clearance`) still measures them.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field

import mujoco
import numpy as np
import torch

from torchcbf._validation import check_finite
from torchcbf.barriers import CellBarrier
from torchcbf.errors import ConfigurationError, NonFiniteError, ShapeError
from torchcbf.experiments.evaluation_methods import EVALUATION_METHODS
from torchcbf.robots import Panda
from torchcbf.robots.manipulator import PointSet
from torchcbf.sim import QuinticReference

__all__ = [
    "BASE_BALL",
    "CLUTTER_METHODS",
    "ClutterEpisodes",
    "ClutterRandomisation",
    "ClutterScenario",
    "GUARDED_BODIES",
    "MAX_OBSTACLES",
    "check_scene",
    "clutter_panda",
    "clutter_reference",
    "draw_clutter",
    "arm_sphere_positions",
    "link_clearance",
    "mujoco_arm_spheres",
    "scene_cell",
    "set_episode_obstacles",
]

F64 = torch.float64
# Bodies whose collision capsule is guarded by a row (its centre, its radius).
GUARDED_BODIES = ("link3", "link4", "link5", "link6", "link7", "hand")
# One sphere over both finger capsules (centres 2 cm apart, radius 1 cm): centred
# between them in the hand frame, radius 1 + 1 cm.
FINGERS = ("fingers", "hand", (0.0, 0.0, 0.0784), 0.02)
# Links 1 and 2 sweep at most this ball (centre, radius) [m]: joint 2's centre
# and the reach of their capsule spheres (0.095 m off it, radius 0.06 m).
BASE_BALL = ((0.0, 0.0, 0.333), 0.155)
# 7 points × (M + 1 table) + 14 joint rows ≤ EXACT_MAX_ROWS = 64.
MAX_OBSTACLES = 6
# The paper's five constraint methods and the unfiltered nominal (names of
# ``torchcbf.experiments.evaluation_methods.EVALUATION_METHODS``).
CLUTTER_METHODS = (
    "nominal",
    "hocbf",
    "gp-hocbf",
    "gp-rhocbf",
    "issf-hocbf",
    "gp-p-hocbf-lam0",
)

_Q0 = (0.0, -math.pi / 4, 0.0, -3 * math.pi / 4, 0.0, 3 * math.pi / 4, math.pi / 4)
# Fingertip sphere centre at (0.45, 0.35, 0.0), hand pointing down (a one-off
# position-only IK solve, rounded to 4 decimals; tests/experiments/test_clutter.py
# checks the pose).
_Q_GOAL = (0.5248, 0.7259, 0.1147, -2.0597, -0.2132, 2.7747, 0.7854)
# Six obstacles on the reference's path (centre [m], radius [m]).
_OBSTACLES = (
    ((0.44, 0.08, 0.64), 0.04),
    ((0.53, 0.10, 0.50), 0.05),
    ((0.46, 0.16, 0.53), 0.04),
    ((0.56, 0.26, 0.25), 0.05),
    ((0.37, 0.21, 0.42), 0.05),
    ((0.47, 0.25, 0.36), 0.04),
)


@dataclass(frozen=True)
class ClutterRandomisation:
    """How ``torchcbf evaluate --scene clutter`` draws each episode's clutter.

    Obstacle ``j`` of an episode: a guarded point from ``near`` and a path
    fraction ``s ~ U(path_range)`` are drawn, the centre is that point's
    position on the reference at ``s`` plus ``N(0, offset_std²)`` per axis and
    the radius ``U(radius_range)``. A draw is redrawn (up to ``max_tries``
    times per obstacle) while it comes within ``start_clearance`` of an arm
    sphere at ``q(0)``, within ``start_clearance`` of :data:`BASE_BALL`, or its
    bottom is below ``table_gap`` above the table.

    Example:
        >>> from torchcbf.experiments.clutter import ClutterRandomisation
        >>> ClutterRandomisation().radius_range
        (0.035, 0.07)
        >>> ClutterRandomisation(radius_range=(0.05, 0.01))
        Traceback (most recent call last):
        ...
        torchcbf.errors.ConfigurationError: expected `radius_range` (lo, hi) with 0 < lo <= hi, got (0.05, 0.01)
    """

    path_range: tuple[float, float] = (0.15, 0.95)
    offset_std: float = 0.03
    radius_range: tuple[float, float] = (0.035, 0.07)
    near: tuple[str, ...] = ("link5", "link6", "link7", "hand", "fingers")
    start_clearance: float = 0.05
    table_gap: float = 0.02
    max_tries: int = 1000

    def __post_init__(self) -> None:
        lo, hi = self.path_range
        if not 0.0 <= lo <= hi <= 1.0:
            raise ConfigurationError(
                f"expected `path_range` within [0, 1], got {self.path_range}"
            )
        lo, hi = self.radius_range
        if not 0.0 < lo <= hi:
            raise ConfigurationError(
                f"expected `radius_range` (lo, hi) with 0 < lo <= hi, got "
                f"{self.radius_range}"
            )
        for name in ("offset_std", "start_clearance", "table_gap"):
            v = getattr(self, name)
            if not (math.isfinite(v) and v >= 0.0):
                raise ConfigurationError(f"expected `{name}` finite and >= 0, got {v}")
        if self.max_tries < 1:
            raise ConfigurationError(f"expected `max_tries` >= 1, got {self.max_tries}")
        if not self.near:
            raise ConfigurationError("expected at least one point name in `near`")


def _check_obstacles(obstacles) -> None:
    if not 1 <= len(obstacles) <= MAX_OBSTACLES:
        raise ConfigurationError(
            f"expected 1 to {MAX_OBSTACLES} `obstacles` (7 arm spheres x (M + 1) + "
            f"14 joint rows <= 64, the exact QP's limit), got {len(obstacles)}"
        )
    for i, ob in enumerate(obstacles):
        if len(ob) != 2 or len(ob[0]) != 3:
            raise ShapeError(
                f"expected `obstacles[{i}]` as ((x, y, z), radius), got {ob!r}"
            )
        values = [*map(float, ob[0]), float(ob[1])]
        if not all(math.isfinite(v) for v in values):
            raise NonFiniteError(f"`obstacles[{i}]` holds NaN/inf: {ob!r}")
        if not values[3] > 0.0:
            raise ConfigurationError(
                f"expected `obstacles[{i}]` radius > 0, got {values[3]}"
            )


@dataclass(frozen=True)
class ClutterScenario:
    """The cluttered scene: obstacles, table, reference, gains, GP settings.

    Args:
        obstacles: ``((x, y, z), radius)`` of 1 to 6 spheres (the reproduction's
            scene; the evaluation draws its own with ``randomisation``).
        table_height: ``z_t`` of the table top; the arm stays in ``z ≥ z_t``.
        q0, q_goal: start and goal joint positions of the quintic reference.
        duration: seconds of the move; ``horizon``: seconds simulated.
        dt: simulation and control step [s].
        kp, kd: computed-torque PD gains; ``alphas``: the class-K gains.
        eps0: ``ε_0`` of the ε methods (constant ε: ISSf-HOCBF).
        disturbance_scale: ``c`` of ``τ_d = c (C q' + G)``.
        torque_scale: scales the Panda's torque limits.
        joint_margin: the joint-limit rows' margin [rad].
        gp_points, noise_bound, lengthscale, rkhs_safety_factor,
        collection_envs, collection_target_std, region_radius: as in
            :class:`~torchcbf.experiments.config.FrankaScenario`, for this
            scene's reference.
        explore_episodes: randomised episodes of GP-P-HOCBF (with a
            provisional GP) whose transitions join the GP data.
        methods: names from ``EVALUATION_METHODS`` (default the five methods
            and the nominal).
        randomisation: how the evaluation draws clutter.
        seed: seed of the GP data and the exploration's clutter.

    Example:
        >>> from torchcbf.experiments.clutter import ClutterScenario
        >>> scene = ClutterScenario()
        >>> len(scene.obstacles), scene.num_rows, scene.table_height
        (6, 63, 0.0)
        >>> ClutterScenario(obstacles=(((0.4, float("nan"), 0.3), 0.05),))
        Traceback (most recent call last):
        ...
        torchcbf.errors.NonFiniteError: `obstacles[0]` holds NaN/inf: ((0.4, nan, 0.3), 0.05)
    """

    obstacles: tuple = _OBSTACLES
    table_height: float = 0.0
    q0: tuple[float, ...] = _Q0
    q_goal: tuple[float, ...] = _Q_GOAL
    duration: float = 2.0
    horizon: float = 2.4
    dt: float = 0.004
    kp: float = 30.0
    kd: float = 15.0
    alphas: tuple[float, float] = (5.0, 10.0)
    eps0: float = 1.0
    disturbance_scale: float = 0.2
    torque_scale: float = 1.0
    joint_margin: float = 0.05
    gp_points: int = 400
    noise_bound: float = 0.02
    lengthscale: float = 1.0
    rkhs_safety_factor: float = 2.0
    collection_envs: int = 12
    collection_target_std: float = 0.1
    region_radius: float = 0.05
    explore_episodes: int = 0
    methods: tuple[str, ...] = CLUTTER_METHODS
    randomisation: ClutterRandomisation = field(default_factory=ClutterRandomisation)
    seed: int = 0

    def __post_init__(self) -> None:
        _check_obstacles(self.obstacles)
        if len(self.q0) != 7 or len(self.q_goal) != 7:
            raise ConfigurationError("expected `q0` and `q_goal` of length 7")
        for name in ("duration", "horizon", "dt", "kp", "kd", "eps0", "noise_bound"):
            v = getattr(self, name)
            if not (math.isfinite(v) and v > 0):
                raise ConfigurationError(f"expected `{name}` > 0, got {v}")
        for name in ("lengthscale", "torque_scale"):
            if not getattr(self, name) > 0:
                raise ConfigurationError(
                    f"expected `{name}` > 0, got {getattr(self, name)}"
                )
        if not math.isfinite(self.table_height):
            raise NonFiniteError(f"`table_height` is {self.table_height}")
        if self.gp_points < 1 or self.collection_envs < 1 or self.explore_episodes < 0:
            raise ConfigurationError(
                "expected `gp_points` >= 1, `collection_envs` >= 1 and "
                "`explore_episodes` >= 0"
            )
        # the tuned parameters are the Panda scenario's, not the clutter's
        allowed = [m for m in EVALUATION_METHODS if m != "gp-p-hocbf-tuned"]
        bad = [m for m in self.methods if m not in allowed]
        if bad or not self.methods:
            raise ConfigurationError(
                f"expected `methods` from {', '.join(allowed)} (gp-p-hocbf-tuned "
                f"is tuned for the paper's scene only), got "
                f"{', '.join(self.methods) or 'none'}"
            )

    @property
    def num_rows(self) -> int:
        """``K = 7 (M + 1) + 14``."""
        return (len(GUARDED_BODIES) + 1) * (len(self.obstacles) + 1) + 14

    def obstacle_tensors(self) -> tuple[torch.Tensor, torch.Tensor]:
        """``centers`` `(M, 3)` and ``radii`` `(M,)` of :attr:`obstacles`."""
        c = torch.tensor([ob[0] for ob in self.obstacles], dtype=F64)
        return c, torch.tensor([float(ob[1]) for ob in self.obstacles], dtype=F64)


def clutter_panda() -> Panda:
    """A Panda with the scene's seven guarded spheres as its points
    (:data:`GUARDED_BODIES`' capsule centres and the fingers' sphere)."""
    panda = Panda()
    ps = panda.collision_points(per_link=1)
    keep = [i for i, (body, _) in enumerate(ps.points) if body in GUARDED_BODIES]
    if [ps.points[i][0] for i in keep] != list(GUARDED_BODIES):
        raise ConfigurationError(
            f"the Panda model's collision geoms do not match {GUARDED_BODIES}"
        )
    name, body, offset, radius = FINGERS
    points = PointSet(
        tuple(GUARDED_BODIES) + (name,),
        tuple(ps.points[i] for i in keep) + ((body, offset),),
        torch.cat([ps.radii[keep], torch.tensor([radius], dtype=F64)]),
    )
    return panda.set_points(points)


def clutter_reference(scenario: ClutterScenario) -> QuinticReference:
    """The quintic from ``q0`` to ``q_goal`` over ``duration`` (no overshoot)."""
    return QuinticReference(
        torch.tensor(scenario.q0, dtype=F64),
        torch.tensor(scenario.q_goal, dtype=F64),
        scenario.duration,
        overshoot=1.0,
    )


def scene_cell(
    scenario: ClutterScenario,
    panda: Panda,
    centers: torch.Tensor | None = None,
    radii: torch.Tensor | None = None,
) -> CellBarrier:
    """The scene's :class:`~torchcbf.barriers.CellBarrier` (``K`` rows).

    Args:
        scenario: the scene (table, joint margin, default obstacles).
        panda: from :func:`clutter_panda`.
        centers, radii: obstacles `(M, 3)`, `(M,)`, or one set per episode
            `(E, M, 3)`, `(E, M)` (see :func:`set_episode_obstacles`); default
            ``scenario.obstacles``.
    """
    if centers is None:
        centers, radii = scenario.obstacle_tensors()
    if radii is None:
        raise ConfigurationError("give `radii` with `centers`")
    first = (
        centers.reshape(-1, *centers.shape[-2:])[0],
        radii.reshape(-1, radii.shape[-1])[0],
    )
    cell = CellBarrier(
        panda,
        spheres=first,
        half_spaces={"table": ((0.0, 0.0, 1.0), scenario.table_height)},
        joint_limits=True,
        joint_margin=scenario.joint_margin,
        name="clutter",
    )
    if centers.dim() == 3:
        set_episode_obstacles(cell, centers, radii)
    return cell


def set_episode_obstacles(
    cell: CellBarrier, centers: torch.Tensor, radii: torch.Tensor
) -> None:
    """Give each of ``E`` states its own obstacles: ``centers`` `(E, M, 3)`,
    ``radii`` `(E, M)` (``M`` as the cell was built with). The cell's rows then
    take states `(E, n)`, element ``e`` against obstacles ``e``: the buffers
    become `(E, 1, M, 3)` and `(E, 1, M)`, which broadcast against the points
    `(E, K_p, 1, 3)` in the row formulas (tested against one cell per episode).

    Raises:
        ShapeError: shapes that do not match the cell; NonFiniteError: NaN/inf;
        ConfigurationError: a radius ≤ 0.
    """
    m = int(cell.centers.shape[-2])
    if centers.dim() != 3 or tuple(centers.shape[1:]) != (m, 3):
        raise ShapeError(
            f"expected `centers` of shape (E, {m}, 3), got {tuple(centers.shape)}"
        )
    if tuple(radii.shape) != tuple(centers.shape[:2]):
        raise ShapeError(
            f"expected `radii` of shape {tuple(centers.shape[:2])}, got "
            f"{tuple(radii.shape)}"
        )
    check_finite(centers, "centers")
    check_finite(radii, "radii")
    if not bool((radii > 0).all()):
        raise ConfigurationError("expected every obstacle radius in `radii` > 0")
    cell.centers = centers.to(F64).unsqueeze(-3).clone()
    cell.radii = radii.to(F64).unsqueeze(-2).clone()


@dataclass
class ClutterEpisodes:
    """``E`` episodes' obstacles: ``centers`` `(E, M, 3)`, ``radii`` `(E, M)`.

    Example:
        >>> import torch
        >>> from torchcbf.experiments.clutter import ClutterEpisodes
        >>> eps = ClutterEpisodes(torch.zeros(4, 6, 3), torch.full((4, 6), 0.05))
        >>> len(eps), len(eps.select(1, 3))
        (4, 2)
    """

    centers: torch.Tensor
    radii: torch.Tensor

    def __len__(self) -> int:
        return int(self.centers.shape[0])

    def select(self, start: int, stop: int) -> ClutterEpisodes:
        """Episodes ``start:stop``."""
        return ClutterEpisodes(self.centers[start:stop], self.radii[start:stop])


def check_scene(
    scenario: ClutterScenario, panda: Panda, episodes: ClutterEpisodes
) -> None:
    """Refuse a scene the run could not start from: an obstacle holding an
    arm sphere at ``q(0)`` (the cell's ``check_start``, naming the rows), an
    obstacle in the base ball that links 1–2 sweep, or ``q(0)`` in the table.

    Raises:
        ConfigurationError: naming the episode and obstacle.
    """
    cell = scene_cell(scenario, panda, episodes.centers, episodes.radii)
    x0 = torch.cat([torch.tensor(scenario.q0, dtype=F64), torch.zeros(7, dtype=F64)])
    cell.check_start(x0.expand(len(episodes), 14))
    c, r = torch.tensor(BASE_BALL[0], dtype=F64), BASE_BALL[1]
    gap = (episodes.centers - c).norm(dim=-1) - episodes.radii - r
    if bool((gap < 0).any()):
        e, j = (int(v) for v in torch.nonzero(gap < 0)[0])
        raise ConfigurationError(
            f"obstacle {j} of episode {e} reaches into the ball that links 1-2 "
            f"sweep (centre {BASE_BALL[0]}, radius {r} m), which has no rows: "
            f"move it {-float(gap[e, j]):.3f} m out"
        )


def _path_points(scenario: ClutterScenario, panda: Panda, n: int = 101):
    """Guarded points' positions along the reference `(n, 7, 3)`."""
    ref = clutter_reference(scenario)
    t = torch.linspace(0.0, scenario.duration, n, dtype=F64)
    q, _, _ = ref(t)
    with torch.no_grad():
        return panda.point_positions(q)


def _admissible(scenario, c, r, start_p, start_rho) -> bool:
    rnd = scenario.randomisation
    clear = (start_p - c).norm(dim=-1) - start_rho - r
    base = float((c - torch.tensor(BASE_BALL[0], dtype=F64)).norm()) - BASE_BALL[1] - r
    above = float(c[2]) - r - scenario.table_height
    return (
        float(clear.min()) >= rnd.start_clearance
        and base >= rnd.start_clearance
        and above >= rnd.table_gap
    )


def draw_clutter(
    n: int, scenario: ClutterScenario, panda: Panda, *, seed: int
) -> ClutterEpisodes:
    """``n`` episodes of ``M = len(scenario.obstacles)`` obstacles each, drawn as
    :class:`ClutterRandomisation` says (seeded: the same ``seed`` gives the same
    episodes).

    Raises:
        ConfigurationError: an obstacle found no admissible draw in
            ``max_tries``, or a name in ``near`` that is not a guarded point.
    """
    rnd = scenario.randomisation
    names = list(panda.point_names)
    unknown = [p for p in rnd.near if p not in names]
    if unknown:
        raise ConfigurationError(
            f"`randomisation.near` names {unknown}, not points of the scene {names}"
        )
    near = [names.index(p) for p in rnd.near]
    path = _path_points(scenario, panda)
    start_p, start_rho = path[0], panda.point_radii
    gen = torch.Generator().manual_seed(int(seed))
    m = len(scenario.obstacles)
    centers = torch.empty(n, m, 3, dtype=F64)
    radii = torch.empty(n, m, dtype=F64)
    lo, hi = rnd.path_range
    r_lo, r_hi = rnd.radius_range
    for e in range(n):
        for j in range(m):
            for _ in range(rnd.max_tries):
                u = torch.rand(3, generator=gen, dtype=F64)
                k = near[int(u[0] * len(near)) % len(near)]
                s = lo + (hi - lo) * float(u[1])
                c = path[round(s * (path.shape[0] - 1)), k] + rnd.offset_std * (
                    torch.randn(3, generator=gen, dtype=F64)
                )
                r = r_lo + (r_hi - r_lo) * float(u[2])
                if _admissible(scenario, c, r, start_p, start_rho):
                    centers[e, j], radii[e, j] = c, r
                    break
            else:
                raise ConfigurationError(
                    f"no admissible draw for obstacle {j} of episode {e} in "
                    f"{rnd.max_tries} tries: loosen `randomisation`"
                )
    return ClutterEpisodes(centers, radii)


# --------------------------------------------------------------- geometry
def mujoco_arm_spheres(model: mujoco.MjModel) -> tuple[list[int], np.ndarray]:
    """Geom ids and radii of the arm's capsules and spheres on moving bodies
    (the Panda: links 1–7, hand, both fingers), read from MuJoCo."""
    ids = [
        g
        for g in range(model.ngeom)
        if model.geom_type[g]
        in (mujoco.mjtGeom.mjGEOM_CAPSULE, mujoco.mjtGeom.mjGEOM_SPHERE)
        and model.body_weldid[model.geom_bodyid[g]] != 0
    ]
    return ids, model.geom_size[ids, 0].copy()


def arm_sphere_positions(
    model: mujoco.MjModel, q: torch.Tensor
) -> tuple[torch.Tensor, torch.Tensor]:
    """Centres `(..., G, 3)` (MuJoCo's ``geom_xpos`` after ``mj_kinematics``)
    and radii `(G,)` of the arm's spheres (:func:`mujoco_arm_spheres`) at
    joint positions ``q`` `(..., 7)`."""
    ids, rho = mujoco_arm_spheres(model)
    data = mujoco.MjData(model)
    qs = q.detach().reshape(-1, q.shape[-1]).to(F64).numpy()
    pos = np.empty((qs.shape[0], len(ids), 3))
    for i, qi in enumerate(qs):
        data.qpos[:] = qi
        mujoco.mj_kinematics(model, data)
        pos[i] = data.geom_xpos[ids]
    p = torch.from_numpy(pos).reshape(*q.shape[:-1], len(ids), 3)
    return p, torch.from_numpy(rho)


def link_clearance(
    model: mujoco.MjModel,
    q: torch.Tensor,
    centers: torch.Tensor,
    radii: torch.Tensor,
    table_height: float,
) -> tuple[torch.Tensor, torch.Tensor]:
    """Signed clearance of the arm's spheres from MuJoCo's own kinematics,
    independent of torchcbf's kinematics and barrier code.

    Each arm geom (:func:`mujoco_arm_spheres`) is the sphere of its radius at
    its centre (``geom_xpos`` after ``mj_kinematics``); clearance to obstacle
    ``j`` is ``‖p − c_j‖ − r_j − ρ`` and to the table ``p_z − z_t − ρ``.

    Args:
        model: the robot's MjModel.
        q: joint positions `(T, E, 7)`.
        centers, radii: per-episode obstacles `(E, M, 3)`, `(E, M)`.
        table_height: ``z_t``.

    Returns:
        ``obstacle`` `(T, E)` and ``table`` `(T, E)`: the smallest clearance of
        any arm sphere to any obstacle, and to the table (negative: inside).
    """
    obstacle, table = [], []
    c, r = centers.to(F64).unsqueeze(1), radii.to(F64).unsqueeze(1)  # (E, 1, M, ...)
    for qc in q.reshape(-1, *q.shape[-2:]).split(64):  # bounded memory over time
        p, rho = arm_sphere_positions(model, qc)  # (t, E, G, 3)
        d = (p.unsqueeze(-2) - c).norm(dim=-1) - r - rho.reshape(-1, 1)
        obstacle.append(d.flatten(-2).amin(-1))
        table.append((p[..., 2] - table_height - rho).amin(-1))
    shape = q.shape[:-1]
    return torch.cat(obstacle).reshape(shape), torch.cat(table).reshape(shape)
