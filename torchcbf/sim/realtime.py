"""A control loop at MuJoCo's timestep, timed: one controller call per step on
tensors allocated once.

Per step ``k`` the loop copies ``x_k = (q_k, q'_k)`` of each environment and
row ``k`` of every input schedule (e.g. the reference ``q_d, q'_d, q''_d``)
into tensors made before the first step, calls ``u_k = controller(x, *inputs)``
(timed alone), writes ``u_k`` into ``MjData.ctrl`` with the disturbance
``qfrc_applied = -scale · qfrc_bias(x_k)`` and advances one step (``mj_step2``
then ``mj_step1``, as :class:`~torchcbf.sim.MujocoLoop`'s ``"loop"`` stepper,
whose trajectories it reproduces bit for bit). The real-time factor is the
simulated time over the loop's wall time, MuJoCo included.
"""

from __future__ import annotations

import math
import time
from collections.abc import Callable, Sequence
from dataclasses import dataclass

import mujoco
import numpy as np
import torch

from torchcbf.errors import ConfigurationError, ModelError, NonFiniteError, ShapeError
from torchcbf.sim.mujoco_loop import check_command, initial_state

__all__ = ["RealTimeLog", "RealTimeLoop"]

_MAXVAL = 1e10  # mjMAXVAL: MuJoCo calls a |value| above it "bad"
_STATE_SPEC = int(mujoco.mjtState.mjSTATE_QPOS | mujoco.mjtState.mjSTATE_QVEL)


@dataclass(frozen=True)
class RealTimeLog:
    """What one :meth:`RealTimeLoop.run` measured and where it went.

    Attributes:
        dt: MuJoCo's timestep [s].
        wall_s: wall seconds of the whole loop (copies, controller, MuJoCo).
        controller_s: `(T,)` wall seconds of each controller call.
        states: `(T + 1, N, 2 nq)` states, row ``k`` the one the controller saw
            at step ``k`` (row ``T``: the final state).
        u: `(T, N, nu)` the commands written to ``MjData.ctrl``.

    Example:
        >>> import numpy as np
        >>> log = RealTimeLog(1e-3, 0.002, np.array([1e-4, 3e-4]), np.zeros((3, 1, 2)),
        ...                   np.zeros((2, 1, 1)))
        >>> log.n_steps, log.real_time_factor, round(log.latency_ms(0.5), 3)
        (2, 1.0, 0.1)
    """

    dt: float
    wall_s: float
    controller_s: np.ndarray
    states: np.ndarray
    u: np.ndarray

    @property
    def n_steps(self) -> int:
        return int(self.controller_s.shape[0])

    @property
    def real_time_factor(self) -> float:
        """Simulated time over wall time (> 1: faster than real time)."""
        return self.n_steps * self.dt / self.wall_s

    def latency_ms(self, q: float) -> float:
        """The ``q`` quantile (0 < q <= 1, nearest rank) of the controller
        latency [ms]."""
        if not 0.0 < q <= 1.0:
            raise ConfigurationError(f"expected `q` in (0, 1], got {q!r}")
        v = np.sort(self.controller_s)
        k = min(len(v) - 1, max(0, math.ceil(q * len(v)) - 1))
        return 1e3 * float(v[k])

    def summary(self) -> dict:
        """The JSON-ready numbers: steps, wall time, real-time factor, controller
        latency (mean, median, p99, max) and ms per step."""
        return {
            "n_steps": self.n_steps,
            "wall_s": self.wall_s,
            "real_time_factor": self.real_time_factor,
            "ms_per_step": 1e3 * self.wall_s / self.n_steps,
            "controller_mean_ms": 1e3 * float(self.controller_s.mean()),
            "controller_median_ms": self.latency_ms(0.5),
            "controller_p99_ms": self.latency_ms(0.99),
            "controller_max_ms": 1e3 * float(self.controller_s.max()),
        }


def _model(robot) -> mujoco.MjModel:
    model = (
        robot if isinstance(robot, mujoco.MjModel) else getattr(robot, "model", None)
    )
    if not isinstance(model, mujoco.MjModel):
        raise ModelError(
            f"expected `robot` a mujoco.MjModel or an object with one as `.model`, "
            f"got {type(robot).__name__}"
        )
    if model.nq != model.nv or model.nu == 0:
        raise ModelError(
            f"RealTimeLoop needs nq == nv (hinge/slide joints) and actuators, got "
            f"nq={model.nq}, nv={model.nv}, nu={model.nu}"
        )
    return model


