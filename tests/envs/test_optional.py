"""The optional module stays optional; the SB3 adapter; the throughput hook;
the no-argument environment (slow: it fits the scenario's GP)."""

from __future__ import annotations

import json
import subprocess
import sys
import textwrap

import numpy as np
import pytest

from torchcbf.envs import PandaObstacleVectorEnv, measure_vector_throughput

# every subpackage but torchcbf.envs, and the command line
CORE = [
    "torchcbf",
    "torchcbf.barriers",
    "torchcbf.classk",
    "torchcbf.dynamics",
    "torchcbf.experiments",
    "torchcbf.experiments.franka",
    "torchcbf.experiments.randomisation",
    "torchcbf.fastpath",
    "torchcbf.filter",
    "torchcbf.gp",
    "torchcbf.methods",
    "torchcbf.qp",
    "torchcbf.robots",
    "torchcbf.sim",
    "torchcbf.systems",
    "torchcbf.tuning",
    "torchcbf.cli",
]


def _fresh(code: str) -> dict:
    done = subprocess.run(
        [sys.executable, "-c", textwrap.dedent(code)],
        capture_output=True,
        text=True,
        timeout=300,
        check=False,
    )
    assert done.returncode == 0, done.stderr
    return json.loads(done.stdout.strip().splitlines()[-1])


def test_core_imports_neither_gymnasium_nor_sb3():
    out = _fresh(
        f"""
        import importlib, json, sys
        for name in {CORE!r}:
            importlib.import_module(name)
        core = [m for m in ("gymnasium", "stable_baselines3") if m in sys.modules]
        import torchcbf.envs
        envs = [m for m in ("gymnasium", "stable_baselines3") if m in sys.modules]
        print(json.dumps({{"core": core, "envs": envs}}))
        """
    )
    assert out == {"core": [], "envs": ["gymnasium"]}


def test_train_ppo_leaves_no_log_folder(gp, tmp_path, monkeypatch):
    """SB3's default logger makes an empty folder in the temporary directory
    at every ``learn()``; ``train_ppo`` gives PPO one that writes nothing."""
    pytest.importorskip("stable_baselines3")
    import tempfile

    from torchcbf.envs.sb3 import train_ppo

    monkeypatch.setattr(tempfile, "tempdir", str(tmp_path))
    run = train_ppo(
        False,
        gp,
        timesteps=16,
        n_envs=2,
        n_steps=8,
        batch_size=16,
        n_epochs=1,
        progress=False,
        env_options=dict(frame_skip=1),
    )
    assert run["env_steps"] == 16
    assert [p.name for p in tmp_path.iterdir() if p.name.startswith("SB3")] == []


def test_sb3_adapter_same_step_semantics(gp):
    pytest.importorskip("stable_baselines3")
    from torchcbf.envs.sb3 import SB3VecEnv

    venv = SB3VecEnv(PandaObstacleVectorEnv(2, gp=gp, frame_skip=1, horizon=0.002))
    venv.seed(0)
    venv.reset()
    zero = np.zeros((2, 7), np.float32)
    venv.step(zero)
    obs, rewards, dones, infos = venv.step(zero)
    assert dones.tolist() == [True, True] and rewards.dtype == np.float32
    assert all(i["TimeLimit.truncated"] for i in infos)
    assert all(i["terminal_observation"][-1] == pytest.approx(1.0) for i in infos)
    assert np.all(obs[:, -1] == 0.0)  # the new episodes
    assert venv.episodes == 2 and venv.collisions == 0 and venv.env_steps == 4
    # two steps of reward exp(-(e/sigma)^2) in (0, 1] each
    assert all(0.0 < r <= 2.0 and s == 4 for s, r, _ in venv.episode_log)
    # an episode cut short by reset() (SB3's learn() and evaluations reset)
    # leaves nothing in the next episode's return
    venv.step(zero)
    venv.reset()
    venv.step(zero)
    venv.step(zero)
    assert all(0.0 < r <= 2.0 for _, r, _ in venv.episode_log[2:])
    assert len(venv.episode_log) == 4


def test_measure_vector_throughput_runs(gp):
    rate = measure_vector_throughput(4, 2, gp=gp, warmup=1)
    assert np.isfinite(rate) and rate > 0


def test_benchmark_rl_section_and_its_line():
    """``torchcbf benchmark --only rl``: both rates, the target's verdict
    from them, and the printed line."""
    from torchcbf.apps.benchmark.rl import RL_TARGET_ENV_STEPS_PER_S, section_rl
    from torchcbf.apps.benchmark.sizes import BenchmarkSizes
    from torchcbf.apps.benchmark.table import format_table

    logged = []
    out = section_rl(
        BenchmarkSizes(sim_envs=(1, 3), sim_horizon=0.002, exported=False),
        None,
        logged.append,
    )
    assert out["n_envs"] == 3 and out["vector_steps_timed"] == 2
    for key in ("filtered_env_steps_per_s", "unfiltered_env_steps_per_s"):
        assert np.isfinite(out[key]) and out[key] > 0
    assert out["met"] == (out["filtered_env_steps_per_s"] >= RL_TARGET_ENV_STEPS_PER_S)
    assert "exported_env_steps_per_s" not in out  # no export asked for
    assert len(out["filtered_rounds"]) == 3 and len(logged) == 6
    machine = dict(
        torchcbf="0", torch="0", mujoco="0", cpu="cpu", cores=2, torch_threads=1
    )
    text = format_table({"machine": machine, "rl": out, "total_wall_s": 1.0})
    verdict = "met" if out["met"] else "not met"
    assert "3c. Gymnasium vector env, N = 3" in text and f"{verdict})" in text


@pytest.mark.slow
def test_no_argument_env_is_the_scenario():
    from torchcbf.envs import PandaObstacleEnv, SafetyFilterWrapper

    env = SafetyFilterWrapper(PandaObstacleEnv())
    obs, _ = env.reset(seed=0)
    batch = env.unwrapped.batch
    assert batch.scale == pytest.approx(0.2) and batch.gp_model.eta_bar > 0
    for _ in range(5):
        obs, _, term, _, info = env.step(np.zeros(7, np.float32))
        assert info["feasible"] and not term


@pytest.mark.slow
def test_train_ppo_script_smoke(tmp_path):
    done = subprocess.run(
        [sys.executable, "scripts/train_ppo.py", "--smoke", "--no-progress"]
        + ["--out", str(tmp_path)],
        capture_output=True,
        text=True,
        timeout=1200,
        check=False,
    )
    assert done.returncode == 0, done.stderr
    result = json.loads((tmp_path / "safe_rl.json").read_text())
    assert result["runs"]["with_filter"]["collisions"] == 0
    assert (tmp_path / "returns.png").stat().st_size > 0
