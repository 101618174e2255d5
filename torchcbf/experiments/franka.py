"""The paper's Franka experiment, end to end.

Pipeline: collect disturbance data in MuJoCo with perturbed references →
fit the GP (fixed ``l``, ``σ_v``; RKHS bound estimated from data) → ``η̄_D``
over the visited region → run every method as one batch of environments with
the disturbance on → metrics, figures. Each step is a function so the
notebook can walk through them.
"""

from __future__ import annotations

import math
import time
from dataclasses import dataclass

import torch
from tqdm.auto import tqdm

from torchcbf.barriers import (
    BoundedExpEpsilon,
    ConstantEpsilon,
    ExpEpsilon,
    SphereBarrier,
)
from torchcbf.experiments.config import FrankaScenario, MethodSpec
from torchcbf.filter import SafetyFilter
from torchcbf.gp import (
    DisturbanceDataset,
    DisturbanceGP,
    estimate_rkhs_bound,
    subsample,
)
from torchcbf.gp.data import disturbance_targets
from torchcbf.methods import method_from_name
from torchcbf.qp import solve_cbf_qp
from torchcbf.robots import Panda
from torchcbf.sim import ComputedTorquePD, MujocoLoop, QuinticReference, SimLog

# States between region samples when forming η̄_D and checking the bound.
_REGION_STRIDE = 5


# bits of the per-step "solver_flags" extra: what the filter reported besides
# feasibility (FilterInfo), counted per method in the JSON
SOLVER_FLAGS = {"uncertified": 1, "solver_fallback": 2, "rows_repaired": 4}


def solver_flags(info) -> torch.Tensor:
    """`...` float64 bit field of :data:`SOLVER_FLAGS` from a FilterInfo."""
    bits = (~info.certified).double() * SOLVER_FLAGS["uncertified"]
    bits = bits + info.fallback.double() * SOLVER_FLAGS["solver_fallback"]
    return bits + info.rows_repaired.double() * SOLVER_FLAGS["rows_repaired"]


def reference(
    config: FrankaScenario, q_target: torch.Tensor | None = None
) -> QuinticReference:
    """The scenario's quintic reference (optionally with perturbed targets `(N, 7)`)."""
    q0 = torch.tensor(config.q0, dtype=torch.float64)
    q_mid = torch.tensor(config.q_mid, dtype=torch.float64)
    return QuinticReference(
        q0,
        q_mid if q_target is None else q_target,
        config.duration,
        overshoot=config.overshoot,
    )


def true_disturbance(panda: Panda, x: torch.Tensor, scale: float) -> torch.Tensor:
    """The acceleration-level disturbance ``δ = −M⁻¹ · scale · (C q' + G)`` `(..., 7)`."""
    q, qd = panda.split_state(x)
    M = panda.mass_matrix(q)
    tau_d = scale * panda.bias(q, qd)
    return -torch.linalg.solve(M, tau_d.unsqueeze(-1)).squeeze(-1)


@dataclass
class GPData:
    """Disturbance data and the visited region they came from."""

    dataset: DisturbanceDataset
    region: torch.Tensor  # (K, 14) states visited by the collection rollouts
    n_transitions: int


def transitions_inside_limits(panda: Panda, log: SimLog, margin: float):
    """Valid ``(x_k, u_k, x_{k+1})`` of ``log`` away from the joint limits.

    MuJoCo's joint-limit constraint forces act only beyond a limit; they are not
    part of δ, so transitions that touch a limit are left out.
    """
    x, u, x_next = log.transitions()
    q_lo, q_hi = panda.q_min + margin, panda.q_max - margin
    inside = ((x[:, :7] > q_lo) & (x[:, :7] < q_hi)).all(-1)
    inside &= ((x_next[:, :7] > q_lo) & (x_next[:, :7] < q_hi)).all(-1)
    return x[inside], u[inside], x_next[inside]


