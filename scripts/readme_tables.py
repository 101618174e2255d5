"""Render every results table of the README from the committed JSON files.

Each table sits between two marker comments in ``README.md``::

    <!-- begin: NAME -->
    ...generated text...
    <!-- end: NAME -->

and is rendered from one committed file:

- ``reproduction``: ``results/metrics.json`` (``torchcbf reproduce``); the claim
  lines are the current :func:`torchcbf.experiments.reproduce.evaluate_claims`
  applied to the committed metrics, and must agree with the committed verdicts;
- ``evaluation``: ``results/evaluation/evaluation.json`` (``torchcbf evaluate``);
- ``perf-panda``, ``perf-qp``, ``perf-closed-loop``, ``perf-gp``, ``perf-peer``,
  ``perf-targets``: ``benchmarks/latest.json`` (``torchcbf benchmark``);
- ``clutter``: ``results/clutter/evaluation.json`` and
  ``results/clutter/bounded/evaluation.json`` (``torchcbf evaluate --scene
  clutter``);
- ``perf-realtime``: ``benchmarks/realtime.json`` (``torchcbf benchmark
  --only realtime --out benchmarks/realtime.json``); ``perf-cell``:
  ``benchmarks/cell.json`` (``torchcbf benchmark --only cell``);
- ``export-options``: ``benchmarks/export_options_ab.json`` (``python
  scripts/export_options_ab.py``);
- ``ray-overhead``: ``benchmarks/ray_overhead.json`` (``python
  scripts/ray_overhead.py ... --append-to benchmarks/ray_overhead.json``);
- ``perf-peer-side-by-side`` (and the peer's target): ``benchmarks/peer.json``
  (``python scripts/peer/side_by_side.py``, CBFpy in its own venv).

Usage::

    python scripts/readme_tables.py            # rewrite the tables in README.md
    python scripts/readme_tables.py --check    # exit 1 (with a diff) if README.md differs
"""

from __future__ import annotations

import argparse
import difflib
import json
import re
import sys
from pathlib import Path

ROOT = Path(__file__).resolve().parent.parent
METRICS = Path("results/metrics.json")
EVALUATION = Path("results/evaluation/evaluation.json")
BENCHMARK = Path("benchmarks/latest.json")
TUNING = Path("results/tuning/tune.json")
TUNING_EVALUATION = Path("results/tuning/evaluation/evaluation.json")
TORQUE_STUDY = Path("results/torque0.3/metrics.json")
POLICY = Path("results/policy/policy.json")
PEER = Path("benchmarks/peer.json")
REALTIME = Path("benchmarks/realtime.json")
REALTIME_REPEAT = Path("benchmarks/realtime_repeat.json")
RL = Path("benchmarks/rl.json")
CELL = Path("benchmarks/cell.json")
CELL_REPEAT = Path("benchmarks/cell_repeat.json")
CLUTTER = Path("results/clutter/evaluation.json")
CLUTTER_BOUNDED = Path("results/clutter/bounded/evaluation.json")
SAFE_RL = Path("results/safe_rl/safe_rl.json")
RAY_OVERHEAD = Path("benchmarks/ray_overhead.json")
EXPORT_OPTIONS = Path("benchmarks/export_options_ab.json")
SMALL_PRODUCTS = Path("benchmarks/small_products_ab.json")
# every committed JSON a README table is rendered from
SOURCES = (
    METRICS,
    EVALUATION,
    BENCHMARK,
    TUNING,
    TUNING_EVALUATION,
    TORQUE_STUDY,
    POLICY,
    SAFE_RL,
    PEER,
    REALTIME,
    REALTIME_REPEAT,
    RL,
    CELL,
    CELL_REPEAT,
    CLUTTER,
    CLUTTER_BOUNDED,
    RAY_OVERHEAD,
    EXPORT_OPTIONS,
    SMALL_PRODUCTS,
)

_BLOCK = re.compile(
    r"(<!-- begin: (?P<name>[a-z0-9-]+) -->\n)(?P<body>.*?)(<!-- end: (?P=name) -->)",
    re.S,
)


# ---------------------------------------------------------------- formatting


def _fmt(v, spec: str) -> str:
    return "—" if v is None else format(v, spec)


def _rate(v) -> str:
    """States (or env-steps) per second: 468, 6.3k, 315.7k, 1.47M."""
    if v is None:
        return "—"
    if v >= 1e6:
        return f"{v / 1e6:.2f}M"
    if v >= 1e3:
        return f"{v / 1e3:.1f}k"
    return f"{v:.0f}"


def _ms(v) -> str:
    """Milliseconds: two significant figures below 1 ms, three up to 100 ms."""
    if v is None:
        return "—"
    if v >= 100:
        return f"{v:.0f}"
    return f"{v:.3g}" if v >= 1 else f"{v:.2g}"


def _sci(v) -> str:
    """``-4.00e-4`` style (no leading zero in the exponent)."""
    if v is None:
        return "—"
    mant, exp = f"{v:.2e}".split("e")
    return f"{mant}e{int(exp)}"


def _frac(v) -> str:
    """A fraction: ``0``, ``0.0436``, or ``4e-5`` for very small ones."""
    if v is None:
        return "—"
    if v == 0 or v >= 1e-3:
        return f"{v:.3g}"
    mant, exp = f"{v:.1e}".split("e")
    return f"{float(mant):g}e{int(exp)}"


def _get(d, *path):
    for key in path:
        if not isinstance(d, dict) or key not in d:
            return None
        d = d[key]
    return d


def _label(label: str) -> str:
    """Method label as the README shows it: shrink order 0 is marked a heuristic
    (no proof covers it; see docs/method.md)."""
    return f"{label} (heuristic)" if " s=0 " in f" {label} " else label


# -------------------------------------------------------------- reproduction


def render_reproduction(path: Path) -> str:
    """The reproduction's η̄ line, per-method table and claim lines."""
    from torchcbf.experiments.reproduce import evaluate_claims

    r = json.loads(path.read_text())
    lines = _reproduction_table(r)
    claims = evaluate_claims(r["methods"], r["gp_bound_check"])
    stored = r.get("claims", {})
    for name, c in claims.items():
        if name in stored and bool(stored[name]["holds"]) != bool(c["holds"]):
            raise SystemExit(
                f"claim {name}: the committed metrics.json says holds="
                f"{stored[name]['holds']}, the current evaluate_claims says "
                f"{c['holds']}; rerun `torchcbf reproduce`"
            )
        verdict = "holds" if c["holds"] else "does NOT hold"
        lines.append(f"- **{name}**: {verdict}. {c['detail']}")
    return "\n".join(lines)


