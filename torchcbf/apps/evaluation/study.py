"""Monte-Carlo safety evaluation of the Franka scenario: many randomised episodes.

Episodes are split into ``G`` groups, one GP per group. Group ``g`` has its own
disturbance scale ``c_g`` (evenly spaced over ``scale_range``), its own data
collection at that scale (seed ``seed + g``) and its own ``η̄_g``; every episode
of the group runs with ``τ_d = c_g (C q' + G)``, the function its GP learned.
Each episode also perturbs the obstacle centre (``N(0, σ_c²)`` per axis) and
the initial joint positions (``N(0, σ_q²)``); the collections explore with
obstacles and ``q(0)`` drawn from the same distributions (their own draws), so
``η̄_g`` is taken over the region the episodes visit. ``scale_mode=
"independent"`` is the stress test instead: each episode draws its scale from
``U[c_lo, c_hi]`` regardless of its GP's ``c_g``, which breaks the RKHS
assumption by construction. Each method runs all episodes as one batch of
MuJoCo environments: per control step one :class:`~torchcbf.SafetyFilter`
call over every live environment (never a loop over environments). Safety is
judged on the end-effector site at every 1 ms step.

What is guaranteed, and when (see also ``docs/guarantees.md``):

- GP-P-HOCBF / GP-rHOCBF keep ``h ≥ 0`` (GP-P-HOCBF: the shrunk set) in
  *continuous time* only if ``‖μ(x) − δ(x)‖ ≤ η̄`` along the whole trajectory.
  That holds with the lemma's ``η(x)`` when (i) every component of ``δ`` lies in
  the RKHS of the kernel with norm ``≤ B_i`` (``B`` here is a data-driven
  *estimate* times a safety factor, not a proof), (ii) the measurement noise is
  bounded by ``σ_v`` (finite-difference errors are not), and (iii) the state
  stays inside the region ``η̄ = max η(x)`` was computed over. A disturbance
  scale other than the training one breaks (i) for the learned ``μ``; the
  ``"independent"`` stress test does exactly that and is reported as such.
- Each QP must be feasible; an infeasible step uses the relaxed solution and
  voids the guarantee for that episode (counted, never hidden).
- The loop is sampled (1 kHz zero-order hold, semi-implicit Euler in MuJoCo):
  discretisation is outside the continuous-time theorem, so a tiny negative
  ``h`` with the bound held is a discretisation effect, not a contradiction.
- ``hocbf`` and the nominal carry no guarantee under the disturbance.

Faults: an environment whose state or nominal input is non-finite is masked out
of the filter (it is never fed NaN rows), given a NaN command so the loop
freezes it, and reported (``diverged``); the others continue.
"""

from __future__ import annotations

import dataclasses
import hashlib
import json
import math
import os
import time
from collections.abc import Sequence
from dataclasses import dataclass, replace
from pathlib import Path

import numpy as np
import torch

from torchcbf._validation import ensure_writable_dir
from torchcbf.errors import ConfigurationError, ShapeError
from torchcbf.experiments.config import FrankaScenario, MethodSpec
from torchcbf.experiments.evaluation_methods import DEFAULT_METHODS, EVALUATION_METHODS
from torchcbf.experiments.franka import (
    SOLVER_FLAGS,
    _dataset,
    _transitions_inside_limits,
    build_filter,
    collection_targets,
    fit_gp,
    progress_bar,
    reference,
    solver_flags,
    true_disturbance,
)
from torchcbf.experiments.records import recorded_run, write_json
from torchcbf.filter import SafetyFilter
from torchcbf.robots import Panda
from torchcbf.sim import ComputedTorquePD, MujocoLoop, QuinticReference
from torchcbf.sim.mujoco_loop import STEPPERS

__all__ = [
    "DEFAULT_METHODS",
    "EVALUATION_METHODS",
    "EvaluationController",
    "Randomisation",
    "collect_group_transitions",
    "draw_episodes",
    "gp_scales",
    "run_evaluation",
    "wilson_interval",
]

Z95 = 1.959963984540054  # two-sided 95 % normal quantile
# States between two GP-bound checks along each episode (every 20 ms).
GP_CHECK_STRIDE = 20
# Exploration obstacle / q(0) draws per group and collection round (plus the
# unperturbed scenario) when collecting a group's GP data.
COLLECTION_VARIATIONS = 8
SCALE_MODES = ("per-gp", "independent")
_FAULT_NAMES = {0: None, 1: "non-finite state", 2: "non-finite nominal input"}
_SCALE_MODE_MEANS = {
    "per-gp": "each episode runs at its GP group's training scale c_g",
    "independent": "STRESS TEST: each episode's scale is drawn from U[lo, hi] "
    "independently of its GP's training scale; the GP bound is not expected to "
    "hold (the RKHS assumption is broken by construction)",
}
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