def collection_targets(config: FrankaScenario) -> torch.Tensor:
    """Targets of the round-1 collection references `(collection_envs, 7)`.

    Environment 0 gets the scenario's reference; the others aim at
    ``q_mid + N(0, std²)`` with overshoots drawn from
    ``collection_overshoot_range`` (seeded by ``config.seed``), each overshoot
    folded into its target: ``q0 + a s (q_t − q0)`` becomes a plain move (a = 1).
    """
    gen = torch.Generator().manual_seed(config.seed)
    n = config.collection_envs
    q0 = torch.tensor(config.q0, dtype=torch.float64)
    q_mid = torch.tensor(config.q_mid, dtype=torch.float64)
    noise = config.collection_target_std * torch.randn(
        n, 7, generator=gen, dtype=torch.float64
    )
    noise[0] = 0.0
    lo, hi = config.collection_overshoot_range
    overshoot = lo + (hi - lo) * torch.rand(n, 1, generator=gen, dtype=torch.float64)
    overshoot[0] = config.overshoot
    return q0 + overshoot * (q_mid + noise - q0)


def _nominal_rollouts(config: FrankaScenario, panda: Panda, progress: bool) -> SimLog:
    n = config.collection_envs
    q0 = torch.tensor(config.q0, dtype=torch.float64)
    q_target = collection_targets(config)
    ref = QuinticReference(q0, q_target, config.duration, overshoot=1.0)
    nominal = ComputedTorquePD(panda, ref, kp=config.kp, kd=config.kd)
    loop = MujocoLoop(panda, n, disturbance_scale=config.disturbance_scale)
    return loop.run(nominal, config.duration, q0=q0, progress=progress)


def gp_data_from_transitions(
    config: FrankaScenario, panda: Panda, x, u, x_next, dt
) -> GPData:
    data = disturbance_targets(
        x, u, x_next, dt, panda, noise_bound=config.noise_bound, seed=config.seed
    )
    xs, ys = subsample(
        data.x, data.y, config.gp_points, method="farthest", seed=config.seed
    )
    dataset = DisturbanceDataset(x=xs, y=ys, noise_bound=config.noise_bound)
    return GPData(
        dataset=dataset,
        region=operating_region(x[::_REGION_STRIDE], config.region_radius, config.seed),
        n_transitions=int(x.shape[0]),
    )


def operating_region(states: torch.Tensor, radius: float, seed: int) -> torch.Tensor:
    """Samples of the tube of ``radius`` around visited ``states`` `(K, n)`.

    Returns the states plus, for each, two points on the sphere of ``radius``
    around it (in state units, rad and rad/s). A closed-loop run with a new
    filter never retraces the collection paths exactly; the tube is the
    operating region over which ``η̄_D`` is taken, and every run reports how
    often it left it (``η(x) > η̄``).
    """
    if radius <= 0:
        return states
    gen = torch.Generator().manual_seed(seed + 1)
    d = torch.randn(2, *states.shape, generator=gen, dtype=states.dtype)
    d = radius * d / d.norm(dim=-1, keepdim=True)
    return torch.cat([states, (states + d).reshape(-1, states.shape[-1])])