class _Tensors:
    """What the loop hands the controller and reads back, made once: the state
    ``x`` `(N, 2 nq)`, the inputs (views of one flat tensor, so one copy per step
    fills them from ``table``, every schedule's rows side by side), and the
    command's staging tensor ``u`` `(N, nu)`, with their numpy views."""

    def __init__(self, n_envs, nq, nu, schedules, n_steps: int) -> None:
        self.x = torch.zeros(n_envs, 2 * nq, dtype=torch.float64)
        self.u = torch.zeros(n_envs, nu, dtype=torch.float64)
        sizes = [int(np.prod(s.shape[1:], dtype=np.int64)) for s in schedules]
        flat = torch.zeros(sum(sizes), dtype=torch.float64)
        self.table = np.empty((n_steps, sum(sizes)))
        self.inputs, start = [], 0
        for schedule, size in zip(schedules, sizes, strict=True):
            self.inputs.append(flat[start : start + size].view(schedule.shape[1:]))
            self.table[:, start : start + size] = schedule[:n_steps].reshape(
                n_steps, size
            )
            start += size
        self.touched = (self.x, flat)  # the inputs share flat's version counter
        self.x_np, self.u_np, self.flat_np = (
            self.x.numpy(),
            self.u.numpy(),
            flat.numpy(),
        )


