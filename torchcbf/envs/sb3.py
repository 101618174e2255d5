"""A Gymnasium vector env as a Stable-Baselines3 ``VecEnv`` (imports SB3).

SB3 steps its own ``VecEnv`` API, whose autoreset is Gymnasium's
``SAME_STEP``: a finished sub-environment is reset within the step, its last
observation in ``infos[i]["terminal_observation"]`` and
``infos[i]["TimeLimit.truncated"]`` set when it was truncated, not
terminated. :class:`SB3VecEnv` translates
:class:`~torchcbf.envs.PandaObstacleVectorEnv` (possibly wrapped) into it and
counts the episodes that ended in a collision; :func:`train_ppo` runs PPO on
it and :func:`plot_returns` draws the runs' return curves
(``scripts/train_ppo.py`` and ``notebooks/safe_rl.ipynb``).
"""

from __future__ import annotations

import time

import numpy as np
from gymnasium.vector import AutoresetMode
from stable_baselines3 import PPO
from stable_baselines3.common.callbacks import BaseCallback
from stable_baselines3.common.logger import Logger
from stable_baselines3.common.vec_env.base_vec_env import VecEnv
from tqdm.auto import tqdm

__all__ = ["SB3VecEnv", "plot_returns", "train_ppo"]

#: The environment options of the training runs: 10 ms control periods,
#: residual actions of up to 10 % of the torque limits.
TRAIN_ENV = dict(frame_skip=10, residual_scale=0.1, action_mode="residual")


class SB3VecEnv(VecEnv):
    """Stable-Baselines3 view of a ``SAME_STEP`` Gymnasium vector env.

    Attributes:
        collisions: episodes ended by a collision so far.
        episodes: episodes ended so far.
        env_steps: sub-environment steps so far.
        episode_log: ``(env_steps, return, collided)`` of every ended episode.

    Example:
        >>> import numpy as np
        >>> from torchcbf.envs import PandaObstacleVectorEnv, sampled_gp
        >>> from torchcbf.envs.sb3 import SB3VecEnv
        >>> venv = SB3VecEnv(PandaObstacleVectorEnv(2, gp=sampled_gp(n_points=50)))
        >>> venv.seed(0)
        [0, 1]
        >>> obs = venv.reset()
        >>> obs, rewards, dones, infos = venv.step(np.zeros((2, 7), dtype=np.float32))
        >>> obs.shape, dones.tolist(), sorted(infos[0])[:2], venv.env_steps
        ((2, 35), [False, False], ['collision', 'distance'], 2)
    """

    def __init__(self, envs) -> None:
        mode = envs.metadata.get("autoreset_mode")
        if mode != AutoresetMode.SAME_STEP:
            raise ValueError(f"expected a SAME_STEP autoreset vector env, got {mode}")
        self.envs = envs
        super().__init__(
            envs.num_envs, envs.single_observation_space, envs.single_action_space
        )
        self._seed = None
        self._actions = None
        self.collisions = 0
        self.episodes = 0
        self.env_steps = 0
        self.episode_log: list[tuple[int, float, bool]] = []
        self._returns = np.zeros(self.num_envs)

    def seed(self, seed: int | None = None):
        self._seed = seed
        return [None if seed is None else seed + i for i in range(self.num_envs)]

    def reset(self):
        obs, _ = self.envs.reset(seed=self._seed)
        self._seed = None
        self._returns[:] = 0.0  # an episode cut short by reset is not logged
        return obs

    def step_async(self, actions) -> None:
        self._actions = actions

    def step_wait(self):
        obs, rew, term, trunc, info = self.envs.step(self._actions)
        done = term | trunc
        self.env_steps += self.num_envs
        self._returns += rew
        infos = [{} for _ in range(self.num_envs)]
        top = [k for k in info if not k.startswith("_") and not k.startswith("final")]
        for k in top:
            mask = info[f"_{k}"]
            for i in np.flatnonzero(mask):
                infos[i][k] = info[k][i]
        if done.any():
            final = info["final_info"]
            for i in np.flatnonzero(done):
                for k, v in final.items():
                    if not k.startswith("_"):
                        infos[i][k] = v[i]
                infos[i]["terminal_observation"] = info["final_obs"][i]
                infos[i]["TimeLimit.truncated"] = bool(trunc[i] and not term[i])
            hit = final["collision"]
            for i in np.flatnonzero(done):
                log = (self.env_steps, float(self._returns[i]), bool(hit[i]))
                self.episode_log.append(log)
            self._returns[done] = 0.0
            self.episodes += int(done.sum())
            self.collisions += int(hit[done].sum())
        return obs, rew.astype(np.float32), done, infos

    def close(self) -> None:
        self.envs.close()

    def get_attr(self, attr_name, indices=None):
        return [getattr(self.envs, attr_name)] * len(self._get_indices(indices))

    def set_attr(self, attr_name, value, indices=None) -> None:
        setattr(self.envs, attr_name, value)

    def env_method(self, method_name, *args, indices=None, **kwargs):
        out = getattr(self.envs, method_name)(*args, **kwargs)
        return [out] * len(self._get_indices(indices))

    def env_is_wrapped(self, wrapper_class, indices=None):
        return [False] * len(self._get_indices(indices))


class _Progress(BaseCallback):
    """A tqdm bar over the run's environment steps."""

    def __init__(self, total: int, label: str, enabled: bool) -> None:
        super().__init__()
        self.bar = tqdm(total=total, desc=label, disable=not enabled)

    def _on_step(self) -> bool:
        self.bar.update(self.training_env.num_envs)
        return True

    def _on_training_end(self) -> None:
        self.bar.close()