def collect_transitions(
    config: FrankaScenario, panda: Panda, *, progress: bool = True
) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor, float]:
    """Episodic data collection in MuJoCo with the disturbance on.

    Round 1: the uncompensated nominal tracks perturbed references
    (environment 0 the scenario's; the others aim at ``q_mid + N(0, std²)``
    with overshoots drawn from ``collection_overshoot_range``). Round 2 (when
    ``collection_rounds >= 2``): a provisional GP from the data so far drives the
    ``exploration_methods`` filters along the scenario, so the data also cover
    where safety filters take the arm (backing off the obstacle). Targets are
    ``y = (q'_{k+1} − q'_k)/dt − [f + g u]`` on the D-rows plus uniform noise in
    ``[−σ_v, σ_v]``; later rounds repeat round 2 with the GP of all data so far
    (a filter with a larger η̄ backs off further). ``M`` points are chosen by
    farthest-point sampling from all rounds; the operating region for
    ``η̄_D`` is the tube around every visited state (see :func:`operating_region`).

    Returns:
        ``x_k`` `(K, 14)`, ``u_k`` `(K, 7)`, ``x_{k+1}`` `(K, 14)` of every round
        (away from the joint limits), and ``dt``.
    """
    margin = config.collection_limit_margin
    log = _nominal_rollouts(config, panda, progress)
    x, u, x_next = transitions_inside_limits(panda, log, margin)
    for _ in range(1, config.collection_rounds if config.exploration_methods else 1):
        data = gp_data_from_transitions(config, panda, x, u, x_next, log.dt)
        gp = fit_gp(config, data.dataset)
        eta_bar = gp.max_error_bound(data.region)
        log2, _ = run_methods(
            config,
            panda,
            gp,
            eta_bar,
            methods=config.exploration_methods,
            horizon=config.horizon,
            progress=progress,
        )
        x2, u2, xn2 = transitions_inside_limits(panda, log2, margin)
        x, u, x_next = torch.cat([x, x2]), torch.cat([u, u2]), torch.cat([x_next, xn2])
    return x, u, x_next, log.dt


def collect_gp_data(
    config: FrankaScenario, panda: Panda, *, progress: bool = True
) -> GPData:
    """The GP dataset and operating region from :func:`collect_transitions`."""
    x, u, x_next, dt = collect_transitions(config, panda, progress=progress)
    return gp_data_from_transitions(config, panda, x, u, x_next, dt)


def fit_gp(config: FrankaScenario, dataset: DisturbanceDataset) -> DisturbanceGP:
    """The GP with fixed ``l``, ``σ_v``; ``B`` given or estimated from the data."""
    if config.rkhs_bound is not None:
        B = config.rkhs_bound
    else:
        B = estimate_rkhs_bound(
            dataset.x,
            dataset.y,
            lengthscale=config.lengthscale,
            noise_bound=config.noise_bound,
            safety_factor=config.rkhs_safety_factor,
            seed=config.seed,
        )
    return DisturbanceGP(
        dataset.x,
        dataset.y,
        lengthscale=config.lengthscale,
        noise_bound=config.noise_bound,
        rkhs_bound=B,
    )


def build_filter(
    spec: MethodSpec,
    config: FrankaScenario,
    panda: Panda,
    gp,
    eta_bar: float | torch.Tensor,
    *,
    center: torch.Tensor | None = None,
) -> SafetyFilter | None:
    """The safety filter of one method (``None`` for the unfiltered nominal).

    Args:
        spec: the method.
        config: scenario (obstacle, gains, ε_0, torque limits).
        panda: the robot.
        gp: anything with ``mean(x)``.
        eta_bar: η̄, a float or one per environment `(N,)`.
        center: obstacle centre `(3,)` or one per environment `(N, 3)`;
            default ``config.obstacle_center``.
    """
    if spec.kind == "nominal":
        return None
    own = spec.own_filter(config, panda, gp, eta_bar, center)
    if own is not None:  # e.g. gp-p-hocbf-tuned: its parameters from a file
        return own
    center = config.obstacle_center if center is None else center
    h = SphereBarrier(panda, center, config.obstacle_radius)
    return method_filter(spec, h, config, panda, gp, eta_bar)


def method_filter(spec: MethodSpec, barrier, config, panda: Panda, gp, eta_bar):
    """The filter of method ``spec`` (not the nominal) on ``barrier``'s rows,
    for any scenario with ``eps0``, ``alphas`` and ``torque_scale``: ε
    constant ``ε_0`` for ISSf-HOCBF, ``ε_0 exp(−λψ)`` (or its bounded
    variant) otherwise; the Panda's torque box scaled."""
    if spec.kind == "issf-hocbf":
        eps = ConstantEpsilon(config.eps0)
    elif spec.epsilon == "bounded-exp":
        eps = BoundedExpEpsilon(config.eps0, spec.lam, spec.eps_min)
    else:
        eps = ExpEpsilon(config.eps0, spec.lam)
    cbf = method_from_name(
        spec.kind,
        barrier,
        panda,
        gp,
        alphas=config.alphas,
        eta_bar=eta_bar,
        epsilon=eps,
        shrink_order=1 if spec.shrink_order is None else spec.shrink_order,
    )
    limits = panda.torque_limits * config.torque_scale
    return SafetyFilter([cbf], u_min=-limits, u_max=limits, warn_infeasible=False)


