"""Monte-Carlo safety evaluation of the Franka scenario: many randomised episodes.

Every episode perturbs the obstacle centre (``N(0, σ_c²)`` per axis), the
disturbance scale (``c ~ U[c_lo, c_hi]`` in ``τ_d = c (C q' + G)``, while the
GPs were trained at the scenario's 0.2) and the initial joint positions
(``N(0, σ_q²)``); episodes are split into groups, one GP per group (the same
collected transitions with a different noise draw and subsample per GP seed,
``η̄`` per GP). Each method runs all episodes as one batch of MuJoCo
environments: per control step one :class:`~torchcbf.SafetyFilter` call per GP
group over that group's live environments (never a loop over environments).
Safety is judged on MuJoCo's own end-effector position at every 1 ms step.

What is guaranteed, and when (see also ``docs/guarantees.md``):

- GP-P-HOCBF / GP-rHOCBF keep ``h ≥ 0`` (GP-P-HOCBF: the shrunk set) in
  *continuous time* only if ``‖μ(x) − δ(x)‖ ≤ η̄`` along the whole trajectory.
  That holds with the lemma's ``η(x)`` when (i) every component of ``δ`` lies in
  the RKHS of the kernel with norm ``≤ B_i`` (``B`` here is a data-driven
  *estimate* times a safety factor, not a proof), (ii) the measurement noise is
  bounded by ``σ_v`` (finite-difference errors are not), and (iii) the state
  stays inside the region ``η̄ = max η(x)`` was computed over. A disturbance
  scale other than the training one breaks (i) for the learned ``μ``: such
  episodes are expected to violate the bound and are reported separately.
- Each QP must be feasible; an infeasible step uses the relaxed solution and
  voids the guarantee for that episode (counted, never hidden).
- The loop is sampled (1 kHz zero-order hold, semi-implicit Euler in MuJoCo):
  discretisation is outside the continuous-time theorem, so a tiny negative
  ``h`` with the bound held is a discretisation effect, not a contradiction.
- ``hocbf`` and the nominal carry no guarantee under the disturbance.

Faults: an environment whose state or nominal input is non-finite is masked out
of the filter (it is never fed NaN rows), given a NaN command so the loop
freezes it, and reported (``diverged``); the others continue.
"""

from __future__ import annotations

import dataclasses
import json
import math
import os
import time
from collections.abc import Sequence
from dataclasses import dataclass, replace
from pathlib import Path

import numpy as np
import torch

from torchcbf._validation import ensure_writable_dir
from torchcbf.errors import ConfigurationError, ShapeError
from torchcbf.experiments.config import FrankaScenario, MethodSpec
from torchcbf.experiments.franka import (
    _dataset,
    build_filter,
    collect_transitions,
    fit_gp,
    progress_bar,
    reference,
    true_disturbance,
)
from torchcbf.filter import SafetyFilter
from torchcbf.robots import Panda
from torchcbf.sim import ComputedTorquePD, MujocoLoop

__all__ = [
    "DEFAULT_METHODS",
    "EVALUATION_METHODS",
    "EvaluationController",
    "Randomisation",
    "draw_episodes",
    "run_evaluation",
    "wilson_interval",
]

EVALUATION_METHODS: dict[str, MethodSpec] = {
    "nominal": MethodSpec("nominal", "nominal"),
    "hocbf": MethodSpec("hocbf", "hocbf"),
    "gp-hocbf": MethodSpec("gp-hocbf", "gp-hocbf"),
    "gp-rhocbf": MethodSpec("gp-rhocbf", "gp-rhocbf"),
    "issf-hocbf": MethodSpec("issf-hocbf", "issf-hocbf"),
    "gp-p-hocbf-lam0": MethodSpec(
        "gp-p-hocbf-lam0", "gp-p-hocbf", lam=0.0, shrink_order=1
    ),
    "gp-p-hocbf-bounded": MethodSpec(
        "gp-p-hocbf-bounded",
        "gp-p-hocbf",
        lam=100.0,
        shrink_order=1,
        epsilon="bounded-exp",
        eps_min=0.1,
    ),
}
DEFAULT_METHODS = ("hocbf", "gp-p-hocbf-lam0", "gp-p-hocbf-bounded", "gp-rhocbf")
Z95 = 1.959963984540054  # two-sided 95 % normal quantile
# States between two GP-bound checks along each episode (every 20 ms).
GP_CHECK_STRIDE = 20
_FAULT_NAMES = {0: None, 1: "non-finite state", 2: "non-finite nominal input"}


