"""``torchcbf benchmark``: timings of the filter pipeline, measured side by side.

Every number comes from one process and one run, so ratios between rows are
meaningful; each timing is the median (and where asked the 99th percentile) of
repeated ``time.perf_counter`` measurements after warm-up, under
``torch.no_grad()`` except where a backward pass is what is measured. States/s
is ``B / median`` of one batched call.

Sections: (0) start-up: ``import torchcbf`` and ``torchcbf --help`` in fresh
interpreters, (1) the Panda GP-P-HOCBF filter step and its stages, (2) the exact QP
backend against qpth, (3) the closed MuJoCo loop, (4) the GP fast path against
GPyTorch, (5) the shared 7-DOF peer problem of ``docs/peer_problem.md``.

The JSON holds no absolute path (the repository's files are named relative to
its root), so that it can be committed from any machine.
"""

from __future__ import annotations

import json
import math
import statistics
import subprocess
import sys
import time
import warnings
from collections.abc import Callable
from dataclasses import asdict, dataclass, replace
from functools import partial
from pathlib import Path

import gpytorch
import torch

import torchcbf as tc
from torchcbf.errors import ConfigurationError
from torchcbf.experiments.reproduce import machine_info, torch_threads
from torchcbf.sim import ComputedTorquePD, MujocoLoop, QuinticReference
from torchcbf.sim.trajectory import PANDA_Q0, PANDA_Q_MID

__all__ = ["PEER_RESULTS", "BenchmarkSizes", "format_table", "run_benchmark"]

F64 = torch.float64
OBSTACLE_CENTER = (0.295, 0.038, 0.458)
OBSTACLE_RADIUS = 0.02
ALPHAS = (5.0, 10.0)
ETA_BAR = 1.0
RKHS_BOUND = 50.0  # fixed, large enough that every β_i > 0 on the synthetic data
DISTURBANCE_SCALE = 0.2

#: The peers on the shared 7-DOF problem, as given in docs/peer_problem.md
#: (medians, states/s; measured elsewhere on this machine kind, NOT in this run).
PEER_RESULTS = {
    "source": "docs/peer_problem.md",
    "note": (
        "measured elsewhere on this machine kind (2 cores, float64), not in this "
        "run; the machine is shared, runs vary by about ±30%"
    ),
    "rows": [
        {
            "library": "CBFpy 0.1.0, JAX 0.4.30, qpax, hard QP, jit",
            "what": "whole controller",
            "states_per_s": {"1": 31.5e3, "64": 31e3, "1024": 50e3, "4096": 38e3},
        },
        {
            "library": "CBFpy 0.1.0, JAX 0.10.2, elastiqp, jit",
            "what": "whole controller",
            "states_per_s": {"1": 8.2e3, "64": 100e3, "1024": 91e3, "4096": 76e3},
            "range_low": {"1": 5.7e3, "64": 60e3, "1024": 70e3, "4096": 70e3},
        },
        {
            "library": "cbftorch 0.1.1 (torch, autograd + qpth)",
            "what": "HOCBF + box QP",
            "states_per_s": {"1": 101.0, "64": 2.9e3, "1024": 3.4e3, "4096": 3.7e3},
        },
        {
            "library": "cbftorch 0.1.1",
            "what": "HOCBF + closed form, box NOT enforced",
            "states_per_s": {"1": 778.0, "64": 36e3, "1024": 393e3, "4096": 555e3},
        },
        {
            "library": "cbftorch 0.1.1",
            "what": "HOCBF and Lie derivatives only",
            "states_per_s": {"1": 1.2e3, "64": 64e3, "1024": 434e3, "4096": 580e3},
        },
    ],
    "nominal_violation_fraction": 0.59,
}


@dataclass(frozen=True)
class BenchmarkSizes:
    """Problem sizes and repeat counts of one benchmark run.

    Attributes:
        filter_steps: B = 1 filter steps timed (median and p99).
        filter_batches: batch sizes of the batched Panda filter.
        qp_batches: batch sizes of the QP backend comparison.
        sim_envs: numbers of MuJoCo environments of the closed loop.
        sim_horizon: simulated seconds per closed-loop run.
        gp_queries: query-point counts of the GP comparison.
        peer_batches: batch sizes of the peer problem (1 is timed per state).
        gp_points: ``M``, the GP's data size.
        repeats: most repeats of one batched timing.
        min_repeats: fewest repeats of one batched timing.
        budget_s: wall seconds one batched timing aims at (bounded by the repeats).
        warmup: untimed calls before each timing.
        seed: seed of every random draw.
        compiled: also time ``filter.compile()`` / ``panda.compile()``.
        exported: also time ``filter.export()`` (AOTInductor, one per shape).
        export_chunk: the chunked exported rows use ``export(chunk=...)`` for
            batches above it (and divisible by it).
        startup_repeats: fresh interpreters timed per start-up row.
    """

    filter_steps: int = 1000
    filter_batches: tuple[int, ...] = (64, 1024, 4096)
    qp_batches: tuple[int, ...] = (1, 256, 4096)
    sim_envs: tuple[int, ...] = (1, 16, 256)
    sim_horizon: float = 0.2
    gp_queries: tuple[int, ...] = (1, 256, 4096)
    peer_batches: tuple[int, ...] = (1, 64, 1024, 4096)
    gp_points: int = 400
    repeats: int = 50
    min_repeats: int = 3
    budget_s: float = 1.0
    warmup: int = 2
    seed: int = 0
    compiled: bool = True
    exported: bool = True
    export_chunk: int = 1024
    startup_repeats: int = 5

    def __post_init__(self) -> None:
        for name in (
            "filter_steps",
            "gp_points",
            "repeats",
            "min_repeats",
            "export_chunk",
            "startup_repeats",
        ):
            if getattr(self, name) < 1:
                raise ConfigurationError(f"expected `{name}` >= 1")
        for name in (
            "filter_batches",
            "qp_batches",
            "sim_envs",
            "gp_queries",
            "peer_batches",
        ):
            if any(int(b) < 1 for b in getattr(self, name)):
                raise ConfigurationError(f"expected every entry of `{name}` >= 1")
        if not self.sim_horizon > 0 or not self.budget_s > 0:
            raise ConfigurationError("expected `sim_horizon` and `budget_s` > 0")

    def quick(self) -> BenchmarkSizes:
        """Fewer steps, a shorter closed loop without N = 256, no QP batch above
        256 (qpth takes seconds there), less repetition, no torch.compile or
        export."""
        return replace(
            self,
            filter_steps=200,
            sim_envs=tuple(n for n in self.sim_envs if n <= 16),
            sim_horizon=0.05,
            qp_batches=tuple(b for b in self.qp_batches if b <= 256),
            repeats=10,
            budget_s=0.3,
            startup_repeats=min(self.startup_repeats, 3),
            compiled=False,
            exported=False,
        )


