"""The environments against Gymnasium's conventions: ``check_env`` for the
single env, reset / step / SAME_STEP autoreset / seeding for the vector env."""

from __future__ import annotations

import warnings
from dataclasses import replace

import gymnasium as gym
import numpy as np
import pytest
import torch
from gymnasium.utils.env_checker import check_env
from gymnasium.vector import AutoresetMode

from torchcbf.envs import PandaObstacleEnv, PandaObstacleVectorEnv, SafetyFilterWrapper
from torchcbf.errors import ConfigurationError, NonFiniteError, ShapeError
from torchcbf.experiments.config import FrankaScenario
from torchcbf.robots import Panda


def _tcp_at_q0() -> tuple[float, ...]:
    q0 = torch.tensor(FrankaScenario().q0, dtype=torch.float64)
    return tuple(Panda().ee_position(q0).tolist())


def test_single_env_passes_gymnasium_check_env(gp):
    env = PandaObstacleEnv(gp=gp, frame_skip=2)
    with warnings.catch_warnings(record=True) as caught:
        warnings.simplefilter("always")
        check_env(env, skip_render_check=True)
    # check_env reports soft failures as warnings: none but "no spec" and the
    # unbounded observation box (velocities, as Gymnasium's MuJoCo envs)
    messages = [
        str(w.message)
        for w in caught
        if "spec" not in str(w.message) and "infinity" not in str(w.message)
    ]
    assert messages == []


def test_wrapped_env_passes_check_env(gp):
    env = SafetyFilterWrapper(PandaObstacleEnv(gp=gp, frame_skip=1))
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")  # "different from the unwrapped version"
        check_env(env, skip_render_check=True)


def test_single_env_spaces_seeding_and_horizon(gp):
    env = PandaObstacleEnv(gp=gp, frame_skip=2, horizon=0.006)
    assert env.max_episode_steps == 3
    o1, _ = env.reset(seed=7)
    c1 = env.unwrapped.batch.center.clone()
    o2, _ = env.reset(seed=7)
    o3, _ = env.reset(seed=8)
    assert np.array_equal(o1, o2) and not np.array_equal(o1, o3)
    assert not torch.equal(c1, env.unwrapped.batch.center)  # obstacle redrawn
    assert env.observation_space.contains(o1) and o1.dtype == np.float32
    env.reset(seed=0)
    for k in range(3):
        obs, r, term, trunc, info = env.step(np.zeros(7, np.float32))
        assert (term, trunc) == (False, k == 2)
        assert 0.0 < r <= 1.0 and not info["collision"]
    assert obs[-1] == pytest.approx(1.0)  # the phase
    with pytest.raises(gym.error.ResetNeeded):
        env.step(np.zeros(7, np.float32))


def test_collision_terminates_with_penalty(gp):
    config = replace(FrankaScenario(), obstacle_center=_tcp_at_q0())
    env = PandaObstacleEnv(config, gp=gp, randomise=False, frame_skip=1)
    env.reset(seed=0)
    _, reward, term, trunc, info = env.step(np.zeros(7, np.float32))
    assert term and not trunc and info["collision"] and info["distance"] < 0
    assert reward < -9.0  # exp(...) - 10


def test_nan_action_is_an_error_and_mujoco_is_not_stepped(gp):
    env = PandaObstacleEnv(gp=gp, frame_skip=1)
    env.reset(seed=0)
    env.step(np.zeros(7, np.float32))
    state = env.unwrapped.batch.S.copy()
    bad = np.zeros(7, np.float32)
    bad[3] = np.nan
    with pytest.raises(NonFiniteError, match="not passed to MuJoCo"):
        env.step(bad)
    assert np.array_equal(env.unwrapped.batch.S, state)


BAD_OPTIONS = {
    "reward_sigma": 0.0,
    "residual_scale": float("nan"),
    "collision_penalty": float("nan"),
    "horizon": -1.0,
    "frame_skip": 2.7,
}


@pytest.mark.parametrize("option", list(BAD_OPTIONS))
def test_bad_options_are_refused_naming_them(gp, option):
    with pytest.raises(ConfigurationError, match=f"`{option}`"):
        PandaObstacleEnv(gp=gp, **{option: BAD_OPTIONS[option]})


