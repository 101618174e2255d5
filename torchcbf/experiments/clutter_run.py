"""Running the cluttered scene: its GP, one method over a batch of episodes,
and what each episode measured.

The GP is the paper pipeline's (:mod:`torchcbf.experiments.franka`) on this
scene's reference: round 1, the uncompensated nominal on perturbed references
around it; round 2, GP-P-HOCBF (λ = 0) with a provisional GP over
``explore_episodes`` randomised clutters, so the data also cover where the
filter takes the arm. Safety is measured twice: from the rows the filter saw
(``h < 0``) and geometrically from MuJoCo's own kinematics
(:func:`~torchcbf.experiments.clutter.link_clearance`).
"""

from __future__ import annotations

import time

import torch

from torchcbf.errors import ShapeError
from torchcbf.experiments.clutter import (
    ClutterEpisodes,
    ClutterScenario,
    check_scene,
    clutter_reference,
    draw_clutter,
    link_clearance,
    scene_cell,
)
from torchcbf.experiments.config import FrankaScenario, MethodSpec
from torchcbf.experiments.episodes import quiet_divergence
from torchcbf.experiments.evaluation_methods import EVALUATION_METHODS
from torchcbf.experiments.franka import (
    collect_transitions,
    fit_gp,
    method_filter,
    operating_region,
    solver_flags,
    transitions_inside_limits,
    true_disturbance,
)
from torchcbf.filter import SafetyFilter
from torchcbf.gp import DisturbanceDataset, subsample
from torchcbf.gp.data import disturbance_targets
from torchcbf.sim import ComputedTorquePD, MujocoLoop, SimLog

__all__ = [
    "ClutterController",
    "ClutterGP",
    "clutter_filter",
    "clutter_gp",
    "episode_measures",
    "gp_config",
    "run_clutter_episodes",
]

F64 = torch.float64
# States between GP-bound checks along a run (every GP_STRIDE-th step).
GP_STRIDE = 5
# Visited states between operating-region samples (franka's choice).
REGION_STRIDE = 5


class _StepMean:
    """``mean(x)``: this step's GP mean, computed once and shared by the
    nominal and the filter."""

    def __init__(self, gp) -> None:
        self.gp = gp
        self.value: torch.Tensor | None = None

    def update(self, x: torch.Tensor) -> torch.Tensor:
        self.value = self.gp.mean(x)
        return self.value

    def mean(self, x: torch.Tensor) -> torch.Tensor:
        v = self.value
        if v is None or tuple(v.shape[:-1]) != tuple(x.shape[:-1]):
            raise ShapeError("the step's GP mean does not match `x`")
        return v

    __call__ = mean


def clutter_filter(
    spec: MethodSpec, scenario: ClutterScenario, panda, cell, gp, eta_bar
) -> SafetyFilter | None:
    """The safety filter of ``spec`` on the scene's rows (``None``: nominal).

    ε as in :func:`torchcbf.experiments.franka.build_filter`: constant
    ``ε_0`` for ISSf-HOCBF, ``ε_0 exp(−λψ)`` (or its bounded variant) for
    GP-P-HOCBF.
    """
    if spec.kind == "nominal":
        return None
    return method_filter(spec, cell, scenario, panda, gp, eta_bar)