# ---------------------------------------------------------------- timing helpers


def _times(fn: Callable[[], object], n: int, warmup: int) -> list[float]:
    for _ in range(warmup):
        fn()
    out = []
    for _ in range(n):
        t0 = time.perf_counter()
        fn()
        out.append(time.perf_counter() - t0)
    return out


def _adaptive(fn: Callable[[], object], sizes: BenchmarkSizes) -> list[float]:
    """Warm up, then as many repeats as fit the budget (within the bounds).

    A warm-up call slower than the budget ends the warm-up (a second one would
    only cost time), so slow rows get ``min_repeats`` timings.
    """
    first = 0.0
    for _ in range(max(sizes.warmup, 1)):
        t0 = time.perf_counter()
        fn()
        first = time.perf_counter() - t0
        if first > sizes.budget_s:
            break
    n = int(sizes.budget_s / max(first, 1e-9))
    n = max(sizes.min_repeats, min(sizes.repeats, n))
    return _times(fn, n, 0)


def _percentile(values: list[float], q: float) -> float:
    v = sorted(values)
    k = min(len(v) - 1, max(0, math.ceil(q * len(v)) - 1))
    return v[k]


def _stats(times: list[float], *, batch: int = 1, p99: bool = False) -> dict:
    med = statistics.median(times)
    out = {"median_ms": 1e3 * med, "states_per_s": batch / med, "n": len(times)}
    if p99:
        out["p99_ms"] = 1e3 * _percentile(times, 0.99)
    return out


# ------------------------------------------------------------------ problem setup


def _panda_states(panda, n: int, gen: torch.Generator) -> torch.Tensor:
    """States on and around the scenario path from ``q0`` towards ``q_mid``."""
    q0 = torch.tensor(PANDA_Q0, dtype=F64)
    q_mid = torch.tensor(PANDA_Q_MID, dtype=F64)
    s = 1.5 * torch.rand(n, 1, generator=gen, dtype=F64)
    q = q0 + s * (q_mid - q0) + 0.05 * torch.randn(n, 7, generator=gen, dtype=F64)
    q = torch.maximum(torch.minimum(q, panda.q_max), panda.q_min)
    qd = 0.3 * torch.randn(n, 7, generator=gen, dtype=F64)
    return panda.state(q, qd)


def _panda_gp(panda, M: int, gen: torch.Generator) -> tc.DisturbanceGP:
    """A GP on ``M`` random states near ``q0`` with the scenario's disturbance
    ``δ = −c M⁻¹(C q' + G)`` plus noise in ``[−σ_v, σ_v]``."""
    q0 = torch.tensor(PANDA_Q0, dtype=F64)
    q = q0 + 0.2 * torch.randn(M, 7, generator=gen, dtype=F64)
    q = torch.maximum(torch.minimum(q, panda.q_max), panda.q_min)
    qd = 0.3 * torch.randn(M, 7, generator=gen, dtype=F64)
    with torch.no_grad():
        tau = DISTURBANCE_SCALE * panda.bias(q, qd)
        y = -torch.linalg.solve(panda.mass_matrix(q), tau.unsqueeze(-1)).squeeze(-1)
    noise_bound = 0.02
    y = y + noise_bound * (2 * torch.rand(M, 7, generator=gen, dtype=F64) - 1)
    return tc.DisturbanceGP(
        panda.state(q, qd),
        y,
        lengthscale=1.0,
        noise_bound=noise_bound,
        rkhs_bound=RKHS_BOUND,
    )


def _random_qps(B: int, gen: torch.Generator):
    """``B`` feasible one-row + box problems (s = 7, box ±10) whose clipped
    nominal breaks the row, so every element reaches the backend."""
    s = 7
    u_nom = 15.0 * (2 * torch.rand(B, s, generator=gen, dtype=F64) - 1)
    a = torch.randn(B, s, generator=gen, dtype=F64)
    a = a / a.norm(dim=-1, keepdim=True)
    gap = 0.5 + 4.5 * torch.rand(B, generator=gen, dtype=F64)
    b = (a * u_nom.clamp(-10.0, 10.0)).sum(-1) + gap
    b = torch.minimum(b, 0.9 * 10.0 * a.abs().sum(-1))  # still reachable in the box
    return u_nom, a.unsqueeze(-2), b.unsqueeze(-1)


