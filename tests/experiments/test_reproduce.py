"""The paper's claims (SPEC §7) on a quick reproduction run.

One quick run (7 methods, 3 s, past the obstacle at t ≈ 2.36 s) is shared by
the tests; each claim is its own test so a failing claim is visible alone.
"""

import json

import pytest

from torchcbf.experiments import FrankaScenario
from torchcbf.experiments.reproduce import BOUNDED, LAM0, PRINTED, run_reproduction

FIGURES = ("fig1_trajectory.png", "fig1_h.png", "fig2_h_hstar.png", "fig3_u2.png")


@pytest.fixture(scope="module")
def result(tmp_path_factory):
    out = tmp_path_factory.mktemp("reproduce")
    metrics = run_reproduction(FrankaScenario().quick(), out, progress=False)
    return out, metrics


def test_outputs_written(result):
    out, metrics = result
    for name in FIGURES:
        assert (out / name).stat().st_size > 10_000, name
    on_disk = json.loads((out / "metrics.json").read_text())
    assert on_disk["eta_bar_sq"] == pytest.approx(metrics["eta_bar_sq"])
    for m in on_disk["methods"].values():
        for key in (
            "min_h",
            "min_distance",
            "violation_steps",
            "infeasible_steps",
            "max_abs_torque",
            "max_torque_ratio",
            "tracking_rmse",
            "filter_ms_per_step",
        ):
            assert key in m
    for key in ("torch", "mujoco", "torchcbf", "cpu"):
        assert key in on_disk["versions_and_machine"]


def test_claim1_hocbf_violates(result):
    m = result[1]["methods"]["hocbf"]
    assert m["min_h"] < 0 and m["violation_steps"] > 0


def test_nominal_passes_through_obstacle(result):
    assert result[1]["methods"]["nominal"]["min_h"] < 0


def test_claim2_gp_p_hocbf_lam0_safe_and_feasible(result):
    m = result[1]["methods"][LAM0]
    assert m["min_h"] >= 0
    assert m["violation_steps"] == 0
    assert m["infeasible_steps"] == 0


def test_claim3_bounded_eps_less_conservative(result):
    methods = result[1]["methods"]
    b, z = methods[BOUNDED], methods[LAM0]
    assert b["infeasible_steps"] == 0 and b["violation_steps"] == 0
    assert b["min_distance"] < z["min_distance"]


def test_claim3_printed_lam100_reported(result):
    m = result[1]["methods"][PRINTED]
    assert m["infeasible_steps"] >= 0  # present and counted, never dropped
    assert "first_infeasible_step" in m


def test_claim5_gp_bound_holds_along_runs(result):
    assert result[1]["eta_bar_sq"] > 0
    assert result[1]["bound_violation_fraction"] == 0.0


@pytest.mark.xfail(
    reason="SPEC §7: with constant ε the GP-P-HOCBF row is pointwise at least as "
    "demanding as GP-rHOCBF's, so rHOCBF does not lose feasibility first here",
    strict=False,
)
def test_claim4_rhocbf_loses_feasibility_where_gp_p_hocbf_does_not(result):
    methods = result[1]["methods"]
    assert methods["gp-rhocbf"]["infeasible_steps"] > 0
    assert methods[LAM0]["infeasible_steps"] == 0
