"""A policy trained through the safety filter (BarrierNet-style).

:class:`NominalMLP` maps the state ``x = [q, q']`` and the reference
``[q_d, q̇_d, q̈_d]`` to a nominal torque; :class:`FilteredPolicy` puts the
scenario's GP-P-HOCBF :class:`~torchcbf.SafetyFilter` after it, so the
command it returns is the filter's answer to the MLP's nominal, and gradients
of a loss on that command reach the MLP's weights through the QP.

Training (:func:`train_policy`) imitates the computed-torque nominal *through
the same filter*: the loss is ``‖(π_F(x) − F(x, u_CT(x)))/σ_u‖²`` averaged over
states visited by torch rollouts (:func:`collect_imitation_data`), with
``π_F = F ∘ MLP`` and ``F`` the filter. As in BarrierNet, what is deployed is
the MLP and the filter together, so the loss is put on their output: where the
barrier row is active the filter overrides the nominal's component along the
row, and the gradient through the QP (which is zero for that component) leaves
the MLP free there instead of spending capacity to match a torque that is
never applied; where the row is inactive it is plain imitation of the
nominal. Imitating the unfiltered nominal would instead train the MLP on
targets that differ from what the robot applies near the obstacle. The
filter's own parameters (ε, gains) are held fixed: it is the safety layer,
not something the imitation loss may trade away.

The data come from the expert's filtered closed loop and, with
``dagger_rounds``, from the policy's own filtered closed loop labelled by the
expert (DAgger), so the MLP sees the states its own errors lead to.
:func:`evaluate_in_mujoco` then runs the policy and the computed-torque
nominal, both through the filter, side by side in MuJoCo on the same episodes.
"""

from __future__ import annotations

from dataclasses import dataclass

import torch
from torch import nn

import torchcbf as tc
from torchcbf._validation import check_finite
from torchcbf.errors import ConfigurationError, ShapeError
from torchcbf.tuning.rollout import GroupMean, PandaScenarios, PandaTuningModel

__all__ = [
    "FilteredPolicy",
    "ImitationData",
    "NominalMLP",
    "collect_imitation_data",
    "evaluate_in_mujoco",
    "fit_policy",
    "imitation_filter",
    "scenario_gps",
    "train_policy",
]

NQ = 7
N_FEATURES = 5 * NQ  # q, q', q − q_d, q' − q̇_d, q̈_d


def _reference_rows(ref, t: float, n: int) -> torch.Tensor:
    """`(n, 21)` ``[q_d, q̇_d, q̈_d]`` of ``ref(t)`` (shared by every row)."""
    q_d, qd_d, qdd_d = ref(t)
    return torch.cat([q_d, qd_d, qdd_d], -1).expand(n, 3 * NQ)