def _qpth_raw(u_nom, A, b, lo, hi):
    """qpth's QPFunction alone (no feasibility split, no certificate)."""
    from qpth.qp import QPFunction

    N, _, n = A.shape
    eye = torch.eye(n, dtype=F64).expand(N, n, n).contiguous()
    G = torch.cat([-A, eye, -eye], 1)
    h = torch.cat([-b, hi.expand(N, n), -lo.expand(N, n)], 1)
    empty = torch.empty(0, dtype=F64)
    return QPFunction(verbose=-1)(eye, -u_nom, G, h, empty, empty)


# ----------------------------------------------------------- the 7-DOF peer problem


class Arm7(tc.ControlAffineSystem):  # n = 14, s = 7 (docs/peer_problem.md)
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


def _peer_problem(n: int, gen: torch.Generator):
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
    x = torch.cat([q, qd], -1)
    u_nom = 5 * (q_des - q) + 2 * (qd_des - qd)
    return filt, x, u_nom


# ----------------------------------------------------------------------- sections
# Imports that take seconds and that neither ``import torchcbf``, printing help
# nor the eager filter needs (compile/export and the Panda's kinematic chain do).
HEAVY_MODULES = ("torch._dynamo", "pytorch_kinematics")

# Run in a fresh interpreter: ``code``, then one JSON line naming the heavy
# modules it imported.
_MODULES_PROBE = (
    "import json, sys\n{code}\n"
    f"print(json.dumps([m for m in {HEAVY_MODULES!r} if m in sys.modules]))"
)


def _help_command() -> tuple[list[str], str]:
    """The ``torchcbf`` entry point next to this interpreter (as a user runs it),
    else the module it calls; and how to name it in the results (no paths)."""
    script = Path(sys.executable).with_name("torchcbf")
    if script.is_file():
        return [str(script), "--help"], "torchcbf --help"
    module = [sys.executable, "-m", "torchcbf.cli", "--help"]
    return module, "python -m torchcbf.cli --help"


def _process_wall(argv: list[str], n: int) -> dict:
    """Wall seconds of ``n`` fresh processes of ``argv`` (each must succeed)."""
    times = []
    for _ in range(n):
        t0 = time.perf_counter()
        done = subprocess.run(argv, capture_output=True, text=True, check=False)
        times.append(time.perf_counter() - t0)
        if done.returncode != 0:
            raise RuntimeError(
                f"start-up row {argv[1:]!r} exited {done.returncode}: {done.stderr}"
            )
    return {
        "median_s": statistics.median(times),
        "min_s": min(times),
        "max_s": max(times),
        "n": n,
    }


def _heavy_imports(code: str) -> list[str]:
    """The :data:`HEAVY_MODULES` that a fresh interpreter running ``code`` imports."""
    probe = _MODULES_PROBE.format(code=code)
    done = subprocess.run(
        [sys.executable, "-c", probe], capture_output=True, text=True, check=True
    )
    return json.loads(done.stdout.strip().splitlines()[-1])


def _section_startup(sizes: BenchmarkSizes, log) -> dict:
    """Wall time of fresh processes: the interpreter alone, ``import torchcbf``,
    the first use of the filter (which imports torch) and ``torchcbf --help``."""
    n = sizes.startup_repeats
    py = sys.executable
    help_argv, help_name = _help_command()
    rows = {
        "python": ([py, "-c", "pass"], "python -c pass"),
        "import_torchcbf": ([py, "-c", "import torchcbf"], "import torchcbf"),
        "import_filter": (
            [py, "-c", "import torchcbf; torchcbf.SafetyFilter"],
            "import torchcbf; torchcbf.SafetyFilter",
        ),
        "help": (help_argv, help_name),
    }
    out: dict = {"what": "wall seconds of a fresh process (median of n)"}
    for key, (argv, name) in rows.items():
        log(f"start-up: {name}")
        out[key] = {"command": name, **_process_wall(argv, n)}
    out["heavy_modules_imported"] = {
        "import torchcbf": _heavy_imports("import torchcbf"),
        "import torchcbf; torchcbf.SafetyFilter": _heavy_imports(
            "import torchcbf; torchcbf.SafetyFilter"
        ),
    }
    return out


