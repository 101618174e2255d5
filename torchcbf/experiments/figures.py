"""Figures of the Franka reproduction (the paper's Figs. 1–3), written as PNG."""

from __future__ import annotations

from pathlib import Path

import matplotlib

matplotlib.use("Agg", force=False)
import matplotlib.pyplot as plt  # noqa: E402
import numpy as np  # noqa: E402


def _style(label: str) -> dict:
    if label == "nominal":
        return {"color": "0.5", "ls": ":", "lw": 1.2}
    if label == "hocbf":
        return {"color": "tab:red", "lw": 1.5}
    if label == "gp-rhocbf":
        return {"color": "tab:purple", "lw": 1.5}
    if label == "gp-hocbf":
        return {"color": "tab:orange", "lw": 1.2}
    if label == "issf-hocbf":
        return {"color": "tab:brown", "lw": 1.2}
    if "bounded" in label:
        return {"color": "tab:green", "lw": 1.8}
    if label == "gp-p-hocbf lam=0":
        return {"color": "tab:blue", "lw": 1.8}
    if "as printed" in label:
        return {"color": "k", "lw": 1.2, "ls": "--"}
    return {"lw": 0.9, "alpha": 0.7}


def _main_labels(labels: list[str]) -> list[str]:
    """Methods shown in the overview figures (the sweeps go to their own panel)."""
    return [lab for lab in labels if " s=" not in lab]


def trajectory_figure(t, ee, labels, center, radius, path: Path, hidden=()) -> None:
    """End-effector paths in the x–z and x–y planes with the obstacle.

    The axes are fitted to the methods not in ``hidden`` (runs that were
    infeasible throughout and flail over the workspace are drawn, but clipped).
    """
    fig, axes = plt.subplots(1, 2, figsize=(11, 4.6))
    shown = [k for k, lab in enumerate(labels) if lab in _main_labels(labels)]
    fit = [k for k in shown if labels[k] not in hidden]
    for ax, (i, j, names) in zip(axes, ((0, 2, "xz"), (0, 1, "xy")), strict=True):
        for k in shown:
            lab = labels[k] + (" (infeasible; clipped)" if labels[k] in hidden else "")
            ax.plot(ee[:, k, i], ee[:, k, j], label=lab, **_style(labels[k]))
        ax.add_patch(
            plt.Circle((center[i], center[j]), radius, color="tab:red", alpha=0.35)
        )
        ax.plot(center[i], center[j], "x", color="tab:red")
        pts = ee[:, fit][..., [i, j]].reshape(-1, 2)
        lo, hi = pts.min(0), pts.max(0)
        pad = 0.1 * (hi - lo).max() + 0.01
        ax.set_xlim(lo[0] - pad, hi[0] + pad)
        ax.set_ylim(lo[1] - pad, hi[1] + pad)
        ax.set_xlabel(f"{names[0]} (m)")
        ax.set_ylabel(f"{names[1]} (m)")
        ax.set_aspect("equal", adjustable="box")
        ax.grid(alpha=0.3)
    axes[0].set_title("TCP path, x–z plane")
    axes[1].set_title("TCP path, x–y plane (obstacle r = 2 cm)")
    handles, names = axes[1].get_legend_handles_labels()
    fig.legend(handles, names, fontsize=7, loc="lower center", ncol=4, frameon=False)
    fig.tight_layout(rect=(0, 0.1, 1, 1))
    fig.savefig(path, dpi=130)
    plt.close(fig)