def train_ppo(
    filtered: bool,
    gp,
    *,
    timesteps: int,
    n_envs: int,
    n_steps: int,
    batch_size: int,
    n_epochs: int,
    seed: int = 0,
    progress: bool = True,
    env_options: dict | None = None,
) -> dict:
    """One Stable-Baselines3 PPO run (``MlpPolicy``, lr 3e-4, γ = 0.99) on
    :class:`~torchcbf.envs.PandaObstacleVectorEnv`, through
    :class:`~torchcbf.envs.SafetyFilterWrapper` when ``filtered``.

    Returns:
        ``env_steps``, ``episodes``, ``collisions`` (episodes ended by a
        collision over the whole run), ``collision_rate``, ``wall_seconds``,
        ``env_steps_per_second``, the mean return of the first and last 10 %
        of the episodes and ``episode_log`` ``[[env_steps, return, collided]]``.

    Example:
        >>> from torchcbf.envs import sampled_gp
        >>> from torchcbf.envs.sb3 import train_ppo
        >>> run = train_ppo(False, sampled_gp(n_points=50), timesteps=16, n_envs=2,
        ...                 n_steps=8, batch_size=16, n_epochs=1, progress=False,
        ...                 env_options=dict(frame_skip=1))
        >>> run["env_steps"], run["filtered"]
        (16, False)
    """
    from torchcbf.envs.env import PandaObstacleVectorEnv
    from torchcbf.envs.wrapper import SafetyFilterWrapper

    options = dict(TRAIN_ENV if env_options is None else env_options)
    envs = PandaObstacleVectorEnv(n_envs, gp=gp, **options)
    if filtered:
        envs = SafetyFilterWrapper(envs)
    venv = SB3VecEnv(envs)
    venv.seed(seed)
    model = PPO(
        "MlpPolicy",
        venv,
        n_steps=n_steps,
        batch_size=batch_size,
        n_epochs=n_epochs,
        learning_rate=3e-4,
        gamma=0.99,
        seed=seed,
        device="cpu",
        verbose=0,
    )
    # a logger of our own, writing nothing: SB3's default makes an empty
    # folder in the temporary directory at every learn()
    model.set_logger(Logger(folder=None, output_formats=[]))
    label = "with filter" if filtered else "without filter"
    start = time.perf_counter()
    model.learn(timesteps, callback=_Progress(timesteps, label, progress))
    seconds = time.perf_counter() - start
    returns = [r for _, r, _ in venv.episode_log]
    tenth = max(len(returns) // 10, 1)
    return {
        "filtered": filtered,
        "env_steps": venv.env_steps,
        "episodes": venv.episodes,
        "collisions": venv.collisions,
        "collision_rate": venv.collisions / max(venv.episodes, 1),
        "wall_seconds": seconds,
        "env_steps_per_second": venv.env_steps / seconds,
        "mean_return_first_10pct": _mean(returns[:tenth]),
        "mean_return_last_10pct": _mean(returns[-tenth:]),
        "episode_log": [[s, r, c] for s, r, c in venv.episode_log],
    }


def _mean(values) -> float | None:
    return float(np.mean(values)) if len(values) else None


def plot_returns(runs: dict, path=None, bins: int = 12):
    """Episode returns against training steps, one colour per run of ``runs``
    (name -> :func:`train_ppo` result): every episode as a dot (``x``: it
    ended in a collision) and the mean return of the episodes that ended in
    each of ``bins`` equal step ranges as a line. Saved to ``path`` when
    given. Returns the figure.

    Example:
        >>> from torchcbf.envs.sb3 import plot_returns
        >>> run = {"episode_log": [[400, 10.0, False], [800, 12.0, True]],
        ...        "collisions": 1, "episodes": 2}
        >>> fig = plot_returns({"demo": run})
        >>> fig.axes[0].get_ylabel()
        'episode return'
    """
    import matplotlib.pyplot as plt

    fig, ax = plt.subplots(figsize=(7, 4))
    logs = {
        n: np.asarray(r["episode_log"], float).reshape(-1, 3) for n, r in runs.items()
    }
    top = max([log[:, 0].max() for log in logs.values() if len(log)], default=1.0)
    edges = np.linspace(0.0, top, bins + 1)
    for name, log in logs.items():
        run = runs[name]
        label = f"{name} ({run['collisions']} collisions / {run['episodes']} episodes)"
        if not len(log):
            continue
        which = np.clip(np.searchsorted(edges, log[:, 0], side="left") - 1, 0, bins - 1)
        full = [b for b in range(bins) if (which == b).any()]
        means = [log[which == b, 1].mean() for b in full]
        centres = [(edges[b] + edges[b + 1]) / 2 for b in full]
        (line,) = ax.plot(centres, means, "-o", label=label)
        hit = log[:, 2] > 0
        colour = line.get_color()
        ax.plot(log[~hit, 0], log[~hit, 1], ".", color=colour, alpha=0.3)
        ax.plot(log[hit, 0], log[hit, 1], "x", color=colour, alpha=0.5)
    ax.set_xlabel("environment steps (control periods)")
    ax.set_ylabel("episode return")
    ax.set_title("PPO on the Panda-obstacle task (x: episode ended by a collision)")
    if ax.lines:
        ax.legend(fontsize=8)
    fig.tight_layout()
    if path is not None:
        fig.savefig(path, dpi=120)
    return fig
