"""``torchcbf tune``: Adam on ε(ψ) and the gains through the differentiable filter.

One run: per GP group its own MuJoCo data collection and GP, as ``torchcbf
evaluate`` builds them (:func:`~torchcbf.experiments.randomisation.fit_gps`, on
seeds ``seed + g`` that the evaluation's default seeds do not use) → a fixed
batch of randomised scenarios (obstacle, ``q(0)``, scale, disturbance mode) →
``iterations`` Adam steps, each on the gradient of one rollout of the whole
batch (:func:`~torchcbf.tuning.rollout.simulate`, truncated back-propagation)
→ ``tuned.pt`` (the parameters with the lowest rollout loss), ``tune.json``
and two figures.

The rollout steps at ``dt`` (default 20 ms, 150 steps for 3 s): a 1 ms
rollout of 3 s costs 3000 filter calls with a graph per iteration (≈ 3 min on
one loaded core, measured ≈ 60 ms per step forward and backward), which leaves
no iterations inside the 10-minute budget; at 20 ms the PD (ω ≈ 5.5 rad/s) is
well resolved and the sampled-time safety term of the objective catches gains
the coarse step cannot follow. The tuned filter is then judged in MuJoCo at
1 ms. The truncation window (10 steps = 0.2 s) is the PD's and the barrier's
time constant.

After every iteration ``checkpoint.pt`` (parameters, optimiser state, loss log)
is rewritten atomically; an interrupted run keeps it, and ``resume=True``
continues from it (refused if it was made on other GP data).
"""

from __future__ import annotations

import copy
import dataclasses
import math
import time
from dataclasses import dataclass, replace
from pathlib import Path

import torch

from torchcbf._validation import ensure_writable_dir
from torchcbf.errors import ConfigurationError
from torchcbf.experiments.records import recorded_run, write_json
from torchcbf.tuning.objective import LossWeights
from torchcbf.tuning.params import (
    TunedParameters,
    gp_fingerprint,
    load_parameters,
    save_parameters,
)
from torchcbf.tuning.rollout import PandaTuningModel, draw_scenarios, simulate

__all__ = ["TuneSettings", "QUICK", "run_tuning"]


@dataclass(frozen=True)
class TuneSettings:
    """Everything a tuning run depends on.

    Attributes:
        iterations: Adam steps.
        lr: Adam learning rate (on ``log ε_min``, ``log a_j``, ``log k_i``).
        scenarios: rollout batch size (split over the GP groups).
        gp_seeds: GP groups (scales spread over the randomisation's range).
        dt: rollout step = control period of the torch model [s].
        horizon: rollout length [s] (the obstacle is passed at ≈ 2.4 s).
        tbptt: truncated back-propagation window [steps].
        epsilon_kind: ``"sigmoid"`` or ``"bounded-exp"``.
        torque_scale: scales the Panda's torque limits.
        gp_points, collection_rounds, collection_envs, collection_variations:
            the GP data collection (see ``FrankaScenario`` and
            ``torchcbf evaluate``). One round (the nominal's rollouts) by
            default: an exploration round with the filters costs minutes on
            2 cores, beyond the 10-minute budget; its GPs have a smaller η̄
            than the evaluation's (which explore), and a larger η̄ only
            enlarges the shrink, the guarantee holding for every parameter.
        mode_fractions: disturbance modes (true, random, worst).
        weights: the :class:`LossWeights`.

    Example:
        >>> from torchcbf.tuning.tune import QUICK, TuneSettings, quick_settings
        >>> settings = TuneSettings(iterations=10, epsilon_kind="bounded-exp")
        >>> settings.iterations, settings.scenarios, settings.weights.unsafe
        (10, 16, 10.0)
        >>> round(settings.horizon / settings.dt)  # rollout steps per Adam step
        150
        >>> QUICK.iterations, QUICK.gp_points, quick_settings(iterations=1).iterations
        (3, 100, 1)
        >>> TuneSettings(gp_seeds=4, scenarios=2)
        Traceback (most recent call last):
        ...
        torchcbf.errors.ConfigurationError: expected `gp_seeds` <= `scenarios`, got 4 > 2
        >>> from torchcbf.tuning.tune import run_tuning
        >>> result = run_tuning("runs/tune", QUICK)  # doctest: +SKIP
    """

    iterations: int = 24
    lr: float = 0.15
    scenarios: int = 16
    gp_seeds: int = 2
    dt: float = 0.02
    horizon: float = 3.0
    tbptt: int = 10
    epsilon_kind: str = "sigmoid"
    torque_scale: float = 1.0
    gp_points: int = 400
    collection_rounds: int = 1
    collection_envs: int = 12
    collection_variations: int = 4
    mode_fractions: tuple = (0.5, 0.25, 0.25)
    weights: LossWeights = LossWeights()

    def __post_init__(self) -> None:
        for name in ("iterations", "scenarios", "gp_seeds", "tbptt", "gp_points"):
            v = getattr(self, name)
            if isinstance(v, bool) or not isinstance(v, int) or v < 1:
                raise ConfigurationError(f"expected `{name}` an int >= 1, got {v!r}")
        for name in ("lr", "dt", "horizon", "torque_scale"):
            v = getattr(self, name)
            if not (math.isfinite(v) and v > 0):
                raise ConfigurationError(f"expected `{name}` > 0, got {v!r}")
        if self.gp_seeds > self.scenarios:
            raise ConfigurationError(
                f"expected `gp_seeds` <= `scenarios`, got {self.gp_seeds} > "
                f"{self.scenarios}"
            )


