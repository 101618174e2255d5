"""Command line: ``torchcbf reproduce | evaluate | sweep | tune | benchmark``.

The sub-commands reach the experiment pipeline, the tuning and the
applications (:mod:`torchcbf.apps`). Printing help, the version or an argument
error imports no torch (seconds by itself): the commands import what they run
inside their functions.
"""

from __future__ import annotations

import argparse
import dataclasses
import math
import os
import re
import sys
import textwrap
from pathlib import Path

from torchcbf import __version__
from torchcbf.errors import ConfigurationError, TorchCBFError
from torchcbf.experiments.evaluation_methods import DEFAULT_METHODS, EVALUATION_METHODS


def _writable_dir(value: str) -> Path:
    from torchcbf._validation import ensure_writable_dir  # imports torch

    try:
        return ensure_writable_dir(value, "--out")
    except ConfigurationError as e:
        raise argparse.ArgumentTypeError(f"output directory: {e}") from e


def _positive_float(value: str) -> float:
    v = float(value)
    if not (v > 0 and math.isfinite(v)):
        raise argparse.ArgumentTypeError(f"expected a finite value > 0, got {value}")
    return v


def _seed(value: str) -> int:
    v = int(value)
    if v < 0:
        raise argparse.ArgumentTypeError(f"expected a seed >= 0, got {value}")
    return v


def _positive_int(value: str) -> int:
    v = int(value)
    if v < 1:
        raise argparse.ArgumentTypeError(f"expected an integer >= 1, got {value}")
    return v


def _method_names(value: str) -> str:
    """Check a comma-separated ``--methods`` list against the evaluation's names."""
    names = [m.strip() for m in value.split(",") if m.strip()]
    if not names:
        raise argparse.ArgumentTypeError("expected at least one method name")
    unknown = [m for m in names if m not in EVALUATION_METHODS]
    if unknown:
        raise argparse.ArgumentTypeError(
            f"unknown method(s) {', '.join(unknown)}; expected names from "
            f"{', '.join(EVALUATION_METHODS)}"
        )
    return ",".join(names)


class _HelpFormatter(argparse.HelpFormatter):
    """argparse's formatter, wrapping lines at spaces only, so that hyphenated
    method names (``gp-p-hocbf-lam0``) print whole and can be copied."""

    def _split_lines(self, text, width):
        return textwrap.wrap(
            re.sub(r"\s+", " ", text).strip(), width, break_on_hyphens=False
        )

    def _fill_text(self, text, width, indent):
        return textwrap.fill(
            re.sub(r"\s+", " ", text).strip(),
            width,
            initial_indent=indent,
            subsequent_indent=indent,
            break_on_hyphens=False,
        )


def _add_out(parser: argparse.ArgumentParser) -> None:
    parser.add_argument(
        "--out",
        type=_writable_dir,
        required=True,
        help="output directory (created if missing)",
    )


