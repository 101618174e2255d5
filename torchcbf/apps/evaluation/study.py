"""``run_evaluation``: the Monte-Carlo study behind ``torchcbf evaluate``.

Its stages: check the arguments (:class:`Study`, :func:`checked_study`), fit one GP per group
(:func:`~torchcbf.experiments.randomisation.fit_gps`), draw the episodes
(:func:`~torchcbf.experiments.randomisation.draw_episodes`), run every method
over all of them (:mod:`~torchcbf.apps.evaluation.workers`) and record the
results (``evaluation.json``, rewritten after each stage, and ``min_h.png``).

Cost, measured on the 2-core development machine (one torch thread per
process, the CLI's setting), default settings: the ``G = 4`` data collections
and the four GP fits with their ``η̄`` ≈ 2.2–2.7 min from scratch; the
collections are cached in ``out_dir`` as ``gp_transitions_<hash>.pt`` (≈ 80 MB
each, reused while everything they depend on, the horizon included, is
unchanged), the fits (≈ 25 s) run every time. Then per method, at 1000
episodes, ≈ 15–17 ms per 1 ms control step (one shared kinematics pass for the
nominal, the filter, the disturbance and the logged end-effector; threaded
MuJoCo rollout): 46–51 s per method at the default 3 s horizon. With
``workers=2`` two methods run at a time: ≈ 4.2–4.8 min in all from scratch
(``workers=1``: ≈ 6–7 min). Cost scales about linearly in ``episodes`` and
``horizon``.
"""

from __future__ import annotations

import dataclasses
import math
import time
from collections.abc import Sequence
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import torch

from torchcbf._validation import ensure_writable_dir
from torchcbf.apps.evaluation.report import min_h_figure
from torchcbf.apps.evaluation.results import GP_CHECK_STRIDE
from torchcbf.apps.evaluation.specs import method_specs
from torchcbf.apps.evaluation.workers import evaluate_method, methods_in_workers
from torchcbf.errors import ConfigurationError
from torchcbf.experiments.config import FrankaScenario, MethodSpec
from torchcbf.experiments.franka import progress_bar
from torchcbf.experiments.randomisation import (
    COLLECTION_VARIATIONS,
    Randomisation,
    draw_episodes,
    fit_gps,
    gp_scales,
)
from torchcbf.experiments.records import recorded_run, write_json
from torchcbf.robots import Panda
from torchcbf.sim.mujoco_loop import STEPPERS

__all__ = [
    "Study",
    "checked_study",
    "gp_record",
    "initial_result",
    "record_method",
    "run_evaluation",
    "study_gps",
]

_SCALE_MODE_MEANS = {
    "per-gp": "each episode runs at its GP group's training scale c_g",
    "independent": "STRESS TEST: each episode's scale is drawn from U[lo, hi] "
    "independently of its GP's training scale; the GP bound is not expected to "
    "hold (the RKHS assumption is broken by construction)",
}


def _positive_int(value, name: str) -> int:
    if isinstance(value, bool) or not isinstance(value, (int, np.integer)) or value < 1:
        raise ConfigurationError(f"expected `{name}` a positive int, got {value!r}")
    return int(value)


@dataclass(frozen=True)
class Study:
    """The checked settings of one evaluation (see :func:`run_evaluation`;
    built by :func:`checked_study`).

    Example:
        >>> from torchcbf.apps.evaluation.study import checked_study
        >>> s = checked_study(episodes=8, gp_seeds=2, methods="hocbf", chunk=3)
        >>> s.episodes, [m.label for m in s.specs], s.chunk, s.gp_scales().tolist()
        (8, ['hocbf'], 3, [0.1, 0.3])
    """

    episodes: int
    gp_seeds: int
    variations: int
    horizon: float
    faults: list[int]
    stepper: str
    specs: list[MethodSpec]
    workers: int
    seed: int
    progress: bool
    scenario: FrankaScenario
    randomisation: Randomisation
    chunk: int | None = None
    cache_dir: Path | None = None

    @property
    def explore_horizon(self) -> float:
        # The collections explore for the episodes' horizon: exploring longer
        # adds states no episode visits, and η̄ (a max over the region) grows
        # with them.
        return float(self.horizon)

    def gp_scales(self) -> torch.Tensor:
        return gp_scales(self.gp_seeds, self.randomisation)


