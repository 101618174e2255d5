"""Section 1: the Panda GP-P-HOCBF filter step (B = 1 latency, its stages,
batched throughput; compiled and exported steps), and the Panda problem the
closed loop and the GP sections reuse."""

from __future__ import annotations

import time

import torch

import torchcbf as tc
from torchcbf.apps.benchmark.sizes import BenchmarkSizes
from torchcbf.apps.benchmark.timing import adaptive, stats
from torchcbf.experiments.reproduce import torch_threads
from torchcbf.sim.trajectory import PANDA_Q0, PANDA_Q_MID

__all__ = [
    "DISTURBANCE_SCALE",
    "F64",
    "panda_context",
    "panda_gp",
    "panda_states",
    "section_panda",
]

F64 = torch.float64
OBSTACLE_CENTER = (0.295, 0.038, 0.458)
OBSTACLE_RADIUS = 0.02
ALPHAS = (5.0, 10.0)
ETA_BAR = 1.0
RKHS_BOUND = 50.0  # fixed, large enough that every β_i > 0 on the synthetic data
DISTURBANCE_SCALE = 0.2


def panda_states(panda, n: int, gen: torch.Generator) -> torch.Tensor:
    """States on and around the scenario path from ``q0`` towards ``q_mid``."""
    q0 = torch.tensor(PANDA_Q0, dtype=F64)
    q_mid = torch.tensor(PANDA_Q_MID, dtype=F64)
    s = 1.5 * torch.rand(n, 1, generator=gen, dtype=F64)
    q = q0 + s * (q_mid - q0) + 0.05 * torch.randn(n, 7, generator=gen, dtype=F64)
    q = torch.maximum(torch.minimum(q, panda.q_max), panda.q_min)
    qd = 0.3 * torch.randn(n, 7, generator=gen, dtype=F64)
    return panda.state(q, qd)


def panda_gp(panda, M: int, gen: torch.Generator) -> tc.DisturbanceGP:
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


class _PandaBench:
    """The Panda problem of the section: the robot, its GP, a pool of states
    and nominals for the B = 1 rows, and the random draws of the batched ones
    (from the one generator, in the order the rows are measured)."""

    def __init__(self, sizes: BenchmarkSizes, gen: torch.Generator) -> None:
        self.sizes, self.gen = sizes, gen
        self.panda = tc.robots.Panda()
        t0 = time.perf_counter()
        self.gp = panda_gp(self.panda, sizes.gp_points, gen)
        self.gp_build_s = time.perf_counter() - t0
        self.lim = self.panda.torque_limits
        self.n_pool = min(sizes.filter_steps, 1000)
        self.xs = panda_states(self.panda, self.n_pool, gen)
        self.us = self._nominals(self.n_pool)

    def _nominals(self, n: int) -> torch.Tensor:
        rand = torch.rand(n, 7, generator=self.gen, dtype=F64)
        return 0.5 * self.lim * (2 * rand - 1)

    def make_filter(self, robot=None):
        """``(cbf, filter)`` of the section's method on ``robot`` (default the
        section's Panda)."""
        robot = self.panda if robot is None else robot
        h = tc.SphereBarrier(robot, center=OBSTACLE_CENTER, radius=OBSTACLE_RADIUS)
        cbf = tc.GPPHOCBF(
            h,
            robot,
            self.gp,
            alphas=ALPHAS,
            eta_bar=ETA_BAR,
            epsilon=tc.ExpEpsilon(eps0=1.0, lam=0.0),
        )
        return cbf, tc.SafetyFilter([cbf], u_min=-self.lim, u_max=self.lim)

    def draw(self, B: int) -> tuple[torch.Tensor, torch.Tensor]:
        x = panda_states(self.panda, B, self.gen)
        return x, self._nominals(B)

    def per_step(self, fn) -> list[float]:
        """Seconds of ``fn(i)`` per pool state ``i``, one state after another."""
        for k in range(min(self.sizes.warmup * 5, self.n_pool)):
            fn(k)
        out = []
        for k in range(self.sizes.filter_steps):
            i = k % self.n_pool
            t = time.perf_counter()
            fn(i)
            out.append(time.perf_counter() - t)
        return out

    def single(self, step) -> dict:
        """B = 1 statistics (with p99) of ``step(x, u)`` over the pool."""
        xs, us = self.xs, self.us
        return stats(
            self.per_step(lambda i: step(xs[i : i + 1], us[i : i + 1])), p99=True
        )

    def batched(self, step, x, u, B: int) -> dict:
        # a fresh state tensor per call, as in a control loop: the robot reuses
        # its kinematics pass for the very same unchanged tensor
        return stats(adaptive(lambda: step(x.clone(), u), self.sizes), batch=B)

    def fast_rows(self, build) -> tuple[dict, dict]:
        """B = 1 (2 threads and 1) and batched timings of ``build(x, u)``'s
        step, one build per shape (its seconds recorded)."""
        seconds, out = {}, {}
        t0 = time.perf_counter()
        step = build(self.xs[:1], self.us[:1])
        seconds["B1"] = time.perf_counter() - t0
        out["B1"] = self.single(step)
        with torch_threads(1):
            out["B1_1_thread"] = self.single(step)
        out["batched"] = {}
        for B in self.sizes.filter_batches:
            x, u = self.draw(B)
            t0 = time.perf_counter()
            step = build(x, u)
            seconds[f"B{B}"] = time.perf_counter() - t0
            out["batched"][str(B)] = self.batched(step, x, u, B)
        return out, seconds


