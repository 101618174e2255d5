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

__all__ = [
    "GP_CHECK_STRIDE",
    "PER_EPISODE_FIELDS",
    "Z95",
    "episode_measures",
    "method_result",
    "method_summary",
    "wilson_interval",
]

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


def _safety_summary(m: dict) -> dict:
    """Safety rates, with and without the GP bound held (``m``: the per-episode
    tensors of :func:`_episode_tensors`)."""
    min_h, diverged = m["min_h"], m["diverged"]
    safe = (min_h >= 0) & ~diverged
    gp_held = m["gp_error_above_eta_bar_states"] == 0
    n = int(min_h.shape[0])
    k_safe = int(safe.sum())
    k_safe_held = int((safe & gp_held).sum())
    n_held = int(gp_held.sum())
    unsafe = min_h < 0
    return {
        "episodes": n,
        "safe_episodes": k_safe,
        "safety_rate": k_safe / n,
        "safety_rate_ci95": list(wilson_interval(k_safe, n)),
        "worst_min_h": float(min_h.min()),
        "worst_min_h_star": _finite_or_none(float(m["min_h_star"].min())),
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
    """Per episode, the valid steps with each :data:`SOLVER_FLAGS` bit set."""
    flags = log.extras["solver_flags"].to(torch.int64)
    return {
        f"{name}_steps": (((flags & bit) > 0) & valid).sum(0).tolist()
        for name, bit in SOLVER_FLAGS.items()
    }


def _gp_bound_summary(m: dict) -> dict:
    checked = int(m["gp_states_checked"].sum())
    total = max(checked, 1)
    violated = m["gp_bound_violated_states"]
    above_bar = m["gp_error_above_eta_bar_states"]
    outside = m["outside_gp_region_states"]
    return {
        "gp_states_checked": checked,
        "gp_bound_violation_fraction": int(violated.sum()) / total,
        "gp_error_above_eta_bar_fraction": int(above_bar.sum()) / total,
        "outside_gp_region_fraction": int(outside.sum()) / total,
        "max_gp_error_over_eta": float(m["max_gp_error_over_eta"].max()),
        "max_gp_error_over_eta_bar": float(m["max_gp_error_over_eta_bar"].max()),
        "episodes_gp_bound_violated": int((violated > 0).sum()),
        "episodes_gp_error_above_eta_bar": int((above_bar > 0).sum()),
        "episodes_outside_gp_region": int((outside > 0).sum()),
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


#: The JSON's ``per_episode`` arrays (what :func:`_per_episode` writes).
PER_EPISODE_FIELDS = (
    "min_h",
    "min_distance",
    "infeasible_steps",
    "disturbance_scale",
    "gp_group",
    "gp_training_scale",
    "gp_states_checked",
    "gp_bound_violated_states",
    "gp_error_above_eta_bar_states",
    "outside_gp_region_states",
    "max_gp_error_over_eta",
    "max_gp_error_over_eta_bar",
    "diverged",
)
# The measures that only enter the summary (a sum, mean or min over episodes).
_SUMMARY_ONLY = (
    "tracking_rmse",
    "min_h_star",
    "valid_steps",
    *(f"{name}_steps" for name in SOLVER_FLAGS),
)
_DTYPES = {
    "diverged": torch.bool,
    "gp_group": torch.int64,
    "infeasible_steps": torch.int64,
    "gp_states_checked": torch.int64,
    "gp_bound_violated_states": torch.int64,
    "gp_error_above_eta_bar_states": torch.int64,
    "outside_gp_region_states": torch.int64,
    "valid_steps": torch.int64,
    **{f"{name}_steps": torch.int64 for name in SOLVER_FLAGS},
}


def episode_measures(scenario, panda, log, ctrl, episodes, gps) -> dict:
    """Every per-episode number of one run, as plain lists (JSON-able): the
    ``per_episode`` arrays of the results plus what the summary aggregates
    (tracking RMSE, min ``h*``, valid and solver-flag steps), and ``faults``
    (episode indices local to ``episodes``).

    The summary is a function of these alone (:func:`method_summary`), so the
    measures of disjoint batches of episodes, concatenated, summarise exactly
    like one run over all of them (float64 lists round-trip exactly)."""
    valid = log.valid()  # (T, E)
    track = _track(scenario, log, episodes, valid)
    checks = _bound_checks(panda, log, episodes, gps, valid)
    return {
        **_per_episode(track, checks, episodes, log.diverged),
        "tracking_rmse": track.rmse.tolist(),
        "min_h_star": track.h_star.tolist(),
        "valid_steps": valid.sum(0).tolist(),
        **_solver_flag_steps(log, valid),
        "faults": _faults(log, ctrl),
    }


def _episode_tensors(per: dict) -> dict:
    return {
        k: torch.tensor(per[k], dtype=_DTYPES.get(k, torch.float64))
        for k in (*PER_EPISODE_FIELDS, *_SUMMARY_ONLY)
    }


def method_summary(
    spec, scenario, measures: dict, seconds: float, filter_ms_per_step: float
) -> dict:
    """The per-method summary (and ``per_episode`` arrays) from the
    :func:`episode_measures` of all episodes."""
    m = _episode_tensors(measures)
    clearance = m["min_distance"] - scenario.obstacle_radius
    infeasible = m["infeasible_steps"]
    valid_steps = int(m["valid_steps"].sum())
    return {
        "kind": spec.kind,
        "spec": dataclasses.asdict(spec),
        **_safety_summary(m),
        "infeasible_step_rate": int(infeasible.sum()) / max(valid_steps, 1),
        "episodes_with_infeasible_steps": int((infeasible > 0).sum()),
        **{f"{n}_steps": int(m[f"{n}_steps"].sum()) for n in SOLVER_FLAGS},
        "mean_clearance": float(clearance.mean()),
        "min_clearance": float(clearance.min()),
        "mean_tracking_rmse": float(m["tracking_rmse"].mean()),
        **_gp_bound_summary(m),
        "diverged_episodes": int(m["diverged"].sum()),
        "faults": list(measures["faults"]),
        "seconds": seconds,
        "filter_ms_per_step": filter_ms_per_step,
        "per_episode": {k: measures[k] for k in PER_EPISODE_FIELDS},
    }


def method_result(spec, scenario, panda, log, ctrl, episodes, gps, seconds) -> dict:
    """Per-episode arrays and the per-method summary of one run."""
    measures = episode_measures(scenario, panda, log, ctrl, episodes, gps)
    filter_ms = 1e3 * ctrl.filter_seconds / max(ctrl.step, 1)
    return method_summary(spec, scenario, measures, seconds, filter_ms)
