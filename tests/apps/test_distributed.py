"""The evaluation's batches, the Ray backend and the sweep.

Default run (no Ray cluster): a method cut into batches covers each episode
exactly once, and the worker-side code (the Ray tasks' bodies, their results
written to disk and read back as a resumed run reads them) reproduces the
local run's numbers exactly. On a Ray cluster of 2 CPUs (started as
``ray.init(num_cpus=2)``), in the default run: a worker killed mid-run has
its batch retried, every episode is counted once, and the run equals the
local one. Slow: a Ray evaluation equals the local one per episode exactly
(one batch per method, and chunked, the collections and fits as Ray tasks);
a resumed run submits only the missing batches; a small sweep on Ray equals
the local sweep.
"""

from __future__ import annotations

import json
from dataclasses import replace

import pytest
import torch

from torchcbf.apps import evaluation as ev
from torchcbf.apps.distributed import tasks
from torchcbf.apps.distributed.store import BatchStore
from torchcbf.apps.evaluation.batches import merge_batches, plan_batches
from torchcbf.apps.evaluation.workers import evaluate_method
from torchcbf.apps.sweep import Cell, parse_grid, run_sweep
from torchcbf.errors import ConfigurationError
from torchcbf.experiments import randomisation as rnd
from torchcbf.experiments.config import FrankaScenario
from torchcbf.experiments.reproduce import torch_threads
from torchcbf.robots import Panda

EPISODES = 8
FAULT = 3
GROUPS = 2
# As tests/apps/test_evaluate.py: one collection round of 2 short rollouts, 60
# GP points: seconds, not minutes.
SCENARIO = replace(
    FrankaScenario(),
    collection_rounds=1,
    collection_envs=2,
    gp_points=60,
    duration=0.3,
)
SETTINGS = dict(
    episodes=EPISODES,
    horizon=0.06,
    gp_seeds=GROUPS,
    scenario=SCENARIO,
    progress=False,
    fault_episodes=[FAULT],
    methods="hocbf,gp-p-hocbf-bounded",
)


def _per_episode(result: dict) -> dict:
    return {k: m["per_episode"] for k, m in result["methods"].items()}


def _summaries(result: dict) -> dict:
    """Every method's numbers but its timings."""
    skip = ("seconds", "filter_ms_per_step")
    return {
        k: {f: v for f, v in m.items() if f not in skip}
        for k, m in result["methods"].items()
    }


# ----------------------------------------------------------------- no cluster
def test_batches_cover_each_episode_once():
    group = torch.tensor([0, 0, 0, 0, 0, 1, 1, 1])
    batches = plan_batches(2, group, 2)
    # per method: group 0 in 3 chunks (2, 2, 1), group 1 in 2 (2, 1)
    assert [(b.key, b.start, b.stop) for b in batches if b.method == 1] == [
        ((1, 0, 0), 0, 2),
        ((1, 0, 1), 2, 4),
        ((1, 0, 2), 4, 5),
        ((1, 1, 0), 5, 7),
        ((1, 1, 1), 7, 8),
    ]
    assert len({b.key for b in batches}) == len(batches) == 10
    assert plan_batches(1, group, 100)[0].stop == 5  # never across groups
    with pytest.raises(ConfigurationError, match="chunk"):
        plan_batches(1, group, 0)
    with pytest.raises(ConfigurationError, match="contiguous"):
        plan_batches(1, torch.tensor([0, 1, 0]), 1)

    spec = ev.EVALUATION_METHODS["hocbf"]

    def part(a, b):
        return {"start": a, "stop": b, "measures": {"min_h": [0.0] * (b - a)}}

    with pytest.raises(ConfigurationError, match="expected 0..7"):  # one lost
        merge_batches(spec, SCENARIO, [part(0, 5)], 8)
    with pytest.raises(ConfigurationError, match="episode 5 expected"):  # twice
        merge_batches(spec, SCENARIO, [part(0, 5), part(3, 8)], 8)