def _add_no_progress(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("--no-progress", action="store_true", help="hide progress bars")


def _add_scene(parser: argparse.ArgumentParser) -> None:
    parser.add_argument(
        "--scene",
        choices=("paper", "clutter"),
        default="paper",
        help="paper (default): the paper's one-obstacle Franka scenario; clutter: "
        "the whole Panda arm (7 link spheres) among 6 sphere obstacles and a table, "
        "with the joint limits (63 rows; docs/clutter.md). With clutter, reproduce "
        "writes clutter.json, closest_distance.png and arm_clutter.png; evaluate "
        "randomises the obstacles per episode and writes evaluation.json and "
        "closest_distance_hist.png",
    )


def _add_reproduce(sub) -> None:
    rep = sub.add_parser(
        "reproduce",
        formatter_class=_HelpFormatter,
        help="run the paper's Franka experiment (GP data, GP fit, every method in MuJoCo)",
        description="Collect GP data in MuJoCo, fit the GP, compute eta_bar^2, run every "
        "method of the scenario as one batch of environments with the disturbance on, and "
        "write metrics.json plus fig1_trajectory.png, fig1_h.png, fig2_h_hstar.png and "
        "fig3_u2.png to --out.",
    )
    _add_out(rep)
    _add_scene(rep)
    rep.add_argument(
        "--quick",
        action="store_true",
        help="short run: 7 methods, 3 s horizon, 6 GP collection rollouts",
    )
    rep.add_argument(
        "--seed",
        type=_seed,
        default=0,
        help="seed of the GP data (reference perturbations, noise); default 0",
    )
    rep.add_argument(
        "--torque-scale",
        type=_positive_float,
        default=1.0,
        help="scale the Panda's torque limits (e.g. 0.3 for tighter bounds)",
    )
    rep.add_argument(
        "--horizon",
        type=_positive_float,
        default=None,
        help="simulated seconds per method (default 4, or 3 with --quick)",
    )
    rep.add_argument(
        "--params",
        type=Path,
        default=None,
        help="a tuned.pt of `torchcbf tune`: adds the method gp-p-hocbf-tuned to "
        "the table and figures",
    )
    _add_no_progress(rep)


def _add_evaluate(sub) -> None:
    ev = sub.add_parser(
        "evaluate",
        formatter_class=_HelpFormatter,
        help="Monte-Carlo safety evaluation over randomised episodes",
        description="Split the episodes into GP groups, each with its own "
        "disturbance scale (spread over 0.1-0.3), its own GP data collection at that "
        "scale and its own eta_bar; randomise the obstacle centre and q(0); run each "
        "method over all episodes as one batch; write evaluation.json (safety rate "
        "with a 95% Wilson interval, worst min_h, infeasible-step rate, clearance, "
        "tracking, GP bound checks) and min_h.png. Results are rewritten after each "
        "method, so an interrupted run keeps them.",
    )
    _add_out(ev)
    _add_scene(ev)
    ev.add_argument(
        "--episodes",
        type=_positive_int,
        default=1000,
        help="episodes per method (default 1000; about 50 s per method on one core, "
        "two methods at a time on 2 cores, plus about 25 s of GP fits and, once, "
        "2 min of GP data collection: about 4 min in all from scratch)",
    )
    ev.add_argument(
        "--methods",
        type=_method_names,
        default=None,
        help=f"comma-separated method names, from {', '.join(EVALUATION_METHODS)} "
        f"(default: {','.join(DEFAULT_METHODS)})",
    )
    ev.add_argument(
        "--horizon",
        type=_positive_float,
        default=None,
        help="simulated seconds per episode (default 3, past the obstacle; "
        "2.4 with --scene clutter)",
    )
    _add_evaluate_randomisation(ev)
    _add_evaluate_running(ev)
    _add_ray(ev)


def _add_evaluate_randomisation(ev: argparse.ArgumentParser) -> None:
    """The GP groups and how the episodes' scales relate to them."""
    ev.add_argument(
        "--gp-seeds",
        type=_positive_int,
        default=4,
        help="number of GP groups, each with its own disturbance scale, data "
        "collection and noise draw; episodes are split among them (default 4)",
    )
    ev.add_argument(
        "--scale-mode",
        choices=("per-gp", "independent"),
        default="per-gp",
        help="per-gp (default): every episode runs at its GP's training scale; "
        "independent: the stress test, scales drawn regardless of the GP's",
    )
    ev.add_argument(
        "--collection-variations",
        type=_positive_int,
        default=8,
        help="obstacle / q(0) draws each GP collection explores (default 8)",
    )


def _add_evaluate_running(ev: argparse.ArgumentParser) -> None:
    """How the evaluation runs (stepper, processes), the tuned parameters and the
    seed."""
    ev.add_argument(
        "--stepper",
        choices=("auto", "rollout", "loop"),
        default="auto",
        help="MuJoCo stepping: threaded mujoco.rollout, a loop over MjData, or "
        "auto (rollout for large batches; default)",
    )
    ev.add_argument(
        "--workers",
        type=_positive_int,
        default=None,
        help="processes running the methods side by side (default: one per CPU "
        "core, at most one per method; 1 runs them one after another). The "
        "numbers do not depend on it.",
    )
    ev.add_argument(
        "--params",
        type=Path,
        default=None,
        help="the tuned.pt of `torchcbf tune`, needed by the method gp-p-hocbf-tuned",
    )
    ev.add_argument("--seed", type=_seed, default=0, help="seed of the randomisation")
    _add_no_progress(ev)


def _add_ray(parser: argparse.ArgumentParser) -> None:
    """Where the work runs (``--ray``) and how it is cut into tasks."""
    parser.add_argument(
        "--ray",
        metavar="ADDRESS",
        default=None,
        help="run on a Ray cluster: 'local' starts one on this machine's CPUs, "
        "'auto' or HOST:PORT connects to a running one (`ray start --head`); "
        'needs pip install -e ".[ray]". GP collections, fits and the method '
        "batches become Ray tasks; finished batches are written to --out/batches "
        "as they land (see docs/distributed.md)",
    )
    parser.add_argument(
        "--chunk",
        type=_positive_int,
        default=None,
        help="episodes per batch: each method's episodes run per GP group in "
        "batches of at most this many (one task each with --ray; default: all "
        "episodes of a method in one batch). Results are bit-reproducible for the "
        "same seed and --chunk, locally or on Ray",
    )
    parser.add_argument(
        "--resume",
        action="store_true",
        help="with --ray: reuse the finished batches an interrupted run of the "
        "same settings left in --out/batches",
    )
    parser.add_argument(
        "--ship-code",
        action="store_true",
        help="with --ray: ship this checkout's torchcbf source to the workers "
        "(they still need its dependencies installed)",
    )


def _add_sweep(sub) -> None:
    sw = sub.add_parser(
        "sweep",
        formatter_class=_HelpFormatter,
        help="a grid over filter parameters and scenario settings, each cell an evaluation",
        description="Evaluate every cell of --grid (as `torchcbf evaluate` does, the "
        "GP collection cache in --out shared by the cells) and write sweep.json, "
        "sweep.md (one table: cell x method) and sweep.png, with each cell's "
        "evaluation in --out/cells/cellNN. Grid: 'name=v1,v2;name=v1,v2', names "
        "from the GP-P-HOCBF filter parameters (lam, eps_min, epsilon, "
        "shrink_order), the randomisation (center_std, q0_std, scale_mode) and "
        "the scalar scenario settings (torque_scale, eps0, kp, kd, "
        "obstacle_radius, ...; not disturbance_scale or horizon, which the "
        "evaluation sets itself).",
    )
    _add_out(sw)
    sw.add_argument(
        "--grid", required=True, help="e.g. 'lam=0,50,100;eps_min=0.05,0.1'"
    )
    sw.add_argument(
        "--episodes",
        type=_positive_int,
        default=200,
        help="episodes per cell and method (default 200)",
    )
    sw.add_argument(
        "--methods",
        type=_method_names,
        default=None,
        help="methods of every cell (default gp-p-hocbf-bounded); the grid's filter "
        "parameters apply to the gp-p-hocbf ones",
    )
    sw.add_argument(
        "--horizon", type=_positive_float, default=3.0, help="seconds per episode"
    )
    sw.add_argument(
        "--gp-seeds", type=_positive_int, default=4, help="GP groups (default 4)"
    )
    sw.add_argument(
        "--workers",
        type=_positive_int,
        default=None,
        help="local run: processes per cell (default one per core)",
    )
    sw.add_argument("--seed", type=_seed, default=0, help="seed of every cell")
    _add_ray(sw)
    _add_no_progress(sw)


def _add_tune(sub) -> None:
    tune = sub.add_parser(
        "tune",
        formatter_class=_HelpFormatter,
        help="learn eps(psi) and the class-K gains of GP-P-HOCBF through the filter",
        description="Collect GP data in MuJoCo (one GP per group, as evaluate does, "
        "on seeds seed+g), draw randomised scenarios (obstacle, q(0), disturbance "
        "scale; true, random and worst-case disturbances in the eta_bar ball) and "
        "run Adam on a monotone eps(psi) and log k_1, log k_2 through a "
        "differentiable torch rollout with the filter in the loop. Writes "
        "tuned.pt, checkpoint.pt (after every iteration; an interrupted run keeps "
        "it), tune.json, epsilon.png and loss.png to --out. Evaluate the result "
        "with `torchcbf evaluate --methods ...,gp-p-hocbf-tuned --params "
        "DIR/tuned.pt`.",
    )
    _add_out(tune)
    tune.add_argument(
        "--torque-scale",
        type=_positive_float,
        default=1.0,
        help="scale the Panda's torque limits (e.g. 0.3, where the box bites)",
    )
    tune.add_argument(
        "--quick",
        action="store_true",
        help="a small run (one GP of 100 points, 6 scenarios, 3 steps): about a minute",
    )
    tune.add_argument(
        "--seed",
        type=_seed,
        default=1000,
        help="seed of the GP data (GP g: seed+g) and the scenarios; default 1000, "
        "clear of evaluate's defaults",
    )
    tune.add_argument(
        "--resume", action="store_true", help="continue from --out/checkpoint.pt"
    )
    _add_no_progress(tune)


def _add_benchmark(sub) -> None:
    bench = sub.add_parser(
        "benchmark",
        formatter_class=_HelpFormatter,
        help="time the filter, QP backends, closed loop, GP and the peer problem",
        description="Measure, in one run on this machine: the Panda filter step "
        "(B = 1 latency and batched throughput), exact QP vs qpth, closed-loop MuJoCo "
        "throughput, the GP fast path vs GPyTorch, and the shared 7-DOF peer problem. "
        "Writes JSON and prints a table.",
    )
    bench.add_argument(
        "--out",
        type=Path,
        default=Path("benchmarks/latest.json"),
        help="JSON file to write (default benchmarks/latest.json)",
    )
    bench.add_argument(
        "--quick", action="store_true", help="fewer repetitions and smaller batches"
    )
    bench.add_argument(
        "--no-progress", action="store_true", help="do not print section names"
    )
    bench.add_argument(
        "--only",
        default=None,
        metavar="SECTIONS",
        help="comma-separated sections to run (startup, panda_filter, "
        "qp_backends, closed_loop, realtime, rl, gp, peer_problem, cell); "
        "default: all",
    )


def build_parser() -> argparse.ArgumentParser:
    """The ``torchcbf`` parser: one sub-command per application."""
    parser = argparse.ArgumentParser(
        prog="torchcbf",
        formatter_class=_HelpFormatter,
        description="torchcbf: GP-P-HOCBF safety filters. Reproduce the paper's Franka "
        "experiment, evaluate, benchmark.",
    )
    parser.add_argument(
        "--version", action="version", version=f"torchcbf {__version__}"
    )
    sub = parser.add_subparsers(dest="command", required=True)
    for add in (_add_reproduce, _add_evaluate, _add_sweep, _add_tune, _add_benchmark):
        add(sub)
    return parser


def _clutter_scenario(args):
    from torchcbf.experiments.clutter import ClutterScenario

    scenario = ClutterScenario(seed=args.seed)
    if getattr(args, "torque_scale", 1.0) != 1.0:
        scenario = dataclasses.replace(scenario, torque_scale=args.torque_scale)
    if args.horizon is not None:
        scenario = dataclasses.replace(scenario, horizon=args.horizon)
    return scenario


def _refuse_for_clutter(args, names: dict) -> None:
    """Options of the paper scene only: refused with --scene clutter, by name."""
    given = [flag for flag, (value, default) in names.items() if value != default]
    if given:
        raise ConfigurationError(
            f"{', '.join(given)} apply to --scene paper only, not to --scene clutter"
        )


def _reproduce_clutter(args) -> int:
    from torchcbf.experiments.clutter_reproduce import run_clutter_reproduction

    _refuse_for_clutter(
        args, {"--quick": (args.quick, False), "--params": (args.params, None)}
    )
    result = run_clutter_reproduction(
        _clutter_scenario(args), args.out, progress=not args.no_progress
    )
    print(f"eta_bar^2 = {result['gp']['eta_bar_sq']:.4g}, {result['num_rows']} rows")
    for name, m in result["methods"].items():
        print(
            f"{name}: closest {m['closest_distance']:.4f} m, inside steps "
            f"{m['inside_steps']}, h<0 steps {m['row_violation_steps']}, infeasible "
            f"steps {m['infeasible_steps']}, GP bound violations "
            f"{m['gp_bound_violations']}/{m['gp_states_checked']}"
        )
    print(f"wrote {args.out / 'clutter.json'}, closest_distance.png, arm_clutter.png")
    return 0


def _evaluate_clutter(args) -> int:
    from torchcbf.apps.evaluation.clutter import run_clutter_evaluation
    from torchcbf.experiments.reproduce import torch_threads

    _refuse_for_clutter(
        args,
        {
            "--ray": (args.ray, None),
            "--params": (args.params, None),
            "--resume": (args.resume, False),
            "--ship-code": (args.ship_code, False),
            "--gp-seeds": (args.gp_seeds, 4),
            "--scale-mode": (args.scale_mode, "per-gp"),
            "--collection-variations": (args.collection_variations, 8),
            "--workers": (args.workers, None),
        },
    )
    methods = None if args.methods is None else args.methods.split(",")
    with torch_threads(1):
        result = run_clutter_evaluation(
            args.out,
            _clutter_scenario(args),
            episodes=args.episodes,
            methods=methods,
            chunk=args.chunk or 250,
            seed=args.seed,
            stepper=args.stepper,
            progress=not args.no_progress,
        )
    for name, m in result["methods"].items():
        print(
            f"{name}: {m['episodes']} episodes, link inside in "
            f"{m['episodes_link_inside']} ({m['link_inside_steps']} steps), h<0 in "
            f"{m['episodes_row_violation']}, infeasible in {m['episodes_infeasible']} "
            f"({m['infeasible_steps']} steps), GP bound violations "
            f"{m['gp_bound_violations']}/{m['gp_states_checked']}"
        )
    print(f"wrote {args.out / 'evaluation.json'} and closest_distance_hist.png")
    return 0


def _reproduce(args) -> int:
    if args.scene == "clutter":
        return _reproduce_clutter(args)
    from torchcbf.experiments.config import FrankaScenario
    from torchcbf.experiments.reproduce import run_reproduction

    config = FrankaScenario(seed=args.seed, torque_scale=args.torque_scale)
    if args.quick:
        config = config.quick()
    if args.horizon is not None:
        config = dataclasses.replace(config, horizon=args.horizon)
    if args.params is not None:
        from torchcbf.tuning.params import tuned_spec

        methods = (*config.methods, tuned_spec(args.params))
        config = dataclasses.replace(config, methods=methods)
    result = run_reproduction(config, args.out, progress=not args.no_progress)
    print(f"eta_bar^2 = {result['eta_bar_sq']:.4g}")
    for name, claim in result["claims"].items():
        print(
            f"claim {name}: {'holds' if claim['holds'] else 'DOES NOT HOLD'} - {claim['detail']}"
        )
    print(f"wrote {args.out / 'metrics.json'} and figures")
    return 0


def _check_ray_flags(args) -> None:
    if args.ray is None and (args.resume or args.ship_code):
        raise ConfigurationError("--resume and --ship-code need --ray")


def _evaluate(args) -> int:
    if args.scene == "clutter":
        return _evaluate_clutter(args)
    from torchcbf.apps.evaluation import run_evaluation, summary_table
    from torchcbf.experiments.randomisation import Randomisation
    from torchcbf.experiments.reproduce import torch_threads

    _check_ray_flags(args)
    run, backend = run_evaluation, {}
    if args.ray is not None:  # the Ray code (and ray) only when asked for
        from torchcbf.apps.distributed import run_ray_evaluation

        run = run_ray_evaluation
        backend = dict(address=args.ray, resume=args.resume, ship_code=args.ship_code)
    with torch_threads(1):
        result = run(
            args.out,
            **backend,
            episodes=args.episodes,
            methods=args.methods,
            seed=args.seed,
            horizon=3.0 if args.horizon is None else args.horizon,
            gp_seeds=args.gp_seeds,
            progress=not args.no_progress,
            randomisation=Randomisation(scale_mode=args.scale_mode),
            collection_variations=args.collection_variations,
            stepper=args.stepper,
            workers=args.workers or (os.cpu_count() or 1),
            params=args.params,
            chunk=args.chunk,
        )
    if result["settings"]["scale_mode"] == "independent":
        print("STRESS TEST: episode scales independent of the GPs' training scales")
    print(summary_table(result))
    print(f"wrote {args.out / 'evaluation.json'} and {args.out / 'min_h.png'}")
    return 0


def _sweep(args) -> int:
    from torchcbf.apps.sweep import parse_grid, run_sweep
    from torchcbf.experiments.reproduce import torch_threads

    _check_ray_flags(args)
    grid = parse_grid(args.grid)  # a bad grid fails before anything runs
    with torch_threads(1):
        summary = run_sweep(
            args.out,
            grid,
            methods=args.methods,
            episodes=args.episodes,
            seed=args.seed,
            horizon=args.horizon,
            gp_seeds=args.gp_seeds,
            workers=args.workers or (os.cpu_count() or 1),
            chunk=args.chunk,
            ray=False if args.ray is None else args.ray,
            resume=args.resume,
            ship_code=args.ship_code,
            progress=not args.no_progress,
        )
    print((args.out / "sweep.md").read_text(), end="")
    print(
        f"wrote {args.out / 'sweep.json'}, sweep.md, sweep.png ({len(summary['cells'])} cells)"
    )
    return 0


def _tune(args) -> int:
    from torchcbf.experiments.reproduce import torch_threads
    from torchcbf.tuning.tune import QUICK, TuneSettings, run_tuning

    settings = QUICK if args.quick else TuneSettings()
    settings = dataclasses.replace(settings, torque_scale=args.torque_scale)
    with torch_threads(1):
        result = run_tuning(
            args.out,
            settings,
            seed=args.seed,
            progress=not args.no_progress,
            resume=args.resume,
        )
    t = result["tuned"]
    print(
        f"tuned: k = {t['gains'][0]:.3f}, {t['gains'][1]:.3f}; eps_min = "
        f"{t['eps_min']:.4g}; best iteration {result['best_iteration']}; "
        f"{result['timings']['total_seconds']:.0f} s"
    )
    print(f"wrote {args.out / 'tuned.pt'}, tune.json, epsilon.png and loss.png")
    return 0


def _benchmark(args) -> int:
    from torchcbf.apps.benchmark import format_table, run_benchmark

    try:
        args.out.parent.mkdir(parents=True, exist_ok=True)
    except OSError as e:
        raise ConfigurationError(f"cannot write `--out` {str(args.out)!r}: {e}") from e
    # checked now, not after the run: a benchmark takes minutes
    if args.out.is_dir():
        raise ConfigurationError(
            f"`--out` {str(args.out)!r} is a directory; give a file"
        )
    existed = args.out.exists()
    try:
        with open(args.out, "a"):
            pass
    except OSError as e:
        raise ConfigurationError(f"cannot write `--out` {str(args.out)!r}: {e}") from e
    if not existed:
        args.out.unlink()
    only = None if args.only is None else [n.strip() for n in args.only.split(",")]
    results = run_benchmark(
        args.out, quick=args.quick, progress=not args.no_progress, only=only
    )
    print(format_table(results))
    print(f"wrote {args.out}")
    return 0


def main(argv: list[str] | None = None) -> int:
    parser = build_parser()
    args = parser.parse_args(argv)
    try:
        if args.command == "reproduce":
            return _reproduce(args)
        if args.command == "evaluate":
            return _evaluate(args)
        if args.command == "sweep":
            return _sweep(args)
        if args.command == "tune":
            return _tune(args)
        if args.command == "benchmark":
            return _benchmark(args)
    except TorchCBFError as e:
        print(f"torchcbf: error: {e}", file=sys.stderr)
        return 2
    except KeyboardInterrupt:
        print("torchcbf: interrupted", file=sys.stderr)
        return 130
    return 1


if __name__ == "__main__":
    sys.exit(main())