#: ``--quick``: one small GP (one collection round), 6 scenarios, 3 Adam steps at 30 ms.
QUICK = TuneSettings(
    iterations=3,
    scenarios=6,
    gp_seeds=1,
    dt=0.03,
    horizon=3.0,
    gp_points=100,
    collection_rounds=1,
    collection_envs=4,
    collection_variations=1,
)


def _gps(settings: TuneSettings, seed: int, panda, out: Path, progress: bool):
    from torchcbf.experiments.config import FrankaScenario
    from torchcbf.experiments.randomisation import Randomisation, gp_scales
    from torchcbf.experiments.randomisation import fit_gps as _fit_gps

    scenario = FrankaScenario(
        torque_scale=settings.torque_scale,
        gp_points=settings.gp_points,
        collection_rounds=settings.collection_rounds,
        collection_envs=settings.collection_envs,
    )
    randomisation = Randomisation()
    scales = gp_scales(settings.gp_seeds, randomisation)
    models = _fit_gps(
        scenario,
        panda,
        scales,
        seed,
        randomisation,
        horizon=settings.horizon,
        variations=settings.collection_variations,
        stepper="auto",
        progress=progress,
        cache_dir=out,
    )
    return scenario, randomisation, models


def _figures(params: TunedParameters, log: list, out: Path) -> None:
    import matplotlib

    matplotlib.use("Agg", force=False)
    import matplotlib.pyplot as plt

    from torchcbf.barriers import BoundedExpEpsilon, ExpEpsilon

    psi = torch.linspace(-0.05, 0.4, 400, dtype=torch.float64)
    fig, ax = plt.subplots(figsize=(6, 4))
    family = [
        (ExpEpsilon(1.0, 0.0), "exp λ=0"),
        (ExpEpsilon(1.0, 10.0), "exp λ=10"),
        (ExpEpsilon(1.0, 100.0), "exp λ=100 (as printed)"),
        (BoundedExpEpsilon(1.0, 100.0, 0.1), "bounded λ=100, ε_min=0.1 (start)"),
    ]
    with torch.no_grad():
        for eps, label in family:
            ax.plot(psi, eps.value(psi), lw=1, ls="--", label=label)
        ax.plot(psi, params.epsilon.value(psi), lw=2.2, color="k", label="tuned")
    ax.set_yscale("log")
    ax.set_xlabel(r"$\psi_1$")
    ax.set_ylabel(r"$\varepsilon(\psi_1)$")
    k = params.gains
    ax.set_title(f"learned ε(ψ) (k = {k[0]:.2f}, {k[1]:.2f}) vs the exponential family")
    ax.legend(fontsize=7)
    fig.tight_layout()
    fig.savefig(out / "epsilon.png", dpi=120)
    plt.close(fig)
    fig, ax = plt.subplots(figsize=(6, 3.6))
    it = [r["iteration"] for r in log]
    ax.plot(it, [r["loss"] for r in log], "o-", label="loss")
    ax.plot(it, [r["tracking"] for r in log], ".--", label="tracking part")
    ax.set_xlabel("iteration")
    ax.set_ylabel("rollout loss")
    ax.legend()
    fig.tight_layout()
    fig.savefig(out / "loss.png", dpi=120)
    plt.close(fig)