class BatchedMethods:
    """Controller ``(t, x) -> (u, extras)`` running one method per environment.

    All environments share the nominal (computed-torque PD with the GP mean);
    environment ``i`` is filtered by ``filters[i]`` (``None``: unfiltered).
    Extras per step: ``h``, ``h_star``, ``feasible``, ``slack`` and
    ``u_unboxed``, the input the same QP asks for without the torque box (the
    torque a method needs, which the box then hides).
    """

    def __init__(self, panda: Panda, nominal, filters: list, h: SphereBarrier) -> None:
        self.panda = panda
        self.nominal = nominal
        self.filters = filters
        self.h = h
        self.filter_seconds = [0.0] * len(filters)
        self.calls = 0

    def __call__(self, t: float, x: torch.Tensor):
        u_nom = self.nominal(t, x)
        n = x.shape[0]
        u = u_nom.clone()
        h = self.h(x)
        extras = {
            "h_star": h.clone(),
            "feasible": torch.ones(n, dtype=torch.float64),
            "slack": torch.zeros(n, dtype=torch.float64),
            "u_unboxed": u_nom.clone(),
            "u_nom": u_nom.clone(),
            "solver_flags": torch.zeros(n, dtype=torch.float64),
        }
        for i, filt in enumerate(self.filters):
            if filt is None:
                continue
            start = time.perf_counter()
            ui, info = filt(x[i : i + 1], u_nom[i : i + 1])
            self.filter_seconds[i] += time.perf_counter() - start
            u[i] = ui[0]
            extras["feasible"][i] = float(info.feasible[0])
            extras["slack"][i] = info.slack[0]
            extras["h_star"][i] = info.diag[0].h_star[0]
            extras["solver_flags"][i] = solver_flags(info)[0]
            free = solve_cbf_qp(u_nom[i : i + 1], info.A, info.b, -1e12, 1e12)
            extras["u_unboxed"][i] = free.u[0]
        extras["h"] = h
        self.calls += 1
        return u.detach(), {k: v.detach() for k, v in extras.items()}


def run_methods(
    config: FrankaScenario,
    panda: Panda,
    gp: DisturbanceGP,
    eta_bar: float,
    *,
    methods=None,
    horizon: float | None = None,
    progress: bool = True,
) -> tuple[SimLog, BatchedMethods]:
    """Run ``methods`` (default ``config.methods``) as one batch of environments."""
    methods = config.methods if methods is None else methods
    filters = [build_filter(m, config, panda, gp, eta_bar) for m in methods]
    nominal = ComputedTorquePD(
        panda, reference(config), kp=config.kp, kd=config.kd, disturbance_model=gp
    )
    h = SphereBarrier(panda, config.obstacle_center, config.obstacle_radius)
    controller = BatchedMethods(panda, nominal, filters, h)
    loop = MujocoLoop(panda, len(filters), disturbance_scale=config.disturbance_scale)
    q0 = torch.tensor(config.q0, dtype=torch.float64)
    with torch.no_grad():
        log = loop.run(
            controller,
            config.horizon if horizon is None else horizon,
            q0=q0,
            progress=progress,
        )
    return log, controller


def gp_bound_check(
    panda: Panda, gp: DisturbanceGP, x: torch.Tensor, scale: float, eta_bar: float
) -> dict:
    """Where along states ``x`` `(K, 14)` the GP error exceeds η(x) and η̄."""
    with torch.no_grad():
        err = (gp.mean(x) - true_disturbance(panda, x, scale)).norm(dim=-1)
        eta = gp.error_bound(x)
    return {
        "states_checked": int(x.shape[0]),
        "bound_violation_fraction": float((err > eta).double().mean()),
        "eta_bar_violation_fraction": float((err > eta_bar).double().mean()),
        "outside_region_fraction": float((eta > eta_bar).double().mean()),
        "max_error": float(err.max()),
        "max_error_over_eta": float((err / eta).max()),
    }