class ClutterController:
    """Controller ``(t, x) -> (u, extras)``: one method over ``E`` episodes,
    each with its own obstacles, in one filter call per step.

    Extras per step and episode: ``h_geo`` (the smallest sphere or table row
    ``h``), ``h_joint`` (the smallest joint-limit row), ``feasible`` and
    ``solver_flags``.

    Example:
        HOCBF on three random clutters (a zero GP mean), one step at ``q(0)``:

        >>> import torch
        >>> from torchcbf.experiments.clutter import (
        ...     ClutterScenario, clutter_panda, draw_clutter)
        >>> from torchcbf.experiments.clutter_run import ClutterController
        >>> from torchcbf.experiments.evaluation_methods import EVALUATION_METHODS
        >>> class ZeroMean:
        ...     def mean(self, x):
        ...         return torch.zeros(*x.shape[:-1], 7, dtype=x.dtype)
        >>> scene, panda = ClutterScenario(), clutter_panda()
        >>> eps = draw_clutter(3, scene, panda, seed=0)
        >>> spec = EVALUATION_METHODS["hocbf"]
        >>> ctrl = ClutterController(panda, scene, spec, ZeroMean(), 0.1, eps)
        >>> q0 = torch.tensor(scene.q0, dtype=torch.float64).expand(3, 7)
        >>> x = torch.cat([q0, torch.zeros_like(q0)], -1)
        >>> u, extras = ctrl(0.0, x)
        >>> u.shape, sorted(extras), bool((extras["h_geo"] > 0).all())
        (torch.Size([3, 7]), ['feasible', 'h_geo', 'h_joint', 'solver_flags'], True)
    """

    def __init__(
        self, panda, scenario: ClutterScenario, spec: MethodSpec, gp, eta_bar, episodes
    ) -> None:
        n = len(episodes)
        self.mean = _StepMean(gp)
        self.nominal = ComputedTorquePD(
            panda,
            clutter_reference(scenario),
            kp=scenario.kp,
            kd=scenario.kd,
            disturbance_model=self.mean,
        )
        self.cell = scene_cell(scenario, panda, episodes.centers, episodes.radii)
        self.n_geo = self.cell.num_rows - int(self.cell.joint_rows.shape[0])
        eta = torch.full((n,), float(eta_bar), dtype=F64)
        self.filter = clutter_filter(spec, scenario, panda, self.cell, self.mean, eta)
        self.filter_seconds = 0.0
        self.calls = 0

    def __call__(self, t: float, x: torch.Tensor):
        self.mean.update(x)
        u_nom = self.nominal(t, x)
        ones = torch.ones(x.shape[0], dtype=F64)
        if self.filter is None:
            u, h = u_nom, self.cell(x)
            feasible, flags = ones, torch.zeros_like(ones)
        else:
            start = time.perf_counter()
            u, info = self.filter(x, u_nom)
            self.filter_seconds += time.perf_counter() - start
            h = info.diag[0].h
            feasible, flags = info.feasible.to(F64), solver_flags(info)
        self.calls += 1
        extras = {
            "h_geo": h[..., : self.n_geo].amin(-1),
            "h_joint": h[..., self.n_geo :].amin(-1),
            "feasible": feasible,
            "solver_flags": flags,
        }
        return u.detach(), {k: v.detach() for k, v in extras.items()}


def run_clutter_episodes(
    scenario: ClutterScenario,
    panda,
    spec: MethodSpec,
    gp,
    eta_bar: float,
    episodes: ClutterEpisodes,
    *,
    dt: float | None = None,
    stepper: str = "auto",
    progress: bool = True,
) -> tuple[SimLog, ClutterController]:
    """Run ``spec`` over ``episodes`` (one MuJoCo environment each) for
    ``scenario.horizon`` seconds with the disturbance on; the scene is checked
    first (:func:`~torchcbf.experiments.clutter.check_scene`)."""
    check_scene(scenario, panda, episodes)
    ctrl = ClutterController(panda, scenario, spec, gp, eta_bar, episodes)
    loop = MujocoLoop(
        panda,
        len(episodes),
        disturbance_scale=scenario.disturbance_scale,
        dt=scenario.dt if dt is None else dt,
        stepper=stepper,
    )
    q0 = torch.tensor(scenario.q0, dtype=F64)
    with torch.no_grad(), quiet_divergence():
        log = loop.run(ctrl, scenario.horizon, q0=q0, progress=progress)
    return log, ctrl


