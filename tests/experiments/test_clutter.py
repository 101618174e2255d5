"""The cluttered Panda scene: rows, per-episode obstacles, the MuJoCo
geometric check, bad input through the entry points, a tiny run."""

from __future__ import annotations

import dataclasses
import json

import mujoco
import numpy as np
import pytest
import torch

from torchcbf.barriers import CellBarrier
from torchcbf.errors import ConfigurationError, NonFiniteError, ShapeError
from torchcbf.experiments.clutter import (
    BASE_BALL,
    ClutterEpisodes,
    ClutterRandomisation,
    ClutterScenario,
    arm_sphere_positions,
    check_scene,
    clutter_panda,
    clutter_reference,
    draw_clutter,
    link_clearance,
    scene_cell,
    set_episode_obstacles,
)

F64 = torch.float64


@pytest.fixture(scope="module")
def panda():
    return clutter_panda()


@pytest.fixture(scope="module")
def scene():
    return ClutterScenario()


def _states(scene, n: int, seed: int) -> torch.Tensor:
    """States along the reference, perturbed."""
    g = torch.Generator().manual_seed(seed)
    t = torch.rand(n, generator=g, dtype=F64) * scene.duration
    q, qd, _ = clutter_reference(scene)(t)
    q = q + 0.05 * torch.randn(n, 7, generator=g, dtype=F64)
    return torch.cat([q, qd], -1)


def test_rows_and_points(panda, scene):
    cell = scene_cell(scene, panda)
    assert panda.point_names == (
        "link3", "link4", "link5", "link6", "link7", "hand", "fingers",
    )  # fmt: skip
    assert cell.num_rows == scene.num_rows == 7 * (6 + 1) + 14 == 63
    assert cell.row_names[0] == "link3|sphere0"
    assert cell.row_names[42] == "link3|table"
    assert cell.row_names[49:] == tuple(
        f"q{i}_{s}" for i in range(7) for s in ("max", "min")
    )


def test_goal_pose_is_over_the_table(panda, scene):
    """q_goal puts the fingers' sphere centre at (0.45, 0.35, 0.0) with the
    hand above it (pointing down); the fingers' sphere covers both finger
    capsules' centre spheres (MuJoCo geoms)."""
    q = torch.tensor(scene.q_goal, dtype=F64)
    p = panda.point_positions(q)
    assert torch.allclose(p[6], torch.tensor([0.45, 0.35, 0.0], dtype=F64), atol=2e-3)
    assert torch.allclose(p[5, :2], p[6, :2], atol=2e-3)
    centres, rho = arm_sphere_positions(panda.model, q)
    for g in (8, 9):  # the finger geoms
        reach = float((centres[g] - p[6]).norm()) + float(rho[g])
        assert reach <= float(panda.point_radii[6]) + 1e-4


def test_episode_obstacles_equal_one_cell_per_episode(panda, scene, assert_close):
    """Per-episode obstacles (E, M, 3): each element's rows equal a cell built
    with that episode's obstacles alone."""
    eps = draw_clutter(4, scene, panda, seed=3)
    batched = scene_cell(scene, panda, eps.centers, eps.radii)
    x = _states(scene, 4, seed=1)
    h = batched(x)
    terms = panda.second_order_terms(x)
    hb, dhb, dhdb = batched.analytic_terms(terms, x[:, :7], x[:, 7:])
    for e in range(4):
        one = scene_cell(scene, panda, eps.centers[e], eps.radii[e])
        assert_close(h[e], one(x[e]), 1e-14)
        h1, dh1, dhd1 = one.analytic_terms(terms, x[:, :7], x[:, 7:])
        assert_close(dhb[e], dh1[e], 1e-13)
        assert_close(dhdb[e], dhd1[e], 1e-13)


