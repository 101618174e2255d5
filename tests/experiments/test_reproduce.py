"""The paper's claims on reproduction runs.

The default run uses a small scenario (seconds, not minutes): the arm starts
halfway to the obstacle, the reference is 0.8 s long and passes the obstacle
at t ≈ 0.47 s, the GP has 60 points from one round of two rollouts, and three
methods run for 0.5 s. It checks the outputs, claims 1 to 3 and the metrics'
consistency. The quick run (7 methods, 3 s, past the obstacle at t ≈ 2.36 s,
the full GP collection) checks every claim the README states, under
``-m slow``; each claim is its own test so a failing claim is visible alone.
"""

import json
from dataclasses import replace

import pytest

from torchcbf.experiments import FrankaScenario
from torchcbf.experiments.reproduce import BOUNDED, LAM0, PRINTED, run_reproduction

FIGURES = ("fig1_trajectory.png", "fig1_h.png", "fig2_h_hstar.png", "fig3_u2.png")
DT = 1e-3


def small_scenario() -> FrankaScenario:
    """The quick scenario shortened through its own options (see the module
    docstring): ``q0`` halfway along the path, ``duration`` 0.8 s, ``horizon``
    0.5 s, one collection round of two rollouts, 60 GP points, three methods."""
    base = FrankaScenario().quick()
    q0 = tuple(a + 0.5 * (b - a) for a, b in zip(base.q0, base.q_mid, strict=True))
    return replace(
        base,
        q0=q0,
        duration=0.8,
        horizon=0.5,
        collection_rounds=1,
        collection_envs=2,
        gp_points=60,
        methods=tuple(m for m in base.methods if m.label in ("hocbf", LAM0, BOUNDED)),
    )


@pytest.fixture(scope="module")
def small(tmp_path_factory):
    out = tmp_path_factory.mktemp("reproduce_small")
    config = small_scenario()
    return out, config, run_reproduction(config, out, progress=False)


@pytest.fixture(scope="module")
def result(tmp_path_factory):
    out = tmp_path_factory.mktemp("reproduce")
    metrics = run_reproduction(FrankaScenario().quick(), out, progress=False)
    return out, metrics


def test_outputs_written(small):
    out, config, metrics = small
    for name in FIGURES:
        assert (out / name).stat().st_size > 10_000, name
    on_disk = json.loads((out / "metrics.json").read_text())
    assert on_disk["eta_bar_sq"] == pytest.approx(metrics["eta_bar_sq"])
    assert on_disk["gp_points"] == config.gp_points
    assert list(on_disk["methods"]) == [m.label for m in config.methods]
    for label, m in on_disk["methods"].items():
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
            assert m[key] == pytest.approx(metrics["methods"][label][key]), key
    for key in ("torch", "mujoco", "torchcbf", "cpu"):
        assert key in on_disk["versions_and_machine"]


def test_metrics_consistent_with_the_geometry(small):
    """min_t h along the log equals (min_t ‖p − c‖)² − r² (h is the sphere
    barrier of the logged end effector), and no applied torque exceeds its
    limit."""
    _, config, metrics = small
    r = config.obstacle_radius
    for label, m in metrics["methods"].items():
        assert m["min_h"] == pytest.approx(m["min_distance"] ** 2 - r**2, abs=1e-12)
        assert 0 < m["max_torque_ratio"] <= 1.0 + 1e-12, label


def test_small_claims_1_to_3(small):
    """HOCBF passes through the obstacle; GP-P-HOCBF λ = 0 is safe and feasible
    at every step; the bounded ε at λ = 100 is too, and comes closer."""
    _, _, metrics = small
    methods = metrics["methods"]
    hocbf, lam0, bounded = methods["hocbf"], methods[LAM0], methods[BOUNDED]
    assert hocbf["min_h"] < 0 and hocbf["violation_steps"] > 0
    assert lam0["min_h"] > 0 and lam0["violation_steps"] == 0
    assert lam0["infeasible_steps"] == 0
    assert bounded["min_h"] > 0 and bounded["violation_steps"] == 0
    assert bounded["infeasible_steps"] == 0
    assert bounded["min_distance"] < lam0["min_distance"]
    claims = metrics["claims"]
    assert claims["1_hocbf_violates"]["holds"]
    assert claims["2_gp_p_hocbf_lam0_safe"]["holds"]
    assert claims["3_conservatism_tradeoff"]["holds"]