def h_figure(t, h, labels, path: Path, hidden=()) -> None:
    """``h(q(t))`` per method with ``h = 0``: overview, zoom on 0, λ sweeps.

    The y-range of the overview is fitted to the methods not in ``hidden``
    (runs infeasible throughout that flail away from the obstacle).
    """
    fig, axes = plt.subplots(1, 3, figsize=(16, 4.4))
    main = _main_labels(labels)
    for k, lab in enumerate(labels):
        if lab in main:
            for ax in axes[:2]:
                ax.plot(t, h[:, k], label=lab, **_style(lab))
        else:
            axes[2].plot(t, h[:, k], label=lab, lw=1.0)
    titles = ("methods", "zoom on h = 0", "λ sweeps (shrink order s)")
    for ax, title in zip(axes, titles, strict=True):
        ax.axhline(0.0, color="k", lw=0.8)
        ax.set_xlabel("t (s)")
        ax.set_ylabel("h(q) (m²)")
        ax.set_title(title)
        ax.grid(alpha=0.3)
    fit = [k for k, lab in enumerate(labels) if lab not in hidden]
    top = float(np.nanmax(h[:, fit]))
    lo = min(float(np.nanmin(h)), -1e-4)
    axes[0].set_ylim(lo - 0.05 * top, 1.1 * top)
    axes[1].set_ylim(3 * lo, 0.01)
    axes[0].legend(fontsize=7)
    axes[2].legend(fontsize=7)
    fig.tight_layout()
    fig.savefig(path, dpi=130)
    plt.close(fig)


def h_hstar_figure(t, h, h_star, labels, chosen, path: Path) -> None:
    """``h`` and ``h*`` of the chosen methods (the paper's Fig. 2)."""
    fig, ax = plt.subplots(figsize=(7.5, 4.4))
    for lab in chosen:
        k = labels.index(lab)
        style = _style(lab)
        ax.plot(t, h[:, k], label=f"h, {lab}", **style)
        ax.plot(t, h_star[:, k], label=f"h*, {lab}", **{**style, "ls": "--"})
    ax.axhline(0.0, color="k", lw=0.8)
    ax.set_xlabel("t (s)")
    ax.set_ylabel("m²")
    ax.set_title("original h and shrunk h* = h − γ₁(h, η̄²)")
    ax.grid(alpha=0.3)
    ax.legend(fontsize=7)
    fig.tight_layout()
    fig.savefig(path, dpi=130)
    plt.close(fig)


def torque_figure(
    t, u, u_unboxed, labels, limit, infeasible, path: Path, joint: int = 1
) -> None:
    """Joint-``joint+1`` torque per method with its bound (the paper's Fig. 3).

    Panels: the QP's torque (box enforced) for methods feasible most of the
    time; the same QP without the box (what the barrier row asks for); methods
    infeasible on most steps, whose relaxed solution is a bang-bang corner of
    the torque box (dots mark infeasible steps).
    """
    fig, axes = plt.subplots(1, 3, figsize=(16, 4.4))
    main = _main_labels(labels)
    for k, lab in enumerate(labels):
        if lab not in main:
            continue
        style = _style(lab)
        bad = infeasible[:, k]
        if bad.mean() > 0.5:
            axes[2].plot(t, u[:, k, joint], label=lab, **{**style, "lw": 0.6})
            axes[2].plot(t[bad], u[bad, k, joint], ".", ms=1.5, color="tab:red")
            continue
        axes[0].plot(t, u[:, k, joint], label=lab, **style)
        if bad.any():
            axes[0].plot(t[bad], u[bad, k, joint], ".", ms=2, color="tab:red")
        req = u_unboxed[:, k, joint]
        axes[1].plot(t, np.where(np.abs(req) < 1e4, req, np.nan), label=lab, **style)
    for ax in axes:
        ax.axhline(limit, color="k", ls="--", lw=0.8)
        ax.axhline(-limit, color="k", ls="--", lw=0.8)
        ax.set_xlabel("t (s)")
        ax.set_ylabel(f"u{joint + 1} (Nm)")
        ax.grid(alpha=0.3)
    axes[0].set_title(f"joint {joint + 1} torque, box enforced (dashed: ±limit)")
    axes[1].set_title("same QP without the torque box")
    axes[2].set_title("infeasible on most steps (relaxed QP)")
    axes[0].legend(fontsize=7)
    axes[2].legend(fontsize=7)
    fig.tight_layout()
    fig.savefig(path, dpi=130)
    plt.close(fig)
