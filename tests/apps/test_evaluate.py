"""Monte-Carlo evaluation on a tiny setting: JSON structure, per-GP scales (each
GP group's collection and episodes run at its own scale), the GP-bound counting,
the Wilson interval, fault handling (a NaN-diverged environment is reported,
the others continue), and that an interrupted run keeps the finished methods."""

from __future__ import annotations

import json
import math
from dataclasses import replace

import pytest
import torch

from torchcbf.apps import evaluation as ev
from torchcbf.apps.evaluation import batches, study
from torchcbf.apps.evaluation.results import method_result
from torchcbf.errors import ConfigurationError
from torchcbf.experiments import randomisation as rnd
from torchcbf.experiments.config import FrankaScenario
from torchcbf.experiments.episodes import Episodes, EvaluationController
from torchcbf.experiments.franka import true_disturbance
from torchcbf.robots import Panda
from torchcbf.sim import MujocoLoop, SimLog

EPISODES = 8
FAULT = 3
HORIZON = 0.1
GROUPS = 2
# Small GP data (one collection round of 2 rollouts over a 0.3 s reference, 60
# points) and 0.1 s episodes: seconds, not minutes. Round 1 rolls out for the
# reference's `duration`, so that is what bounds the collection's cost.
SCENARIO = replace(
    FrankaScenario(),
    collection_rounds=1,
    collection_envs=2,
    gp_points=60,
    duration=0.3,
)


class RecordingLoop(MujocoLoop):
    """MujocoLoop that records the disturbance scales it is built with."""

    scales: list = []

    def __init__(self, *args, **kwargs):
        super().__init__(*args, **kwargs)
        RecordingLoop.scales.append(self.disturbance_scale.clone())


#: the fixture's run_evaluation settings (the tests that compare against it reuse them)
FIXTURE_SETTINGS = dict(
    episodes=EPISODES,
    horizon=HORIZON,
    gp_seeds=GROUPS,
    scenario=SCENARIO,
    progress=False,
    fault_episodes=[FAULT],
)


@pytest.fixture(scope="module")
def run(tmp_path_factory):
    out = tmp_path_factory.mktemp("evaluate")
    RecordingLoop.scales = []
    with pytest.MonkeyPatch.context() as mp:
        # the GP collections' loops and the methods' loops
        mp.setattr(rnd, "MujocoLoop", RecordingLoop)
        mp.setattr(batches, "MujocoLoop", RecordingLoop)
        result = ev.run_evaluation(out, **FIXTURE_SETTINGS)
    return out, result, list(RecordingLoop.scales)


def test_json_structure(run):
    out, result, _ = run
    on_disk = json.loads((out / "evaluation.json").read_text())
    assert on_disk["status"] == "complete"
    assert (out / "min_h.png").stat().st_size > 5_000
    assert list(on_disk["methods"]) == list(ev.DEFAULT_METHODS)
    assert on_disk["settings"]["episodes"] == EPISODES
    assert on_disk["settings"]["dt"] == pytest.approx(1e-3)
    assert on_disk["settings"]["scale_mode"] == "per-gp"
    assert len(on_disk["gps"]) == GROUPS
    for gp in on_disk["gps"]:
        assert gp["episodes"] == EPISODES // GROUPS and gp["eta_bar"] > 0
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
            "max_gp_error_over_eta",
            "max_gp_error_over_eta_bar",
            "outside_gp_region_fraction",
            "unsafe_with_gp_bound_held",
            "unsafe_with_gp_bound_violated",
            "diverged_episodes",
            "faults",
        ):
            assert key in m, key
        assert m["episodes"] == EPISODES
        per = m["per_episode"]
        for values in per.values():
            assert len(values) == EPISODES
        # The summary recomputed from the per-episode arrays (an aggregation
        # that dropped, double-counted or mixed up episodes would differ).
        r = SCENARIO.obstacle_radius
        assert per["min_h"] == pytest.approx(
            [d * d - r * r for d in per["min_distance"]]
        )
        safe = [
            h >= 0 and not dv
            for h, dv in zip(per["min_h"], per["diverged"], strict=True)
        ]
        assert m["safe_episodes"] == sum(safe)
        assert m["safety_rate"] == pytest.approx(sum(safe) / EPISODES)
        assert m["safety_rate_ci95"] == pytest.approx(
            ev.wilson_interval(sum(safe), EPISODES)
        )
        assert m["worst_min_h"] == pytest.approx(min(per["min_h"]))
        assert m["mean_clearance"] == pytest.approx(
            sum(d - r for d in per["min_distance"]) / EPISODES
        )
        held = [n == 0 for n in per["gp_error_above_eta_bar_states"]]
        unsafe = [h < 0 for h in per["min_h"]]
        assert m["unsafe_with_gp_bound_held"] == sum(
            u and k for u, k in zip(unsafe, held, strict=True)
        )
        assert m["gp_bound_held_episodes"] == sum(held)
        infeasible = per["infeasible_steps"]
        assert m["episodes_with_infeasible_steps"] == sum(n > 0 for n in infeasible)
        # every episode runs HORIZON / dt steps, the faulty one until its fault
        steps = (EPISODES - 1) * round(HORIZON / 1e-3) + round(HORIZON / 2 / 1e-3)
        assert m["infeasible_step_rate"] == pytest.approx(sum(infeasible) / steps)
        checked = sum(per["gp_states_checked"])
        assert checked == m["gp_states_checked"] > 0
        assert m["gp_bound_violation_fraction"] == pytest.approx(
            sum(per["gp_bound_violated_states"]) / checked
        )
        assert m["max_gp_error_over_eta_bar"] == pytest.approx(
            max(per["max_gp_error_over_eta_bar"])
        )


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