def test_actions_of_another_shape_are_refused(gp):
    env = PandaObstacleEnv(gp=gp, frame_skip=1)
    env.reset(seed=0)
    assert env.unwrapped.last_command is None  # no step yet
    for bad in (np.zeros(3), np.zeros((7, 1)), np.zeros(14)):
        with pytest.raises(ShapeError, match=r"action of shape \(7,\)"):
            env.step(bad)
    env.step(np.zeros(7))
    assert env.unwrapped.last_command.shape == (1, 7)
    vec = PandaObstacleVectorEnv(3, gp=gp, frame_skip=1)
    vec.reset(seed=0)
    for bad in (np.zeros(21), np.zeros((2, 7))):
        with pytest.raises(ShapeError, match=r"action of shape \(3, 7\)"):
            vec.step(bad)
    with pytest.raises(ConfigurationError, match="`num_envs`"):
        PandaObstacleVectorEnv(2.5, gp=gp)


def test_vector_reset_step_and_seeding(gp):
    envs = PandaObstacleVectorEnv(3, gp=gp, frame_skip=2)
    assert envs.metadata["autoreset_mode"] == AutoresetMode.SAME_STEP
    assert envs.observation_space.shape == (3, 35)
    assert envs.action_space.shape == (3, 7)
    obs, info = envs.reset(seed=11)
    assert envs.observation_space.contains(obs) and info == {}
    again, _ = envs.reset(seed=11)
    assert np.array_equal(obs, again)
    # sub-environment i is a single env reset with seed 11 + i
    singles = [PandaObstacleEnv(gp=gp, frame_skip=2) for _ in range(3)]
    firsts = [e.reset(seed=11 + i)[0] for i, e in enumerate(singles)]
    assert np.array_equal(obs, np.stack(firsts))
    actions = np.random.default_rng(0).uniform(-1, 1, (2, 3, 7)).astype(np.float32)
    for a in actions:
        obs, rew, term, trunc, info = envs.step(a)
        single = [e.step(a[i]) for i, e in enumerate(singles)]
        assert np.allclose(obs, np.stack([s[0] for s in single]), atol=1e-5)
        assert np.allclose(rew, [s[1] for s in single], atol=1e-9)
    assert rew.dtype == np.float64 and term.dtype == bool and trunc.dtype == bool
    assert info["tracking_error"].shape == (3,) and info["_tracking_error"].all()


def test_vector_same_step_autoreset(gp):
    envs = PandaObstacleVectorEnv(2, gp=gp, frame_skip=1, horizon=0.002)
    obs0, _ = envs.reset(seed=0)
    zero = np.zeros((2, 7), np.float32)
    obs, _, term, trunc, info = envs.step(zero)
    assert not (term | trunc).any() and "final_obs" not in info
    obs, _, term, trunc, info = envs.step(zero)
    assert trunc.all() and not term.any()
    # the same step returns the new episodes' first observations ...
    assert np.all(obs[:, -1] == 0.0) and not np.array_equal(obs, obs0)
    # ... and the ended episodes' last ones in final_obs / final_info
    assert info["_final_obs"].all() and info["_final_info"].all()
    assert all(o[-1] == pytest.approx(1.0) for o in info["final_obs"])
    assert not info["_collision"].any() and info["final_info"]["_collision"].all()
    # no NEXT_STEP-style reset step follows: the next step is a normal one
    obs, _, term, trunc, info = envs.step(zero)
    assert not (term | trunc).any() and np.allclose(obs[:, -1], 0.5)


def test_vector_collision_resets_only_that_env(gp):
    config = replace(FrankaScenario(), obstacle_center=_tcp_at_q0())
    envs = PandaObstacleVectorEnv(2, config, gp=gp, randomise=False, frame_skip=1)
    envs.reset(seed=0)
    envs.batch.center[1] += torch.tensor([0.0, 0.0, 0.3], dtype=torch.float64)
    _, _, term, trunc, info = envs.step(np.zeros((2, 7), np.float32))
    assert term.tolist() == [True, False] and not trunc.any()
    assert info["_final_obs"].tolist() == [True, False]
    assert info["final_info"]["collision"][0] and info["_collision"].tolist() == [
        False,
        True,
    ]
    assert envs.batch.steps.tolist() == [0, 1]
