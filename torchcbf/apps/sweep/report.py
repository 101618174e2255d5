"""The sweep's table (rows: cell x method) and figure (safety rate with its
95 % interval and the mean clearance, per cell)."""

from __future__ import annotations

from pathlib import Path

import numpy as np

__all__ = ["ROW_FIELDS", "sweep_figure", "sweep_markdown", "sweep_rows"]

#: the per-method numbers a row of the table carries
ROW_FIELDS = (
    "safety_rate",
    "safety_rate_ci95",
    "worst_min_h",
    "infeasible_step_rate",
    "mean_clearance",
    "mean_tracking_rmse",
    "gp_bound_violation_fraction",
    "diverged_episodes",
)


def sweep_rows(cells, results) -> list[dict]:
    """One row per cell and method: the cell's values, the method, the
    numbers of :data:`ROW_FIELDS`."""
    rows = []
    for i, (cell, result) in enumerate(zip(cells, results, strict=True)):
        for label, m in result["methods"].items():
            row = {"cell": i, **cell.values, "method": label}
            row.update({k: m[k] for k in ROW_FIELDS})
            rows.append(row)
    return rows


def sweep_markdown(rows: list[dict], names: list[str]) -> str:
    """The rows as a Markdown table.

    Example:
        >>> from torchcbf.apps.sweep import sweep_markdown
        >>> row = {"cell": 0, "lam": 50.0, "method": "m", "safety_rate": 0.5,
        ...        "safety_rate_ci95": [0.1, 0.9], "worst_min_h": -1e-4,
        ...        "infeasible_step_rate": 0.0, "mean_clearance": 0.01,
        ...        "mean_tracking_rmse": 0.02, "gp_bound_violation_fraction": 0.0,
        ...        "diverged_episodes": 0}
        >>> print(sweep_markdown([row], ["lam"]).splitlines()[2])
        | 0 | 50.0 | m | 0.500 | [0.100, 0.900] | -1.000e-04 | 0.00e+00 | 0.0100 | 0.0200 | 0.000 | 0 |
    """
    head = [
        "cell",
        *names,
        "method",
        "safe",
        "95% CI",
        "worst min_h",
        "infeas.",
        "clear. m",
        "rmse",
        "GP>eta",
        "diverged",
    ]
    lines = ["| " + " | ".join(head) + " |", "|" + "---|" * len(head)]
    for r in rows:
        lo, hi = r["safety_rate_ci95"]
        cols = [
            str(r["cell"]),
            *(str(r[n]) for n in names),
            r["method"],
            f"{r['safety_rate']:.3f}",
            f"[{lo:.3f}, {hi:.3f}]",
            f"{r['worst_min_h']:.3e}",
            f"{r['infeasible_step_rate']:.2e}",
            f"{r['mean_clearance']:.4f}",
            f"{r['mean_tracking_rmse']:.4f}",
            f"{r['gp_bound_violation_fraction']:.3f}",
            str(r["diverged_episodes"]),
        ]
        lines.append("| " + " | ".join(cols) + " |")
    return "\n".join(lines)


def sweep_figure(rows: list[dict], cell_labels: list[str], path: Path) -> None:
    """Per cell: the safety rate with its 95 % Wilson interval (top) and the
    mean clearance (bottom), one marker series per method."""
    import matplotlib

    matplotlib.use("Agg", force=False)
    import matplotlib.pyplot as plt

    methods = list(dict.fromkeys(r["method"] for r in rows))
    n = len(cell_labels)
    fig, (top, bottom) = plt.subplots(2, 1, figsize=(2.0 + 0.9 * n, 6.0), sharex=True)
    for j, label in enumerate(methods):
        mine = [r for r in rows if r["method"] == label]
        x = np.array([r["cell"] for r in mine]) + 0.1 * (j - (len(methods) - 1) / 2)
        rate = np.array([r["safety_rate"] for r in mine])
        ci = np.array([r["safety_rate_ci95"] for r in mine])
        top.errorbar(
            x, rate, yerr=[rate - ci[:, 0], ci[:, 1] - rate], fmt="o", label=label
        )
        bottom.plot(x, [r["mean_clearance"] for r in mine], "o", label=label)
    top.set_ylabel("safety rate (95% CI)")
    top.set_ylim(-0.02, 1.02)
    top.legend(fontsize=7)
    bottom.axhline(0.0, color="k", lw=0.8)
    bottom.set_ylabel("mean clearance [m]")
    bottom.set_xticks(range(n), cell_labels, rotation=30, ha="right", fontsize=7)
    top.set_title("Sweep: one evaluation per cell")
    fig.tight_layout()
    fig.savefig(path, dpi=120)
    plt.close(fig)