def test_mujoco_clearance_against_an_independent_computation(panda, scene):
    """link_clearance (MuJoCo's geom_xpos) against the formula written out
    from MuJoCo's data per state, and against torchcbf's kinematics for the
    guarded spheres (the barrier rows' h > 0 where the clearance says > 0)."""
    eps = draw_clutter(2, scene, panda, seed=5)
    x = _states(scene, 6, seed=2).reshape(3, 2, 14)
    obst, table = link_clearance(
        panda.model, x[..., :7], eps.centers, eps.radii, scene.table_height
    )
    model = panda.model
    data = mujoco.MjData(model)
    ids = [1, 2, 3, 4, 5, 6, 7, 8, 9, 10]  # links 1-7, hand, fingers
    for t in range(3):
        for e in range(2):
            data.qpos[:] = x[t, e, :7].numpy()
            mujoco.mj_kinematics(model, data)
            best, low = np.inf, np.inf
            for g in ids:
                p, r = data.geom_xpos[g], model.geom_size[g, 0]
                for c, rc in zip(
                    eps.centers[e].numpy(), eps.radii[e].numpy(), strict=True
                ):
                    best = min(best, np.linalg.norm(p - c) - rc - r)
                low = min(low, p[2] - r)
            assert abs(float(obst[t, e]) - best) < 1e-12
            assert abs(float(table[t, e]) - low) < 1e-12
    # guarded capsules: torchcbf's point positions equal MuJoCo's geom centres
    centres, _ = arm_sphere_positions(model, x[0, :, :7])
    pts = panda.point_positions(x[0, :, :7])
    assert torch.allclose(pts[:, :6], centres[:, 2:8], atol=1e-12)


def test_inside_is_detected_geometrically(panda, scene):
    """An obstacle around the hand at q0: clearance < 0 there, by the radius."""
    q0 = torch.tensor(scene.q0, dtype=F64)
    centres, rho = arm_sphere_positions(panda.model, q0)
    c = centres[7].reshape(1, 1, 3)
    obst, _ = link_clearance(
        panda.model, q0.reshape(1, 1, 7), c, torch.full((1, 1), 0.05, dtype=F64), 0.0
    )
    assert float(obst) == pytest.approx(-0.05 - float(rho[7]), abs=1e-12)


def test_obstacle_holding_a_link_at_the_start_is_refused(panda, scene, tmp_path):
    """Through the scenario entry points: check_scene, the reproduction and
    the episode run refuse it, naming the row."""
    from torchcbf.experiments.clutter_reproduce import run_clutter_reproduction

    hand = panda.point_positions(torch.tensor(scene.q0, dtype=F64))[5]
    obstacles = (*scene.obstacles[:5], (tuple(hand.tolist()), 0.03))
    bad = dataclasses.replace(scene, obstacles=obstacles)
    with pytest.raises(ConfigurationError, match=r"hand\|sphere5"):
        run_clutter_reproduction(bad, tmp_path / "out", progress=False)
    assert not (tmp_path / "out").exists()  # refused before anything ran
    eps = draw_clutter(3, scene, panda, seed=0)
    eps.centers[1, 2] = hand
    with pytest.raises(ConfigurationError, match=r"at 1 state\(s\).*sphere2"):
        check_scene(scene, panda, eps)


def test_obstacle_in_the_base_ball_is_refused(panda, scene):
    c = torch.tensor(BASE_BALL[0], dtype=F64) + torch.tensor([0.0, -0.2, 0.0])
    eps = draw_clutter(2, scene, panda, seed=0)
    eps.centers[1, 4] = c
    eps.radii[1, 4] = 0.06
    with pytest.raises(ConfigurationError, match="obstacle 4 of episode 1.*links 1-2"):
        check_scene(scene, panda, eps)