def _check_counts(episodes, gp_seeds, variations, horizon, fault_episodes):
    """``(episodes, gp_seeds, variations, faults)`` checked."""
    episodes = _positive_int(episodes, "episodes")
    gp_seeds = _positive_int(gp_seeds, "gp_seeds")
    variations = _positive_int(variations, "collection_variations")
    if gp_seeds > episodes:
        raise ConfigurationError(
            f"expected `gp_seeds` <= `episodes`, got {gp_seeds} > {episodes}"
        )
    if not (
        isinstance(horizon, (int, float)) and math.isfinite(horizon) and horizon > 0
    ):
        raise ConfigurationError(f"expected `horizon` > 0 and finite, got {horizon!r}")
    faults = [int(i) for i in fault_episodes]
    if any(not 0 <= i < episodes for i in faults):
        raise ConfigurationError(
            f"expected `fault_episodes` in 0..{episodes - 1}, got {faults}"
        )
    return episodes, gp_seeds, variations, faults


def checked_study(
    *,
    episodes=1000,
    gp_seeds=4,
    variations=COLLECTION_VARIATIONS,
    horizon=3.0,
    fault_episodes=(),
    stepper="auto",
    methods=None,
    params=None,
    workers=1,
    seed=0,
    progress=False,
    scenario=None,
    randomisation=None,
    chunk=None,
    cache_dir=None,
) -> Study:
    """The arguments of :func:`run_evaluation` checked, the defaults filled in."""
    episodes, gp_seeds, variations, faults = _check_counts(
        episodes, gp_seeds, variations, horizon, fault_episodes
    )
    if stepper not in STEPPERS:
        raise ConfigurationError(
            f"expected `stepper` one of {STEPPERS}, got {stepper!r}"
        )
    specs = method_specs(methods, params)
    if chunk is not None:
        chunk = _positive_int(chunk, "chunk")
    return Study(
        episodes=episodes,
        gp_seeds=gp_seeds,
        variations=variations,
        horizon=horizon,
        faults=faults,
        stepper=stepper,
        specs=specs,
        workers=min(_positive_int(workers, "workers"), len(specs)),
        seed=seed,
        progress=progress,
        scenario=FrankaScenario() if scenario is None else scenario,
        randomisation=Randomisation() if randomisation is None else randomisation,
        chunk=chunk,
        cache_dir=None if cache_dir is None else Path(cache_dir),
    )


def _settings(study: Study) -> dict:
    """The ``settings`` of the results (``dt`` and ``stepper``: filled in by
    the first method's run)."""
    mode = study.randomisation.scale_mode
    settings = {
        "episodes": study.episodes,
        "methods": [s.label for s in study.specs],
        "seed": study.seed,
        "horizon": study.horizon,
        "dt": None,
        "gp_seeds": study.gp_seeds,
        "gp_scales": study.gp_scales().tolist(),
        "scale_mode": mode,
        "scale_mode_means": _SCALE_MODE_MEANS[mode],
        "gp_check_stride_steps": GP_CHECK_STRIDE,
        "randomisation": dataclasses.asdict(study.randomisation),
        "collection": {
            "per_gp": "group g: its own collection at scale c_g, seed seed + g",
            "rounds": study.scenario.collection_rounds,
            "exploration_variations": study.variations,
            "exploration_horizon": study.explore_horizon,
            "draws": "obstacle centre and q(0) from the same randomisation, own stream",
        },
        "fault_episodes": study.faults,
        "stepper": None,
        "workers": study.workers,
        "nominal": "computed-torque PD with the GP mean",
        "safe_means": "min over valid steps of h (TCP site) >= 0 and not diverged",
        "gp_bound_held_means": "||mu - delta|| <= eta_bar at every checked state",
        "gp_bound_violation_means": "||mu(x) - delta(x)|| > eta(x) at a checked "
        "state (the lemma's pointwise bound)",
    }
    if study.chunk is not None:  # the default (one batch per method) as before
        settings["chunk"] = study.chunk
        settings["chunk_means"] = (
            "each method's episodes run per GP group in batches of at most "
            "`chunk` (results are bit-reproducible for the same seed and chunk)"
        )
    return settings


