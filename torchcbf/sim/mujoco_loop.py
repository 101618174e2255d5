"""Batched closed-loop MuJoCo simulation with a state-dependent disturbance.

Each of ``N`` environments is one MuJoCo state; per step ``k`` the loop reads
``x_k = (q_k, q'_k)`` of all environments as one `(N, 2 nq)` tensor, asks the
controller for ``u_k``, applies ``ctrl = u_k`` (MuJoCo clips to ``ctrlrange``)
and the disturbance ``qfrc_applied = -scale · (C(q, q') q' + G(q))`` evaluated
at ``x_k`` (``τ_d = scale · qfrc_bias(x_k)``), and advances one timestep.

Two steppers give the same trajectories (on the Panda within 1e-14 over
hundreds of steps, joint limits and clipping included; bit for bit when the
robot's ``bias`` and ``ee_position`` are MuJoCo's own):

- ``"loop"``: one ``MjData`` per environment, a Python loop over them. The
  step is split as ``mj_step2`` / ``mj_step1``: ``mj_step1`` runs the position
  and velocity stages at ``x_k`` (kinematics, ``site_xpos``, ``qfrc_bias``),
  the loop sets ``ctrl`` and ``qfrc_applied`` from them and ``mj_step2``
  finishes the step. For the Euler and implicit integrators this is exactly
  ``mj_forward`` + set + ``mj_step`` at half the cost; RK4 (which ``mj_step2``
  does not support) falls back to ``mj_step`` + ``mj_forward``.
- ``"rollout"``: all live environments in one ``mujoco.rollout`` call per step
  (``nstep = 1``, ``ctrl`` and ``qfrc_applied`` as the control vector), on a
  thread pool that steps without the GIL. ``qfrc_bias(x_k)`` is not available
  before the step there, so the disturbance uses torchcbf's rigid-body ``C q' +
  G`` (equal to ``qfrc_bias`` to 7e-14) and the logged end effector its site
  position (equal to ``site_xpos`` to 1e-15): taken from the kinematics pass
  the controller made on the state tensor it was given (``cached_terms``, the
  Panda), else one batched ``bias(q, q')`` / ``ee_position(q)`` call per step.

Divergence: an environment whose command is non-finite or beyond MuJoCo's
``mjMAXVAL`` (1e10), or whose step is unstable (a bad state or acceleration,
on which MuJoCo warns and resets the data), is frozen at ``x_k`` and reported.
The loop stepper sees MuJoCo's warning counters; the rollout stepper checks
the state it gets back and holds MuJoCo's clock at 1 s, which a reset sets to
0 (no model this loop accepts reads the clock: plugins are refused).
"""

from __future__ import annotations

import copy
import os
import warnings
from collections.abc import Callable
from dataclasses import dataclass, field

import mujoco
import numpy as np
import torch
from mujoco import rollout as mj_rollout
from tqdm.auto import tqdm

from torchcbf._validation import check_positive
from torchcbf.errors import (
    ConfigurationError,
    ModelError,
    NonFiniteError,
    NumericalWarning,
    ShapeError,
)
from torchcbf.systems.protocols import SharedPassSystem, shared_terms

__all__ = [
    "ROLLOUT_MIN_ENVS",
    "ROLLOUT_MIN_ENVS_SHARED",
    "STEPPERS",
    "MujocoLoop",
    "SimLog",
    "check_command",
]

STEPPERS = ("auto", "rollout", "loop")
# "auto" takes the rollout stepper from this many environments on. Measured on
# the 2-core development machine (Panda): the loop over MjData costs ~9 µs per
# environment and step up to ~500 environments and ~20 µs beyond (cache); the
# rollout stepper ~11 µs, of which ~2.5 µs is MuJoCo and the rest the torch
# bias and kinematics. In the closed loop it is ahead from ~512 on.
ROLLOUT_MIN_ENVS = 512
# ... and from this many for a robot whose controller's kinematics pass the
# rollout stepper reuses (``cached_terms``, the Panda): then the bias and the
# logged end-effector cost nothing extra, and the rollout stepper is ahead from
# ~32 environments (measured, Panda, computed-torque nominal + filter: N = 64
# 15.6k vs 11.5k env-steps/s, N = 256 43.6k vs 23.8k; equal at N = 16).
ROLLOUT_MIN_ENVS_SHARED = 32
_MAXVAL = 1e10  # mjMAXVAL: MuJoCo calls a |value| above it "bad"
# MuJoCo's clock on the rollout stepper: held here, set to 0 by a reset.
_CLOCK = 1.0

# MuJoCo's "the simulation is unstable" warnings (it resets the data, or zeroes
# ctrl, when a value is NaN, inf or above mjMAXVAL = 1e10).
_BAD_WARNINGS = [
    int(mujoco.mjtWarning.mjWARN_BADQPOS),
    int(mujoco.mjtWarning.mjWARN_BADQVEL),
    int(mujoco.mjtWarning.mjWARN_BADQACC),
    int(mujoco.mjtWarning.mjWARN_BADCTRL),
]
if _BAD_WARNINGS == list(range(_BAD_WARNINGS[0], _BAD_WARNINGS[-1] + 1)):
    _BAD_WARNINGS = slice(_BAD_WARNINGS[0], _BAD_WARNINGS[-1] + 1)  # a cheap view
