"""The Panda-obstacle task as a Gymnasium environment, single and vectorised."""

from __future__ import annotations

from typing import Any

import gymnasium as gym
import numpy as np
from gymnasium.vector import AutoresetMode
from gymnasium.vector.utils import batch_space

from torchcbf._validation import check_positive_int
from torchcbf.envs._batch import OBS_SIZE, PandaBatch, StepRecord
from torchcbf.envs.gp import scenario_gp

__all__ = ["PandaObstacleEnv", "PandaObstacleVectorEnv"]

_INFO_KEYS = ("collision", "diverged", "tracking_error", "distance")


def _spaces() -> tuple[gym.spaces.Box, gym.spaces.Box]:
    obs = gym.spaces.Box(-np.inf, np.inf, (OBS_SIZE,), dtype=np.float32)
    act = gym.spaces.Box(-1.0, 1.0, (7,), dtype=np.float32)
    return obs, act


def _make_batch(n, config, randomisation, gp, options) -> PandaBatch:
    if gp is None:
        gp = scenario_gp(config, randomisation)
    return PandaBatch(n, config, randomisation, gp=gp, **options)


def _info_arrays(rec: StepRecord) -> dict[str, np.ndarray]:
    info = {k: getattr(rec, k).copy() for k in _INFO_KEYS}
    info.update({k: np.array(v, copy=True) for k, v in rec.extras.items()})
    return info


class PandaObstacleEnv(gym.Env):
    """The paper's Franka scenario as a ``gymnasium.Env``: track the reference
    past a spherical obstacle, under the disturbance ``c (C q' + G)``.

    Observation (`(35,)` float32): ``q``, ``q'``, the reference ``q_d(t)``,
    ``q'_d(t)``, the obstacle centre, the TCP position and the episode phase
    ``k / max_steps``. Action (`(7,)` in ``[−1, 1]``, clipped): with
    ``action_mode="residual"`` a residual ``a ⊙ residual_scale · τ_max`` on the
    computed-torque nominal (with the GP mean), with ``"torque"`` the torques
    ``a ⊙ τ_max``. Each step is one control period of ``frame_skip`` MuJoCo
    steps of 1 ms (default 10: 10 ms, 400 steps per 4 s episode); the action
    is held, the nominal (and a :class:`~torchcbf.envs.SafetyFilterWrapper`'s
    filter) is recomputed at every MuJoCo step. Reward
    ``exp(−‖q − q_d‖² / σ²) − collision_penalty · collision`` at the period's
    end state. Terminated when the TCP enters the sphere (``h(x) < 0`` at any
    MuJoCo step) or MuJoCo diverges; truncated at the horizon (``config.horizon``).
    ``reset`` draws the obstacle centre (``N(0, center_std²)`` per axis) and
    ``q(0)`` (``N(0, q0_std²)``) from ``self.np_random`` (``randomise=False``:
    the scenario's own). A NaN/inf action raises
    :class:`~torchcbf.errors.NonFiniteError` and nothing is stepped.

    Args:
        config: :class:`~torchcbf.experiments.config.FrankaScenario` (default the paper's).
        randomisation: :class:`~torchcbf.experiments.randomisation.Randomisation`.
        gp: a :class:`~torchcbf.experiments.randomisation.GPModel` (its GP
            compensates the nominal, its ``scale`` is the disturbance the
            episodes run at, its ``eta_bar`` the default filter's η̄); default
            :func:`~torchcbf.envs.scenario_gp` (fitted once per process, ~40 s).
        action_mode, residual_scale, frame_skip, horizon, randomise,
        reward_sigma, collision_penalty: as above.

    Example:
        >>> from torchcbf.envs import PandaObstacleEnv, sampled_gp
        >>> env = PandaObstacleEnv(gp=sampled_gp(n_points=50))
        >>> obs, info = env.reset(seed=0)
        >>> obs.shape, obs.dtype, env.unwrapped.max_episode_steps
        ((35,), dtype('float32'), 400)
        >>> obs, reward, terminated, truncated, info = env.step(env.action_space.sample())
        >>> terminated, truncated, sorted(info)
        (False, False, ['collision', 'distance', 'diverged', 'tracking_error'])
    """

    metadata = {"render_modes": []}

    def __init__(
        self,
        config=None,
        randomisation=None,
        *,
        gp=None,
        action_mode: str = "residual",
        residual_scale: float = 0.1,
        frame_skip: int = 10,
        horizon: float | None = None,
        randomise: bool = True,
        reward_sigma: float = 0.25,
        collision_penalty: float = 10.0,
    ) -> None:
        options = dict(
            action_mode=action_mode,
            residual_scale=residual_scale,
            frame_skip=frame_skip,
            horizon=horizon,
            randomise=randomise,
            reward_sigma=reward_sigma,
            collision_penalty=collision_penalty,
        )
        self.batch = _make_batch(1, config, randomisation, gp, options)
        self.observation_space, self.action_space = _spaces()
        self._needs_reset = True

    @property
    def max_episode_steps(self) -> int:
        """Control periods per episode (``horizon / (frame_skip dt)``)."""
        return self.batch.max_steps

    @property
    def last_command(self):
        """`(1, 7)` float64 torque of the last MuJoCo step (``None`` before
        the first step)."""
        return self.batch.last_command

    def reset(self, *, seed: int | None = None, options: dict | None = None):
        super().reset(seed=seed)
        self.batch.reset(np.array([0]), [self.np_random])
        self._needs_reset = False
        return self.batch.observation()[0], {}

    def step(self, action):
        if self._needs_reset:
            raise gym.error.ResetNeeded("call reset() before step()")
        rec = self.batch.step(np.asarray(action)[None])
        self._needs_reset = bool(rec.terminated[0] or rec.truncated[0])
        info: dict[str, Any] = {k: v[0].item() for k, v in _info_arrays(rec).items()}
        return (
            self.batch.observation()[0],
            float(rec.reward[0]),
            bool(rec.terminated[0]),
            bool(rec.truncated[0]),
            info,
        )


