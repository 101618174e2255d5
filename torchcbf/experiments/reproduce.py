"""``torchcbf reproduce``: the whole Franka pipeline, metrics.json and figures."""

from __future__ import annotations

import contextlib
import dataclasses
import json
import os
import platform
import time
from pathlib import Path

import mujoco
import numpy as np
import torch

import torchcbf
from torchcbf.experiments import figures
from torchcbf.experiments.config import FrankaScenario
from torchcbf.experiments.franka import (
    collect_gp_data,
    fit_gp,
    gp_bound_check,
    method_metrics,
    run_methods,
)
from torchcbf.robots import Panda

SWEEP_S1 = (
    "gp-p-hocbf lam=0",
    "gp-p-hocbf s=1 lam=5",
    "gp-p-hocbf s=1 lam=10",
    "gp-p-hocbf s=1 lam=15",
)
SWEEP_S0 = tuple(f"gp-p-hocbf s=0 lam={lam}" for lam in (0, 20, 40, 60, 80))
LAM0 = "gp-p-hocbf lam=0"
PRINTED = "gp-p-hocbf lam=100 (as printed)"
BOUNDED = "gp-p-hocbf lam=100 bounded eps_min=0.1"


def machine_info() -> dict:
    """CPU, cores and library versions, for every results file."""
    return {
        "cpu": _cpu_name(),
        "cores": os.cpu_count(),
        "torch_threads": torch.get_num_threads(),
        "platform": platform.platform(),
        "python": platform.python_version(),
        "torch": torch.__version__,
        "mujoco": mujoco.__version__,
        "torchcbf": torchcbf.__version__,
    }


def _cpu_name() -> str:
    """The CPU's model name with its family and model numbers: a virtual
    machine often reports only "AMD EPYC", a name hosts of different
    generations (and speeds) share; the numbers tell them apart."""
    fields: dict[str, str] = {}
    with contextlib.suppress(OSError):
        for line in Path("/proc/cpuinfo").read_text().splitlines():
            key, _, value = line.partition(":")
            fields.setdefault(key.strip(), value.strip())
    name = fields.get("model name") or platform.processor() or platform.machine()
    if "cpu family" in fields and "model" in fields:
        return f"{name} (family {fields['cpu family']}, model {fields['model']})"
    return name


def _sweep(metrics: dict, labels) -> list[tuple[str, float, bool]]:
    rows = []
    for lab in labels:
        if lab in metrics:
            m = metrics[lab]
            ok = m["infeasible_steps"] == 0 and m["violation_steps"] == 0
            rows.append((lab, m["min_distance"], ok))
    return rows


def _ratio(v) -> str:
    """A torque ratio as the claim texts print it (``—`` when not recorded)."""
    return "—" if v is None else f"{v:.3f}"


