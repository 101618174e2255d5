"""One method's run over all episodes, summarised: safety, feasibility,
tracking and the GP bound along every episode.

Safety is judged on the end-effector site at every 1 ms step: an episode is
safe when its minimum ``h`` over the valid steps is ``>= 0`` and it did not
diverge.
"""

from __future__ import annotations

import dataclasses
import math
from dataclasses import dataclass

import torch

from torchcbf.experiments.episodes import FAULT_NAMES
from torchcbf.experiments.franka import SOLVER_FLAGS, reference, true_disturbance

__all__ = ["GP_CHECK_STRIDE", "Z95", "method_result", "wilson_interval"]

Z95 = 1.959963984540054  # two-sided 95 % normal quantile
# States between two GP-bound checks along each episode (every 20 ms).
GP_CHECK_STRIDE = 20
# Episodes whose GP bound is checked in one pass (bounds the memory of a pass).
_CHECK_CHUNK = 256


def wilson_interval(k: int, n: int, z: float = Z95) -> tuple[float, float]:
    """Wilson score interval of a binomial proportion ``k / n``.

    ``(p̂ + z²/2n ± z sqrt(p̂(1−p̂)/n + z²/4n²)) / (1 + z²/n)``; ``(0, 1)`` when
    ``n = 0``.
    """
    if n <= 0:
        return 0.0, 1.0
    p = k / n
    denom = 1.0 + z * z / n
    centre = (p + z * z / (2 * n)) / denom
    half = z * math.sqrt(p * (1 - p) / n + z * z / (4 * n * n)) / denom
    return max(0.0, centre - half), min(1.0, centre + half)


@dataclass
class _Track:
    """Per-episode `(E,)` measures of the run itself."""

    min_dist: torch.Tensor  # closest end-effector approach to the centre [m]
    min_h: torch.Tensor  # min_dist² − r²
    rmse: torch.Tensor  # joint tracking RMSE against the reference
    infeasible_steps: torch.Tensor
    h_star: torch.Tensor  # min of the filter's h* (inf: never finite)


@dataclass
class _BoundChecks:
    """Per-episode `(E,)` counts of the GP-bound checks along the episode."""

    checked: torch.Tensor  # states checked
    above_eta: torch.Tensor  # ‖μ − δ‖ > η(x): the lemma's pointwise bound fails
    above_bar: torch.Tensor  # ‖μ − δ‖ > η̄: the filter's constant bound fails
    outside: torch.Tensor  # η(x) > η̄: outside the region η̄ was taken over
    max_ratio: torch.Tensor  # max ‖μ − δ‖ / η̄
    max_ratio_eta: torch.Tensor  # max ‖μ − δ‖ / η(x)


def _track(scenario, log, episodes, valid: torch.Tensor) -> _Track:
    r = scenario.obstacle_radius
    dist = (log.ee - episodes.center.unsqueeze(0)).norm(dim=-1)  # (T, E)
    inf = torch.tensor(float("inf"), dtype=torch.float64)
    dist_v = torch.where(valid, dist, inf)
    min_dist = dist_v.min(0).values
    q_d, _, _ = reference(scenario)(log.t)
    err2 = ((log.q - q_d.unsqueeze(1)) ** 2).mean(-1)
    n_valid = valid.sum(0).clamp_min(1)
    rmse = (torch.where(valid, err2, torch.zeros_like(err2)).sum(0) / n_valid).sqrt()
    infeasible = (log.extras["feasible"] < 0.5) & valid
    h_star = torch.where(valid, log.extras["h_star"], inf).min(0).values
    return _Track(min_dist, min_dist**2 - r**2, rmse, infeasible.sum(0), h_star)


def _bound_checks(panda, log, episodes, gps, valid: torch.Tensor) -> _BoundChecks:
    """The GP bound along each episode, every GP_CHECK_STRIDE steps: the lemma's
    pointwise bound ‖μ(x) − δ(x)‖ ≤ η(x), the constant ‖μ − δ‖ ≤ η̄ the filter
    used, and η(x) ≤ η̄ (inside the region η̄ was taken over). δ is the
    episode's own: δ(x) = −M(q)⁻¹ c_e (C q' + G) with its scale c_e."""
    T, E = valid.shape
    idx = torch.arange(0, T, GP_CHECK_STRIDE)
    xs = log.states()[idx]  # (K, E, 14)
    vs = valid[idx]
    zeros = torch.zeros(E, dtype=torch.int64)
    c = _BoundChecks(
        checked=vs.sum(0),
        above_eta=zeros.clone(),
        above_bar=zeros.clone(),
        outside=zeros.clone(),
        max_ratio=torch.zeros(E, dtype=torch.float64),
        max_ratio_eta=torch.zeros(E, dtype=torch.float64),
    )
    with torch.no_grad():
        for g, (gp, eta_bar) in enumerate(gps):
            cols = torch.nonzero(episodes.group == g).flatten()
            for c0 in range(0, cols.numel(), _CHECK_CHUNK):
                cc = cols[c0 : c0 + _CHECK_CHUNK]
                _check_chunk(panda, gp, eta_bar, xs, vs, cc, episodes, c)
    return c