@dataclass
class Episodes:
    """Drawn episodes (shared by every method: common random numbers).

    Attributes:
        center: `(E, 3)` obstacle centres.
        scale: `(E,)` disturbance scales the episodes run at.
        q0: `(E, 7)` initial joint positions.
        group: `(E,)` int64 GP index of each episode.
        gp_scale: `(E,)` training scale of each episode's GP (equal to
            ``scale`` in the ``"per-gp"`` mode).
        method: `(E,)` int64 index into the controller's methods (exploration
            runs several methods in one batch); ``None``: all the first.
    """

    center: torch.Tensor
    scale: torch.Tensor
    q0: torch.Tensor
    group: torch.Tensor
    gp_scale: torch.Tensor
    method: torch.Tensor | None = None

    def __len__(self) -> int:
        return int(self.scale.shape[0])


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


def wilson_interval(k: int, n: int, z: float = Z95) -> tuple[float, float]:
    """Wilson score interval of a binomial proportion ``k / n``.

    ``(p̂ + z²/2n ± z sqrt(p̂(1−p̂)/n + z²/4n²)) / (1 + z²/n)``; ``(0, 1)`` when
    ``n = 0``.
    """
    if n <= 0:
        return 0.0, 1.0
    p = k / n
    denom = 1.0 + z * z / n
    centre = (p + z * z / (2 * n)) / denom
    half = z * math.sqrt(p * (1 - p) / n + z * z / (4 * n * n)) / denom
    return max(0.0, centre - half), min(1.0, centre + half)


# ------------------------------------------------------------ GP data per group
@dataclass
class _GPModel:
    seed: int
    scale: float
    gp: object
    eta_bar: float
    rkhs_bound: list
    transitions: int
    region_states: int
    cached: bool


def _group_config(scenario: FrankaScenario, scale: float, seed: int) -> FrankaScenario:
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
    """``_transitions_inside_limits`` of the environments ``cols`` of ``log``."""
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
    return _transitions_inside_limits(panda, sub, margin)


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
    f64 = torch.float64
    G = len(configs)
    base = configs[0]
    margin = base.collection_limit_margin
    n1 = base.collection_envs
    q0 = torch.tensor(base.q0, dtype=f64)
    draws = [
        _variations(c, randomisation, max(n1, variations), _stream_seed(c.seed, 1))
        for c in configs
    ]
    # Round 1: nominal rollouts, all groups in one batch (group g: envs g*n1..).
    targets = torch.cat([collection_targets(c) for c in configs])
    starts = torch.cat([d[1][:n1] for d in draws])
    scales = torch.tensor([c.disturbance_scale for c in configs], dtype=f64)
    ref = QuinticReference(q0, targets, base.duration, overshoot=1.0)
    nominal = ComputedTorquePD(panda, ref, kp=base.kp, kd=base.kd)
    loop = MujocoLoop(
        panda, G * n1, disturbance_scale=scales.repeat_interleave(n1), stepper=stepper
    )
    with torch.no_grad():
        log = loop.run(nominal, base.duration, q0=starts, progress=progress)
    dt = log.dt
    data = [
        list(_env_transitions(panda, log, torch.arange(g * n1, (g + 1) * n1), margin))
        for g in range(G)
    ]
    del log
    specs = list(base.exploration_methods)
    rounds = base.collection_rounds if _explores(base) else 1
    for _ in range(1, rounds):
        gps = []
        for c, (x, u, xn) in zip(configs, data, strict=True):
            d = _dataset(c, panda, x, u, xn, dt)
            gp = fit_gp(c, d.dataset)
            gps.append((gp, float(gp.max_error_bound(d.region))))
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
        with torch.no_grad(), _quiet_divergence():
            log = loop.run(ctrl, horizon, q0=starts, progress=progress)
        for g in range(G):
            x2, u2, xn2 = _env_transitions(
                panda, log, torch.nonzero(group == g).flatten(), margin
            )
            x, u, xn = data[g]
            data[g] = [torch.cat([x, x2]), torch.cat([u, u2]), torch.cat([xn, xn2])]
        del log
    return [(x, u, xn, dt) for x, u, xn in data]


def _fit_gps(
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
) -> list[_GPModel]:
    """One GP per group from the group's own collection at its scale ``c_g``
    (seed ``seed + g``). Each collection is cached in ``cache_dir`` as
    ``gp_transitions_<hash>.pt``, keyed by everything it depends on, and reused
    while that is unchanged (collecting costs minutes)."""
    configs = [
        _group_config(scenario, c, seed + g) for g, c in enumerate(scales.tolist())
    ]
    found: dict[int, tuple] = {}
    paths = []
    for g, cfg in enumerate(configs):
        key = _collection_key(cfg, randomisation, variations, horizon)
        digest = hashlib.sha256(key.encode()).hexdigest()[:16]
        path = None if cache_dir is None else cache_dir / f"gp_transitions_{digest}.pt"
        paths.append((path, key))
        if path is not None and path.exists():
            try:
                saved = torch.load(path, weights_only=True)
            except (OSError, RuntimeError, ValueError, AttributeError):
                continue
            if saved.get("key") == key:
                found[g] = (saved["x"], saved["u"], saved["x_next"], float(saved["dt"]))
    missing = [g for g in range(len(configs)) if g not in found]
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
    else:
        collected = []
    fresh = dict(zip(missing, collected, strict=True))
    models = []
    for g, cfg in enumerate(configs):
        x, u, xn, dt = found[g] if g in found else fresh[g]
        data = _dataset(cfg, panda, x, u, xn, dt)
        gp = fit_gp(cfg, data.dataset)
        eta_bar = float(gp.max_error_bound(data.region))
        models.append(
            _GPModel(
                seed=cfg.seed,
                scale=cfg.disturbance_scale,
                gp=gp,
                eta_bar=eta_bar,
                rkhs_bound=gp.rkhs_bound.tolist(),
                transitions=data.n_transitions,
                region_states=int(data.region.shape[0]),
                cached=g in found,
            )
        )
    return models


