"""The benchmark harness runs end to end and writes every section (no timing
thresholds: the numbers depend on the machine)."""

import json
import math
import sys
from dataclasses import replace
from pathlib import Path

import pytest

from torchcbf.apps.benchmark import BenchmarkSizes, format_table, run_benchmark
from torchcbf.apps.benchmark.startup import section_startup

TINY = BenchmarkSizes(
    filter_steps=5,
    filter_batches=(4,),
    qp_batches=(1, 8),
    sim_envs=(1, 2),
    sim_horizon=0.003,
    realtime_horizon=0.005,
    gp_queries=(1, 8),
    peer_batches=(1, 8),
    gp_points=50,
    repeats=2,
    min_repeats=1,
    budget_s=0.01,
    warmup=1,
    startup_repeats=1,
)

TIMING_KEYS = (
    "median_ms",
    "p99_ms",
    "states_per_s",
    "env_steps_per_s",
    "wall_s",
    "median_s",
)


def _timings(node, path=""):
    """Every (path, value) of a timing key in the nested results."""
    if isinstance(node, dict):
        for k, v in node.items():
            if k in TIMING_KEYS or k.endswith("_over_exact_forward"):
                yield f"{path}/{k}", v
            else:
                yield from _timings(v, f"{path}/{k}")


def _strings(node):
    """Every string (keys included) in the nested results."""
    if isinstance(node, dict):
        for k, v in node.items():
            yield k
            yield from _strings(v)
    elif isinstance(node, list):
        for v in node:
            yield from _strings(v)
    elif isinstance(node, str):
        yield node


def _assert_no_absolute_path(data, *roots: Path):
    for text in _strings(data):
        assert not text.startswith(("/", "~")), text
        for root in roots:
            assert str(root) not in text, (root, text)


@pytest.mark.slow  # about 30 s cold: every section's quick run (CI's budget)
def test_quick_benchmark_writes_every_section(tmp_path):
    out = tmp_path / "bench" / "latest.json"
    results = run_benchmark(out, quick=True, progress=False, sizes=TINY)
    data = json.loads(out.read_text())
    assert data == json.loads(json.dumps(results))
    _assert_no_absolute_path(data, Path.cwd(), tmp_path, Path.home())
    for section in (
        "machine",
        "startup",
        "panda_filter",
        "qp_backends",
        "closed_loop",
        "realtime",
        "gp",
        "peer_problem",
    ):
        assert section in data, section

    pf = data["panda_filter"]
    assert set(pf["B1"]["stages"]) == {"gp_mean", "barrier_rows", "qp"}
    assert set(pf["batched"]) == {"4"}
    assert set(data["qp_backends"]["batches"]) == {"1", "8"}
    for r in data["qp_backends"]["batches"].values():
        for backend in ("exact", "qpth", "qpth_raw"):
            assert set(r[backend]) == {"forward", "backward"}
    assert set(data["closed_loop"]["envs"]) == {"1", "2"}
    assert data["closed_loop"]["envs"]["1"]["real_time_factor"] > 0
    assert set(data["gp"]["queries"]) == {"1", "8"}
    pp = data["peer_problem"]
    assert set(pp["torchcbf"]) == {"1", "8"}
    assert 0.0 <= pp["nominal_violation"]["row_or_box"] <= 1.0
    # the peer is measured side by side in the same run, or says why not
    status = pp["cbfpy_side_by_side"]["cbfpy"]["status"]
    assert status in ("measured", "peer not installed", "peer failed")

    values = list(_timings(data))
    assert len(values) > 40
    for path, v in values:
        assert isinstance(v, float) and math.isfinite(v) and v > 0, (path, v)

    table = format_table(results)
    headings = ("0. Start-up", "1. Panda", "2. QP", "3. Closed loop", "3b. Real-time")
    headings += ("4. GP",)
    for heading in (*headings, "5. Shared"):
        assert heading in table


