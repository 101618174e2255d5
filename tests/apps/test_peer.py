"""The peer section's side-by-side with CBFpy: its plumbing without the peer
(default), and CBFpy's answers equal torchcbf's to 1e-8 on the same states
(slow, needs ``.peer-venv``: ``make peer-venv``)."""

import json
import os
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest
import torch

from torchcbf.apps.benchmark import BenchmarkSizes
from torchcbf.apps.benchmark.peer import (
    PEER_BUILD,
    PEER_ENV,
    SAME_ANSWER_TOL,
    peer_controller,
    peer_nominal,
    peer_problem,
    section_peer,
    side_by_side,
)

ROOT = Path(__file__).resolve().parents[2]
PEER_PYTHON = ROOT / ".peer-venv" / "bin" / "python"
PEER_SCRIPT = ROOT / "scripts" / "peer" / "cbfpy_peer.py"

TINY = BenchmarkSizes(
    filter_steps=3,
    peer_batches=(1, 4),
    repeats=2,
    min_repeats=1,
    budget_s=0.01,
    warmup=1,
    compiled=False,
    exported=False,
)


def _quiet(_msg):
    pass


def _strings(node):
    if isinstance(node, dict):
        for k, v in node.items():
            yield k
            yield from _strings(v)
    elif isinstance(node, list):
        for v in node:
            yield from _strings(v)
    elif isinstance(node, str):
        yield node


def test_without_the_peer_the_json_says_so_and_how_to_build_it(tmp_path):
    absent = tmp_path / "no-peer-venv" / "bin" / "python"
    out = side_by_side(
        TINY, torch.Generator().manual_seed(0), _quiet, peer_python=absent
    )
    data = json.loads(json.dumps(out))  # JSON-serialisable as written
    assert data["cbfpy"]["status"] == "peer not installed"
    assert data["cbfpy"]["install"] == PEER_BUILD and "make peer-venv" in PEER_BUILD
    assert "peer environment" in data["cbfpy"]["missing"]
    assert data["answers"] is None and data["speed"] is None
    assert set(data["torchcbf"]["controller_eager"]) == {"1", "4"}
    assert "controller_exported" not in data["torchcbf"]  # sizes.exported is False
    host = data["host"]
    assert host["torch_threads"] == 1 and host["aten_add_us_before"] > 0
    assert host["peer_env"]["JAX_ENABLE_X64"] == "1"
    for text in _strings(data):  # the JSON names no absolute path
        assert not text.startswith(("/", "~")) and str(tmp_path) not in text, text


def test_section_lists_no_peer_row_without_the_peer(tmp_path):
    absent = tmp_path / "python"
    pp = section_peer(
        TINY, torch.Generator().manual_seed(0), _quiet, peer_python=absent
    )
    assert pp["peers"]["rows"] == []  # no figure from another run
    assert "peer not installed" in pp["peers"]["note"]
    assert "make peer-venv" in pp["peers"]["note"]
    assert set(pp["torchcbf"]) == {"1", "4"}
    assert pp["cbfpy_side_by_side"]["cbfpy"]["status"] == "peer not installed"


def test_a_peer_that_fails_is_reported_with_its_error():
    # torchcbf's own python has no JAX: the peer script fails, visibly
    out = side_by_side(
        TINY, torch.Generator().manual_seed(0), _quiet, peer_python=sys.executable
    )
    assert out["cbfpy"]["status"] == "peer failed"
    assert out["cbfpy"]["returncode"] != 0
    assert "jax" in out["cbfpy"]["stderr_tail"]
    assert out["answers"] is None


def _fake_peer(tmp_path, answer: dict) -> Path:
    """An executable standing in for the peer's python: it writes ``answer``
    as the peer script's JSON (stdlib only, no JAX)."""
    prepared = tmp_path / "answer.json"
    prepared.write_text(json.dumps(answer))
    fake = tmp_path / "fake-python"
    fake.write_text(
        f"#!{sys.executable}\nimport shutil, sys\n"
        f"shutil.copy({str(prepared)!r}, sys.argv[3])\n"
    )
    fake.chmod(0o755)
    return fake