class _GivenMean:
    """``mean(x)`` returning this step's precomputed ``μ`` (one GP pass per step
    shared by the nominal and the filter)."""

    def __init__(self) -> None:
        self.value: torch.Tensor | None = None

    def mean(self, x: torch.Tensor) -> torch.Tensor:
        v = self.value
        if v is None or tuple(v.shape[:-1]) != tuple(x.shape[:-1]):
            raise ShapeError("the precomputed GP mean does not match `x`")
        return v

    __call__ = mean


class EvaluationController:
    """Controller ``(t, x) -> (u, extras)`` of one method (or several, one per
    environment) over all episodes.

    Per step: ``μ`` from each episode's GP (one pass per GP group), the
    computed-torque PD nominal with it, then ONE batched filter call per method
    over its live environments (per-environment obstacle centre and ``η̄``).
    Rows with a non-finite state or nominal are left out of the filter, get a
    NaN command (the loop then freezes them) and are recorded in ``fault`` /
    ``fault_step``.

    Args:
        panda: the robot.
        scenario: gains, obstacle radius, torque scale.
        spec: the method, or a sequence of methods indexed by ``episodes.method``.
        gps: one ``(gp, eta_bar)`` per group.
        episodes: the drawn episodes (their ``center``, ``group`` and ``method``).
        fault_episodes: episodes whose state is overwritten with NaN from
            ``fault_time`` on (fault injection, for testing the fault path).
        fault_time: time [s] of the injected fault.
    """

    def __init__(
        self,
        panda: Panda,
        scenario: FrankaScenario,
        spec: MethodSpec | Sequence[MethodSpec],
        gps: Sequence[tuple[object, float]],
        episodes: Episodes,
        *,
        fault_episodes: Sequence[int] = (),
        fault_time: float = 0.0,
    ) -> None:
        n = len(episodes)
        self.n = n
        self.specs = [spec] if isinstance(spec, MethodSpec) else list(spec)
        self.gps = [gp for gp, _ in gps]
        self.group = episodes.group
        self.center = episodes.center
        self.eta_bar = torch.tensor([float(e) for _, e in gps])[episodes.group]
        self.method = (
            torch.zeros(n, dtype=torch.int64)
            if episodes.method is None
            else episodes.method
        )
        self.mean = _GivenMean()
        self.nominal = ComputedTorquePD(
            panda,
            reference(scenario),
            kp=scenario.kp,
            kd=scenario.kd,
            disturbance_model=self.mean,
        )
        self.filters: list[SafetyFilter | None] = []
        self.live: list[torch.Tensor] = []
        for j, s in enumerate(self.specs):
            rows = torch.nonzero(self.method == j).flatten()
            filt = None
            if rows.numel():
                filt = build_filter(
                    s,
                    scenario,
                    panda,
                    self.mean,
                    self.eta_bar[rows],
                    center=self.center[rows],
                )
            self.filters.append(filt)
            self.live.append(rows)
        self.fault = torch.zeros(n, dtype=torch.int64)
        self.fault_step = torch.full((n,), -1, dtype=torch.int64)
        self.inject = torch.as_tensor(list(fault_episodes), dtype=torch.int64)
        self.fault_time = float(fault_time)
        self.step = 0
        self.filter_seconds = 0.0

    @property
    def filter(self) -> SafetyFilter | None:
        """The first method's filter (the only one for a single method)."""
        return self.filters[0]

    def _stop(self, rows: torch.Tensor, code: int) -> None:
        new = rows[self.fault[rows] == 0]
        self.fault[new] = code
        self.fault_step[new] = self.step

    def _gp_mean(self, x: torch.Tensor, rows: torch.Tensor) -> torch.Tensor:
        mu = torch.empty(x.shape[0], 7, dtype=x.dtype)
        grp = self.group[rows]
        for g, gp in enumerate(self.gps):
            sel = grp == g
            if bool(sel.any()):
                mu[sel] = gp.mean(x[sel])
        return mu

    def __call__(self, t: float, x: torch.Tensor):
        if self.inject.numel() and t >= self.fault_time:
            x = x.clone()
            x[self.inject] = float("nan")
        n = self.n
        u = torch.full((n, 7), float("nan"), dtype=x.dtype)
        extras = {
            "feasible": torch.ones(n, dtype=torch.float64),
            "slack": torch.zeros(n, dtype=torch.float64),
            "h_star": torch.full((n,), float("nan"), dtype=torch.float64),
            "solver_flags": torch.zeros(n, dtype=torch.float64),
        }
        finite = torch.isfinite(x).all(-1)
        if not bool(finite.all()):
            self._stop(torch.nonzero(~finite).flatten(), 1)
        rows = torch.nonzero(self.fault == 0).flatten()
        if rows.numel():
            # every environment live: the very tensor the loop holds, so the
            # nominal, the filter and the loop's disturbance share one pass
            xr = x if rows.numel() == n else x[rows]
            mu = self._gp_mean(xr, rows)
            self.mean.value = mu
            u_nom = self.nominal(t, xr)
            good = torch.isfinite(u_nom).all(-1)
            if not bool(good.all()):
                self._stop(rows[~good], 2)
                rows, xr, u_nom, mu = rows[good], xr[good], u_nom[good], mu[good]
            u[rows] = u_nom
        method = self.method[rows]
        for j, filt in enumerate(self.filters):
            if filt is None or not rows.numel():
                continue
            sel = method == j
            rj = rows[sel]
            if not rj.numel():
                continue
            if rj.numel() != self.live[j].numel():
                # an environment stopped: the per-row buffers follow the live rows
                cbf = filt.constraint_modules[0]
                cbf.h.center = self.center[rj]
                cbf.eta_bar = self.eta_bar[rj]
                self.live[j] = rj
            whole = bool(sel.all())  # one method on every live row: no copies,
            # so the filter reuses the nominal's kinematics pass on xr
            self.mean.value = mu if whole else mu[sel]
            start = time.perf_counter()
            ur, info = filt(xr, u_nom) if whole else filt(xr[sel], u_nom[sel])
            self.filter_seconds += time.perf_counter() - start
            u[rj] = ur
            extras["feasible"][rj] = info.feasible.to(torch.float64)
            extras["slack"][rj] = info.slack.to(torch.float64)
            extras["h_star"][rj] = info.diag[0]["h_star"].to(torch.float64)
            extras["solver_flags"][rj] = solver_flags(info)
        self.step += 1
        return u.detach(), extras