def _section_panda(sizes: BenchmarkSizes, gen, log) -> tuple[dict, dict]:
    panda = tc.robots.Panda()
    t0 = time.perf_counter()
    gp = _panda_gp(panda, sizes.gp_points, gen)
    gp_build_s = time.perf_counter() - t0
    lim = panda.torque_limits

    def make_filter(robot=panda):
        h = tc.SphereBarrier(robot, center=OBSTACLE_CENTER, radius=OBSTACLE_RADIUS)
        cbf = tc.GPPHOCBF(
            h,
            robot,
            gp,
            alphas=ALPHAS,
            eta_bar=ETA_BAR,
            epsilon=tc.ExpEpsilon(eps0=1.0, lam=0.0),
        )
        return cbf, tc.SafetyFilter([cbf], u_min=-lim, u_max=lim)

    cbf, filt = make_filter()
    lim_b = lim.expand(1, 7)

    n_pool = min(sizes.filter_steps, 1000)
    xs = _panda_states(panda, n_pool, gen)
    us = 0.5 * lim * (2 * torch.rand(n_pool, 7, generator=gen, dtype=F64) - 1)
    steps = sizes.filter_steps

    def per_step(fn) -> list[float]:
        for k in range(min(sizes.warmup * 5, n_pool)):
            fn(k)
        out = []
        for k in range(steps):
            i = k % n_pool
            t = time.perf_counter()
            fn(i)
            out.append(time.perf_counter() - t)
        return out

    rows = [cbf.constraints(xs[i : i + 1]) for i in range(n_pool)]
    log("panda filter: B = 1 step and stages")
    t_full = per_step(lambda i: filt(xs[i : i + 1], us[i : i + 1]))
    t_gp = per_step(lambda i: gp.mean(xs[i : i + 1]))
    t_rows = per_step(lambda i: cbf.constraints(xs[i : i + 1]))
    t_qp = per_step(
        lambda i: tc.solve_cbf_qp(us[i : i + 1], rows[i][0], rows[i][1], -lim_b, lim_b)
    )
    A_pool = torch.cat([r[0] for r in rows])
    b_pool = torch.cat([r[1] for r in rows])
    active = ((A_pool @ us.clamp(-lim, lim).unsqueeze(-1)).squeeze(-1) < b_pool).any(-1)
    single = {
        "full_step": _stats(t_full, p99=True),
        "stages": {
            "gp_mean": _stats(t_gp, p99=True),
            "barrier_rows": _stats(t_rows, p99=True),
            "qp": _stats(t_qp, p99=True),
        },
        "note": "barrier_rows = cbf.constraints(x), which includes its own GP mean",
        "qp_active_fraction": float(active.double().mean()),
        "distinct_states": n_pool,
    }
    batched = {}
    for B in sizes.filter_batches:
        log(f"panda filter: B = {B}")
        x = _panda_states(panda, B, gen)
        u = 0.5 * lim * (2 * torch.rand(B, 7, generator=gen, dtype=F64) - 1)
        # a fresh state tensor per call, as in a control loop: the robot reuses
        # its kinematics pass for the very same unchanged tensor
        batched[str(B)] = _stats(
            _adaptive(lambda x=x, u=u: filt(x.clone(), u), sizes), batch=B
        )
    config = {
        "gp_points": sizes.gp_points,
        "gp_rkhs_bound": RKHS_BOUND,
        "gp_build_s": gp_build_s,
        "barrier": f"sphere center {OBSTACLE_CENTER}, r = {OBSTACLE_RADIUS}",
        "method": "GPPHOCBF alphas (5, 10), ExpEpsilon(1, 0), eta_bar 1.0",
        "box": "Panda torque limits",
        "states": "q0 + s (q_mid - q0) + N(0, 0.05²), s ~ U[0, 1.5]; qd ~ N(0, 0.3²)",
        "u_nom": "U[-0.5, 0.5] × torque limits",
    }
    with torch_threads(1):
        single["full_step_1_thread"] = _stats(
            per_step(lambda i: filt(xs[i : i + 1], us[i : i + 1])), p99=True
        )
    section = {"config": config, "B1": single, "batched": batched}
    ctx = {
        "panda": panda,
        "gp": gp,
        "filter": filt,
        "cbf": cbf,
        "make_filter": make_filter,
    }

    def draw(B):
        x = _panda_states(panda, B, gen)
        return x, 0.5 * lim * (2 * torch.rand(B, 7, generator=gen, dtype=F64) - 1)

    def fast_rows(build) -> tuple[dict, dict]:
        """B = 1 (2 threads and 1) and batched timings of ``build(x, u)``'s
        step, one build per shape (its seconds recorded)."""
        seconds, out = {}, {}
        t0 = time.perf_counter()
        step = build(xs[:1], us[:1])
        seconds["B1"] = time.perf_counter() - t0
        out["B1"] = _stats(
            per_step(lambda i: step(xs[i : i + 1], us[i : i + 1])), p99=True
        )
        with torch_threads(1):
            out["B1_1_thread"] = _stats(
                per_step(lambda i: step(xs[i : i + 1], us[i : i + 1])), p99=True
            )
        out["batched"] = {}
        for B in sizes.filter_batches:
            x, u = draw(B)
            t0 = time.perf_counter()
            step = build(x, u)
            seconds[f"B{B}"] = time.perf_counter() - t0
            out["batched"][str(B)] = _stats(
                _adaptive(lambda x=x, u=u, f=step: f(x.clone(), u), sizes), batch=B
            )
        return out, seconds

    if sizes.compiled:
        log("panda filter, compiled step: B = 1 and batched (compiles first)")
        _, filt_c = make_filter()
        filt_c(xs[:1], us[:1])  # the validated eager first call
        filt_c.compile(dynamic=False)  # one graph per batch shape, the fastest
        # the first call at a shape compiles it
        comp, compile_s = fast_rows(lambda x, u: (filt_c(x.clone(), u), filt_c)[1])
        comp["compile_seconds"] = compile_s
        comp["note"] = (
            "filter.compile(dynamic=False): torch.compile of the whole no-grad "
            "step as one graph (kinematics, dynamics, GP mean, chain, one-row QP); "
            "input checks outside"
        )
        section["compiled"] = comp
        ctx["filter_compiled"] = filt_c
    if sizes.exported:
        log("panda filter, exported step (AOTInductor): B = 1 and batched")
        _, filt_e = make_filter()
        exp, export_s = fast_rows(filt_e.export)
        t0 = time.perf_counter()
        command = filt_e.export(xs[:1], us[:1], info=False)
        export_s["B1_command"] = time.perf_counter() - t0
        exp["B1_command"] = _stats(
            per_step(lambda i: command(xs[i : i + 1], us[i : i + 1])), p99=True
        )
        c = sizes.export_chunk
        for B in sizes.filter_batches:
            if B > c and B % c == 0:
                x, u = draw(B)
                t0 = time.perf_counter()
                step = filt_e.export(x, u, chunk=c)
                export_s[f"B{B}_chunked"] = time.perf_counter() - t0
                exp.setdefault("chunked", {})[str(B)] = _stats(
                    _adaptive(lambda x=x, u=u, f=step: f(x.clone(), u), sizes), batch=B
                )
        exp["export_seconds"] = export_s
        exp["note"] = (
            "filter.export(x, u_nom): torch.export + AOTInductor of the same "
            "step, one library per shape; finiteness and QP checks inside, shape "
            f"and stale-parameter checks in Python; chunked: export(chunk={c}); "
            "B1_command: export(info=False), the command alone"
        )
        section["exported"] = exp
    return section, ctx