@dataclass(frozen=True)
class Randomisation:
    """How episodes are perturbed around the scenario.

    Args:
        center_std: ``σ_c`` [m] of the obstacle centre, per axis.
        scale_range: ``(c_lo, c_hi)`` of the uniform disturbance scale.
        q0_std: ``σ_q`` [rad] of the initial joint positions.
    """

    center_std: float = 0.015
    scale_range: tuple[float, float] = (0.1, 0.3)
    q0_std: float = 0.01

    def __post_init__(self) -> None:
        for name in ("center_std", "q0_std"):
            v = getattr(self, name)
            if not (math.isfinite(v) and v >= 0):
                raise ConfigurationError(f"expected `{name}` >= 0 and finite, got {v}")
        lo, hi = self.scale_range
        if not (math.isfinite(lo) and math.isfinite(hi) and 0 <= lo <= hi):
            raise ConfigurationError(
                f"expected `scale_range` (lo, hi) with 0 <= lo <= hi, got {self.scale_range}"
            )


@dataclass
class Episodes:
    """Drawn episodes (shared by every method: common random numbers).

    Attributes:
        center: `(E, 3)` obstacle centres.
        scale: `(E,)` disturbance scales.
        q0: `(E, 7)` initial joint positions.
        group: `(E,)` int64 GP index of each episode.
    """

    center: torch.Tensor
    scale: torch.Tensor
    q0: torch.Tensor
    group: torch.Tensor

    def __len__(self) -> int:
        return int(self.scale.shape[0])


def draw_episodes(
    n: int,
    n_groups: int,
    scenario: FrankaScenario,
    randomisation: Randomisation,
    *,
    seed: int = 0,
) -> Episodes:
    """``n`` episodes in ``n_groups`` contiguous, near-equal GP groups."""
    gen = torch.Generator().manual_seed(int(seed))
    f64 = torch.float64
    c0 = torch.tensor(scenario.obstacle_center, dtype=f64)
    q0 = torch.tensor(scenario.q0, dtype=f64)
    lo, hi = randomisation.scale_range
    center = c0 + randomisation.center_std * torch.randn(n, 3, generator=gen, dtype=f64)
    scale = lo + (hi - lo) * torch.rand(n, generator=gen, dtype=f64)
    q0s = q0 + randomisation.q0_std * torch.randn(n, 7, generator=gen, dtype=f64)
    group = torch.div(torch.arange(n) * n_groups, n, rounding_mode="floor")
    return Episodes(center, scale, q0s, group)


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
class _GPModel:
    seed: int
    gp: object
    eta_bar: float
    rkhs_bound: list


def _fit_gps(
    scenario, panda, n_gps: int, seed: int, progress: bool, cache: Path | None
) -> tuple[list[_GPModel], bool]:
    """``n_gps`` GPs from one collection; the transitions are cached in ``cache``
    (reused when the scenario and seed match: collecting costs minutes)."""
    base = replace(scenario, seed=seed)
    key = json.dumps(dataclasses.asdict(base), sort_keys=True, default=str)
    hit = False
    if cache is not None and cache.exists():
        try:
            saved = torch.load(cache, weights_only=True)
            hit = saved.get("key") == key
        except (OSError, RuntimeError, ValueError, AttributeError):
            hit = False
    if hit:
        x, u, xn, dt = saved["x"], saved["u"], saved["x_next"], float(saved["dt"])
    else:
        x, u, xn, dt = collect_transitions(base, panda, progress=progress)
        if cache is not None:
            torch.save({"key": key, "x": x, "u": u, "x_next": xn, "dt": dt}, cache)
    models = []
    for g in range(n_gps):
        cfg = replace(scenario, seed=seed + g)
        data = _dataset(cfg, panda, x, u, xn, dt)
        gp = fit_gp(cfg, data.dataset)
        eta_bar = float(gp.max_error_bound(data.region))
        models.append(_GPModel(seed + g, gp, eta_bar, gp.rkhs_bound.tolist()))
    return models, hit