class NominalMLP(nn.Module):
    """``u_nom = μ_u + σ_u · MLP((φ − μ_φ)/σ_φ)``, ``φ = [q, q', q − q_d, q' − q̇_d,
    q̈_d]``.

    The tracking errors are features of their own because the
    computed-torque nominal is dominated by ``K_p e + K_d ė``: errors of
    millirad would be lost next to ``q`` and ``q_d`` of order one after the
    standardisation. :meth:`fit_normalisation` sets ``μ_φ, σ_φ`` and ``μ_u,
    σ_u`` from data (before that: 0, 1 and 0, the torque limits), so a tanh
    MLP starts in its linear range whatever the units.

    Args:
        torque_limits: `(7,)` limits [Nm], the output scale until fitted.
        hidden: widths of the tanh hidden layers.
        seed: seed of the weight initialisation (the global RNG is untouched).

    Example:
        >>> import torch
        >>> from torchcbf.tuning import NominalMLP
        >>> mlp = NominalMLP(torch.full((7,), 87.0, dtype=torch.float64), hidden=(8,))
        >>> mlp(torch.zeros(3, 14, dtype=torch.float64),
        ...     torch.zeros(3, 21, dtype=torch.float64)).shape
        torch.Size([3, 7])
    """

    def __init__(self, torque_limits, *, hidden=(64, 64), seed: int = 0) -> None:
        super().__init__()
        limits = torch.as_tensor(torque_limits, dtype=torch.float64).reshape(-1)
        if limits.numel() != NQ or not bool((limits > 0).all()):
            raise ConfigurationError(
                f"expected `torque_limits` of 7 positive values, got {limits.tolist()}"
            )
        widths = [N_FEATURES, *[int(w) for w in hidden], NQ]
        if any(w < 1 for w in widths):
            raise ConfigurationError(f"expected `hidden` widths >= 1, got {hidden}")
        with torch.random.fork_rng(devices=[]):
            torch.manual_seed(int(seed))
            layers: list[nn.Module] = []
            for i, (a, b) in enumerate(zip(widths[:-1], widths[1:], strict=True)):
                layers.append(nn.Linear(a, b, dtype=torch.float64))
                if i < len(widths) - 2:
                    layers.append(nn.Tanh())
            self.net = nn.Sequential(*layers)
        self.register_buffer("in_mean", torch.zeros(N_FEATURES, dtype=torch.float64))
        self.register_buffer("in_std", torch.ones(N_FEATURES, dtype=torch.float64))
        self.register_buffer("out_mean", torch.zeros(NQ, dtype=torch.float64))
        self.register_buffer("out_scale", limits.clone())
        self.register_buffer("torque_limits", limits.clone())

    @staticmethod
    def features(x: torch.Tensor, ref: torch.Tensor) -> torch.Tensor:
        """`(B, 35)` features of states `(B, 14)` and references `(B, 21)`."""
        q, qd = x[..., :NQ], x[..., NQ:]
        q_d, qd_d, qdd_d = ref[..., :NQ], ref[..., NQ : 2 * NQ], ref[..., 2 * NQ :]
        return torch.cat([q, qd, q - q_d, qd - qd_d, qdd_d], -1)

    @torch.no_grad()
    def fit_normalisation(self, x, ref, u) -> None:
        """Standardise the features and the torques with their data statistics
        (``σ_u`` floored at 1 % of the limits: a joint whose torque barely
        varies must not blow its errors up in the loss)."""
        phi = self.features(x, ref)
        self.in_mean.copy_(phi.mean(0))
        self.in_std.copy_(phi.std(0).clamp_min(1e-3))
        self.out_mean.copy_(u.mean(0))
        self.out_scale.copy_(torch.maximum(u.std(0), 0.01 * self.torque_limits))

    def forward(self, x: torch.Tensor, ref: torch.Tensor) -> torch.Tensor:
        """`(B, 7)` nominal torques.

        Raises:
            ShapeError: ``x`` not `(B, 14)` or ``ref`` not `(B, 21)`.
            NonFiniteError: NaN or inf in ``x`` or ``ref``.
        """
        if (
            x.dim() != 2
            or x.shape[-1] != 2 * NQ
            or tuple(ref.shape)
            != (
                x.shape[0],
                3 * NQ,
            )
        ):
            raise ShapeError(
                f"expected `x` (B, 14) and `ref` (B, 21), got {tuple(x.shape)} and "
                f"{tuple(ref.shape)}"
            )
        check_finite(x, "x")
        check_finite(ref, "ref")
        z = (self.features(x, ref) - self.in_mean) / self.in_std
        return self.out_mean + self.out_scale * self.net(z)


