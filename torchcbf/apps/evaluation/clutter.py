"""Monte-Carlo evaluation of the cluttered scene (``torchcbf evaluate --scene
clutter``).

One GP for the scene (:func:`~torchcbf.experiments.clutter_run.clutter_gp`);
``E`` episodes, each with its own obstacles drawn by
:func:`~torchcbf.experiments.clutter.draw_clutter` (seeded; every method sees
the same episodes); each method runs them in batches of ``chunk`` MuJoCo
environments, one filter call per step and batch. Per method the summary
counts, over episodes, the steps where an arm sphere was inside an obstacle
or the table by MuJoCo's kinematics, the steps with a row ``h < 0``, the
infeasible QPs and the states where the GP's pointwise bound failed.
``evaluation.json`` is rewritten after each method.
"""

from __future__ import annotations

import dataclasses
import json
import time
from pathlib import Path

import numpy as np
import torch
from tqdm.auto import tqdm

from torchcbf.apps.evaluation.results import wilson_interval
from torchcbf.errors import ConfigurationError
from torchcbf.experiments import clutter_figures
from torchcbf.experiments.clutter import (
    ClutterEpisodes,
    ClutterScenario,
    check_scene,
    clutter_panda,
    draw_clutter,
)
from torchcbf.experiments.clutter_run import (
    GP_STRIDE,
    clutter_gp,
    episode_measures,
    run_clutter_episodes,
)
from torchcbf.experiments.evaluation_methods import EVALUATION_METHODS
from torchcbf.experiments.reproduce import machine_info

__all__ = ["clutter_summary", "run_clutter_evaluation"]


def _run_method(scenario, panda, name, gp, episodes, chunk, stepper, progress):
    """Per-episode measures of method ``name`` over all episodes `(E,)`."""
    spec = EVALUATION_METHODS[name]
    parts, filter_s, calls = [], 0.0, 0
    starts = range(0, len(episodes), chunk)
    bar = tqdm(starts, desc=name, disable=not progress, unit="batch")
    for s in bar:
        part = episodes.select(s, s + chunk)
        log, ctrl = run_clutter_episodes(
            scenario, panda, spec, gp.gp, gp.eta_bar, part,
            stepper=stepper, progress=progress,
        )  # fmt: skip
        m = episode_measures(scenario, panda, log, ctrl, part, gp)
        m.pop("clearance")
        parts.append(m)
        filter_s, calls = filter_s + ctrl.filter_seconds, calls + ctrl.calls
    per = {k: torch.cat([p[k] for p in parts]) for k in parts[0]}
    return per, 1e3 * filter_s / max(calls, 1)


def clutter_summary(per: dict) -> dict:
    """Counts over episodes from the per-episode measures (`(E,)` tensors)."""
    n = int(per["inside_steps"].shape[0])
    inside = per["inside_steps"] > 0
    row = per["row_violation_steps"] > 0
    infeasible = per["infeasible_steps"] > 0
    unsafe = inside | row
    safe = int((~unsafe).sum())
    lo, hi = wilson_interval(safe, n)
    checked = int(per["gp_states_checked"].sum())
    closest = per["closest_distance"]
    return {
        "episodes": n,
        "safe_episodes": safe,
        "safety_rate": safe / n,
        "safety_rate_ci95": [lo, hi],
        "episodes_link_inside": int(inside.sum()),
        "link_inside_steps": int(per["inside_steps"].sum()),
        "link_inside_obstacle_steps": int(per["inside_obstacle_steps"].sum()),
        "link_inside_table_steps": int(per["inside_table_steps"].sum()),
        "episodes_row_violation": int(row.sum()),
        "row_violation_steps": int(per["row_violation_steps"].sum()),
        "joint_violation_steps": int(per["joint_violation_steps"].sum()),
        "episodes_infeasible": int(infeasible.sum()),
        "infeasible_steps": int(per["infeasible_steps"].sum()),
        "uncertified_steps": int(per["uncertified_steps"].sum()),
        "gp_states_checked": checked,
        "gp_bound_violations": int(per["gp_bound_violations"].sum()),
        "gp_error_above_eta_bar_states": int(per["gp_error_above_eta_bar"].sum()),
        "outside_gp_region_fraction": float(per["outside_gp_region"].sum())
        / max(checked, 1),
        "gp_max_error_over_eta": float(per["gp_max_error_over_eta"].max()),
        "closest_distance_min": float(closest.min()),
        "closest_distance_median": float(closest.median()),
        "closest_distance_p05": float(torch.quantile(closest, 0.05)),
        "tracking_rmse_mean": float(per["tracking_rmse"].mean()),
        "diverged_episodes": int(per["diverged"].sum()),
    }


def _settings(scenario, n, methods, chunk, seed, steps) -> dict:
    return {
        "scene": "clutter",
        "episodes": n,
        "methods": list(methods),
        "chunk": chunk,
        "seed": seed,
        "steps_per_episode": steps,
        "num_rows": scenario.num_rows,
        "gp_check_stride": GP_STRIDE,
        "randomisation": dataclasses.asdict(scenario.randomisation),
    }


def run_clutter_evaluation(
    out_dir: str | Path,
    scenario: ClutterScenario,
    *,
    episodes: int,
    methods=None,
    chunk: int = 250,
    seed: int = 0,
    stepper: str = "auto",
    progress: bool = True,
) -> dict:
    """Run ``methods`` (default ``scenario.methods``) over ``episodes``
    randomised clutters and write ``evaluation.json`` (after each method) and
    ``closest_distance_hist.png`` to ``out_dir``.

    Raises:
        ConfigurationError: ``episodes`` or ``chunk`` < 1, an unknown method,
            or a drawn scene that fails :func:`check_scene`.
    """
    if episodes < 1 or chunk < 1:
        raise ConfigurationError(
            f"expected `episodes` >= 1 and `chunk` >= 1, got {episodes}, {chunk}"
        )
    methods = list(scenario.methods if methods is None else methods)
    scenario = dataclasses.replace(scenario, methods=tuple(methods))  # checks names
    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    start = time.perf_counter()
    panda = clutter_panda()
    clutter: ClutterEpisodes = draw_clutter(episodes, scenario, panda, seed=seed)
    check_scene(scenario, panda, clutter)
    gp = clutter_gp(scenario, panda, progress=progress)
    steps = max(int(round(scenario.horizon / scenario.dt)), 1)
    result = {
        "settings": _settings(scenario, episodes, methods, chunk, seed, steps),
        "gp": gp.record(),
        "methods": {},
        "config": dataclasses.asdict(scenario),
        "versions_and_machine": machine_info(),
        "timings": {"gp_seconds": time.perf_counter() - start},
    }
    closest = {}
    for name in methods:
        t0 = time.perf_counter()
        per, filter_ms = _run_method(
            scenario, panda, name, gp, clutter, chunk, stepper, progress
        )
        summary = clutter_summary(per)
        summary["seconds"] = time.perf_counter() - t0
        summary["filter_ms_per_step"] = filter_ms
        result["methods"][name] = summary
        closest[name] = per["closest_distance"].numpy()
        result["timings"]["total_seconds"] = time.perf_counter() - start
        (out / "evaluation.json").write_text(json.dumps(result, indent=2))
        clutter_figures.closest_histogram(closest, out / "closest_distance_hist.png")
        np.savez_compressed(
            out / "closest_distance.npz", **{k: v for k, v in closest.items()}
        )
    return result
