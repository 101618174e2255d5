"""The plain-text summary of a benchmark's results, one block per section."""

from __future__ import annotations

from torchcbf.apps.benchmark.startup import HEAVY_MODULES

__all__ = ["format_table"]


def _rate(v: float) -> str:
    if v >= 1e6:
        return f"{v / 1e6:.2f}M/s"
    if v >= 1e3:
        return f"{v / 1e3:.1f}k/s"
    return f"{v:.0f}/s"


def _machine(results: dict) -> list[str]:
    m = results["machine"]
    return [
        f"torchcbf {m['torchcbf']}  torch {m['torch']}  mujoco {m['mujoco']}  "
        f"{m['cpu']} ({m['cores']} cores, {m['torch_threads']} threads)"
        + ("  [quick]" if results.get("quick") else ""),
    ]


def _startup(results: dict) -> list[str]:
    st = results.get("startup")  # absent from files written before it existed
    if not st:
        return []
    lines = ["", "0. Start-up, fresh process (median wall s)"]
    for key in ("python", "import_torchcbf", "import_filter", "help"):
        r = st[key]
        lines.append(
            f"   {r['command']:<40} {r['median_s']:7.3f} s"
            f"  (min {r['min_s']:.3f}, max {r['max_s']:.3f}, n = {r['n']})"
        )
    neither = "neither " + " nor ".join(HEAVY_MODULES)
    for code, mods in st["heavy_modules_imported"].items():
        lines.append(f"   {code}: imports {', '.join(mods) or neither}")
    return lines


def _panda_eager(results: dict) -> list[str]:
    pf = results["panda_filter"]
    lines = ["", f"1. Panda GP-P-HOCBF filter (M = {pf['config']['gp_points']})"]
    s1 = pf["B1"]
    f = s1["full_step"]
    lines.append(
        f"   B=1 full step      median {f['median_ms']:.3f} ms"
        f"  p99 {f['p99_ms']:.3f} ms"
        f"  ({f['n']} steps, QP active on {100 * s1['qp_active_fraction']:.0f}%)"
    )
    for k, v in s1["stages"].items():
        lines.append(
            f"   B=1 {k:<14} median {v['median_ms']:.3f} ms  p99 {v['p99_ms']:.3f} ms"
        )
    f1 = s1.get("full_step_1_thread")
    if f1:
        lines.append(f"   B=1 full step, 1 thread  median {f1['median_ms']:.3f} ms")
    for B, v in pf["batched"].items():
        lines.append(
            f"   B={B:<5} {_rate(v['states_per_s']):>10}  ({v['median_ms']:.2f} ms)"
        )
    return lines


def _panda_fast(fast: dict, label: str, verb: str, seconds: str, chunk) -> list[str]:
    """The rows of the compiled or the exported step."""
    f1, f1t = fast["B1"], fast["B1_1_thread"]
    lines = [
        f"   {label} step: B=1 median {f1['median_ms']:.3f} ms "
        f"p99 {f1['p99_ms']:.3f} ms (1 thread {f1t['median_ms']:.3f} ms), "
        f"{verb} " + ", ".join(f"{k} {v:.0f} s" for k, v in fast[seconds].items())
    ]
    if "B1_command" in fast:
        fc = fast["B1_command"]
        lines.append(
            f"   {label} step, command only (info=False): B=1 median "
            f"{fc['median_ms']:.3f} ms p99 {fc['p99_ms']:.3f} ms"
        )
    rows = [(B, v, "") for B, v in fast["batched"].items()]
    rows += [(B, v, f", chunks of {chunk}") for B, v in fast.get("chunked", {}).items()]
    for B, v, note in rows:
        lines.append(
            f"   {label} B={B:<5} {_rate(v['states_per_s']):>10}"
            f"  ({v['median_ms']:.2f} ms){note}"
        )
    return lines


def _panda(results: dict) -> list[str]:
    lines = _panda_eager(results)
    chunk = results["sizes"].get("export_chunk")
    for key, label, verb, seconds in (
        ("compiled", "compiled", "compile", "compile_seconds"),
        ("exported", "exported", "export", "export_seconds"),
    ):
        fast = results["panda_filter"].get(key)
        if fast:
            lines += _panda_fast(fast, label, verb, seconds, chunk)
    return lines


def _qp(results: dict) -> list[str]:
    lines = ["", "2. QP, one row + box, s=7 (median ms fwd / bwd)"]
    lines.append(
        f"   {'B':>5} {'exact':>17} {'qpth (torchcbf)':>19} {'qpth raw':>19}"
        "  qpth/exact fwd, bwd"
    )
    for B, r in results["qp_backends"]["batches"].items():
        cells = [
            f"{r[k]['forward']['median_ms']:8.3f}/{r[k]['backward']['median_ms']:<8.3f}"
            for k in ("exact", "qpth", "qpth_raw")
        ]
        lines.append(
            f"   {B:>5} {cells[0]:>17} {cells[1]:>19} {cells[2]:>19}"
            f"  {r['qpth_raw_over_exact_forward']:.1f}x, "
            f"{r['qpth_raw_over_exact_backward']:.1f}x (raw)"
        )
    return lines