_STATE_SPEC = int(mujoco.mjtState.mjSTATE_QPOS | mujoco.mjtState.mjSTATE_QVEL)
_FULL_SPEC = int(mujoco.mjtState.mjSTATE_FULLPHYSICS)  # time, qpos, qvel, act, ...
_CONTROL_SPEC = int(mujoco.mjtState.mjSTATE_CTRL | mujoco.mjtState.mjSTATE_QFRC_APPLIED)
# Update the progress bar in chunks: a tqdm call per step costs more than a step.
_PROGRESS_CHUNK = 100

Controller = Callable[[float, torch.Tensor], object]


@dataclass
class SimLog:
    """Record of a batched closed-loop run of ``T`` steps over ``N`` environments.

    Row ``k`` holds the state at time ``t[k]`` and the input applied from it;
    ``final_q`` / ``final_qd`` hold the state after the last step. Once an
    environment diverges at step ``k = diverged_step[i]`` (non-finite or unstable
    state, or a non-finite controller output) it is no longer stepped: its
    logged state stays frozen at ``x_k``, and ``u_applied`` is zero from step
    ``k`` on (nothing was applied). Transitions ``j >= diverged_step[i]`` are
    not physical and are left out of :meth:`transitions`.

    Attributes:
        t: `(T,)` times.
        q, qd: `(T, N, nq)` joint positions and velocities.
        u_cmd: `(T, N, nu)` controller outputs as returned (may hold NaN).
        u_applied: `(T, N, nu)` inputs after MuJoCo's ``ctrlrange`` clipping.
        clipped: `(T, N, nu)` bool, ``u_applied != u_cmd`` because of clipping.
        ee: `(T, N, 3)` position of the robot's end-effector site (zeros when
            the robot names no ``ee_site``).
        diverged: `(N,)` bool.
        diverged_step: `(N,)` int64, ``-1`` where the environment never diverged.
        final_q, final_qd: `(N, nq)` state after the last step.
        dt: the timestep.
        disturbance_scale: `(N,)` scale of ``τ_d`` per environment (0 when off).
        extras: dict of `(T, N, ...)` tensors returned by the controller.
        stepper: ``"loop"`` or ``"rollout"``, the stepper that ran.

    Example:
        A one-joint arm in 5 steps; environment 1's controller fails at step 2:

        >>> import warnings
        >>> from types import SimpleNamespace
        >>> import mujoco, torch
        >>> from torchcbf.sim import MujocoLoop
        >>> arm = SimpleNamespace(ee_site=None, model=mujoco.MjModel.from_xml_string(
        ...     '<mujoco><worldbody><body><joint name="j" axis="0 1 0"/>'
        ...     '<geom size="0.05" pos="0.3 0 0"/></body></worldbody>'
        ...     '<actuator><motor joint="j"/></actuator></mujoco>'))
        >>> def ctrl(t, x):
        ...     u = torch.zeros(2, 1, dtype=x.dtype)
        ...     u[1] = float("nan") if t >= 2 * 0.002 else 0.0
        ...     return u, {"q": x[:, 0]}  # extras are logged per step
        >>> with warnings.catch_warnings(record=True) as caught:
        ...     warnings.simplefilter("always")
        ...     log = MujocoLoop(arm, 2).run(ctrl, 5 * 0.002, progress=False)
        >>> str(caught[0].message)
        '1 of 2 environments diverged (steps [2]); they were frozen, see SimLog.diverged'
        >>> log.n_steps, log.n_envs, log.states().shape, log.extras["q"].shape
        (5, 2, torch.Size([5, 2, 2]), torch.Size([5, 2]))
        >>> log.diverged.tolist(), log.diverged_step.tolist()
        ([False, True], [-1, 2])
        >>> log.valid().sum(0).tolist()  # physical transitions per environment
        [5, 2]
        >>> x, u, x_next = log.transitions()  # GP data: 5 + 2 rows
        >>> x.shape, u.shape, x_next.shape
        (torch.Size([7, 2]), torch.Size([7, 1]), torch.Size([7, 2]))
    """

    t: torch.Tensor
    q: torch.Tensor
    qd: torch.Tensor
    u_cmd: torch.Tensor
    u_applied: torch.Tensor
    clipped: torch.Tensor
    ee: torch.Tensor
    diverged: torch.Tensor
    diverged_step: torch.Tensor
    final_q: torch.Tensor
    final_qd: torch.Tensor
    dt: float
    disturbance_scale: torch.Tensor
    extras: dict[str, torch.Tensor] = field(default_factory=dict)
    stepper: str = "loop"

    @property
    def n_steps(self) -> int:
        """``T``."""
        return int(self.t.shape[0])

    @property
    def n_envs(self) -> int:
        """``N``."""
        return int(self.q.shape[1])

    def states(self) -> torch.Tensor:
        """States ``x_k = (q_k, q'_k)``: `(T, N, 2 nq)`."""
        return torch.cat([self.q, self.qd], dim=-1)

    def final_state(self) -> torch.Tensor:
        """State after the last step: `(N, 2 nq)`."""
        return torch.cat([self.final_q, self.final_qd], dim=-1)

    def next_states(self) -> torch.Tensor:
        """``x_{k+1}`` for every row: `(T, N, 2 nq)`."""
        x = self.states()
        return torch.cat([x[1:], self.final_state().unsqueeze(0)], dim=0)

    def valid(self) -> torch.Tensor:
        """`(T, N)` bool: transition ``k`` of environment ``i`` is physical."""
        steps = torch.arange(self.n_steps).unsqueeze(1)
        limit = torch.where(
            self.diverged_step >= 0,
            self.diverged_step,
            torch.full_like(self.diverged_step, self.n_steps),
        )
        return steps < limit.unsqueeze(0)

    def transitions(self) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
        """GP data triples ``(x_k, u_applied_k, x_{k+1})`` of all valid transitions.

        Returns:
            ``x`` `(K, 2 nq)`, ``u`` `(K, nu)`, ``x_next`` `(K, 2 nq)`, flattened
            step-major over ``(k, i)``, without the steps of diverged environments.
        """
        mask = self.valid()
        return self.states()[mask], self.u_applied[mask], self.next_states()[mask]