def _section_qp(sizes: BenchmarkSizes, gen, log) -> dict:
    lo = torch.full((7,), -10.0, dtype=F64)
    hi = torch.full((7,), 10.0, dtype=F64)
    out = {}
    solvers = {
        "exact": lambda u, A, b: tc.solve_cbf_qp(u, A, b, lo, hi, backend="exact").u,
        "qpth": lambda u, A, b: tc.solve_cbf_qp(u, A, b, lo, hi, backend="qpth").u,
        "qpth_raw": lambda u, A, b: _qpth_raw(u, A, b, lo, hi),
    }
    for B in sizes.qp_batches:
        u_nom, A, b = _random_qps(B, gen)
        res = {}
        for name, solve in solvers.items():
            log(f"qp: {name}, B = {B}")
            fwd = _adaptive(partial(solve, u_nom, A, b), sizes)
            leaves = [t.clone().requires_grad_(True) for t in (u_nom, A, b)]
            with torch.enable_grad():
                loss = solve(*leaves).sum()
            # the same graph, backward repeatedly: one (possibly slow) forward
            bwd_fn = partial(loss.backward, retain_graph=True)
            bwd = _times(
                bwd_fn,
                max(sizes.min_repeats, min(sizes.repeats, len(fwd))),
                sizes.warmup,
            )
            res[name] = {
                "forward": _stats(fwd, batch=B),
                "backward": _stats(bwd, batch=B),
            }
        ex = res["exact"]
        for other in ("qpth", "qpth_raw"):
            for what in ("forward", "backward"):
                res[f"{other}_over_exact_{what}"] = (
                    res[other][what]["median_ms"] / ex[what]["median_ms"]
                )
        with torch.no_grad():
            diff = solvers["exact"](u_nom, A, b) - solvers["qpth_raw"](u_nom, A, b)
        res["max_abs_diff_exact_vs_qpth_raw"] = float(diff.abs().max())
        out[str(B)] = res
    return {
        "problems": "random one row + box ±10, s = 7, clipped nominal breaks the row",
        "backward": "time of loss.backward(retain_graph=True) alone (loss = u.sum(), "
        "grads w.r.t. u_nom, A, b), repeated on one forward graph",
        "qpth": "torchcbf's qpth backend (feasibility split + KKT certificate)",
        "qpth_raw": "qpth.qp.QPFunction alone",
        "batches": out,
    }


def _section_sim(sizes: BenchmarkSizes, ctx, log) -> dict:
    panda, gp, filt = ctx["panda"], ctx["gp"], ctx["filter"]
    nominal = ComputedTorquePD(panda, QuinticReference(), disturbance_model=gp)

    def controller(t, x):
        return filt(x, nominal(t, x))[0]

    def measure(ctrl, N: int, robot=panda) -> dict:
        loop = MujocoLoop(robot, N, disturbance_scale=DISTURBANCE_SCALE)
        loop.run(ctrl, 5 * loop.dt, progress=False)  # warm-up
        t0 = time.perf_counter()
        res = loop.run(ctrl, sizes.sim_horizon, progress=False)
        wall = time.perf_counter() - t0
        T = res.n_steps
        row = {
            "n_steps": T,
            "wall_s": wall,
            "env_steps_per_s": N * T / wall,
            "ms_per_step": 1e3 * wall / T,
        }
        if N == 1:
            row["real_time_factor"] = T * loop.dt / wall
        return row

    out = {}
    for N in sizes.sim_envs:
        log(f"closed loop: N = {N}")
        out[str(N)] = measure(controller, N)
    section = {
        "horizon_s": sizes.sim_horizon,
        "controller": "ComputedTorquePD(QuinticReference(), GP mean) -> SafetyFilter "
        "on the whole batch; MuJoCo dt = 1 ms, disturbance 0.2 (C q' + G)",
        "envs": out,
    }
    filt_c = ctx.get("filter_compiled")
    if filt_c is not None:

        def compiled_controller(t, x):
            return filt_c(x, nominal(t, x))[0]

        section["envs_compiled"] = {}
        for N in sizes.sim_envs[-1:]:  # one more compile per shape: the largest
            log(f"closed loop, compiled step: N = {N}")
            section["envs_compiled"][str(N)] = measure(compiled_controller, N)
        # the shared kinematics pass compiled instead (panda.compile()): the
        # nominal, the eager filter and the loop all reuse the compiled pass
        panda_c = tc.robots.Panda().compile()
        _, filt_p = ctx["make_filter"](panda_c)
        nominal_p = ComputedTorquePD(panda_c, QuinticReference(), disturbance_model=gp)

        def compiled_pass_controller(t, x):
            return filt_p(x, nominal_p(t, x))[0]

        section["envs_compiled_pass"] = {}
        section["envs_compiled_both"] = {}
        for N in sizes.sim_envs[-1:]:
            log(f"closed loop, compiled kinematics pass: N = {N}")
            section["envs_compiled_pass"][str(N)] = measure(
                compiled_pass_controller, N, panda_c
            )
        # both: the compiled step takes the compiled pass as an input
        filt_p.compile(dynamic=False)
        for N in sorted({1, sizes.sim_envs[-1]}):  # N = 1: the real-time factor
            log(f"closed loop, compiled pass and compiled step: N = {N}")
            section["envs_compiled_both"][str(N)] = measure(
                compiled_pass_controller, N, panda_c
            )
    if sizes.exported:
        # the exported step (it makes its own kinematics pass); the nominal and
        # the loop share the Panda's pass, compiled when compiling is on
        robot = tc.robots.Panda()
        if sizes.compiled:
            robot.compile()
        _, filt_e = ctx["make_filter"](robot)
        nominal_e = ComputedTorquePD(robot, QuinticReference(), disturbance_model=gp)
        section["envs_exported"] = {}
        for N in sorted({1, sizes.sim_envs[-1]}):
            log(f"closed loop, exported step: N = {N}")
            x0 = _panda_states(robot, N, torch.Generator().manual_seed(N))
            exported = filt_e.export(x0, torch.zeros(N, 7, dtype=F64))

            def exported_controller(t, x, f=exported):
                return f(x, nominal_e(t, x))[0]

            section["envs_exported"][str(N)] = measure(exported_controller, N, robot)
        section["exported_note"] = (
            "filter.export() step; nominal and MuJoCo loop share the Panda's "
            + ("compiled " if sizes.compiled else "")
            + "kinematics pass"
        )
    return section


