"""Shared test helpers: one ``assert_close`` with named tolerances.

Tests take these as fixtures (``assert_close``, ``tol``,
``pick_feasible_infeasible`` in tests/conftest.py) rather than importing this
module."""

from __future__ import annotations

import torch

TOL = {
    "exact": 1e-12,
    "tight": 1e-10,
    "fd": 1e-6,
    "qp": 1e-6,
}


def assert_close(
    actual, expected, tol: str | float = "tight", *, rel: bool = False, msg=""
):
    """Assert ``max |actual - expected| <= tol`` (or relative to ``max |expected|``)."""
    actual = torch.as_tensor(actual, dtype=torch.float64)
    expected = torch.as_tensor(expected, dtype=torch.float64)
    atol = TOL[tol] if isinstance(tol, str) else float(tol)
    assert actual.shape == expected.shape, (
        f"shape {actual.shape} != {expected.shape} {msg}"
    )
    err = (actual - expected).abs().max().item() if actual.numel() else 0.0
    scale = max(expected.abs().max().item(), 1.0) if (rel and expected.numel()) else 1.0
    assert err <= atol * scale, f"max error {err:.3e} > {atol * scale:.3e} {msg}"


def pick_feasible_infeasible(filt, x, u_nom, n_feasible: int, n_infeasible: int):
    """Indices of ``n_feasible`` states whose row is active and feasible, then
    ``n_infeasible`` infeasible ones, under ``filt`` (asserts there are enough)."""
    with torch.no_grad():
        _, info = filt(x, u_nom)
    feas = torch.nonzero(info.feasible & info.active[:, 0]).flatten()[:n_feasible]
    infeas = torch.nonzero(~info.feasible).flatten()[:n_infeasible]
    assert feas.numel() == n_feasible and infeas.numel() == n_infeasible
    return torch.cat([feas, infeas])