def test_each_gp_group_has_its_own_scale(run):
    """Group g's collection and its episodes run at c_g; the GP was trained on
    data at that scale only (one cached collection per group, keyed on it)."""
    out, result, loop_scales = run
    c = rnd.gp_scales(GROUPS, ev.Randomisation())
    assert c.tolist() == pytest.approx([0.1, 0.3])
    assert [gp["disturbance_scale"] for gp in result["gps"]] == pytest.approx(c)
    assert [gp["seed"] for gp in result["gps"]] == [0, 1]
    # The collection: round 1 of both groups in one batch, each at its scale.
    n1 = SCENARIO.collection_envs
    assert torch.equal(loop_scales[0], c.repeat_interleave(n1))
    group = torch.arange(EPISODES) * GROUPS // EPISODES
    # Then one loop per method, every episode at its group's scale.
    assert len(loop_scales) == 1 + len(ev.DEFAULT_METHODS)
    for scales in loop_scales[1:]:
        assert torch.equal(scales, c[group])
    for m in result["methods"].values():
        per = m["per_episode"]
        assert per["gp_group"] == group.tolist()
        assert per["disturbance_scale"] == per["gp_training_scale"] == c[group].tolist()
    caches = sorted(out.glob("gp_transitions_*.pt"))
    assert len(caches) == GROUPS
    keys = [json.loads(torch.load(p, weights_only=True)["key"]) for p in caches]
    assert sorted(k["scenario"]["disturbance_scale"] for k in keys) == pytest.approx(c)


def test_independent_scale_mode_is_the_stress_test():
    per_gp = rnd.draw_episodes(400, 4, SCENARIO, ev.Randomisation(), seed=3)
    stress = rnd.draw_episodes(
        400, 4, SCENARIO, ev.Randomisation(scale_mode="independent"), seed=3
    )
    c = rnd.gp_scales(4, ev.Randomisation())
    assert torch.equal(per_gp.scale, c[per_gp.group])
    assert torch.equal(stress.gp_scale, per_gp.scale)
    # Same obstacles and starts (common random numbers), scales drawn freely.
    assert torch.equal(stress.center, per_gp.center)
    assert torch.equal(stress.q0, per_gp.q0)
    assert ((stress.scale >= 0.1) & (stress.scale <= 0.3)).all()
    assert (stress.scale != stress.gp_scale).all()
    assert rnd.gp_scales(1, ev.Randomisation()).tolist() == pytest.approx([0.2])
    with pytest.raises(ConfigurationError, match="scale_mode"):
        ev.Randomisation(scale_mode="jitter")


class FixedErrorGP:
    """μ = δ + 0.5 e_1 (error 0.5 everywhere); η(x) = 0.4 where q_1 < 0, else 0.6."""

    def __init__(self, panda, scale):
        self.panda, self.scale = panda, scale

    def mean(self, x):
        mu = true_disturbance(self.panda, x, self.scale).clone()
        mu[..., 0] += 0.5
        return mu

    def error_bound(self, x):
        return torch.where(x[..., 0] < 0, 0.4, 0.6).to(x.dtype)


