"""Section 6: whole-arm safety in a cell, the many-row QP at work. The Panda's
7 link spheres × 4 sphere obstacles + 14 joint-limit rows (42 rows and the
torque box) with GP-P-HOCBF: the filter step at B = 1 and batched (eager and
exported), and the closed MuJoCo loop at N = 256."""

from __future__ import annotations

import time

import torch

import torchcbf as tc
from torchcbf.apps.benchmark.panda import DISTURBANCE_SCALE, F64, panda_states
from torchcbf.apps.benchmark.sizes import BenchmarkSizes
from torchcbf.apps.benchmark.timing import adaptive, stats
from torchcbf.barriers import CellBarrier
from torchcbf.experiments.reproduce import torch_threads
from torchcbf.robots.manipulator import PointSet
from torchcbf.sim import ComputedTorquePD, MujocoLoop, QuinticReference

__all__ = ["CELL_OBSTACLES", "cell_filter", "section_cell"]

#: Sphere obstacles ``name: (centre, radius)`` near the scenario path, 4 to
#: 13 cm from the link spheres at the section's states (so rows do bind).
CELL_OBSTACLES = {
    "ball": ((0.38, 0.12, 0.45), 0.05),
    "box": ((0.36, -0.10, 0.50), 0.05),
    "lamp": ((0.08, 0.22, 0.72), 0.05),
    "cup": ((0.40, 0.0, 0.35), 0.05),
}
ALPHAS = (5.0, 10.0)
ETA_BAR = 1.0
LINKS = 7  # the collision spheres of link1 … link7
MAX_STEPS_B1 = 100  # B = 1 steps timed at most (the eager many-row step is slow)


def cell_robot() -> tc.robots.Panda:
    """A Panda whose shared pass gives the centres of its 7 link spheres (one
    per link's collision capsule, its radius)."""
    arm = tc.robots.Panda()
    cp = arm.collision_points(per_link=1)
    return arm.set_points(
        PointSet(cp.names[:LINKS], cp.points[:LINKS], cp.radii[:LINKS])
    )


def cell_filter(robot, gp) -> tc.SafetyFilter:
    """GP-P-HOCBF on the cell's 42 rows, in the Panda's torque box."""
    cell = CellBarrier(robot, spheres=CELL_OBSTACLES, joint_limits=True)
    method = tc.GPPHOCBF(
        cell,
        robot,
        gp,
        alphas=ALPHAS,
        eta_bar=ETA_BAR,
        epsilon=tc.ExpEpsilon(eps0=1.0, lam=0.0),
    )
    lim = robot.torque_limits
    return tc.SafetyFilter([method], u_min=-lim, u_max=lim)


def _draw(robot, B: int, gen) -> tuple[torch.Tensor, torch.Tensor]:
    x = panda_states(robot, B, gen)
    rand = torch.rand(B, 7, generator=gen, dtype=F64)
    return x, 0.5 * robot.torque_limits * (2 * rand - 1)


def _single(step, xs, us) -> dict:
    """B = 1 statistics of ``step`` over the pool, one state after another."""
    for i in range(3):
        step(xs[i : i + 1], us[i : i + 1])
    times = []
    for i in range(xs.shape[0]):
        t0 = time.perf_counter()
        step(xs[i : i + 1], us[i : i + 1])
        times.append(time.perf_counter() - t0)
    return stats(times, p99=True)


def _loop_rate(robot, controller, N: int, horizon: float) -> dict:
    loop = MujocoLoop(robot, N, disturbance_scale=DISTURBANCE_SCALE)
    loop.run(controller, 3 * loop.dt, progress=False)  # warm-up
    t0 = time.perf_counter()
    res = loop.run(controller, horizon, progress=False)
    wall = time.perf_counter() - t0
    return {
        "n_steps": res.n_steps,
        "wall_s": wall,
        "env_steps_per_s": N * res.n_steps / wall,
    }


