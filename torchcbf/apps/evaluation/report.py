"""What an evaluation shows: the summary table and the ``min_h`` figure."""

from __future__ import annotations

from pathlib import Path

import numpy as np

__all__ = ["min_h_figure", "summary_table"]


def summary_table(result: dict) -> str:
    """A plain-text table of the per-method summary."""
    head = (
        f"{'method':22s} {'safe':>7s} {'95% CI':>15s} {'worst min_h':>12s} "
        f"{'infeas.':>8s} {'clear. m':>9s} {'rmse':>7s} {'GP>eta':>7s} "
        f"{'GP>etabar':>9s} {'max e/eta':>9s} {'outside':>8s} {'unsafe|held':>11s}"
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
            f"{m['max_gp_error_over_eta']:9.3f} "
            f"{m['outside_gp_region_fraction']:8.3f} "
            f"{m['unsafe_with_gp_bound_held']:11d}"
        )
    return "\n".join(lines)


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