class _GivenMean:
    """``mean(x)`` returning this step's precomputed ``μ`` (one GP pass per step
    shared by the nominal and the filter)."""

    def __init__(self) -> None:
        self.value: torch.Tensor | None = None

    def mean(self, x: torch.Tensor) -> torch.Tensor:
        v = self.value
        if v is None or tuple(v.shape[:-1]) != tuple(x.shape[:-1]):
            raise ShapeError("the precomputed GP mean does not match `x`")
        return v

    __call__ = mean


def _make_filter(spec, scenario, panda, gp, eta_bar, center) -> SafetyFilter | None:
    return build_filter(spec, scenario, panda, gp, eta_bar, center=center)


class EvaluationController:
    """Controller ``(t, x) -> (u, extras)`` of one method over all episodes.

    Per step: ``μ`` from each episode's GP (one pass per GP group), the
    computed-torque PD nominal with it, then ONE batched filter call over every
    live environment (per-environment obstacle centre and ``η̄``). Rows with a
    non-finite state or nominal are left out of the filter, get a NaN command
    (the loop then freezes them) and are recorded in ``fault`` / ``fault_step``.

    Args:
        panda: the robot.
        scenario: gains, obstacle radius, torque scale.
        spec: the method.
        gps: one ``(gp, eta_bar)`` per group.
        episodes: the drawn episodes (their ``center`` and ``group``).
        fault_episodes: episodes whose state is overwritten with NaN from
            ``fault_time`` on (fault injection, for testing the fault path).
        fault_time: time [s] of the injected fault.
    """

    def __init__(
        self,
        panda: Panda,
        scenario: FrankaScenario,
        spec: MethodSpec,
        gps: Sequence[tuple[object, float]],
        episodes: Episodes,
        *,
        fault_episodes: Sequence[int] = (),
        fault_time: float = 0.0,
    ) -> None:
        n = len(episodes)
        self.n = n
        self.gps = [gp for gp, _ in gps]
        self.group = episodes.group
        self.center = episodes.center
        self.eta_bar = torch.tensor([float(e) for _, e in gps])[episodes.group]
        self.mean = _GivenMean()
        self.nominal = ComputedTorquePD(
            panda,
            reference(scenario),
            kp=scenario.kp,
            kd=scenario.kd,
            disturbance_model=self.mean,
        )
        self.filter = _make_filter(
            spec, scenario, panda, self.mean, self.eta_bar, self.center
        )
        self.live = torch.arange(n)
        self.fault = torch.zeros(n, dtype=torch.int64)
        self.fault_step = torch.full((n,), -1, dtype=torch.int64)
        self.inject = torch.as_tensor(list(fault_episodes), dtype=torch.int64)
        self.fault_time = float(fault_time)
        self.step = 0
        self.filter_seconds = 0.0

    def _stop(self, rows: torch.Tensor, code: int) -> None:
        new = rows[self.fault[rows] == 0]
        self.fault[new] = code
        self.fault_step[new] = self.step

    def _gp_mean(self, x: torch.Tensor, rows: torch.Tensor) -> torch.Tensor:
        mu = torch.empty(x.shape[0], 7, dtype=x.dtype)
        grp = self.group[rows]
        for g, gp in enumerate(self.gps):
            sel = grp == g
            if bool(sel.any()):
                mu[sel] = gp.mean(x[sel])
        return mu

    def __call__(self, t: float, x: torch.Tensor):
        if self.inject.numel() and t >= self.fault_time:
            x = x.clone()
            x[self.inject] = float("nan")
        n = self.n
        u = torch.full((n, 7), float("nan"), dtype=x.dtype)
        extras = {
            "feasible": torch.ones(n, dtype=torch.float64),
            "slack": torch.zeros(n, dtype=torch.float64),
            "h_star": torch.full((n,), float("nan"), dtype=torch.float64),
        }
        finite = torch.isfinite(x).all(-1)
        if not bool(finite.all()):
            self._stop(torch.nonzero(~finite).flatten(), 1)
        rows = torch.nonzero(self.fault == 0).flatten()
        if rows.numel():
            xr = x[rows]
            self.mean.value = self._gp_mean(xr, rows)
            u_nom = self.nominal(t, xr)
            good = torch.isfinite(u_nom).all(-1)
            if not bool(good.all()):
                self._stop(rows[~good], 2)
                rows, xr, u_nom = rows[good], xr[good], u_nom[good]
                self.mean.value = self.mean.value[good]
        if rows.numel() and self.filter is None:
            u[rows] = u_nom
        elif rows.numel():
            if rows.numel() != self.live.numel():
                # an environment stopped: the per-row buffers follow the live rows
                cbf = self.filter.constraint_modules[0]
                cbf.h.center = self.center[rows]
                cbf.eta_bar = self.eta_bar[rows]
                self.live = rows
            start = time.perf_counter()
            ur, info = self.filter(xr, u_nom)
            self.filter_seconds += time.perf_counter() - start
            u[rows] = ur
            extras["feasible"][rows] = info.feasible.to(torch.float64)
            extras["slack"][rows] = info.slack.to(torch.float64)
            extras["h_star"][rows] = info.diag[0]["h_star"].to(torch.float64)
        self.step += 1
        return u.detach(), extras


