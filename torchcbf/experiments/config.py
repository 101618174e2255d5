"""The paper's Franka scenario as one validated config object.

Every value of the experiment (obstacle, gains, GP settings, trajectory, the
methods to compare) lives here; nothing else in the pipeline hard-codes them.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field, replace

from torchcbf.errors import ConfigurationError

METHOD_KINDS = ("nominal", "hocbf", "gp-hocbf", "gp-rhocbf", "issf-hocbf", "gp-p-hocbf")
EPSILON_KINDS = ("exp", "bounded-exp")


@dataclass(frozen=True)
class MethodSpec:
    """One controller to run.

    Args:
        label: name in metrics and figures.
        kind: one of ``METHOD_KINDS`` (``"nominal"`` = no filter).
        lam: λ of ``ε(ψ) = ε_0 exp(−λψ)`` (ε methods only).
        shrink_order: GP-P-HOCBF shrink order ``s`` (``None`` = ``m − 1``).
        epsilon: ``"exp"`` or ``"bounded-exp"`` (``ε_min + (ε_0 − ε_min) exp(−λψ)``).
        eps_min: ``ε_min`` of the bounded variant.

    Example:
        >>> from torchcbf.experiments.config import MethodSpec
        >>> spec = MethodSpec("gp-p-hocbf s=1 lam=10", "gp-p-hocbf", lam=10.0,
        ...                   shrink_order=1)
        >>> spec.kind, spec.lam, spec.shrink_order, spec.epsilon
        ('gp-p-hocbf', 10.0, 1, 'exp')
        >>> spec.own_filter(None, None, None, 0.1) is None  # build_filter builds it
        True
        >>> MethodSpec("mine", "mpc")
        Traceback (most recent call last):
        ...
        torchcbf.errors.ConfigurationError: unknown method kind `kind`='mpc'; ...
    """

    label: str
    kind: str
    lam: float = 0.0
    shrink_order: int | None = None
    epsilon: str = "exp"
    eps_min: float = 0.1

    def __post_init__(self) -> None:
        if self.kind not in METHOD_KINDS:
            raise ConfigurationError(
                f"unknown method kind `kind`={self.kind!r}; expected one of {METHOD_KINDS}"
            )
        if self.epsilon not in EPSILON_KINDS:
            raise ConfigurationError(
                f"unknown `epsilon`={self.epsilon!r}; expected one of {EPSILON_KINDS}"
            )
        if not self.lam >= 0.0:
            raise ConfigurationError(f"expected `lam` >= 0, got {self.lam}")

    def own_filter(self, config, panda, gp, eta_bar, center=None):
        """The filter of a method that builds its own (e.g. the tuned method,
        whose parameters come from a file), or ``None``: then
        :func:`~torchcbf.experiments.franka.build_filter` builds it from the
        fields above."""
        return None


def _default_methods() -> tuple[MethodSpec, ...]:
    methods = [
        MethodSpec("nominal", "nominal"),
        MethodSpec("hocbf", "hocbf"),
        MethodSpec("gp-hocbf", "gp-hocbf"),
        MethodSpec("gp-rhocbf", "gp-rhocbf"),
        MethodSpec("issf-hocbf", "issf-hocbf"),
        MethodSpec("gp-p-hocbf lam=0", "gp-p-hocbf", lam=0.0, shrink_order=1),
        MethodSpec(
            "gp-p-hocbf lam=100 (as printed)", "gp-p-hocbf", lam=100.0, shrink_order=1
        ),
        MethodSpec(
            "gp-p-hocbf lam=100 bounded eps_min=0.1",
            "gp-p-hocbf",
            lam=100.0,
            shrink_order=1,
            epsilon="bounded-exp",
            eps_min=0.1,
        ),
    ]
    methods += [
        MethodSpec(f"gp-p-hocbf s=1 lam={lam:g}", "gp-p-hocbf", lam=lam, shrink_order=1)
        for lam in (5.0, 10.0, 15.0)
    ]
    methods += [
        MethodSpec(f"gp-p-hocbf s=0 lam={lam:g}", "gp-p-hocbf", lam=lam, shrink_order=0)
        for lam in (0.0, 20.0, 40.0, 60.0, 80.0)
    ]
    return tuple(methods)


def _default_exploration() -> tuple[MethodSpec, ...]:
    """Filters that drive the second round of GP data collection."""
    return (
        MethodSpec("explore nominal", "nominal"),
        MethodSpec("explore gp-p-hocbf lam=0", "gp-p-hocbf", lam=0.0, shrink_order=1),
        MethodSpec(
            "explore bounded",
            "gp-p-hocbf",
            lam=100.0,
            shrink_order=1,
            epsilon="bounded-exp",
            eps_min=0.1,
        ),
        MethodSpec("explore gp-rhocbf", "gp-rhocbf"),
        MethodSpec("explore s=0 lam=40", "gp-p-hocbf", lam=40.0, shrink_order=0),
    )


QUICK_LABELS = (
    "nominal",
    "hocbf",
    "gp-rhocbf",
    "gp-p-hocbf lam=0",
    "gp-p-hocbf lam=100 (as printed)",
    "gp-p-hocbf lam=100 bounded eps_min=0.1",
    "gp-p-hocbf s=1 lam=10",
)


@dataclass(frozen=True)
class FrankaScenario:
    """The paper's Section V experiment, with our documented choices.

    Paper values: obstacle, radius, ``q(0)``, 1 ms sampling, ``α_1 = 5h``,
    ``α_2 = 10ψ_1``, ``ε_0 = 1``, ``λ ∈ {0, 100}``, GP ``l = 1``, ``M = 400``,
    ``σ_v = 0.02``, disturbance ``0.2 (C q' + G)``.

    Our choices (the paper does not give them): the reference is
    ``q_d(t) = q0 + overshoot · s(t) (q_mid − q0)`` with a quintic ``s`` over
    ``duration`` seconds, ``q_mid`` a constant joint configuration (rounded to
    4 decimals) whose TCP lies within 5e-5 m of the obstacle centre (3.1e-5 m;
    tested in ``tests/experiments/test_q_mid.py``; it was found once by a
    position-only inverse-kinematics solve that is not part of the package); the nominal is computed-torque PD ``M(q)(q̈_d − K_p e −
    K_d ė − μ(x)) + C q' + G`` with the GP mean ``μ`` as compensation; the RKHS
    bound ``B`` is the data-driven estimate times ``rkhs_safety_factor`` unless
    ``rkhs_bound`` is given; GP data come from ``collection_rounds`` episodes
    (round 1: the uncompensated nominal on ``collection_envs`` perturbed
    references; round 2: the ``exploration_methods`` filters driven by a
    provisional GP), leaving out transitions within ``collection_limit_margin``
    of a joint limit (MuJoCo's limit forces are not part of δ); the operating
    region for ``η̄_D`` is the tube of ``region_radius`` (rad, rad/s) around every
    visited state. ``torque_scale`` scales the Panda's torque limits (claim 4
    with tighter bounds).

    Example:
        >>> from torchcbf.experiments.config import FrankaScenario
        >>> config = FrankaScenario()
        >>> config.obstacle_center, config.obstacle_radius, config.alphas
        ((0.295, 0.038, 0.458), 0.02, (5.0, 10.0))
        >>> len(config.methods), config.methods[0].label
        (16, 'nominal')
        >>> quick = config.quick(horizon=1.0)  # fewer methods and rollouts
        >>> len(quick.methods), quick.horizon, quick.collection_envs
        (7, 1.0, 6)
        >>> FrankaScenario(obstacle_radius=0.0)
        Traceback (most recent call last):
        ...
        torchcbf.errors.ConfigurationError: expected `obstacle_radius` > 0, got 0.0
    """

    obstacle_center: tuple[float, float, float] = (0.295, 0.038, 0.458)
    obstacle_radius: float = 0.02
    q0: tuple[float, ...] = (
        0.0,
        -math.pi / 4,
        0.0,
        -3 * math.pi / 4,
        0.0,
        3 * math.pi / 4,
        math.pi / 4,
    )
    # A constant, not computed at run time: a joint configuration whose TCP site
    # is at the obstacle centre to within 5e-5 m (see the class docstring).
    q_mid: tuple[float, ...] = (
        0.0658,
        -1.1579,
        0.0648,
        -2.7427,
        0.0222,
        2.0191,
        0.7854,
    )
    overshoot: float = 1.5
    duration: float = 4.0
    horizon: float = 4.0
    kp: float = 30.0
    kd: float = 15.0
    alphas: tuple[float, float] = (5.0, 10.0)
    eps0: float = 1.0
    disturbance_scale: float = 0.2
    torque_scale: float = 1.0
    # GP
    gp_points: int = 400
    noise_bound: float = 0.02
    lengthscale: float = 1.0
    rkhs_bound: float | None = None
    rkhs_safety_factor: float = 2.0
    collection_envs: int = 12
    collection_target_std: float = 0.1
    collection_overshoot_range: tuple[float, float] = (0.7, 1.6)
    collection_limit_margin: float = 0.01
    collection_rounds: int = 3
    region_radius: float = 0.05
    exploration_methods: tuple[MethodSpec, ...] = field(
        default_factory=_default_exploration
    )
    seed: int = 0
    methods: tuple[MethodSpec, ...] = field(default_factory=_default_methods)

    def __post_init__(self) -> None:
        if len(self.q0) != 7 or len(self.q_mid) != 7:
            raise ConfigurationError("expected `q0` and `q_mid` of length 7")
        for name in (
            "obstacle_radius",
            "duration",
            "horizon",
            "noise_bound",
            "lengthscale",
            "torque_scale",
            "eps0",
        ):
            if not getattr(self, name) > 0:
                raise ConfigurationError(
                    f"expected `{name}` > 0, got {getattr(self, name)}"
                )
        if self.gp_points < 1:
            raise ConfigurationError(f"expected `gp_points` >= 1, got {self.gp_points}")
        labels = [m.label for m in self.methods]
        if len(set(labels)) != len(labels):
            raise ConfigurationError("method labels in `methods` must be unique")

    def quick(self, horizon: float = 3.0) -> FrankaScenario:
        """A short run: fewer methods and collection rollouts, ``horizon`` seconds."""
        keep = tuple(m for m in self.methods if m.label in QUICK_LABELS)
        return replace(
            self,
            methods=keep,
            horizon=horizon,
            collection_envs=6,
            exploration_methods=self.exploration_methods[:3],
        )
