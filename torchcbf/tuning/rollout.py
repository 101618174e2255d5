"""Differentiable batched closed-loop rollouts with the safety filter in the loop.

The state is ``x = [q, q']`` of a second-order system and the step is MuJoCo's
semi-implicit Euler at the control period ``dt`` with a zero-order hold:

    q'_{k+1} = q'_k + dt · q''(x_k, u_k),   q_{k+1} = q_k + dt · q'_{k+1},

with ``u_k`` the filter's answer (exact backend) to the nominal at ``x_k``.
Everything is torch, so the loss is differentiable w.r.t. the filter's
parameters (ε, gains) through the commands and through the states.

Truncated back-propagation (``tbptt = W``): the loss of every window of ``W``
steps is back-propagated at the end of that window and the state is then
detached, so memory stays that of ``W`` steps and the gradient keeps the
parameters' effect on the next ``W`` steps' states (plus their direct effect
on every command). We chose it because the filter's effect on the state decays
on the time scale of the PD and barrier gains (``1/k`` ≈ 0.1–0.2 s): windows
of that length keep the part of the gradient that matters, while full
back-propagation through thousands of steps costs memory linear in the horizon
and brings the exploding products of a stiff closed loop. ``tbptt=None``
back-propagates the whole horizon (used by the gradient checks).

:class:`PandaTuningModel` is the Panda of the paper's scenario:
``q'' = f + g u + D(μ + δ̃)`` over a batch of randomised scenarios (obstacle
centre, ``q(0)``, disturbance scale), each with its own GP as in
``torchcbf evaluate``. Per scenario the disturbance ``δ̃`` is one of
(``mode``): ``0`` the true disturbance ``δ = −M⁻¹ c (C q' + G)`` that MuJoCo
applies (the GP error ``δ − μ`` is whatever it is), ``1`` a constant random
direction in the η̄ ball (``μ + ρ η̄ d``, ``‖d‖ = 1``, ``ρ ~ U[0, 1]``), ``2``
the worst case for the barrier (``μ − η̄ a_D/‖a_D‖``, ``a_D = ∂ψ_1/∂q'``, which
lowers ``ψ̇_1`` the most). So ε is tuned against the bound, not the mean only.
MuJoCo's joint-limit forces are not modelled (the scenario stays away from
the limits).
"""

from __future__ import annotations

from dataclasses import dataclass, field

import torch

from torchcbf.errors import ConfigurationError, ShapeError
from torchcbf.tuning.objective import LossWeights, gain_penalty

__all__ = [
    "DISTURBANCE_MODES",
    "PandaScenarios",
    "PandaTuningModel",
    "RolloutResult",
    "draw_scenarios",
    "simulate",
]

DISTURBANCE_MODES = {"true": 0, "random": 1, "worst": 2}