def initial_result(study: Study) -> dict:
    """The result before any stage ran (``status`` ``"running"``)."""
    from torchcbf.experiments.reproduce import machine_info

    return {
        "status": "running",
        "settings": _settings(study),
        "gps": [],
        "methods": {},
        "timings": {},
        "versions_and_machine": machine_info(),
    }


def study_gps(study: Study, panda: Panda, cache_dir: Path) -> list:
    """The groups' GPs (:func:`~torchcbf.experiments.randomisation.fit_gps`),
    their collections cached in ``cache_dir``."""
    return fit_gps(
        study.scenario,
        panda,
        study.gp_scales(),
        study.seed,
        study.randomisation,
        horizon=study.explore_horizon,
        variations=study.variations,
        stepper=study.stepper,
        progress=study.progress,
        cache_dir=cache_dir,
    )


def _fit_study_gps(study: Study, panda: Panda, out: Path, result: dict) -> list:
    """The groups' GPs (their collections cached in ``out``), timed."""
    t0 = time.perf_counter()
    models = study_gps(
        study, panda, out if study.cache_dir is None else study.cache_dir
    )
    result["timings"]["gp_seconds"] = time.perf_counter() - t0
    result["timings"]["gp_transitions_cached"] = all(m.cached for m in models)
    return models


def gp_record(model, episodes, g: int) -> dict:
    """``result["gps"][g]``: group ``g``'s GP (a :class:`GPModel`)."""
    return {
        "seed": model.seed,
        "disturbance_scale": model.scale,
        "eta_bar": model.eta_bar,
        "eta_bar_sq": model.eta_bar**2,
        "rkhs_bound": model.rkhs_bound,
        "transitions": model.transitions,
        "region_states": model.region_states,
        "transitions_cached": model.cached,
        "episodes": int((episodes.group == g).sum()),
    }


def _method_runs(study: Study, panda: Panda, shared: tuple):
    """``(index, (summary, dt, stepper))`` per method as the runs finish."""
    if study.workers > 1:
        return methods_in_workers(
            study.specs, study.workers, shared, study.progress, study.chunk
        )
    bar = progress_bar(study.specs, study.progress, desc="methods")
    return (
        (
            i,
            evaluate_method(
                panda, spec, shared, progress=study.progress, chunk=study.chunk
            ),
        )
        for i, spec in enumerate(bar)
    )


def _run_methods(study, panda, models, eps, result, out: Path, start: float) -> None:
    """Every method over the episodes; the results rewritten after each."""
    gps = [(m.gp, m.eta_bar) for m in models]
    shared = (study.scenario, gps, eps, study.faults, study.horizon, study.stepper)
    done: dict[int, dict] = {}
    for i, (summary, dt, used) in _method_runs(study, panda, shared):
        done[i] = summary
        record_method(study, result, done, dt, used, out, start)


def record_method(study, result, done: dict, dt, stepper, out: Path, start) -> None:
    """A method finished: ``done`` (method index -> summary) into ``result``,
    in the methods' order whichever finished first; ``evaluation.json`` and
    ``min_h.png`` rewritten."""
    specs = study.specs
    result["settings"]["dt"] = dt
    result["settings"]["stepper"] = stepper
    result["methods"] = {specs[j].label: done[j] for j in sorted(done)}
    result["timings"]["total_seconds"] = time.perf_counter() - start
    write_json(out / "evaluation.json", result)
    min_h_figure(result["methods"], out / "min_h.png")