def _method_result(spec, scenario, panda, log, ctrl, episodes, gps, seconds) -> dict:
    """Per-episode arrays and the per-method summary of one run."""
    r = scenario.obstacle_radius
    valid = log.valid()  # (T, E)
    T, E = valid.shape
    dist = (log.ee - episodes.center.unsqueeze(0)).norm(dim=-1)  # (T, E)
    inf = torch.tensor(float("inf"), dtype=torch.float64)
    dist_v = torch.where(valid, dist, inf)
    min_dist = dist_v.min(0).values
    min_h = min_dist**2 - r**2
    q_d, _, _ = reference(scenario)(log.t)
    err2 = ((log.q - q_d.unsqueeze(1)) ** 2).mean(-1)
    n_valid = valid.sum(0).clamp_min(1)
    rmse = (torch.where(valid, err2, torch.zeros_like(err2)).sum(0) / n_valid).sqrt()
    infeasible = (log.extras["feasible"] < 0.5) & valid
    infeasible_steps = infeasible.sum(0)
    h_star = torch.where(valid, log.extras["h_star"], inf).min(0).values

    # GP bound along each episode, every GP_CHECK_STRIDE steps.
    idx = torch.arange(0, T, GP_CHECK_STRIDE)
    xs = log.states()[idx]  # (K, E, 14)
    vs = valid[idx]
    above_eta = torch.zeros(E, dtype=torch.int64)
    above_bar = torch.zeros(E, dtype=torch.int64)
    outside = torch.zeros(E, dtype=torch.int64)
    checked = vs.sum(0)
    max_ratio = torch.zeros(E, dtype=torch.float64)
    with torch.no_grad():
        for g, (gp, eta_bar) in enumerate(gps):
            cols = torch.nonzero(episodes.group == g).flatten()
            if cols.numel() == 0:
                continue
            for c0 in range(0, cols.numel(), 256):
                cc = cols[c0 : c0 + 256]
                x = xs[:, cc][vs[:, cc]]  # (K', 14)
                if x.shape[0] == 0:
                    continue
                env = cc.unsqueeze(0).expand(len(idx), -1)[vs[:, cc]]
                delta = episodes.scale[env].unsqueeze(-1) * true_disturbance(
                    panda, x, 1.0
                )
                e = (gp.mean(x) - delta).norm(dim=-1)
                eta = gp.error_bound(x)
                above_eta.index_add_(0, env, (e > eta).long())
                above_bar.index_add_(0, env, (e > eta_bar).long())
                outside.index_add_(0, env, (eta > eta_bar).long())
                max_ratio.scatter_reduce_(0, env, e / eta_bar, reduce="amax")
    diverged = log.diverged
    safe = (min_h >= 0) & ~diverged
    gp_held = above_bar == 0
    n = E
    k_safe = int(safe.sum())
    k_safe_held = int((safe & gp_held).sum())
    n_held = int(gp_held.sum())
    lo, hi = wilson_interval(k_safe, n)
    lo_h, hi_h = wilson_interval(k_safe_held, n_held)
    total_valid = int(valid.sum())
    total_checked = max(int(checked.sum()), 1)
    unsafe = min_h < 0
    faults = [
        {
            "episode": int(i),
            "step": int(log.diverged_step[i]),
            "reason": _FAULT_NAMES.get(int(ctrl.fault[i])) or "simulation unstable",
        }
        for i in torch.nonzero(diverged).flatten()
    ]
    summary = {
        "kind": spec.kind,
        "spec": dataclasses.asdict(spec),
        "episodes": n,
        "safe_episodes": k_safe,
        "safety_rate": k_safe / n,
        "safety_rate_ci95": [lo, hi],
        "worst_min_h": float(min_h.min()),
        "worst_min_h_star": _finite_or_none(float(h_star.min())),
        "unsafe_episodes": int(unsafe.sum()),
        "unsafe_with_gp_bound_held": int((unsafe & gp_held).sum()),
        "unsafe_with_gp_bound_violated": int((unsafe & ~gp_held).sum()),
        "gp_bound_held_episodes": n_held,
        "safety_rate_given_gp_bound_held": k_safe_held / n_held if n_held else None,
        "safety_rate_given_gp_bound_held_ci95": [lo_h, hi_h],
        "infeasible_step_rate": int(infeasible_steps.sum()) / max(total_valid, 1),
        "episodes_with_infeasible_steps": int((infeasible_steps > 0).sum()),
        "mean_clearance": float((min_dist - r).mean()),
        "min_clearance": float((min_dist - r).min()),
        "mean_tracking_rmse": float(rmse.mean()),
        "gp_states_checked": int(checked.sum()),
        "gp_bound_violation_fraction": int(above_eta.sum()) / total_checked,
        "gp_error_above_eta_bar_fraction": int(above_bar.sum()) / total_checked,
        "outside_gp_region_fraction": int(outside.sum()) / total_checked,
        "episodes_gp_bound_violated": int((above_eta > 0).sum()),
        "episodes_gp_error_above_eta_bar": int((above_bar > 0).sum()),
        "episodes_outside_gp_region": int((outside > 0).sum()),
        "diverged_episodes": int(diverged.sum()),
        "faults": faults,
        "seconds": seconds,
        "filter_ms_per_step": 1e3 * ctrl.filter_seconds / max(ctrl.step, 1),
        "per_episode": {
            "min_h": min_h.tolist(),
            "min_distance": min_dist.tolist(),
            "infeasible_steps": infeasible_steps.tolist(),
            "gp_error_above_eta_bar_states": above_bar.tolist(),
            "max_gp_error_over_eta_bar": max_ratio.tolist(),
            "diverged": diverged.tolist(),
        },
    }
    return summary