def render_torque_study(path: Path) -> str:
    """The reproduction at a scaled torque box: η̄ line and per-method table."""
    r = json.loads(path.read_text())
    scale = r["config"]["torque_scale"]
    return "\n".join([f"Torque limits × {scale:g}.", ""] + _reproduction_table(r))


def _reproduction_table(r: dict) -> list[str]:
    lines = [
        f"η̄² = {r['eta_bar_sq']:.4g} (η̄ = {r['eta_bar']:.4g}); GP bound violations "
        f"along all runs: {r['bound_violation_fraction']:.3g}",
        "",
        "| method | min h (m²) | min dist. (m) | viol. steps | infeas. steps "
        "| max τ/τ_max (box) | max τ/τ_max (no box) | tracking RMSE (rad) "
        "| η̄ exceeded | out of GP region | filter ms/step |",
        "|---|---|---|---|---|---|---|---|---|---|---|",
    ]
    for label, m in r["methods"].items():
        lines.append(
            f"| {_label(label)} | {m['min_h']:.2e} | {m['min_distance']:.4f} "
            f"| {m['violation_steps']} | {m['infeasible_steps']} "
            f"| {m['max_torque_ratio']:.2f} | {_fmt(m['max_torque_ratio_unboxed'], '.2f')} "
            f"| {m['tracking_rmse']:.3f} | {m['gp_error_above_eta_bar_fraction']:.2f} "
            f"| {m['outside_gp_region_fraction']:.2f} | {m['filter_ms_per_step']:.2f} |"
        )
    lines.append("")
    return lines


# ---------------------------------------------------------------- evaluation


def _eval_label(spec: dict) -> str:
    if spec.get("params"):
        return "**gp-p-hocbf tuned** (ε(ψ) and gains learned)"
    if spec["kind"] != "gp-p-hocbf":
        return spec["kind"]
    lam = f"λ = {spec['lam']:g}"
    if spec.get("epsilon") == "bounded-exp":
        return f"gp-p-hocbf bounded ε (ε_min = {spec['eps_min']:g}), {lam}"
    if spec.get("shrink_order") == 0:
        return f"gp-p-hocbf s = 0 (heuristic), {lam}"
    return f"gp-p-hocbf {lam}"


def render_evaluation(path: Path) -> str:
    """The Monte-Carlo table, η̄ per GP group and the number of checked states."""
    r = json.loads(path.read_text())
    lines = [
        "| method | episodes | safety rate | 95 % Wilson CI | worst min h (m²) "
        "| infeasible-step rate | mean clearance (m) | mean tracking RMSE (rad) "
        "| ‖μ−δ‖ > η(x) (states) "
        "| ‖μ−δ‖ > η̄ (states) | outside region (states) | unsafe episodes |",
        "|---|---|---|---|---|---|---|---|---|---|---|---|",
    ]
    for m in r["methods"].values():
        lo, hi = m["safety_rate_ci95"]
        lines.append(
            f"| {_eval_label(m['spec'])} | {m['episodes']} | {m['safety_rate']:.3f} "
            f"| [{lo:.3f}, {hi:.3f}] | {_sci(m['worst_min_h'])} "
            f"| {_frac(m['infeasible_step_rate'])} | {m['mean_clearance']:.3f} "
            f"| {m['mean_tracking_rmse']:.3f} "
            f"| {_frac(m['gp_bound_violation_fraction'])} "
            f"| {_frac(m['gp_error_above_eta_bar_fraction'])} "
            f"| {_frac(m['outside_gp_region_fraction'])} | {m['unsafe_episodes']} |"
        )
    gps = r["gps"]
    scales = " / ".join(f"{g['disturbance_scale']:.3g}" for g in gps)
    etas = " / ".join(f"{g['eta_bar']:.2f}" for g in gps)
    checked = {m["gp_states_checked"] for m in r["methods"].values()}
    stride = r["settings"]["gp_check_stride_steps"] * r["settings"]["dt"] * 1e3
    lines += [
        "",
        f"η̄ per GP group (scale {scales}): {etas}. "
        f"{', '.join(f'{c:,}' for c in sorted(checked))} states checked per method "
        f"(every {stride:g} ms of every episode).",
    ]
    return "\n".join(lines)


# -------------------------------------------------------------------- tuning


def render_tuning(path: Path) -> str:
    """What `torchcbf tune` learned and what it cost (results/tuning/tune.json)."""
    r = json.loads(path.read_text())
    start, tuned, st = r["start"], r["tuned"], r["settings"]
    log = r["log"]
    best = log[r["best_iteration"]]
    k0 = ", ".join(f"{k:.3g}" for k in start["gains"])
    k1 = ", ".join(f"{k:.3g}" for k in tuned["gains"])
    machine = r["versions_and_machine"]
    etas = " / ".join(f"{g['eta_bar']:.2f}" for g in r["gps"])
    lines = [
        "| | start (hand-set bounded ε, λ = 100) | tuned |",
        "|---|---|---|",
        f"| gains k_1, k_2 | {k0} | {k1} |",
        f"| ε_min | {start['eps_min']:.3g} | {tuned['eps_min']:.3g} |",
        f"| rollout loss (torch model) | {log[0]['loss']:.3g} "
        f"| {best['loss']:.3g} (iteration {r['best_iteration']} of {len(log) - 1}) |",
        f"| min h over the rollouts (m²) | {log[0]['min_h']:.2e} | {best['min_h']:.2e} |",
        f"| infeasible steps in the rollouts | {log[0]['max_infeasible_steps']} "
        f"| {best['max_infeasible_steps']} |",
        "",
        f"{st['iterations']} Adam iterations (lr {st['lr']:g}) over {st['scenarios']} "
        f"randomised scenarios per iteration and {st['gp_seeds']} tuning GPs "
        f"(η̄ = {etas}), {st['horizon']:g} s rollouts at dt = {st['dt'] * 1e3:g} ms, "
        f"truncated back-propagation every {st['tbptt']} steps; "
        f"{r['timings']['total_seconds'] / 60:.1f} min in all "
        f"({r['timings']['gp_seconds']:.0f} s for the GPs) on "
        f"{machine['cores']} cores of a {machine['cpu']}.",
    ]
    return "\n".join(lines)