class _LoopStepper:
    """One ``MjData`` per environment, stepped in a Python loop (``mj_step2`` /
    ``mj_step1``, or ``mj_step`` + ``mj_forward`` for RK4)."""

    def __init__(self, loop: MujocoLoop) -> None:
        self.loop = loop
        self.split = loop.model.opt.integrator != mujoco.mjtIntegrator.mjINT_RK4

    def start(self, q_init, qd_init, X0, EE0) -> None:
        m, site, N = self.loop.model, self.loop._site_id, self.loop.n_envs
        self.W = np.zeros((N, int(mujoco.mjtWarning.mjNWARNING)), dtype=np.int64)
        for i, d in enumerate(self.loop.data):
            mujoco.mj_resetData(m, d)
            d.qpos[:] = q_init[i]
            d.qvel[:] = qd_init[i]
            # Position/velocity stages at x_0: site_xpos and qfrc_bias of x_0.
            mujoco.mj_step1(m, d) if self.split else mujoco.mj_forward(m, d)
            mujoco.mj_getState(m, d, X0[i], _STATE_SPEC)
            if site >= 0:
                EE0[i] = d.site_xpos[site]
            self.W[i] = d.warning.number
        self.W_seen = self.W[:, _BAD_WARNINGS].copy()

    def step(self, alive, u, neg_scale, disturb, X_k, X_next, EE_next) -> np.ndarray:
        m, data, site, split, W = (
            self.loop.model,
            self.loop.data,
            self.loop._site_id,
            self.split,
            self.W,
        )
        for i in alive:
            d = data[i]
            d.ctrl[:] = u[i]
            if disturb:
                # qfrc_bias is that of x_k (mj_step1 ran at x_k).
                np.multiply(d.qfrc_bias, neg_scale[i], out=d.qfrc_applied)
            if split:
                mujoco.mj_step2(m, d)
                mujoco.mj_step1(m, d)
            else:
                mujoco.mj_step(m, d)
                mujoco.mj_forward(m, d)
            mujoco.mj_getState(m, d, X_next[i], _STATE_SPEC)
            if site >= 0:
                EE_next[i] = d.site_xpos[site]
            W[i] = d.warning.number
        # MuJoCo counts a warning and resets the data (or zeroes ctrl) when a
        # value is bad; a non-finite state should never get here.
        W_now = W[:, _BAD_WARNINGS]
        warned = (W_now != self.W_seen).any(axis=1)
        if warned.any():
            self.W_seen = W_now.copy()
        return warned[alive]

    def flush(self) -> None:
        pass

    def finish(self) -> None:
        pass


