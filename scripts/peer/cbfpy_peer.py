"""The CBFpy peer on the shared 7-DOF problem (docs/peer_problem.md).

Run with the peer environment's python (``make peer-venv`` builds it)::

    .peer-venv/bin/python scripts/peer/cbfpy_peer.py STATES.npz OUT.json

``STATES.npz`` holds ``x`` `(N, 14)` and ``x_des`` `(N, 14)` (``[q_des,
q'_des]``), written by torchcbf's benchmark. The problem is built in CBFpy's
own terms: a ``CBFConfig`` with ``f = [q'; 0]``, ``g = [0; I_7]``, the
relative-degree-2 barrier ``h_2 = |p(q) - p0|² - r²``, ``alpha = alpha_2 =
identity`` (torchcbf's ``alphas=(1, 1)``), the box ``|u| <= 10`` and the hard
QP (``relax_qp=False``, qpax's interior point at ``--solver-tol``). The
nominal PD is inside the jitted controller, CBFpy's idiom (its
``examples/point_robot_demo.py``): ``jax.jit(lambda z, z_des:
cbf.safety_filter(z, nominal(z, z_des)))``; batches are ``jax.vmap`` of it.

CBFpy's convention equals torchcbf's HOCBF here: its ``h_2`` becomes
``psi_1 = dh_2/dt + alpha_2(h_2)`` and the QP row is ``Lf psi_1 + Lg psi_1 u
>= -alpha(psi_1)``, i.e. ``G u <= h`` with ``G = -Lg psi_1``.

Writes a JSON: the commands ``u`` `(N, 7)` of the B = 1 controller, whether
qpax converged per state and the commands with qpax given more iterations
(``--more-iterations``; both computed apart from the timing), the batched
commands' largest difference from them, the timings (median, p10, p90 after
warm-up; B = 1 one state after another, each call blocked until ready), the
versions and the thread settings. Needs ``JAX_ENABLE_X64=1`` (float64, as
torchcbf) and is meant for ``JAX_PLATFORMS=cpu``.
"""

from __future__ import annotations

import argparse
import json
import math
import os
import platform
import statistics
import sys
import time
from importlib import metadata

import jax
import jax.numpy as jnp
import numpy as np
import qpax
from cbfpy import CBF, CBFConfig

N_JOINTS, LINK, RADIUS, U_MAX = 7, 0.3, 0.4, 10.0
P0 = (1.2, 0.0, 0.0)
KP, KD = 5.0, 2.0


def position(q):
    """The planar-like 7-link position ``p(q)`` of docs/peer_problem.md."""
    phi = jnp.cumsum(q)
    return LINK * jnp.stack([jnp.cos(phi).sum(), jnp.sin(phi).sum(), jnp.sin(q).sum()])


class Arm7Config(CBFConfig):
    """The shared problem as a CBFpy configuration (hard QP)."""

    def __init__(self, solver_tol: float):
        super().__init__(
            n=2 * N_JOINTS,
            m=N_JOINTS,
            u_min=-U_MAX * np.ones(N_JOINTS),
            u_max=U_MAX * np.ones(N_JOINTS),
            relax_qp=False,
            solver_tol=solver_tol,
            backend="qpax",
        )

    def f(self, z):
        return jnp.concatenate([z[N_JOINTS:], jnp.zeros(N_JOINTS)])

    def g(self, z):
        return jnp.concatenate([jnp.zeros((N_JOINTS, N_JOINTS)), jnp.eye(N_JOINTS)])

    def h_2(self, z):
        d = position(z[:N_JOINTS]) - jnp.asarray(P0)
        return jnp.array([jnp.sum(d**2) - RADIUS**2])

    def alpha(self, h):
        return 1.0 * h

    def alpha_2(self, h_2):
        return 1.0 * h_2


def nominal(z, z_des):
    """``u_nom = 5 (q_des - q) + 2 (q'_des - q')``."""
    e = z_des - z
    return KP * e[:N_JOINTS] + KD * e[N_JOINTS:]


def build(solver_tol: float):
    """``(cbf, controller, batched controller)``, both controllers jitted."""
    cbf = CBF.from_config(Arm7Config(solver_tol))

    def safe_controller(z, z_des):
        return cbf.safety_filter(z, nominal(z, z_des))

    return cbf, jax.jit(safe_controller), jax.jit(jax.vmap(safe_controller))


def converged(cbf, solver_tol: float, x, x_des) -> np.ndarray:
    """qpax's convergence flag per state (the controller's QP, solved apart)."""

    def flag(z, z_des):
        P, q, A, b, G, h = cbf.qp_data(z, nominal(z, z_des))
        return qpax.solve_qp(P, q, A, b, G, h, solver_tol=solver_tol)[4]

    return np.asarray(jax.jit(jax.vmap(flag))(x, x_des)).astype(bool)


def answers_with(cbf, solver_tol: float, max_iter: int, x, x_des) -> np.ndarray:
    """The controller's commands with qpax run up to ``max_iter`` iterations
    (CBFpy passes none: qpax's default, 30), solved apart from the timing: a
    disagreement that more iterations would remove is the solver's budget."""

    def command(z, z_des):
        P, q, A, b, G, h = cbf.qp_data(z, nominal(z, z_des))
        x_qp = qpax.solve_qp(P, q, A, b, G, h, solver_tol=solver_tol, max_iter=max_iter)
        return x_qp[0][: cbf.m]

    return np.asarray(jax.jit(jax.vmap(command))(x, x_des))


def percentile(values: list[float], q: float) -> float:
    """Nearest-rank percentile, as torchcbf's benchmark (``timing.percentile``)."""
    v = sorted(values)
    return v[min(len(v) - 1, max(0, math.ceil(q * len(v)) - 1))]