def render_policy(path: Path) -> str:
    """The policy trained through the filter, in MuJoCo
    (results/policy/policy.json, ``scripts/policy_study.py``)."""
    r = json.loads(path.read_text())
    ev, st = r["evaluation"], r["settings"]
    lines = [
        "| through the same filter | min distance margin (mm) | min h (m²) "
        "| h < 0 steps | infeasible steps | diverged | tracking RMSE (rad) |",
        "|---|---|---|---|---|---|---|",
    ]
    for name, label in (
        ("policy", "MLP policy"),
        ("nominal", "computed-torque nominal"),
    ):
        m = ev[name]
        lines.append(
            f"| {label} | {m['min_distance_margin'] * 1e3:.1f} | {m['min_h']:.2e} "
            f"| {m['violation_steps']} | {m['infeasible_steps']} | {m['diverged']} "
            f"| {m['tracking_rmse']:.3f} |"
        )
    gap = ev["policy_vs_nominal_rmse"]
    machine = r["versions_and_machine"]
    lines += [
        "",
        f"{st['episodes']} MuJoCo episodes ({ev['steps']} steps at "
        f"{ev['dt'] * 1e3:g} ms) on seeds not used in training; the policy's "
        f"joint trajectory differs from the nominal's by {min(gap):.3f}–"
        f"{max(gap):.3f} rad RMSE per episode. Training: {st['scenarios']} "
        f"scenarios, {st['dagger'] + 1} passes of {st['iterations']} Adam steps "
        f"with {st['dagger']} DAgger rounds between them ({r['labelled_states']} "
        f"labelled states; imitation loss "
        f"{r['losses'][0]:.3g} → {r['losses'][-1]:.3g}); "
        f"{r['timings']['total_seconds'] / 60:.0f} min in all on "
        f"{machine['cores']} cores of a {machine['cpu']} (shared with other "
        f"jobs during the run).",
    ]
    return "\n".join(lines)


def render_safe_rl(path: Path) -> str:
    """PPO with and without the safety-filter wrapper
    (results/safe_rl/safe_rl.json, ``scripts/train_ppo.py``)."""
    r = json.loads(path.read_text())
    st, runs, m = r["settings"], r["runs"], r["machine"]
    lines = [
        "| PPO run | env-steps | episodes | collisions | mean return, first / last 10 % "
        "of episodes | wall time (s) |",
        "|---|---|---|---|---|---|",
    ]
    for key, label in (
        ("with_filter", "with SafetyFilterWrapper"),
        ("without_filter", "without"),
    ):
        run = runs[key]
        lines.append(
            f"| {label} | {run['env_steps']} | {run['episodes']} | {run['collisions']} "
            f"| {run['mean_return_first_10pct']:.0f} / {run['mean_return_last_10pct']:.0f} "
            f"| {run['wall_seconds']:.0f} |"
        )
    lines += [
        "",
        f"Stable-Baselines3 PPO ({st['policy']}, {st['n_envs']} environments, "
        f"n_steps {st['n_steps']}, batch {st['batch_size']}, {st['n_epochs']} epochs, "
        f"seed {st['seed']}); actions are a residual of up to "
        f"{st['residual_scale'] * 100:.0f} % of the torque limits on the "
        f"computed-torque nominal, held for {st['frame_skip']} MuJoCo steps of "
        f"1 ms; filter {r['filter']} (η̄ = {r['gp']['eta_bar']:.2f}). "
        f"On {m['cpus']} cores ({m['platform']}, load average "
        f"{m['load_average_at_end'][0]:.1f} at the end of the run).",
    ]
    return "\n".join(lines)


# --------------------------------------------------------------- performance


def render_perf_panda(b: dict) -> str:
    p = b["panda_filter"]
    B1, c, e = p["B1"], p.get("compiled", {}), p.get("exported", {})
    t = _get(b, "machine", "torch_threads")
    med = lambda d, *k: _ms(_get(d, *k, "median_ms"))  # noqa: E731
    p99 = lambda d, *k: _ms(_get(d, *k, "p99_ms"))  # noqa: E731
    rate = lambda d, *k: _rate(_get(d, *k, "states_per_s"))  # noqa: E731
    rows = [
        "| | eager | compiled step (`filter.compile()`) | exported step (`filter.export()`) |",
        "|---|---|---|---|",
        f"| B = 1, median ({t} threads) | {med(B1, 'full_step')} ms | {med(c, 'B1')} ms "
        f"| {med(e, 'B1')} ms; command only (`info=False`): {med(e, 'B1_command')} ms |",
        f"| B = 1, median (1 thread) | {med(B1, 'full_step_1_thread')} ms "
        f"| {med(c, 'B1_1_thread')} ms | {med(e, 'B1_1_thread')} ms |",
        f"| B = 1, p99 ({t} threads) | {p99(B1, 'full_step')} ms | {p99(c, 'B1')} ms "
        f"| {p99(e, 'B1')} ms; command only {p99(e, 'B1_command')} ms |",
        f"| B = 1, stages: GP mean / QP | {med(B1, 'stages', 'gp_mean')} / "
        f"{med(B1, 'stages', 'qp')} ms | | |",
    ]
    for n in sorted(p["batched"], key=int):
        last = rate(e, "batched", n)
        if _get(e, "chunked", n) is not None:
            last += (
                f"; in chunks of {b['sizes']['export_chunk']}: {rate(e, 'chunked', n)}"
            )
        rows.append(
            f"| B = {n} (states/s) | {rate(p, 'batched', n)} "
            f"| {rate(c, 'batched', n)} | {last} |"
        )
    return "\n".join(rows)


def render_perf_qp(b: dict) -> str:
    rows = [
        "| B | exact | qpth, checked | checked qpth / exact, forward "
        "| raw qpth / exact, forward |",
        "|---|---|---|---|---|",
    ]
    for n, d in sorted(b["qp_backends"]["batches"].items(), key=lambda kv: int(kv[0])):
        ex = f"{_ms(d['exact']['forward']['median_ms'])} / {_ms(d['exact']['backward']['median_ms'])}"
        qp = f"{_ms(d['qpth']['forward']['median_ms'])} / {_ms(d['qpth']['backward']['median_ms'])}"
        rows.append(
            f"| {n} | {ex} | {qp} | {d['qpth_over_exact_forward']:.0f}× "
            f"| {d['qpth_raw_over_exact_forward']:.0f}× |"
        )
    return "\n".join(rows)


_LOOP_ROWS = (
    ("envs", "eager"),
    ("envs_compiled", "`filter.compile()`"),
    ("envs_compiled_pass", "`panda.compile()`"),
    ("envs_compiled_both", "`panda.compile()` + `filter.compile()`"),
    ("envs_exported", "`panda.compile()` + `filter.export()`"),
)