def _single_step(bench: _PandaBench, cbf, filt, log) -> dict:
    """The eager B = 1 step and its stages: GP mean, barrier rows, QP."""
    xs, us, lim_b = bench.xs, bench.us, bench.lim.expand(1, 7)
    rows = [cbf.constraints(xs[i : i + 1]) for i in range(bench.n_pool)]
    log("panda filter: B = 1 step and stages")
    t_full = bench.per_step(lambda i: filt(xs[i : i + 1], us[i : i + 1]))
    t_gp = bench.per_step(lambda i: bench.gp.mean(xs[i : i + 1]))
    t_rows = bench.per_step(lambda i: cbf.constraints(xs[i : i + 1]))
    t_qp = bench.per_step(
        lambda i: tc.solve_cbf_qp(us[i : i + 1], rows[i].A, rows[i].b, -lim_b, lim_b)
    )
    A_pool = torch.cat([r.A for r in rows])
    b_pool = torch.cat([r.b for r in rows])
    u_box = us.clamp(-bench.lim, bench.lim).unsqueeze(-1)
    active = ((A_pool @ u_box).squeeze(-1) < b_pool).any(-1)
    return {
        "full_step": stats(t_full, p99=True),
        "stages": {
            "gp_mean": stats(t_gp, p99=True),
            "barrier_rows": stats(t_rows, p99=True),
            "qp": stats(t_qp, p99=True),
        },
        "note": "barrier_rows = cbf.constraints(x), which includes its own GP mean",
        "qp_active_fraction": float(active.double().mean()),
        "distinct_states": bench.n_pool,
    }


def _batched_steps(bench: _PandaBench, filt, log) -> dict:
    out = {}
    for B in bench.sizes.filter_batches:
        log(f"panda filter: B = {B}")
        x, u = bench.draw(B)
        out[str(B)] = bench.batched(filt, x, u, B)
    return out


def _config(bench: _PandaBench) -> dict:
    return {
        "gp_points": bench.sizes.gp_points,
        "gp_rkhs_bound": RKHS_BOUND,
        "gp_build_s": bench.gp_build_s,
        "barrier": f"sphere center {OBSTACLE_CENTER}, r = {OBSTACLE_RADIUS}",
        "method": "GPPHOCBF alphas (5, 10), ExpEpsilon(1, 0), eta_bar 1.0",
        "box": "Panda torque limits",
        "states": "q0 + s (q_mid - q0) + N(0, 0.05²), s ~ U[0, 1.5]; qd ~ N(0, 0.3²)",
        "u_nom": "U[-0.5, 0.5] × torque limits",
    }


