"""The randomised Franka scenario: episodes drawn around it, one GP per group.

Episodes are split into ``G`` groups, one GP per group. Group ``g`` has its own
disturbance scale ``c_g`` (evenly spaced over ``scale_range``, :func:`gp_scales`),
its own data collection at that scale (seed ``seed + g``) and its own ``η̄_g``
(:func:`fit_gps`); every episode of the group runs with ``τ_d = c_g (C q' +
G)``, the function its GP learned. Each episode also perturbs the obstacle
centre (``N(0, σ_c²)`` per axis) and the initial joint positions (``N(0,
σ_q²)``) (:func:`draw_episodes`); the collections explore with obstacles and
``q(0)`` drawn from the same distributions (their own draws), so ``η̄_g`` is
taken over the region the episodes visit. ``scale_mode="independent"`` is the
stress test instead: each episode draws its scale from ``U[c_lo, c_hi]``
regardless of its GP's ``c_g``, which breaks the RKHS assumption by
construction.

The Monte-Carlo study (``torchcbf evaluate``) and the tuning both build on
this module.
"""

from __future__ import annotations

import dataclasses
import hashlib
import json
import math
from collections.abc import Sequence
from dataclasses import dataclass, replace
from pathlib import Path

import numpy as np
import torch

from torchcbf.errors import ConfigurationError
from torchcbf.experiments.config import FrankaScenario
from torchcbf.experiments.episodes import (
    Episodes,
    EvaluationController,
    quiet_divergence,
)
from torchcbf.experiments.franka import (
    collection_targets,
    fit_gp,
    gp_data_from_transitions,
    transitions_inside_limits,
)
from torchcbf.robots import Panda
from torchcbf.sim import ComputedTorquePD, MujocoLoop, QuinticReference

__all__ = [
    "COLLECTION_VARIATIONS",
    "SCALE_MODES",
    "Episodes",
    "GPModel",
    "Randomisation",
    "cache_path",
    "collect_group_transitions",
    "draw_episodes",
    "fit_group",
    "fit_gps",
    "gp_scales",
    "group_config",
    "load_cached",
]

# Exploration obstacle / q(0) draws per group and collection round (plus the
# unperturbed scenario) when collecting a group's GP data.
COLLECTION_VARIATIONS = 8
SCALE_MODES = ("per-gp", "independent")
# Bump when the collection procedure changes: cached transitions are keyed on it.
_COLLECTION_VERSION = 3  # 3: "auto" steps the collections with rollout


@dataclass(frozen=True)
class Randomisation:
    """How episodes are perturbed around the scenario.

    Args:
        center_std: ``σ_c`` [m] of the obstacle centre, per axis.
        scale_range: ``(c_lo, c_hi)``: the GP groups' disturbance scales are
            spread evenly over it (see :func:`gp_scales`).
        q0_std: ``σ_q`` [rad] of the initial joint positions.
        scale_mode: ``"per-gp"``: every episode runs at its GP group's training
            scale ``c_g`` (the GP learned that very disturbance);
            ``"independent"``: the stress test, each episode draws its scale from
            ``U[c_lo, c_hi]`` regardless of its GP (the RKHS assumption is
            broken by construction).

    Example:
        >>> from torchcbf.experiments.config import FrankaScenario
        >>> from torchcbf.experiments.randomisation import (
        ...     Randomisation, draw_episodes, gp_scales)
        >>> r = Randomisation(scale_range=(0.1, 0.3))
        >>> gp_scales(3, r).tolist()  # the groups' training scales c_g
        [0.1, 0.2, 0.3]
        >>> stress = Randomisation(scale_mode="independent")
        >>> eps = draw_episodes(3, 1, FrankaScenario(), stress, seed=0)
        >>> eps.gp_scale.tolist(), eps.scale.round(decimals=3).tolist()  # U[0.1, 0.3]
        ([0.2, 0.2, 0.2], [0.191, 0.135, 0.171])
        >>> Randomisation(scale_range=(0.3, 0.1))
        Traceback (most recent call last):
        ...
        torchcbf.errors.ConfigurationError: expected `scale_range` (lo, hi) ...
    """

    center_std: float = 0.015
    scale_range: tuple[float, float] = (0.1, 0.3)
    q0_std: float = 0.01
    scale_mode: str = "per-gp"

    def __post_init__(self) -> None:
        for name in ("center_std", "q0_std"):
            v = getattr(self, name)
            if not (math.isfinite(v) and v >= 0):
                raise ConfigurationError(f"expected `{name}` >= 0 and finite, got {v}")
        lo, hi = self.scale_range
        if not (math.isfinite(lo) and math.isfinite(hi) and 0 <= lo <= hi):
            raise ConfigurationError(
                f"expected `scale_range` (lo, hi) with 0 <= lo <= hi, got {self.scale_range}"
            )
        if self.scale_mode not in SCALE_MODES:
            raise ConfigurationError(
                f"expected `scale_mode` one of {SCALE_MODES}, got {self.scale_mode!r}"
            )