def render_perf_closed_loop(b: dict) -> str:
    loop = b["closed_loop"]
    rows = ["| N | variant | env-steps/s |", "|---|---|---|"]
    entries = []
    for key, what in _LOOP_ROWS:
        for n, d in loop.get(key, {}).items():
            entries.append((int(n), what, d))
    for n, what, d in sorted(entries, key=lambda e: e[0]):
        cell = _rate(d["env_steps_per_s"])
        if "real_time_factor" in d:
            cell += f" (real-time factor {d['real_time_factor']:.2f})"
        rows.append(f"| {n} | {what} | {cell} |")
    return "\n".join(rows)


def render_perf_gp(b: dict) -> str:
    rows = ["| query points | torchcbf | GPyTorch |", "|---|---|---|"]
    for n, d in sorted(b["gp"]["queries"].items(), key=lambda kv: int(kv[0])):
        ours = f"{_ms(d['mean']['torchcbf']['median_ms'])} / {_ms(d['mean_variance']['torchcbf']['median_ms'])}"
        theirs = f"{_ms(d['mean']['gpytorch']['median_ms'])} / {_ms(d['mean_variance']['gpytorch']['median_ms'])}"
        rows.append(f"| {n} | {ours} | {theirs} |")
    return "\n".join(rows)


def render_perf_peer(b: dict) -> str:
    peer = b["peer_problem"]
    sizes = [str(n) for n in b["sizes"]["peer_batches"]]
    rows = [
        "| | " + " | ".join(f"B = {n}" for n in sizes) + " |",
        "|---" * (len(sizes) + 1) + "|",
    ]

    def ours(what, key, suffix=""):
        d = peer.get(key, {})
        cells = [_rate(_get(d, n + suffix, "states_per_s")) for n in sizes]
        if all(cell == "—" for cell in cells):
            return
        rows.append(f"| {what} (this run) | " + " | ".join(cells) + " |")

    ours("torchcbf, eager", "torchcbf")
    ours("torchcbf, `filter.export()`", "torchcbf_exported")
    ours(
        "torchcbf, `filter.export(info=False)`, the command alone",
        "torchcbf_exported",
        "_command",
    )
    # peers' figures typed in from another run are no comparison: the peer is
    # measured side by side (render_peer_side_by_side, benchmarks/peer.json)
    return "\n".join(rows)


def _version(peer: dict, name: str) -> str:
    lib = peer.get("library")
    return str(lib.get(name, "?")) if isinstance(lib, dict) else "?"


def render_clutter(paths: list[Path]) -> str:
    """The whole-arm Monte-Carlo evaluation in clutter, one row per method."""
    rows = [
        "| method | safe episodes (95% CI) | episodes with a link inside (steps) "
        "| episodes infeasible (steps) | pointwise GP-bound violations | "
        "‖μ − δ‖ > η̄ (states) | closest clearance [m] | tracking RMSE [rad] |",
        "|---|---|---|---|---|---|---|---|",
    ]
    for path in paths:
        d = json.loads(path.read_text())
        for name, m in d["methods"].items():
            lo, hi = m["safety_rate_ci95"]
            rows.append(
                f"| {name} | {m['safe_episodes']} / {m['episodes']} "
                f"({100 * lo:.1f}–{100 * hi:.1f}%) | {m['episodes_link_inside']} "
                f"({m['link_inside_steps']:,}) | {m['episodes_infeasible']} "
                f"({m['infeasible_steps']:,}) | {m['gp_bound_violations']} / "
                f"{m['gp_states_checked']:,} | {m['gp_error_above_eta_bar_states']:,} "
                f"| {m['closest_distance_min']:+.3f} | {m['tracking_rmse_mean']:.2f} |"
            )
    d = json.loads(paths[0].read_text())
    st = d["settings"]
    return "\n".join(rows) + (
        f"\n\n{st['episodes']} randomised clutters, {st['num_rows']} rows, "
        f"{st['steps_per_episode']} steps per episode; η̄ = {d['gp']['eta_bar']:.2f}."
    )


def _host(d: dict, section: dict) -> str:
    m = d["machine"]
    h = section.get("host_aten_add_us")
    add = (
        f"; a 3-element `a + b`: {h['before']:.1f} / {h['after']:.1f} µs before / after (about 1 µs on a quiet machine)"
        if h
        else ""
    )
    return f"{m['cpu']}, {m['cores']} cores, torch threads {m['torch_threads']}{add}"


def render_perf_rl(path: Path) -> str:
    """The Gymnasium vector environment's env-steps/s (``torchcbf benchmark
    --only rl``)."""
    d = json.loads(path.read_text())
    r, m = d["rl"], d["machine"]

    def rounds(name: str) -> str:
        values = r.get(f"{name}_rounds")
        if not values:
            return ""
        return " (runs: " + ", ".join(_rate(v) for v in values) + ")"

    exported = r.get("exported_env_steps_per_s")
    head = (
        f"- The filtered vector environment (`torchcbf benchmark --only rl --out "
        f"benchmarks/rl.json`; {r['what']}), env-steps/s at N = {r['n_envs']}, "
        f"the median of interleaved runs: "
    )
    if exported is not None:
        head += (
            f"**{_rate(exported)}** with `SafetyFilterWrapper(export=True)`"
            f"{rounds('exported')}, "
        )
    return head + (
        f"{_rate(r['filtered_env_steps_per_s'])} with the eager "
        f"`SafetyFilterWrapper`{rounds('filtered')}, "
        f"{_rate(r['unfiltered_env_steps_per_s'])} without it{rounds('unfiltered')}; "
        f"the target {_rate(r['target_env_steps_per_s'])} is "
        f"{'met' if r['met'] else 'not met'}. On {m['cpu']}, {m['cores']} cores, "
        f"torch threads {m['torch_threads']}."
    )


def render_realtime_repeat(path: Path, repeat: Path) -> str:
    """The same real-time section run again on the same code: how far one run
    of the host is from another (MuJoCo alone is the host's yardstick)."""

    def summary(p: Path) -> dict:
        rt = json.loads(p.read_text())["realtime"]
        n1, n256 = rt["N1"], rt["N256"]
        return {
            "rtf": n1["closed_loop"]["real_time_factor"],
            "rtf_1": n1["1_thread"]["closed_loop"]["real_time_factor"],
            "alone": n1["mujoco_alone"]["real_time_factor"],
            "ctrl": n1["closed_loop"]["controller_median_ms"],
            "share": n256["closed_loop"]["rate_over_mujoco_alone"],
        }

    a, b = summary(path), summary(repeat)
    return (
        f"{_repeat_opening(repeat)}at N = 1 a real-time factor of "
        f"{b['rtf']:.2f} ({b['rtf_1']:.2f} at one thread; the table: "
        f"{a['rtf']:.2f}), the controller's median {_ms(b['ctrl'])} ms (the table: "
        f"{_ms(a['ctrl'])} ms), while MuJoCo alone ran at {b['alone']:.1f} times "
        f"real time (the table: {a['alone']:.1f}); at N = 256 "
        f"{100 * b['share']:.1f}% of MuJoCo alone (the table: "
        f"{100 * a['share']:.1f}%).\n"
        f"- The targets in the two runs: a real-time factor ≥ 5 at N = 1 "
        f"({a['rtf']:.2f} and {b['rtf']:.2f}: {_met_in(a['rtf'], b['rtf'], 5.0)}); "
        f"N = 256 at ≥ 60% of MuJoCo alone ({100 * a['share']:.1f}% and "
        f"{100 * b['share']:.1f}%: {_met_in(a['share'], b['share'], 0.6)})."
    )