@dataclass
class RolloutResult:
    """What :func:`simulate` returns.

    Attributes:
        loss: the objective: a 0-d tensor with its graph when nothing was
            back-propagated, else a float (gradients are in ``.grad``).
        parts: the mean of each stage-loss part (floats).
        min_h: `(B,)` smallest barrier value per element (detached).
        infeasible_steps: `(B,)` int64 steps with an infeasible QP.
        x: `(T + 1, B, n)` detached states (when ``record``), else ``None``.

    Example:
        A double integrator ``p'' = u`` whose PD nominal heads for ``p = 2``,
        behind the wall ``p ≤ 1`` of an HOCBF filter:

        >>> import torch
        >>> import torchcbf as tc
        >>> from torchcbf.systems import DoubleIntegrator
        >>> from torchcbf.tuning import simulate
        >>> class Toy:  # what simulate needs of a model
        ...     nq = 1
        ...     def nominal(self, t, x):
        ...         return 10.0 * (2.0 - x[:, :1]) - 5.0 * x[:, 1:]
        ...     def acceleration(self, t, x, u):
        ...         return u
        ...     def stage(self, t, x, u, info):
        ...         h = 1.0 - x[:, 0]
        ...         return {"tracking": (x[:, 0] - 2.0) ** 2, "slack": info.slack,
        ...                 "unsafe": torch.relu(-h), "h": h}
        >>> h = tc.Barrier(lambda x: 1.0 - x[..., 0], relative_degree=2)
        >>> filt = tc.SafetyFilter([tc.HOCBF(h, DoubleIntegrator(), alphas=(1.0, 2.0))],
        ...                        u_min=-10.0, u_max=10.0)
        >>> x0 = torch.tensor([[0.0, 0.0], [0.5, 0.0]], dtype=torch.float64)
        >>> res = simulate(Toy(), filt, x0, dt=0.05, steps=20, record=True)
        >>> res.x.shape, res.infeasible_steps.tolist(), bool((res.min_h > 0).all())
        (torch.Size([21, 2, 2]), [0, 0], True)
        >>> sorted(res.parts), round(float(res.loss), 3)  # loss: a 0-d tensor here
        (['gain_penalty', 'slack', 'tracking', 'unsafe'], 2.676)
    """

    loss: torch.Tensor | float
    parts: dict
    min_h: torch.Tensor
    infeasible_steps: torch.Tensor
    x: torch.Tensor | None = None


def simulate(
    model,
    filt,
    x0: torch.Tensor,
    *,
    dt: float,
    steps: int,
    alphas=(),
    weights: LossWeights | None = None,
    tbptt: int | None = None,
    backward: bool = False,
    record: bool = False,
) -> RolloutResult:
    """Roll ``model`` out for ``steps`` steps with ``filt`` in the loop.

    Args:
        model: provides ``nq``, ``nominal(t, x) -> u_nom`` `(B, s)`,
            ``acceleration(t, x, u) -> q''`` `(B, nq)` and
            ``stage(t, x, u, info) -> dict`` of `(B,)` tensors ``tracking``,
            ``slack`` and ``unsafe`` (``h`` `(B,)` too, for ``min_h``).
        filt: the :class:`~torchcbf.SafetyFilter`.
        x0: `(B, 2 nq)` initial states.
        dt: control period = integration step [s].
        steps: number of steps ``T``.
        alphas: the class-K gains the gain penalty applies to.
        weights: :class:`LossWeights` (default weights).
        tbptt: window length for truncated back-propagation (needs
            ``backward=True``); ``None``: the whole horizon.
        backward: back-propagate into the parameters' ``.grad`` (per window
            with ``tbptt``) and return the loss as a float.
        record: keep the states.

    Returns:
        :class:`RolloutResult`.
    """
    weights = LossWeights() if weights is None else weights
    if not (isinstance(steps, int) and steps >= 1):
        raise ConfigurationError(f"expected `steps` an int >= 1, got {steps!r}")
    if not dt > 0:
        raise ConfigurationError(f"expected `dt` > 0, got {dt}")
    if tbptt is not None and (not backward or int(tbptt) < 1):
        raise ConfigurationError(
            f"`tbptt`={tbptt!r} needs `backward=True` and a window >= 1 step"
        )
    nq = model.nq
    if x0.dim() != 2 or x0.shape[-1] != 2 * nq:
        raise ShapeError(f"expected `x0` of shape (B, {2 * nq}), got {tuple(x0.shape)}")
    B = x0.shape[0]
    x = x0
    total = 0.0
    window = x0.new_zeros(())
    sums = {"tracking": 0.0, "slack": 0.0, "unsafe": 0.0}
    min_h = torch.full((B,), float("inf"), dtype=x0.dtype)
    infeasible = torch.zeros(B, dtype=torch.int64)
    xs = [x0.detach()] if record else None
    for k in range(steps):
        t = k * dt
        u_nom = model.nominal(t, x)
        u, info = filt(x, u_nom)
        st = model.stage(t, x, u, info)
        stage = (
            weights.tracking * st["tracking"]
            + weights.slack * st["slack"]
            + weights.unsafe * st["unsafe"]
        ).mean() / steps
        window = window + stage
        for name in sums:
            sums[name] += float(st[name].detach().mean()) / steps
        min_h = torch.minimum(min_h, st["h"].detach())
        infeasible += (~info.feasible).to(torch.int64)
        qdd = model.acceleration(t, x, u)
        qd = x[:, nq:] + dt * qdd
        x = torch.cat([x[:, :nq] + dt * qd, qd], -1)
        if record:
            xs.append(x.detach())
        if tbptt is not None and (k + 1) % int(tbptt) == 0:
            if window.requires_grad:
                window.backward()
            total += float(window.detach())
            window = x0.new_zeros(())
            x = x.detach()
    pen = gain_penalty(alphas, weights) if len(alphas) else x0.new_zeros(())
    window = window + pen
    if backward:
        if window.requires_grad:
            window.backward()
        loss = total + float(window.detach())
    else:
        loss = window
    parts = {**sums, "gain_penalty": float(pen.detach())}
    return RolloutResult(
        loss, parts, min_h, infeasible, torch.stack(xs) if record else None
    )