def _section_gp(sizes: BenchmarkSizes, ctx, gen, log) -> dict:
    panda, gp = ctx["panda"], ctx["gp"]

    def gpytorch_mean(x):
        with gpytorch.settings.skip_posterior_variances(True):
            return gp.posterior_gpytorch(x)[0]

    out = {}
    for n in sizes.gp_queries:
        log(f"gp: {n} query points")
        x = _panda_states(panda, n, gen)
        res = {
            "mean": {
                "torchcbf": _stats(_adaptive(partial(gp.mean, x), sizes), batch=n),
                "gpytorch": _stats(
                    _adaptive(partial(gpytorch_mean, x), sizes), batch=n
                ),
            },
            "mean_variance": {
                "torchcbf": _stats(_adaptive(partial(gp.posterior, x), sizes), batch=n),
                "gpytorch": _stats(
                    _adaptive(partial(gp.posterior_gpytorch, x), sizes), batch=n
                ),
            },
        }
        for what in ("mean", "mean_variance"):
            r = res[what]
            r["gpytorch_over_torchcbf"] = (
                r["gpytorch"]["median_ms"] / r["torchcbf"]["median_ms"]
            )
        out[str(n)] = res
    return {
        "M": gp.M,
        "input_dim": gp.input_dim,
        "output_dim": gp.output_dim,
        "torchcbf": "DisturbanceGP.mean / .posterior (one shared Cholesky)",
        "gpytorch": "DisturbanceGP.posterior_gpytorch (exact Cholesky; mean-only "
        "with skip_posterior_variances)",
        "queries": out,
    }


def _section_peer(sizes: BenchmarkSizes, gen, log) -> dict:
    n_max = max(max(sizes.peer_batches), 1)
    filt, X, U = _peer_problem(max(n_max, 64), gen)
    with torch.no_grad():
        A, b, _ = filt.rows(X)
        row_viol = ((A @ U.unsqueeze(-1)).squeeze(-1) < b).any(-1)
        box_viol = (U.abs() > 10.0).any(-1)
    viol = row_viol | box_viol

    def rate(step, B: int) -> dict:
        if B > 1:
            return _stats(_adaptive(partial(step, X[:B], U[:B]), sizes), batch=B)
        n_pool = min(len(X), 1000)  # B = 1: one state after another
        for i in range(min(10, n_pool)):
            step(X[i : i + 1], U[i : i + 1])
        times = []
        for k in range(max(sizes.filter_steps, 1)):
            i = k % n_pool
            t = time.perf_counter()
            step(X[i : i + 1], U[i : i + 1])
            times.append(time.perf_counter() - t)
        return _stats(times, p99=True)

    out = {}
    for B in sizes.peer_batches:
        log(f"peer problem: B = {B}")
        out[str(B)] = rate(filt, B)
    exported = {}
    if sizes.exported:
        export_s = {}
        for B in sizes.peer_batches:
            log(f"peer problem, exported step: B = {B}")
            t0 = time.perf_counter()
            step = filt.export(X[:B], U[:B])
            export_s[f"B{B}"] = time.perf_counter() - t0
            exported[str(B)] = rate(step, B)
        log("peer problem, exported step returning the command alone: B = 1")
        t0 = time.perf_counter()
        command = filt.export(X[:1], U[:1], info=False)
        export_s["B1_command"] = time.perf_counter() - t0
        exported["1_command"] = rate(command, 1)
        exported["export_seconds"] = export_s
    return {
        "torchcbf_exported": exported,
        "problem": "docs/peer_problem.md: Arm7 (f = [qd, 0], g = [0; I7]), "
        "tc.Barrier h = |p(q) - p0|² - r² (position_only=True; Arm7 declares "
        "second_order, nq = 7), tc.HOCBF alphas (1, 1), "
        "tc.SafetyFilter box ±10, "
        "u_nom = 5 (q_des - q) + 2 (qd_des - qd), samples U[-1, 1]",
        "torchcbf": out,
        "nominal_violation": {
            "states": len(X),
            "row_or_box": float(viol.double().mean()),
            "row": float(row_viol.double().mean()),
            "box": float(box_viol.double().mean()),
            "facts_say": PEER_RESULTS["nominal_violation_fraction"],
        },
        "peers": PEER_RESULTS,
    }