def test_gp_bound_counting_by_hand():
    """Episode 0 (η = 0.4 < 0.5): the pointwise bound fails at every checked
    state, η̄ = 0.55 holds. Episode 1 (η = 0.6): the bound holds, but it is
    outside the region (η > η̄)."""
    panda = Panda()
    T, stride = 3 * ev.GP_CHECK_STRIDE, ev.GP_CHECK_STRIDE
    f64 = torch.float64
    q = torch.tensor(SCENARIO.q0, dtype=f64).repeat(T, 2, 1)
    q[:, 0, 0], q[:, 1, 0] = -0.1, 0.1
    qd = 0.1 * torch.ones(T, 2, 7, dtype=f64)
    eps = Episodes(
        center=torch.zeros(2, 3, dtype=f64),
        scale=torch.tensor([0.2, 0.2], dtype=f64),
        q0=q[0],
        group=torch.zeros(2, dtype=torch.int64),
        gp_scale=torch.tensor([0.2, 0.2], dtype=f64),
    )
    log = SimLog(
        t=torch.arange(T, dtype=f64) * 1e-3,
        q=q,
        qd=qd,
        u_cmd=torch.zeros(T, 2, 7, dtype=f64),
        u_applied=torch.zeros(T, 2, 7, dtype=f64),
        clipped=torch.zeros(T, 2, 7, dtype=torch.bool),
        ee=torch.ones(T, 2, 3, dtype=f64),
        diverged=torch.zeros(2, dtype=torch.bool),
        diverged_step=torch.full((2,), -1),
        final_q=q[-1],
        final_qd=qd[-1],
        dt=1e-3,
        disturbance_scale=eps.scale,
        extras={
            "feasible": torch.ones(T, 2, dtype=f64),
            "h_star": torch.zeros(T, 2, dtype=f64),
            "solver_flags": torch.zeros(T, 2, dtype=f64),
        },
    )

    class Ctrl:
        fault = torch.zeros(2, dtype=torch.int64)
        filter_seconds, step = 0.0, T

    gps = [(FixedErrorGP(panda, 0.2), 0.55)]
    spec = ev.EVALUATION_METHODS["gp-rhocbf"]
    m = method_result(spec, SCENARIO, panda, log, Ctrl(), eps, gps, 0.0)
    per = m["per_episode"]
    k = T // stride
    assert per["gp_states_checked"] == [k, k]
    assert per["gp_bound_violated_states"] == [k, 0]
    assert per["gp_error_above_eta_bar_states"] == [0, 0]
    assert per["outside_gp_region_states"] == [0, k]
    assert per["max_gp_error_over_eta"] == pytest.approx([0.5 / 0.4, 0.5 / 0.6])
    assert per["max_gp_error_over_eta_bar"] == pytest.approx([0.5 / 0.55] * 2)
    assert m["gp_bound_violation_fraction"] == pytest.approx(0.5)
    assert m["gp_error_above_eta_bar_fraction"] == 0.0
    assert m["outside_gp_region_fraction"] == pytest.approx(0.5)
    assert m["episodes_gp_bound_violated"] == 1 and m["gp_bound_held_episodes"] == 2


def test_collection_explores_randomised_obstacles(monkeypatch):
    """Exploration rounds run every exploration method over obstacle / q(0)
    draws (variation 0 the scenario's), each group at its own scale and GP."""
    seen = []

    class Recording(EvaluationController):
        def __init__(self, panda, scenario, spec, gps, episodes, **kw):
            seen.append((list(spec), [e for _, e in gps], episodes))
            super().__init__(panda, scenario, spec, gps, episodes, **kw)

    monkeypatch.setattr(rnd, "EvaluationController", Recording)
    sc = replace(SCENARIO, collection_rounds=2, duration=0.05)
    configs = [rnd.group_config(sc, c, s) for c, s in ((0.1, 0), (0.3, 1))]
    data = rnd.collect_group_transitions(
        configs,
        Panda(),
        ev.Randomisation(),
        horizon=0.02,
        variations=3,
        progress=False,
    )
    ((specs, eta_bars, eps),) = seen
    n_m = len(sc.exploration_methods)
    assert specs == list(sc.exploration_methods) and len(eta_bars) == 2
    assert len(eps) == 2 * n_m * 3
    assert eps.scale.tolist() == [0.1] * (n_m * 3) + [0.3] * (n_m * 3)
    assert eps.method.tolist() == [j for j in range(n_m) for _ in range(3)] * 2
    c0 = torch.tensor(sc.obstacle_center, dtype=torch.float64)
    assert torch.equal(eps.center[0], c0)  # variation 0: the scenario
    assert (eps.center[1] - c0).abs().max() > 1e-4  # the others: drawn
    assert not torch.equal(eps.center[:3], eps.center[3 * n_m : 3 * n_m + 3])
    # Round 1 (2 envs x 50 steps) plus exploration (5 x 3 envs x 20 steps).
    for x, u, x_next, dt in data:
        assert x.shape[0] == 2 * 50 + n_m * 3 * 20 and dt == pytest.approx(1e-3)
        assert u.shape == (x.shape[0], 7) and x_next.shape == x.shape