def _start(settings, out, fingerprint, resume):
    """Parameters, Adam, the loss log and the starting point's summary: fresh,
    or from ``checkpoint.pt``."""
    params = TunedParameters(settings.epsilon_kind)
    # the start's summary now, and copies of this one fit later: fitting the
    # sigmoid ε to the bounded exponential (L-BFGS) costs about 2 s per fit,
    # and it is deterministic, so a copy is the same parameters
    start = params.summary()
    template = copy.deepcopy(params)
    opt = torch.optim.Adam(params.parameters(), lr=settings.lr)
    log: list = []
    ckpt = out / "checkpoint.pt"
    if resume and ckpt.exists():
        params, blob = load_parameters(ckpt, fingerprint=fingerprint)
        opt = torch.optim.Adam(params.parameters(), lr=settings.lr)
        if blob.get("optimizer"):
            opt.load_state_dict(blob["optimizer"])
        log = list(blob["meta"].get("log", []))
    return params, opt, log, start, template


@dataclass
class _Problem:
    """What the iterations need: the GPs' fingerprint, the rollout model, its
    filter and the number of steps."""

    fingerprint: str
    model: PandaTuningModel
    filt: object
    steps: int


def _problem(settings, seed, panda, out, progress, result) -> _Problem:
    """GP data and fit, the scenarios and the rollout model (the filter is
    built once the parameters exist, :func:`_start`)."""
    scenario, randomisation, models = _gps(settings, seed, panda, out, progress)
    gps = [(m.gp, m.eta_bar) for m in models]
    fingerprint = gp_fingerprint(gps)
    result["gp_fingerprint"] = fingerprint
    result["gps"] = [
        {"seed": m.seed, "disturbance_scale": m.scale, "eta_bar": m.eta_bar}
        for m in models
    ]
    sc = draw_scenarios(
        settings.scenarios,
        scenario,
        randomisation,
        gps,
        seed=seed,
        mode_fractions=settings.mode_fractions,
    )
    model = PandaTuningModel(panda, scenario, sc, gps)
    steps = round(settings.horizon / settings.dt)
    return _Problem(fingerprint, model, None, steps)


def _iteration(i, settings, params, opt, problem, out, log) -> tuple[dict, dict]:
    """One Adam step on one rollout's gradient; the checkpoint is rewritten.
    Returns the log record and the parameters it was taken at."""
    model = problem.model
    opt.zero_grad()
    before = {k: v.detach().clone() for k, v in params.state_dict().items()}
    res = simulate(
        model,
        problem.filt,
        model.x0(),
        dt=settings.dt,
        steps=problem.steps,
        alphas=params.alphas,
        weights=settings.weights,
        tbptt=settings.tbptt,
        backward=True,
    )
    grads_ok = all(
        p.grad is None or bool(torch.isfinite(p.grad).all())
        for p in params.parameters()
    )
    record = {
        "iteration": i,
        "loss": res.loss,
        **res.parts,
        "max_infeasible_steps": int(res.infeasible_steps.max()),
        "min_h": float(res.min_h.min()),
        "gains": params.gains,
        "eps_min": float(params.epsilon.eps_min.detach()),
        "gradient_finite": grads_ok,
    }
    log.append(record)
    if grads_ok:
        opt.step()
    save_parameters(
        out / "checkpoint.pt",
        params,
        fingerprint=problem.fingerprint,
        meta={"iteration": i, "log": log},
        optimizer=opt.state_dict(),
    )
    return record, before


def _iterations(settings, params, opt, log, problem, out, result, progress, hook):
    """The Adam iterations after those already in ``log``; returns ``(loss,
    state, iteration)`` of this session's best (the states of iterations before
    a resume are not kept), or ``None``."""
    from tqdm.auto import tqdm

    best = None
    first = len(log)
    bar = tqdm(range(first, settings.iterations), disable=not progress, desc="tune")
    for i in bar:
        record, before = _iteration(i, settings, params, opt, problem, out, log)
        if best is None or record["loss"] < best[0]:
            best = (record["loss"], before, i)
        bar.set_postfix(loss=f"{record['loss']:.4g}")
        result["log"] = log
        write_json(out / "tune.json", result)
        if hook is not None:
            hook(i, record)
    return best