def test_nan_and_bad_obstacles_are_refused(panda, scene):
    nan = (((0.4, float("nan"), 0.3), 0.05),)
    with pytest.raises(NonFiniteError, match=r"`obstacles\[0\]`"):
        ClutterScenario(obstacles=nan)
    with pytest.raises(ConfigurationError, match=r"`obstacles\[1\]` radius > 0"):
        ClutterScenario(obstacles=(((0.4, 0.1, 0.3), 0.05), ((0.4, 0.1, 0.3), 0.0)))
    with pytest.raises(ConfigurationError, match="1 to 6 `obstacles`"):
        ClutterScenario(obstacles=scene.obstacles + scene.obstacles[:1])
    with pytest.raises(ShapeError, match=r"`obstacles\[0\]`"):
        ClutterScenario(obstacles=(((0.4, 0.1), 0.05),))
    # per-episode obstacles: NaN refused by name (CellBarrier's check), shapes
    cell = scene_cell(scene, panda)
    eps = draw_clutter(2, scene, panda, seed=1)
    centers = eps.centers.clone()
    centers[0, 3, 1] = float("nan")
    with pytest.raises(NonFiniteError, match="centers"):
        set_episode_obstacles(cell, centers, eps.radii)
    with pytest.raises(NonFiniteError, match=r"spheres\['sphere3'\] center"):
        check_scene(scene, panda, ClutterEpisodes(centers, eps.radii))  # CellBarrier
    centers = eps.centers.clone()
    centers[1, 2, 0] = float("inf")  # not the first episode: the batch check
    with pytest.raises(NonFiniteError, match="`centers`"):
        check_scene(scene, panda, ClutterEpisodes(centers, eps.radii))
    with pytest.raises(ShapeError, match=r"\(E, 6, 3\)"):
        set_episode_obstacles(cell, eps.centers[:, :4], eps.radii[:, :4])
    with pytest.raises(ConfigurationError, match="radius"):
        set_episode_obstacles(cell, eps.centers, -eps.radii)
    with pytest.raises(NonFiniteError, match=r"spheres\['a'\] center"):
        CellBarrier(panda, spheres={"a": ([0.4, float("nan"), 0.3], 0.1)})
    with pytest.raises(ConfigurationError, match="`methods`"):
        ClutterScenario(methods=("hocbf", "mpc"))
    with pytest.raises(ConfigurationError, match="radius_range"):
        ClutterRandomisation(radius_range=(0.0, 0.1))


def test_draws_are_seeded_and_admissible(panda, scene):
    a = draw_clutter(20, scene, panda, seed=7)
    b = draw_clutter(20, scene, panda, seed=7)
    c = draw_clutter(20, scene, panda, seed=8)
    assert torch.equal(a.centers, b.centers) and torch.equal(a.radii, b.radii)
    assert not torch.equal(a.centers, c.centers)
    lo, hi = scene.randomisation.radius_range
    assert bool(((a.radii >= lo) & (a.radii <= hi)).all())
    assert bool((a.centers[..., 2] - a.radii >= scene.randomisation.table_gap).all())
    check_scene(scene, panda, a)  # every draw clears the start and the base
    # the first episodes do not depend on how many are drawn
    assert torch.equal(draw_clutter(5, scene, panda, seed=7).centers, a.centers[:5])
    tight = dataclasses.replace(
        scene,
        randomisation=ClutterRandomisation(start_clearance=5.0, max_tries=3),
    )
    with pytest.raises(ConfigurationError, match="no admissible draw"):
        draw_clutter(1, tight, panda, seed=0)


class _ZeroGP:
    """A GP stand-in: zero mean, constant bound (a tiny run, no data)."""

    rkhs_bound = torch.ones(7, dtype=F64)

    def mean(self, x):
        return torch.zeros(*x.shape[:-1], 7, dtype=x.dtype)

    def error_bound(self, x):
        return torch.full(x.shape[:-1], 50.0, dtype=x.dtype)


