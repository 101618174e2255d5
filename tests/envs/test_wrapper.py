"""SafetyFilterWrapper: its command is SafetyFilter's, NaN actions are flagged
and filtered, the info it reports, the default filter following the obstacle."""

from __future__ import annotations

from dataclasses import replace

import numpy as np
import pytest
import torch

from torchcbf.envs import (
    PandaObstacleEnv,
    PandaObstacleVectorEnv,
    SafetyFilterWrapper,
    VectorSafetyFilterWrapper,
    sampled_gp,
    scenario_filter,
)
from torchcbf.errors import ConfigurationError
from torchcbf.experiments.config import FrankaScenario
from torchcbf.experiments.evaluation_methods import EVALUATION_METHODS
from torchcbf.experiments.franka import build_filter, reference
from torchcbf.robots import Panda
from torchcbf.sim import ComputedTorquePD

INFO_KEYS = {"intervention", "feasible", "slack", "h", "certified", "action_nonfinite"}


def _near_obstacle() -> FrankaScenario:
    """The obstacle 3.5 cm below-front of the TCP at q0: the filter acts."""
    q0 = torch.tensor(FrankaScenario().q0, dtype=torch.float64)
    tcp = Panda().ee_position(q0)
    return replace(FrankaScenario(), obstacle_center=tuple((tcp + 0.02).tolist()))


def _reference_command(gp, config, env, x, action):
    """SafetyFilter's answer, built and evaluated independently of the env."""
    panda = Panda()
    batch = env.unwrapped.batch
    t = torch.from_numpy(batch.steps * batch.frame_skip * batch.dt)
    nominal = ComputedTorquePD(
        panda, reference(config), kp=config.kp, kd=config.kd, disturbance_model=gp.gp
    )
    u_nom = nominal(t, x)
    a = torch.as_tensor(np.asarray(action, dtype=np.float64)).reshape(-1, 7)
    u_cmd = u_nom + a * 0.1 * panda.torque_limits
    spec = EVALUATION_METHODS["gp-p-hocbf-bounded"]
    filt = build_filter(
        spec, config, panda, gp.gp, gp.eta_bar, center=batch.center.clone()
    )
    u, info = filt(x, u_cmd)
    return u, u_cmd, info


def test_single_wrapper_command_equals_safety_filter(gp):
    config = _near_obstacle()
    env = SafetyFilterWrapper(PandaObstacleEnv(config, gp=gp, frame_skip=1))
    env.reset(seed=1)
    rng = np.random.default_rng(0)
    interventions = []
    for _ in range(4):
        x = env.unwrapped.batch.x
        action = rng.uniform(-1, 1, 7).astype(np.float32)
        u_ref, u_cmd, info_ref = _reference_command(gp, config, env, x, action)
        _, _, _, _, info = env.step(action)
        assert (env.unwrapped.last_command - u_ref).abs().max() <= 1e-12
        assert info["intervention"] == pytest.approx(
            float((u_ref - u_cmd).norm()), abs=1e-9
        )
        assert info["h"] == pytest.approx(float(info_ref.diag[0].h[0]), abs=1e-12)
        assert info["feasible"] == bool(info_ref.feasible[0])
        assert set(info) >= INFO_KEYS
        interventions.append(info["intervention"])
    assert max(interventions) > 1.0  # the filter did change the command


def test_vector_wrapper_command_equals_safety_filter(gp):
    config = _near_obstacle()
    envs = SafetyFilterWrapper(PandaObstacleVectorEnv(3, config, gp=gp, frame_skip=1))
    assert isinstance(envs, VectorSafetyFilterWrapper)
    envs.reset(seed=2)
    actions = np.random.default_rng(1).uniform(-1, 1, (3, 3, 7)).astype(np.float32)
    for a in actions:
        x = envs.unwrapped.batch.x
        u_ref, _, _ = _reference_command(gp, config, envs, x, a)
        _, _, _, _, info = envs.step(a)
        assert (envs.unwrapped.batch.last_command - u_ref).abs().max() <= 1e-12
        assert info["intervention"].shape == (3,) and info["_intervention"].all()


def test_nan_action_is_flagged_and_filtered_never_stepped(gp):
    config = _near_obstacle()
    env = SafetyFilterWrapper(PandaObstacleEnv(config, gp=gp, frame_skip=1))
    env.reset(seed=0)
    x = env.unwrapped.batch.x
    u_ref, _, _ = _reference_command(gp, config, env, x, np.zeros(7))
    bad = np.full(7, np.nan, dtype=np.float32)
    bad[0] = np.inf
    obs, _, _, _, info = env.step(bad)
    assert info["action_nonfinite"] and info["feasible"]
    # the neutral action (the nominal), filtered
    assert (env.unwrapped.last_command - u_ref).abs().max() <= 1e-12
    assert np.isfinite(obs).all() and np.isfinite(env.unwrapped.batch.S).all()
    _, _, _, _, info = env.step(np.zeros(7, np.float32))
    assert not info["action_nonfinite"]

    envs = SafetyFilterWrapper(PandaObstacleVectorEnv(3, gp=gp, frame_skip=1))
    envs.reset(seed=0)
    a = np.zeros((3, 7), np.float32)
    a[1, 2] = np.nan
    obs, _, _, _, info = envs.step(a)
    assert info["action_nonfinite"].tolist() == [False, True, False]
    assert np.isfinite(obs).all()