# ------------------------------------------------------------------------- driver


def run_benchmark(
    out_path: str | Path = "benchmarks/latest.json",
    *,
    quick: bool = False,
    progress: bool = True,
    sizes: BenchmarkSizes | None = None,
) -> dict:
    """Run every section once, write the JSON and return it.

    Args:
        out_path: JSON file to write (parents are created).
        quick: use :meth:`BenchmarkSizes.quick` of ``sizes`` (or of the defaults).
        progress: print the section being measured.
        sizes: problem sizes and repeats; default :class:`BenchmarkSizes`.

    Returns:
        The results dict (also written to ``out_path``).
    """
    sizes = BenchmarkSizes() if sizes is None else sizes
    if quick:
        sizes = sizes.quick()
    out_path = Path(out_path)

    def log(msg: str) -> None:
        if progress:
            print(f"[benchmark] {msg}", flush=True)

    gen = torch.Generator().manual_seed(sizes.seed)
    t0 = time.perf_counter()
    results: dict = {
        "machine": machine_info(),
        "sizes": asdict(sizes),
        "quick": bool(quick),
        "dtype": "float64",
        "timing": "median (p99 where given) of time.perf_counter, after warm-up, "
        "under torch.no_grad() except QP backward",
    }
    with warnings.catch_warnings(record=True) as caught, torch.no_grad():
        warnings.simplefilter("always")
        # Fresh processes: what this one has imported does not count there.
        results["startup"] = _section_startup(sizes, log)
        panda, ctx = _section_panda(sizes, gen, log)
        results["panda_filter"] = panda
        results["qp_backends"] = _section_qp(sizes, gen, log)
        results["closed_loop"] = _section_sim(sizes, ctx, log)
        results["gp"] = _section_gp(sizes, ctx, gen, log)
        results["peer_problem"] = _section_peer(sizes, gen, log)
    counts: dict[str, int] = {}
    for w in caught:
        key = f"{w.category.__name__}: {str(w.message)[:120]}"
        counts[key] = counts.get(key, 0) + 1
    results["warnings"] = counts
    results["total_wall_s"] = time.perf_counter() - t0
    out_path.parent.mkdir(parents=True, exist_ok=True)
    out_path.write_text(json.dumps(results, indent=2))
    return results


# -------------------------------------------------------------------------- table


def _rate(v: float) -> str:
    if v >= 1e6:
        return f"{v / 1e6:.2f}M/s"
    if v >= 1e3:
        return f"{v / 1e3:.1f}k/s"
    return f"{v:.0f}/s"