# ------------------------------------------------------------------ the Panda
@dataclass
class PandaScenarios:
    """A batch of ``B`` randomised scenarios (one GP group each).

    Attributes:
        center: `(B, 3)` obstacle centres.
        q0: `(B, 7)` initial joint positions.
        scale: `(B,)` disturbance scale ``c`` of ``τ_d = c (C q' + G)``.
        group: `(B,)` int64 index into the GPs.
        eta_bar: `(B,)` η̄ of each scenario's GP.
        mode: `(B,)` int64 :data:`DISTURBANCE_MODES`.
        direction: `(B, 7)` unit directions of the random mode.
        radius: `(B,)` ``ρ ∈ [0, 1]`` of the random mode.

    Example:
        Four scenarios over two GP groups, drawn as ``torchcbf evaluate``
        draws its episodes (:func:`draw_scenarios`):

        >>> import torch
        >>> from torchcbf.experiments.config import FrankaScenario
        >>> from torchcbf.experiments.randomisation import Randomisation
        >>> from torchcbf.tuning import draw_scenarios
        >>> class ZeroMean:  # any object with mean(x) -> (..., 7)
        ...     def mean(self, x):
        ...         return torch.zeros(*x.shape[:-1], 7, dtype=x.dtype)
        >>> gps = [(ZeroMean(), 0.1), (ZeroMean(), 0.2)]  # (gp, eta_bar) per group
        >>> sc = draw_scenarios(4, FrankaScenario(), Randomisation(), gps, seed=0)
        >>> len(sc), sc.group.tolist(), sc.eta_bar.tolist()
        (4, [0, 0, 1, 1], [0.1, 0.1, 0.2, 0.2])
        >>> sc.mode.tolist()  # DISTURBANCE_MODES: 0 true, 1 random, 2 worst
        [0, 2, 0, 2]
        >>> sc.center.shape, sc.q0.shape, sc.direction.norm(dim=-1).round(decimals=6).tolist()
        (torch.Size([4, 3]), torch.Size([4, 7]), [1.0, 1.0, 1.0, 1.0])
    """

    center: torch.Tensor
    q0: torch.Tensor
    scale: torch.Tensor
    group: torch.Tensor
    eta_bar: torch.Tensor
    mode: torch.Tensor
    direction: torch.Tensor
    radius: torch.Tensor
    extra: dict = field(default_factory=dict)

    def __len__(self) -> int:
        return int(self.scale.shape[0])