class _RolloutStepper:
    """All live environments in one ``mujoco.rollout`` call per step."""

    def __init__(self, loop: MujocoLoop) -> None:
        self.loop = loop
        m = loop.model
        self.nstate = mujoco.mj_stateSize(m, _FULL_SPEC)
        self.models = [m] * loop.n_envs
        self.threads = loop.threads
        self.thread_data = [mujoco.MjData(m) for _ in range(self.threads)]
        self.seen: torch.Tensor | None = (
            None  # the state tensor given to the controller
        )
        # (EE row, environments, their q): positions still to fill
        self.pending: tuple | None = None

    def start(self, q_init, qd_init, X0, EE0) -> None:
        loop, m = self.loop, self.loop.model
        N, nq = loop.n_envs, loop.nq
        d = self.thread_data[0]
        mujoco.mj_resetData(m, d)
        template = np.empty(self.nstate)
        mujoco.mj_getState(m, d, template, _FULL_SPEC)
        self.S = np.broadcast_to(template, (N, self.nstate)).copy()
        self.S[:, 0] = _CLOCK
        self.S[:, 1 : 1 + nq] = q_init
        self.S[:, 1 + nq : 1 + 2 * nq] = qd_init
        # qacc_warmstart is not part of the state rollout returns; the constraint
        # solver starts from (q'_{k+1} - q'_k) / dt, 0 at the start (as mj_resetData).
        self.warmstart = np.zeros((N, m.nv))
        X0[:] = self.S[:, 1 : 1 + 2 * nq]
        if loop._site_id >= 0:
            EE0[:] = self._ee(X0[:, :nq])
        self.pool = mj_rollout.Rollout(nthread=self.threads if self.threads > 1 else 0)
        self.last_control = np.zeros((N, loop.nu + m.nv))

    def _ee(self, q: np.ndarray) -> np.ndarray:
        ee = self.loop.robot.ee_position(torch.from_numpy(q))
        return ee.detach().cpu().numpy()

    def _shared_terms(self):
        """The kinematics pass the controller made on the state tensor it was
        given this step (a robot with ``cached_terms``, e.g. the Panda), if it
        made one on that very tensor; else ``None``."""
        seen = self.seen  # a fresh copy of x_k: unchanged means version 0
        if seen is None or seen._version != 0:
            return None
        return shared_terms(self.loop.robot, seen)

    def _bias(self, X_k: np.ndarray, idx: np.ndarray, shared) -> np.ndarray:
        """``C q' + G`` at the live states (from the controller's pass when it
        made one)."""
        if shared is not None:
            return shared.bias.detach().cpu().numpy()[idx]
        nq = self.loop.nq
        x = torch.from_numpy(X_k[idx])
        return self.loop.robot.bias(x[:, :nq], x[:, nq:]).detach().cpu().numpy()

    def flush(self) -> None:
        """Fill the pending end-effector positions now (no step follows)."""
        self._resolve_ee(None)

    def _resolve_ee(self, shared) -> None:
        """Fill the end-effector positions of the previous step's new states:
        from the controller's pass at them when it made one, else by forward
        kinematics."""
        if self.pending is None:
            return
        EE, rows, q = self.pending
        self.pending = None
        if shared is not None:
            EE[rows] = shared.ee.p.detach().cpu().numpy()[rows]
        else:
            EE[rows] = self._ee(q)

    def step(self, alive, u, neg_scale, disturb, X_k, X_next, EE_next) -> np.ndarray:
        loop = self.loop
        nq, nu, nv = loop.nq, loop.nu, loop.model.nv
        idx = np.asarray(alive, dtype=np.intp)
        n = idx.size
        shared = self._shared_terms()
        self.seen = None
        self._resolve_ee(shared)
        control = np.zeros((n, 1, nu + nv))
        control[:, 0, :nu] = u[idx]
        if disturb:
            bias = self._bias(X_k, idx, shared)
            np.multiply(bias, neg_scale[idx, None], out=control[:, 0, nu:])
        self.last_control[idx] = control[:, 0]
        state0 = self.S[idx]
        out = np.empty((n, 1, self.nstate))
        self.pool.rollout(
            self.models,
            self.thread_data,
            state0,
            control,
            control_spec=_CONTROL_SPEC,
            skip_checks=True,
            nstep=1,
            initial_warmstart=self.warmstart[idx],
            state=out,
        )
        out = out[:, 0]
        x_next = out[:, 1 : 1 + 2 * nq]
        # A reset (bad state or acceleration inside mj_step) zeroes the clock;
        # a bad state that MuJoCo would reset on at the next step is caught here.
        bad = (out[:, 0] < 0.5 * _CLOCK) | ~(np.abs(x_next) <= _MAXVAL).all(axis=1)
        X_next[idx] = x_next
        good = ~bad
        ok = idx[good]
        out[:, 0] = _CLOCK
        self.S[ok] = out[good]
        self.warmstart[ok] = (x_next[good, nq:] - X_k[ok, nq:]) / loop.dt
        if loop._site_id >= 0 and ok.size:
            # filled at the next step, usually from the controller's own pass
            self.pending = (EE_next, ok, x_next[good, :nq].copy())
        return bad

    def finish(self) -> None:
        """Leave each environment's ``MjData`` at its last state (``mj_forward``
        with the last ``ctrl`` and ``qfrc_applied`` it got)."""
        self.flush()
        self.pool.close()
        loop, m = self.loop, self.loop.model
        nq, nu = loop.nq, loop.nu
        for i, d in enumerate(loop.data):
            mujoco.mj_resetData(m, d)
            d.qpos[:] = self.S[i, 1 : 1 + nq]
            d.qvel[:] = self.S[i, 1 + nq : 1 + 2 * nq]
            d.ctrl[:] = self.last_control[i, :nu]
            d.qfrc_applied[:] = self.last_control[i, nu:]
            mujoco.mj_forward(m, d)


def _check_counts(n_envs, stepper: str, threads: int | None) -> int:
    """Check ``n_envs`` and ``stepper``; the number of threads (default
    ``min(2, os.cpu_count())``), checked."""
    if isinstance(n_envs, bool) or not isinstance(n_envs, (int, np.integer)):
        raise ConfigurationError(
            f"expected `n_envs` to be a positive int, got {n_envs!r}"
        )
    if n_envs <= 0:
        raise ConfigurationError(f"expected `n_envs` > 0, got {n_envs}")
    if stepper not in STEPPERS:
        raise ConfigurationError(
            f"expected `stepper` one of {STEPPERS}, got {stepper!r}"
        )
    if threads is None:
        threads = min(2, os.cpu_count() or 1)
    if isinstance(threads, bool) or not isinstance(threads, (int, np.integer)):
        raise ConfigurationError(f"expected `threads` an int >= 1, got {threads!r}")
    if threads < 1:
        raise ConfigurationError(f"expected `threads` >= 1, got {threads}")
    return threads