class FilteredPolicy(nn.Module):
    """``π_F(x, r) = F(x, MLP(x, r))``: a :class:`NominalMLP` followed by a
    :class:`~torchcbf.SafetyFilter` (one row per batch element: obstacle, η̄
    and GP of that element).

    Args:
        mlp: the :class:`NominalMLP` (shared, so training it trains this).
        safety_filter: the filter, e.g. :func:`imitation_filter` or
            :meth:`TunedParameters.safety_filter
            <torchcbf.tuning.TunedParameters.safety_filter>`.

    Example:
        >>> import torch
        >>> import torchcbf as tc
        >>> from torchcbf.tuning import FilteredPolicy, NominalMLP
        >>> class Row(torch.nn.Module):  # a stand-in constraint: u_0 >= 5
        ...     def constraints(self, x):
        ...         A = torch.zeros(*x.shape[:-1], 1, 7, dtype=x.dtype)
        ...         A[..., 0, 0] = 1.0
        ...         return A, torch.full((*x.shape[:-1], 1), 5.0, dtype=x.dtype), {}
        >>> filt = tc.SafetyFilter([Row()], u_min=-87.0, u_max=87.0)
        >>> pi = FilteredPolicy(NominalMLP(torch.full((7,), 87.0), hidden=(8,)), filt)
        >>> u, info = pi(torch.zeros(2, 14, dtype=torch.float64),
        ...              torch.zeros(2, 21, dtype=torch.float64))
        >>> u.shape, bool(info.feasible.all()), bool((u[:, 0] >= 5 - 1e-9).all())
        (torch.Size([2, 7]), True, True)
    """

    def __init__(self, mlp: NominalMLP, safety_filter) -> None:
        super().__init__()
        self.mlp = mlp
        self.safety_filter = safety_filter

    def forward(self, x: torch.Tensor, ref: torch.Tensor):
        """``(u `(B, 7)`, FilterInfo)``: the filter's answer to the MLP's
        nominal at ``x``."""
        return self.safety_filter(x, self.mlp(x, ref))


@dataclass
class ImitationData:
    """States visited by the rollouts and the expert's labels, one row each.

    Attributes:
        x: `(N, 14)` states.
        ref: `(N, 21)` references ``[q_d, q̇_d, q̈_d]`` at those states' times.
        u_expert: `(N, 7)` the computed-torque nominal through the filter.
        u_nominal: `(N, 7)` the computed-torque nominal itself.
        center, eta_bar, group: `(N, 3)`, `(N,)`, `(N,)` the row's obstacle,
            η̄ and GP.

    Example:
        >>> import torch
        >>> from torchcbf.tuning import ImitationData
        >>> def rows(n):  # n zero rows
        ...     z = lambda *shape: torch.zeros(n, *shape, dtype=torch.float64)
        ...     return ImitationData(z(14), z(21), z(7), z(7), z(3), z(),
        ...                          torch.zeros(n, dtype=torch.int64))
        >>> data = ImitationData.cat([rows(3), rows(2)])  # e.g. two DAgger rounds
        >>> len(data), data.x.shape, data.ref.shape, data.u_expert.shape
        (5, torch.Size([5, 14]), torch.Size([5, 21]), torch.Size([5, 7]))
    """

    x: torch.Tensor
    ref: torch.Tensor
    u_expert: torch.Tensor
    u_nominal: torch.Tensor
    center: torch.Tensor
    eta_bar: torch.Tensor
    group: torch.Tensor

    def __len__(self) -> int:
        return int(self.x.shape[0])

    @staticmethod
    def cat(parts) -> ImitationData:
        """The rows of every part of ``parts``."""
        names = ("x", "ref", "u_expert", "u_nominal", "center", "eta_bar", "group")
        return ImitationData(
            *(torch.cat([getattr(p, n) for p in parts]) for n in names)
        )


