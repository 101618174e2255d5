"""``torchcbf reproduce --scene clutter``: the scene's GP, every method on the
scene's obstacles, ``clutter.json`` and the figures ``closest_distance.png``
and ``arm_clutter.png``."""

from __future__ import annotations

import dataclasses
import json
import time
from pathlib import Path

import torch

from torchcbf.experiments import clutter_figures
from torchcbf.experiments.clutter import (
    ClutterEpisodes,
    ClutterScenario,
    arm_sphere_positions,
    check_scene,
    clutter_panda,
)
from torchcbf.experiments.clutter_run import (
    GP_STRIDE,
    clutter_gp,
    episode_measures,
    run_clutter_episodes,
)
from torchcbf.experiments.evaluation_methods import EVALUATION_METHODS
from torchcbf.experiments.reproduce import machine_info, torch_threads

__all__ = ["method_record", "run_clutter_reproduction"]

# Instants of the arm figure, as fractions of the horizon.
ARM_INSTANTS = (0.0, 0.35, 0.6, 1.0)


def method_record(measures: dict, ctrl, e: int = 0) -> dict:
    """The JSON record of episode ``e`` of :func:`episode_measures`."""
    out = {}
    for key, v in measures.items():
        if key == "clearance":
            continue
        value = v[e].item()
        out[key] = bool(value) if v.dtype == torch.bool else value
    feasible = measures["infeasible_steps"][e].item() == 0
    out["safe"] = out["inside_steps"] == 0 and out["row_violation_steps"] == 0
    out["feasible_throughout"] = bool(feasible)
    out["filter_ms_per_step"] = 1e3 * ctrl.filter_seconds / max(ctrl.calls, 1)
    return out


def run_clutter_reproduction(
    scenario: ClutterScenario,
    out_dir: str | Path,
    *,
    progress: bool = True,
    num_threads: int | None = 1,
) -> dict:
    """Run every method of ``scenario`` on its obstacles and write
    ``clutter.json``, ``closest_distance.png`` and ``arm_clutter.png``.

    Raises:
        ConfigurationError: an obstacle holds an arm sphere at ``q(0)`` or
            reaches into the base ball (before anything runs).
        NonFiniteError: a NaN/inf obstacle (at ``ClutterScenario``).
    """
    out = Path(out_dir)
    with torch_threads(num_threads):
        panda = clutter_panda()
        centers, radii = scenario.obstacle_tensors()
        episodes = ClutterEpisodes(centers[None], radii[None])
        check_scene(scenario, panda, episodes)  # a bad scene fails first
        out.mkdir(parents=True, exist_ok=True)
        start = time.perf_counter()
        torch.manual_seed(scenario.seed)
        gp = clutter_gp(scenario, panda, progress=progress)
        gp_seconds = time.perf_counter() - start
        methods, curves, arms, t = {}, {}, {}, None
        for name in scenario.methods:
            spec = EVALUATION_METHODS[name]
            log, ctrl = run_clutter_episodes(
                scenario, panda, spec, gp.gp, gp.eta_bar, episodes, progress=progress
            )
            m = episode_measures(scenario, panda, log, ctrl, episodes, gp)
            methods[name] = method_record(m, ctrl)
            curves[name] = m["clearance"][:, 0].numpy()
            idx = [
                min(round(f * (log.n_steps - 1)), log.n_steps - 1) for f in ARM_INSTANTS
            ]
            arms[name] = log.q[idx, 0]
            t = log.t.numpy()
        _figures(scenario, panda, out, t, curves, arms, centers, radii)
        result = {
            "scene": "clutter",
            "num_rows": scenario.num_rows,
            "gp": gp.record(),
            "gp_check_stride": GP_STRIDE,
            "methods": methods,
            "config": dataclasses.asdict(scenario),
            "versions_and_machine": machine_info(),
            "timings": {
                "gp_seconds": gp_seconds,
                "total_seconds": time.perf_counter() - start,
            },
        }
    (out / "clutter.json").write_text(json.dumps(result, indent=2))
    return result


def _figures(scenario, panda, out: Path, t, curves, arms, centers, radii) -> None:
    clutter_figures.clearance_figure(t, curves, out / "closest_distance.png")
    shown = [m for m in ("nominal", "hocbf", "gp-p-hocbf-lam0") if m in arms]
    positions = {}
    rho = None
    for name in shown or list(arms)[:1]:
        p, rho = arm_sphere_positions(panda.model, arms[name])
        positions[name] = p.numpy()
    times = [f * scenario.horizon for f in ARM_INSTANTS]
    clutter_figures.arm_figure(
        centers.numpy(),
        radii.numpy(),
        scenario.table_height,
        positions,
        rho.numpy(),
        times,
        out / "arm_clutter.png",
    )