@pytest.fixture(scope="module")
def gps(tmp_path_factory):
    """The tiny evaluation's GP groups (their collection cached in the
    returned directory, which the slow tests reuse)."""
    cache = tmp_path_factory.mktemp("gp_cache")
    r = rnd.Randomisation()
    with torch_threads(1):
        models = rnd.fit_gps(
            SCENARIO,
            Panda(),
            rnd.gp_scales(GROUPS, r),
            0,
            r,
            horizon=SETTINGS["horizon"],
            variations=rnd.COLLECTION_VARIATIONS,
            stepper="auto",
            progress=False,
            cache_dir=cache,
        )
    return cache, [(m.gp, m.eta_bar) for m in models]


def test_worker_tasks_reproduce_the_local_method(gps, tmp_path):
    """The Ray tasks' bodies, their batch results written by a BatchStore and
    read back (as a resumed run reads them) and merged: the same summary and
    per-episode numbers as the local run's method, exactly."""
    _, models = gps
    r = rnd.Randomisation()
    eps = rnd.draw_episodes(EPISODES, GROUPS, SCENARIO, r, seed=0)
    shared = (SCENARIO, models, eps, [FAULT], SETTINGS["horizon"], "auto")
    spec = ev.EVALUATION_METHODS["gp-p-hocbf-bounded"]
    with torch_threads(1):
        local, dt, stepper = evaluate_method(
            Panda(), spec, shared, progress=False, chunk=3
        )
        batches = plan_batches(1, eps.group, 3)
        store = BatchStore(tmp_path, fingerprint="f")
        for b in batches:
            store.put(b, tasks.batch_task(spec, shared, b, 0, None))
    resumed = BatchStore(tmp_path, fingerprint="f").load()
    assert sorted(resumed) == sorted(b.key for b in batches)
    merged, dt2, stepper2 = merge_batches(
        spec, SCENARIO, list(resumed.values()), EPISODES
    )
    assert (dt2, stepper2) == (dt, stepper)
    drop = ("seconds", "filter_ms_per_step")
    assert {k: v for k, v in merged.items() if k not in drop} == {
        k: v for k, v in local.items() if k not in drop
    }
    assert merged["faults"] == [
        {"episode": FAULT, "step": 30, "reason": "non-finite state"}
    ]
    assert len(merged["per_episode"]["min_h"]) == EPISODES


def test_grid_syntax_and_cells():
    grid = parse_grid("lam=0,50;eps_min=0.05,0.1;torque_scale=0.5;shrink_order=none,1")
    assert grid == {
        "lam": [0.0, 50.0],
        "eps_min": [0.05, 0.1],
        "torque_scale": [0.5],
        "shrink_order": [None, 1],
    }
    cells = Cell.all(grid)
    assert len(cells) == 8 and cells[0].values == {
        "lam": 0.0,
        "eps_min": 0.05,
        "torque_scale": 0.5,
        "shrink_order": None,
    }
    specs = [ev.EVALUATION_METHODS[m] for m in ("hocbf", "gp-p-hocbf-bounded")]
    s, sc, r = cells[-1].apply(specs, SCENARIO, ev.Randomisation())
    assert s[0] == specs[0]  # not a gp-p-hocbf method: unchanged
    assert (s[1].lam, s[1].eps_min, s[1].shrink_order) == (50.0, 0.1, 1)
    assert s[1].epsilon == "bounded-exp" and sc.torque_scale == 0.5
    for bad, match in (
        ("lam", "expected name=v1"),
        ("lam=a", "not a float"),
        ("lam=1;lam=2", "twice"),
        ("seed=1", "cannot be swept.*--seed"),
        ("disturbance_scale=0.1,0.3", "cannot be swept.*would be the same"),
        ("horizon=1,2", "cannot be swept.*--horizon"),
    ):
        with pytest.raises(ConfigurationError, match=match):
            parse_grid(bad)
    with pytest.raises(ConfigurationError, match="gp-p-hocbf method"):
        Cell({"lam": 1.0}).apply(specs[:1], SCENARIO, ev.Randomisation())


