"""The GP the environments' nominal and default filter use.

Two sources, both returning a
:class:`~torchcbf.experiments.randomisation.GPModel` (``gp``, ``eta_bar``,
``scale``: the disturbance scale the GP learned, which the environment then
runs at):

- :func:`scenario_gp`: the randomised scenario's own collection
  (:func:`~torchcbf.experiments.randomisation.fit_gps`, one GP group at the
  midpoint of ``scale_range``: 0.2, the paper's scale), memoised per process
  and, given ``cache_dir``, its collected transitions cached on disk. The
  default ``rounds=1`` is the short exploration (the uncompensated nominal on
  12 perturbed references, 4 s each: ~40 s on a 2-core CPU); ``rounds=3`` is
  the full procedure of the Monte-Carlo study (minutes).
- :func:`sampled_gp`: a GP on the true disturbance at states sampled around the
  reference (no simulation; well under a second) for examples and tests. Its
  ``η̄`` is taken over those samples only: not the scenario's.
"""

from __future__ import annotations

from dataclasses import replace
from pathlib import Path

import torch

from torchcbf.experiments.config import FrankaScenario
from torchcbf.experiments.franka import operating_region, reference, true_disturbance
from torchcbf.experiments.randomisation import (
    GPModel,
    Randomisation,
    fit_gps,
    gp_scales,
)
from torchcbf.gp import DisturbanceGP, estimate_rkhs_bound
from torchcbf.robots import Panda

__all__ = ["sampled_gp", "scenario_gp"]

_MEMO: dict = {}


def scenario_gp(
    config: FrankaScenario | None = None,
    randomisation: Randomisation | None = None,
    *,
    rounds: int = 1,
    seed: int = 0,
    variations: int = 8,
    explore_horizon: float = 3.0,
    cache_dir: str | Path | None = None,
    progress: bool = False,
) -> GPModel:
    """The randomised scenario's GP (one group), fitted once per process.

    Args:
        config: the scenario (default :class:`FrankaScenario`).
        randomisation: obstacle / ``q(0)`` spread of the collections (default
            :class:`Randomisation`); the GP's scale is the midpoint of its
            ``scale_range``.
        rounds: collection rounds (1: the nominal only; 2, 3: exploration
            rounds driven by the filters, as ``torchcbf evaluate``).
        seed: the group's seed.
        variations, explore_horizon: the exploration rounds' obstacle draws and
            length [s].
        cache_dir: keep the collected transitions there
            (``gp_transitions_<hash>.pt``, keyed on everything they depend on).
        progress: tqdm bars during the collection.

    Returns:
        :class:`~torchcbf.experiments.randomisation.GPModel`; the same object
        for the same arguments within a process.
    """
    config = FrankaScenario() if config is None else config
    randomisation = Randomisation() if randomisation is None else randomisation
    config = replace(config, collection_rounds=int(rounds))
    cache = None if cache_dir is None else Path(cache_dir)
    key = (config, randomisation, seed, variations, explore_horizon, cache)
    if key not in _MEMO:
        if cache is not None:
            cache.mkdir(parents=True, exist_ok=True)
        _MEMO[key] = fit_gps(
            config,
            Panda(),
            gp_scales(1, randomisation),
            seed,
            randomisation,
            horizon=explore_horizon,
            variations=variations,
            stepper="auto",
            progress=progress,
            cache_dir=cache,
        )[0]
    return _MEMO[key]


def sampled_gp(
    config: FrankaScenario | None = None,
    *,
    n_points: int = 200,
    q_std: float = 0.05,
    qd_std: float = 0.2,
    seed: int = 0,
) -> GPModel:
    """A GP on the true disturbance at states sampled around the reference.

    States ``q_d(t_i) + N(0, q_std²)``, ``q'_d(t_i) + N(0, qd_std²)`` at
    ``n_points`` uniform times of the reference; targets the disturbance
    ``δ(x)`` at ``config.disturbance_scale`` plus uniform noise in
    ``±noise_bound``; ``B`` estimated from the data as the scenario does;
    ``η̄`` the largest ``η(x)`` over the tube of ``region_radius`` around the
    samples. For examples and tests: it needs no simulation. Memoised per
    process (the same object for the same arguments).

    Example:
        >>> from torchcbf.envs import sampled_gp
        >>> model = sampled_gp(n_points=50)
        >>> model.gp.M, model.scale, model.eta_bar > 0
        (50, 0.2, True)
    """
    config = FrankaScenario() if config is None else config
    key = ("sampled", config, n_points, q_std, qd_std, seed)
    if key not in _MEMO:
        _MEMO[key] = _sampled_gp(config, n_points, q_std, qd_std, seed)
    return _MEMO[key]


def _sampled_gp(config, n_points, q_std, qd_std, seed) -> GPModel:
    panda = Panda()
    gen = torch.Generator().manual_seed(int(seed))
    f64 = torch.float64
    t = config.duration * torch.rand(n_points, generator=gen, dtype=f64)
    q_d, qd_d, _ = reference(config)(t)
    q = q_d + q_std * torch.randn(n_points, 7, generator=gen, dtype=f64)
    qd = qd_d + qd_std * torch.randn(n_points, 7, generator=gen, dtype=f64)
    x = torch.cat([q, qd], -1)
    with torch.no_grad():
        noise = config.noise_bound * (
            2 * torch.rand(n_points, 7, generator=gen, dtype=f64) - 1
        )
        y = true_disturbance(panda, x, config.disturbance_scale) + noise
        B = estimate_rkhs_bound(
            x,
            y,
            lengthscale=config.lengthscale,
            noise_bound=config.noise_bound,
            safety_factor=config.rkhs_safety_factor,
            seed=seed,
        )
        gp = DisturbanceGP(
            x,
            y,
            lengthscale=config.lengthscale,
            noise_bound=config.noise_bound,
            rkhs_bound=B,
        )
        region = operating_region(x, config.region_radius, seed)
        eta_bar = float(gp.max_error_bound(region))
    return GPModel(
        seed=int(seed),
        scale=float(config.disturbance_scale),
        gp=gp,
        eta_bar=eta_bar,
        rkhs_bound=B.tolist(),
        transitions=0,
        region_states=int(region.shape[0]),
        cached=False,
    )