def collect_imitation_data(
    model: PandaTuningModel,
    filt,
    *,
    dt: float,
    steps: int,
    mlp: NominalMLP | None = None,
    stride: int = 1,
    max_tracking_error: float = 0.5,
) -> ImitationData:
    """Roll the model out (no graph) and label every ``stride``-th state.

    The closed loop applies the filter's answer to the computed-torque nominal
    (``mlp=None``) or to the MLP's nominal (DAgger: the policy drives, the
    expert labels). Either way the label is the expert's filtered command.

    Args:
        model: the :class:`PandaTuningModel` (scenarios, GPs, dynamics).
        filt: the scenarios' filter (one row per scenario).
        dt: step [s]; steps: number of steps; stride: keep every stride-th.
        max_tracking_error: in a DAgger rollout, a row whose
            ``max_j |q_j − q_d,j|`` exceeds it [rad] stops there (a runaway
            policy); the expert's rows always run to the end.
    """
    if not (isinstance(steps, int) and steps >= 1 and stride >= 1):
        raise ConfigurationError(
            f"expected `steps`, `stride` >= 1, got {steps}, {stride}"
        )
    sc = model.sc
    x = model.x0()
    alive = torch.ones(x.shape[0], dtype=torch.bool)
    parts = []
    with torch.no_grad():
        for k in range(steps):
            t = k * dt
            u_nom = model.nominal(t, x)
            u_exp, _ = filt(x, u_nom)
            ref = _reference_rows(model.reference, t, x.shape[0])
            if k % stride == 0:
                parts.append((alive.clone(), x, ref, u_exp, u_nom))
            u = u_exp if mlp is None else filt(x, mlp(x, ref))[0]
            qd = x[:, NQ:] + dt * model.acceleration(t, x, u)
            x_new = torch.cat([x[:, :NQ] + dt * qd, qd], -1)
            # a DAgger rollout whose policy runs away: the row stops (frozen,
            # no longer recorded) once it leaves the region the expert's data
            # and the GP cover, so the data hold no meaningless states
            q_next = model.reference((k + 1) * dt)[0]
            far = (x_new[:, :NQ] - q_next).abs().amax(-1) > max_tracking_error
            far &= mlp is not None  # the expert is held off the reference by
            # the filter near the obstacle (the reference runs through it)
            alive &= torch.isfinite(x_new).all(-1) & ~far
            x = torch.where(alive.unsqueeze(-1), x_new, x)
    keep = torch.cat([p[0] for p in parts])
    n = len(parts)
    cols = [torch.cat([p[i] for p in parts])[keep] for i in range(1, 5)]
    return ImitationData(
        *cols,
        sc.center.repeat(n, 1)[keep],
        sc.eta_bar.repeat(n)[keep],
        sc.group.repeat(n)[keep],
    )


class _CachedRows(nn.Module):
    """A constraint whose rows at one state tensor are computed once.

    In imitation training the states are data and the filter's parameters are
    frozen, so ``A(x), b(x)`` carry no gradient and are the same every
    iteration; caching them leaves the filter's QP (and its gradient in
    ``u_nom``) exactly as it is and saves the barrier chain per step (about
    90 % of an iteration). Any other ``x`` is passed to the wrapped row.
    """

    def __init__(self, inner, x: torch.Tensor) -> None:
        super().__init__()
        self.inner = inner
        self.x = x
        with torch.no_grad():  # no graph: detached rows
            self.rows = inner.constraints(x)

    def constraints(self, x: torch.Tensor):
        return self.rows if x is self.x else self.inner.constraints(x)


def imitation_filter(
    params, panda, radius: float, data: ImitationData, gps, limits, *, cache=True
):
    """The filter of ``params`` with one row per row of ``data`` (its obstacle,
    η̄ and GP); ``params`` is frozen (only the MLP learns). ``cache``: compute
    the rows at ``data.x`` once (:class:`_CachedRows`; called on that very
    tensor the filter then answers exactly as without the cache)."""
    params.requires_grad_(False)
    gp = GroupMean(gps, data.group)
    filt = params.safety_filter(panda, data.center, radius, gp, data.eta_bar, limits)
    if not cache:
        return filt
    return tc.SafetyFilter(
        [_CachedRows(filt.constraint_modules[0], data.x)],
        u_min=filt.u_min,
        u_max=filt.u_max,
        backend=filt.backend,
        warn_infeasible=False,
    )


