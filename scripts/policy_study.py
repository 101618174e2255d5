"""The policy trained through the filter (BarrierNet-style), at full length.

The notebook's Part 3 (``notebooks/learning_through_the_filter.ipynb``) at its
full settings, written as ``OUT/policy.json`` (settings, losses, the MuJoCo
evaluation of the policy and of the computed-torque nominal through the same
filter, wall times) and ``OUT/policy_loss.png``. The README's numbers are read
from the JSON by ``scripts/readme_tables.py``.

Usage: python scripts/policy_study.py [--out results/policy] [--smoke]
"""

from __future__ import annotations

import argparse
import json
import time
from pathlib import Path

import matplotlib

matplotlib.use("Agg")
import matplotlib.pyplot as plt  # noqa: E402

from torchcbf.experiments.config import FrankaScenario  # noqa: E402
from torchcbf.experiments.randomisation import Randomisation  # noqa: E402
from torchcbf.experiments.reproduce import machine_info  # noqa: E402
from torchcbf.robots import Panda  # noqa: E402
from torchcbf.tuning import (  # noqa: E402
    NominalMLP,
    TunedParameters,
    draw_scenarios,
    evaluate_in_mujoco,
    fit_policy,
    scenario_gps,
)

FULL = dict(scenarios=12, iterations=300, dagger=3, sim_dt=0.001, episodes=8)
SMOKE = dict(scenarios=3, iterations=60, dagger=0, sim_dt=0.005, episodes=2)
# seeds: the GP collection, the training scenarios and the evaluation episodes
# are drawn from disjoint seeds, so the evaluation is on scenarios not trained on
SEEDS = dict(gp=1000, train=2000, evaluate=3000, mlp=0)


def run(settings: dict, out: Path) -> dict:
    """Train, evaluate, write ``policy.json`` and the loss figure."""
    t0 = time.perf_counter()
    panda = Panda(validate_inputs=False)
    franka = FrankaScenario(gp_points=400 if settings["sim_dt"] <= 0.001 else 100)
    rand = Randomisation()
    gps = scenario_gps(
        panda, franka, [0.2], seed=SEEDS["gp"], envs=2, dt=settings["sim_dt"]
    )
    expert = TunedParameters("bounded-exp")  # the hand-set GP-P-HOCBF, frozen
    train = draw_scenarios(
        settings["scenarios"], franka, rand, gps, seed=SEEDS["train"],
        mode_fractions=(1, 0, 0),
    )  # fmt: skip
    mlp = NominalMLP(panda.torque_limits, hidden=(64, 64), seed=SEEDS["mlp"])
    t1 = time.perf_counter()
    losses, data = fit_policy(
        mlp, expert, panda, franka, train, gps, dt=0.03, steps=100,
        iterations=settings["iterations"], dagger_rounds=settings["dagger"],
    )  # fmt: skip
    t2 = time.perf_counter()
    episodes = draw_scenarios(
        settings["episodes"], franka, rand, gps, seed=SEEDS["evaluate"]
    )
    ev = evaluate_in_mujoco(
        mlp, expert, panda, franka, episodes, gps, horizon=3.0, dt=settings["sim_dt"]
    )
    t3 = time.perf_counter()
    result = {
        "settings": settings,
        "seeds": SEEDS,
        "labelled_states": len(data),
        "eta_bar": float(gps[0][1]),
        "losses": [float(v) for v in losses],
        "evaluation": ev,
        "versions_and_machine": machine_info(),
        "timings": {
            "gp_seconds": t1 - t0,
            "training_seconds": t2 - t1,
            "evaluation_seconds": t3 - t2,
            "total_seconds": t3 - t0,
        },
    }
    out.mkdir(parents=True, exist_ok=True)
    (out / "policy.json").write_text(json.dumps(result, indent=2, default=float))
    _loss_figure(losses, settings, out / "policy_loss.png")
    return result


def _loss_figure(losses, settings, path: Path) -> None:
    fig, ax = plt.subplots(figsize=(6, 3))
    ax.semilogy(losses)
    for k in range(1, settings["dagger"] + 1):
        ax.axvline(k * settings["iterations"], color="grey", ls=":")
    ax.set_xlabel("Adam step (dotted: DAgger data added)")
    ax.set_ylabel("imitation loss")
    fig.tight_layout()
    fig.savefig(path, dpi=120)
    plt.close(fig)


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--out", type=Path, default=Path("results/policy"))
    parser.add_argument(
        "--smoke", action="store_true", help="the notebook's smoke settings"
    )
    args = parser.parse_args()
    result = run(SMOKE if args.smoke else FULL, args.out)
    for name in ("policy", "nominal"):
        m = result["evaluation"][name]
        print(f"{name}: {m}")
    print(f"total {result['timings']['total_seconds']:.0f} s -> {args.out}")


if __name__ == "__main__":
    main()