def _robot_model(robot, dt: float | None) -> mujoco.MjModel:
    """``robot.model``, checked; a copy with timestep ``dt`` when that differs."""
    model = getattr(robot, "model", None)
    if not isinstance(model, mujoco.MjModel):
        raise ModelError(
            f"expected `robot.model` to be a mujoco.MjModel, got {type(model).__name__}"
        )
    if model.nq != model.nv:
        raise ModelError(
            f"MujocoLoop needs nq == nv (hinge/slide joints), got nq={model.nq}, "
            f"nv={model.nv}"
        )
    if model.nu == 0:
        raise ModelError("the robot model has no actuators (nu == 0)")
    if dt is not None:
        dt = check_positive(dt, "dt")
        if dt != model.opt.timestep:
            model = copy.deepcopy(model)
            model.opt.timestep = dt
    return model


def _ctrl_range(model: mujoco.MjModel) -> tuple[np.ndarray, np.ndarray]:
    """The ``(lo, hi)`` MuJoCo clamps ``ctrl`` to (``±inf`` where it does not)."""
    # MuJoCo clamps ctrl to ctrlrange for ctrl-limited actuators (unless the
    # clampctrl flag is disabled).
    limited = model.actuator_ctrllimited.astype(bool)
    if model.opt.disableflags & int(mujoco.mjtDisableBit.mjDSBL_CLAMPCTRL):
        limited[:] = False
    lo = np.where(limited, model.actuator_ctrlrange[:, 0], -np.inf)
    hi = np.where(limited, model.actuator_ctrlrange[:, 1], np.inf)
    return lo, hi


def initial_state(value, name: str, n_envs: int, nq: int, default) -> np.ndarray:
    """``value`` (``q0`` or ``qd0``: `(nq,)` or `(N, nq)`, a tensor or array;
    ``None``: ``default``) as a fresh `(N, nq)` float64 array, checked.

    Raises:
        ShapeError: another shape. NonFiniteError: NaN/inf entries.
    """
    if value is None:
        return np.broadcast_to(default, (n_envs, nq)).copy()
    if isinstance(value, torch.Tensor):
        value = value.detach().cpu().to(torch.float64).numpy()
    arr = np.asarray(value, dtype=np.float64)
    if arr.shape == (nq,):
        arr = np.broadcast_to(arr, (n_envs, nq))
    if arr.shape != (n_envs, nq):
        raise ShapeError(
            f"expected `{name}` of shape ({nq},) or ({n_envs}, {nq}), got "
            f"{tuple(arr.shape)}"
        )
    if not np.isfinite(arr).all():
        raise NonFiniteError(f"`{name}` holds NaN/inf entries")
    return arr.copy()


def check_command(u, n_envs: int, nu: int) -> None:
    """Refuse a controller's command ``u`` unless a tensor `(n_envs, nu)`
    (the loops' one check of what a controller returned)."""
    if not isinstance(u, torch.Tensor):
        raise TypeError(
            f"expected the controller's `u` to be a torch.Tensor, got "
            f"{type(u).__name__}"
        )
    if tuple(u.shape) != (n_envs, nu):
        raise ShapeError(
            f"expected the controller's `u` of shape ({n_envs}, {nu}), "
            f"got {tuple(u.shape)}"
        )