def train_policy(
    policy: FilteredPolicy,
    data: ImitationData,
    *,
    iterations: int,
    lr: float = 3e-3,
    seed: int = 0,
    progress: bool = True,
) -> list[float]:
    """Adam on the MLP of ``policy`` (full batch), the loss through the filter:
    ``mean(((π_F(x, r) − u_expert)/σ_u)²)`` (1 is the variance of the labels).

    ``policy.safety_filter`` must have one row per row of ``data``
    (:func:`imitation_filter`). Returns the loss of every iteration (before its
    step).
    """
    from tqdm.auto import tqdm

    if not (isinstance(iterations, int) and iterations >= 1):
        raise ConfigurationError(f"expected `iterations` an int >= 1, got {iterations}")
    torch.manual_seed(seed)
    opt = torch.optim.Adam(policy.mlp.parameters(), lr=lr)
    scale = policy.mlp.out_scale
    losses = []
    bar = tqdm(range(iterations), disable=not progress, desc="policy")
    for _ in bar:
        opt.zero_grad()
        u, _ = policy(data.x, data.ref)
        loss = ((u - data.u_expert) / scale).pow(2).mean()
        loss.backward()
        opt.step()
        losses.append(float(loss.detach()))
        bar.set_postfix(loss=f"{losses[-1]:.4g}")
    return losses


def fit_policy(
    mlp: NominalMLP,
    params,
    panda,
    scenario,
    scenarios: PandaScenarios,
    gps,
    *,
    dt: float,
    steps: int,
    iterations: int,
    dagger_rounds: int = 1,
    lr: float = 3e-3,
    seed: int = 0,
    progress: bool = True,
) -> tuple[list[float], ImitationData]:
    """Train ``mlp`` through the filter of ``params`` on ``scenarios``.

    The expert's filtered rollouts give the first data; each of the
    ``dagger_rounds`` then trains (``iterations`` Adam steps), rolls the
    policy itself out through the filter and adds the states it visits,
    labelled by the expert; a last training pass uses all the data. The
    normalisation is fitted once, on the expert's data (so the loss keeps one
    scale across rounds).

    Returns:
        ``(losses, data)``: every iteration's loss (rounds concatenated) and
        the final data set.
    """
    model = PandaTuningModel(panda, scenario, scenarios, gps)
    limits = panda.torque_limits * scenario.torque_scale
    r = scenario.obstacle_radius
    params.requires_grad_(False)
    filt = params.safety_filter(
        panda, scenarios.center, r, model.gp, scenarios.eta_bar, limits
    )
    data = collect_imitation_data(model, filt, dt=dt, steps=steps)
    mlp.fit_normalisation(data.x, data.ref, data.u_expert)
    losses: list[float] = []
    for k in range(dagger_rounds + 1):
        policy = FilteredPolicy(
            mlp, imitation_filter(params, panda, r, data, gps, limits)
        )
        losses += train_policy(
            policy, data, iterations=iterations, lr=lr, seed=seed + k, progress=progress
        )
        if k < dagger_rounds:
            more = collect_imitation_data(model, filt, dt=dt, steps=steps, mlp=mlp)
            data = ImitationData.cat([data, more])
    return losses, data


def scenario_gps(
    panda, scenario, scales, *, seed: int, envs: int = 2, dt: float = 0.001
) -> list[tuple[object, float]]:
    """One ``(gp, η̄)`` per disturbance scale: the uncompensated nominal on
    ``envs`` perturbed references in MuJoCo at step ``dt`` (round 1 of the
    scenario's collection; ``dt`` above 1 ms only to make a smoke run short:
    the targets ``(q'_{k+1} − q'_k)/dt − [f + g u]`` are those of MuJoCo's
    Euler step at any ``dt``), ``scenario.gp_points`` points, η̄ over the tube
    around the visited states."""
    from dataclasses import replace

    from torchcbf.experiments.franka import (
        collection_targets,
        fit_gp,
        gp_data_from_transitions,
        transitions_inside_limits,
    )
    from torchcbf.sim import ComputedTorquePD, MujocoLoop, QuinticReference

    out = []
    for g, c in enumerate(torch.as_tensor(scales, dtype=torch.float64).tolist()):
        cfg = replace(
            scenario, disturbance_scale=c, seed=seed + g, collection_envs=envs
        )
        q0 = torch.tensor(cfg.q0, dtype=torch.float64)
        ref = QuinticReference(q0, collection_targets(cfg), cfg.duration, overshoot=1.0)
        nominal = ComputedTorquePD(panda, ref, kp=cfg.kp, kd=cfg.kd)
        loop = MujocoLoop(panda, envs, disturbance_scale=c, dt=dt)
        with torch.no_grad():
            log = loop.run(nominal, cfg.duration, q0=q0, progress=False)
        x, u, xn = transitions_inside_limits(panda, log, cfg.collection_limit_margin)
        data = gp_data_from_transitions(cfg, panda, x, u, xn, log.dt)
        gp = fit_gp(cfg, data.dataset)
        out.append((gp, float(gp.max_error_bound(data.region))))
    return out


