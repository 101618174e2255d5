"""``run_sweep``: one evaluation per grid cell, locally or on Ray."""

from __future__ import annotations

import dataclasses
import time
from collections.abc import Sequence
from pathlib import Path

from torchcbf._validation import ensure_writable_dir
from torchcbf.apps.evaluation.specs import method_specs
from torchcbf.apps.evaluation.study import checked_study
from torchcbf.apps.sweep.grid import Cell, parse_grid
from torchcbf.apps.sweep.report import sweep_figure, sweep_markdown, sweep_rows
from torchcbf.experiments.config import FrankaScenario
from torchcbf.experiments.randomisation import COLLECTION_VARIATIONS, Randomisation
from torchcbf.experiments.records import write_json

__all__ = ["DEFAULT_SWEEP_METHODS", "run_sweep"]

DEFAULT_SWEEP_METHODS = ("gp-p-hocbf-bounded",)


def _cell_settings(cells, common: dict, scenario, randomisation, specs) -> list[dict]:
    """Each cell's evaluation arguments (the grid's values applied)."""
    out = []
    for cell in cells:
        s, sc, r = cell.apply(specs, scenario, randomisation)
        out.append({**common, "methods": s, "scenario": sc, "randomisation": r})
    return out


def _run_cells(out: Path, settings: list[dict], address, resume, ship_code, progress):
    """The cells' results: each in ``out/cells/cellNN`` (GP caches in ``out``,
    shared by cells with the same scenario)."""
    dirs = [
        ensure_writable_dir(out / "cells" / f"cell{i:02d}", "out")
        for i in range(len(settings))
    ]
    if address is False:
        from torchcbf.apps.evaluation import run_evaluation

        return [
            run_evaluation(d, cache_dir=out, progress=progress, **s)
            for d, s in zip(dirs, settings, strict=True)
        ]
    from torchcbf.apps.distributed import cluster, evaluate_studies

    studies = []
    for d, s in zip(dirs, settings, strict=True):
        s = dict(s)
        s["variations"] = s.pop("collection_variations")
        studies.append((checked_study(cache_dir=out, **s), d))
    with cluster(address, ship_code=ship_code):
        return evaluate_studies(studies, resume=resume, progress=progress)


def run_sweep(
    out_dir: str | Path,
    grid: str | dict,
    *,
    methods: Sequence[str] | str | None = None,
    episodes: int = 200,
    seed: int = 0,
    horizon: float = 3.0,
    gp_seeds: int = 4,
    scenario: FrankaScenario | None = None,
    randomisation: Randomisation | None = None,
    collection_variations: int = COLLECTION_VARIATIONS,
    stepper: str = "auto",
    workers: int = 1,
    chunk: int | None = None,
    ray: str | None | bool = False,
    resume: bool = False,
    ship_code: bool = False,
    progress: bool = True,
) -> dict:
    """Evaluate every cell of ``grid``; writes ``sweep.json``, ``sweep.md``,
    ``sweep.png`` and each cell's evaluation (``cells/cellNN/``).

    Args:
        out_dir: output directory (created); its GP collection cache is shared
            by the cells.
        grid: ``"lam=0,50;eps_min=0.05,0.1"`` (see
            :mod:`~torchcbf.apps.sweep.grid`) or its parsed dict.
        methods: the methods of every cell (default ``gp-p-hocbf-bounded``);
            the grid's filter parameters apply to its ``gp-p-hocbf`` ones.
        episodes, seed, horizon, gp_seeds, scenario, randomisation,
            collection_variations, stepper, workers, chunk: every cell's
            evaluation settings (see ``run_evaluation``).
        ray: ``False``: the cells one after another here; an address
            (``"local"``, ``"auto"``, ``"HOST:PORT"``) or ``None`` (this
            process's Ray connection): all cells' batches on the cluster.
        resume: Ray only: reuse finished batches of an interrupted sweep.
        ship_code: Ray only: ship this checkout's ``torchcbf`` to the workers.
        progress: progress bars.

    Returns:
        The ``sweep.json`` dict: the grid, per cell its values and directory,
        the table's rows.
    """
    grid = parse_grid(grid) if isinstance(grid, str) else dict(grid)
    cells = Cell.all(grid)
    out = ensure_writable_dir(out_dir, "out_dir")
    start = time.perf_counter()
    specs = method_specs(DEFAULT_SWEEP_METHODS if methods is None else methods)
    common = dict(
        episodes=episodes,
        seed=seed,
        horizon=horizon,
        gp_seeds=gp_seeds,
        collection_variations=collection_variations,
        stepper=stepper,
        workers=workers,
        chunk=chunk,
    )
    settings = _cell_settings(
        cells,
        common,
        FrankaScenario() if scenario is None else scenario,
        Randomisation() if randomisation is None else randomisation,
        specs,
    )
    results = _run_cells(out, settings, ray, resume, ship_code, progress)
    rows = sweep_rows(cells, results)
    summary = {
        "grid": grid,
        "settings": {
            **common,
            "methods": [dataclasses.asdict(s) for s in specs],
            "backend": "local" if ray is False else "ray",
        },
        "cells": [
            {
                "cell": i,
                "values": c.values,
                "label": c.label,
                "dir": f"cells/cell{i:02d}",
            }
            for i, c in enumerate(cells)
        ],
        "rows": rows,
        "total_seconds": time.perf_counter() - start,
    }
    write_json(out / "sweep.json", summary)
    (out / "sweep.md").write_text(sweep_markdown(rows, list(grid)) + "\n")
    sweep_figure(rows, [c.label for c in cells], out / "sweep.png")
    return summary
