"""``N`` Panda-obstacle episodes stepped as one batch (the environments' core).

Per MuJoCo step (1 ms) of every environment: one kinematics pass at ``x``
(``Panda.second_order_terms``, shared by the nominal, the filter and the
disturbance), one GP mean, the computed-torque nominal, the command the
policy's held action asks for, optionally the safety filter (a *command
filter* installed by :class:`~torchcbf.envs.SafetyFilterWrapper`), then one
``mujoco.rollout`` call (``nstep = 1``) with ``ctrl = u`` and
``qfrc_applied = −c (C q' + G)`` at ``x``: the disturbance and stepping of
:class:`~torchcbf.sim.MujocoLoop`'s rollout stepper. A control period is
``frame_skip`` such steps with the policy's action held.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import mujoco
import numpy as np
import torch
from mujoco import rollout as mj_rollout
from torch import nn

from torchcbf._validation import check_non_negative, check_positive, check_positive_int
from torchcbf.controller import Controller
from torchcbf.errors import ConfigurationError, NonFiniteError, ShapeError
from torchcbf.experiments.config import FrankaScenario
from torchcbf.experiments.franka import reference
from torchcbf.experiments.randomisation import GPModel, Randomisation
from torchcbf.fastpath.compiled import compile_fn
from torchcbf.robots import Panda
from torchcbf.sim import ComputedTorquePD

ACTION_MODES = ("residual", "torque")
OBS_SIZE = 35  # q, q', q_d, q'_d (7 each), obstacle centre, TCP (3 each), phase
_FULL = int(mujoco.mjtState.mjSTATE_FULLPHYSICS)
_CONTROL = int(mujoco.mjtState.mjSTATE_CTRL | mujoco.mjtState.mjSTATE_QFRC_APPLIED)
_CLOCK = 1.0  # held; a MuJoCo reset (bad state) sets it to 0
_MAXVAL = 1e10


class SharedMean(nn.Module):
    """``mean(x)`` of a GP, computed once per state tensor: the nominal and
    the filter's rows on the same ``x`` share one GP pass. A GP that is an
    ``nn.Module`` is a submodule (its tensors are the filter's: an exported
    step's fingerprint and stale check cover them).

    Example:
        >>> import torch
        >>> from torchcbf.envs._batch import SharedMean
        >>> class Counting:
        ...     calls = 0
        ...     def mean(self, x):
        ...         self.calls += 1
        ...         return 2 * x
        >>> gp, x = Counting(), torch.ones(2, 1)
        >>> shared = SharedMean(gp)
        >>> shared.mean(x).tolist(), shared.mean(x).tolist(), gp.calls
        ([[2.0], [2.0]], [[2.0], [2.0]], 1)
    """

    def __init__(self, gp) -> None:
        super().__init__()
        self.gp = gp
        self._last: tuple | None = None

    def mean(self, x: torch.Tensor) -> torch.Tensor:
        # the same memory, layout and version: the same states (a view of the
        # state tensor, as the filter's rows take, included)
        if torch.compiler.is_compiling() or x.is_inference():
            return self.gp.mean(x)  # a traced graph keeps no cache; no version
        key = (x.data_ptr(), tuple(x.shape), x.stride(), x.dtype, x._version)
        last = self._last
        if last is not None and last[0] == key:
            return last[2]
        mu = self.gp.mean(x)
        if not x.requires_grad and not mu.requires_grad:
            self._last = (key, x, mu)  # holding x keeps its memory unreused
        return mu

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        return self.mean(x)


def action_array(action, n: int) -> np.ndarray:
    """``action`` as a fresh `(n, 7)` float64 array; `(7,)` is taken for one
    environment. Raises :class:`ShapeError` for any other shape."""
    try:
        a = np.array(action, dtype=np.float64, copy=True)
    except (TypeError, ValueError) as e:
        raise TypeError(
            f"expected the action an array of numbers, got {action!r}"
        ) from e
    shapes = ((n, 7), (7,)) if n == 1 else ((n, 7),)
    if a.shape not in shapes:
        raise ShapeError(f"expected the action of shape {shapes[-1]}, got {a.shape}")
    return a.reshape(n, 7)


@dataclass
class StepRecord:
    """What one control period of the batch produced (`(N,)` arrays)."""

    reward: np.ndarray
    terminated: np.ndarray
    truncated: np.ndarray
    collision: np.ndarray
    diverged: np.ndarray
    tracking_error: np.ndarray
    distance: np.ndarray
    extras: dict = field(default_factory=dict)


class PandaBatch:
    """The batched episodes (see the module docstring); not a Gymnasium env."""

    def __init__(
        self,
        n_envs: int,
        config: FrankaScenario | None = None,
        randomisation: Randomisation | None = None,
        *,
        gp: GPModel,
        action_mode: str = "residual",
        residual_scale: float = 0.1,
        frame_skip: int = 10,
        horizon: float | None = None,
        randomise: bool = True,
        reward_sigma: float = 0.25,
        collision_penalty: float = 10.0,
        threads: int | None = None,
    ) -> None:
        if action_mode not in ACTION_MODES:
            raise ConfigurationError(
                f"expected `action_mode` one of {ACTION_MODES}, got {action_mode!r}"
            )
        self.config = FrankaScenario() if config is None else config
        self.randomisation = Randomisation() if randomisation is None else randomisation
        self.n = check_positive_int(n_envs, "n_envs")
        self.gp_model = gp
        self.action_mode = action_mode
        self.residual_scale = check_non_negative(residual_scale, "residual_scale")
        self.frame_skip = check_positive_int(frame_skip, "frame_skip")
        self.randomise = bool(randomise)
        self.reward_sigma = check_positive(reward_sigma, "reward_sigma")
        self.collision_penalty = check_non_negative(
            collision_penalty, "collision_penalty"
        )
        if horizon is not None:
            check_positive(horizon, "horizon")
        self.panda = Panda(validate_inputs=False)
        self.model = self.panda.model
        self.dt = float(self.model.opt.timestep)
        horizon = self.config.horizon if horizon is None else float(horizon)
        self.max_steps = max(int(round(horizon / (self.frame_skip * self.dt))), 1)
        self.scale = float(gp.scale)
        self.mean = SharedMean(gp.gp)
        self.reference = reference(self.config)
        c = self.config
        self.nominal = ComputedTorquePD(
            self.panda, self.reference, kp=c.kp, kd=c.kd, disturbance_model=self.mean
        )
        self.tau_max = self.panda.torque_limits * c.torque_scale
        self._c0 = np.asarray(c.obstacle_center, dtype=np.float64)
        self._q0 = np.asarray(c.q0, dtype=np.float64)
        self.radius = float(c.obstacle_radius)
        self.center = torch.tensor(self._c0).expand(self.n, 3).clone()
        self.command_filter = None  # (x, u_cmd, u_nom) -> (u, records)
        # (x, t, a) -> (u, C q' + G, TCP, records): the whole substep compiled
        # (SafetyFilterWrapper(export=True)); replaces the eager one
        self.compiled_substep = None
        self._end: tuple | None = None  # (x, q_d, q'_d, TCP) after a step
        self._end_terms_fn = self._end_terms  # compiled with the substep
        self._last_reference: tuple | None = None  # (t, (q_d, q'_d, q''_d))
        self.last_command: torch.Tensor | None = None  # None before the first step
        self._init_mujoco(threads)

    def _init_mujoco(self, threads: int | None) -> None:
        m, n = self.model, self.n
        d = mujoco.MjData(m)
        self.nstate = mujoco.mj_stateSize(m, _FULL)
        template = np.empty(self.nstate)
        mujoco.mj_getState(m, d, template, _FULL)
        self._template = template
        self.S = np.broadcast_to(template, (n, self.nstate)).copy()
        self.S[:, 0] = _CLOCK
        self.warm = np.zeros((n, m.nv))
        threads = (1 if n < 32 else 2) if threads is None else int(threads)
        self._datas = [mujoco.MjData(m) for _ in range(max(threads, 1))]
        self._pool = mj_rollout.Rollout(nthread=threads if threads > 1 else 0)
        self._models = [m] * n
        self._control = np.zeros((n, 1, m.nu + m.nv))
        self._out = np.empty((n, 1, self.nstate))
        self.steps = np.zeros(n, dtype=np.int64)
        self.x = torch.zeros(n, 14, dtype=torch.float64)
        self.alive = np.ones(n, dtype=bool)  # not diverged

    # ------------------------------------------------------------------ reset
    def reset(self, rows: np.ndarray, rngs: list) -> None:
        """New episodes on ``rows``, each drawn from its generator in ``rngs``
        (obstacle centre, then ``q(0)``)."""
        r = self.randomisation
        x = self.x.clone()
        center = self.center.clone()
        for i, rng in zip(rows, rngs, strict=True):
            dc = rng.normal(size=3) if self.randomise else np.zeros(3)
            dq = rng.normal(size=7) if self.randomise else np.zeros(7)
            center[i] = torch.from_numpy(self._c0 + r.center_std * dc)
            q = self._q0 + r.q0_std * dq
            self.S[i] = self._template
            self.S[i, 0] = _CLOCK
            self.S[i, 1:8] = q
            self.warm[i] = 0.0
            x[i] = torch.from_numpy(self.S[i, 1:15])
        self.center.copy_(center)  # in place: a filter may hold this tensor
        self.steps[rows] = 0
        self.alive[rows] = True
        self.x = x

    # ---------------------------------------------------------- observations
    def times(self) -> torch.Tensor:
        """`(N,)` episode times [s] of the current states."""
        return torch.from_numpy(self.steps * (self.frame_skip * self.dt))

    def observation(self, rows=slice(None)) -> np.ndarray:
        """`(n, 35)` float32 observations of ``rows``."""
        end = self._end
        everything = isinstance(rows, slice) and rows == slice(None)
        if end is not None and end[0] is self.x and everything:
            x, q_d, qd_d, tcp = end  # what the step just computed at these states
        else:
            x = self.x[rows]
            q_d, qd_d, _ = self.reference(self.times()[rows])
            tcp = self.panda.ee_position(x[:, :7])
        phase = (torch.as_tensor(self.steps[rows]) / self.max_steps).to(x)
        obs = torch.cat([x, q_d, qd_d, self.center[rows], tcp, phase.unsqueeze(-1)], -1)
        return obs.to(torch.float32).numpy()

    # -------------------------------------------------------------- stepping
    def command(self, action: torch.Tensor, u_nom: torch.Tensor) -> torch.Tensor:
        """The torque the held action asks for: `(N, 7)` float64."""
        if self.action_mode == "torque":
            return action * self.tau_max
        return u_nom + action * (self.residual_scale * self.tau_max)

    def check_action(self, action) -> torch.Tensor:
        """`(N, 7)` float64 action clipped to ``[−1, 1]``; NaN/inf raises."""
        a = action_array(action, self.n)
        if not np.isfinite(a).all():
            bad = np.flatnonzero(~np.isfinite(a).all(axis=1)).tolist()
            raise NonFiniteError(
                f"the action of environment(s) {bad} holds NaN/inf; it is not "
                "passed to MuJoCo (wrap the env in SafetyFilterWrapper to have such "
                "steps flagged and filtered instead)"
            )
        return torch.from_numpy(np.clip(a, -1.0, 1.0))

    def step(self, action) -> StepRecord:
        """One control period: ``frame_skip`` MuJoCo steps, the action held."""
        a = self.check_action(action)
        collision = np.zeros(self.n, dtype=bool)
        records: list[dict] = []
        with torch.no_grad():
            for _ in range(self.frame_skip):
                collision |= self._substep(a, records)
            self.steps += 1
            h, err = self._barrier_and_error()
        collision |= h < 0
        diverged = ~self.alive
        terminated = collision | diverged
        truncated = (self.steps >= self.max_steps) & ~terminated
        reward = np.exp(-((err / self.reward_sigma) ** 2))
        reward = reward - self.collision_penalty * collision
        distance = np.sqrt(np.maximum(h + self.radius**2, 0.0)) - self.radius
        return StepRecord(
            reward=reward,
            terminated=terminated,
            truncated=truncated,
            collision=collision,
            diverged=diverged,
            tracking_error=err,
            distance=distance,
            extras=_merge(records),
        )

    def _barrier_and_error(self) -> tuple[np.ndarray, np.ndarray]:
        """``h`` and ``‖q − q_d‖`` at the current states (kept, with the
        reference and the TCP, for the observation and the next substep)."""
        x, t = self.x, self.times()
        tcp, reference = self._end_terms_fn(x, t)
        self._last_reference = (t, reference)
        d = tcp - self.center
        h = ((d * d).sum(-1) - self.radius**2).numpy()
        q_d, qd_d, _ = reference
        err = (x[:, :7] - q_d).norm(dim=-1).numpy()
        self._end = (x, q_d, qd_d, tcp)
        return h, err

    def _end_terms(self, x: torch.Tensor, t: torch.Tensor) -> tuple:
        """The TCP at ``x`` and the reference ``(q_d, q'_d, q''_d)`` at ``t``."""
        return self.panda.ee_position(x[:, :7]), self.reference(t)

    def reference_at(self, t: torch.Tensor) -> tuple:
        """The reference at the `(N,)` times ``t``; the end of the last period's
        when ``t`` equals its times (one evaluation per period at
        ``frame_skip = 1``)."""
        last = self._last_reference
        if last is not None and torch.equal(last[0], t):
            return last[1]
        return self.reference(t)

    def use_compiled_substep(self, substep) -> None:
        """Step with ``substep`` ``(x, t, a) -> (u, C q' + G, TCP, records)``
        (one compiled library) and ``torch.compile`` the period's end terms
        (TCP and reference) with it: the eager ops around the library then
        cost little beside it."""
        self.compiled_substep = substep
        self._end_terms_fn = compile_fn(self._end_terms, {"dynamic": False})

    def _substep(self, a: torch.Tensor, records: list) -> np.ndarray:
        """One MuJoCo step of every environment; `(N,)` ``h(x) < 0`` at its
        start state."""
        x = self.x
        sub = self.steps * self.frame_skip + len(records)
        t = torch.from_numpy(sub * self.dt)
        substep = self.compiled_substep or self._eager_substep
        u, bias, tcp, rec = substep(x, t, a)
        d = tcp - self.center
        hit = ((d * d).sum(-1) < self.radius**2).numpy()
        records.append(rec)
        self.last_command = u
        self._mj_step(u.numpy(), bias.numpy())
        return hit

    def _eager_substep(self, x: torch.Tensor, t: torch.Tensor, a: torch.Tensor):
        """``(u, C q' + G, TCP, records)`` at ``x``: one kinematics pass, the
        nominal, the command and the command filter (if any)."""
        terms = self.panda.second_order_terms(x)
        u_nom = self.nominal(t, x)
        u_cmd = self.command(a, u_nom)
        if self.command_filter is None:
            return u_cmd, terms.bias, terms.ee.p, {}
        u, rec = self.command_filter(x, u_cmd, u_nom)
        return u, terms.bias, terms.ee.p, rec

    # ------------------------------------------------- the substep, compiled
    def substep_controller(self, filt) -> Controller:
        """The substep as one :class:`~torchcbf.Controller` of ``(x, q_d, q'_d,
        q''_d, a)``: ``u = filt(x, u_cmd)`` with the command ``u_cmd`` the held
        action ``a`` asks for, and as extras ``(u_cmd, C q' + G, TCP)`` at ``x``
        (what :meth:`_substep` needs besides ``u``)."""
        return Controller(self._command_at, filt, extras=self._substep_extras)

    def _command_at(self, x, q_d, qd_d, qdd_d, a) -> torch.Tensor:
        return self.command(a, self.nominal.torque(x, q_d, qd_d, qdd_d))

    def _substep_extras(self, x, u_cmd, *inputs) -> tuple:
        terms = self.panda.second_order_terms(x, validate=False)
        return u_cmd, terms.bias, terms.ee.p

    def _mj_step(self, u: np.ndarray, bias: np.ndarray) -> None:
        if not np.isfinite(u).all():  # never handed to MuJoCo
            raise NonFiniteError("a non-finite torque reached the MuJoCo step")
        c = self._control
        c[:, 0, :7] = u
        np.multiply(bias, -self.scale, out=c[:, 0, 7:])
        every = self.alive.all()
        if not every:
            c[~self.alive] = 0.0
        self._pool.rollout(
            self._models,
            self._datas,
            self.S,
            c,
            control_spec=_CONTROL,
            skip_checks=True,
            nstep=1,
            initial_warmstart=self.warm,
            state=self._out,
        )
        out = self._out[:, 0]
        x_next = out[:, 1:15]
        bad = (out[:, 0] < 0.5 * _CLOCK) | ~(np.abs(x_next) <= _MAXVAL).all(axis=1)
        out[:, 0] = _CLOCK
        if every and not bad.any():  # the common case: no row to pick
            np.subtract(x_next[:, 7:], self.S[:, 8:15], out=self.warm)
            self.warm /= self.dt
            self.S[:] = out
        else:
            ok = self.alive & ~bad
            self.warm[ok] = (x_next[ok, 7:] - self.S[ok, 8:15]) / self.dt
            self.S[ok] = out[ok]
        self.alive &= ~bad  # a diverged environment is frozen at its state
        self.x = torch.from_numpy(self.S[:, 1:15].copy())


def _merge(records: list[dict]) -> dict:
    """The command filter's records over a control period: the worst step."""
    if not records or not records[0]:
        return {}
    if len(records) == 1:
        return records[0]
    out = {}
    for key in records[0]:
        vals = np.stack([r[key] for r in records])
        if vals.dtype == bool:
            agg = vals.any(0) if key.endswith("nonfinite") else vals.all(0)
        elif key == "h":
            agg = vals.min(0)
        else:
            agg = vals.max(0)
        out[key] = agg
    return out
