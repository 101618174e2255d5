"""Print the README's Markdown metrics table from a reproduction's metrics.json.

Usage: python scripts/metrics_table.py results/metrics.json
"""

from __future__ import annotations

import json
import sys


def fmt(v, spec):
    return "—" if v is None else format(v, spec)


def main(path: str) -> None:
    r = json.loads(open(path).read())
    print(f"η̄² = {r['eta_bar_sq']:.4g} (η̄ = {r['eta_bar']:.4g}); ", end="")
    print(f"GP bound violations along all runs: {r['bound_violation_fraction']:.3g}\n")
    print(
        "| method | min h (m²) | min dist. (m) | viol. steps | infeas. steps "
        "| max τ/τ_max (box) | max τ/τ_max (no box) | tracking RMSE (rad) "
        "| η̄ exceeded | out of GP region | filter ms/step |"
    )
    print("|---|---|---|---|---|---|---|---|---|---|---|")
    for label, m in r["methods"].items():
        print(
            f"| {label} | {m['min_h']:.2e} | {m['min_distance']:.4f} "
            f"| {m['violation_steps']} | {m['infeasible_steps']} "
            f"| {m['max_torque_ratio']:.2f} | {fmt(m['max_torque_ratio_unboxed'], '.2f')} "
            f"| {m['tracking_rmse']:.3f} | {m['gp_error_above_eta_bar_fraction']:.2f} "
            f"| {m['outside_gp_region_fraction']:.2f} | {m['filter_ms_per_step']:.2f} |"
        )
    print()
    for name, c in r["claims"].items():
        print(
            f"- **{name}**: {'holds' if c['holds'] else 'does NOT hold'}. {c['detail']}"
        )


if __name__ == "__main__":
    main(sys.argv[1] if len(sys.argv) > 1 else "results/metrics.json")