def _repeat_opening(repeat: Path) -> str:
    """The first words of a repeat run's line: its machine and its file."""
    cpu = json.loads(repeat.read_text())["machine"]["cpu"]
    return (
        f"- The same section run again on the same code and machine ({cpu}; "
        f"`benchmarks/{repeat.name}`): "
    )


def _met_in(first: float, second: float, target: float) -> str:
    """Whether two runs reach a lower bound: "met in both runs", "met in
    one of the two runs" or "not met"."""
    n = (first >= target) + (second >= target)
    return ("not met", "met in one of the two runs", "met in both runs")[n]


def render_perf_realtime(path: Path) -> str:
    """The whole controller in a real-time MuJoCo loop (N = 1) and batched."""
    d = json.loads(path.read_text())
    rt = d["realtime"]
    rows = [
        "| N, threads | path | real-time factor | controller median / p99 [ms] | "
        "env-steps/s | share of MuJoCo alone |",
        "|---|---|---|---|---|---|",
    ]
    for key, r in rt.items():
        if not key.startswith("N") or not isinstance(r, dict):
            continue
        for label, row in (("default", r), ("1", r.get("1_thread"))):
            if row is None:
                continue
            c = row["closed_loop"]
            rows.append(
                f"| {key[1:]}, {label} | {r['path']} | {c['real_time_factor']:.2f} | "
                f"{_ms(c['controller_median_ms'])} / {_ms(c['controller_p99_ms'])} | "
                f"{_rate(c['env_steps_per_s'])} | {100 * c['rate_over_mujoco_alone']:.0f}% |"
            )
    n1 = rt.get("N1", {})
    lines = ["\n".join(rows), ""]
    if "max_abs_diff_vs_eager" in n1:
        lines.append(
            "- Exported against the eager controller on logged states: "
            + ", ".join(
                f"N = {k[1:]} {v['max_abs_diff_vs_eager']:.1e}"
                for k, v in rt.items()
                if k.startswith("N") and isinstance(v, dict)
            )
            + "."
        )
    shares = {
        k: v["closed_loop"]["rate_over_mujoco_alone_rounds"]
        for k, v in rt.items()
        if k.startswith("N") and "rate_over_mujoco_alone_rounds" in v["closed_loop"]
    }
    if shares:
        lines.append(
            "- The closed loop and MuJoCo alone alternate in rounds; the table "
            "is the round with the median share, and the shares of the rounds "
            "(default threads) are "
            + "; ".join(
                f"N = {k[1:]}: " + ", ".join(f"{100 * x:.0f}%" for x in v)
                for k, v in shares.items()
            )
            + "."
        )
    lean = n1.get("lean_call")
    if lean:
        lines.append(
            f"- The lean call: {lean['call_median_us']:.0f} µs, its library alone "
            f"{lean['library_median_us']:.0f} µs (Python around it "
            f"{lean['python_overhead_us']:.0f} µs)."
        )
    dyn = rt.get("dynamic_batch")
    if dyn:
        lines.append(_dynamic_batch_line(dyn))
    lines.append(f"- The host: {_host(d, rt)}.")
    return "\n".join(lines)


def _dynamic_batch_line(dyn: dict) -> str:
    """One library for every batch: its calls against the static libraries,
    and the chunk the cache chose against the sweep."""
    calls = []
    for key, row in dyn.items():
        if not (key.startswith("B") and isinstance(row, dict)):
            continue
        text = f"B = {key[1:]} {_ms(row['dynamic_ms'])} ms"
        if "static_ms" in row:
            text += f" (static library {_ms(row['static_ms'])} ms)"
        calls.append(text)
    (sweep_key,) = [k for k in dyn if k.startswith("chunk_sweep_B")]
    sweep = dyn[sweep_key]
    best = max(sweep, key=sweep.get)
    batch = sweep_key.removeprefix("chunk_sweep_B").removesuffix("_states_per_s")
    cache_kib = dyn["cache"]["l2_bytes"] // 1024
    return (
        "- One library for every batch (`export(..., dynamic_batch=True)`, "
        f"one thread): {'; '.join(calls)}. At B = {batch} the chunk from the "
        f"cache ({cache_kib} KiB L2, {dyn['largest_intermediate_bytes_per_element']} "
        f"B per element of the largest intermediate) is {dyn['chunk_from_cache']}: "
        f"{_rate(sweep[str(dyn['chunk_from_cache'])])} states/s; the best of the "
        f"sweep {', '.join(sweep)} is {best} ({_rate(sweep[best])}); against "
        f"eager {dyn['max_abs_diff_vs_eager']:.1e}."
    )