def _closed_loop(results: dict) -> list[str]:
    cl = results["closed_loop"]
    lines = ["", f"3. Closed loop (MuJoCo + nominal + filter, {cl['horizon_s']} s)"]
    for N, r in cl["envs"].items():
        extra = (
            f"  real-time factor {r['real_time_factor']:.3f}"
            if "real_time_factor" in r
            else ""
        )
        lines.append(
            f"   N={N:<4} {_rate(r['env_steps_per_s']):>10} env-steps"
            f"  ({r['ms_per_step']:.2f} ms/step){extra}"
        )
    rows = (
        ("envs_compiled", "compiled step"),
        ("envs_compiled_pass", "compiled pass"),
        ("envs_compiled_both", "compiled pass + step"),
        ("envs_exported", "exported step"),
    )
    for key, label in rows:
        for N, r in cl.get(key, {}).items():
            rtf = r.get("real_time_factor")
            lines.append(
                f"   {label} N={N:<4} {_rate(r['env_steps_per_s']):>10} env-steps"
                f"  ({r['ms_per_step']:.2f} ms/step)"
                + ("" if rtf is None else f"  real-time factor {rtf:.3f}")
            )
    return lines


def _realtime_row(label: str, r: dict) -> str:
    c, m = r["closed_loop"], r["mujoco_alone"]
    return (
        f"   {label:<10} real-time factor {c['real_time_factor']:.3f} "
        f"(MuJoCo alone {m['real_time_factor']:.3f}), controller median "
        f"{c['controller_median_ms']:.3f} ms p99 {c['controller_p99_ms']:.3f} ms, "
        f"{_rate(c['env_steps_per_s'])} env-steps = "
        f"{100 * c['rate_over_mujoco_alone']:.1f}% of MuJoCo alone"
    )


def _realtime(results: dict) -> list[str]:
    rt = results.get("realtime")  # absent from files written before it existed
    if not rt:
        return []
    host = rt["host_aten_add_us"]
    lines = [
        "",
        f"3b. Real-time loop, whole controller ({rt['n_steps']} steps at 1 kHz; "
        f"host: 3-element aten add {host['before']:.1f} / {host['after']:.1f} µs)",
    ]
    for key, r in rt.items():
        if not key.startswith("N") or not isinstance(r, dict):
            continue
        label = f"{key[1:]} ({r['path']})"
        lines.append(_realtime_row(f"N={label}", r))
        if "1_thread" in r:
            lines.append(_realtime_row("  1 thread", r["1_thread"]))
        lines.append(
            f"   {'':<10} max |u - u_eager| {r['max_abs_diff_vs_eager']:.1e}"
            + (f", export {r['export_s']:.0f} s" if "export_s" in r else "")
        )
        lean = r.get("lean_call")
        if lean:
            lines.append(
                f"   {'':<10} lean call {lean['call_median_us']:.0f} µs, its library "
                f"alone {lean['library_median_us']:.0f} µs (Python around it "
                f"{lean['python_overhead_us']:.0f} µs)"
            )
    return lines


def _rl(results: dict) -> list[str]:
    r = results["rl"]
    if "skipped" in r:
        return ["", f"3c. Gymnasium vector env: skipped ({r['skipped']})"]
    exported = r.get("exported_env_steps_per_s")
    with_export = "" if exported is None else f"{_rate(exported)} exported, "
    return [
        "",
        f"3c. Gymnasium vector env, N = {r['n_envs']}, random actions: "
        f"{with_export}{_rate(r['filtered_env_steps_per_s'])} env-steps with the "
        f"SafetyFilterWrapper, {_rate(r['unfiltered_env_steps_per_s'])} without "
        f"(target {_rate(r['target_env_steps_per_s'])}: "
        f"{'met' if r['met'] else 'not met'})",
    ]