def format_table(results: dict) -> str:
    """A plain-text summary of :func:`run_benchmark`'s results."""
    m = results["machine"]
    lines = [
        f"torchcbf {m['torchcbf']}  torch {m['torch']}  mujoco {m['mujoco']}  "
        f"{m['cpu']} ({m['cores']} cores, {m['torch_threads']} threads)"
        + ("  [quick]" if results.get("quick") else ""),
    ]
    st = results.get("startup")  # absent from files written before it existed
    if st:
        lines += ["", "0. Start-up, fresh process (median wall s)"]
        for key in ("python", "import_torchcbf", "import_filter", "help"):
            r = st[key]
            lines.append(
                f"   {r['command']:<40} {r['median_s']:7.3f} s"
                f"  (min {r['min_s']:.3f}, max {r['max_s']:.3f}, n = {r['n']})"
            )
        neither = "neither " + " nor ".join(HEAVY_MODULES)
        for code, mods in st["heavy_modules_imported"].items():
            lines.append(f"   {code}: imports {', '.join(mods) or neither}")
    lines += [
        "",
        "1. Panda GP-P-HOCBF filter (M = "
        f"{results['panda_filter']['config']['gp_points']})",
    ]
    s1 = results["panda_filter"]["B1"]
    f = s1["full_step"]
    lines.append(
        f"   B=1 full step      median {f['median_ms']:.3f} ms"
        f"  p99 {f['p99_ms']:.3f} ms"
        f"  ({f['n']} steps, QP active on {100 * s1['qp_active_fraction']:.0f}%)"
    )
    for k, v in s1["stages"].items():
        lines.append(
            f"   B=1 {k:<14} median {v['median_ms']:.3f} ms  p99 {v['p99_ms']:.3f} ms"
        )
    f1 = s1.get("full_step_1_thread")
    if f1:
        lines.append(f"   B=1 full step, 1 thread  median {f1['median_ms']:.3f} ms")
    for B, v in results["panda_filter"]["batched"].items():
        lines.append(
            f"   B={B:<5} {_rate(v['states_per_s']):>10}  ({v['median_ms']:.2f} ms)"
        )
    chunk = results["sizes"].get("export_chunk")
    for key, label, verb, seconds in (
        ("compiled", "compiled", "compile", "compile_seconds"),
        ("exported", "exported", "export", "export_seconds"),
    ):
        fast = results["panda_filter"].get(key)
        if not fast:
            continue
        f1, f1t = fast["B1"], fast["B1_1_thread"]
        lines.append(
            f"   {label} step: B=1 median {f1['median_ms']:.3f} ms "
            f"p99 {f1['p99_ms']:.3f} ms (1 thread {f1t['median_ms']:.3f} ms), "
            f"{verb} " + ", ".join(f"{k} {v:.0f} s" for k, v in fast[seconds].items())
        )
        if "B1_command" in fast:
            fc = fast["B1_command"]
            lines.append(
                f"   {label} step, command only (info=False): B=1 median "
                f"{fc['median_ms']:.3f} ms p99 {fc['p99_ms']:.3f} ms"
            )
        rows = [(B, v, "") for B, v in fast["batched"].items()]
        rows += [
            (B, v, f", chunks of {chunk}") for B, v in fast.get("chunked", {}).items()
        ]
        for B, v, note in rows:
            lines.append(
                f"   {label} B={B:<5} {_rate(v['states_per_s']):>10}"
                f"  ({v['median_ms']:.2f} ms){note}"
            )
    lines += ["", "2. QP, one row + box, s=7 (median ms fwd / bwd)"]
    lines.append(
        f"   {'B':>5} {'exact':>17} {'qpth (torchcbf)':>19} {'qpth raw':>19}"
        "  qpth/exact fwd, bwd"
    )
    for B, r in results["qp_backends"]["batches"].items():
        cells = [
            f"{r[k]['forward']['median_ms']:8.3f}/{r[k]['backward']['median_ms']:<8.3f}"
            for k in ("exact", "qpth", "qpth_raw")
        ]
        lines.append(
            f"   {B:>5} {cells[0]:>17} {cells[1]:>19} {cells[2]:>19}"
            f"  {r['qpth_raw_over_exact_forward']:.1f}x, "
            f"{r['qpth_raw_over_exact_backward']:.1f}x (raw)"
        )
    cl = results["closed_loop"]
    lines += ["", f"3. Closed loop (MuJoCo + nominal + filter, {cl['horizon_s']} s)"]
    for N, r in cl["envs"].items():
        extra = (
            f"  real-time factor {r['real_time_factor']:.3f}"
            if "real_time_factor" in r
            else ""
        )
        lines.append(
            f"   N={N:<4} {_rate(r['env_steps_per_s']):>10} env-steps"
            f"  ({r['ms_per_step']:.2f} ms/step){extra}"
        )
    rows = (
        ("envs_compiled", "compiled step"),
        ("envs_compiled_pass", "compiled pass"),
        ("envs_compiled_both", "compiled pass + step"),
        ("envs_exported", "exported step"),
    )
    for key, label in rows:
        for N, r in cl.get(key, {}).items():
            rtf = r.get("real_time_factor")
            lines.append(
                f"   {label} N={N:<4} {_rate(r['env_steps_per_s']):>10} env-steps"
                f"  ({r['ms_per_step']:.2f} ms/step)"
                + ("" if rtf is None else f"  real-time factor {rtf:.3f}")
            )
    lines += ["", "4. GP, torchcbf vs GPyTorch (median ms)"]
    lines.append(f"   {'points':>6} {'mean':>26} {'mean+variance':>28}")
    for n, r in results["gp"]["queries"].items():
        cells = []
        for w in ("mean", "mean_variance"):
            a, g = r[w]["torchcbf"]["median_ms"], r[w]["gpytorch"]["median_ms"]
            cells.append(
                f"{a:8.3f} vs {g:8.3f} ({r[w]['gpytorch_over_torchcbf']:.0f}x)"
            )
        lines.append(f"   {n:>6} {cells[0]:>26} {cells[1]:>28}")
    pp = results["peer_problem"]
    lines += ["", "5. Shared 7-DOF peer problem, states/s"]
    batches = list(pp["torchcbf"].keys())
    lines.append(f"   {'':<40}" + "".join(f"{'B=' + b:>15}" for b in batches))
    lines.append(
        f"   {'torchcbf (this run): HOCBF + box QP':<40}"
        + "".join(f"{_rate(pp['torchcbf'][b]['states_per_s']):>15}" for b in batches)
    )
    pe_all = pp.get("torchcbf_exported", {})
    for suffix, label in (
        ("", "exported step"),
        ("_command", "exported, command only"),
    ):
        pe = {b: pe_all[b + suffix] for b in batches if b + suffix in pe_all}
        if pe:
            lines.append(
                f"   {'torchcbf (this run): ' + label:<40}"
                + "".join(
                    f"{_rate(pe[b]['states_per_s']) if b in pe else '-':>15}"
                    for b in batches
                )
            )
    for row in pp["peers"]["rows"]:
        lines.append(f"   {row['library']}: {row['what']}")
        cells = []
        for b in batches:
            hi, lo = row["states_per_s"].get(b), row.get("range_low", {}).get(b)
            cell = "-" if hi is None else _rate(hi)
            if lo is not None:
                cell = f"{_rate(lo)[:-2]}-{cell}"
            cells.append(f"{cell:>15}")
        label = "  (peers' figures)"
        lines.append(f"   {label:<40}" + "".join(cells))
    lines.append("   (peer rows: " + pp["peers"]["note"] + ")")
    nv = pp["nominal_violation"]
    lines.append(
        f"   nominal breaks row or box on {100 * nv['row_or_box']:.1f}% of "
        f"{nv['states']} states (peers' figure: {100 * nv['facts_say']:.0f}%)"
    )
    if results.get("warnings"):
        lines.append("\nwarnings during the run:")
        lines += [f"   {n} x {k}" for k, n in results["warnings"].items()]
    lines.append(f"total wall time {results['total_wall_s']:.1f} s")
    return "\n".join(lines)