def render_ray_overhead(path: Path) -> str:
    """Ray on the local CPUs against ``--workers``, one row per run of
    scripts/ray_overhead.py (the order of the two evaluations alternated)."""
    d = json.loads(path.read_text())
    rows = [
        "| date (UTC), machine | run (first, then second) | episodes | `--workers 2` [s] | "
        "Ray, 2 CPUs [s] (inside the cluster) | Ray / workers | GP fits [s] "
        "workers / Ray | methods [s] workers / Ray | per-episode equal |",
        "|---|---|---|---|---|---|---|---|---|",
    ]
    method_ratios = []
    for r in d["runs"]:
        m = r["method_seconds"]
        local_methods = sum(v[0] for v in m.values())
        ray_methods = sum(v[1] for v in m.values())
        method_ratios.append(ray_methods / local_methods)
        order = ", ".join(r["settings"].get("order", ["local", "ray"]))
        rows.append(
            f"| {r.get('date_utc', '')}, {r['machine']['cpu']} ({r['machine']['cores']} "
            f"cores) | {order} | {r['settings']['episodes']} | "
            f"{r['local_workers_wall_s']:.0f} | "
            f"{r['ray_wall_s']:.0f} ({r['ray_inside_cluster_s']:.0f}) | "
            f"{r['ratio_wall']:.2f} | {r['gp_seconds'][0]:.0f} / {r['gp_seconds'][1]:.0f} | "
            f"{local_methods:.0f} / {ray_methods:.0f} | "
            f"{'yes' if r['per_episode_equal'] else 'NO'} |"
        )
    ratios = [r["ratio_wall"] for r in d["runs"]]
    walls = [(r["local_workers_wall_s"], r["ray_wall_s"]) for r in d["runs"]]
    pooled = sum(w[1] for w in walls) / sum(w[0] for w in walls)
    within = sum(x <= 1.15 for x in ratios)
    cached = sum(all(r["gp_transitions_cached"]) for r in d["runs"])
    lines = [
        "\n".join(rows),
        "",
        f"- Ray / workers per run: {', '.join(f'{x:.2f}' for x in ratios)} "
        f"({within} of {len(ratios)} within the target of 1.15); all runs' wall "
        f"times together: {pooled:.3f}.",
        f"- The same method batches (the sum of the four methods' batch times, "
        f"the same work in both) took {min(method_ratios):.2f}–"
        f"{max(method_ratios):.2f} times as long in Ray's workers as in the local "
        "workers. The Ray run fits the four GPs in parallel; the local run fits "
        "them one after another before its workers start.",
        f"- {cached} of {len(ratios)} runs read every GP collection from the "
        f"cache in both evaluations"
        + ("" if cached == len(ratios) else " (the rest collected in one)")
        + "; one torch thread per process.",
    ]
    return "\n".join(lines)


def render_export_options(path: Path) -> str:
    """The exported library with the default inductor options and with each
    turned the other way, one process."""
    d = json.loads(path.read_text())
    rows = [
        "| batch | variant | library µs per call, one thread (median of rounds) | "
        "vs default | default threads | vs default | max abs diff vs default |",
        "|---|---|---|---|---|---|---|",
    ]
    parts = [(k, k[1:]) for k in ("B1", "B256")]
    parts += [
        (k, f"{k.split('_B')[1]} (the filter's step)")
        for k in d
        if k.startswith("filter_B")
    ]
    parts += [
        (k, f"{k.split('_B')[1]} (the cell's step)")
        for k in d
        if k.startswith("cell_B")
    ]
    for key, batch in parts:
        part = d[key]
        med, med_all = part["median_us"], part.get("median_us_default_threads")
        for name, us in med.items():
            every = "— | —"
            if med_all:
                every = (
                    f"{med_all[name]:.0f} | {med_all[name] / med_all['default']:.2f}×"
                )
            rows.append(
                f"| {batch} | {name} | {us:.0f} | {us / med['default']:.2f}× | "
                f"{every} | {part['max_abs_diff_vs_default'][name]:.1e} |"
            )
    m, host = d["machine"], d["host_aten_add_us"]
    rounds = len(next(iter(d["B1"]["library_us_per_round"].values())))
    return "\n".join(rows) + (
        f"\n\n`scripts/export_options_ab.py`: {rounds} rounds, the variants "
        f"alternating, on {m['cpu']} ({m['cores']} cores, torch threads "
        f"{m['torch_threads']}; host `a + b` {host['before']:.1f} / "
        f"{host['after']:.1f} µs before / after). At B = 1 the default is the "
        f"stack on one thread; pointwise concatenation is the default up to "
        f"B = {d['pointwise_cat_max_batch']}."
        + (
            f" Pointwise results of more than {d['realize_opcount']} ops are kept "
            "in buffers by default (inductor's own threshold: 50)."
            if "realize_opcount" in d
            else ""
        )
        + (
            " A batched library's loops are split across threads as if there "
            f"were {d['parallel_depth_threads_factor']} times torch's threads "
            "(inductor's parallel depth: at torch's threads)."
            if "parallel_depth_threads_factor" in d
            else ""
        )
    )


def render_small_products(path: Path) -> str:
    """The many-row step's small products, as ``torchcbf._linalg`` writes
    them in graphs and the plain way (scripts/small_products_ab.py)."""
    d = json.loads(path.read_text())
    rows = [
        "| product | variant | ms, one thread | ms, two threads | "
        "max abs diff vs eager |",
        "|---|---|---|---|---|",
    ]
    for product, part in d["products"].items():
        one, two = part["ms"]["1_threads"], part["ms"]["2_threads"]
        for name in one:
            rows.append(
                f"| {product} | {name} | {one[name]:.3f} | {two[name]:.3f} | "
                f"{part['max_abs_diff_vs_eager'][name]:.1e} |"
            )
    m = d["machine"]
    return "\n".join(rows) + (
        f"\n\n`scripts/small_products_ab.py`: {d['what']}; on {m['cpu']} "
        f"({m['cores']} cores)."
    )


def render_perf_cell(path: Path) -> str:
    """The cell section: 42 rows of whole-arm safety."""
    d = json.loads(path.read_text())
    c = d["cell"]
    cfg, eager, ex = c["config"], c["eager"], c.get("exported", {})
    rows = ["| | B = 1 median (p99) | batched | closed loop |", "|---|---|---|---|"]
    ((B, eb),) = eager["batched"].items()
    ((N, loop),) = c["closed_loop"].items()
    rows.append(
        f"| eager | {_ms(eager['B1']['median_ms'])} ms ({_ms(eager['B1']['p99_ms'])}) | "
        f"B = {B}: {_rate(eb['states_per_s'])} states/s | N = {N}: "
        f"{_rate(loop['env_steps_per_s'])} env-steps/s |"
    )
    if ex:
        b1 = ex["B1_command_1_thread"]
        cells = ", ".join(
            f"B = {k}: {_rate(v['states_per_s'])} states/s"
            for k, v in ex["batched"].items()
        )
        cells += "".join(
            f"; at one thread {_rate(v['states_per_s'])} states/s"
            for v in ex.get("batched_1_thread", {}).values()
        )
        loops = c.get("closed_loop_exported", {})
        loop_cell = (
            "; ".join(
                f"N = {k}: {_rate(v['env_steps_per_s'])} env-steps/s (the controller)"
                for k, v in loops.items()
            )
            or "—"
        )
        rows.append(
            f"| exported (command only; B = 1 on one thread) | {_ms(b1['median_ms'])} ms "
            f"({_ms(b1['p99_ms'])}) | {cells} | {loop_cell} |"
        )
    lines = [
        "\n".join(rows),
        "",
        f"- {cfg['rows']} rows: {cfg['links']} link spheres × {len(cfg['obstacles'])} "
        f"obstacles + joint limits; mean active rows at the batch's states "
        f"{c['active_rows_mean']:.1f}, feasible {100 * c['feasible_fraction']:.0f}%.",
        f"- The host: {_host(d, {})}.",
    ]
    if ex:
        lines.append(f"- Issue 17's targets in this run: {_cell_targets(c)}.")
    return "\n".join(lines)