@pytest.mark.slow
def test_benchmark_compiled_and_exported_sections(tmp_path):
    """The torch.compile and export rows (tens of seconds per shape to build)."""
    out = tmp_path / "latest.json"
    results = run_benchmark(out, progress=False, sizes=replace(TINY, export_chunk=2))
    pf = results["panda_filter"]
    assert set(pf["compiled"]["batched"]) == {"4"}
    assert set(pf["exported"]["batched"]) == {"4"}
    assert set(pf["exported"]["chunked"]) == {"4"}
    assert pf["exported"]["B1"]["median_ms"] > 0
    cl = results["closed_loop"]
    assert set(cl["envs_exported"]) == {"1", "2"}
    assert cl["envs_exported"]["1"]["real_time_factor"] > 0
    rt = results["realtime"]
    assert rt["N1"]["path"] == "exported" and rt["N1"]["package"] == "exported"
    assert rt["N1"]["max_abs_diff_vs_eager"] <= 1e-10
    assert rt["N2"]["max_abs_diff_vs_eager"] <= 1e-10
    assert rt["N1"]["lean_call"]["library_median_us"] > 0
    pe = results["peer_problem"]["torchcbf_exported"]
    assert {"1", "8", "1_command"} <= set(pe)
    assert pf["exported"]["B1_command"]["median_ms"] > 0
    for path, v in _timings(results):
        assert isinstance(v, float) and math.isfinite(v) and v > 0, (path, v)
    table = format_table(results)
    assert "exported step: B=1" in table and "exported step N=1" in table
    assert "chunks of 2" in table and "exported, command only" in table


def test_startup_rows():
    st = section_startup(replace(TINY, startup_repeats=2), log=lambda _: None)
    for key in ("python", "import_torchcbf", "import_filter", "help"):
        assert st[key]["n"] == 2
        assert 0 < st[key]["min_s"] <= st[key]["median_s"] <= st[key]["max_s"]
    assert st["help"]["command"] in ("torchcbf --help", "python -m torchcbf.cli --help")
    # Neither the import nor the eager filter's modules pull in the heavy ones.
    assert st["heavy_modules_imported"] == {
        "import torchcbf": [],
        "import torchcbf; torchcbf.SafetyFilter": [],
    }
    _assert_no_absolute_path(st, Path.cwd(), Path(sys.executable).parent)


def test_realtime_section_quick():
    """The real-time section's quick run (the eager controller, no export):
    every row, MuJoCo alone on the very same trajectory, the host's speed."""
    import torch

    import torchcbf as tc
    from torchcbf.apps.benchmark import panda_gp
    from torchcbf.apps.benchmark.realtime import ROUNDS, section_realtime

    panda = tc.robots.Panda()
    gp = panda_gp(panda, 30, torch.Generator().manual_seed(0))

    def make_filter(robot):
        h = tc.SphereBarrier(robot, center=(0.295, 0.038, 0.458), radius=0.02)
        cbf = tc.GPPHOCBF(h, robot, gp, alphas=(5.0, 10.0), eta_bar=1.0)
        lim = robot.torque_limits
        return cbf, tc.SafetyFilter([cbf], u_min=-lim, u_max=lim)

    ctx = {"panda": panda, "gp": gp, "make_filter": make_filter}
    sizes = replace(TINY.quick(), realtime_horizon=0.004, sim_horizon=0.002)
    with torch.no_grad():
        rt = section_realtime(sizes, ctx, lambda _: None)
    assert set(k for k in rt if k.startswith("N")) == {"N1", "N2"}
    for key in ("N1", "N2"):
        r = rt[key]
        assert r["path"] == "eager" and r["package"] is None
        assert r["mujoco_alone"]["same_trajectory"]
        assert r["max_abs_diff_vs_eager"] == 0.0
        c = r["closed_loop"]
        assert c["controller_p99_ms"] >= c["controller_median_ms"] > 0
        assert c["rate_over_mujoco_alone"] > 0
        rounds = c["rate_over_mujoco_alone_rounds"]
        assert len(rounds) == ROUNDS and c["rate_over_mujoco_alone"] in rounds
        assert sorted(rounds)[ROUNDS // 2] == c["rate_over_mujoco_alone"]
    assert rt["N1"]["closed_loop"]["n_steps"] == 4
    assert "1_thread" in rt["N1"] and "lean_call" not in rt["N1"]
    assert rt["host_aten_add_us"]["before"] > 0
    _assert_no_absolute_path(rt, Path.cwd(), Path.home())