class RealTimeLoop:
    """``n_envs`` MuJoCo environments driven at their timestep by one batched
    controller call per step, with no tensor made per step by the loop.

    Args:
        robot: a ``mujoco.MjModel`` or an object holding one as ``.model``
            (e.g. :class:`~torchcbf.robots.Panda`); ``nq == nv``.
        n_envs: ``N``, environments stepped together.
        disturbance_scale: ``scale`` of ``qfrc_applied = -scale · qfrc_bias``
            (0: none).

    The controller gets the same tensors every step, written in place (their
    version counters are bumped, so a cache keyed on a tensor's version, as the
    Panda's kinematics pass, sees the new values).

    Example:
        >>> import mujoco, torch
        >>> from torchcbf.sim import RealTimeLoop
        >>> xml = '''<mujoco><option timestep="0.001"/><worldbody><body>
        ...   <joint name="j" type="hinge" axis="0 1 0"/>
        ...   <geom type="capsule" fromto="0 0 0 0 0 -0.5" size="0.02" mass="1"/>
        ... </body></worldbody><actuator><motor joint="j"/></actuator></mujoco>'''
        >>> loop = RealTimeLoop(mujoco.MjModel.from_xml_string(xml), disturbance_scale=0.0)
        >>> def pd(x, q_d):  # x: (1, 2) = [q, q'], q_d: (1, 1)
        ...     return 20.0 * (q_d - x[:, :1]) - 2.0 * x[:, 1:]
        >>> q_d = torch.full((500, 1, 1), 0.3, dtype=torch.float64)  # (T, N, 1)
        >>> log = loop.run(pd, 500, inputs=[q_d])
        >>> log.states.shape, log.controller_s.shape, log.real_time_factor > 0
        ((501, 1, 2), (500,), True)
    """

    def __init__(self, robot, n_envs: int = 1, *, disturbance_scale: float = 0.2):
        if isinstance(n_envs, bool) or not isinstance(n_envs, int) or n_envs < 1:
            raise ConfigurationError(
                f"expected `n_envs` a positive int, got {n_envs!r}"
            )
        scale = float(disturbance_scale)
        if not math.isfinite(scale):
            raise ConfigurationError(
                f"expected `disturbance_scale` finite, got {disturbance_scale!r}"
            )
        self.model = _model(robot)
        self.n_envs = n_envs
        self.nq, self.nu = int(self.model.nq), int(self.model.nu)
        self.dt = float(self.model.opt.timestep)
        self.disturbance_scale = scale
        self.data = [mujoco.MjData(self.model) for _ in range(n_envs)]
        self._split = self.model.opt.integrator != mujoco.mjtIntegrator.mjINT_RK4

    def _schedules(self, inputs, n_steps: int) -> list[np.ndarray]:
        out = []
        for j, value in enumerate(inputs):
            if isinstance(value, torch.Tensor):
                value = value.detach().cpu().numpy()
            arr = np.asarray(value, dtype=np.float64)
            if arr.ndim < 1 or arr.shape[0] < n_steps:
                raise ShapeError(
                    f"expected `inputs[{j}]` of shape (T, ...) with T >= {n_steps} "
                    f"rows (one per step), got {arr.shape}"
                )
            if not np.isfinite(arr[:n_steps]).all():
                raise NonFiniteError(f"`inputs[{j}]` holds NaN/inf entries")
            out.append(arr)
        return out

    def _start(self, q0, qd0) -> None:
        m, N, nq = self.model, self.n_envs, self.nq
        if q0 is None:  # as MujocoLoop: keyframe "home", else keyframe 0, else qpos0
            key = mujoco.mj_name2id(m, mujoco.mjtObj.mjOBJ_KEY, "home")
            q0 = m.key_qpos[max(key, 0)] if m.nkey > 0 else m.qpos0
        q0 = initial_state(q0, "q0", N, nq, None)
        qd0 = initial_state(qd0, "qd0", N, nq, np.zeros(nq))
        for i, d in enumerate(self.data):
            mujoco.mj_resetData(m, d)
            d.qpos[:] = q0[i]
            d.qvel[:] = qd0[i]
            # position and velocity stages at x_0: qfrc_bias of x_0
            mujoco.mj_step1(m, d) if self._split else mujoco.mj_forward(m, d)

    def _finite_command(self, u_np: np.ndarray, k: int) -> None:
        """Raise unless every entry of ``u_np`` is finite and within
        ``mjMAXVAL`` (MuJoCo would zero ``ctrl`` and warn)."""
        if not np.abs(u_np).max() <= _MAXVAL:  # NaN fails the comparison too
            raise NonFiniteError(
                f"the controller's `u` at step {k} (t = {k * self.dt:.4f} s) holds "
                f"NaN/inf or |u| > 1e10; it was not applied"
            )

    def run(
        self,
        controller: Callable[..., torch.Tensor],
        n_steps: int,
        *,
        inputs: Sequence = (),
        q0=None,
        qd0=None,
    ) -> RealTimeLog:
        """Run ``n_steps`` steps as fast as they go, under ``torch.no_grad()``.

        Args:
            controller: ``controller(x, *inputs) -> u``: ``x`` `(N, 2 nq)`,
                ``inputs`` one tensor per schedule, ``u`` a `(N, nu)` tensor
                (e.g. an :class:`~torchcbf.fastpath.ExportedController`).
            n_steps: ``T``, steps of ``dt`` (MuJoCo's timestep).
            inputs: schedules, each `(T, *shape)` (a tensor or array): the
                controller's input ``j`` at step ``k`` is ``inputs[j][k]``.
            q0, qd0: initial positions and velocities `(nq,)` or `(N, nq)`;
                default (as :class:`~torchcbf.sim.MujocoLoop`) the keyframe
                "home", else keyframe 0, else ``qpos0``, and zero.

        Returns:
            :class:`RealTimeLog`.

        Raises:
            ShapeError: a schedule with fewer than ``T`` rows, or ``u`` of
                another shape than `(N, nu)`.
            NonFiniteError: NaN/inf in a schedule, ``q0`` or ``qd0``, or in a
                command (or ``|u| > 1e10``): the loop stops before MuJoCo gets
                it.
        """
        if isinstance(n_steps, bool) or not isinstance(n_steps, int) or n_steps < 1:
            raise ConfigurationError(
                f"expected `n_steps` a positive int, got {n_steps!r}"
            )
        schedules = self._schedules(inputs, n_steps)
        self._start(q0, qd0)
        io = _Tensors(self.n_envs, self.nq, self.nu, schedules, n_steps)
        states = np.zeros((n_steps + 1, self.n_envs, 2 * self.nq))
        u_log = np.zeros((n_steps, self.n_envs, self.nu))
        latency = np.zeros(n_steps)
        with torch.no_grad():
            wall = self._loop(controller, io, states, u_log, latency)
        return RealTimeLog(self.dt, wall, latency, states, u_log)

    def _loop(self, controller, io: _Tensors, states, u_log, latency) -> float:
        """The timed steps; their wall seconds."""
        m, split, data = self.model, self._split, self.data
        x, inputs, x_np, u_stage, u_np = io.x, io.inputs, io.x_np, io.u, io.u_np
        flat_np, table, touched, u_shape = io.flat_np, io.table, io.touched, io.u.shape
        neg_scale = -self.disturbance_scale
        perf = time.perf_counter
        bump = torch.autograd.graph.increment_version
        get_state, step1, step2 = mujoco.mj_getState, mujoco.mj_step1, mujoco.mj_step2
        envs = [(d, x_np[i], u_np[i]) for i, d in enumerate(data)]
        t_start = perf()
        for k in range(latency.shape[0]):
            for d, x_row, _ in envs:  # x_k = (q_k, q'_k), in place
                get_state(m, d, x_row, _STATE_SPEC)
            np.copyto(flat_np, table[k])  # every input's row k, in place
            bump(touched)  # numpy's writes do not move torch's versions
            t0 = perf()
            u = controller(x, *inputs)
            latency[k] = perf() - t0
            if k == 0 or type(u) is not torch.Tensor or u.shape != u_shape:
                check_command(u, self.n_envs, self.nu)
            u_stage.copy_(u)
            # NaN, inf and |u| > mjMAXVAL fail this; the exact test then raises
            if not np.vdot(u_np, u_np) <= _MAXVAL**2:
                self._finite_command(u_np, k)
            states[k] = x_np
            u_log[k] = u_np
            for d, _, u_row in envs:
                d.ctrl[:] = u_row
                np.multiply(d.qfrc_bias, neg_scale, out=d.qfrc_applied)
                if split:
                    step2(m, d)
                    step1(m, d)
                else:
                    mujoco.mj_step(m, d)
                    mujoco.mj_forward(m, d)
        wall = perf() - t_start
        for d, x_row, _ in envs:
            get_state(m, d, x_row, _STATE_SPEC)
        states[-1] = x_np
        return wall