def gp_config(scenario: ClutterScenario) -> FrankaScenario:
    """The paper pipeline's settings for this scene's GP (round 1 only: the
    clutter exploration is round 2, :func:`clutter_gp`)."""
    return FrankaScenario(
        q0=scenario.q0,
        q_mid=scenario.q_goal,
        overshoot=1.0,
        duration=scenario.duration,
        horizon=scenario.horizon,
        kp=scenario.kp,
        kd=scenario.kd,
        disturbance_scale=scenario.disturbance_scale,
        gp_points=scenario.gp_points,
        noise_bound=scenario.noise_bound,
        lengthscale=scenario.lengthscale,
        rkhs_safety_factor=scenario.rkhs_safety_factor,
        collection_envs=scenario.collection_envs,
        collection_target_std=scenario.collection_target_std,
        collection_rounds=1,
        exploration_methods=(),
        region_radius=scenario.region_radius,
        seed=scenario.seed,
    )


class ClutterGP:
    """The scene's GP, its ``η̄`` over the visited region and its data sizes.

    Example:
        >>> import torch
        >>> from torchcbf.experiments.clutter_run import ClutterGP
        >>> class Stub:
        ...     rkhs_bound = torch.ones(7)
        >>> ClutterGP(Stub(), 2.0, 100, 50, 40).record()["eta_bar_sq"]
        4.0
    """

    def __init__(
        self, gp, eta_bar: float, n_transitions: int, region: int, points: int
    ) -> None:
        self.gp = gp
        self.eta_bar = float(eta_bar)
        self.n_transitions = int(n_transitions)
        self.region_states = int(region)
        self.points = int(points)

    def record(self) -> dict:
        """JSON fields describing the GP."""
        return {
            "eta_bar": self.eta_bar,
            "eta_bar_sq": self.eta_bar**2,
            "rkhs_bound": self.gp.rkhs_bound.tolist(),
            "gp_points": self.points,
            "gp_transitions_collected": self.n_transitions,
            "gp_region_states": self.region_states,
        }


def _round_targets(cfg: FrankaScenario, panda, rounds):
    """Targets of every round at its own ``dt``, then the GP's ``M`` points
    (farthest-point subsampling) and the operating region, as
    :func:`~torchcbf.experiments.franka.gp_data_from_transitions` does."""
    parts = [
        disturbance_targets(
            x, u, xn, dt, panda, noise_bound=cfg.noise_bound, seed=cfg.seed + i
        )
        for i, (x, u, xn, dt) in enumerate(rounds)
    ]
    xs, ys = subsample(
        torch.cat([d.x for d in parts]),
        torch.cat([d.y for d in parts]),
        cfg.gp_points,
        method="farthest",
        seed=cfg.seed,
    )
    states = torch.cat([x for x, *_ in rounds])
    region = operating_region(states[::REGION_STRIDE], cfg.region_radius, cfg.seed)
    dataset = DisturbanceDataset(x=xs, y=ys, noise_bound=cfg.noise_bound)
    return dataset, region, int(states.shape[0])


def clutter_gp(scenario: ClutterScenario, panda, *, progress: bool = True) -> ClutterGP:
    """Collect the scene's disturbance data (two rounds, see the module; each
    round's targets at its own step) and fit the GP; ``η̄`` is the largest
    ``η(x)`` over the tube around every visited state."""
    cfg = gp_config(scenario)
    rounds = [collect_transitions(cfg, panda, progress=progress)]
    if scenario.explore_episodes:
        dataset, region, _ = _round_targets(cfg, panda, rounds)
        gp = fit_gp(cfg, dataset)
        eta = gp.max_error_bound(region)
        clutter = draw_clutter(
            scenario.explore_episodes, scenario, panda, seed=scenario.seed + 10_000
        )
        spec = EVALUATION_METHODS["gp-p-hocbf-lam0"]
        log, _ = run_clutter_episodes(
            scenario, panda, spec, gp, eta, clutter, progress=progress
        )
        x2, u2, xn2 = transitions_inside_limits(panda, log, cfg.collection_limit_margin)
        rounds.append((x2, u2, xn2, log.dt))
    dataset, region, n = _round_targets(cfg, panda, rounds)
    gp = fit_gp(cfg, dataset)
    return ClutterGP(gp, gp.max_error_bound(region), n, region.shape[0], len(dataset))