def _solver_flag_steps(log, valid) -> dict:
    """Valid steps with each :data:`SOLVER_FLAGS` bit set, over all episodes."""
    flags = log.extras["solver_flags"].to(torch.int64)
    return {
        f"{name}_steps": int(((flags & bit) > 0)[valid].sum())
        for name, bit in SOLVER_FLAGS.items()
    }


def _method_result(spec, scenario, panda, log, ctrl, episodes, gps, seconds) -> dict:
    """Per-episode arrays and the per-method summary of one run."""
    r = scenario.obstacle_radius
    valid = log.valid()  # (T, E)
    T, E = valid.shape
    dist = (log.ee - episodes.center.unsqueeze(0)).norm(dim=-1)  # (T, E)
    inf = torch.tensor(float("inf"), dtype=torch.float64)
    dist_v = torch.where(valid, dist, inf)
    min_dist = dist_v.min(0).values
    min_h = min_dist**2 - r**2
    q_d, _, _ = reference(scenario)(log.t)
    err2 = ((log.q - q_d.unsqueeze(1)) ** 2).mean(-1)
    n_valid = valid.sum(0).clamp_min(1)
    rmse = (torch.where(valid, err2, torch.zeros_like(err2)).sum(0) / n_valid).sqrt()
    infeasible = (log.extras["feasible"] < 0.5) & valid
    infeasible_steps = infeasible.sum(0)
    h_star = torch.where(valid, log.extras["h_star"], inf).min(0).values

    # The GP bound along each episode, every GP_CHECK_STRIDE steps: the lemma's
    # pointwise bound ‖μ(x) − δ(x)‖ ≤ η(x), the constant ‖μ − δ‖ ≤ η̄ the
    # filter used, and η(x) ≤ η̄ (inside the region η̄ was taken over). δ is the
    # episode's own: δ(x) = −M(q)⁻¹ c_e (C q' + G) with its scale c_e.
    idx = torch.arange(0, T, GP_CHECK_STRIDE)
    xs = log.states()[idx]  # (K, E, 14)
    vs = valid[idx]
    above_eta = torch.zeros(E, dtype=torch.int64)
    above_bar = torch.zeros(E, dtype=torch.int64)
    outside = torch.zeros(E, dtype=torch.int64)
    checked = vs.sum(0)
    max_ratio = torch.zeros(E, dtype=torch.float64)  # max ‖μ − δ‖ / η̄
    max_ratio_eta = torch.zeros(E, dtype=torch.float64)  # max ‖μ − δ‖ / η(x)
    with torch.no_grad():
        for g, (gp, eta_bar) in enumerate(gps):
            cols = torch.nonzero(episodes.group == g).flatten()
            if cols.numel() == 0:
                continue
            for c0 in range(0, cols.numel(), 256):
                cc = cols[c0 : c0 + 256]
                x = xs[:, cc][vs[:, cc]]  # (K', 14)
                if x.shape[0] == 0:
                    continue
                env = cc.unsqueeze(0).expand(len(idx), -1)[vs[:, cc]]
                delta = true_disturbance(panda, x, 1.0) * episodes.scale[env, None]
                e = (gp.mean(x) - delta).norm(dim=-1)
                eta = gp.error_bound(x)
                above_eta.index_add_(0, env, (e > eta).long())
                above_bar.index_add_(0, env, (e > eta_bar).long())
                outside.index_add_(0, env, (eta > eta_bar).long())
                max_ratio.scatter_reduce_(0, env, e / eta_bar, reduce="amax")
                max_ratio_eta.scatter_reduce_(0, env, e / eta, reduce="amax")
    diverged = log.diverged
    safe = (min_h >= 0) & ~diverged
    gp_held = above_bar == 0
    n = E
    k_safe = int(safe.sum())
    k_safe_held = int((safe & gp_held).sum())
    n_held = int(gp_held.sum())
    lo, hi = wilson_interval(k_safe, n)
    lo_h, hi_h = wilson_interval(k_safe_held, n_held)
    total_valid = int(valid.sum())
    total_checked = max(int(checked.sum()), 1)
    unsafe = min_h < 0
    faults = [
        {
            "episode": int(i),
            "step": int(log.diverged_step[i]),
            "reason": _FAULT_NAMES.get(int(ctrl.fault[i])) or "simulation unstable",
        }
        for i in torch.nonzero(diverged).flatten()
    ]
    summary = {
        "kind": spec.kind,
        "spec": dataclasses.asdict(spec),
        "episodes": n,
        "safe_episodes": k_safe,
        "safety_rate": k_safe / n,
        "safety_rate_ci95": [lo, hi],
        "worst_min_h": float(min_h.min()),
        "worst_min_h_star": _finite_or_none(float(h_star.min())),
        "unsafe_episodes": int(unsafe.sum()),
        "unsafe_with_gp_bound_held": int((unsafe & gp_held).sum()),
        "unsafe_with_gp_bound_violated": int((unsafe & ~gp_held).sum()),
        "gp_bound_held_episodes": n_held,
        "safety_rate_given_gp_bound_held": k_safe_held / n_held if n_held else None,
        "safety_rate_given_gp_bound_held_ci95": [lo_h, hi_h],
        "infeasible_step_rate": int(infeasible_steps.sum()) / max(total_valid, 1),
        "episodes_with_infeasible_steps": int((infeasible_steps > 0).sum()),
        **_solver_flag_steps(log, valid),
        "mean_clearance": float((min_dist - r).mean()),
        "min_clearance": float((min_dist - r).min()),
        "mean_tracking_rmse": float(rmse.mean()),
        "gp_states_checked": int(checked.sum()),
        "gp_bound_violation_fraction": int(above_eta.sum()) / total_checked,
        "gp_error_above_eta_bar_fraction": int(above_bar.sum()) / total_checked,
        "outside_gp_region_fraction": int(outside.sum()) / total_checked,
        "max_gp_error_over_eta": float(max_ratio_eta.max()),
        "max_gp_error_over_eta_bar": float(max_ratio.max()),
        "episodes_gp_bound_violated": int((above_eta > 0).sum()),
        "episodes_gp_error_above_eta_bar": int((above_bar > 0).sum()),
        "episodes_outside_gp_region": int((outside > 0).sum()),
        "diverged_episodes": int(diverged.sum()),
        "faults": faults,
        "seconds": seconds,
        "filter_ms_per_step": 1e3 * ctrl.filter_seconds / max(ctrl.step, 1),
        "per_episode": {
            "min_h": min_h.tolist(),
            "min_distance": min_dist.tolist(),
            "infeasible_steps": infeasible_steps.tolist(),
            "disturbance_scale": episodes.scale.tolist(),
            "gp_group": episodes.group.tolist(),
            "gp_training_scale": episodes.gp_scale.tolist(),
            "gp_states_checked": checked.tolist(),
            "gp_bound_violated_states": above_eta.tolist(),
            "gp_error_above_eta_bar_states": above_bar.tolist(),
            "outside_gp_region_states": outside.tolist(),
            "max_gp_error_over_eta": max_ratio_eta.tolist(),
            "max_gp_error_over_eta_bar": max_ratio.tolist(),
            "diverged": diverged.tolist(),
        },
    }
    return summary


