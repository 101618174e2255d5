"""Section: the whole Panda controller in one compiled call, in a real-time loop.

The controller is ``tc.Controller(ComputedTorquePD.torque, filter)``: the
computed-torque nominal toward the quintic reference with the GP mean, then the
section's GP-P-HOCBF filter, exported as one AOTInductor library per batch size
(``Controller.export(..., info=False)``, the command-only call). At ``N = 1``
:class:`~torchcbf.sim.RealTimeLoop` runs it at MuJoCo's 1 kHz: the real-time
factor (simulated over wall time, MuJoCo included) and the controller's
latency. At ``N = 256`` the batched loop's rate is set against MuJoCo stepping
alone in the same run: the same loop replaying the logged commands (the same
trajectory, with the controller's call replaced by handing back a tensor).
The two alternate for :data:`ROUNDS` rounds, and the rows are the round with
the median share. Both run at torch's default threads and at one thread
(``1_thread``).

The host's speed is recorded next to the numbers (the µs of a 3-element
float64 ``aten::add``, before and after). ``--quick`` runs the eager controller
instead (no export). An export takes minutes; with the environment variable
``TORCHCBF_EXPORT_CACHE`` naming a directory the section keeps its packages
there and loads them on a later run (:meth:`ExportedController.load
<torchcbf.fastpath.ExportedController.load>` refuses a package of another
controller or torch version); the JSON says which.
"""

from __future__ import annotations

import os
import statistics
import tempfile
import time
from pathlib import Path

import numpy as np
import torch

import torchcbf as tc
from torchcbf.apps.benchmark.panda import DISTURBANCE_SCALE, F64
from torchcbf.apps.benchmark.sizes import BenchmarkSizes
from torchcbf.apps.benchmark.timing import timed
from torchcbf.experiments.reproduce import torch_threads
from torchcbf.fastpath import ExportedController
from torchcbf.fastpath.batching import cache_bytes
from torchcbf.sim import ComputedTorquePD, QuinticReference, RealTimeLoop
from torchcbf.sim.trajectory import PANDA_Q0

__all__ = ["CACHE_ENV", "aten_add_us", "section_realtime"]

CACHE_ENV = "TORCHCBF_EXPORT_CACHE"


def aten_add_us(n: int = 20000) -> float:
    """Median µs of ``a + a`` on a 3-element float64 tensor: the host's speed
    for small tensor calls (~1 µs on an unloaded modern core)."""
    a = torch.ones(3, dtype=F64)
    return 1e6 * statistics.median(timed(lambda: a + a, n, 1000))


def _reference(n_steps: int, dt: float, n_envs: int) -> list[torch.Tensor]:
    """The quintic reference ``(q_d, q'_d, q''_d)`` per step, each `(T, N, 7)`
    (a broadcast view over the environments)."""
    t = torch.arange(n_steps, dtype=F64) * dt
    return [r[:, None, :].expand(n_steps, n_envs, 7) for r in QuinticReference()(t)]


def _controller(ctx) -> tc.Controller:
    panda = ctx["panda"]
    _, filt = ctx["make_filter"](panda)
    nominal = ComputedTorquePD(panda, QuinticReference(), disturbance_model=ctx["gp"])
    return tc.Controller(nominal.torque, filt)


def _exported(
    controller, example: list[torch.Tensor], cache: Path, log, dynamic=False
) -> tuple:
    """``(ExportedController, how)``: loaded from ``cache`` when a package of
    this controller and these shapes is there, else exported into it
    (``dynamic``: one library for every batch)."""
    n = example[0].shape[0]
    name = "dynamic" if dynamic else f"N{n}"
    path = cache / f"panda_ctrl_{name}.pt2"
    shapes = tuple((None, *a.shape[1:]) if dynamic else tuple(a.shape) for a in example)
    if path.is_file():
        try:
            loaded = ExportedController.load(path, controller)
        except tc.errors.ConfigurationError as e:
            log(f"realtime: not reusing the package {name}: {e}")
        else:
            if loaded.shapes == shapes and not loaded.info:
                return loaded, {"package": "loaded", "buffers": loaded.buffers}
    log(f"realtime: exporting the Panda controller ({name}; minutes)")
    t0 = time.perf_counter()
    exported = controller.export(
        *example, info=False, package_path=path, dynamic_batch=dynamic
    )
    seconds = time.perf_counter() - t0
    return exported, {
        "package": "exported",
        "export_s": seconds,
        "buffers": exported.buffers,
    }


def _replay(commands: np.ndarray):
    """A controller handing back the logged commands, one per step: MuJoCo
    stepping alone on the same trajectory."""
    tensors = [torch.from_numpy(u) for u in commands]
    it = iter(tensors)
    return lambda x, *inputs: next(it)