class PandaObstacleVectorEnv(gym.vector.VectorEnv):
    """``num_envs`` :class:`PandaObstacleEnv` episodes stepped as one batch
    (one kinematics pass, one GP mean, one filter call and one threaded
    ``mujoco.rollout`` per MuJoCo step for all of them).

    Autoreset mode ``SAME_STEP`` (``metadata["autoreset_mode"]``): a
    sub-environment that terminates or truncates is reset within that
    ``step``; the returned observation is the new episode's first, the
    ended episode's last observation is ``info["final_obs"][i]`` and its info
    ``info["final_info"]`` (masks ``"_final_obs"``, ``"_final_info"`` and, in
    ``final_info``, ``"_<key>"``); the top-level info keys are masked out
    (``"_<key>"`` False) for the reset sub-environments. ``reset(seed=s)``
    seeds sub-environment ``i`` with ``s + i`` (as ``SyncVectorEnv``), or
    takes a list of seeds; its draws are then those of a
    :class:`PandaObstacleEnv` reset with that seed.

    Args:
        num_envs: number of sub-environments.
        config, randomisation, gp, ...: as :class:`PandaObstacleEnv`.
        threads: MuJoCo threads (default 2 from 32 environments on, else 1).

    Example:
        >>> from torchcbf.envs import PandaObstacleVectorEnv, sampled_gp
        >>> envs = PandaObstacleVectorEnv(4, gp=sampled_gp(n_points=50))
        >>> obs, info = envs.reset(seed=0)
        >>> obs.shape, envs.metadata["autoreset_mode"].value
        ((4, 35), 'SameStep')
        >>> obs, reward, terminated, truncated, info = envs.step(envs.action_space.sample())
        >>> reward.shape, terminated.tolist(), info["_collision"].tolist()
        ((4,), [False, False, False, False], [True, True, True, True])
    """

    metadata = {"autoreset_mode": AutoresetMode.SAME_STEP, "render_modes": []}

    def __init__(
        self,
        num_envs: int = 16,
        config=None,
        randomisation=None,
        *,
        gp=None,
        action_mode: str = "residual",
        residual_scale: float = 0.1,
        frame_skip: int = 10,
        horizon: float | None = None,
        randomise: bool = True,
        reward_sigma: float = 0.25,
        collision_penalty: float = 10.0,
        threads: int | None = None,
    ) -> None:
        options = dict(
            action_mode=action_mode,
            residual_scale=residual_scale,
            frame_skip=frame_skip,
            horizon=horizon,
            randomise=randomise,
            reward_sigma=reward_sigma,
            collision_penalty=collision_penalty,
            threads=threads,
        )
        self.num_envs = check_positive_int(num_envs, "num_envs")
        self.batch = _make_batch(num_envs, config, randomisation, gp, options)
        self.single_observation_space, self.single_action_space = _spaces()
        self.observation_space = batch_space(self.single_observation_space, num_envs)
        self.action_space = batch_space(self.single_action_space, num_envs)
        self._rngs: list[np.random.Generator] | None = None

    @property
    def max_episode_steps(self) -> int:
        """Control periods per episode."""
        return self.batch.max_steps

    def _seed(self, seed) -> None:
        n = self.num_envs
        if seed is None:
            if self._rngs is None:
                self._rngs = [np.random.default_rng() for _ in range(n)]
            return
        seeds = [int(seed) + i for i in range(n)] if np.isscalar(seed) else seed
        if len(seeds) != n:
            raise ValueError(f"expected {n} seeds, got {len(seeds)}")
        self._rngs = [np.random.default_rng(s) for s in seeds]
        self._np_random, self._np_random_seed = gym.utils.seeding.np_random(seeds[0])

    def reset(self, *, seed=None, options: dict | None = None):
        self._seed(seed)
        rows = np.arange(self.num_envs)
        self.batch.reset(rows, self._rngs)
        return self.batch.observation(), {}

    def step(self, actions):
        if self._rngs is None:
            raise gym.error.ResetNeeded("call reset() before step()")
        rec = self.batch.step(actions)
        obs = self.batch.observation()
        done = rec.terminated | rec.truncated
        values = _info_arrays(rec)
        info: dict[str, Any] = {}
        for k, v in values.items():
            info[k], info[f"_{k}"] = v, ~done
        if done.any():
            rows = np.flatnonzero(done)
            final_obs = np.full(self.num_envs, None, dtype=object)
            for i in rows:
                final_obs[i] = obs[i].copy()
            final = {}
            for k, v in values.items():
                final[k], final[f"_{k}"] = v.copy(), done.copy()
            info.update(
                final_obs=final_obs,
                _final_obs=done.copy(),
                final_info=final,
                _final_info=done.copy(),
            )
            self.batch.reset(rows, [self._rngs[i] for i in rows])
            obs[rows] = self.batch.observation(rows)
        return obs, rec.reward.copy(), rec.terminated, rec.truncated, info