def draw_scenarios(
    n: int,
    scenario,
    randomisation,
    gps,
    *,
    seed: int,
    mode_fractions=(0.5, 0.25, 0.25),
) -> PandaScenarios:
    """``n`` scenarios split over the GP groups as ``torchcbf evaluate`` draws
    its episodes (:func:`~torchcbf.experiments.randomisation.draw_episodes`, same
    randomisation), with the disturbance modes assigned in the proportions
    ``mode_fractions`` (true, random, worst) within each group.

    Args:
        n: number of scenarios (at least one per group).
        scenario: the :class:`~torchcbf.experiments.FrankaScenario`.
        randomisation: the :class:`~torchcbf.experiments.randomisation.Randomisation`.
        gps: one ``(gp, eta_bar)`` per group.
        seed: seed of the draws (use seeds the evaluation does not).
        mode_fractions: three fractions summing to 1.
    """
    from torchcbf.experiments.randomisation import draw_episodes

    fr = torch.tensor(mode_fractions, dtype=torch.float64)
    if fr.numel() != 3 or bool((fr < 0).any()) or abs(float(fr.sum()) - 1) > 1e-9:
        raise ConfigurationError(
            f"expected `mode_fractions` three numbers >= 0 summing to 1, got "
            f"{mode_fractions}"
        )
    G = len(gps)
    eps = draw_episodes(n, G, scenario, randomisation, seed=seed)
    gen = torch.Generator().manual_seed(int(seed) + 7919)
    mode = torch.zeros(n, dtype=torch.int64)
    edges = torch.cumsum(fr, 0)
    for g in range(G):
        rows = torch.nonzero(eps.group == g).flatten()
        pos = (torch.arange(rows.numel(), dtype=torch.float64) + 0.5) / rows.numel()
        mode[rows] = torch.bucketize(pos, edges[:-1], right=True)
    d = torch.randn(n, 7, generator=gen, dtype=torch.float64)
    d = d / d.norm(dim=-1, keepdim=True)
    rho = torch.rand(n, generator=gen, dtype=torch.float64)
    eta = torch.tensor([float(e) for _, e in gps], dtype=torch.float64)[eps.group]
    return PandaScenarios(eps.center, eps.q0, eps.scale, eps.group, eta, mode, d, rho)


class GroupMean:
    """``mean(x)``: each row's own GP (differentiable)."""

    def __init__(self, gps, group: torch.Tensor) -> None:
        self.gps = [gp for gp, _ in gps]
        self.group = group
        self.rows = [torch.nonzero(group == g).flatten() for g in range(len(self.gps))]

    def mean(self, x: torch.Tensor) -> torch.Tensor:
        if x.shape[0] != self.group.shape[0]:
            raise ShapeError(
                f"expected `x` with {self.group.shape[0]} rows (one per scenario), "
                f"got {tuple(x.shape)}"
            )
        parts = [
            (rows, gp.mean(x[rows]))
            for gp, rows in zip(self.gps, self.rows, strict=True)
            if rows.numel()
        ]
        mu = x.new_zeros(x.shape[0], parts[0][1].shape[-1])
        for rows, m in parts:
            mu = mu.index_copy(0, rows, m)
        return mu

    __call__ = mean