#: Rounds of the closed loop and MuJoCo alone, one after the other: this
#: shared host's speed drifts within seconds (MuJoCo alone at N = 256 measured
#: 2.2 to 5.2 ms per step in six runs of one evening), so the share is the
#: median of each round's own pair, not one pair of runs.
ROUNDS = 5


def _loop_rows(ctrl, n_envs: int, n_steps: int, q0, ctx) -> tuple[dict, dict]:
    """The closed loop and MuJoCo alone (the replay), ``N`` environments, in
    :data:`ROUNDS` alternating rounds: the rows of the round whose share is
    the median, with every round's share."""
    loop = RealTimeLoop(ctx["panda"], n_envs, disturbance_scale=DISTURBANCE_SCALE)
    ref = _reference(n_steps, loop.dt, n_envs)
    warm = min(20, n_steps)
    loop.run(ctrl, warm, inputs=ref, q0=q0)
    rounds = []
    for _ in range(ROUNDS):
        closed = loop.run(ctrl, n_steps, inputs=ref, q0=q0)
        alone = loop.run(_replay(closed.u), n_steps, inputs=ref, q0=q0)
        # the closed loop's rate over MuJoCo alone's, on the same steps
        rounds.append((alone.wall_s / closed.wall_s, closed, alone))
    shares = [share for share, _, _ in rounds]
    share, closed, alone = sorted(rounds, key=lambda r: r[0])[len(rounds) // 2]
    row = closed.summary()
    row["env_steps_per_s"] = n_envs * n_steps / closed.wall_s
    mujoco = alone.summary()
    mujoco["env_steps_per_s"] = n_envs * n_steps / alone.wall_s
    mujoco["same_trajectory"] = all(
        bool(np.array_equal(a.states, c.states)) for _, c, a in rounds
    )
    row["rate_over_mujoco_alone"] = share
    row["rate_over_mujoco_alone_rounds"] = shares
    return {"closed_loop": row, "mujoco_alone": mujoco}, {"log": closed, "ref": ref}


def _versus_eager(controller, run: dict, n_states: int) -> float:
    """max |u - u_eager| over ``n_states`` steps of a closed loop's log."""
    log, ref = run["log"], run["ref"]
    steps = np.linspace(0, log.n_steps - 1, min(n_states, log.n_steps)).astype(int)
    worst = 0.0
    with torch.no_grad():
        for k in steps.tolist():
            x = torch.from_numpy(log.states[k])
            u, _ = controller(x, *(r[k].contiguous() for r in ref))
            worst = max(worst, float(np.abs(log.u[k] - u.numpy()).max()))
    return worst


def _lean_call(exported, example: list[torch.Tensor], n: int) -> dict:
    """The exported call against its library's own run on the same inputs:
    what the Python around the library costs."""
    runner = torch._inductor.aoti_load_package(exported.package_path)
    call = statistics.median(timed(lambda: exported(*example), n, 50))
    lib = statistics.median(timed(lambda: runner.loader.run(example), n, 50))
    return {
        "call_median_us": 1e6 * call,
        "library_median_us": 1e6 * lib,
        "python_overhead_us": 1e6 * (call - lib),
        "n": n,
    }


def _states_and_reference(q0: torch.Tensor) -> list[torch.Tensor]:
    """``(x, q_d, q'_d, q''_d)`` at the joint positions ``q0`` `(N, 7)`, at rest,
    with the reference's first step."""
    n = q0.shape[0]
    x = torch.cat([q0, torch.zeros(n, 7, dtype=F64)], -1)
    return [x, *(r[0].contiguous() for r in _reference(1, 1e-3, n))]


DYNAMIC_BATCHES = (1, 256, 4096)
DYNAMIC_CHUNKS = (64, 128, 256, 512, 1024, 4096)


def _median_ms(call, args: list, reps: int) -> float:
    return 1e3 * statistics.median(timed(lambda: call(*args), reps, 3))


def _dynamic_rows(controller, cache: Path, log, static: dict, q0, n_calls: int):
    """One library for every batch (``dynamic_batch=True``) at one thread:
    its call at each of :data:`DYNAMIC_BATCHES` (chunks from the cache)
    against the static library of that batch from the same run, where there
    is one; the chunk sweep at the largest batch; its answers against the
    eager controller there."""
    example = _states_and_reference(q0[:2])
    dyn, how = _exported(controller, example, cache, log, dynamic=True)
    rows: dict = {**how, "chunk_from_cache": dyn.chunk}
    size, source = cache_bytes()
    rows["cache"] = {"l2_bytes": size, "source": source}
    rows["largest_intermediate_bytes_per_element"] = int(
        torch._inductor.aoti_load_package(dyn.package_path)
        .get_metadata()
        .get("torchcbf_bytes_per_element", "0")
    )
    with torch_threads(1):
        for n in DYNAMIC_BATCHES:
            args = _states_and_reference(q0[:n])
            reps = n_calls if n == 1 else max(5, n_calls // n)
            row = {"dynamic_ms": _median_ms(dyn, args, reps)}
            if n in static:
                row["static_ms"] = _median_ms(static[n], args, reps)
            row["dynamic_states_per_s"] = n / (row["dynamic_ms"] / 1e3)
            rows[f"B{n}"] = row
        args = _states_and_reference(q0)
        sweep = {}
        for c in DYNAMIC_CHUNKS:
            dyn.chunk = c
            t = statistics.median(timed(lambda: dyn(*args), 5, 1))
            sweep[str(c)] = args[0].shape[0] / t
        dyn.chunk = rows["chunk_from_cache"]
        rows[f"chunk_sweep_B{args[0].shape[0]}_states_per_s"] = sweep
    with torch.no_grad():
        u_ref, _ = controller(*args)
    rows["max_abs_diff_vs_eager"] = float((dyn(*args) - u_ref).abs().max())
    return rows


def _n1_rows(sizes, ctrl, controller, ctx, example, n_steps: int) -> dict:
    """N = 1: the real-time loop at the default threads and at one thread."""
    q0 = torch.tensor(PANDA_Q0, dtype=F64)
    out, run = _loop_rows(ctrl, 1, n_steps, q0, ctx)
    with torch_threads(1):
        out["1_thread"], _ = _loop_rows(ctrl, 1, n_steps, q0, ctx)
    out["max_abs_diff_vs_eager"] = _versus_eager(controller, run, 20)
    if sizes.exported:
        out["lean_call"] = _lean_call(ctrl, example, max(200, sizes.filter_steps))
    return out


def section_realtime(sizes: BenchmarkSizes, ctx, log) -> dict:
    """The section (``ctx``: the Panda problem of the Panda section)."""
    host_before = aten_add_us()
    controller = _controller(ctx)
    n_steps = max(1, round(sizes.realtime_horizon / 1e-3))
    n_batch = max(sizes.sim_envs)
    gen = torch.Generator().manual_seed(sizes.seed)
    panda = ctx["panda"]
    n_states = max(n_batch, max(DYNAMIC_BATCHES))  # the first n_batch as before
    q0 = torch.tensor(PANDA_Q0, dtype=F64) + 0.02 * torch.randn(
        n_states, 7, generator=gen, dtype=F64
    )
    q0 = torch.maximum(torch.minimum(q0, panda.q_max), panda.q_min)
    section: dict = {
        "controller": "tc.Controller(ComputedTorquePD(QuinticReference(), GP "
        "mean).torque, GP-P-HOCBF filter of the Panda section); MuJoCo dt = 1 ms, "
        f"disturbance {DISTURBANCE_SCALE} (C q' + G)",
        "n_steps": n_steps,
        "mujoco_alone": "RealTimeLoop replaying the closed loop's commands (same "
        "trajectory, the controller call replaced by handing back a tensor)",
    }
    static: dict = {}  # the static library of each batch size
    with tempfile.TemporaryDirectory() as tmp:
        cache = Path(os.environ.get(CACHE_ENV) or tmp)
        cache.mkdir(parents=True, exist_ok=True)
        for n in (1, n_batch):
            x0 = torch.cat([q0[:n], torch.zeros(n, 7, dtype=F64)], -1)
            example = [x0, *(r[0].contiguous() for r in _reference(1, 1e-3, n))]
            if sizes.exported:
                ctrl, how = _exported(controller, example, cache, log)
            else:
                ctrl, how = (lambda x, *i: controller(x, *i)[0]), {"package": None}
            log(f"realtime: closed loop N = {n}")
            if n == 1:
                rows = _n1_rows(sizes, ctrl, controller, ctx, example, n_steps)
            else:
                steps = max(1, round(sizes.sim_horizon / 1e-3))
                rows, run = _loop_rows(ctrl, n, steps, q0[:n], ctx)
                with torch_threads(1):  # measured far faster on a loaded 2-core host
                    rows["1_thread"], _ = _loop_rows(ctrl, n, steps, q0[:n], ctx)
                rows["max_abs_diff_vs_eager"] = _versus_eager(controller, run, 2)
            path = "exported" if sizes.exported else "eager"
            section[f"N{n}"] = {"path": path, **how, **rows}
            static[n] = ctrl
        if sizes.exported:
            log("realtime: one library for every batch (dynamic_batch=True)")
            section["dynamic_batch"] = _dynamic_rows(
                controller, cache, log, static, q0, sizes.filter_steps
            )
    section["host_aten_add_us"] = {"before": host_before, "after": aten_add_us()}
    return section