def _finite_or_none(v: float):
    return v if math.isfinite(v) else None


def _writable(out_dir) -> Path:
    return ensure_writable_dir(out_dir, "out_dir")


def _write_json(path: Path, result: dict) -> None:
    tmp = path.with_suffix(".json.tmp")
    tmp.write_text(json.dumps(result, indent=2))
    os.replace(tmp, path)


def min_h_figure(methods: dict, path: Path) -> None:
    """Strip plot of each episode's ``min_t h`` per method (symlog scale)."""
    import matplotlib

    matplotlib.use("Agg", force=False)
    import matplotlib.pyplot as plt

    labels = list(methods)
    fig, ax = plt.subplots(figsize=(1.8 + 1.6 * len(labels), 4.2))
    rng = np.random.default_rng(0)
    for i, lab in enumerate(labels):
        v = np.asarray(methods[lab]["per_episode"]["min_h"])
        x = i + rng.uniform(-0.25, 0.25, v.size)
        bad = v < 0
        ax.scatter(x[~bad], v[~bad], s=5, alpha=0.5, color="tab:blue")
        ax.scatter(x[bad], v[bad], s=7, alpha=0.8, color="tab:red")
        ax.boxplot([v], positions=[i], widths=0.6, showfliers=False)
    ax.axhline(0.0, color="k", lw=0.8)
    ax.set_yscale("symlog", linthresh=1e-5)
    ax.set_xticks(range(len(labels)), labels, rotation=15, fontsize=8)
    ax.set_ylabel(r"episode $\min_t h$  [m$^2$]  (red: $<0$)")
    ax.set_title("Monte-Carlo: minimum barrier value per episode")
    fig.tight_layout()
    fig.savefig(path, dpi=120)
    plt.close(fig)