def _compiled_step(bench: _PandaBench, log):
    """The ``filter.compile()`` rows, and the compiled filter."""
    log("panda filter, compiled step: B = 1 and batched (compiles first)")
    _, filt_c = bench.make_filter()
    filt_c(bench.xs[:1], bench.us[:1])  # the validated eager first call
    filt_c.compile(dynamic=False)  # one graph per batch shape, the fastest
    # the first call at a shape compiles it
    comp, compile_s = bench.fast_rows(lambda x, u: (filt_c(x.clone(), u), filt_c)[1])
    comp["compile_seconds"] = compile_s
    comp["note"] = (
        "filter.compile(dynamic=False): torch.compile of the whole no-grad "
        "step as one graph (kinematics, dynamics, GP mean, chain, one-row QP); "
        "input checks outside"
    )
    return comp, filt_c


def _exported_step(bench: _PandaBench, log) -> dict:
    """The ``filter.export()`` rows: per shape, the command alone, chunked."""
    log("panda filter, exported step (AOTInductor): B = 1 and batched")
    _, filt_e = bench.make_filter()
    exp, export_s = bench.fast_rows(filt_e.export)
    t0 = time.perf_counter()
    command = filt_e.export(bench.xs[:1], bench.us[:1], info=False)
    export_s["B1_command"] = time.perf_counter() - t0
    exp["B1_command"] = bench.single(command)
    c = bench.sizes.export_chunk
    for B in bench.sizes.filter_batches:
        if B > c and B % c == 0:
            x, u = bench.draw(B)
            t0 = time.perf_counter()
            step = filt_e.export(x, u, chunk=c)
            export_s[f"B{B}_chunked"] = time.perf_counter() - t0
            exp.setdefault("chunked", {})[str(B)] = bench.batched(step, x, u, B)
    exp["export_seconds"] = export_s
    exp["note"] = (
        "filter.export(x, u_nom): torch.export + AOTInductor of the same "
        "step, one library per shape; finiteness and QP checks inside, shape "
        f"and stale-parameter checks in Python; chunked: export(chunk={c}); "
        "B1_command: export(info=False), the command alone"
    )
    return exp


def _context(bench: _PandaBench, cbf, filt) -> dict:
    return {
        "panda": bench.panda,
        "gp": bench.gp,
        "filter": filt,
        "cbf": cbf,
        "make_filter": bench.make_filter,
    }


def panda_context(sizes: BenchmarkSizes, gen) -> dict:
    """What the later sections reuse, without the section's timings (a run of
    some sections only): the same draws from ``gen`` as the section's set-up."""
    bench = _PandaBench(sizes, gen)
    return _context(bench, *bench.make_filter())


def section_panda(sizes: BenchmarkSizes, gen, log) -> tuple[dict, dict]:
    """The section, and what the later sections reuse (``ctx``: the Panda, its
    GP, the eager and compiled filters, ``make_filter(robot)``)."""
    bench = _PandaBench(sizes, gen)
    cbf, filt = bench.make_filter()
    single = _single_step(bench, cbf, filt, log)
    batched = _batched_steps(bench, filt, log)
    config = _config(bench)
    with torch_threads(1):
        single["full_step_1_thread"] = bench.single(filt)
    section = {"config": config, "B1": single, "batched": batched}
    ctx = _context(bench, cbf, filt)
    if sizes.compiled:
        section["compiled"], ctx["filter_compiled"] = _compiled_step(bench, log)
    if sizes.exported:
        section["exported"] = _exported_step(bench, log)
    return section, ctx