def _finite_or_none(v: float):
    return v if math.isfinite(v) else None


def _writable(out_dir) -> Path:
    return ensure_writable_dir(out_dir, "out_dir")


def min_h_figure(methods: dict, path: Path) -> None:
    """Strip plot of each episode's ``min_t h`` per method (symlog scale)."""
    import matplotlib

    matplotlib.use("Agg", force=False)
    import matplotlib.pyplot as plt

    labels = list(methods)
    fig, ax = plt.subplots(figsize=(1.8 + 1.6 * len(labels), 4.2))
    rng = np.random.default_rng(0)
    for i, lab in enumerate(labels):
        v = np.asarray(methods[lab]["per_episode"]["min_h"])
        x = i + rng.uniform(-0.25, 0.25, v.size)
        bad = v < 0
        ax.scatter(x[~bad], v[~bad], s=5, alpha=0.5, color="tab:blue")
        ax.scatter(x[bad], v[bad], s=7, alpha=0.8, color="tab:red")
        ax.boxplot([v], positions=[i], widths=0.6, showfliers=False)
    ax.axhline(0.0, color="k", lw=0.8)
    ax.set_yscale("symlog", linthresh=1e-5)
    ax.set_xticks(range(len(labels)), labels, rotation=15, fontsize=8)
    ax.set_ylabel(r"episode $\min_t h$  [m$^2$]  (red: $<0$)")
    ax.set_title("Monte-Carlo: minimum barrier value per episode")
    fig.tight_layout()
    fig.savefig(path, dpi=120)
    plt.close(fig)