def test_measured_peer_answers_and_speeds_are_compared(tmp_path):
    # the states side_by_side draws (N = 64, after the section's own 64 from
    # the same generator); CBFpy's stand-in answers torchcbf's commands except
    # on state 0, moved away from u_nom (so not the optimum there)
    gen = torch.Generator().manual_seed(0)
    peer_problem(64, gen)
    filt, x, x_des = peer_problem(64, gen)
    with torch.no_grad():
        u, _ = peer_controller(filt)(x, x_des)
    d = u - peer_nominal(x, x_des)
    u_peer = u.clone()
    u_peer[0] += 0.1 * (2.0 * (d[0] >= 0).double() - 1.0)
    timing = {"median_ms": 1.0, "p10_ms": 0.9, "p90_ms": 1.2, "n": 3}
    answer = {
        "library": {"cbfpy": "0.1.0", "jax": "0.10.2", "qpax": "0.1.4"},
        "settings": {"solver_tol": 1e-8, "relax_qp": False},
        "u": u_peer.tolist(),
        "converged": [False] * 64,
        "more_iterations": 200,  # as wrong with more iterations
        "u_more_iterations": u_peer.tolist(),
        "timing": {
            "1": {**timing, "states_per_s": 1000.0},
            "4": {**timing, "states_per_s": 4000.0},
        },
    }
    fake = _fake_peer(tmp_path, answer)
    pp = section_peer(TINY, torch.Generator().manual_seed(0), _quiet, peer_python=fake)
    sbs = pp["cbfpy_side_by_side"]
    assert sbs["cbfpy"]["status"] == "measured"
    a = sbs["answers"]
    assert a["states"] == 64 and a["states_over_tolerance"] == 1
    assert a["max_abs_diff_on_the_other_states"] <= 1e-12
    assert abs(a["max_abs_diff_eager_vs_cbfpy"] - 0.1) < 1e-12
    (bad,) = a["over_tolerance"]
    assert bad["state"] == 0 and bad["torchcbf_feasible_and_lower"]
    assert bad["cbfpy"]["objective"] > bad["torchcbf"]["objective"]
    assert a["cbfpy_more_iterations"] == 200
    assert a["states_over_tolerance_cbfpy_more_iterations"] == 1
    assert abs(bad["max_abs_diff_cbfpy_more_iterations"] - 0.1) < 1e-12
    assert "u_more_iterations" not in sbs["cbfpy"]  # per-state arrays dropped
    assert a["same_problem"] is False and a["same_problem_except_cbfpy_wrong"]
    s = sbs["speed"]
    eager = sbs["torchcbf"]["controller_eager"]
    slower = min(eager["1"]["states_per_s"], eager["1_after_peer"]["states_per_s"])
    assert s["ours_over_cbfpy_B1"] == slower / 1000.0
    assert s["met"] is False  # not the same problem on every state
    assert set(s["controller_eager_over_cbfpy_batched"]) == {"4"}
    (row,) = pp["peers"]["rows"]
    assert row["states_per_s"] == {"1": 1000.0, "4": 4000.0}
    assert "63 of 64 states" in pp["peers"]["note"]


def test_controller_is_the_nominal_then_the_filter(assert_close):
    filt, x, x_des = peer_problem(8, torch.Generator().manual_seed(1))
    with torch.no_grad():
        u, _ = peer_controller(filt)(x, x_des)
        u_filter, _ = filt(x, peer_nominal(x, x_des))
    assert_close(u, u_filter, "exact")


@pytest.mark.slow  # a fresh JAX process and CBFpy's jit: about a minute here
@pytest.mark.skipif(
    not PEER_PYTHON.is_file(),
    reason="the CBFpy peer environment .peer-venv is absent; build it with "
    "`make peer-venv` (python scripts/peer/setup_peer.py)",
)
def test_cbfpy_answers_equal_torchcbf_on_the_same_states(tmp_path):
    filt, x, x_des = peer_problem(16, torch.Generator().manual_seed(3))
    states, out = tmp_path / "states.npz", tmp_path / "cbfpy.json"
    np.savez(states, x=x.numpy(), x_des=x_des.numpy())
    done = subprocess.run(
        [str(PEER_PYTHON), str(PEER_SCRIPT), str(states), str(out)]
        + ["--batches", "1", "16", "--steps", "20", "--warmup", "2"]
        + ["--repeats", "3", "--budget-s", "0.01"],
        env={**os.environ, **PEER_ENV},
        capture_output=True,
        text=True,
        timeout=900,
    )
    assert done.returncode == 0, done.stderr[-3000:]
    peer = json.loads(out.read_text())
    with torch.no_grad():
        u, info = peer_controller(filt)(x, x_des)
    assert bool(info.feasible.all())  # the hard QP of both sides
    u_peer = torch.tensor(peer["u"], dtype=torch.float64)
    err = float((u - u_peer).abs().max())
    assert err <= SAME_ANSWER_TOL, f"max |u_torchcbf - u_cbfpy| = {err:.3e}"
    assert peer["batched_vs_single_max_abs"]["16"] <= SAME_ANSWER_TOL
    more = torch.tensor(peer["u_more_iterations"], dtype=torch.float64)
    assert float((u - more).abs().max()) <= SAME_ANSWER_TOL  # untimed, 200 iterations
    assert peer["settings"]["relax_qp"] is False
    assert set(peer["timing"]) == {"1", "16"}
    # the nominal alone breaks the constraint somewhere: the filter acted
    assert float((u - peer_nominal(x, x_des)).abs().max()) > 1e-3