#: Issue 17's speed targets for the cell: the exported B = 1 command's median
#: (ms, at most), the exported batch's states/s and the closed loop with the
#: exported controller's env-steps/s (at least).
CELL_TARGETS = {"B1_ms": 0.3, "batched_states_per_s": 100e3, "loop_env_steps": 20e3}


def _cell_targets(c: dict) -> str:
    """The cell's targets, each with this run's figure and verdict."""
    ex, t = c["exported"], CELL_TARGETS
    b1 = ex["B1_command_1_thread"]["median_ms"]
    parts = [
        f"exported B = 1 ≤ {t['B1_ms']} ms: {_ms(b1)} ms, " + _met(b1 <= t["B1_ms"])
    ]
    for k, v in ex["batched"].items():
        rate = v["states_per_s"]
        parts.append(
            f"B = {k} ≥ {_rate(t['batched_states_per_s'])} states/s: "
            f"{_rate(rate)}, " + _met(rate >= t["batched_states_per_s"])
        )
    for k, v in c.get("closed_loop_exported", {}).items():
        rate = v["env_steps_per_s"]
        parts.append(
            f"closed loop N = {k} ≥ {_rate(t['loop_env_steps'])} env-steps/s: "
            f"{_rate(rate)}, " + _met(rate >= t["loop_env_steps"])
        )
    return "; ".join(parts)


def _met(ok: bool) -> str:
    return "met" if ok else "not met"


def render_cell_repeat(path: Path, repeat: Path) -> str:
    """The cell section run again on the same code: its figures beside the
    table's, and each target's verdict over the two runs."""

    def figures(p: Path) -> dict:
        c = json.loads(p.read_text())["cell"]
        ex = c["exported"]
        ((B, batched),) = ex["batched"].items()
        ((N, loop),) = c["closed_loop_exported"].items()
        return {
            "B": B,
            "N": N,
            "b1": ex["B1_command_1_thread"]["median_ms"],
            "rate": batched["states_per_s"],
            "loop": loop["env_steps_per_s"],
        }

    a, b, t = figures(path), figures(repeat), CELL_TARGETS
    return (
        f"{_repeat_opening(repeat)}exported B = 1 {_ms(b['b1'])} ms (the "
        f"table: {_ms(a['b1'])} ms), B = {b['B']} {_rate(b['rate'])} states/s "
        f"(the table: {_rate(a['rate'])}), closed loop N = {b['N']} "
        f"{_rate(b['loop'])} env-steps/s (the table: {_rate(a['loop'])}).\n"
        f"- Issue 17's targets in the two runs: B = 1 ≤ {t['B1_ms']} ms "
        f"({_met_in(-a['b1'], -b['b1'], -t['B1_ms'])}); B = {b['B']} ≥ "
        f"{_rate(t['batched_states_per_s'])} states/s "
        f"({_met_in(a['rate'], b['rate'], t['batched_states_per_s'])}); closed "
        f"loop ≥ {_rate(t['loop_env_steps'])} env-steps/s "
        f"({_met_in(a['loop'], b['loop'], t['loop_env_steps'])})."
    )


def render_peer_side_by_side(path: Path) -> str:
    """torchcbf's controller and CBFpy's, on the same states in one run."""
    d = json.loads(path.read_text())
    sp, ans, host, cb = d["speed"], d["answers"], d["host"], d["cbfpy"]
    rows = [
        "| nominal + filter, one call, B = 1, one thread | median | states/s |",
        "|---|---|---|",
    ]
    ours = sp["controller_exported_B1_states_per_s"]
    theirs = sp["cbfpy_B1_states_per_s"]
    rows.append(
        f"| torchcbf `Controller.export()` | {_ms(1e3 / ours)} ms | {_rate(ours)} |"
    )
    rows.append(
        f"| CBFpy {_version(cb, 'cbfpy')}, JAX {_version(cb, 'jax')}, qpax "
        f"{_version(cb, 'qpax')}, jit (its own controller) | "
        f"{_ms(1e3 / theirs)} ms | {_rate(theirs)} |"
    )
    batched = sp.get("controller_eager_over_cbfpy_batched", {})
    lines = [
        "\n".join(rows),
        "",
        f"- torchcbf / CBFpy at B = 1: **{sp['ours_over_cbfpy_B1']:.1f}×** "
        f"(target {sp['target_ratio']:g}×); batched, torchcbf's eager controller "
        "over CBFpy's `vmap`: "
        + ", ".join(f"{v:.1f}× at B = {k}" for k, v in batched.items())
        + ".",
        f"- Answers on {ans['states']} states: {ans['states'] - ans['states_over_tolerance']} "
        f"agree to {ans['max_abs_diff_on_the_other_states']:.1e} (tolerance "
        f"{ans['tolerance']:g}); on the other {ans['states_over_tolerance']} "
        "torchcbf's command is feasible with a lower objective than CBFpy's "
        "(CBFpy's QP stopped at a non-optimal point): "
        f"`same_problem` {str(ans['same_problem']).lower()}, "
        f"`same_problem_except_cbfpy_wrong` "
        f"{str(ans['same_problem_except_cbfpy_wrong']).lower()}.",
    ]
    if "cbfpy_more_iterations" in ans:
        lines.append(
            f"- qpax reported convergence on "
            f"{100 * ans['cbfpy_qpax_converged_fraction']:.0f} % of the states "
            "(CBFpy passes it no iteration budget: qpax's default, 30). Given "
            f"{ans['cbfpy_more_iterations']} iterations (untimed), CBFpy's answers "
            f"differ from torchcbf's on "
            f"{ans['states_over_tolerance_cbfpy_more_iterations']} states."
        )
    lines += [
        f"- The host: a 3-element `a + b` took {host['aten_add_us_before']:.1f} µs "
        f"before and {host['aten_add_us_after']:.1f} µs after (about "
        f"{host['aten_add_normal_us']:g} µs on a quiet machine); "
        f"{d['machine']['cpu']}, {d['machine']['cores']} cores.",
    ]
    return "\n".join(lines)