def _check_chunk(panda, gp, eta_bar, xs, vs, cc, episodes, c: _BoundChecks) -> None:
    """Add the checks of the episodes ``cc`` (one GP group) to ``c``."""
    x = xs[:, cc][vs[:, cc]]  # (K', 14)
    if x.shape[0] == 0:
        return
    env = cc.unsqueeze(0).expand(xs.shape[0], -1)[vs[:, cc]]
    delta = true_disturbance(panda, x, 1.0) * episodes.scale[env, None]
    e = (gp.mean(x) - delta).norm(dim=-1)
    eta = gp.error_bound(x)
    c.above_eta.index_add_(0, env, (e > eta).long())
    c.above_bar.index_add_(0, env, (e > eta_bar).long())
    c.outside.index_add_(0, env, (eta > eta_bar).long())
    c.max_ratio.scatter_reduce_(0, env, e / eta_bar, reduce="amax")
    c.max_ratio_eta.scatter_reduce_(0, env, e / eta, reduce="amax")


def _finite_or_none(v: float):
    return v if math.isfinite(v) else None


def _safety_summary(track: _Track, checks: _BoundChecks, diverged) -> dict:
    """Safety rates, with and without the GP bound held."""
    safe = (track.min_h >= 0) & ~diverged
    gp_held = checks.above_bar == 0
    n = int(track.min_h.shape[0])
    k_safe = int(safe.sum())
    k_safe_held = int((safe & gp_held).sum())
    n_held = int(gp_held.sum())
    unsafe = track.min_h < 0
    return {
        "episodes": n,
        "safe_episodes": k_safe,
        "safety_rate": k_safe / n,
        "safety_rate_ci95": list(wilson_interval(k_safe, n)),
        "worst_min_h": float(track.min_h.min()),
        "worst_min_h_star": _finite_or_none(float(track.h_star.min())),
        "unsafe_episodes": int(unsafe.sum()),
        "unsafe_with_gp_bound_held": int((unsafe & gp_held).sum()),
        "unsafe_with_gp_bound_violated": int((unsafe & ~gp_held).sum()),
        "gp_bound_held_episodes": n_held,
        "safety_rate_given_gp_bound_held": k_safe_held / n_held if n_held else None,
        "safety_rate_given_gp_bound_held_ci95": list(
            wilson_interval(k_safe_held, n_held)
        ),
    }


def _solver_flag_steps(log, valid) -> dict:
    """Valid steps with each :data:`SOLVER_FLAGS` bit set, over all episodes."""
    flags = log.extras["solver_flags"].to(torch.int64)
    return {
        f"{name}_steps": int(((flags & bit) > 0)[valid].sum())
        for name, bit in SOLVER_FLAGS.items()
    }


def _gp_bound_summary(checks: _BoundChecks) -> dict:
    total = max(int(checks.checked.sum()), 1)
    return {
        "gp_states_checked": int(checks.checked.sum()),
        "gp_bound_violation_fraction": int(checks.above_eta.sum()) / total,
        "gp_error_above_eta_bar_fraction": int(checks.above_bar.sum()) / total,
        "outside_gp_region_fraction": int(checks.outside.sum()) / total,
        "max_gp_error_over_eta": float(checks.max_ratio_eta.max()),
        "max_gp_error_over_eta_bar": float(checks.max_ratio.max()),
        "episodes_gp_bound_violated": int((checks.above_eta > 0).sum()),
        "episodes_gp_error_above_eta_bar": int((checks.above_bar > 0).sum()),
        "episodes_outside_gp_region": int((checks.outside > 0).sum()),
    }


def _faults(log, ctrl) -> list[dict]:
    """The diverged episodes, each with its step and why."""
    return [
        {
            "episode": int(i),
            "step": int(log.diverged_step[i]),
            "reason": FAULT_NAMES.get(int(ctrl.fault[i])) or "simulation unstable",
        }
        for i in torch.nonzero(log.diverged).flatten()
    ]


def _per_episode(track: _Track, checks: _BoundChecks, episodes, diverged) -> dict:
    return {
        "min_h": track.min_h.tolist(),
        "min_distance": track.min_dist.tolist(),
        "infeasible_steps": track.infeasible_steps.tolist(),
        "disturbance_scale": episodes.scale.tolist(),
        "gp_group": episodes.group.tolist(),
        "gp_training_scale": episodes.gp_scale.tolist(),
        "gp_states_checked": checks.checked.tolist(),
        "gp_bound_violated_states": checks.above_eta.tolist(),
        "gp_error_above_eta_bar_states": checks.above_bar.tolist(),
        "outside_gp_region_states": checks.outside.tolist(),
        "max_gp_error_over_eta": checks.max_ratio_eta.tolist(),
        "max_gp_error_over_eta_bar": checks.max_ratio.tolist(),
        "diverged": diverged.tolist(),
    }


def method_result(spec, scenario, panda, log, ctrl, episodes, gps, seconds) -> dict:
    """Per-episode arrays and the per-method summary of one run."""
    valid = log.valid()  # (T, E)
    track = _track(scenario, log, episodes, valid)
    checks = _bound_checks(panda, log, episodes, gps, valid)
    r = scenario.obstacle_radius
    clearance = track.min_dist - r
    infeasible = track.infeasible_steps
    return {
        "kind": spec.kind,
        "spec": dataclasses.asdict(spec),
        **_safety_summary(track, checks, log.diverged),
        "infeasible_step_rate": int(infeasible.sum()) / max(int(valid.sum()), 1),
        "episodes_with_infeasible_steps": int((infeasible > 0).sum()),
        **_solver_flag_steps(log, valid),
        "mean_clearance": float(clearance.mean()),
        "min_clearance": float(clearance.min()),
        "mean_tracking_rmse": float(track.rmse.mean()),
        **_gp_bound_summary(checks),
        "diverged_episodes": int(log.diverged.sum()),
        "faults": _faults(log, ctrl),
        "seconds": seconds,
        "filter_ms_per_step": 1e3 * ctrl.filter_seconds / max(ctrl.step, 1),
        "per_episode": _per_episode(track, checks, episodes, log.diverged),
    }