def _method_specs(methods) -> list[MethodSpec]:
    if methods is None:
        methods = DEFAULT_METHODS
    if isinstance(methods, str):
        methods = [m.strip() for m in methods.split(",") if m.strip()]
    specs = []
    for m in methods:
        if isinstance(m, MethodSpec):
            specs.append(m)
        elif m in EVALUATION_METHODS:
            specs.append(EVALUATION_METHODS[m])
        else:
            raise ConfigurationError(
                f"unknown method {m!r} in `methods`; expected one of "
                f"{', '.join(EVALUATION_METHODS)} (or a MethodSpec)"
            )
    if not specs:
        raise ConfigurationError("expected at least one method in `methods`")
    labels = [s.label for s in specs]
    if len(set(labels)) != len(labels):
        raise ConfigurationError(f"method labels in `methods` must be unique: {labels}")
    return specs


def _positive_int(value, name: str) -> int:
    if isinstance(value, bool) or not isinstance(value, (int, np.integer)) or value < 1:
        raise ConfigurationError(f"expected `{name}` a positive int, got {value!r}")
    return int(value)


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
) -> dict:
    """Monte-Carlo evaluation; writes ``evaluation.json`` and ``min_h.png``.

    Cost, measured on the 2-core development machine: ≈ 65 ms per 1 ms control
    step at 1000 episodes (≈ 30 ms MuJoCo stepping, ≈ 23 ms filter, the rest
    nominal and GP mean), i.e. ≈ 3.3 min per method per 1000 episodes at the
    default 3 s horizon: ≈ 13 min for the 4 default methods, plus the GP data
    collection (≈ 4 min, once: cached in ``out_dir/gp_transitions.pt`` and
    reused while the scenario and seed are unchanged). Cost scales linearly in
    ``episodes`` and ``horizon``; 250 episodes take ≈ 3.5 min.

    The JSON is rewritten after the GPs and after every method (``status``
    ``"running"``, then ``"complete"``; ``"interrupted"`` on Ctrl-C, keeping the
    finished methods).

    Args:
        out_dir: output directory (created).
        episodes: episodes per method (all methods see the same episodes).
        methods: names from :data:`EVALUATION_METHODS` (a list or a
            comma-separated string) or :class:`MethodSpec` s; default
            :data:`DEFAULT_METHODS`.
        seed: seed of the episode draws and of the GP data (GP ``g`` uses
            ``seed + g`` for its noise and subsample).
        horizon: simulated seconds per episode (3 s covers the obstacle pass
            at t ≈ 2.36 s).
        gp_seeds: number of GPs; episodes are split into that many groups.
        progress: tqdm progress bars.
        scenario: the base scenario (default :class:`FrankaScenario`).
        randomisation: the episode perturbations (default :class:`Randomisation`).
        fault_episodes: episodes whose state is set to NaN at ``horizon / 2``
            (fault injection).

    Returns:
        The result dict that was written.

    Raises:
        ConfigurationError: bad counts, unknown method, unwritable ``out_dir``,
            ``fault_episodes`` out of range.
    """
    episodes = _positive_int(episodes, "episodes")
    gp_seeds = _positive_int(gp_seeds, "gp_seeds")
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
    specs = _method_specs(methods)
    scenario = FrankaScenario() if scenario is None else scenario
    randomisation = Randomisation() if randomisation is None else randomisation
    out = _writable(out_dir)
    json_path = out / "evaluation.json"
    start = time.perf_counter()

    from torchcbf.experiments.reproduce import machine_info

    result = {
        "status": "running",
        "settings": {
            "episodes": episodes,
            "methods": [s.label for s in specs],
            "seed": seed,
            "horizon": horizon,
            "dt": None,
            "gp_seeds": gp_seeds,
            "gp_check_stride_steps": GP_CHECK_STRIDE,
            "randomisation": dataclasses.asdict(randomisation),
            "fault_episodes": faults,
            "nominal": "computed-torque PD with the GP mean",
            "safe_means": "min over valid steps of h (MuJoCo TCP) >= 0 and not diverged",
            "gp_bound_held_means": "||mu - delta|| <= eta_bar at every checked state",
        },
        "gps": [],
        "methods": {},
        "timings": {},
        "versions_and_machine": machine_info(),
    }
    try:
        torch.manual_seed(seed)
        panda = Panda()
        t0 = time.perf_counter()
        models, cached = _fit_gps(
            scenario, panda, gp_seeds, seed, progress, out / "gp_transitions.pt"
        )
        result["timings"]["gp_seconds"] = time.perf_counter() - t0
        result["timings"]["gp_transitions_cached"] = cached
        eps = draw_episodes(episodes, gp_seeds, scenario, randomisation, seed=seed)
        for g, mdl in enumerate(models):
            result["gps"].append(
                {
                    "seed": mdl.seed,
                    "eta_bar": mdl.eta_bar,
                    "eta_bar_sq": mdl.eta_bar**2,
                    "rkhs_bound": mdl.rkhs_bound,
                    "episodes": int((eps.group == g).sum()),
                }
            )
        _write_json(json_path, result)
        gps = [(m.gp, m.eta_bar) for m in models]
        bar = progress_bar(specs, progress, desc="methods")
        for spec in bar:
            t0 = time.perf_counter()
            ctrl = EvaluationController(
                panda,
                scenario,
                spec,
                gps,
                eps,
                fault_episodes=faults,
                fault_time=horizon / 2,
            )
            loop = MujocoLoop(panda, episodes, disturbance_scale=eps.scale)
            result["settings"]["dt"] = loop.dt
            with torch.no_grad(), _quiet_divergence():
                log = loop.run(ctrl, horizon, q0=eps.q0, progress=progress)
            seconds = time.perf_counter() - t0
            result["methods"][spec.label] = _method_result(
                spec, scenario, panda, log, ctrl, eps, gps, seconds
            )
            del log
            result["timings"]["total_seconds"] = time.perf_counter() - start
            _write_json(json_path, result)
            min_h_figure(result["methods"], out / "min_h.png")
        result["status"] = "complete"
    except KeyboardInterrupt:
        result["status"] = "interrupted"
        raise
    finally:
        result["timings"]["total_seconds"] = time.perf_counter() - start
        _write_json(json_path, result)
    return result