def render_perf_targets(b: dict, side: dict) -> str:
    """The performance targets, each judged on one run (``side``: the peer
    measured side by side, benchmarks/peer.json)."""
    p, loop = b["panda_filter"], b["closed_loop"]
    g = _get
    ex, cmd = (
        g(p, "exported", "B1", "median_ms"),
        g(p, "exported", "B1_command", "median_ms"),
    )
    comp, eager = (
        g(p, "compiled", "B1", "median_ms"),
        g(p, "B1", "full_step", "median_ms"),
    )
    chunk = b["sizes"].get("export_chunk")

    def best(pairs, better):
        pairs = [(v, w) for v, w in pairs if v is not None]
        return (min if better == "low" else max)(pairs) if pairs else (None, None)

    targets = []
    v, w = best(
        [
            (ex, "`filter.export()`"),
            (cmd, "`filter.export(info=False)`"),
            (comp, "`filter.compile()`"),
            (eager, "eager"),
        ],
        "low",
    )
    targets.append(
        (
            "Panda B = 1 full step ≤ 0.25 ms median",
            f"exported {_ms(ex)} ms (command only {_ms(cmd)}); compiled {_ms(comp)}; eager {_ms(eager)}",
            v is not None and v <= 0.25,
            w,
        )
    )
    r4 = [
        (
            g(p, "exported", "chunked", "4096", "states_per_s"),
            f"`filter.export(chunk={chunk})`",
        ),
        (g(p, "exported", "batched", "4096", "states_per_s"), "`filter.export()`"),
        (g(p, "compiled", "batched", "4096", "states_per_s"), "`filter.compile()`"),
        (g(p, "batched", "4096", "states_per_s"), "eager"),
    ]
    v, w = best(r4, "high")
    targets.append(
        (
            "Panda B = 4096 ≥ 300k states/s",
            f"exported in chunks of {chunk}: {_rate(r4[0][0])}; unchunked {_rate(r4[1][0])}; "
            f"compiled {_rate(r4[2][0])}; eager {_rate(r4[3][0])}",
            v is not None and v >= 300e3,
            w,
        )
    )
    rl = [(g(loop, k, "256", "env_steps_per_s"), what) for k, what in _LOOP_ROWS]
    v, w = best(rl, "high")
    targets.append(
        (
            "closed loop N = 256 ≥ 50k env-steps/s",
            "; ".join(f"{what} {_rate(x)}" for x, what in rl if x is not None),
            v is not None and v >= 50e3,
            w,
        )
    )
    sp, ans = side["speed"], side["answers"]
    targets.append(
        (
            "peer problem, nominal + filter in one call, B = 1 ≥ 2× CBFpy's "
            "jitted controller (same run, same states)",
            f"{sp['ours_over_cbfpy_B1']:.1f}× ({_rate(sp['controller_exported_B1_states_per_s'])} "
            f"vs {_rate(sp['cbfpy_B1_states_per_s'])}); answers agree to 1e-8 on "
            f"{ans['states'] - ans['states_over_tolerance']} of {ans['states']} states"
            + (
                " (on the others CBFpy's answer is not the optimum; strictly, "
                "not the same problem there)"
                if ans["states_over_tolerance"]
                and ans["same_problem_except_cbfpy_wrong"]
                else ""
            ),
            bool(sp["met"]),
            "`Controller.export()`",
        )
    )
    rows = ["| target | measured | met? |", "|---|---|---|"]
    for what, measured, met, how in targets:
        rows.append(
            f"| {what} | {measured} | {'**yes**, with ' + how if met else 'no'} |"
        )
    return "\n".join(rows)


# -------------------------------------------------------------------- driver


def render_all(root: Path = ROOT) -> dict[str, str]:
    """Every generated block, by marker name."""
    bench = json.loads((root / BENCHMARK).read_text())
    return {
        "reproduction": render_reproduction(root / METRICS),
        "evaluation": render_evaluation(root / EVALUATION),
        "tuning": render_tuning(root / TUNING),
        "tuning-evaluation": render_evaluation(root / TUNING_EVALUATION),
        "torque-study": render_torque_study(root / TORQUE_STUDY),
        "policy": render_policy(root / POLICY),
        "safe-rl": render_safe_rl(root / SAFE_RL),
        "perf-panda": render_perf_panda(bench),
        "perf-qp": render_perf_qp(bench),
        "perf-closed-loop": render_perf_closed_loop(bench),
        "perf-gp": render_perf_gp(bench),
        "perf-peer": render_perf_peer(bench),
        "perf-targets": render_perf_targets(
            bench, json.loads((root / PEER).read_text())
        ),
        "perf-peer-side-by-side": render_peer_side_by_side(root / PEER),
        "perf-realtime": render_perf_realtime(root / REALTIME),
        "perf-rl": render_perf_rl(root / RL),
        "perf-realtime-repeat": render_realtime_repeat(
            root / REALTIME, root / REALTIME_REPEAT
        ),
        "clutter": render_clutter([root / CLUTTER, root / CLUTTER_BOUNDED]),
        "perf-cell": render_perf_cell(root / CELL),
        "perf-cell-repeat": render_cell_repeat(root / CELL, root / CELL_REPEAT),
        "ray-overhead": render_ray_overhead(root / RAY_OVERHEAD),
        "export-options": render_export_options(root / EXPORT_OPTIONS),
        "small-products": render_small_products(root / SMALL_PRODUCTS),
    }


def update(text: str, blocks: dict[str, str]) -> str:
    """``text`` with every marked block replaced by its rendering.

    Raises:
        SystemExit: a block in ``blocks`` has no markers in ``text``, or a
            marker names a block this script does not render.
    """
    found = {m.group("name") for m in _BLOCK.finditer(text)}
    missing = sorted(set(blocks) - found)
    unknown = sorted(found - set(blocks))
    if missing or unknown:
        raise SystemExit(
            f"README markers: missing {missing or 'none'}, unknown {unknown or 'none'}; "
            "expected `<!-- begin: NAME -->` … `<!-- end: NAME -->` for each of "
            f"{sorted(blocks)}"
        )
    return _BLOCK.sub(
        lambda m: m.group(1) + blocks[m.group("name")] + "\n" + m.group(4), text
    )


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument(
        "--check", action="store_true", help="exit 1 if README.md differs"
    )
    parser.add_argument("--root", type=Path, default=ROOT, help="repository root")
    args = parser.parse_args(argv)
    readme = args.root / "README.md"
    old = readme.read_text()
    new = update(old, render_all(args.root))
    if args.check:
        if new != old:
            sys.stdout.writelines(
                difflib.unified_diff(
                    old.splitlines(True), new.splitlines(True), "README.md", "rendered"
                )
            )
            print(
                "README.md tables differ from the committed JSON; run "
                "`python scripts/readme_tables.py`",
                file=sys.stderr,
            )
            return 1
        return 0
    if new != old:
        readme.write_text(new)
    return 0


if __name__ == "__main__":
    sys.exit(main())