def _cell(results: dict) -> list[str]:
    c = results["cell"]
    cfg, eager = c["config"], c["eager"]
    lines = [
        "",
        f"6. Cell: {cfg['rows']} rows ({cfg['links']} link spheres x "
        f"{len(cfg['obstacles'])} obstacles + joint limits), GP-P-HOCBF "
        f"(mean active rows {c['active_rows_mean']:.1f})",
        f"   eager      B = 1 {eager['B1']['median_ms']:.2f} ms (p99 "
        f"{eager['B1']['p99_ms']:.2f})",
    ]
    for B, r in eager["batched"].items():
        lines.append(f"   eager      B = {B}: {_rate(r['states_per_s'])}")
    ex = c.get("exported")
    if ex:
        b1 = ex["B1_command_1_thread"]
        lines.append(
            f"   exported   B = 1 command, 1 thread: {b1['median_ms']:.3f} ms "
            f"(p99 {b1['p99_ms']:.3f})"
        )
        for B, r in ex["batched"].items():
            lines.append(f"   exported   B = {B}: {_rate(r['states_per_s'])}")
        for B, r in ex.get("batched_1_thread", {}).items():
            lines.append(f"   exported   B = {B}, 1 thread: {_rate(r['states_per_s'])}")
    for N, r in c["closed_loop"].items():
        lines.append(f"   closed loop N = {N}: {_rate(r['env_steps_per_s'])} env-steps")
    for N, r in c.get("closed_loop_exported", {}).items():
        lines.append(
            f"   closed loop N = {N}, exported controller: "
            f"{_rate(r['env_steps_per_s'])} env-steps"
        )
    return lines


def _gp(results: dict) -> list[str]:
    lines = ["", "4. GP, torchcbf vs GPyTorch (median ms)"]
    lines.append(f"   {'points':>6} {'mean':>26} {'mean+variance':>28}")
    for n, r in results["gp"]["queries"].items():
        cells = []
        for w in ("mean", "mean_variance"):
            a, g = r[w]["torchcbf"]["median_ms"], r[w]["gpytorch"]["median_ms"]
            cells.append(
                f"{a:8.3f} vs {g:8.3f} ({r[w]['gpytorch_over_torchcbf']:.0f}x)"
            )
        lines.append(f"   {n:>6} {cells[0]:>26} {cells[1]:>28}")
    return lines


def _peer_rows(row: dict, batches: list[str]) -> list[str]:
    """One peer's figures (a range where the peer gives one)."""
    cells = []
    for b in batches:
        hi, lo = row["states_per_s"].get(b), row.get("range_low", {}).get(b)
        cell = "-" if hi is None else _rate(hi)
        if lo is not None:
            cell = f"{_rate(lo)[:-2]}-{cell}"
        cells.append(f"{cell:>15}")
    label = "  (peers' figures)"
    return [f"   {row['library']}: {row['what']}", f"   {label:<40}" + "".join(cells)]


def _peer(results: dict) -> list[str]:
    pp = results["peer_problem"]
    lines = ["", "5. Shared 7-DOF peer problem, states/s"]
    batches = list(pp["torchcbf"].keys())
    lines.append(f"   {'':<40}" + "".join(f"{'B=' + b:>15}" for b in batches))
    lines.append(
        f"   {'torchcbf (this run): HOCBF + box QP':<40}"
        + "".join(f"{_rate(pp['torchcbf'][b]['states_per_s']):>15}" for b in batches)
    )
    pe_all = pp.get("torchcbf_exported", {})
    for suffix, label in (
        ("", "exported step"),
        ("_command", "exported, command only"),
    ):
        pe = {b: pe_all[b + suffix] for b in batches if b + suffix in pe_all}
        if pe:
            lines.append(
                f"   {'torchcbf (this run): ' + label:<40}"
                + "".join(
                    f"{_rate(pe[b]['states_per_s']) if b in pe else '-':>15}"
                    for b in batches
                )
            )
    for row in pp["peers"]["rows"]:
        lines += _peer_rows(row, batches)
    lines.append("   (peer rows: " + pp["peers"]["note"] + ")")
    nv = pp["nominal_violation"]
    lines.append(
        f"   nominal breaks row or box on {100 * nv['row_or_box']:.1f}% of "
        f"{nv['states']} states (peers' figure: {100 * nv['facts_say']:.0f}%)"
    )
    return lines


def _footer(results: dict) -> list[str]:
    lines = []
    if results.get("warnings"):
        lines.append("\nwarnings during the run:")
        lines += [f"   {n} x {k}" for k, n in results["warnings"].items()]
    lines.append(f"total wall time {results['total_wall_s']:.1f} s")
    return lines


def format_table(results: dict) -> str:
    """A plain-text summary of :func:`~torchcbf.apps.benchmark.run_benchmark`'s
    results."""
    # (the results' key a block needs, or None; the block), in print order:
    # a run of some sections (``--only``) prints their blocks alone
    sections = (
        (None, _machine),
        ("startup", _startup),
        ("panda_filter", _panda),
        ("qp_backends", _qp),
        ("closed_loop", _closed_loop),
        ("realtime", _realtime),
        ("rl", _rl),
        ("gp", _gp),
        ("peer_problem", _peer),
        ("cell", _cell),
        (None, _footer),
    )
    return "\n".join(
        line
        for key, section in sections
        if key is None or key in results
        for line in section(results)
    )