def run_tuning(
    out_dir,
    settings: TuneSettings | None = None,
    *,
    seed: int = 1000,
    progress: bool = True,
    resume: bool = False,
    on_iteration=None,
) -> dict:
    """Tune, and write ``tuned.pt``, ``checkpoint.pt``, ``tune.json``,
    ``epsilon.png`` and ``loss.png`` to ``out_dir``.

    Args:
        out_dir: output directory (created); the GP data collections are
            cached there (``gp_transitions_<hash>.pt``).
        settings: :class:`TuneSettings` (default the full run).
        seed: GP ``g`` uses ``seed + g``; the scenarios are drawn with
            ``seed``. The default 1000 keeps clear of ``torchcbf evaluate``'s
            default seeds (0: GPs 0..3, episodes seed 0).
        progress: tqdm progress bars.
        resume: continue from ``out_dir/checkpoint.pt``.
        on_iteration: called as ``on_iteration(i, record)`` after each
            iteration's checkpoint (tests use it to interrupt a run).

    Returns:
        The ``tune.json`` dict.

    Raises:
        ConfigurationError: bad settings, unwritable ``out_dir``, a checkpoint
            from other GP data.
    """
    from torchcbf.experiments.reproduce import machine_info
    from torchcbf.robots import Panda

    settings = TuneSettings() if settings is None else settings
    out = ensure_writable_dir(out_dir, "out_dir")
    start = time.perf_counter()
    result = {
        "status": "running",
        "method": "gp-p-hocbf-tuned",
        "seed": seed,
        "settings": dataclasses.asdict(settings),
        "log": [],
        "timings": {},
        "versions_and_machine": machine_info(),
    }
    if resume:
        _check_something_to_resume(out, settings)
    torch.manual_seed(seed)
    with recorded_run(out / "tune.json", result, start):
        panda = Panda(validate_inputs=False)
        problem = _problem(settings, seed, panda, out, progress, result)
        result["timings"]["gp_seconds"] = time.perf_counter() - start
        params, opt, log, start_summary, template = _start(
            settings, out, problem.fingerprint, resume
        )
        model = problem.model
        limits = panda.torque_limits * settings.torque_scale
        problem.filt = params.safety_filter(
            panda,
            model.sc.center,
            model.config.obstacle_radius,
            model.gp,
            model.sc.eta_bar,
            limits,
        )
        t_tune = time.perf_counter()
        best = _iterations(
            settings, params, opt, log, problem, out, result, progress, on_iteration
        )
        result["timings"]["tuning_seconds"] = time.perf_counter() - t_tune
        _finish(params, template, best, problem.fingerprint, seed, log, out, result)
        result["start"] = start_summary
    return result


def _check_something_to_resume(out: Path, settings: TuneSettings) -> None:
    """Refuse to resume a run that has done all its iterations: this session
    would have no best iteration of its own and replace the finished run's
    ``tuned.pt`` and ``tune.json`` with the last step's parameters."""
    ckpt = out / "checkpoint.pt"
    if not ckpt.exists():
        return
    try:
        blob = torch.load(ckpt, weights_only=True)
        done = len((blob.get("meta") or {}).get("log", []))
    except Exception:  # an unreadable checkpoint: _start says why
        return
    if done >= settings.iterations:
        raise ConfigurationError(
            f"the run in {str(out)!r} has done all {settings.iterations} "
            f"iterations; nothing to resume (its tuned.pt and tune.json stand; "
            f"tune again without --resume, or with more iterations)"
        )


def _finish(params, template, best, fingerprint, seed, log, out, result) -> None:
    """``tuned.pt`` (the best iteration's parameters), the summary, figures."""
    # a resumed checkpoint of another ε configuration keeps its own
    same = template.config() == params.config()
    final = copy.deepcopy(template) if same else TunedParameters(**params.config())
    final.load_state_dict(best[1] if best is not None else params.state_dict())
    save_parameters(
        out / "tuned.pt",
        final,
        fingerprint=fingerprint,
        meta={"best_iteration": best[2] if best else None, "seed": seed},
    )
    result["best_iteration"] = best[2] if best else None
    result["tuned"] = final.summary()
    _figures(final, log, out)


def quick_settings(settings: TuneSettings = QUICK, **changes) -> TuneSettings:
    """:data:`QUICK` with ``changes``."""
    return replace(settings, **changes)
