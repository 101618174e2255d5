"""Section 5: the shared 7-DOF peer problem of ``docs/peer_problem.md``
(:class:`Arm7`, its barrier, filter and nominal), with CBFpy measured side by
side in the same run (:func:`side_by_side`).

The side-by-side times torchcbf's whole controller, ``u = filter(x,
nominal(x, x_des))`` as one call, then launches ``scripts/peer/cbfpy_peer.py``
in the peer environment (``.peer-venv``, built by ``make peer-venv``) on the
same states, one after the other, with the same thread settings; it compares
the commands (the same problem only if they agree to :data:`SAME_ANSWER_TOL`)
and the speeds at B = 1. Without the peer environment it says so and how to
build it.
"""

from __future__ import annotations

import json
import os
import statistics
import subprocess
import tempfile
import time
from functools import partial
from pathlib import Path

import numpy as np
import torch

import torchcbf as tc
from torchcbf.apps.benchmark.panda import F64
from torchcbf.apps.benchmark.sizes import BenchmarkSizes
from torchcbf.apps.benchmark.timing import adaptive, percentile, stats

__all__ = [
    "PEER_BUILD",
    "PEER_ENV",
    "PEER_RESULTS",
    "SAME_ANSWER_TOL",
    "Arm7",
    "aten_add_us",
    "peer_controller",
    "peer_nominal",
    "peer_problem",
    "section_peer",
    "side_by_side",
]

#: Largest ``|u_torchcbf - u_cbfpy|`` for the two to count as one problem.
SAME_ANSWER_TOL = 1e-8
#: CBFpy's qpax tolerance in the comparison: from 1e-7 down its answers equal
#: torchcbf's to ~1e-14 (measured; at 1e-6 they differ by ~3e-5).
PEER_SOLVER_TOL = 1e-8
#: The command that builds the peer environment.
PEER_BUILD = "make peer-venv  (or: python scripts/peer/setup_peer.py)"
#: One thread for both sides: torch's intra-op threads in the timed calls and
#: XLA's, BLAS's and OpenMP's in the peer (CBFpy's own recommendation for CPU).
PEER_ENV = {
    "JAX_ENABLE_X64": "1",
    "JAX_PLATFORMS": "cpu",
    "XLA_FLAGS": "--xla_cpu_multi_thread_eigen=false intra_op_parallelism_threads=1",
    "OMP_NUM_THREADS": "1",
    "OPENBLAS_NUM_THREADS": "1",
    "MKL_NUM_THREADS": "1",
}
_PEER_TIMEOUT_S = 3600

#: No figure typed in from elsewhere is part of the comparison any more; the
#: earlier ones are history in docs/peer_problem.md (not a comparison). CBFpy's
#: figures in the results are measured in the same run (:func:`side_by_side`).
PEER_RESULTS = {
    "source": "docs/peer_problem.md",
    "note": "no figure from another run; CBFpy is measured side by side in this "
    "run (peer_problem.cbfpy_side_by_side)",
    "rows": [],
    "nominal_violation_fraction": 0.59,
}


class Arm7(tc.ControlAffineSystem):  # n = 14, s = 7 (docs/peer_problem.md)
    """The peer problem's 7-DOF arm: ``x = [q, q']``, ``f = [q'; 0]``, ``g = [0; I_7]``.

    Example:
        >>> import torch
        >>> from torchcbf.apps.benchmark.peer import Arm7, peer_nominal, peer_problem
        >>> arm = Arm7()
        >>> arm.second_order, arm.nq
        (True, 7)
        >>> x = torch.cat([torch.zeros(1, 7), torch.ones(1, 7)], -1).double()
        >>> arm.f(x)[0].tolist() == [1.0] * 7 + [0.0] * 7  # f = [q'; 0]
        True
        >>> arm.g(x).shape  # g = [0; I_7]
        torch.Size([1, 14, 7])
        >>> filt, X, X_des = peer_problem(4, torch.Generator().manual_seed(0))
        >>> u, info = filt(X, peer_nominal(X, X_des))  # the HOCBF filter, 4 states
        >>> X.shape, u.shape, bool(info.feasible.all())
        (torch.Size([4, 14]), torch.Size([4, 7]), True)
    """

    # x = [q, q'], f = [q'; 0], g = [0; I]: declared, so the chain differentiates
    # the kinematics only (checked on the filter's first, validated call)
    second_order = True
    nq = 7

    def f(self, x):
        return torch.cat([x[..., 7:], torch.zeros_like(x[..., 7:])], -1)

    def g(self, x):
        return torch.cat([torch.zeros(7, 7), torch.eye(7)]).expand(*x.shape[:-1], 14, 7)

    def D(self, x):  # no disturbance in this problem; the declared second-order map
        return self.g(x)