@pytest.mark.slow
def test_quick_outputs_written(result):
    out, metrics = result
    for name in FIGURES:
        assert (out / name).stat().st_size > 10_000, name
    on_disk = json.loads((out / "metrics.json").read_text())
    assert on_disk["eta_bar_sq"] == pytest.approx(metrics["eta_bar_sq"])
    assert list(on_disk["methods"]) == list(metrics["methods"])


@pytest.mark.slow
def test_claim1_hocbf_violates(result):
    m = result[1]["methods"]["hocbf"]
    assert m["min_h"] < 0 and m["violation_steps"] > 0


@pytest.mark.slow
def test_nominal_passes_through_obstacle(result):
    assert result[1]["methods"]["nominal"]["min_h"] < 0


@pytest.mark.slow
def test_claim2_gp_p_hocbf_lam0_safe_and_feasible(result):
    m = result[1]["methods"][LAM0]
    assert m["min_h"] >= 0
    assert m["violation_steps"] == 0
    assert m["infeasible_steps"] == 0


@pytest.mark.slow
def test_claim3_bounded_eps_less_conservative(result):
    methods = result[1]["methods"]
    b, z = methods[BOUNDED], methods[LAM0]
    assert b["infeasible_steps"] == 0 and b["violation_steps"] == 0
    assert b["min_distance"] < z["min_distance"]


@pytest.mark.slow
def test_claim3_printed_lam100_infeasible_at_every_step(result):
    """The README: λ = 100 as printed is infeasible from the first step to the
    last (ψ_1(q0) ≈ 0.21, so 1/ε ≈ e^21)."""
    _, metrics = result
    m = metrics["methods"][PRINTED]
    steps = round(metrics["config"]["horizon"] / DT)
    assert m["first_infeasible_step"] == 0
    assert m["infeasible_steps"] == steps


@pytest.mark.slow
def test_claim5_gp_bound_holds_along_runs(result):
    assert result[1]["eta_bar_sq"] > 0
    assert result[1]["bound_violation_fraction"] == 0.0


@pytest.mark.slow
@pytest.mark.xfail(
    reason="with constant ε the GP-P-HOCBF row is pointwise at least as "
    "demanding as GP-rHOCBF's, so rHOCBF does not lose feasibility first here",
    strict=False,
)
def test_claim4_rhocbf_loses_feasibility_where_gp_p_hocbf_does_not(result):
    methods = result[1]["methods"]
    assert methods["gp-rhocbf"]["infeasible_steps"] > 0
    assert methods[LAM0]["infeasible_steps"] == 0


def test_machine_names_the_cpu_family_and_model(monkeypatch, tmp_path):
    """A results file's CPU carries /proc/cpuinfo's family and model (hosts
    of different generations both report "AMD EPYC"), and is the bare name
    where the file has no such fields."""
    from torchcbf.experiments import reproduce

    real_read = reproduce.Path.read_text
    fake = {"text": "model name\t: AMD EPYC\ncpu family\t: 26\nmodel\t\t: 2\n"}

    def read_text(self, *args, **kwargs):
        if str(self) == "/proc/cpuinfo":
            return fake["text"]
        return real_read(self, *args, **kwargs)

    monkeypatch.setattr(reproduce.Path, "read_text", read_text)
    assert reproduce.machine_info()["cpu"] == "AMD EPYC (family 26, model 2)"
    fake["text"] = "model name\t: Some CPU\n"
    assert reproduce.machine_info()["cpu"] == "Some CPU"


def test_recorded_run_marks_a_failed_run(tmp_path):
    import json
    import time

    from torchcbf.experiments.records import recorded_run

    path = tmp_path / "run.json"
    result = {"status": "running", "timings": {}}
    with pytest.raises(ValueError, match="boom"):
        with recorded_run(path, result, time.perf_counter()):
            raise ValueError("boom")
    written = json.loads(path.read_text())
    assert written["status"] == "failed" and written["error"] == "ValueError: boom"
    with pytest.raises(KeyboardInterrupt):
        with recorded_run(path, {"timings": {}}, time.perf_counter()):
            raise KeyboardInterrupt
    assert json.loads(path.read_text())["status"] == "interrupted"