def test_command_line_checks_before_running(tmp_path, capsys):
    """A bad grid or a Ray-only flag without --ray: exit 2 before any work
    (no directory of results, no cluster)."""
    from torchcbf.cli import build_parser, main

    out = tmp_path / "out"
    assert main(["sweep", "--out", str(out), "--grid", "lamda=1"]) == 2
    assert "unknown name 'lamda'" in capsys.readouterr().err
    assert main(["evaluate", "--out", str(out), "--resume"]) == 2
    assert "need --ray" in capsys.readouterr().err
    assert not list(out.iterdir())
    args = build_parser().parse_args(
        ["evaluate", "--out", str(out), "--ray", "local", "--chunk", "125"]
    )
    assert (args.ray, args.chunk, args.resume) == ("local", 125, False)
    args = build_parser().parse_args(
        ["sweep", "--out", str(out), "--grid", "lam=0,50", "--episodes", "10"]
    )
    assert (args.grid, args.episodes, args.ray, args.chunk) == (
        "lam=0,50",
        10,
        None,
        None,
    )


def test_no_cluster_at_the_address_is_a_configuration_error():
    ray = pytest.importorskip("ray")
    from torchcbf.apps.distributed.cluster import cluster

    if ray.is_initialized():
        pytest.skip("this process already holds a Ray connection")
    with pytest.raises(ConfigurationError, match="cannot connect to the Ray cluster"):
        with cluster("auto"):
            pass
    assert not ray.is_initialized()


# -------------------------------------------------------------- Ray cluster
@pytest.fixture(scope="module")
def ray_cluster():
    ray = pytest.importorskip("ray")
    ray.init(num_cpus=2, include_dashboard=False)
    yield ray
    ray.shutdown()


@pytest.fixture(scope="module")
def local_runs(gps, tmp_path_factory):
    """The local evaluation, one batch per method and chunked (chunk 3)."""
    cache, _ = gps
    out = {}
    with torch_threads(1):  # as the CLI, and as every Ray task
        for chunk in (None, 3):
            d = tmp_path_factory.mktemp(f"local_{chunk}")
            out[chunk] = ev.run_evaluation(d, cache_dir=cache, chunk=chunk, **SETTINGS)
    return out


@pytest.mark.slow
def test_ray_evaluation_equals_the_local_run(ray_cluster, local_runs, tmp_path):
    from torchcbf.apps.distributed import run_ray_evaluation

    # a fresh directory: the collection and the fits run as Ray tasks
    fresh = run_ray_evaluation(tmp_path / "fresh", **SETTINGS)
    assert fresh["timings"]["gp_transitions_cached"] is False
    assert len(list((tmp_path / "fresh").glob("gp_transitions_*.pt"))) == GROUPS
    assert _summaries(fresh) == _summaries(local_runs[None])
    assert fresh["gps"] == [
        {**g, "transitions_cached": False} for g in local_runs[None]["gps"]
    ]
    on_disk = json.loads((tmp_path / "fresh" / "evaluation.json").read_text())
    assert on_disk["status"] == "complete"
    assert _per_episode(on_disk) == _per_episode(local_runs[None])
    assert (tmp_path / "fresh" / "min_h.png").stat().st_size > 5_000
    # chunked: (method, group, chunk) tasks, from the cached collections
    chunked = run_ray_evaluation(
        tmp_path / "chunked", cache_dir=tmp_path / "fresh", chunk=3, **SETTINGS
    )
    assert chunked["timings"]["gp_transitions_cached"] is True
    assert chunked["timings"]["ray"]["batches"] == 2 * 4  # 2 methods x (2 + 2)
    assert _summaries(chunked) == _summaries(local_runs[3])
    assert len(list((tmp_path / "chunked" / "batches").glob("*.json"))) == 8