class MujocoLoop:
    """Run ``N`` MuJoCo environments of one robot in closed loop with a controller.

    Args:
        robot: an object with ``model`` (``mujoco.MjModel``, ``nq == nv`` hinge or
            slide joints, torque actuators) and ``ee_site`` (site name, or
            ``None`` to log no end-effector), e.g. :class:`torchcbf.robots.Panda`.
            The rollout stepper also needs the batched torch functions
            ``bias(q, qd)`` `(K, nq)` (``C q' + G``, when the disturbance is on)
            and ``ee_position(q)`` `(K, 3)` of ``ee_site`` (when it is set).
        n_envs: number of environments ``N`` (> 0).
        disturbance_scale: ``c`` in ``τ_d = c (C q' + G)``; a float or an `(N,)`
            tensor (one scale per environment).
        disturbance: inject ``qfrc_applied = -τ_d`` (``False``: no disturbance).
        dt: timestep; ``None`` keeps the model's (1 ms for the Panda). A different
            value is set on a copy of the model; ``robot.model`` is never changed.
        validate: check the shape of the controller's ``u`` on every step;
            ``False`` checks the first step only (extras are always checked).
        stepper: ``"rollout"`` (one threaded ``mujoco.rollout`` call per step),
            ``"loop"`` (a Python loop over one ``MjData`` per environment) or
            ``"auto"``: rollout where the robot provides it and
            ``N >= ROLLOUT_MIN_ENVS`` (``ROLLOUT_MIN_ENVS_SHARED`` for a robot
            with ``cached_terms``), else loop.
        threads: MuJoCo threads of the rollout stepper; default
            ``min(2, os.cpu_count())``.

    Attributes:
        stepper: the resolved stepper, ``"rollout"`` or ``"loop"``.
        data: one ``MjData`` per environment; after :meth:`run` it holds the
            environment's final state.

    Raises:
        ConfigurationError: ``n_envs <= 0``, ``dt <= 0``, a non-finite scale, an
            unknown ``stepper``, ``stepper="rollout"`` for a robot or model it
            does not support, or ``threads < 1``.
        ShapeError: ``disturbance_scale`` of the wrong shape.
        ModelError: the model has ``nq != nv``, no actuators, or lacks ``ee_site``.

    Example:
        Three pendulums (a torque-limited motor, ``|u| ≤ 2``) under PD control,
        the disturbance ``τ_d = 0.2 (C q' + G)`` on:

        >>> from types import SimpleNamespace
        >>> import mujoco, torch
        >>> from torchcbf.sim import MujocoLoop
        >>> model = mujoco.MjModel.from_xml_string('''
        ... <mujoco>
        ...   <option timestep="0.01"/>
        ...   <worldbody>
        ...     <body>
        ...       <joint name="hinge" axis="0 1 0"/>
        ...       <geom type="capsule" fromto="0 0 0 0 0 -0.5" size="0.02" mass="1"/>
        ...       <site name="tip" pos="0 0 -0.5"/>
        ...     </body>
        ...   </worldbody>
        ...   <actuator><motor joint="hinge" ctrlrange="-2 2"/></actuator>
        ... </mujoco>''')
        >>> pendulum = SimpleNamespace(model=model, ee_site="tip")
        >>> loop = MujocoLoop(pendulum, n_envs=3, disturbance_scale=0.2)
        >>> loop.stepper, loop.dt
        ('loop', 0.01)
        >>> def pd(t, x):  # x: (N, 2 nq) = [q, q'] -> u: (N, nu)
        ...     return -5.0 * x[:, :1] - 1.0 * x[:, 1:]
        >>> q0 = torch.tensor([[0.5], [0.0], [-0.5]], dtype=torch.float64)
        >>> log = loop.run(pd, 2.0, q0=q0, progress=False)
        >>> log.q.shape, log.u_applied.shape, log.ee.shape
        (torch.Size([200, 3, 1]), torch.Size([200, 3, 1]), torch.Size([200, 3, 3]))
        >>> log.clipped[0, :, 0].tolist()  # |u| = 2.5 > 2 at q = ±0.5
        [True, False, True]
        >>> bool(log.final_q.abs().max() < 0.05), bool(log.diverged.any())
        (True, False)
        >>> log.ee[0, 0].round(decimals=3).tolist()  # the tip at q = 0.5
        [-0.24, 0.0, -0.439]
    """

    def __init__(
        self,
        robot,
        n_envs: int = 1,
        *,
        disturbance_scale: float | torch.Tensor = 0.2,
        disturbance: bool = True,
        dt: float | None = None,
        validate: bool = True,
        stepper: str = "auto",
        threads: int | None = None,
    ) -> None:
        threads = _check_counts(n_envs, stepper, threads)
        model = _robot_model(robot, dt)
        self.robot = robot
        self.model = model
        self.n_envs = int(n_envs)
        self.dt = float(model.opt.timestep)
        self.nq = int(model.nq)
        self.nu = int(model.nu)
        self.validate = bool(validate)
        self.threads = int(threads)
        self._set_disturbance(disturbance_scale, disturbance)
        self._set_ee_site(getattr(robot, "ee_site", None))
        self._ctrl_lo, self._ctrl_hi = _ctrl_range(model)
        self.stepper = self._resolve_stepper(stepper)
        self.data = [mujoco.MjData(model) for _ in range(self.n_envs)]

    def _set_disturbance(self, disturbance_scale, disturbance: bool) -> None:
        """Check and set ``disturbance`` and the `(N,)` ``disturbance_scale``."""
        scale = torch.as_tensor(disturbance_scale, dtype=torch.float64)
        if scale.dim() == 0:
            scale = scale.expand(self.n_envs)
        if tuple(scale.shape) != (self.n_envs,):
            raise ShapeError(
                f"expected `disturbance_scale` to be a float or of shape "
                f"({self.n_envs},), got {tuple(scale.shape)}"
            )
        if not bool(torch.isfinite(scale).all()):
            raise ConfigurationError("`disturbance_scale` holds NaN/inf")
        if not disturbance:
            scale = torch.zeros(self.n_envs, dtype=torch.float64)
        self.disturbance = bool(disturbance)
        self.disturbance_scale = scale.clone()

    def _set_ee_site(self, ee_site: str | None) -> None:
        """Set ``ee_site`` and its site id (``-1``: none logged)."""
        self.ee_site = ee_site
        self._site_id = -1
        if ee_site is not None:
            self._site_id = mujoco.mj_name2id(
                self.model, mujoco.mjtObj.mjOBJ_SITE, ee_site
            )
            if self._site_id < 0:
                raise ModelError(
                    f"`robot.ee_site` {ee_site!r} is not a site of the robot model"
                )

    def _resolve_stepper(self, stepper: str) -> str:
        """``"rollout"`` or ``"loop"`` for the asked ``stepper``."""
        missing = self._rollout_unsupported()
        if stepper == "rollout" and missing:
            raise ConfigurationError(f"`stepper`='rollout' is not available: {missing}")
        if stepper == "auto":
            shared = isinstance(self.robot, SharedPassSystem)
            least = ROLLOUT_MIN_ENVS_SHARED if shared else ROLLOUT_MIN_ENVS
            fast = not missing and self.n_envs >= least
            stepper = "rollout" if fast else "loop"
        return stepper

    def _rollout_unsupported(self) -> str | None:
        """Why the rollout stepper cannot run this robot (``None``: it can)."""
        needs = []
        if bool((self.disturbance_scale != 0).any()) and not callable(
            getattr(self.robot, "bias", None)
        ):
            needs.append("a batched `robot.bias(q, qd)` for the disturbance")
        if self._site_id >= 0 and not callable(
            getattr(self.robot, "ee_position", None)
        ):
            needs.append("a batched `robot.ee_position(q)` for the end effector")
        if self.model.nplugin > 0:
            needs.append("a model without plugins (they may read MuJoCo's clock)")
        return "; ".join(f"it needs {n}" for n in needs) or None

    # ------------------------------------------------------------------ helpers
    def _initial(self, value, name: str, default: np.ndarray) -> np.ndarray:
        return initial_state(value, name, self.n_envs, self.nq, default)

    def _default_q0(self) -> np.ndarray:
        """A keyframe named "home", else keyframe 0, else the model's ``qpos0``."""
        m = self.model
        if m.nkey > 0:
            key = mujoco.mj_name2id(m, mujoco.mjtObj.mjOBJ_KEY, "home")
            return m.key_qpos[max(key, 0)].copy()
        return m.qpos0.copy()

    def _split_output(self, out):
        if isinstance(out, tuple):
            if len(out) != 2 or not isinstance(out[1], dict):
                raise TypeError(
                    "expected the controller to return `u` or `(u, extras: dict)`, "
                    f"got a tuple of length {len(out)}"
                )
            return out
        return out, None

    def _alloc_extras(self, extras: dict, n_steps: int) -> dict[str, np.ndarray]:
        logs = {}
        for key, val in extras.items():
            if not isinstance(val, torch.Tensor):
                raise TypeError(
                    f"expected controller extras[{key!r}] to be a torch.Tensor, "
                    f"got {type(val).__name__}"
                )
            if val.dim() == 0 or val.shape[0] != self.n_envs:
                raise ShapeError(
                    f"expected controller extras[{key!r}] of shape ({self.n_envs}, "
                    f"...), got {tuple(val.shape)}"
                )
            arr = val.detach().cpu().numpy()
            logs[key] = np.zeros((n_steps,) + arr.shape, dtype=arr.dtype)
        return logs

    def _log_extras(self, logs: dict[str, np.ndarray], extras: dict, k: int) -> None:
        if extras.keys() != logs.keys():
            raise ShapeError(
                f"controller extras changed keys at step {k}: expected "
                f"{sorted(logs)}, got {sorted(extras)}"
            )
        for key, val in extras.items():
            dst = logs[key]
            if tuple(val.shape) != dst.shape[1:]:
                raise ShapeError(
                    f"controller extras[{key!r}] changed shape at step {k}: expected "
                    f"{dst.shape[1:]}, got {tuple(val.shape)}"
                )
            dst[k] = val.detach().cpu().numpy()

    # --------------------------------------------------------------------- run
    def run(
        self,
        controller: Controller,
        horizon: float,
        *,
        q0: torch.Tensor | None = None,
        qd0: torch.Tensor | None = None,
        progress: bool = True,
    ) -> SimLog:
        """Simulate ``round(horizon / dt)`` steps in closed loop.

        Args:
            controller: ``controller(t: float, x: (N, 2 nq) tensor)`` returning
                ``u`` `(N, nu)` or ``(u, extras)`` with ``extras`` a dict of
                `(N, ...)` tensors logged per step.
            horizon: simulated time in seconds (> 0).
            q0: initial joint positions `(nq,)` or `(N, nq)`; default the model's
                keyframe "home" (or keyframe 0, or ``qpos0``).
            qd0: initial joint velocities `(nq,)` or `(N, nq)`; default zero.
            progress: show a tqdm progress bar.

        Returns:
            :class:`SimLog` with ``T = round(horizon / dt)`` rows.

        Raises:
            ShapeError: ``q0``/``qd0`` or the controller's ``u`` or extras of the
                wrong shape.
            NonFiniteError: non-finite ``q0``/``qd0``.

        Warns:
            NumericalWarning: some environments diverged (see ``SimLog.diverged``).
        """
        horizon = check_positive(horizon, "horizon")
        n_steps = max(int(round(horizon / self.dt)), 1)
        q_init = self._initial(q0, "q0", self._default_q0())
        qd_init = self._initial(qd0, "qd0", np.zeros(self.nq))
        run = _Run(self, n_steps)
        stepper = (_RolloutStepper if self.stepper == "rollout" else _LoopStepper)(self)
        stepper.start(q_init, qd_init, run.X[0], run.EE[0])
        bar = tqdm(total=n_steps, disable=not progress, desc="sim", leave=False)
        try:
            for k in range(n_steps):
                u_np = self._command(run, stepper, controller, k)
                self._advance(run, stepper, u_np, k)
                if (k + 1) % _PROGRESS_CHUNK == 0:
                    bar.update(_PROGRESS_CHUNK)
            bar.update(n_steps - bar.n)
        finally:
            bar.close()
            stepper.finish()
        if run.diverged.any():
            self._warn_diverged(run, stacklevel=3)  # the caller of run()
        return self._to_log(run)

    def _command(self, run: _Run, stepper, controller: Controller, k: int):
        """Stage 1 of step ``k``: ask the controller for ``u_k`` at ``x_k``, log
        it (and its extras), freeze the environments whose command MuJoCo would
        refuse, and clip the rest to ``ctrlrange`` into ``U_app[k]``."""
        x_seen = torch.from_numpy(run.X[k].copy())
        out = controller(k * self.dt, x_seen)
        stepper.seen = x_seen
        u, extras = self._split_output(out)
        if k == 0 or self.validate:
            check_command(u, self.n_envs, self.nu)
        u_np = run.U_cmd[k]
        u_np[:] = u.detach().cpu().numpy()
        if extras:
            if run.extras_log is None:
                run.extras_log = self._alloc_extras(extras, run.n_steps)
            self._log_extras(run.extras_log, extras, k)
        # NaN, inf and |u| > mjMAXVAL (MuJoCo would zero ctrl and warn):
        # the environment stops here. NaN fails the comparison too.
        if not np.abs(u_np).max() <= _MAXVAL:
            bad = ~(np.abs(u_np) <= _MAXVAL).all(axis=1) & ~run.diverged
            run.freeze(np.flatnonzero(bad), k)
        U_app = run.U_app
        np.minimum(
            np.maximum(u_np, self._ctrl_lo, out=U_app[k]), self._ctrl_hi, out=U_app[k]
        )
        return u_np

    def _advance(self, run: _Run, stepper, u_np: np.ndarray, k: int) -> None:
        """Stage 2 of step ``k``: step the live environments to ``x_{k+1}``,
        freeze those whose step went bad, and hold every frozen one at ``x_k``
        with nothing applied."""
        X, EE = run.X, run.EE
        X_next, EE_next = X[k + 1], EE[k + 1]
        if run.alive:
            bad = stepper.step(
                run.alive, u_np, run.neg_scale, run.disturb, X[k], X_next, EE_next
            )
            rows = np.asarray(run.alive)
            bad |= ~np.isfinite(X_next[rows]).all(axis=1)
            if bad.any():
                run.freeze(rows[bad], k)
        else:
            stepper.flush()
        if len(run.alive) < self.n_envs:
            diverged = run.diverged
            X_next[diverged] = X[k, diverged]
            EE_next[diverged] = EE[k, diverged]
            run.U_app[k, diverged] = 0.0

    def _warn_diverged(self, run: _Run, stacklevel: int) -> None:
        """Warn that (and which) environments diverged."""
        diverged = run.diverged
        warnings.warn(
            f"{int(diverged.sum())} of {self.n_envs} environments diverged (steps "
            f"{run.diverged_step[diverged].tolist()}); they were frozen, see "
            "SimLog.diverged",
            NumericalWarning,
            stacklevel=stacklevel,
        )

    def _to_log(self, run: _Run) -> SimLog:
        """The :class:`SimLog` of a finished run."""
        nq, n_steps, diverged_step = self.nq, run.n_steps, run.diverged_step
        U_cmd, U_app = run.U_cmd, run.U_app
        # Frozen rows (k >= diverged_step) applied nothing: not "clipped".
        steps = np.arange(n_steps)[:, None]
        frozen = (diverged_step[None, :] >= 0) & (steps >= diverged_step[None, :])
        clipped = (U_app != U_cmd) & np.isfinite(U_cmd) & ~frozen[:, :, None]
        X_t = torch.from_numpy(run.X)
        extras_log = run.extras_log or {}
        return SimLog(
            t=torch.arange(n_steps, dtype=torch.float64) * self.dt,
            q=X_t[:-1, :, :nq],
            qd=X_t[:-1, :, nq:],
            u_cmd=torch.from_numpy(U_cmd),
            u_applied=torch.from_numpy(U_app),
            clipped=torch.from_numpy(clipped),
            ee=torch.from_numpy(run.EE[:-1]),
            extras={key: torch.from_numpy(v) for key, v in extras_log.items()},
            diverged=torch.from_numpy(run.diverged),
            diverged_step=torch.from_numpy(diverged_step),
            final_q=X_t[-1, :, :nq].clone(),
            final_qd=X_t[-1, :, nq:].clone(),
            dt=self.dt,
            disturbance_scale=self.disturbance_scale.clone(),
            stepper=self.stepper,
        )


class _Run:
    """The arrays one :meth:`MujocoLoop.run` of ``T`` steps fills, and which
    environments are still stepped."""

    def __init__(self, loop: MujocoLoop, n_steps: int) -> None:
        N, nq, nu = loop.n_envs, loop.nq, loop.nu
        self.n_steps = n_steps
        self.neg_scale = (-loop.disturbance_scale).numpy().copy()
        self.disturb = bool(np.any(self.neg_scale != 0.0))
        self.X = np.zeros((n_steps + 1, N, 2 * nq))  # row k: x_k; row T: final state
        self.EE = np.zeros((n_steps + 1, N, 3))
        self.U_cmd = np.zeros((n_steps, N, nu))
        self.U_app = np.zeros((n_steps, N, nu))
        self.extras_log: dict[str, np.ndarray] | None = None
        self.diverged = np.zeros(N, dtype=bool)
        self.diverged_step = np.full(N, -1, dtype=np.int64)
        self.alive = list(range(N))

    def freeze(self, envs, k: int) -> None:
        """Stop stepping ``envs`` from step ``k`` on."""
        self.diverged[envs] = True
        self.diverged_step[envs] = k
        self.alive = [i for i in self.alive if not self.diverged[i]]
