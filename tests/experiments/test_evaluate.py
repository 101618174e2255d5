"""Monte-Carlo evaluation on a tiny setting: JSON structure, the Wilson interval,
fault handling (a NaN-diverged environment is reported, the others continue),
and that an interrupted run keeps the finished methods."""

from __future__ import annotations

import json
import math
from dataclasses import replace

import pytest
import torch

from torchcbf.experiments import evaluate as ev
from torchcbf.experiments.config import FrankaScenario
from torchcbf.robots import Panda

EPISODES = 8
FAULT = 3
HORIZON = 0.3
# Small GP data (one collection round, 2 rollouts, 60 points): seconds, not minutes.
SCENARIO = replace(
    FrankaScenario(), collection_rounds=1, collection_envs=2, gp_points=60
)


@pytest.fixture(scope="module")
def run(tmp_path_factory):
    out = tmp_path_factory.mktemp("evaluate")
    result = ev.run_evaluation(
        out,
        episodes=EPISODES,
        horizon=HORIZON,
        gp_seeds=1,
        scenario=SCENARIO,
        progress=False,
        fault_episodes=[FAULT],
    )
    return out, result


def test_json_structure(run):
    out, result = run
    on_disk = json.loads((out / "evaluation.json").read_text())
    assert on_disk["status"] == "complete"
    assert (out / "min_h.png").stat().st_size > 5_000
    assert list(on_disk["methods"]) == list(ev.DEFAULT_METHODS)
    assert on_disk["settings"]["episodes"] == EPISODES
    assert on_disk["settings"]["dt"] == pytest.approx(1e-3)
    (gp,) = on_disk["gps"]
    assert gp["episodes"] == EPISODES and gp["eta_bar"] > 0
    for m in on_disk["methods"].values():
        for key in (
            "safety_rate",
            "safety_rate_ci95",
            "worst_min_h",
            "infeasible_step_rate",
            "mean_clearance",
            "mean_tracking_rmse",
            "gp_bound_violation_fraction",
            "gp_error_above_eta_bar_fraction",
            "outside_gp_region_fraction",
            "unsafe_with_gp_bound_held",
            "unsafe_with_gp_bound_violated",
            "diverged_episodes",
            "faults",
        ):
            assert key in m, key
        assert m["episodes"] == EPISODES
        for values in m["per_episode"].values():
            assert len(values) == EPISODES
        assert 0.0 <= m["infeasible_step_rate"] <= 1.0
        assert (
            m["unsafe_with_gp_bound_held"] + m["unsafe_with_gp_bound_violated"]
            == m["unsafe_episodes"]
        )
        lo, hi = m["safety_rate_ci95"]
        assert (lo, hi) == pytest.approx(
            ev.wilson_interval(m["safe_episodes"], EPISODES)
        )
        assert lo <= m["safety_rate"] <= hi


def test_wilson_interval_by_hand():
    # k = 8, n = 10, z = 1.96: p = 0.8, z² = 3.8416
    z = 1.96
    p, n = 0.8, 10
    centre = (p + z * z / 20) / (1 + z * z / 10)
    half = z * math.sqrt(p * (1 - p) / n + z * z / 400) / (1 + z * z / 10)
    assert ev.wilson_interval(8, 10, z=z) == pytest.approx(
        (centre - half, centre + half)
    )
    assert ev.wilson_interval(8, 10, z=z) == pytest.approx((0.4902, 0.9433), abs=1e-4)
    lo, hi = ev.wilson_interval(10, 10)
    assert hi == pytest.approx(1.0) and lo == pytest.approx(0.7225, abs=1e-4)
    assert ev.wilson_interval(0, 0) == (0.0, 1.0)


def test_nan_env_reported_others_continue(run):
    _, result = run
    fault_step = round(HORIZON / 2 / 1e-3)
    for m in result["methods"].values():
        assert m["diverged_episodes"] == 1
        assert m["faults"] == [
            {"episode": FAULT, "step": fault_step, "reason": "non-finite state"}
        ]
        diverged = m["per_episode"]["diverged"]
        assert diverged[FAULT] and not any(diverged[:FAULT] + diverged[FAULT + 1 :])
        assert all(math.isfinite(v) for v in m["per_episode"]["min_h"])


def test_filter_never_sees_nan_rows():
    panda = Panda()
    g = torch.Generator().manual_seed(0)
    x_train = torch.randn(10, 14, generator=g, dtype=torch.float64)
    y_train = torch.zeros(10, 7, dtype=torch.float64)
    from torchcbf.gp import DisturbanceGP

    gp = DisturbanceGP(x_train, y_train, noise_bound=0.02, rkhs_bound=1.0)
    episodes = ev.draw_episodes(4, 2, SCENARIO, ev.Randomisation(), seed=0)
    spec = ev.EVALUATION_METHODS["gp-p-hocbf-lam0"]
    ctrl = ev.EvaluationController(
        panda, SCENARIO, spec, [(gp, 2.0), (gp, 3.0)], episodes
    )
    seen = []
    forward = ctrl.filter.forward

    def spy(x, u_nom):
        seen.append((x.clone(), u_nom.clone()))
        return forward(x, u_nom)

    ctrl.filter.forward = spy
    x = torch.cat([episodes.q0, torch.zeros(4, 7, dtype=torch.float64)], -1)
    ctrl(0.0, x)
    x_bad = x.clone()
    x_bad[1, 3] = float("nan")
    u, extras = ctrl(0.001, x_bad)
    assert torch.isnan(u[1]).all() and torch.isfinite(u[[0, 2, 3]]).all()
    assert int(ctrl.fault[1]) == 1 and int(ctrl.fault_step[1]) == 1
    xs, us = seen[-1]
    assert xs.shape[0] == 3 and torch.isfinite(xs).all() and torch.isfinite(us).all()
    cbf = ctrl.filter.constraint_modules[0]
    assert torch.equal(cbf.h.center, episodes.center[[0, 2, 3]])
    assert cbf.eta_bar.tolist() == [2.0, 3.0, 3.0]


def test_interrupt_keeps_finished_methods(run, monkeypatch):
    out, _ = run  # same directory: the GP transitions come from its cache
    calls = {"n": 0}
    original = ev.MujocoLoop.run

    def interrupt_second(self, *args, **kwargs):
        calls["n"] += 1
        if calls["n"] == 2:
            raise KeyboardInterrupt
        return original(self, *args, **kwargs)

    monkeypatch.setattr(ev.MujocoLoop, "run", interrupt_second)
    with pytest.raises(KeyboardInterrupt):
        ev.run_evaluation(
            out,
            episodes=4,
            horizon=0.05,
            gp_seeds=1,
            scenario=SCENARIO,
            methods="hocbf,gp-rhocbf",
            progress=False,
        )
    on_disk = json.loads((out / "evaluation.json").read_text())
    assert on_disk["status"] == "interrupted"
    assert list(on_disk["methods"]) == ["hocbf"]
    assert on_disk["timings"]["gp_transitions_cached"] is True
