"""Stable-Baselines3 PPO on the Panda-obstacle task, with and without the filter.

Two runs of the same length, seed and hyperparameters on
:class:`~torchcbf.envs.PandaObstacleVectorEnv` (residual actions on the
computed-torque nominal, 10 ms control periods of 1 ms MuJoCo steps, the
obstacle and ``q(0)`` randomised at every reset): one with the policy's
command passed through :class:`~torchcbf.envs.SafetyFilterWrapper` (the
scenario's GP-P-HOCBF, bounded ε), one without. Every episode that ended in a
collision during training is counted. Writes ``OUT/safe_rl.json`` (settings,
per run: steps, episodes, collisions, wall time, the return curve) and
``OUT/returns.png``.

Usage: python scripts/train_ppo.py [--out results/safe_rl] [--timesteps N] [--smoke]
(``TORCHCBF_SMOKE_TEST=1`` = ``--smoke``: a few thousand steps, the sampled GP).
"""

from __future__ import annotations

import argparse
import json
import os
import platform
import time
from pathlib import Path

import matplotlib

matplotlib.use("Agg")
import matplotlib.pyplot as plt  # noqa: E402
import torch  # noqa: E402

from torchcbf.envs import SCENARIO_METHOD, sampled_gp, scenario_gp  # noqa: E402
from torchcbf.envs.sb3 import TRAIN_ENV, plot_returns, train_ppo  # noqa: E402

FULL = dict(timesteps=40_960, n_envs=64, n_steps=64, batch_size=512, n_epochs=5)
SMOKE = dict(timesteps=2_048, n_envs=8, n_steps=128, batch_size=256, n_epochs=2)


def main(argv=None) -> dict:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--out", default="results/safe_rl")
    parser.add_argument("--timesteps", type=int, default=None)
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--smoke", action="store_true")
    parser.add_argument("--no-progress", action="store_true")
    args = parser.parse_args(argv)
    smoke = args.smoke or os.environ.get("TORCHCBF_SMOKE_TEST") == "1"
    settings = dict(SMOKE if smoke else FULL)
    if args.timesteps is not None:
        settings["timesteps"] = args.timesteps
    out = Path(args.out)
    out.mkdir(parents=True, exist_ok=True)
    torch.set_num_threads(1)  # small batched ops: threads only contend
    t0 = time.perf_counter()
    if smoke:
        gp, gp_source = sampled_gp(), "sampled_gp() (smoke: no collection)"
    else:
        gp = scenario_gp(cache_dir=out / "cache", progress=not args.no_progress)
        gp_source = "scenario_gp(rounds=1): the nominal on 12 perturbed references"
    gp_seconds = time.perf_counter() - t0
    runs = {}
    for filtered in (True, False):
        name = "with_filter" if filtered else "without_filter"
        runs[name] = train_ppo(
            filtered, gp, **settings, seed=args.seed, progress=not args.no_progress
        )
    result = {
        "smoke": smoke,
        "settings": {**settings, **TRAIN_ENV, "seed": args.seed, "policy": "MlpPolicy"},
        "filter": SCENARIO_METHOD,
        "gp": {"source": gp_source, "eta_bar": gp.eta_bar, "scale": gp.scale},
        "gp_seconds": gp_seconds,
        "runs": runs,
        "machine": {
            "platform": platform.platform(),
            "cpus": os.cpu_count(),
            "load_average_at_end": list(os.getloadavg()),
            "torch": torch.__version__,
            "torch_threads": torch.get_num_threads(),
        },
    }
    (out / "safe_rl.json").write_text(json.dumps(result, indent=1))
    plt.close(plot_returns(runs, out / "returns.png"))
    for name, run in runs.items():
        print(
            f"{name}: {run['env_steps']} steps, {run['episodes']} episodes, "
            f"{run['collisions']} collisions, {run['wall_seconds']:.0f} s"
        )
    return result


if __name__ == "__main__":
    main()