def _exported_rows(filt, xs, us, x_big, u_big, sizes: BenchmarkSizes, log) -> dict:
    """The exported step: the command alone at B = 1 (one thread, as a
    control loop runs it) and the largest batch in chunks."""
    out, seconds = {}, {}
    log("cell: exported step, B = 1 (compiles first: minutes)")
    t0 = time.perf_counter()
    command = filt.export(xs[:1], us[:1], info=False)
    seconds["B1_command"] = time.perf_counter() - t0
    with torch_threads(1):
        out["B1_command_1_thread"] = _single(command, xs, us)
    B, c = x_big.shape[0], sizes.export_chunk
    chunk = c if B > c and B % c == 0 else None
    log(f"cell: exported step, B = {B} (chunk {chunk})")
    t0 = time.perf_counter()
    step = filt.export(x_big, u_big, chunk=chunk, info=False)
    seconds[f"B{B}"] = time.perf_counter() - t0
    out["batched"] = {
        str(B): stats(adaptive(lambda: step(x_big.clone(), u_big), sizes), batch=B)
    }
    with torch_threads(1):  # two threads stall on a loaded 2-core host
        out["batched_1_thread"] = {
            str(B): stats(adaptive(lambda: step(x_big.clone(), u_big), sizes), batch=B)
        }
    out["export_seconds"] = seconds
    return out


def section_cell(sizes: BenchmarkSizes, ctx, gen, log) -> dict:
    """The section; ``ctx`` from the Panda section (its GP)."""
    robot = cell_robot()
    filt = cell_filter(robot, ctx["gp"])
    rows = filt.constraint_modules[0].num_rows
    n_b1 = min(MAX_STEPS_B1, sizes.filter_steps)
    xs, us = _draw(robot, n_b1, gen)
    B = max(sizes.filter_batches)
    x_big, u_big = _draw(robot, B, gen)
    with torch.no_grad():
        _, info = filt(x_big, u_big)  # validates the method; the rows' reach
    section = {
        "config": {
            "rows": rows,
            "obstacles": {k: [list(c), r] for k, (c, r) in CELL_OBSTACLES.items()},
            "links": LINKS,
            "method": "GPPHOCBF alphas (5, 10), ExpEpsilon(1, 0), eta_bar 1.0",
            "states": "those of the Panda section (scenario path ± noise)",
            "u_nom": "U[-0.5, 0.5] × torque limits",
            "B1_states": n_b1,
        },
        "active_rows_mean": float(info.active.sum(-1).double().mean()),
        "feasible_fraction": float(info.feasible.double().mean()),
    }
    log("cell: eager step, B = 1 and batched")
    with torch.no_grad():
        section["eager"] = {
            "B1": _single(filt, xs, us),
            "batched": {
                str(B): stats(
                    adaptive(lambda: filt(x_big.clone(), u_big), sizes), batch=B
                )
            },
        }
        if sizes.exported:
            section["exported"] = _exported_rows(filt, xs, us, x_big, u_big, sizes, log)
        N = max(sizes.sim_envs)
        log(f"cell: closed loop, N = {N} (eager filter)")
        nominal = ComputedTorquePD(
            robot, QuinticReference(), disturbance_model=ctx["gp"]
        )
        section["closed_loop"] = {
            str(N): _loop_rate(
                robot, lambda t, x: filt(x, nominal(t, x))[0], N, sizes.sim_horizon
            )
        }
        if sizes.exported:
            log(f"cell: closed loop, N = {N}, exported controller (minutes)")
            section["closed_loop_exported"] = {
                str(N): _exported_loop_rate(robot, nominal, filt, N, sizes)
            }
    return section


def _exported_loop_rate(robot, nominal, filt, N: int, sizes: BenchmarkSizes) -> dict:
    """The closed loop with ``tc.Controller(nominal.torque, filt)`` exported
    for ``N`` (the command alone): the reference is evaluated at each step and
    handed to the library with the state."""
    reference = nominal.reference
    controller = tc.Controller(nominal.torque, filt)
    x0, _ = _draw(robot, N, torch.Generator().manual_seed(0))
    t0 = torch.zeros(N, dtype=F64)
    t_start = time.perf_counter()
    exported = controller.export(x0, *reference(t0), info=False)
    export_s = time.perf_counter() - t_start
    times = torch.empty(N, dtype=F64)

    def command(t, x):
        times.fill_(t)
        return exported(x.contiguous(), *reference(times))

    return {**_loop_rate(robot, command, N, sizes.sim_horizon), "export_s": export_s}