def test_nan_env_reported_others_continue(run):
    _, result, _ = run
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
    episodes = rnd.draw_episodes(4, 2, SCENARIO, ev.Randomisation(), seed=0)
    spec = ev.EVALUATION_METHODS["gp-p-hocbf-lam0"]
    ctrl = EvaluationController(panda, SCENARIO, spec, [(gp, 2.0), (gp, 3.0)], episodes)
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
    out, _, _ = run  # same directory: the GP transitions come from its cache
    calls = {"n": 0}
    original = MujocoLoop.run

    def interrupt_second(self, *args, **kwargs):
        calls["n"] += 1
        if calls["n"] == 2:
            raise KeyboardInterrupt
        return original(self, *args, **kwargs)

    monkeypatch.setattr(MujocoLoop, "run", interrupt_second)
    with pytest.raises(KeyboardInterrupt):
        ev.run_evaluation(
            out,
            episodes=4,
            horizon=0.05,
            gp_seeds=GROUPS,
            scenario=SCENARIO,
            methods="hocbf,gp-rhocbf",
            progress=False,
        )
    on_disk = json.loads((out / "evaluation.json").read_text())
    assert on_disk["status"] == "interrupted"
    assert list(on_disk["methods"]) == ["hocbf"]
    assert on_disk["timings"]["gp_transitions_cached"] is True


def test_rollout_stepper_gives_the_same_evaluation(run):
    """The evaluation with the rollout stepper equals the fixture's (the loop
    stepper at 8 environments) to 1e-10, the injected fault included."""
    out, result, _ = run
    again = ev.run_evaluation(
        out, methods="gp-rhocbf", stepper="rollout", **FIXTURE_SETTINGS
    )
    assert result["settings"]["stepper"] == "loop"
    assert again["settings"]["stepper"] == "rollout"
    assert again["timings"]["gp_transitions_cached"] is True
    a, b = result["methods"]["gp-rhocbf"], again["methods"]["gp-rhocbf"]
    assert b["faults"] == a["faults"]
    for key in ("min_h", "min_distance", "max_gp_error_over_eta"):
        assert b["per_episode"][key] == pytest.approx(a["per_episode"][key], abs=1e-10)


# Two runs that each spawn two processes importing torch (most of its cost).
@pytest.mark.slow
def test_worker_processes_give_the_same_evaluation(run, tmp_path, monkeypatch):
    """Methods run in two spawned worker processes: every per-episode number
    equals the in-process run's exactly, in the methods' order; a Ctrl-C in
    the parent after the first method terminates the workers and keeps it."""
    import multiprocessing

    out, result, _ = run  # same directory: the GP transitions come from its cache
    kwargs = dict(methods="hocbf,gp-rhocbf", **FIXTURE_SETTINGS)
    again = ev.run_evaluation(out, workers=2, **kwargs)
    assert again["settings"]["workers"] == 2
    assert list(again["methods"]) == ["hocbf", "gp-rhocbf"]
    for label in again["methods"]:
        a, b = result["methods"][label], again["methods"][label]
        assert b["per_episode"] == a["per_episode"], label
        assert b["faults"] == a["faults"]
        assert b["safety_rate"] == a["safety_rate"]

    writes = {"n": 0}
    original = study.write_json

    def interrupt_after_first_method(path, res):
        original(path, res)
        if res["status"] == "running" and len(res["methods"]) == 1:
            writes["n"] += 1
            if writes["n"] == 1:
                raise KeyboardInterrupt

    monkeypatch.setattr(study, "write_json", interrupt_after_first_method)
    with pytest.raises(KeyboardInterrupt):
        ev.run_evaluation(out, workers=2, **kwargs)
    on_disk = json.loads((out / "evaluation.json").read_text())
    assert on_disk["status"] == "interrupted"
    assert len(on_disk["methods"]) == 1
    assert not multiprocessing.active_children()