def _evaluate_method(
    panda: Panda,
    spec: MethodSpec,
    shared: tuple,
    *,
    progress: bool,
    threads: int | None = None,
) -> tuple[dict, float, str]:
    """One method over all episodes: ``(summary, dt, stepper used)``;
    ``shared``: ``(scenario, gps, episodes, fault_episodes, horizon, stepper)``."""
    scenario, gps, eps, faults, horizon, stepper = shared
    t0 = time.perf_counter()
    ctrl = EvaluationController(
        panda, scenario, spec, gps, eps, fault_episodes=faults, fault_time=horizon / 2
    )
    loop = MujocoLoop(
        panda, len(eps), disturbance_scale=eps.scale, stepper=stepper, threads=threads
    )
    with torch.no_grad(), _quiet_divergence():
        log = loop.run(ctrl, horizon, q0=eps.q0, progress=progress)
    seconds = time.perf_counter() - t0
    summary = _method_result(spec, scenario, panda, log, ctrl, eps, gps, seconds)
    return summary, loop.dt, loop.stepper


_WORKER: dict = {}


def _init_worker(shared: tuple, threads: int) -> None:
    """A worker process: its own robot, the GPs and episodes (``shared``, as
    :func:`_evaluate_method`'s), one torch thread; Ctrl-C is the parent's to
    handle (it terminates the workers)."""
    import signal

    signal.signal(signal.SIGINT, signal.SIG_IGN)
    torch.set_num_threads(1)
    _WORKER.update(panda=Panda(), args=shared, threads=threads)


def _worker_method(job: tuple[int, MethodSpec]):
    i, spec = job
    out = _evaluate_method(
        _WORKER["panda"],
        spec,
        _WORKER["args"],
        progress=False,
        threads=_WORKER["threads"],
    )
    return i, out