class _quiet_divergence:
    """Divergence is reported in the results; silence the loop's warning."""

    def __enter__(self):
        import warnings

        from torchcbf.errors import NumericalWarning

        self._cm = warnings.catch_warnings()
        self._cm.__enter__()
        warnings.simplefilter("ignore", NumericalWarning)
        return self

    def __exit__(self, *exc):
        return self._cm.__exit__(*exc)


def summary_table(result: dict) -> str:
    """A plain-text table of the per-method summary."""
    head = (
        f"{'method':22s} {'safe':>7s} {'95% CI':>15s} {'worst min_h':>12s} "
        f"{'infeas.':>8s} {'clear. m':>9s} {'rmse':>7s} {'GP>eta':>7s} "
        f"{'GP>etabar':>9s} {'outside':>8s} {'unsafe|held':>11s}"
    )
    lines = [head]
    for lab, m in result["methods"].items():
        lo, hi = m["safety_rate_ci95"]
        lines.append(
            f"{lab:22s} {m['safety_rate']:7.3f} [{lo:.3f}, {hi:.3f}] "
            f"{m['worst_min_h']:12.3e} {m['infeasible_step_rate']:8.2e} "
            f"{m['mean_clearance']:9.4f} {m['mean_tracking_rmse']:7.4f} "
            f"{m['gp_bound_violation_fraction']:7.3f} "
            f"{m['gp_error_above_eta_bar_fraction']:9.3f} "
            f"{m['outside_gp_region_fraction']:8.3f} "
            f"{m['unsafe_with_gp_bound_held']:11d}"
        )
    return "\n".join(lines)