def summary(times: list[float], batch: int) -> dict:
    """Median, p10 and p90 [ms], states/s (``batch / median``) and the count."""
    med = statistics.median(times)
    return {
        "median_ms": 1e3 * med,
        "p10_ms": 1e3 * percentile(times, 0.1),
        "p90_ms": 1e3 * percentile(times, 0.9),
        "states_per_s": batch / med,
        "n": len(times),
    }


def time_single(fn, xs, ds, steps: int, warmup: int) -> dict:
    """B = 1: one state after another, cycling through the pool."""
    for i in range(warmup):
        fn(xs[i % len(xs)], ds[i % len(xs)]).block_until_ready()
    times = []
    for k in range(steps):
        a, b = xs[k % len(xs)], ds[k % len(xs)]
        t0 = time.perf_counter()
        fn(a, b).block_until_ready()
        times.append(time.perf_counter() - t0)
    return summary(times, 1)


def time_batch(fn, x, d, budget_s: float, repeats: int, warmup: int) -> dict:
    """One batched call, repeated within the budget (3 to ``repeats`` times)."""
    first = 0.0
    for _ in range(max(warmup, 1)):
        t0 = time.perf_counter()
        fn(x, d).block_until_ready()
        first = time.perf_counter() - t0
    n = max(3, min(repeats, int(budget_s / max(first, 1e-9))))
    times = []
    for _ in range(n):
        t0 = time.perf_counter()
        fn(x, d).block_until_ready()
        times.append(time.perf_counter() - t0)
    return summary(times, len(x))


def versions() -> dict:
    names = ("cbfpy", "jax", "jaxlib", "qpax", "numpy")
    return {name: metadata.version(name) for name in names}


def run(args) -> dict:
    if not jax.config.jax_enable_x64:
        raise SystemExit("set JAX_ENABLE_X64=1: the comparison is in float64")
    data = np.load(args.states)
    x, x_des = np.asarray(data["x"], np.float64), np.asarray(data["x_des"], np.float64)
    if x.ndim != 2 or x.shape[1] != 2 * N_JOINTS or x_des.shape != x.shape:
        raise SystemExit(
            f"expected `x` and `x_des` of shape (N, 14) in {args.states}, got "
            f"{x.shape} and {x_des.shape}"
        )
    cbf, single, batched = build(args.solver_tol)
    xs = [jax.device_put(row) for row in x]
    ds = [jax.device_put(row) for row in x_des]
    t0 = time.perf_counter()
    single(xs[0], ds[0]).block_until_ready()
    jit_s = time.perf_counter() - t0
    u = np.stack([np.asarray(single(a, b)) for a, b in zip(xs, ds, strict=True)])
    out = {
        "library": versions(),
        "python": platform.python_version(),
        "device": str(jax.devices()[0]),
        "settings": {
            "backend": cbf.backend,
            "relax_qp": cbf.relax_qp,
            "solver_tol": cbf.solver_tol,
            "qpax_max_iter": "qpax's default (30; CBFpy does not pass it)",
        },
        "env": {
            k: os.environ.get(k)
            for k in (
                "JAX_ENABLE_X64",
                "JAX_PLATFORMS",
                "XLA_FLAGS",
                "OMP_NUM_THREADS",
                "OPENBLAS_NUM_THREADS",
                "MKL_NUM_THREADS",
            )
        },
        "first_call_s": jit_s,
        "states": len(x),
        "u": u.tolist(),
        "converged": converged(cbf, args.solver_tol, x, x_des).tolist(),
        "more_iterations": args.more_iterations,
        "u_more_iterations": answers_with(
            cbf, args.solver_tol, args.more_iterations, x, x_des
        ).tolist(),
        "timing": {},
        "batched_vs_single_max_abs": {},
    }
    n_pool = min(len(xs), args.pool)
    out["timing"]["1"] = time_single(
        single, xs[:n_pool], ds[:n_pool], args.steps, args.warmup
    )
    for B in args.batches:
        if B == 1 or B > len(x):
            continue
        xb, db = jnp.asarray(x[:B]), jnp.asarray(x_des[:B])
        ub = np.asarray(batched(xb, db))
        out["batched_vs_single_max_abs"][str(B)] = float(np.abs(ub - u[:B]).max())
        out["timing"][str(B)] = time_batch(
            batched, xb, db, args.budget_s, args.repeats, args.warmup
        )
    return out


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("states", help="the .npz of x (N, 14) and x_des (N, 14)")
    parser.add_argument("out", help="the JSON to write")
    parser.add_argument("--batches", type=int, nargs="*", default=[1])
    parser.add_argument("--solver-tol", type=float, default=1e-10)
    parser.add_argument("--steps", type=int, default=1000, help="B = 1 calls timed")
    parser.add_argument("--pool", type=int, default=1000, help="B = 1 states cycled")
    parser.add_argument("--warmup", type=int, default=10)
    parser.add_argument("--repeats", type=int, default=50)
    parser.add_argument("--budget-s", type=float, default=1.0)
    parser.add_argument(
        "--more-iterations",
        type=int,
        default=200,
        help="qpax's iterations of the untimed answers (CBFpy's: 30)",
    )
    args = parser.parse_args(argv)
    if args.steps < 1 or args.pool < 1 or args.repeats < 1:
        parser.error("expected --steps, --pool and --repeats >= 1")
    result = run(args)
    with open(args.out, "w") as fh:
        json.dump(result, fh, indent=1)
    return 0


if __name__ == "__main__":
    sys.exit(main())