def gp_scales(n_groups: int, randomisation: Randomisation) -> torch.Tensor:
    """Training scales ``c_g`` of ``n_groups`` GPs, evenly spaced over
    ``scale_range`` (its midpoint for one group): `(G,)`."""
    lo, hi = randomisation.scale_range
    if n_groups == 1:
        return torch.tensor([(lo + hi) / 2], dtype=torch.float64)
    return torch.linspace(lo, hi, n_groups, dtype=torch.float64)


def draw_episodes(
    n: int,
    n_groups: int,
    scenario: FrankaScenario,
    randomisation: Randomisation,
    *,
    seed: int = 0,
) -> Episodes:
    """``n`` episodes in ``n_groups`` contiguous, near-equal GP groups.

    The centre, an independent ``U[c_lo, c_hi]`` scale and ``q(0)`` are drawn
    in that order from one seeded generator (so both scale modes see the same
    obstacles and starts); in the ``"per-gp"`` mode the scale is then replaced
    by the group's :func:`gp_scales`.
    """
    gen = torch.Generator().manual_seed(int(seed))
    f64 = torch.float64
    c0 = torch.tensor(scenario.obstacle_center, dtype=f64)
    q0 = torch.tensor(scenario.q0, dtype=f64)
    lo, hi = randomisation.scale_range
    center = c0 + randomisation.center_std * torch.randn(n, 3, generator=gen, dtype=f64)
    scale = lo + (hi - lo) * torch.rand(n, generator=gen, dtype=f64)
    q0s = q0 + randomisation.q0_std * torch.randn(n, 7, generator=gen, dtype=f64)
    group = torch.div(torch.arange(n) * n_groups, n, rounding_mode="floor")
    trained = gp_scales(n_groups, randomisation)[group]
    if randomisation.scale_mode == "per-gp":
        scale = trained.clone()
    return Episodes(center, scale, q0s, group, trained)


# ------------------------------------------------------------ GP data per group
@dataclass
class GPModel:
    """One group's GP, its ``η̄`` and where its data came from.

    What :func:`fit_gps` returns per group; ``(model.gp, model.eta_bar)`` is
    the pair that :class:`~torchcbf.experiments.episodes.EvaluationController`
    and the tuning take.

    Example:
        A record around a small 1-D GP (the real ones are fitted on collected
        Panda transitions):

        >>> import torch
        >>> from torchcbf.gp import DisturbanceGP, estimate_rkhs_bound
        >>> from torchcbf.experiments.randomisation import GPModel
        >>> x = torch.linspace(-1, 1, 20, dtype=torch.float64).unsqueeze(-1)
        >>> y = 0.2 * torch.sin(3 * x)
        >>> B = estimate_rkhs_bound(x, y, lengthscale=0.5, noise_bound=0.01)
        >>> gp = DisturbanceGP(x, y, lengthscale=0.5, noise_bound=0.01, rkhs_bound=B)
        >>> region = torch.linspace(-1, 1, 50, dtype=torch.float64).unsqueeze(-1)
        >>> model = GPModel(seed=0, scale=0.2, gp=gp,
        ...                 eta_bar=float(gp.max_error_bound(region)),
        ...                 rkhs_bound=gp.rkhs_bound.tolist(), transitions=20,
        ...                 region_states=50, cached=False)
        >>> round(model.eta_bar, 4), model.transitions, model.cached
        (0.0435, 20, False)
    """

    seed: int
    scale: float
    gp: object
    eta_bar: float
    rkhs_bound: list
    transitions: int
    region_states: int
    cached: bool