# In the default run (about 10 s with the cluster's start): a Ray evaluation
# on ray.init(num_cpus=2), with a worker killed mid-run, equals the local run.
def test_killed_worker_is_retried_and_nothing_counted_twice(
    ray_cluster, local_runs, gps, tmp_path
):
    from torchcbf.apps.distributed import run_ray_evaluation

    cache, _ = gps
    marker = str(tmp_path / "killed")
    victim = (1, 1, 0)  # method 1, group 1, chunk 0

    def crash_once(panda, spec, shared, batch, threads=None):
        # runs in a Ray worker: the first try of `victim` kills its process
        import os

        from torchcbf.apps.evaluation.batches import run_batch

        if batch.key == victim and not os.path.exists(marker):
            with open(marker, "w") as f:
                f.write(str(os.getpid()))
            os._exit(1)
        return run_batch(panda, spec, shared, batch, threads=threads)

    out = tmp_path / "killed_run"
    result = run_ray_evaluation(
        out, cache_dir=cache, chunk=3, batch_fn=crash_once, max_retries=2, **SETTINGS
    )
    assert (tmp_path / "killed").exists()  # the worker did die
    assert result["status"] == "complete"
    sizes = result["timings"]["ray"]
    assert sizes["batches"] == sizes["batches_run"] == 8  # the dead try: no result
    assert _summaries(result) == _summaries(local_runs[3])
    for m in result["methods"].values():
        assert m["episodes"] == EPISODES
        assert m["per_episode"]["gp_group"] == [0] * 4 + [1] * 4
    # the batch files: one per key, the retried one among them
    names = sorted(p.name for p in (out / "batches").glob("*.json"))
    assert len(names) == 8 and "m1-g1-c0.json" in names


@pytest.mark.slow
def test_resume_skips_finished_batches(ray_cluster, local_runs, gps, tmp_path):
    """An interrupted run's batch files: a resumed run submits only the rest."""
    from torchcbf.apps.distributed import run_ray_evaluation

    cache, _ = gps
    out = tmp_path / "resumed"
    run_ray_evaluation(out, cache_dir=cache, chunk=3, **SETTINGS)
    for p in sorted((out / "batches").glob("m1-*.json"))[:2]:
        p.unlink()  # as if the run had stopped before these
    again = run_ray_evaluation(out, cache_dir=cache, chunk=3, resume=True, **SETTINGS)
    assert again["timings"]["ray"]["batches_run"] == 2
    assert _summaries(again) == _summaries(local_runs[3])


@pytest.mark.slow
def test_ray_sweep_equals_the_local_sweep(ray_cluster, gps, tmp_path):
    """Two filter parameters x two torque scales (two GP collections): every
    cell's per-episode numbers on Ray equal the local sweep's."""
    kwargs = dict(
        methods="hocbf,gp-p-hocbf-bounded",
        episodes=4,
        horizon=0.04,
        gp_seeds=GROUPS,
        scenario=SCENARIO,
        chunk=2,
        progress=False,
    )
    grid = "lam=0,50;torque_scale=1,0.5"
    with torch_threads(1):
        local = run_sweep(tmp_path / "local", grid, workers=1, **kwargs)
    on_ray = run_sweep(tmp_path / "ray", grid, ray=None, **kwargs)
    assert local["settings"]["backend"] == "local"
    assert on_ray["settings"]["backend"] == "ray"
    assert len(local["rows"]) == len(on_ray["rows"]) == 4 * 2
    assert on_ray["rows"] == local["rows"]
    for i in range(4):
        a, b = (
            json.loads(
                (
                    tmp_path / d / "cells" / f"cell{i:02d}" / "evaluation.json"
                ).read_text()
            )
            for d in ("local", "ray")
        )
        assert _summaries(a) == _summaries(b)
        lam = local["cells"][i]["values"]["lam"]
        assert a["methods"]["gp-p-hocbf-bounded"]["spec"]["lam"] == lam
    for d in ("local", "ray"):
        assert (tmp_path / d / "sweep.png").stat().st_size > 5_000
        md = (tmp_path / d / "sweep.md").read_text()
        assert md.count("\n") == 2 + 8 and "| lam | torque_scale |" in md
    # two scenarios: two collections per group in the shared cache
    assert len(list((tmp_path / "ray").glob("gp_transitions_*.pt"))) == 2 * GROUPS
