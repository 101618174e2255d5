"""Figures of the cluttered scene: clearance over time per method, and the arm
among the obstacles (3-D, matplotlib), written as PNG."""

from __future__ import annotations

from pathlib import Path

import matplotlib

matplotlib.use("Agg", force=False)
import matplotlib.pyplot as plt  # noqa: E402
import numpy as np  # noqa: E402

__all__ = ["arm_figure", "clearance_figure", "closest_histogram"]

_COLORS = {
    "nominal": "0.5",
    "hocbf": "tab:red",
    "gp-hocbf": "tab:orange",
    "gp-rhocbf": "tab:purple",
    "issf-hocbf": "tab:brown",
    "gp-p-hocbf-lam0": "tab:blue",
    "gp-p-hocbf-bounded": "tab:green",
}


def clearance_figure(t, clearance: dict, path: Path) -> None:
    """Closest arm-sphere distance to an obstacle or the table over time,
    one line per method (``clearance``: label -> `(T,)`), with 0 marked."""
    fig, axes = plt.subplots(1, 2, figsize=(12, 4.4))
    for ax, zoom in zip(axes, (False, True), strict=True):
        for label, c in clearance.items():
            ax.plot(t, c, label=label, color=_COLORS.get(label), lw=1.4)
        ax.axhline(0.0, color="k", lw=0.8)
        ax.set_xlabel("t (s)")
        ax.set_ylabel("closest link clearance (m)")
        ax.grid(alpha=0.3)
        if zoom:
            ax.set_ylim(-0.03, 0.05)
            ax.set_title("zoom on 0 (below: a link sphere inside)")
        else:
            ax.set_title("closest arm sphere to any obstacle or the table")
    axes[0].legend(fontsize=8)
    fig.tight_layout()
    fig.savefig(path, dpi=130)
    plt.close(fig)


def _sphere(ax, c, r, **kw) -> None:
    u, v = np.mgrid[0 : 2 * np.pi : 16j, 0 : np.pi : 9j]
    ax.plot_surface(
        c[0] + r * np.cos(u) * np.sin(v),
        c[1] + r * np.sin(u) * np.sin(v),
        c[2] + r * np.cos(v),
        linewidth=0,
        **kw,
    )


def arm_figure(
    centers, radii, table_height: float, arms: dict, rho, times, path: Path
) -> None:
    """The obstacles (red), the table (grey plane) and the arm's spheres at a
    few instants, one panel per method.

    Args:
        centers, radii: obstacles `(M, 3)`, `(M,)`.
        table_height: ``z_t``.
        arms: label -> sphere centres `(I, G, 3)` at the instants ``times``.
        rho: the arm spheres' radii `(G,)`.
        times: `(I,)` seconds, for the legend.
    """
    n = len(arms)
    fig = plt.figure(figsize=(5.2 * n, 5.2))
    shades = plt.cm.viridis(np.linspace(0.0, 0.9, len(times)))
    for k, (label, p) in enumerate(arms.items()):
        ax = fig.add_subplot(1, n, k + 1, projection="3d")
        for c, r in zip(centers, radii, strict=True):
            _sphere(ax, c, r, color="tab:red", alpha=0.35)
        xx, yy = np.meshgrid(np.linspace(-0.1, 0.8, 2), np.linspace(-0.3, 0.6, 2))
        ax.plot_surface(xx, yy, np.full_like(xx, table_height), color="0.6", alpha=0.25)
        for i, t in enumerate(times):
            for g in range(p.shape[1]):
                _sphere(ax, p[i, g], rho[g], color=shades[i], alpha=0.6)
            ax.plot(*p[i].T, color=shades[i], lw=1.5, label=f"t = {t:.2f} s")
        ax.set_xlim(-0.1, 0.8)
        ax.set_ylim(-0.3, 0.6)
        ax.set_zlim(table_height - 0.05, 0.85)
        ax.set_box_aspect((0.9, 0.9, 0.9))
        ax.view_init(elev=22, azim=-60)
        ax.set_xlabel("x (m)")
        ax.set_ylabel("y (m)")
        ax.set_zlabel("z (m)")
        ax.set_title(label)
        if k == 0:
            ax.legend(fontsize=7, loc="upper left")
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)


def closest_histogram(closest: dict, path: Path) -> None:
    """Per method, the distribution over episodes of the closest clearance
    (``closest``: label -> `(E,)`), with 0 marked."""
    fig, ax = plt.subplots(figsize=(7.5, 4.4))
    values = [v for v in closest.values() if len(v)]
    lo = min(float(np.min(v)) for v in values)
    hi = max(float(np.max(v)) for v in values)
    bins = np.linspace(min(lo, -0.01), hi, 60)
    for label, v in closest.items():
        ax.hist(
            v,
            bins=bins,
            histtype="step",
            lw=1.5,
            color=_COLORS.get(label),
            label=f"{label} ({len(v)} episodes)",
        )
    ax.axvline(0.0, color="k", lw=0.8)
    ax.set_xlabel("closest link clearance over the episode (m; < 0: inside)")
    ax.set_ylabel("episodes")
    ax.set_title("randomised clutter: closest approach per episode")
    ax.legend(fontsize=8)
    ax.grid(alpha=0.3)
    fig.tight_layout()
    fig.savefig(path, dpi=130)
    plt.close(fig)