def evaluate_claims(metrics: dict, gp_check: dict) -> dict:
    """The paper's five claims, each with whether it holds here and the numbers.

    Shrink order ``s = 0`` (shrinking ``h`` itself) is reported as a heuristic:
    it is not the paper's construction and no proof covers it when ``λ > 0``
    (``docs/method.md``).
    """
    claims = {}
    if "hocbf" in metrics:
        m = metrics["hocbf"]
        claims["1_hocbf_violates"] = {
            "holds": m["min_h"] < 0,
            "detail": f"hocbf min_h = {m['min_h']:.3e}, violation_steps = {m['violation_steps']}",
        }
    if LAM0 in metrics:
        m = metrics[LAM0]
        claims["2_gp_p_hocbf_lam0_safe"] = {
            "holds": m["min_h"] >= 0
            and m["violation_steps"] == 0
            and m["infeasible_steps"] == 0,
            "detail": f"min_h = {m['min_h']:.3e}, infeasible_steps = {m['infeasible_steps']}",
        }
    parts, holds = [], True
    for name, labels in (("s=1", SWEEP_S1), ("s=0 (heuristic)", SWEEP_S0)):
        rows = [r for r in _sweep(metrics, labels) if r[2]]
        dists = [d for _, d, _ in rows]
        mono = all(b <= a + 1e-6 for a, b in zip(dists, dists[1:], strict=False))
        if len(rows) >= 2:
            holds &= mono
            parts.append(
                f"{name}: "
                + ", ".join(f"{lab.split('lam=')[1]}→{d:.3f} m" for lab, d, _ in rows)
                + (" (falls with λ)" if mono else " (NOT monotone)")
            )
    if BOUNDED in metrics and LAM0 in metrics:
        b, z = metrics[BOUNDED], metrics[LAM0]
        ok = (
            b["infeasible_steps"] == 0
            and b["violation_steps"] == 0
            and b["min_distance"] < z["min_distance"]
        )
        holds &= ok
        parts.append(
            f"bounded ε λ=100: feasible={b['infeasible_steps'] == 0}, safe={b['violation_steps'] == 0},"
            f" clearance {b['min_distance']:.3f} m vs λ=0 {z['min_distance']:.3f} m"
        )
    if PRINTED in metrics:
        p = metrics[PRINTED]
        parts.append(
            f"λ=100 as printed: infeasible_steps = {p['infeasible_steps']} "
            f"(first at step {p['first_infeasible_step']}), min_h = {p['min_h']:.3e}"
        )
    if parts:
        claims["3_conservatism_tradeoff"] = {
            "holds": bool(holds),
            "detail": "; ".join(parts),
        }
    if "gp-rhocbf" in metrics and LAM0 in metrics:
        r, z = metrics["gp-rhocbf"], metrics[LAM0]
        claims["4_rhocbf_infeasible_where_gp_p_hocbf_feasible"] = {
            "holds": r["infeasible_steps"] > 0 and z["infeasible_steps"] == 0,
            "detail": (
                f"gp-rhocbf: infeasible_steps = {r['infeasible_steps']}, peak |u2| = "
                f"{r['max_abs_torque'][1]:.2f} Nm, max torque ratio (unboxed QP) = "
                f"{_ratio(r['max_torque_ratio_unboxed'])}; gp-p-hocbf λ=0: infeasible_steps = "
                f"{z['infeasible_steps']}, peak |u2| = {z['max_abs_torque'][1]:.2f} Nm, "
                f"ratio (unboxed) = {_ratio(z['max_torque_ratio_unboxed'])}. With constant ε the "
                "GP-P-HOCBF row is pointwise at least as demanding as GP-rHOCBF's (their "
                "right-hand sides differ by (‖a_D‖ − η̄/2)² ≥ 0), so any feasibility "
                "advantage can only come from the path."
            ),
        }
    claims["5_gp_bound"] = {
        "holds": gp_check["bound_violation_fraction"] == 0.0,
        "detail": (
            f"‖μ − δ‖ > η(x) on a fraction {gp_check['bound_violation_fraction']:.3g} of "
            f"{gp_check['states_checked']} states along the runs; max ‖μ − δ‖/η(x) = "
            f"{gp_check['max_error_over_eta']:.3g}"
        ),
    }
    return claims


def _json_default(o):
    if isinstance(o, torch.Tensor):
        return o.tolist()
    if isinstance(o, np.ndarray | np.generic):
        return o.tolist()
    if isinstance(o, Path):
        return str(o)
    raise TypeError(f"not JSON serialisable: {type(o).__name__}")


@contextlib.contextmanager
def torch_threads(n: int | None):
    """Run a block with ``torch.set_num_threads(n)``, restoring the old value.

    The closed loop makes many small (B = 1) calls per step; on a shared
    2-core machine one intra-op thread avoids spin-waiting and is about 3x
    faster than two.
    """
    old = torch.get_num_threads()
    if n is not None:
        torch.set_num_threads(n)
    try:
        yield
    finally:
        torch.set_num_threads(old)