def test_default_filter_follows_the_obstacle_drawn_at_reset(gp):
    env = SafetyFilterWrapper(PandaObstacleEnv(gp=gp, frame_skip=1))
    barrier = env.filter.constraint_modules[0].h
    env.reset(seed=0)
    first = barrier.center.clone()
    env.reset(seed=1)
    assert torch.equal(barrier.center, env.unwrapped.batch.center)
    assert not torch.equal(barrier.center, first)
    spec = env.filter.constraint_modules[0]
    assert type(spec).__name__ == "GPPHOCBF"


def test_one_filter_per_environment(gp):
    env = SafetyFilterWrapper(PandaObstacleEnv(gp=gp))
    with pytest.raises(ConfigurationError, match="already has a safety filter"):
        SafetyFilterWrapper(env)
    own = scenario_filter(PandaObstacleEnv(gp=gp))
    wrapped = SafetyFilterWrapper(PandaObstacleEnv(gp=gp), filter=own)
    assert wrapped.filter is own


def test_substep_controller_is_the_eager_substep(gp):
    """What SafetyFilterWrapper(export=True) compiles: the controller of the
    substep gives the eager substep's command, C q' + G, TCP and records."""
    config = _near_obstacle()
    envs = SafetyFilterWrapper(PandaObstacleVectorEnv(3, config, gp=gp, frame_skip=1))
    envs.reset(seed=4)
    batch = envs.unwrapped.batch
    controller = batch.substep_controller(envs.filter)
    a = torch.from_numpy(np.random.default_rng(2).uniform(-1, 1, (3, 7)))
    t = batch.times()
    with torch.no_grad():
        u_ref, bias_ref, tcp_ref, rec_ref = batch._eager_substep(batch.x, t, a)
        u, info, (u_cmd, bias, tcp) = controller(batch.x, *batch.reference(t), a)
    # equal to rounding, not bit for bit, where the filter acts
    assert (u - u_ref).abs().max() <= 1e-12
    assert torch.equal(bias, bias_ref) and torch.equal(tcp, tcp_ref)
    intervention = (u - u_cmd).norm(dim=-1).numpy()
    assert np.abs(intervention - rec_ref["intervention"]).max() <= 1e-12
    assert rec_ref["intervention"].max() > 1.0  # the filter acts here


def test_export_arguments_are_checked(gp):
    with pytest.raises(ConfigurationError, match="export"):
        SafetyFilterWrapper(PandaObstacleEnv(gp=gp), export="yes")
    with pytest.raises(ConfigurationError, match="package_path"):
        SafetyFilterWrapper(PandaObstacleEnv(gp=gp), package_path="step.pt2")


@pytest.mark.slow
def test_exported_wrapper_equals_safety_filter_across_resets(gp, tmp_path, monkeypatch):
    config = _near_obstacle()
    path = tmp_path / "substep.pt2"
    envs = SafetyFilterWrapper(
        PandaObstacleVectorEnv(3, config, gp=gp, frame_skip=1),
        export=True,
        package_path=path,
    )
    rng = np.random.default_rng(5)
    centres, interventions = [], []
    for seed in (0, 1):  # a reset redraws the obstacles: the library follows
        envs.reset(seed=seed)
        centres.append(envs.unwrapped.batch.center.clone())
        for _ in range(3):
            a = rng.uniform(-1, 1, (3, 7)).astype(np.float32)
            batch = envs.unwrapped.batch
            u_ref, u_cmd, info_ref = _reference_command(gp, config, envs, batch.x, a)
            _, _, _, _, info = envs.step(a)
            assert (batch.last_command - u_ref).abs().max() <= 1e-10
            assert (
                np.abs(
                    info["intervention"] - (u_ref - u_cmd).norm(dim=-1).numpy()
                ).max()
                <= 1e-9
            )
            assert np.abs(info["h"] - info_ref.diag[0].h.numpy()).max() <= 1e-10
            assert info["feasible"].tolist() == info_ref.feasible.tolist()
            interventions.append(info["intervention"].max())
    assert not torch.equal(centres[0], centres[1])
    assert max(interventions) > 1.0  # the filter did change commands
    # the kept package is loaded for the same filter and batch, not compiled
    import torchcbf.fastpath.exported as exported

    def no_compiling(*args, **kwargs):
        raise AssertionError("compiled again instead of loading the package")

    monkeypatch.setattr(exported, "_aot_package", no_compiling)
    again = SafetyFilterWrapper(
        PandaObstacleVectorEnv(3, config, gp=gp, frame_skip=1),
        export=True,
        package_path=path,
    )
    again.reset(seed=0)
    again.step(np.zeros((3, 7), np.float32))
    with pytest.raises(AssertionError, match="compiled again"):  # another GP
        SafetyFilterWrapper(
            PandaObstacleVectorEnv(3, config, gp=sampled_gp(n_points=60, seed=4)),
            export=True,
            package_path=path,
        )