def group_config(scenario: FrankaScenario, scale: float, seed: int) -> FrankaScenario:
    """The scenario of one GP group: its disturbance scale and seed."""
    return replace(scenario, disturbance_scale=float(scale), seed=int(seed))


def _stream_seed(seed: int, stream: int) -> int:
    """A seed for an independent stream (``stream`` 1: collection draws)."""
    return int(np.random.SeedSequence([int(seed), int(stream)]).generate_state(1)[0])


def _explores(config: FrankaScenario) -> bool:
    return config.collection_rounds >= 2 and bool(config.exploration_methods)


def _collection_key(
    config: FrankaScenario, randomisation: Randomisation, variations: int, horizon
) -> str:
    """What a group's collected transitions depend on (and nothing else)."""
    explores = _explores(config)
    return json.dumps(
        {
            "version": _COLLECTION_VERSION,
            "scenario": dataclasses.asdict(config),
            "center_std": randomisation.center_std,
            "q0_std": randomisation.q0_std,
            "variations": variations if explores else None,
            "horizon": float(horizon) if explores else None,
        },
        sort_keys=True,
        default=str,
    )


def _variations(
    config: FrankaScenario, randomisation: Randomisation, n: int, seed: int
) -> tuple[torch.Tensor, torch.Tensor]:
    """``n`` obstacle centres `(n, 3)` and ``q(0)`` `(n, 7)` drawn like the
    episodes' (row 0: the unperturbed scenario)."""
    eps = draw_episodes(n, 1, config, randomisation, seed=seed)
    eps.center[0] = torch.tensor(config.obstacle_center, dtype=torch.float64)
    eps.q0[0] = torch.tensor(config.q0, dtype=torch.float64)
    return eps.center, eps.q0


def _env_transitions(panda: Panda, log, cols: torch.Tensor, margin: float):
    """``transitions_inside_limits`` of the environments ``cols`` of ``log``."""
    env_fields = ("q", "qd", "u_cmd", "u_applied", "clipped", "ee")
    sub = replace(
        log,
        **{f: getattr(log, f)[:, cols] for f in env_fields},
        diverged=log.diverged[cols],
        diverged_step=log.diverged_step[cols],
        final_q=log.final_q[cols],
        final_qd=log.final_qd[cols],
        disturbance_scale=log.disturbance_scale[cols],
        extras={},
    )
    return transitions_inside_limits(panda, sub, margin)


def _nominal_round(configs, panda: Panda, draws, stepper: str, progress: bool):
    """Collection round 1: the uncompensated nominal on each group's perturbed
    references, all groups in one batch (group ``g``: environments ``g n1 ..
    (g + 1) n1``). Returns per group ``[x, u, x_next]`` and ``dt``."""
    base = configs[0]
    n1 = base.collection_envs
    q0 = torch.tensor(base.q0, dtype=torch.float64)
    targets = torch.cat([collection_targets(c) for c in configs])
    starts = torch.cat([d[1][:n1] for d in draws])
    scales = torch.tensor([c.disturbance_scale for c in configs], dtype=torch.float64)
    ref = QuinticReference(q0, targets, base.duration, overshoot=1.0)
    nominal = ComputedTorquePD(panda, ref, kp=base.kp, kd=base.kd)
    loop = MujocoLoop(
        panda,
        len(configs) * n1,
        disturbance_scale=scales.repeat_interleave(n1),
        stepper=stepper,
    )
    with torch.no_grad():
        log = loop.run(nominal, base.duration, q0=starts, progress=progress)
    margin = base.collection_limit_margin
    data = [
        list(_env_transitions(panda, log, torch.arange(g * n1, (g + 1) * n1), margin))
        for g in range(len(configs))
    ]
    return data, log.dt