def peer_nominal(x: torch.Tensor, x_des: torch.Tensor) -> torch.Tensor:
    """The problem's PD nominal ``5 (q_des - q) + 2 (q'_des - q')``.

    Args:
        x: `(..., 14)` states ``[q, q']``.
        x_des: `(..., 14)` desired states ``[q_des, q'_des]``.

    Returns:
        `(..., 7)` nominal commands.
    """
    e = x_des - x
    return 5.0 * e[..., :7] + 2.0 * e[..., 7:]


def peer_problem(n: int, gen: torch.Generator):
    """The problem's filter, ``n`` states ``x`` and desired states ``x_des``
    (`(n, 14)` each; ``q, q', q_des, q'_des`` sampled from ``U[-1, 1]``)."""

    def p(q):  # planar-ish 7-link position, L = 0.3
        phi = torch.cumsum(q, -1)
        return 0.3 * torch.stack(
            [phi.cos().sum(-1), phi.sin().sum(-1), q.sin().sum(-1)], -1
        )

    p0 = torch.tensor([1.2, 0.0, 0.0], dtype=F64)
    h = tc.Barrier(
        lambda x: ((p(x[..., :7]) - p0) ** 2).sum(-1) - 0.4**2, position_only=True
    )
    filt = tc.SafetyFilter(
        [tc.HOCBF(h, Arm7(), alphas=(1.0, 1.0))], u_min=-10.0, u_max=10.0
    )
    q, qd, q_des, qd_des = (
        2 * torch.rand(n, 7, generator=gen, dtype=F64) - 1 for _ in range(4)
    )
    return filt, torch.cat([q, qd], -1), torch.cat([q_des, qd_des], -1)


def peer_controller(filt: tc.SafetyFilter) -> tc.Controller:
    """The whole controller, ``filt(x, peer_nominal(x, x_des))``."""
    return tc.Controller(peer_nominal, filt)


def _rate(sizes: BenchmarkSizes, step, X, U, B: int) -> dict:
    """States/s of ``step`` at batch ``B``; B = 1: one state after another."""
    if B > 1:
        return stats(adaptive(partial(step, X[:B], U[:B]), sizes), batch=B)
    n_pool = min(len(X), 1000)
    for i in range(min(10, n_pool)):
        step(X[i : i + 1], U[i : i + 1])
    times = []
    for k in range(max(sizes.filter_steps, 1)):
        i = k % n_pool
        t = time.perf_counter()
        step(X[i : i + 1], U[i : i + 1])
        times.append(time.perf_counter() - t)
    return stats(times, p99=True)


def _nominal_violation(filt, X, U) -> dict:
    """How often the nominal breaks the barrier row or the box."""
    with torch.no_grad():
        rows = filt.rows(X)
        A, b = rows.A, rows.b
        row_viol = ((A @ U.unsqueeze(-1)).squeeze(-1) < b).any(-1)
        box_viol = (U.abs() > 10.0).any(-1)
    viol = row_viol | box_viol
    return {
        "states": len(X),
        "row_or_box": float(viol.double().mean()),
        "row": float(row_viol.double().mean()),
        "box": float(box_viol.double().mean()),
        "facts_say": PEER_RESULTS["nominal_violation_fraction"],
    }