def method_metrics(
    config: FrankaScenario,
    panda: Panda,
    log: SimLog,
    controller: BatchedMethods,
    gp: DisturbanceGP,
    eta_bar: float,
) -> dict:
    """Per-method metrics from a :func:`run_methods` log.

    Besides safety, feasibility, torque and tracking numbers, each method gets
    the GP check along its own run (every 10th state): the fraction where
    ``‖μ − δ‖ > η(x)`` (the lemma's bound fails), where ``‖μ − δ‖ > η̄`` (the
    constant the filter used is exceeded) and where ``η(x) > η̄`` (the state left
    the region ``η̄_D`` was computed over).
    """
    center = torch.tensor(config.obstacle_center, dtype=torch.float64)
    limits = panda.torque_limits * config.torque_scale
    ref = reference(config)
    q_d, _, _ = ref(log.t)
    h = log.extras["h"]
    flags = log.extras["solver_flags"].to(torch.int64)
    out = {}
    for i, spec in enumerate(config.methods):
        feasible = log.extras["feasible"][:, i] > 0.5
        infeasible_steps = int((~feasible).sum())
        u_req = log.extras["u_unboxed"][:, i]
        u_box = log.u_cmd[:, i]
        first_infeasible = (
            int(torch.nonzero(~feasible)[0, 0]) if infeasible_steps else None
        )
        err = log.q[:, i] - q_d
        valid = log.valid()[::10, i]
        gp_check = gp_bound_check(
            panda, gp, log.states()[::10, i][valid], config.disturbance_scale, eta_bar
        )
        out[spec.label] = {
            "kind": spec.kind,
            "lam": spec.lam,
            "shrink_order": spec.shrink_order,
            "epsilon": spec.epsilon if spec.kind in ("gp-p-hocbf",) else None,
            "min_h": float(h[:, i].min()),
            "min_h_star": float(log.extras["h_star"][:, i].min()),
            "min_distance": float((log.ee[:, i] - center).norm(dim=-1).min()),
            "violation_steps": int((h[:, i] < 0).sum()),
            "infeasible_steps": infeasible_steps,
            "first_infeasible_step": first_infeasible,
            "max_slack": float(log.extras["slack"][:, i].max()),
            **{
                f"{name}_steps": int(((flags[:, i] & bit) > 0).sum())
                for name, bit in SOLVER_FLAGS.items()
            },
            "max_abs_torque": [float(v) for v in u_box.abs().max(dim=0).values],
            "max_torque_ratio": float((u_box.abs() / limits).max()),
            "max_abs_torque_unboxed": [
                _finite_or_none(float(v)) for v in u_req.abs().max(dim=0).values
            ],
            "max_torque_ratio_unboxed": _finite_or_none(
                float((u_req.abs() / limits).max())
            ),
            "clipped_steps": int(log.clipped[:, i].any(dim=-1).sum()),
            "tracking_rmse": float(err.pow(2).mean().sqrt()),
            "diverged": bool(log.diverged[i]),
            "filter_ms_per_step": 1e3
            * controller.filter_seconds[i]
            / max(controller.calls, 1),
            "gp_bound_violation_fraction": gp_check["bound_violation_fraction"],
            "gp_error_above_eta_bar_fraction": gp_check["eta_bar_violation_fraction"],
            "outside_gp_region_fraction": gp_check["outside_region_fraction"],
        }
    return out


def _finite_or_none(v: float):
    return v if math.isfinite(v) and abs(v) < 1e9 else None


def progress_bar(iterable, enabled: bool, **kwargs):
    """tqdm when ``enabled``, else the iterable."""
    return tqdm(iterable, **kwargs) if enabled else iterable