def _provisional_gps(configs, panda: Panda, data, dt: float) -> list[tuple]:
    """``(gp, η̄)`` of each group's data so far."""
    gps = []
    for c, (x, u, xn) in zip(configs, data, strict=True):
        d = gp_data_from_transitions(c, panda, x, u, xn, dt)
        gp = fit_gp(c, d.dataset)
        gps.append((gp, float(gp.max_error_bound(d.region))))
    return gps


def _exploration_round(
    configs,
    panda: Panda,
    data,
    dt: float,
    draws,
    *,
    variations,
    horizon,
    stepper,
    progress,
) -> None:
    """One exploration round: each group's provisional GP drives every
    ``exploration_methods`` filter over ``variations`` drawn obstacles and
    ``q(0)``; the transitions inside the limits join ``data`` (in place)."""
    base = configs[0]
    G = len(configs)
    specs = list(base.exploration_methods)
    scales = torch.tensor([c.disturbance_scale for c in configs], dtype=torch.float64)
    gps = _provisional_gps(configs, panda, data, dt)
    # Environment order: group, then method, then variation.
    n_m, K = len(specs), variations
    group = torch.arange(G).repeat_interleave(n_m * K)
    method = torch.arange(n_m).repeat_interleave(K).repeat(G)
    var = torch.arange(K).repeat(G * n_m)
    center = torch.stack([draws[g][0][v] for g, v in zip(group, var, strict=True)])
    starts = torch.stack([draws[g][1][v] for g, v in zip(group, var, strict=True)])
    eps = Episodes(center, scales[group], starts, group, scales[group], method)
    ctrl = EvaluationController(panda, base, specs, gps, eps)
    loop = MujocoLoop(panda, len(eps), disturbance_scale=eps.scale, stepper=stepper)
    with torch.no_grad(), quiet_divergence():
        log = loop.run(ctrl, horizon, q0=starts, progress=progress)
    margin = base.collection_limit_margin
    for g in range(G):
        x2, u2, xn2 = _env_transitions(
            panda, log, torch.nonzero(group == g).flatten(), margin
        )
        x, u, xn = data[g]
        data[g] = [torch.cat([x, x2]), torch.cat([u, u2]), torch.cat([xn, xn2])]


def collect_group_transitions(
    configs: Sequence[FrankaScenario],
    panda: Panda,
    randomisation: Randomisation,
    *,
    horizon: float,
    variations: int = COLLECTION_VARIATIONS,
    stepper: str = "auto",
    progress: bool = True,
) -> list[tuple[torch.Tensor, torch.Tensor, torch.Tensor, float]]:
    """Each group's own GP data collection, all groups stepped in one batch.

    Group ``g`` (``configs[g]``: its ``disturbance_scale`` and ``seed``) runs
    the procedure of :func:`~torchcbf.experiments.franka.collect_transitions`
    at its own scale, and explores the randomised episodes' region:

    - round 1: the uncompensated nominal on the ``collection_envs`` perturbed
      references (:func:`~torchcbf.experiments.franka.collection_targets`),
      starting from ``q(0)`` drawn like the episodes' (environment 0: the
      scenario's);
    - rounds 2.. ``collection_rounds``: a provisional GP of the group's data so
      far drives every ``exploration_methods`` filter over ``variations``
      obstacle centres and ``q(0)`` drawn like the episodes' (variation 0: the
      scenario's), for ``horizon`` seconds.

    The draws come from a stream of their own (not the episodes'). Transitions
    touching a joint limit are dropped. No group ever sees another's data.

    Returns:
        Per group ``(x_k, u_k, x_{k+1}, dt)`` as ``collect_transitions``.
    """
    base = configs[0]
    n1 = base.collection_envs
    draws = [
        _variations(c, randomisation, max(n1, variations), _stream_seed(c.seed, 1))
        for c in configs
    ]
    data, dt = _nominal_round(configs, panda, draws, stepper, progress)
    rounds = base.collection_rounds if _explores(base) else 1
    for _ in range(1, rounds):
        _exploration_round(
            configs,
            panda,
            data,
            dt,
            draws,
            variations=variations,
            horizon=horizon,
            stepper=stepper,
            progress=progress,
        )
    return [(x, u, xn, dt) for x, u, xn in data]