class PandaTuningModel:
    """The Panda scenario for :func:`simulate`.

    Nominal: the scenario's computed-torque PD with each row's GP mean,
    ``u = M(q)(q̈_d − K_p e − K_d ė − μ) + C q' + G``; dynamics
    ``q'' = −M⁻¹(C q' + G) + M⁻¹ u + μ + δ̃`` with ``δ̃`` by mode (see the
    module docstring). One kinematics pass per step serves the nominal, the
    dynamics and the stage loss (the filter makes its own, with grad).

    Args:
        panda: the robot.
        config: the :class:`~torchcbf.experiments.FrankaScenario` (gains,
            reference, obstacle radius).
        scenarios: :class:`PandaScenarios`.
        gps: one ``(gp, eta_bar)`` per group.

    Example:
        >>> import torch
        >>> from torchcbf.experiments.config import FrankaScenario
        >>> from torchcbf.experiments.randomisation import Randomisation
        >>> from torchcbf.robots import Panda
        >>> from torchcbf.tuning import PandaTuningModel, draw_scenarios
        >>> class ZeroMean:  # any object with mean(x) -> (..., 7)
        ...     def mean(self, x):
        ...         return torch.zeros(*x.shape[:-1], 7, dtype=x.dtype)
        >>> config, gps = FrankaScenario(), [(ZeroMean(), 0.1)]
        >>> sc = draw_scenarios(2, config, Randomisation(), gps, seed=0)
        >>> model = PandaTuningModel(Panda(), config, sc, gps)
        >>> x0 = model.x0()  # at rest at each scenario's q(0)
        >>> u = model.nominal(0.0, x0)  # the computed-torque PD
        >>> x0.shape, u.shape, model.acceleration(0.0, x0, u).shape
        (torch.Size([2, 14]), torch.Size([2, 7]), torch.Size([2, 7]))
    """

    nq = 7

    def __init__(self, panda, config, scenarios: PandaScenarios, gps) -> None:
        from torchcbf.experiments.franka import reference

        self.panda = panda
        self.config = config
        self.sc = scenarios
        self.gp = GroupMean(gps, scenarios.group)
        self.reference = reference(config)
        self._cache = None

    def x0(self) -> torch.Tensor:
        """`(B, 14)` initial states (at rest)."""
        return torch.cat([self.sc.q0, torch.zeros_like(self.sc.q0)], -1)

    def _terms(self, x):
        if self._cache is not None and self._cache[0] is x:
            return self._cache[1], self._cache[2]
        t = self.panda.second_order_terms(x, validate=False)
        mu = self.gp.mean(x)
        self._cache = (x, t, mu)
        return t, mu

    def nominal(self, t: float, x: torch.Tensor) -> torch.Tensor:
        terms, mu = self._terms(x)
        q_d, qd_d, qdd_d = self.reference(t)
        c = self.config
        a = qdd_d - c.kp * (x[:, :7] - q_d) - c.kd * (x[:, 7:] - qd_d) - mu
        return (terms.mass_matrix @ a.unsqueeze(-1)).squeeze(-1) + terms.bias

    def _a_D(self, terms) -> torch.Tensor:
        # ψ_1 = ḣ + k_1 h, ḣ = 2 (p − c)ᵀ J q': ∂ψ_1/∂q' = 2 J (p − c)
        d = terms.ee.p - self.sc.center
        return 2.0 * (terms.ee.J @ d.unsqueeze(-1)).squeeze(-1)

    def acceleration(self, t: float, x: torch.Tensor, u: torch.Tensor) -> torch.Tensor:
        terms, mu = self._terms(x)
        Bu = (terms.B @ u.unsqueeze(-1)).squeeze(-1)
        sc = self.sc
        true = -sc.scale.unsqueeze(-1) * (terms.B @ terms.bias.unsqueeze(-1)).squeeze(
            -1
        )
        eta = sc.eta_bar.unsqueeze(-1)
        rand = mu + sc.radius.unsqueeze(-1) * eta * sc.direction
        a_D = self._a_D(terms).detach()
        n = a_D.norm(dim=-1, keepdim=True).clamp_min(1e-12)
        worst = mu - eta * a_D / n
        m = sc.mode.unsqueeze(-1)
        delta = torch.where(m == 0, true, torch.where(m == 1, rand, worst))
        return terms.acc + Bu + delta

    def stage(self, t: float, x: torch.Tensor, u: torch.Tensor, info) -> dict:
        terms, _ = self._terms(x)
        q_d, _, _ = self.reference(t)
        r = self.config.obstacle_radius
        h = (terms.ee.p - self.sc.center).pow(2).sum(-1) - r**2
        return {
            "tracking": (x[:, :7] - q_d).pow(2).mean(-1),
            "slack": info.slack,
            "unsafe": torch.relu(-h) / r**2,
            "h": h,
        }