def run_reproduction(
    config: FrankaScenario,
    out_dir: str | Path,
    *,
    progress: bool = True,
    num_threads: int | None = 1,
) -> dict:
    """Run the pipeline and write ``metrics.json`` and the figures to ``out_dir``.

    Args:
        config: the scenario.
        out_dir: output directory (created).
        progress: show tqdm bars.
        num_threads: torch intra-op threads during the run (``None``: leave as is).

    Returns:
        The metrics dictionary that was written.
    """
    with torch_threads(num_threads):
        return _run_reproduction(config, Path(out_dir), progress)


def _run_reproduction(config: FrankaScenario, out: Path, progress: bool) -> dict:
    out.mkdir(parents=True, exist_ok=True)
    torch.manual_seed(config.seed)
    timings = {}
    start = time.perf_counter()
    panda = Panda()

    t0 = time.perf_counter()
    data = collect_gp_data(config, panda, progress=progress)
    gp = fit_gp(config, data.dataset)
    eta_bar = gp.max_error_bound(data.region)
    data.dataset.save(out / "gp_dataset.npz")
    timings["gp_seconds"] = time.perf_counter() - t0

    t0 = time.perf_counter()
    log, controller = run_methods(config, panda, gp, eta_bar, progress=progress)
    timings["simulation_seconds"] = time.perf_counter() - t0

    metrics = method_metrics(config, panda, log, controller, gp, eta_bar)
    stride = 10
    states = log.states()[::stride].reshape(-1, 14)
    valid = log.valid()[::stride].reshape(-1)
    gp_check = gp_bound_check(
        panda, gp, states[valid], config.disturbance_scale, eta_bar
    )
    claims = evaluate_claims(metrics, gp_check)

    labels = [m.label for m in config.methods]
    t = log.t.numpy()
    center = np.array(config.obstacle_center)
    h = log.extras["h"].numpy()
    h_star = log.extras["h_star"].numpy()
    infeasible = log.extras["feasible"].numpy() < 0.5
    hidden = [lab for k, lab in enumerate(labels) if infeasible[:, k].mean() > 0.5]
    figures.trajectory_figure(
        t,
        log.ee.numpy(),
        labels,
        center,
        config.obstacle_radius,
        out / "fig1_trajectory.png",
        hidden=hidden,
    )
    figures.h_figure(t, h, labels, out / "fig1_h.png", hidden=hidden)
    chosen = [lab for lab in (LAM0, BOUNDED) if lab in labels]
    figures.h_hstar_figure(t, h, h_star, labels, chosen, out / "fig2_h_hstar.png")
    limit = float(panda.torque_limits[1] * config.torque_scale)
    figures.torque_figure(
        t,
        log.u_cmd.numpy(),
        log.extras["u_unboxed"].numpy(),
        labels,
        limit,
        infeasible,
        out / "fig3_u2.png",
    )
    timings["total_seconds"] = time.perf_counter() - start

    result = {
        "eta_bar_sq": eta_bar**2,
        "eta_bar": eta_bar,
        "eta_bar_data_independent_sq": gp.data_independent_bound() ** 2,
        "rkhs_bound": gp.rkhs_bound.tolist() if hasattr(gp, "rkhs_bound") else None,
        "gp_beta": gp.beta.tolist(),
        "gp_points": len(data.dataset),
        "gp_transitions_collected": data.n_transitions,
        "gp_region_states": int(data.region.shape[0]),
        "bound_violation_fraction": gp_check["bound_violation_fraction"],
        "gp_bound_check": gp_check,
        "claims": claims,
        "methods": metrics,
        "config": dataclasses.asdict(config),
        "versions_and_machine": machine_info(),
        "timings": timings,
    }
    (out / "metrics.json").write_text(
        json.dumps(result, indent=2, default=_json_default)
    )
    return result