def cache_path(
    cfg: FrankaScenario, randomisation, variations, horizon, cache_dir: Path | None
) -> tuple[Path | None, str]:
    """Where group ``cfg``'s transitions are cached, and the key they are
    saved under (everything they depend on)."""
    key = _collection_key(cfg, randomisation, variations, horizon)
    digest = hashlib.sha256(key.encode()).hexdigest()[:16]
    path = None if cache_dir is None else cache_dir / f"gp_transitions_{digest}.pt"
    return path, key


def load_cached(path: Path | None, key: str) -> tuple | None:
    """The cached ``(x, u, x_next, dt)`` at ``path`` saved under ``key``, else
    ``None`` (a missing, unreadable or stale file)."""
    if path is None or not path.exists():
        return None
    try:
        saved = torch.load(path, weights_only=True)
    except (OSError, RuntimeError, ValueError, AttributeError):
        return None
    if saved.get("key") != key:
        return None
    return saved["x"], saved["u"], saved["x_next"], float(saved["dt"])


def fit_group(cfg: FrankaScenario, panda: Panda, transitions, cached: bool):
    """The :class:`GPModel` of one group's transitions."""
    x, u, xn, dt = transitions
    data = gp_data_from_transitions(cfg, panda, x, u, xn, dt)
    gp = fit_gp(cfg, data.dataset)
    eta_bar = float(gp.max_error_bound(data.region))
    return GPModel(
        seed=cfg.seed,
        scale=cfg.disturbance_scale,
        gp=gp,
        eta_bar=eta_bar,
        rkhs_bound=gp.rkhs_bound.tolist(),
        transitions=data.n_transitions,
        region_states=int(data.region.shape[0]),
        cached=cached,
    )


def fit_gps(
    scenario: FrankaScenario,
    panda: Panda,
    scales: torch.Tensor,
    seed: int,
    randomisation: Randomisation,
    *,
    horizon: float,
    variations: int,
    stepper: str,
    progress: bool,
    cache_dir: Path | None,
) -> list[GPModel]:
    """One GP per group from the group's own collection at its scale ``c_g``
    (seed ``seed + g``). Each collection is cached in ``cache_dir`` as
    ``gp_transitions_<hash>.pt``, keyed by everything it depends on, and reused
    while that is unchanged (collecting costs minutes)."""
    configs = [
        group_config(scenario, c, seed + g) for g, c in enumerate(scales.tolist())
    ]
    paths = [
        cache_path(cfg, randomisation, variations, horizon, cache_dir)
        for cfg in configs
    ]
    found = {}
    for g, (path, key) in enumerate(paths):
        saved = load_cached(path, key)
        if saved is not None:
            found[g] = saved
    missing = [g for g in range(len(configs)) if g not in found]
    fresh = {}
    if missing:
        collected = collect_group_transitions(
            [configs[g] for g in missing],
            panda,
            randomisation,
            horizon=horizon,
            variations=variations,
            stepper=stepper,
            progress=progress,
        )
        for g, (x, u, xn, dt) in zip(missing, collected, strict=True):
            path, key = paths[g]
            if path is not None:
                torch.save({"key": key, "x": x, "u": u, "x_next": xn, "dt": dt}, path)
            fresh[g] = (x, u, xn, dt)
    return [
        fit_group(cfg, panda, found[g] if g in found else fresh[g], g in found)
        for g, cfg in enumerate(configs)
    ]
