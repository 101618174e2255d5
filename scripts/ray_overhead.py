"""Ray on this machine's CPUs against ``--workers N``: the overhead of the Ray
backend on the evaluation, and the task sizes the scaling estimate of
docs/distributed.md is built from.

Both runs read the GP collections from one cache (``--cache-dir``), filled
before either run is timed, so what is compared is the fits and the methods.
The two runs must give equal per-episode numbers; the script checks it.

    python scripts/ray_overhead.py --out /tmp/ray_overhead                # default evaluation
    python scripts/ray_overhead.py --out /tmp/ray_overhead --episodes 200 --horizon 1
    python scripts/ray_overhead.py --out /tmp/r2 --ray-first \
        --append-to benchmarks/ray_overhead.json     # the README's table

Writes ``overhead.json`` (wall times, their ratio, the Ray run's task sizes)
and prints a summary. A benchmark, not a test: the times depend on what else
the machine runs.
"""

from __future__ import annotations

import argparse
import json
import os
import shutil
import sys
import time
from pathlib import Path


def ray_overhead(
    out: Path,
    *,
    episodes: int = 1000,
    horizon: float = 3.0,
    cpus: int = 2,
    chunk: int | None = None,
    cache_dir: Path | None = None,
    progress: bool = False,
    order: tuple[str, str] = ("local", "ray"),
) -> dict:
    """Time ``run_evaluation(workers=cpus)`` and ``run_ray_evaluation`` on a
    local cluster of ``cpus`` CPUs (default methods and GP groups)."""
    from torchcbf.apps.benchmark.realtime import aten_add_us
    from torchcbf.apps.distributed import run_ray_evaluation
    from torchcbf.apps.evaluation import run_evaluation
    from torchcbf.experiments.reproduce import torch_threads

    out.mkdir(parents=True, exist_ok=True)
    cache = cache_dir or out / "cache"
    cache.mkdir(parents=True, exist_ok=True)
    common = dict(episodes=episodes, horizon=horizon, progress=progress, chunk=chunk)

    def run_local():
        with torch_threads(1):  # the CLI's setting
            return run_evaluation(
                out / "local", cache_dir=cache, workers=cpus, **common
            )

    def run_ray():
        return run_ray_evaluation(
            out / "ray", address="local", num_cpus=cpus, cache_dir=cache, **common
        )

    # Untimed: the GP collections into the cache, so that neither timed run
    # collects (a run that collected would carry minutes the other does not).
    _fill_collection_cache(cache, episodes=episodes, horizon=horizon, progress=progress)
    # The host's speed drifts over minutes; which run goes first is recorded
    # so that two runs in either order can be set side by side.
    results, walls, host = {}, {}, {}
    for name in order:
        before = aten_add_us()
        t0 = time.perf_counter()
        results[name] = {"local": run_local, "ray": run_ray}[name]()
        walls[name] = time.perf_counter() - t0
        host[name] = [before, aten_add_us()]
    local, on_ray = results["local"], results["ray"]
    t_local, t_ray = walls["local"], walls["ray"]
    equal = all(
        on_ray["methods"][k]["per_episode"] == m["per_episode"]
        for k, m in local["methods"].items()
    )
    report = {
        "date_utc": time.strftime("%Y-%m-%d %H:%M", time.gmtime()),
        "settings": {
            **common,
            "cpus": cpus,
            "os_cpu_count": os.cpu_count(),
            "order": list(order),
        },
        "gp_transitions_cached": [
            local["timings"]["gp_transitions_cached"],
            on_ray["timings"]["gp_transitions_cached"],
        ],
        "local_workers_wall_s": t_local,
        "ray_wall_s": t_ray,
        "ray_inside_cluster_s": on_ray["timings"]["total_seconds"],
        "ray_cluster_start_and_stop_s": t_ray - on_ray["timings"]["total_seconds"],
        "ratio_wall": t_ray / t_local,
        "ratio_inside_cluster": on_ray["timings"]["total_seconds"] / t_local,
        "gp_seconds": [local["timings"]["gp_seconds"], on_ray["timings"]["gp_seconds"]],
        "method_seconds": {
            k: [m["seconds"], on_ray["methods"][k]["seconds"]]
            for k, m in local["methods"].items()
        },
        "ray_task_sizes": on_ray["timings"]["ray"],
        "per_episode_equal": equal,
        "host_aten_add_us_before_after": host,
        "machine": local["versions_and_machine"],
    }
    (out / "overhead.json").write_text(json.dumps(report, indent=2))
    return report


def _fill_collection_cache(cache: Path, **evaluation) -> None:
    """Collect (and fit, untimed) the evaluation's GP groups, so that their
    collections are in ``cache`` before the timed runs."""
    from torchcbf.apps.evaluation.study import checked_study, study_gps
    from torchcbf.experiments.reproduce import torch_threads
    from torchcbf.robots import Panda

    with torch_threads(1):
        study_gps(checked_study(cache_dir=cache, **evaluation), Panda(), cache)


def append_run(path: Path, report: dict) -> None:
    """Add ``report`` to the ``runs`` of the JSON at ``path`` (made if missing)."""
    data = json.loads(path.read_text()) if path.is_file() else {"runs": []}
    data["runs"].append(report)
    path.write_text(json.dumps(data, indent=2) + "\n")


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--out", type=Path, required=True)
    p.add_argument("--episodes", type=int, default=1000)
    p.add_argument("--horizon", type=float, default=3.0)
    p.add_argument("--cpus", type=int, default=2)
    p.add_argument("--chunk", type=int, default=None)
    p.add_argument(
        "--ray-first", action="store_true", help="run the Ray evaluation first"
    )
    p.add_argument(
        "--append-to",
        type=Path,
        default=None,
        help="also append the report to the `runs` of this JSON (e.g. "
        "benchmarks/ray_overhead.json, which the README renders)",
    )
    p.add_argument(
        "--cache-dir",
        type=Path,
        default=None,
        help="GP collection cache (default OUT/cache); --seed-cache copies one in",
    )
    p.add_argument(
        "--seed-cache",
        type=Path,
        default=None,
        help="copy the gp_transitions_*.pt of this directory into the cache first "
        "(e.g. results/evaluation), so that the untimed fill need not collect",
    )
    args = p.parse_args(argv)
    cache = args.cache_dir or args.out / "cache"
    if args.seed_cache is not None:
        cache.mkdir(parents=True, exist_ok=True)
        for f in args.seed_cache.glob("gp_transitions_*.pt"):
            if not (cache / f.name).exists():
                shutil.copy2(f, cache / f.name)
    r = ray_overhead(
        args.out,
        episodes=args.episodes,
        horizon=args.horizon,
        cpus=args.cpus,
        chunk=args.chunk,
        cache_dir=cache,
        order=("ray", "local") if args.ray_first else ("local", "ray"),
    )
    if args.append_to is not None:
        append_run(args.append_to, r)
    print(
        f"--workers {args.cpus}: {r['local_workers_wall_s']:.1f} s; Ray on "
        f"{args.cpus} CPUs: {r['ray_wall_s']:.1f} s wall "
        f"({r['ray_inside_cluster_s']:.1f} s inside the cluster); ratio "
        f"{r['ratio_wall']:.3f} (inside: {r['ratio_inside_cluster']:.3f}); "
        f"per-episode equal: {r['per_episode_equal']}"
    )
    return 0 if r["per_episode_equal"] else 1


if __name__ == "__main__":
    sys.exit(main())