def _exported(sizes: BenchmarkSizes, filt, X, U, log) -> dict:
    """The exported step per batch, and the command alone at B = 1."""
    exported, export_s = {}, {}
    for B in sizes.peer_batches:
        log(f"peer problem, exported step: B = {B}")
        t0 = time.perf_counter()
        step = filt.export(X[:B], U[:B])
        export_s[f"B{B}"] = time.perf_counter() - t0
        exported[str(B)] = _rate(sizes, step, X, U, B)
    log("peer problem, exported step returning the command alone: B = 1")
    t0 = time.perf_counter()
    command = filt.export(X[:1], U[:1], info=False)
    export_s["B1_command"] = time.perf_counter() - t0
    exported["1_command"] = _rate(sizes, command, X, U, 1)
    exported["export_seconds"] = export_s
    return exported


# ---- the side-by-side with CBFpy -------------------------------------------


def _summary(times: list[float], batch: int) -> dict:
    """The peer script's summary: median, p10, p90 [ms], states/s, count."""
    med = statistics.median(times)
    return {
        "median_ms": 1e3 * med,
        "p10_ms": 1e3 * percentile(times, 0.1),
        "p90_ms": 1e3 * percentile(times, 0.9),
        "states_per_s": batch / med,
        "n": len(times),
    }


def _time_single(fn, xs, ds, steps: int, warmup: int) -> dict:
    """B = 1, as the peer script: pre-sliced states, one after another."""
    for i in range(warmup):
        fn(xs[i % len(xs)], ds[i % len(xs)])
    times = []
    for k in range(steps):
        a, b = xs[k % len(xs)], ds[k % len(xs)]
        t0 = time.perf_counter()
        fn(a, b)
        times.append(time.perf_counter() - t0)
    return _summary(times, 1)


def _time_batch(fn, x, d, sizes: BenchmarkSizes) -> dict:
    """One batched call within the budget, as the peer script (3 repeats at least)."""
    first = 0.0
    for _ in range(max(sizes.warmup, 1)):
        t0 = time.perf_counter()
        fn(x, d)
        first = time.perf_counter() - t0
    n = max(3, min(sizes.repeats, int(sizes.budget_s / max(first, 1e-9))))
    times = []
    for _ in range(n):
        t0 = time.perf_counter()
        fn(x, d)
        times.append(time.perf_counter() - t0)
    return _summary(times, len(x))


