"""Section 3: the closed MuJoCo loop (nominal + filter on the whole batch),
eager, with the compiled step or kinematics pass, and with the exported step."""

from __future__ import annotations

import time

import torch

import torchcbf as tc
from torchcbf.apps.benchmark.panda import DISTURBANCE_SCALE, F64, panda_states
from torchcbf.apps.benchmark.sizes import BenchmarkSizes
from torchcbf.sim import ComputedTorquePD, MujocoLoop, QuinticReference

__all__ = ["section_sim"]


def _controller(filt, nominal):
    """``(t, x) -> u``: the filtered nominal."""

    def controller(t, x):
        return filt(x, nominal(t, x))[0]

    return controller


def _measure(sizes: BenchmarkSizes, ctrl, N: int, robot) -> dict:
    """Throughput of ``N`` environments under ``ctrl`` for the horizon."""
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


def _compiled_rows(sizes: BenchmarkSizes, ctx, nominal, log) -> dict:
    """The compiled step, the compiled kinematics pass, and both."""
    panda, gp = ctx["panda"], ctx["gp"]
    out: dict = {"envs_compiled": {}}
    compiled_controller = _controller(ctx["filter_compiled"], nominal)
    for N in sizes.sim_envs[-1:]:  # one more compile per shape: the largest
        log(f"closed loop, compiled step: N = {N}")
        out["envs_compiled"][str(N)] = _measure(sizes, compiled_controller, N, panda)
    # the shared kinematics pass compiled instead (panda.compile()): the
    # nominal, the eager filter and the loop all reuse the compiled pass
    panda_c = tc.robots.Panda().compile()
    _, filt_p = ctx["make_filter"](panda_c)
    nominal_p = ComputedTorquePD(panda_c, QuinticReference(), disturbance_model=gp)
    pass_controller = _controller(filt_p, nominal_p)
    out["envs_compiled_pass"] = {}
    out["envs_compiled_both"] = {}
    for N in sizes.sim_envs[-1:]:
        log(f"closed loop, compiled kinematics pass: N = {N}")
        out["envs_compiled_pass"][str(N)] = _measure(sizes, pass_controller, N, panda_c)
    # both: the compiled step takes the compiled pass as an input
    filt_p.compile(dynamic=False)
    for N in sorted({1, sizes.sim_envs[-1]}):  # N = 1: the real-time factor
        log(f"closed loop, compiled pass and compiled step: N = {N}")
        out["envs_compiled_both"][str(N)] = _measure(sizes, pass_controller, N, panda_c)
    return out


def _exported_rows(sizes: BenchmarkSizes, ctx, log) -> dict:
    """The exported step (it makes its own kinematics pass); the nominal and
    the loop share the Panda's pass, compiled when compiling is on."""
    robot = tc.robots.Panda()
    if sizes.compiled:
        robot.compile()
    _, filt_e = ctx["make_filter"](robot)
    nominal_e = ComputedTorquePD(robot, QuinticReference(), disturbance_model=ctx["gp"])
    rows = {}
    for N in sorted({1, sizes.sim_envs[-1]}):
        log(f"closed loop, exported step: N = {N}")
        x0 = panda_states(robot, N, torch.Generator().manual_seed(N))
        exported = filt_e.export(x0, torch.zeros(N, 7, dtype=F64))
        rows[str(N)] = _measure(sizes, _controller(exported, nominal_e), N, robot)
    return {
        "envs_exported": rows,
        "exported_note": (
            "filter.export() step; nominal and MuJoCo loop share the Panda's "
            + ("compiled " if sizes.compiled else "")
            + "kinematics pass"
        ),
    }


def section_sim(sizes: BenchmarkSizes, ctx, log) -> dict:
    panda, gp = ctx["panda"], ctx["gp"]
    nominal = ComputedTorquePD(panda, QuinticReference(), disturbance_model=gp)
    controller = _controller(ctx["filter"], nominal)
    out = {}
    for N in sizes.sim_envs:
        log(f"closed loop: N = {N}")
        out[str(N)] = _measure(sizes, controller, N, panda)
    section = {
        "horizon_s": sizes.sim_horizon,
        "controller": "ComputedTorquePD(QuinticReference(), GP mean) -> SafetyFilter "
        "on the whole batch; MuJoCo dt = 1 ms, disturbance 0.2 (C q' + G)",
        "envs": out,
    }
    if ctx.get("filter_compiled") is not None:
        section.update(_compiled_rows(sizes, ctx, nominal, log))
    if sizes.exported:
        section.update(_exported_rows(sizes, ctx, log))
    return section