def _methods_in_workers(specs, workers, shared, progress):
    """Yield ``(index, (summary, dt, stepper))`` per method as worker processes
    finish them (spawned: no state shared with this process)."""
    import multiprocessing

    from tqdm import tqdm

    ctx = multiprocessing.get_context("spawn")
    cpus = os.cpu_count() or 1
    threads = max(1, cpus // workers)
    pool = ctx.Pool(workers, _init_worker, (shared, threads))
    bar = tqdm(total=len(specs), disable=not progress, desc="methods")
    try:
        it = pool.imap_unordered(_worker_method, list(enumerate(specs)))
        for _ in specs:
            while True:
                try:
                    item = it.next(timeout=0.5)
                    break
                except multiprocessing.TimeoutError:
                    continue
            bar.update(1)
            yield item
        pool.close()
    except BaseException:
        pool.terminate()
        raise
    finally:
        bar.close()
        pool.join()


def _method_specs(methods, params=None) -> list[MethodSpec]:
    if methods is None:
        methods = DEFAULT_METHODS
    if isinstance(methods, str):
        methods = [m.strip() for m in methods.split(",") if m.strip()]
    specs = []
    for m in methods:
        if isinstance(m, MethodSpec):
            specs.append(m)
        elif m == "gp-p-hocbf-tuned":  # its parameters come from a file
            if params is None:
                raise ConfigurationError(
                    "method 'gp-p-hocbf-tuned' needs `params`, the tuned.pt "
                    "written by `torchcbf tune` (--params DIR/tuned.pt)"
                )
            from torchcbf.tuning.params import tuned_spec

            specs.append(tuned_spec(params))
        elif m in EVALUATION_METHODS:
            specs.append(EVALUATION_METHODS[m])
        else:
            raise ConfigurationError(
                f"unknown method {m!r} in `methods`; expected one of "
                f"{', '.join(EVALUATION_METHODS)} (or a MethodSpec)"
            )
    if not specs:
        raise ConfigurationError("expected at least one method in `methods`")
    labels = [s.label for s in specs]
    if len(set(labels)) != len(labels):
        raise ConfigurationError(f"method labels in `methods` must be unique: {labels}")
    return specs


def _positive_int(value, name: str) -> int:
    if isinstance(value, bool) or not isinstance(value, (int, np.integer)) or value < 1:
        raise ConfigurationError(f"expected `{name}` a positive int, got {value!r}")
    return int(value)


def run_evaluation(
    out_dir: str | Path,
    *,
    episodes: int = 1000,
    methods: Sequence[str | MethodSpec] | str | None = None,
    seed: int = 0,
    horizon: float = 3.0,
    gp_seeds: int = 4,
    progress: bool = True,
    scenario: FrankaScenario | None = None,
    randomisation: Randomisation | None = None,
    fault_episodes: Sequence[int] = (),
    collection_variations: int = COLLECTION_VARIATIONS,
    stepper: str = "auto",
    workers: int = 1,
    params: str | Path | None = None,
) -> dict:
    """Monte-Carlo evaluation; writes ``evaluation.json`` and ``min_h.png``.

    Cost, measured on the 2-core development machine (one torch thread per
    process, the CLI's setting), default settings: the ``G = 4`` data
    collections and the four GP fits with their ``η̄`` ≈ 2.2–2.7 min from scratch;
    the collections are cached in ``out_dir`` as ``gp_transitions_<hash>.pt``
    (≈ 80 MB each, reused while everything they depend on, the horizon
    included, is unchanged), the fits (≈ 25 s) run every time. Then per method,
    at 1000 episodes, ≈ 15–17 ms per 1 ms control step (one shared kinematics
    pass for the nominal, the filter, the disturbance and the logged
    end-effector; threaded MuJoCo rollout): 46–51 s per method at the default
    3 s horizon. With ``workers=2`` two methods run at a time: ≈ 4.2–4.8 min in
    all from scratch (``workers=1``: ≈ 6–7 min). Cost scales about linearly in
    ``episodes`` and ``horizon``.

    The JSON is rewritten after the GPs and after every method (``status``
    ``"running"``, then ``"complete"``; ``"interrupted"`` on Ctrl-C, keeping the
    finished methods).

    Args:
        out_dir: output directory (created).
        episodes: episodes per method (all methods see the same episodes).
        methods: names from :data:`EVALUATION_METHODS` (a list or a
            comma-separated string) or :class:`MethodSpec` s; default
            :data:`DEFAULT_METHODS`.
        seed: seed of the episode draws and of the GP data (GP ``g`` uses
            ``seed + g`` for its collection, noise and subsample).
        horizon: simulated seconds per episode (3 s covers the obstacle pass
            at t ≈ 2.36 s); the collections explore for as long (so a new
            horizon means new collections).
        gp_seeds: number of GP groups ``G``; episodes are split into that many
            groups, group ``g`` with its own scale ``c_g`` and data collection.
        progress: tqdm progress bars.
        scenario: the base scenario (default :class:`FrankaScenario`).
        randomisation: the episode perturbations and the scale mode (default
            :class:`Randomisation`: per-GP scales).
        fault_episodes: episodes whose state is set to NaN at ``horizon / 2``
            (fault injection).
        collection_variations: obstacle / ``q(0)`` draws each exploration round
            of a collection covers (one of them the unperturbed scenario).
        stepper: the :class:`~torchcbf.sim.MujocoLoop` stepper.
        workers: processes that run the methods side by side (each method in
            one process, one torch thread each, the MuJoCo threads split
            between them); ``1`` runs them here one after another. The numbers
            are the same either way.
        params: the ``tuned.pt`` of ``torchcbf tune``, for the method
            ``gp-p-hocbf-tuned``.

    Returns:
        The result dict that was written.

    Raises:
        ConfigurationError: bad counts, unknown method or stepper, unwritable
            ``out_dir``, ``fault_episodes`` out of range.
    """
    episodes = _positive_int(episodes, "episodes")
    gp_seeds = _positive_int(gp_seeds, "gp_seeds")
    variations = _positive_int(collection_variations, "collection_variations")
    if gp_seeds > episodes:
        raise ConfigurationError(
            f"expected `gp_seeds` <= `episodes`, got {gp_seeds} > {episodes}"
        )
    if not (
        isinstance(horizon, (int, float)) and math.isfinite(horizon) and horizon > 0
    ):
        raise ConfigurationError(f"expected `horizon` > 0 and finite, got {horizon!r}")
    faults = [int(i) for i in fault_episodes]
    if any(not 0 <= i < episodes for i in faults):
        raise ConfigurationError(
            f"expected `fault_episodes` in 0..{episodes - 1}, got {faults}"
        )
    if stepper not in STEPPERS:
        raise ConfigurationError(
            f"expected `stepper` one of {STEPPERS}, got {stepper!r}"
        )
    specs = _method_specs(methods, params)
    workers = min(_positive_int(workers, "workers"), len(specs))
    scenario = FrankaScenario() if scenario is None else scenario
    randomisation = Randomisation() if randomisation is None else randomisation
    out = _writable(out_dir)
    json_path = out / "evaluation.json"
    start = time.perf_counter()
    scales = gp_scales(gp_seeds, randomisation)
    # The collections explore for the episodes' horizon: exploring longer adds
    # states no episode visits, and η̄ (a max over the region) grows with them.
    explore_horizon = float(horizon)

    from torchcbf.experiments.reproduce import machine_info

    result = {
        "status": "running",
        "settings": {
            "episodes": episodes,
            "methods": [s.label for s in specs],
            "seed": seed,
            "horizon": horizon,
            "dt": None,
            "gp_seeds": gp_seeds,
            "gp_scales": scales.tolist(),
            "scale_mode": randomisation.scale_mode,
            "scale_mode_means": _SCALE_MODE_MEANS[randomisation.scale_mode],
            "gp_check_stride_steps": GP_CHECK_STRIDE,
            "randomisation": dataclasses.asdict(randomisation),
            "collection": {
                "per_gp": "group g: its own collection at scale c_g, seed seed + g",
                "rounds": scenario.collection_rounds,
                "exploration_variations": variations,
                "exploration_horizon": explore_horizon,
                "draws": "obstacle centre and q(0) from the same randomisation, "
                "own stream",
            },
            "fault_episodes": faults,
            "stepper": None,
            "workers": workers,
            "nominal": "computed-torque PD with the GP mean",
            "safe_means": "min over valid steps of h (TCP site) >= 0 and not diverged",
            "gp_bound_held_means": "||mu - delta|| <= eta_bar at every checked state",
            "gp_bound_violation_means": "||mu(x) - delta(x)|| > eta(x) at a checked "
            "state (the lemma's pointwise bound)",
        },
        "gps": [],
        "methods": {},
        "timings": {},
        "versions_and_machine": machine_info(),
    }
    with recorded_run(json_path, result, start):
        torch.manual_seed(seed)
        panda = Panda()
        t0 = time.perf_counter()
        models = _fit_gps(
            scenario,
            panda,
            scales,
            seed,
            randomisation,
            horizon=explore_horizon,
            variations=variations,
            stepper=stepper,
            progress=progress,
            cache_dir=out,
        )
        result["timings"]["gp_seconds"] = time.perf_counter() - t0
        result["timings"]["gp_transitions_cached"] = all(m.cached for m in models)
        eps = draw_episodes(episodes, gp_seeds, scenario, randomisation, seed=seed)
        for g, mdl in enumerate(models):
            result["gps"].append(
                {
                    "seed": mdl.seed,
                    "disturbance_scale": mdl.scale,
                    "eta_bar": mdl.eta_bar,
                    "eta_bar_sq": mdl.eta_bar**2,
                    "rkhs_bound": mdl.rkhs_bound,
                    "transitions": mdl.transitions,
                    "region_states": mdl.region_states,
                    "transitions_cached": mdl.cached,
                    "episodes": int((eps.group == g).sum()),
                }
            )
        write_json(json_path, result)
        gps = [(m.gp, m.eta_bar) for m in models]
        shared = (scenario, gps, eps, faults, horizon, stepper)
        if workers > 1:
            runs = _methods_in_workers(specs, workers, shared, progress)
        else:
            bar = progress_bar(specs, progress, desc="methods")
            runs = (
                (i, _evaluate_method(panda, spec, shared, progress=progress))
                for i, spec in enumerate(bar)
            )
        done: dict[int, dict] = {}
        for i, (summary, dt, used) in runs:
            done[i] = summary
            result["settings"]["dt"] = dt
            result["settings"]["stepper"] = used
            # in the methods' order, whichever finished first
            result["methods"] = {specs[j].label: done[j] for j in sorted(done)}
            result["timings"]["total_seconds"] = time.perf_counter() - start
            write_json(json_path, result)
            min_h_figure(result["methods"], out / "min_h.png")
    return result


class _quiet_divergence:
    """Divergence is reported in the results; silence the loop's warning."""

    def __enter__(self):
        import warnings

        from torchcbf.errors import NumericalWarning

        self._cm = warnings.catch_warnings()
        self._cm.__enter__()
        warnings.simplefilter("ignore", NumericalWarning)
        return self

    def __exit__(self, *exc):
        return self._cm.__exit__(*exc)


def summary_table(result: dict) -> str:
    """A plain-text table of the per-method summary."""
    head = (
        f"{'method':22s} {'safe':>7s} {'95% CI':>15s} {'worst min_h':>12s} "
        f"{'infeas.':>8s} {'clear. m':>9s} {'rmse':>7s} {'GP>eta':>7s} "
        f"{'GP>etabar':>9s} {'max e/eta':>9s} {'outside':>8s} {'unsafe|held':>11s}"
    )
    lines = [head]
    for lab, m in result["methods"].items():
        lo, hi = m["safety_rate_ci95"]
        lines.append(
            f"{lab:22s} {m['safety_rate']:7.3f} [{lo:.3f}, {hi:.3f}] "
            f"{m['worst_min_h']:12.3e} {m['infeasible_step_rate']:8.2e} "
            f"{m['mean_clearance']:9.4f} {m['mean_tracking_rmse']:7.4f} "
            f"{m['gp_bound_violation_fraction']:7.3f} "
            f"{m['gp_error_above_eta_bar_fraction']:9.3f} "
            f"{m['max_gp_error_over_eta']:9.3f} "
            f"{m['outside_gp_region_fraction']:8.3f} "
            f"{m['unsafe_with_gp_bound_held']:11d}"
        )
    return "\n".join(lines)