def run_evaluation(
    out_dir: str | Path,
    *,
    episodes: int = 1000,
    methods: Sequence[str | MethodSpec] | str | None = None,
    seed: int = 0,
    horizon: float = 3.0,
    gp_seeds: int = 4,
    progress: bool = True,
    scenario: FrankaScenario | None = None,
    randomisation: Randomisation | None = None,
    fault_episodes: Sequence[int] = (),
    collection_variations: int = COLLECTION_VARIATIONS,
    stepper: str = "auto",
    workers: int = 1,
    params: str | Path | None = None,
    chunk: int | None = None,
    cache_dir: str | Path | None = None,
) -> dict:
    """Monte-Carlo evaluation; writes ``evaluation.json`` and ``min_h.png``.

    The JSON is rewritten after the GPs and after every method (``status``
    ``"running"``, then ``"complete"``; ``"interrupted"`` on Ctrl-C, keeping the
    finished methods). What it costs: see this module's docstring.

    Args:
        out_dir: output directory (created).
        episodes: episodes per method (all methods see the same episodes).
        methods: names from :data:`EVALUATION_METHODS` (a list or a
            comma-separated string) or :class:`MethodSpec` s; default
            :data:`DEFAULT_METHODS`.
        seed: seed of the episode draws and of the GP data (GP ``g`` uses
            ``seed + g`` for its collection, noise and subsample).
        horizon: simulated seconds per episode (3 s covers the obstacle pass
            at t ≈ 2.36 s); the collections explore for as long (so a new
            horizon means new collections).
        gp_seeds: number of GP groups ``G``; episodes are split into that many
            groups, group ``g`` with its own scale ``c_g`` and data collection.
        progress: tqdm progress bars.
        scenario: the base scenario (default :class:`FrankaScenario`).
        randomisation: the episode perturbations and the scale mode (default
            :class:`Randomisation`: per-GP scales).
        fault_episodes: episodes whose state is set to NaN at ``horizon / 2``
            (fault injection).
        collection_variations: obstacle / ``q(0)`` draws each exploration round
            of a collection covers (one of them the unperturbed scenario).
        stepper: the :class:`~torchcbf.sim.MujocoLoop` stepper.
        workers: processes that run the methods side by side (each method in
            one process, one torch thread each, the MuJoCo threads split
            between them); ``1`` runs them here one after another. The numbers
            are the same either way.
        params: the ``tuned.pt`` of ``torchcbf tune``, for the method
            ``gp-p-hocbf-tuned``.
        chunk: ``None`` (default): each method runs all episodes as one batch;
            an int: per GP group in batches of at most ``chunk`` episodes (the
            unit the Ray run distributes,
            :mod:`~torchcbf.apps.evaluation.batches`). Results are
            bit-reproducible for the same seed and ``chunk``.
        cache_dir: where the GP collections are cached (default ``out_dir``).

    Returns:
        The result dict that was written.

    Raises:
        ConfigurationError: bad counts, unknown method or stepper, unwritable
            ``out_dir``, ``fault_episodes`` out of range.
    """
    study = checked_study(
        episodes=episodes,
        gp_seeds=gp_seeds,
        variations=collection_variations,
        horizon=horizon,
        fault_episodes=fault_episodes,
        stepper=stepper,
        methods=methods,
        params=params,
        workers=workers,
        seed=seed,
        progress=progress,
        scenario=scenario,
        randomisation=randomisation,
        chunk=chunk,
        cache_dir=cache_dir,
    )
    out = ensure_writable_dir(out_dir, "out_dir")
    json_path = out / "evaluation.json"
    start = time.perf_counter()
    result = initial_result(study)
    with recorded_run(json_path, result, start):
        torch.manual_seed(seed)
        panda = Panda()
        models = _fit_study_gps(study, panda, out, result)
        eps = draw_episodes(
            study.episodes,
            study.gp_seeds,
            study.scenario,
            study.randomisation,
            seed=seed,
        )
        result["gps"].extend(gp_record(m, eps, g) for g, m in enumerate(models))
        write_json(json_path, result)
        _run_methods(study, panda, models, eps, result, out, start)
    return result