def _gp_counts(panda, gp, eta_bar, log: SimLog, scale: float) -> dict:
    """Per episode, at every ``GP_STRIDE``-th valid state: how many states
    were checked, where ``‖μ − δ‖ > η(x)`` (the pointwise bound fails), where
    ``‖μ − δ‖ > η̄`` and where ``η(x) > η̄`` (outside the region of ``η̄``)."""
    xs = log.states()[::GP_STRIDE]
    valid = log.valid()[::GP_STRIDE]
    n = xs.shape[1]
    out = {
        k: torch.zeros(n, dtype=torch.int64) for k in ("checked", "bound", "bar", "out")
    }
    ratio = torch.zeros(n, dtype=F64)
    with torch.no_grad():
        for xc, vc in zip(xs.split(50), valid.split(50), strict=True):
            err = (gp.mean(xc) - true_disturbance(panda, xc, scale)).norm(dim=-1)
            eta = gp.error_bound(xc)
            out["checked"] += vc.sum(0)
            out["bound"] += ((err > eta) & vc).sum(0)
            out["bar"] += ((err > eta_bar) & vc).sum(0)
            out["out"] += ((eta > eta_bar) & vc).sum(0)
            ratio = torch.maximum(ratio, torch.where(vc, err / eta, 0.0).amax(0))
    return {**out, "max_error_over_eta": ratio}


def episode_measures(
    scenario: ClutterScenario,
    panda,
    log: SimLog,
    ctrl: ClutterController,
    episodes: ClutterEpisodes,
    gp: ClutterGP,
) -> dict[str, torch.Tensor]:
    """What each of the ``E`` episodes measured, as `(E,)` tensors (and the
    clearance over time `(T, E)` under ``"clearance"``).

    ``clearance`` is MuJoCo's: the smallest distance of any arm sphere to an
    obstacle or the table (negative: inside); ``inside_steps`` counts the
    steps where it is negative; ``row_violation_steps`` the steps where a
    sphere or table row had ``h < 0`` (the barrier's own measure) and
    ``joint_violation_steps`` a joint row.
    """
    obstacle, table = link_clearance(
        panda.model, log.q, episodes.centers, episodes.radii, scenario.table_height
    )
    clearance = torch.minimum(obstacle, table)
    q_d, _, _ = clutter_reference(scenario)(log.t)
    feasible = log.extras["feasible"] > 0.5
    checks = _gp_counts(panda, gp.gp, gp.eta_bar, log, scenario.disturbance_scale)
    return {
        "clearance": clearance,
        "closest_distance": clearance.amin(0),
        "closest_obstacle_distance": obstacle.amin(0),
        "closest_table_distance": table.amin(0),
        "inside_steps": (clearance < 0).sum(0),
        "inside_obstacle_steps": (obstacle < 0).sum(0),
        "inside_table_steps": (table < 0).sum(0),
        "row_violation_steps": (log.extras["h_geo"] < 0).sum(0),
        "joint_violation_steps": (log.extras["h_joint"] < 0).sum(0),
        "infeasible_steps": (~feasible).sum(0),
        "uncertified_steps": ((log.extras["solver_flags"].to(torch.int64) & 1) > 0).sum(
            0
        ),
        "gp_states_checked": checks["checked"],
        "gp_bound_violations": checks["bound"],
        "gp_error_above_eta_bar": checks["bar"],
        "outside_gp_region": checks["out"],
        "gp_max_error_over_eta": checks["max_error_over_eta"],
        "tracking_rmse": (log.q - q_d.unsqueeze(1)).pow(2).mean((0, 2)).sqrt(),
        "diverged": log.diverged.clone(),
    }