class _SideBySide:
    """MuJoCo controller: rows ``[:E]`` the MLP's nominal, rows ``[E:]`` the
    computed-torque nominal, all through one filter call."""

    def __init__(self, model: PandaTuningModel, filt, mlp: NominalMLP, n_policy: int):
        self.model, self.filt, self.mlp, self.E = model, filt, mlp, n_policy

    def __call__(self, t: float, x: torch.Tensor):
        u_nom = self.model.nominal(t, x)
        ref = _reference_rows(self.model.reference, t, self.E)
        u_nom = torch.cat([self.mlp(x[: self.E], ref), u_nom[self.E :]])
        u, info = self.filt(x, u_nom)
        extras = {"feasible": info.feasible.double(), "slack": info.slack.double()}
        return u.detach(), extras


def evaluate_in_mujoco(
    mlp: NominalMLP,
    params,
    panda,
    scenario,
    episodes: PandaScenarios,
    gps,
    *,
    horizon: float = 3.0,
    dt: float | None = None,
) -> dict:
    """The policy and the computed-torque nominal, both through the filter of
    ``params``, on the same ``episodes`` in MuJoCo (true disturbance at each
    episode's scale, its own GP and obstacle).

    Returns:
        ``{"policy": ..., "nominal": ..., "policy_vs_nominal_rmse": ...}``: per
        controller the smallest distance margin ``‖p − c‖ − r`` [m] and ``h``,
        steps with ``h < 0``, infeasible QP steps, diverged episodes, the joint
        tracking RMSE to the reference [rad] (all over episodes); and the RMSE
        between the two joint trajectories of each episode [rad].
    """
    E = len(episodes)
    both = PandaScenarios(
        *(torch.cat([v, v]) for v in (
            episodes.center, episodes.q0, episodes.scale, episodes.group,
            episodes.eta_bar, episodes.mode, episodes.direction, episodes.radius,
        ))
    )  # fmt: skip
    model = PandaTuningModel(panda, scenario, both, gps)
    r = scenario.obstacle_radius
    limits = panda.torque_limits * scenario.torque_scale
    params.requires_grad_(False)
    filt = params.safety_filter(panda, both.center, r, model.gp, both.eta_bar, limits)
    loop = tc.sim.MujocoLoop(panda, 2 * E, disturbance_scale=both.scale, dt=dt)
    with torch.no_grad():
        log = loop.run(
            _SideBySide(model, filt, mlp, E), horizon, q0=both.q0, progress=False
        )
    dist = (log.ee - both.center).norm(dim=-1)  # (T, 2E)
    h = dist.pow(2) - r**2
    q_d, _, _ = model.reference(log.t)
    err = (log.q - q_d.unsqueeze(1)).pow(2).mean(-1)  # (T, 2E)
    out = {}
    for name, cols in (("policy", slice(0, E)), ("nominal", slice(E, 2 * E))):
        out[name] = {
            "min_distance_margin": float(dist[:, cols].min() - r),
            "min_h": float(h[:, cols].min()),
            "violation_steps": int((h[:, cols] < 0).sum()),
            "infeasible_steps": int((log.extras["feasible"][:, cols] < 0.5).sum()),
            "max_slack": float(log.extras["slack"][:, cols].max()),
            "diverged": int(log.diverged[cols].sum()),
            "tracking_rmse": float(err[:, cols].mean().sqrt()),
        }
    gap = (log.q[:, :E] - log.q[:, E:]).pow(2).mean(-1).mean(0).sqrt()
    out["policy_vs_nominal_rmse"] = [float(v) for v in gap]
    out["steps"] = log.n_steps
    out["dt"] = log.dt
    return out