def aten_add_us(n: int = 20_000) -> float:
    """Median µs of a tiny ``a + b`` (3 float64 elements): how slow the host's
    single-thread dispatch is right now (about 1 µs on an idle, normal core)."""
    a, b = torch.rand(3, dtype=F64), torch.rand(3, dtype=F64)
    for _ in range(1000):
        a + b
    chunks = []
    for _ in range(20):
        t0 = time.perf_counter()
        for _ in range(n // 20):
            a + b
        chunks.append((time.perf_counter() - t0) / (n // 20))
    return 1e6 * statistics.median(chunks)


def _root() -> Path:
    return Path(__file__).resolve().parents[3]


def _shown(path: Path) -> str:
    """``path`` relative to the repository (the JSON holds no absolute path)."""
    try:
        return str(path.resolve().relative_to(_root()))
    except ValueError:
        return "(a path outside the repository)"


def _peer_missing(python: Path, script: Path) -> dict | None:
    for path, what in ((python, "peer environment"), (script, "peer script")):
        if not path.is_file():
            return {
                "status": "peer not installed",
                "missing": f"{what} {_shown(path)}",
                "install": PEER_BUILD,
            }
    return None


def _run_peer(python: Path, script: Path, x, x_des, sizes: BenchmarkSizes) -> dict:
    """Launch the peer script on ``(x, x_des)``; its JSON, or why there is none."""
    with tempfile.TemporaryDirectory() as tmp:
        states, out = Path(tmp) / "states.npz", Path(tmp) / "cbfpy.json"
        np.savez(states, x=x.numpy(), x_des=x_des.numpy())
        argv = [str(python), str(script), str(states), str(out)]
        argv += ["--batches", *map(str, sizes.peer_batches)]
        argv += ["--solver-tol", repr(PEER_SOLVER_TOL)]
        argv += ["--steps", str(sizes.filter_steps), "--warmup", str(10)]
        argv += ["--repeats", str(sizes.repeats), "--budget-s", str(sizes.budget_s)]
        env = {**os.environ, **PEER_ENV}
        t0 = time.perf_counter()
        try:
            done = subprocess.run(
                argv, env=env, capture_output=True, text=True, timeout=_PEER_TIMEOUT_S
            )
        except subprocess.TimeoutExpired:
            return {
                "status": "peer failed",
                "error": f"the peer script ran past {_PEER_TIMEOUT_S} s",
                "install": PEER_BUILD,
            }
        wall = time.perf_counter() - t0
        if done.returncode != 0 or not out.is_file():
            return {
                "status": "peer failed",
                "returncode": done.returncode,
                "stderr_tail": done.stderr[-2000:],
                "install": PEER_BUILD,
            }
        result = json.loads(out.read_text())
    result["status"] = "measured"
    result["process_wall_s"] = wall
    return result


def _ours(sizes, controller, x, x_des, log) -> dict:
    """torchcbf's whole controller, as the peer is timed: the eager controller
    at every batch, and (``sizes.exported``) the exported one at B = 1."""
    n_pool = min(len(x), 1000)
    xs, ds = (
        [x[i : i + 1] for i in range(n_pool)],
        [x_des[i : i + 1] for i in range(n_pool)],
    )
    out = {"controller_eager": {}}

    def command(a, b):
        return controller(a, b)[0]

    log("peer side by side: torchcbf eager controller, B = 1")
    out["controller_eager"]["1"] = _time_single(command, xs, ds, sizes.filter_steps, 10)
    for B in sizes.peer_batches:
        if B > 1 and B <= len(x):
            log(f"peer side by side: torchcbf eager controller, B = {B}")
            out["controller_eager"][str(B)] = _time_batch(
                command, x[:B], x_des[:B], sizes
            )
    if sizes.exported:
        log("peer side by side: exporting the controller (nominal + filter), B = 1")
        t0 = time.perf_counter()
        exported = controller.export(x[:1], x_des[:1], info=False)
        out["export_s"] = time.perf_counter() - t0
        out["exported_buffers"] = exported.buffers
        out["exported_fn"] = exported
    return out


def _time_exported(out: dict, xs, ds, sizes, key: str) -> None:
    if "exported_fn" in out:
        out.setdefault("controller_exported", {})[key] = _time_single(
            out["exported_fn"], xs, ds, sizes.filter_steps, 10
        )


def _judged(filt, x, u_nom, u) -> dict:
    """``|u - u_nom|²``, the barrier row's margin ``A u - b`` and ``max |u_i|``."""
    rows = filt.rows(x.unsqueeze(0))
    margin = (rows.A[0] @ u.unsqueeze(-1)).squeeze(-1) - rows.b[0]
    return {
        "objective": float(((u - u_nom) ** 2).sum()),
        "row_margin": float(margin.min()),
        "box_max": float(u.abs().max()),
    }


def _disagreements(filt, x, x_des, u_ours, u_peer, u_more) -> list[dict]:
    """The states where the answers differ by more than :data:`SAME_ANSWER_TOL`
    (the first 20), each side judged on the QP (torchcbf's answer feasible:
    margin >= 0 and box <= 10, to 1e-9), and how far CBFpy's answer with
    more qpax iterations (``u_more``, untimed; ``None``: not given) is."""
    diff = (u_ours - u_peer).abs().amax(-1)
    out = []
    for i in torch.nonzero(diff > SAME_ANSWER_TOL).flatten()[:20].tolist():
        u_nom = peer_nominal(x[i], x_des[i])
        ours = _judged(filt, x[i], u_nom, u_ours[i])
        theirs = _judged(filt, x[i], u_nom, u_peer[i])
        feasible = ours["row_margin"] >= -1e-9 and ours["box_max"] <= 10 + 1e-9
        row = {
            "state": i,
            "max_abs_diff": float(diff[i]),
            "torchcbf": ours,
            "cbfpy": theirs,
            "torchcbf_feasible_and_lower": bool(
                feasible and ours["objective"] < theirs["objective"]
            ),
        }
        if u_more is not None:
            row["max_abs_diff_cbfpy_more_iterations"] = float(
                (u_ours[i] - u_more[i]).abs().max()
            )
            row["cbfpy_more_iterations"] = _judged(filt, x[i], u_nom, u_more[i])
        out.append(row)
    return out


def _compare(ours: dict, peer: dict, u_ours, u_exported, filt, x, x_des) -> dict:
    """Answers (largest difference, the states that disagree) and speeds
    (ours / CBFpy at B = 1)."""
    u_peer = torch.tensor(peer["u"], dtype=F64)
    more = peer.get("u_more_iterations")
    u_more = None if more is None else torch.tensor(more, dtype=F64)
    gap = (u_ours - u_peer).abs().amax(-1)
    diff = float(gap.max())
    bad = _disagreements(filt, x, x_des, u_ours, u_peer, u_more)
    agree = gap[gap <= SAME_ANSWER_TOL]
    answers = {
        "max_abs_diff_eager_vs_cbfpy": diff,
        "tolerance": SAME_ANSWER_TOL,
        "states": len(u_peer),
        "states_over_tolerance": int((gap > SAME_ANSWER_TOL).sum()),
        "max_abs_diff_on_the_other_states": float(agree.max()) if len(agree) else None,
        "over_tolerance": bad,
        "cbfpy_qpax_converged_fraction": float(np.mean(peer["converged"])),
    }
    if u_more is not None:  # CBFpy's answers with more qpax iterations (untimed)
        answers["cbfpy_more_iterations"] = peer["more_iterations"]
        answers["states_over_tolerance_cbfpy_more_iterations"] = int(
            ((u_ours - u_more).abs().amax(-1) > SAME_ANSWER_TOL).sum()
        )
    if u_exported is not None:
        k = len(u_exported)
        answers["max_abs_diff_exported_vs_eager"] = float(
            (u_exported - u_ours[:k]).abs().max()
        )
        answers["max_abs_diff_exported_vs_cbfpy"] = float(
            (u_exported - u_peer[:k]).abs().max()
        )
        answers["states_exported"] = k
        diff = max(diff, answers["max_abs_diff_exported_vs_cbfpy"])
    # the criterion: every state agrees; where one does not, whether CBFpy's
    # answer there is provably not the optimum (ours feasible and lower)
    answers["same_problem"] = diff <= SAME_ANSWER_TOL
    answers["same_problem_except_cbfpy_wrong"] = bool(
        answers["states_over_tolerance"] <= len(bad)
        and all(b["torchcbf_feasible_and_lower"] for b in bad)
    )
    theirs = peer["timing"]["1"]["states_per_s"]
    speed = {"cbfpy_B1_states_per_s": theirs, "target_ratio": 2.0}
    for name in ("controller_exported", "controller_eager"):
        runs = ours.get(name, {})
        slow = [runs[k]["states_per_s"] for k in ("1", "1_after_peer") if k in runs]
        if slow:  # the slower of before and after the peer: the shared host drifts
            speed[f"{name}_B1_states_per_s"] = min(slow)
            speed[f"{name}_over_cbfpy_B1"] = min(slow) / theirs
    best = speed.get("controller_exported_over_cbfpy_B1")
    if best is None:
        best = speed.get("controller_eager_over_cbfpy_B1")
    speed["ours_over_cbfpy_B1"] = best
    speed["met"] = bool(answers["same_problem"] and best >= speed["target_ratio"])
    speed["met_except_cbfpy_wrong"] = bool(
        answers["same_problem_except_cbfpy_wrong"] and best >= speed["target_ratio"]
    )
    batched = {}
    for B, t in peer["timing"].items():
        if B != "1" and B in ours["controller_eager"]:
            batched[B] = ours["controller_eager"][B]["states_per_s"] / t["states_per_s"]
    speed["controller_eager_over_cbfpy_batched"] = batched
    return {"answers": answers, "speed": speed}


def _peer_summary(peer: dict) -> dict:
    """The peer's JSON without its per-state arrays."""
    per_state = ("u", "converged", "u_more_iterations")
    return {k: v for k, v in peer.items() if k not in per_state}


def _exported_answers(ours: dict, xs, ds):
    if "exported_fn" not in ours:
        return None
    fn = ours["exported_fn"]
    return torch.cat([fn(a, b) for a, b in zip(xs, ds, strict=True)])


def side_by_side(
    sizes: BenchmarkSizes, gen, log, *, peer_python: str | Path | None = None
) -> dict:
    """torchcbf's controller and CBFpy's on the same states, in this run.

    Order: torchcbf (eager at every batch of ``sizes.peer_batches``, exported
    at B = 1 when ``sizes.exported``), then the peer script in a subprocess,
    then torchcbf's B = 1 rows again (the host drifts; the slower counts).
    Both run on one thread (:data:`PEER_ENV`; ``torch.set_num_threads(1)``
    for the section, restored after). The host's tiny ``a + b`` time is
    recorded before and after.

    Args:
        sizes: batches (``peer_batches``), B = 1 calls (``filter_steps``),
            repeats and budget of the batched timings; ``exported``.
        gen: the generator the states are drawn from.
        log: progress callback.
        peer_python: the peer environment's python; default
            ``.peer-venv/bin/python`` at the repository root.

    Returns:
        ``torchcbf``, ``cbfpy`` (``status``: ``"measured"``, ``"peer not
        installed"`` with the ``install`` command, or ``"peer failed"``),
        ``answers`` and ``speed`` (``None`` unless measured), ``host``.
    """
    root = _root()
    python = root / ".peer-venv" / "bin" / "python"
    python = python if peer_python is None else Path(peer_python)
    script = root / "scripts" / "peer" / "cbfpy_peer.py"
    n = max(max(sizes.peer_batches), 64)
    filt, x, x_des = peer_problem(n, gen)
    controller = peer_controller(filt)
    n_pool = min(n, 1000)
    xs, ds = (
        [x[i : i + 1] for i in range(n_pool)],
        [x_des[i : i + 1] for i in range(n_pool)],
    )
    threads, ours = torch.get_num_threads(), {}
    torch.set_num_threads(1)
    try:
        with torch.no_grad():
            host = {"aten_add_us_before": aten_add_us()}
            u_ours, info = controller(x, x_des)
            ours.update(_ours(sizes, controller, x, x_des, log))
            _time_exported(ours, xs, ds, sizes, "1")
            u_exported = _exported_answers(ours, xs, ds)
            peer = _peer_missing(python, script)
            if peer is None:
                log(f"peer side by side: CBFpy on the same {n} states (subprocess)")
                peer = _run_peer(python, script, x, x_des, sizes)
            if peer["status"] == "measured":
                log("peer side by side: torchcbf B = 1 again, after the peer")
                ours["controller_eager"]["1_after_peer"] = _time_single(
                    lambda a, b: controller(a, b)[0], xs, ds, sizes.filter_steps, 10
                )
                _time_exported(ours, xs, ds, sizes, "1_after_peer")
            host["aten_add_us_after"] = aten_add_us()
    finally:
        torch.set_num_threads(threads)
        ours.pop("exported_fn", None)
    host.update(
        aten_add_normal_us=1.0,
        torch_threads=1,
        peer_env=dict(PEER_ENV),
        order="torchcbf, then CBFpy (subprocess), then torchcbf B = 1 again",
    )
    out = {
        "problem": "docs/peer_problem.md; u = filter(x, nominal(x, x_des)) as one "
        "call on both sides, float64, the same states",
        "states": n,
        "torchcbf_feasible_fraction": float(info.feasible.double().mean()),
        "host": host,
        "torchcbf": ours,
        "cbfpy": _peer_summary(peer),
        "answers": None,
        "speed": None,
    }
    if peer["status"] == "measured":
        with torch.no_grad():
            out.update(_compare(ours, peer, u_ours, u_exported, filt, x, x_des))
    return out


def _peer_rows(sbs: dict) -> dict:
    """The ``peers`` entry of the section: CBFpy's row from this run, if any."""
    peer = sbs["cbfpy"]
    if peer["status"] != "measured":
        return {
            "rows": [],
            "note": f"CBFpy not measured: {peer['status']}; build it with "
            f"{peer['install']}",
        }
    lib, tol = peer["library"], peer["settings"]["solver_tol"]
    row = {
        "library": f"CBFpy {lib['cbfpy']} (JAX {lib['jax']}, qpax {lib['qpax']}), "
        f"hard QP, solver_tol {tol:g}, jit",
        "what": "whole controller (nominal + filter)",
        "states_per_s": {B: t["states_per_s"] for B, t in peer["timing"].items()},
    }
    a = sbs["answers"]
    n_bad, n = a["states_over_tolerance"], a["states"]
    best = a["max_abs_diff_on_the_other_states"]
    agree = "no state agrees to the tolerance"
    if best is not None:
        agree = f"|u_torchcbf - u_cbfpy| <= {best:.1e} on {n - n_bad} of {n} states"
    if n_bad:
        wrong = sum(b["torchcbf_feasible_and_lower"] for b in a["over_tolerance"])
        agree += (
            f"; {n_bad} over {a['tolerance']:g} (up to "
            f"{a['max_abs_diff_eager_vs_cbfpy']:.1e}), of which {wrong} where "
            f"CBFpy's answer is not the optimum"
        )
    return {
        "rows": [row],
        "note": "measured in this run, side by side on the same states, one "
        f"thread each; {agree}",
    }


def section_peer(
    sizes: BenchmarkSizes, gen, log, *, peer_python: str | Path | None = None
) -> dict:
    """The filter's rows (eager, exported per batch), the nominal's violation
    rate and the side-by-side with CBFpy (:func:`side_by_side`, whose
    ``peer_python`` this passes on); ``peers`` holds CBFpy's row of this run."""
    n_max = max(max(sizes.peer_batches), 1)
    filt, X, X_des = peer_problem(max(n_max, 64), gen)
    U = peer_nominal(X, X_des)
    violation = _nominal_violation(filt, X, U)
    out = {}
    for B in sizes.peer_batches:
        log(f"peer problem: B = {B}")
        out[str(B)] = _rate(sizes, filt, X, U, B)
    exported = _exported(sizes, filt, X, U, log) if sizes.exported else {}
    sbs = side_by_side(sizes, gen, log, peer_python=peer_python)
    return {
        "torchcbf_exported": exported,
        "problem": "docs/peer_problem.md: Arm7 (f = [qd, 0], g = [0; I7]), "
        "tc.Barrier h = |p(q) - p0|² - r² (position_only=True; Arm7 declares "
        "second_order, nq = 7), tc.HOCBF alphas (1, 1), "
        "tc.SafetyFilter box ±10, "
        "u_nom = 5 (q_des - q) + 2 (qd_des - qd), samples U[-1, 1]",
        "torchcbf": out,
        "nominal_violation": violation,
        "cbfpy_side_by_side": sbs,
        "peers": _peer_rows(sbs),
    }