def test_tiny_run_measures_and_json_keys(panda, scene, tmp_path):
    """Two episodes, a few steps: the measures' keys and shapes, and the
    evaluation summary's JSON keys."""
    from torchcbf.apps.evaluation.clutter import clutter_summary
    from torchcbf.experiments.clutter_run import (
        ClutterGP,
        episode_measures,
        run_clutter_episodes,
    )
    from torchcbf.experiments.evaluation_methods import EVALUATION_METHODS

    short = dataclasses.replace(scene, horizon=5 * scene.dt)
    eps = draw_clutter(2, short, panda, seed=4)
    gp = ClutterGP(_ZeroGP(), 0.5, 0, 0, 0)
    spec = EVALUATION_METHODS["gp-p-hocbf-lam0"]
    log, ctrl = run_clutter_episodes(
        short, panda, spec, gp.gp, gp.eta_bar, eps, progress=False
    )
    assert log.n_steps == 5 and log.n_envs == 2
    m = episode_measures(short, panda, log, ctrl, eps, gp)
    assert m["clearance"].shape == (5, 2)
    assert m["inside_steps"].tolist() == [0, 0]
    assert m["gp_states_checked"].tolist() == [1, 1]
    m.pop("clearance")
    summary = clutter_summary(m)
    for key in (
        "episodes", "safe_episodes", "episodes_link_inside", "link_inside_steps",
        "row_violation_steps", "infeasible_steps", "episodes_infeasible",
        "gp_bound_violations", "gp_states_checked", "closest_distance_min",
        "tracking_rmse_mean",
    ):  # fmt: skip
        assert key in summary
    assert summary["episodes"] == 2
    json.dumps(summary)  # plain numbers


def test_cli_scene_option(tmp_path, capsys):
    """--scene clutter refuses the paper scene's options by name; the paper
    scene stays the default."""
    from torchcbf.cli import build_parser, main

    args = build_parser().parse_args(["evaluate", "--out", str(tmp_path)])
    assert args.scene == "paper" and args.horizon is None
    rc = main(
        ["evaluate", "--scene", "clutter", "--out", str(tmp_path), "--gp-seeds", "2"]
    )
    assert (
        rc == 2 and "--gp-seeds apply to --scene paper only" in capsys.readouterr().err
    )
    rc = main(["reproduce", "--scene", "clutter", "--out", str(tmp_path), "--quick"])
    assert rc == 2 and "--quick apply to --scene paper only" in capsys.readouterr().err


@pytest.mark.slow
def test_small_reproduction_and_evaluation_write_their_files(tmp_path):
    """The whole pipeline on a small GP and a short horizon: clutter.json with
    every method, the figures; evaluation.json with per-method counts."""
    from torchcbf.apps.evaluation.clutter import run_clutter_evaluation
    from torchcbf.experiments.clutter_reproduce import run_clutter_reproduction

    small = ClutterScenario(collection_envs=2, gp_points=60, horizon=0.2)
    result = run_clutter_reproduction(small, tmp_path, progress=False)
    assert set(result["methods"]) == set(small.methods)
    for name in ("clutter.json", "closest_distance.png", "arm_clutter.png"):
        assert (tmp_path / name).stat().st_size > 0
    on_disk = json.loads((tmp_path / "clutter.json").read_text())
    assert on_disk["num_rows"] == 63
    assert on_disk["methods"]["nominal"]["filter_ms_per_step"] == 0.0
    ev = run_clutter_evaluation(
        tmp_path, small, episodes=5, chunk=3, methods=["gp-p-hocbf-lam0"],
        progress=False,
    )  # fmt: skip
    m = ev["methods"]["gp-p-hocbf-lam0"]
    assert m["episodes"] == 5 and m["gp_states_checked"] == 5 * 10
    assert (tmp_path / "closest_distance_hist.png").stat().st_size > 0


def test_clutter_names_the_methods_it_takes():
    from torchcbf.experiments.clutter import ClutterScenario

    with pytest.raises(
        ConfigurationError, match=r"from nominal.*\(gp-p-hocbf-tuned is"
    ):
        ClutterScenario(methods=("gp-p-hocbf-tuned",))
