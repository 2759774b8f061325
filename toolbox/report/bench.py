"""The bench's outputs: ``bench.json``, ``bench.md`` and the table printed by ``python -m toolbox bench``.

:func:`write_outputs` writes the document of :func:`toolbox.studies.bench.run_bench` (plain
data, no files) through :class:`toolbox.core.outputs.OutputSet`: the command owns
``bench.json`` and ``bench.md`` in its folder and replaces them as a pair; other files
are left alone.  JSON follows :mod:`toolbox.core.jsonio` (non-finite numbers as ``null``).
"""
from __future__ import annotations

import math
from pathlib import Path

from toolbox.studies.bench import ROUTES

from toolbox.report.bench_floor import floor_lines, floor_markdown

__all__ = ["OWNED_FILES", "COST_FILE", "bench_outputs", "render_markdown", "render_table", "write_outputs",
           "cost_rows", "cost_table", "cost_markdown", "write_cost"]

#: ``compute-cost.json``: the compute cost per control step of every controller
#: (:mod:`toolbox.studies.compute_cost`; the study's ``--cost`` input)
COST_FILE = "compute-cost.json"
OWNED_FILES = (COST_FILE, "bench.json", "bench.md")


def _fmt_s(v: float | None) -> str:
    if v is None or not math.isfinite(v):
        return "-"
    for unit, scale in (("s", 1.0), ("ms", 1e-3), ("us", 1e-6), ("ns", 1e-9)):
        if abs(v) >= scale:
            return f"{v / scale:.3g} {unit}"
    return f"{v / 1e-9:.3g} ns"


def _rows(doc: dict) -> list[list[str]]:
    routes, diff = doc["routes"], doc["max_state_difference"]
    comp = routes["compiled"]["seconds_per_run"]
    rows = []
    for name in ROUTES:
        r = routes[name]
        label = name + (f" ({r['runs']} runs)" if name == "compiled_batch" else "")
        if r.get("scaled"):
            label += f" [timed {r['steps_timed']} steps, scaled]"
        slower = "1" if name == "compiled" else (f"{r['seconds_per_run'] / comp:.3g}x" if name != "compiled_batch"
                                                 else f"{comp / r['seconds_per_run']:.3g}x faster")
        d = diff.get(name)
        rows.append([label, _fmt_s(r["seconds_per_run"]), _fmt_s(r["min_seconds_per_run"]),
                     _fmt_s(r["seconds_per_step"]), slower,
                     "-" if d is None else f"{d:.2g}"])
    return rows


_HEAD = ["route", "per run (median)", "per run (min)", "per step (median)", "vs compiled",
         "max abs state diff vs compiled"]


def render_table(doc: dict) -> str:
    """Plain-text table for stdout."""
    rows = [_HEAD] + _rows(doc)
    widths = [max(len(r[i]) for r in rows) for i in range(len(_HEAD))]
    lines = ["  ".join(c.ljust(w) for c, w in zip(r, widths)) for r in rows]
    lines.insert(1, "  ".join("-" * w for w in widths))
    t = doc["targets"]
    lines.append("")
    lines.append(f"{doc['scenario']}: {doc['steps']} steps of dt = {doc['dt']:g} s, "
                 f"{doc['instructions_per_step']} CasADi instructions per step")
    for key, label in (("speedup_vs_numpy", "speed-up vs numpy"),
                       ("speedup_vs_python_control", "speed-up vs python-control")):
        lines.append(f"{label}: {t[key]['measured']:.3g}x (target >= {t[key]['target']:g}x: "
                     f"{'met' if t[key]['met'] else 'MISSED'})")
    b = t["batch_seconds_per_step"]
    lines.append(f"batch per run-step: {_fmt_s(b['measured'])} (target <= {_fmt_s(b['target'])}: "
                 f"{'met' if b['met'] else 'MISSED'})")
    for key, label in (("batch_python_fraction", "Python around simulate_batch per run"),
                       ("metrics_fraction", "compute_metrics per run")):
        if key in t:
            lines.append(f"{label}: {t[key]['measured']:.1%} of the engine call (target < {t[key]['target']:.0%}: "
                         f"{'met' if t[key]['met'] else 'MISSED'})")
    lines.append(f"agreement: {'ok' if doc['agreement_ok'] else 'FAILED'} ("
                 + ", ".join(f"{k} {v['max_state_difference']:.2g} <= {v['tolerance']:g}"
                             for k, v in doc["agreement"].items()) + ")")
    lines += campaign_table(doc)
    return "\n".join(lines)


def metrics_lines(m: dict | None) -> list[str]:
    """The trajectory metrics' cost beside the engine call (:mod:`toolbox.studies.metrics_bench`)."""
    if not m:
        return []
    route = "the compiled kernel" if m["backend"] == "c" else "NumPy (no compiled kernel here)"
    out = []
    for key in ("single", "batched"):
        e = m[key]
        what = ("`compute_metrics()` after each `simulate()`" if key == "single" else
                f"`compute_metrics_batch(threads={e.get('threads', 1)})` of the results of a `simulate_batch()`")
        line = (f"* {what} ({route}; {e['repeats']} x {e['runs']} runs): "
                f"{_fmt_s(e['metrics_seconds_per_run'])} per run = {e['fraction_of_engine']:.1%} of its engine "
                f"call ({_fmt_s(e['engine_seconds_per_run'])} per run)")
        if "one_by_one_seconds_per_run" in e:
            line += (f"; one by one with `compute_metrics()` {_fmt_s(e['one_by_one_seconds_per_run'])} = "
                     f"{e['one_by_one_fraction_of_engine']:.1%}")
        line += (f"; NumPy, the definition, one by one {_fmt_s(e['numpy_seconds_per_run'])} = "
                 f"{e['numpy_fraction_of_engine']:.1%} ({e['speedup_vs_numpy']:.3g}x slower); same metrics "
                 f"(1e-12): {'yes' if e['agree_with_numpy'] else 'NO'}.")
        out.append(line)
    return out


def stepwise_lines(s: dict | None) -> list[str]:
    """One ``ctl.step`` call of the step-wise controllers (:mod:`toolbox.studies.stepwise_bench`)."""
    if not s:
        return []
    if "error" in s:
        return [f"* step-wise controllers not measured: {s['error']}"]
    out = [f"* `ctl.step(t, q, nu)` of `toolbox.make_controller(...)` from Python, replaying a `{s['scenario']}` run "
           f"(target <= {_fmt_s(s['target'])} for the compiled laws: "
           f"{'met' if s['met'] else 'MISSED'}, slowest {_fmt_s(s['measured'])}):"]
    for name, e in s["controllers"].items():
        if "law_seconds" in e:
            out.append(f"  * `{name}`: {_fmt_s(e['step_seconds'])} per call (best sample "
                       f"{_fmt_s(e['step_min_seconds'])}), of which the compiled law "
                       f"{_fmt_s(e['law_seconds'])} and Python around it {_fmt_s(e['python_seconds'])} (checks, "
                       f"weight sub-step, reference row, copies); one step of the C engine's whole closed loop: "
                       f"{_fmt_s(e['engine_step_seconds'])}")
        else:
            out.append(f"  * `{name}` (every {e['control_period']:g} s): {_fmt_s(e['step_seconds'])} per call, of "
                       f"which the solve {_fmt_s(e['solve_seconds'])} and Python around it "
                       f"{_fmt_s(e['python_seconds'])} (OCP parameters, warm-start shift, solver statistics)")
    return out


def mujoco_lines(s: dict | None) -> list[str]:
    """A 20 s closed loop around the MuJoCo contact plant (:mod:`toolbox.studies.mujoco_bench`)."""
    if not s:
        return []
    if "error" in s:
        return [f"* MuJoCo plant not measured: {s['error']}"]
    return [f"* `simulate(plant=\"mujoco\")`, `{s['controller']}` on `{s['scenario']}` over {s['horizon']:g} s "
            f"({s['mujoco_steps']} MuJoCo {s['mujoco_version']} steps of {s['mujoco_timestep']:g} s): "
            f"{_fmt_s(s['wall_seconds'])} per run ({s['realtime_factor']:.3g}x real time), of which the controller's "
            f"`ctl.step` {_fmt_s(s['controller_seconds'])} ({_fmt_s(s['controller_step_seconds'])} per call), the "
            f"plant's steps {_fmt_s(s['plant_seconds'])} and the measurements and contact signals "
            f"{_fmt_s(s['other_seconds'])}; MuJoCo's own `mj_step` in a bare loop {_fmt_s(s['mujoco_step_seconds'])} "
            f"per step, {_fmt_s(s['mujoco_bare_seconds'])} for the run's steps (the anchor); the project's engine "
            f"on the same run (no-slip plant) {_fmt_s(s['engine_seconds'])}."]


def render_markdown(doc: dict, cost: dict | None = None) -> str:
    """``bench.md`` (with the compute-cost section when ``cost``, the ``compute-cost.json`` document, is given)."""
    m = doc["machine"]
    out = [f"# Bench: the {doc['controller']} closed loop on `{doc['scenario']}`", "",
           f"{doc['steps']} steps of dt = {doc['dt']:g} s, robust term `{doc['robust']}` (epsilon = "
           f"{doc['epsilon']:g}); one step of the compiled loop is {doc['instructions_per_step']} CasADi "
           f"instructions. Measured {doc['started']} on {m['cpu_count']} CPUs ({m['cpu']}), load average "
           f"{m['loadavg']['before']} before / {m['loadavg']['after']} after; python {m['python']}, numpy "
           f"{m['numpy']}, casadi {m['casadi']}, control {m.get('control', '-')}.", "",
           "| " + " | ".join(_HEAD) + " |", "|" + "---|" * len(_HEAD)]
    out += ["| " + " | ".join(r) + " |" for r in _rows(doc)]
    out += ["", "## Targets (reported, not asserted)", "", "| target | measured | met |", "|---|---|---|"]
    t = doc["targets"]
    out.append(f"| speed-up vs numpy >= {t['speedup_vs_numpy']['target']:g}x | "
               f"{t['speedup_vs_numpy']['measured']:.3g}x | {'yes' if t['speedup_vs_numpy']['met'] else 'no'} |")
    out.append(f"| speed-up vs python-control >= {t['speedup_vs_python_control']['target']:g}x | "
               f"{t['speedup_vs_python_control']['measured']:.3g}x | "
               f"{'yes' if t['speedup_vs_python_control']['met'] else 'no'} |")
    out.append(f"| batch per run-step <= {_fmt_s(t['batch_seconds_per_step']['target'])} | "
               f"{_fmt_s(t['batch_seconds_per_step']['measured'])} | "
               f"{'yes' if t['batch_seconds_per_step']['met'] else 'no'} |")
    for key, label in (("batch_python_fraction", "Python around `simulate_batch()` per run, of its engine call"),
                       ("metrics_fraction", "`compute_metrics()` per run, of the engine call (worse of single "
                                            "and batched)")):
        if key in t:
            out.append(f"| {label} < {t[key]['target']:.0%} | {t[key]['measured']:.1%} | "
                       f"{'yes' if t[key]['met'] else 'no'} |")
    c = doc["routes"]["compiled"]
    b = doc["routes"]["compiled_batch"]
    out += ["", "## Where the compiled time goes", "",
            f"* `simulate()` ({c.get('engine', 'casadi')} engine) {_fmt_s(c['seconds_per_run'])} per run, "
            f"of which the engine call "
            f"{_fmt_s(c['call_seconds_per_run'])} ({_fmt_s(c['call_seconds_per_step'])} per step) and Python "
            f"around it {_fmt_s(c['python_seconds_per_run'])}.",
            f"* `simulate_batch()` of {b['runs']} runs ({b.get('engine', 'casadi')} engine): "
            f"{_fmt_s(b['seconds_per_step'])} per run-step, of which "
            f"the engine call {_fmt_s(b['call_seconds_per_step'])}; Python around it "
            f"{_fmt_s(b['python_seconds_per_run'])} per run.",
            f"* Speed-up of the engine call alone: {doc['speedup_call_only']['vs_numpy']:.3g}x vs numpy, "
            f"{doc['speedup_call_only']['vs_python_control']:.3g}x vs python-control."]
    out += metrics_lines(doc.get("metrics"))
    out += stepwise_lines(doc.get("stepwise"))
    out += mujoco_lines(doc.get("mujoco"))
    p = doc.get("profile") or {}
    if "error" in p:
        out.append(f"* profile not available: {p['error']}")
    elif p:
        out += _profile_lines(doc, p)
    out += campaign_markdown(doc)
    out += cost_markdown(cost)
    out += ["", "## Agreement (states x, y, theta, v, omega, W vs the compiled run)", "",
            "| route | horizon | max abs difference | tolerance | ok |", "|---|---|---|---|---|"]
    for k, v in doc["agreement"].items():
        out.append(f"| {k} | {v['horizon_s']:g} s | {v['max_state_difference']:.3g} | {v['tolerance']:g} | "
                   f"{'yes' if v['ok'] else 'no'} |")
    w = doc["warmup_s"]
    out += ["", "## Warm-up (excluded from the timings)", "",
            ", ".join(f"{k[:-2]}: {v:.3g} s" for k, v in w.items())
            + f"; set-up: numpy (lambdify) {doc['routes']['numpy']['setup_s']:.3g} s, python-control "
              f"{doc['routes']['python_control']['setup_s']:.3g} s.", "", "## Notes", ""]
    out += [f"* {n}" for n in doc["notes"]]
    out += ["", "Regenerate: `python -m toolbox bench --out reports/bench` (figures vary from run to run; "
            "`bench.json` has every sample).", ""]
    return "\n".join(out)


def _profile_lines(doc: dict, p: dict) -> list[str]:
    out = []
    eng = p.get("engines", {})
    if eng:
        out += ["", "### The two engines side by side (same step code; medians)", "",
                "| engine | simulate() per run | engine call per step | simulate_batch() per run-step | "
                "engine call per run-step |", "|---|---|---|---|---|"]
        for name, e in eng.items():
            s1, b1 = e["single"], e["batch"]
            out.append(f"| {name} | {_fmt_s(s1['seconds_per_run'])} (min {_fmt_s(s1['min_seconds_per_run'])}) | "
                       f"{_fmt_s(s1['call_seconds_per_step'])} | {_fmt_s(b1['seconds_per_step'])} (min "
                       f"{_fmt_s(b1['min_seconds_per_step'])}) | {_fmt_s(b1['call_seconds_per_step'])} |")
        if "c" in eng and "casadi" in eng:
            out += ["", f"C engine vs CasADi engine: {eng['casadi']['single']['seconds_per_run'] / eng['c']['single']['seconds_per_run']:.2g}x "
                    f"faster for one run, {eng['casadi']['batch']['seconds_per_step'] / eng['c']['batch']['seconds_per_step']:.2g}x "
                    f"for a batch of {eng['c']['batch']['runs']} in {eng['c']['batch']['threads']} threads.", ""]
    ct = p.get("c_threads", {})
    if ct:
        out.append("* the C engine's batch call alone: " + ", ".join(
            f"{k.replace('_', ' ')}: {_fmt_s(v['seconds_per_step'])} per run-step (min "
            f"{_fmt_s(v['min_seconds_per_step'])})" for k, v in ct.items()) + ".")
    out.append(f"* CasADi engine: one compiled {p['block_steps']}-step block called alone: "
               f"{_fmt_s(p['block_call']['seconds_per_step'])} per step (min "
               f"{_fmt_s(p['block_call']['min_seconds_per_step'])}); the whole-run call (blocks chained by an "
               f"unrolled mapaccum): {_fmt_s(p['run_call']['seconds_per_step'])} per step (min "
               f"{_fmt_s(p['run_call']['min_seconds_per_step'])}).")
    core = p.get("batch_core_seconds_per_step", {})
    out.append(f"* CasADi engine: `run_batch` alone ({doc['routes']['compiled_batch']['runs']} runs; no validation, "
               "no result objects): " + ", ".join(f"{k.replace('_', ' ')}: {_fmt_s(v['seconds_per_step'])} per "
                                                 f"run-step (min {_fmt_s(v['min_seconds_per_step'])})"
                                                 for k, v in core.items()) + ".")
    s = p.get("compiled_robust_sign")
    if s:
        out.append(f"* `simulate()` with the `sign` robust term: {_fmt_s(s['seconds_per_run'])} per run "
                   f"({s['instructions_per_step']} instructions per step).")
    return out


_CAMPAIGN_ROUTES = (("c_batch", "scalar C engine, batch call (trajectories stored)"),
                    ("lanes", "campaign engine: AVX2 lanes, metrics accumulated"),
                    ("scalar_lanes", "campaign driver, scalar step (fallback without AVX2)"),
                    ("numba", "Numba @njit loop of the same step (IAE accumulated)"),
                    ("simulate_metrics", "simulate_metrics() (binding each variation + lanes)"))


def _campaign_rows(c: dict) -> list[list[str]]:
    lanes = c["routes"]["lanes"]["seconds_per_step"]
    rows = []
    for key, label in _CAMPAIGN_ROUTES:
        r = c["routes"].get(key, {})
        if "seconds_per_step" not in r:
            rows.append([label, r.get("message", "not run"), "-", "-"])
            continue
        if key == "lanes":
            label += f" ({r.get('lanes', '?')} runs per register)"
        rows.append([label, _fmt_s(r["seconds_per_step"]), _fmt_s(r["min_seconds_per_step"]),
                     "1" if key == "lanes" else f"{r['seconds_per_step'] / lanes:.3g}x"])
    return rows


_CAMPAIGN_HEAD = ["route", "per run-step (median)", "per run-step (min)", "time vs campaign engine"]


def _load(c: dict) -> str:
    load = c.get("loadavg", {})
    return f"load average {load.get('before')} before / {load.get('after')} after"


def campaign_table(doc: dict) -> list[str]:
    """The campaign section's lines of :func:`render_table` (none without the section)."""
    c = doc.get("campaign") or {}
    if not c:
        return []
    if "error" in c:
        return ["", f"campaign section not available: {c['error']}"]
    rows = [_CAMPAIGN_HEAD] + _campaign_rows(c)
    widths = [max(len(r[i]) for r in rows) for i in range(len(_CAMPAIGN_HEAD))]
    lines = ["", f"campaign engines ({c['runs']} runs x {c['rows_per_run']} rows, {c['threads']} threads; "
             f"{_load(c)}):"]
    lines += ["  ".join(col.ljust(w) for col, w in zip(r, widths)) for r in rows]
    lines.insert(3, "  ".join("-" * w for w in widths))
    for key, t in c.get("targets", {}).items():
        shown, relation, target = _target_parts(key, t)
        lines.append(f"{key}: {shown} (target {relation} {target}: {'met' if t['met'] else 'MISSED'})")
    lines += floor_lines(c.get("floor"))
    return lines


def _target_parts(key: str, t: dict) -> tuple[str, str, str]:
    """(measured, relation, target) of a campaign target, in its unit: seconds per step and MiB are
    upper bounds, ratios (``x``) lower bounds."""
    if key.endswith("seconds_per_step"):
        return _fmt_s(t["measured"]), "<=", _fmt_s(t["target"])
    if key.endswith("_MiB"):
        return f"{t['measured']:.1f} MiB", "<=", f"{t['target']:g} MiB"
    if key.endswith("_over_local"):  # a slow-down ratio: an upper bound
        return f"{t['measured']:.3g}x", "<=", f"{t['target']:g}x"
    return f"{t['measured']:.3g}x", ">=", f"{t['target']:g}x"


def campaign_markdown(doc: dict) -> list[str]:
    """The campaign section of ``bench.md`` (none without it)."""
    c = doc.get("campaign") or {}
    if not c:
        return []
    if "error" in c:
        return ["", "## Campaign engines", "", f"Not available: {c['error']}"]
    out = ["", "## Campaign engines (metrics only), side by side", "",
           f"{c['runs']} runs of {c['rows_per_run']} rows (`{c['step_function']}`), {c['threads']} threads, "
           f"{_load(c)}. Engine calls alone; seconds per run-step = call / (runs x rows).", "",
           "| " + " | ".join(_CAMPAIGN_HEAD) + " |", "|" + "---|" * len(_CAMPAIGN_HEAD)]
    out += ["| " + " | ".join(r) + " |" for r in _campaign_rows(c)]
    rpm = c.get("runs_per_minute", {})
    out += ["", f"* Runs per minute of this scenario: {rpm.get('lanes_call', 0):,.0f} (engine call), "
            f"{rpm.get('simulate_metrics', 0):,.0f} (`simulate_metrics`, Python binding included: "
            f"{_fmt_s(c['routes']['simulate_metrics'].get('python_seconds_per_run'))} per run)."]
    for key, t in c.get("targets", {}).items():
        shown, relation, target = _target_parts(key, t)
        out.append(f"* Target {key}: {relation} {target}; measured {shown} ({'met' if t['met'] else 'missed'}).")
    ag = c.get("agreement", {})
    out.append("* Agreement of the IAE with the scalar driver (max relative difference): "
               + ", ".join(f"{k.replace('_iae_max_rel', '')} {v:.2g}" for k, v in ag.items()) + ".")
    mem = c.get("memory", [])
    if mem:
        out += ["", "Peak memory of metrics-only campaigns (`simulate_metrics`, each in a fresh interpreter; "
                "growth of the peak resident set after loading the engine; tracemalloc peak where measured):", "",
                "| runs | T | peak RSS growth | tracemalloc peak | seconds |", "|---|---|---|---|---|"]
        for m in mem:
            if "error" in m:
                out.append(f"| {m['runs']} | {m['T']:g} s | error: {m['error']} | - | - |")
                continue
            tm = m.get("tracemalloc_peak_bytes")
            out.append(f"| {m['runs']} | {m['T']:g} s | {m['peak_rss_growth_bytes'] / 2**20:.1f} MiB | "
                       f"{'-' if tm is None else f'{tm / 2**20:.1f} MiB'} | {m['seconds']:.3g} |")
    out += _campaign_memory_markdown(c.get("campaign_memory"))
    out += _dask_markdown(c.get("dask"))
    out += floor_markdown(c.get("floor"))
    return out


def _dask_markdown(d: dict | None) -> list[str]:
    """The Dask-vs-local-threads lines of ``bench.md`` (none when not measured)."""
    if not d:
        return []
    if "error" in d:
        return ["", f"Dask against local threads: not measured ({d['error']})."]
    loc, dsk = d["routes"]["local"], d["routes"]["dask"]
    return ["", f"Dask against local threads, `run_campaign` of {d['runs']:,} runs of the 20 s line (`nn`), "
            f"side by side, alternating ({_load(d)}):", "",
            f"* local threads (1 task at a time, {loc['threads']} engine threads): "
            + ", ".join(f"{x:.2f} s" for x in loc["seconds"]),
            f"* `LocalCluster`, {dsk['workers']} workers x {dsk['threads']} engine thread: "
            + ", ".join(f"{x:.2f} s" for x in dsk["seconds"]),
            "* Dask / local per pair: " + ", ".join(f"{r:.3f}" for r in d["ratios_dask_over_local"])
            + f" (median {d['ratio_median']:.3f}); tables bit-identical: {'yes' if d['bit_identical'] else 'NO'}."]


#: issue 11: a metrics-only campaign of 10^6 runs peaks at <= 300 MB (the whole process)
CAMPAIGN_MEMORY_TARGET_MIB = 300.0


def _campaign_memory_markdown(cm: dict | None) -> list[str]:
    """The ``run_campaign`` peak-memory table of ``bench.md`` (none when not measured)."""
    if not cm or not cm.get("probes"):
        return []
    out = ["", "Peak memory of `run_campaign` (metrics only, no files written; the whole process in a fresh "
           "interpreter: its VmHWM, interpreter and libraries included; line scenario cut to a short T, `nn`):", "",
           "| runs | rows | T | peak RSS | after loading the engine | seconds |", "|---|---|---|---|---|---|"]
    for p in cm["probes"]:
        if "error" in p:
            out.append(f"| {p['runs']:,} | - | {p['T']:g} s | error: {p['error']} | - | - |")
            continue
        out.append(f"| {p['runs']:,} | {p['rows']:,} | {p['T']:g} s | {p['peak_MiB']:.1f} MiB | "
                   f"{p['baseline_MiB']:.1f} MiB | {p['seconds']:.3g} |")
    largest = cm.get("largest") or {}
    if "peak_MiB" in largest:
        met = largest["peak_MiB"] <= CAMPAIGN_MEMORY_TARGET_MIB
        out.append(f"* Target: <= {CAMPAIGN_MEMORY_TARGET_MIB:g} MiB at {largest['runs']:,} runs; measured "
                   f"{largest['peak_MiB']:.1f} MiB ({'met' if met else 'missed'}).")
    if cm.get("MiB_per_1e5_rows") is not None:
        out.append(f"* Growth: {cm['MiB_per_1e5_rows']:.1f} MiB per 10^5 rows (between the two probes). Writing "
                   "the table (Parquet, CSV, report) is not part of this figure.")
    return out


def bench_outputs(out, *, flag: str = "--out"):
    """The :class:`~toolbox.core.outputs.OutputSet` of the bench in ``out`` (check it before measuring)."""
    from toolbox.core.outputs import OutputSet  # noqa: PLC0415

    return OutputSet(out, files=OWNED_FILES, flag=flag)


def write_outputs(doc: dict, out, cost: dict | None = None) -> tuple[Path, Path]:
    """``bench.json`` and ``bench.md`` in ``out`` (a folder or a checked :func:`bench_outputs`), as a pair;
    with ``cost`` (the compute-cost document) ``compute-cost.json`` too, in the same set."""
    from toolbox.core.jsonio import dumps  # noqa: PLC0415
    from toolbox.core.outputs import OutputSet  # noqa: PLC0415

    outputs = out if isinstance(out, OutputSet) else bench_outputs(out)
    with outputs.check().staging() as stage:
        if cost is not None:
            stage.write_text(COST_FILE, dumps(cost, indent=1) + "\n")
        stage.write_text("bench.json", dumps(doc, indent=1) + "\n")
        stage.write_text("bench.md", render_markdown(doc, cost))
    return outputs.out / "bench.json", outputs.out / "bench.md"


def write_cost(cost: dict, out) -> Path:
    """``compute-cost.json`` alone in ``out`` (``bench --only-cost``: bench.json and bench.md are left as
    they are)."""
    from toolbox.core.jsonio import dumps  # noqa: PLC0415
    from toolbox.core.outputs import OutputSet  # noqa: PLC0415

    outputs = out if isinstance(out, OutputSet) else bench_outputs(out)
    with outputs.check().staging() as stage:
        stage.write_text(COST_FILE, dumps(cost, indent=1) + "\n")
    return outputs.out / COST_FILE


# --------------------------------------------------------------------------- compute cost per control step

COST_HEAD = ["controller", "kind", "engine", "per control step (median)", "p10 - p90", "min", "instructions",
             "flops", "sin/cos/tanh/exp"]


def _ns(v) -> str:
    return "-" if v is None else _fmt_s(float(v) * 1e-9)


def cost_rows(cost: dict) -> list[list[str]]:
    """One row per controller of the compute-cost document (:data:`COST_HEAD`)."""
    rows = []
    for r in cost.get("rows", []):
        lib = r.get("library_calls") or {}
        libs = "/".join(str(lib.get(k, 0)) for k in ("sin", "cos", "tanh", "exp")) if lib else "-"
        rows.append([r["controller"], r["kind"], r["engine"], _ns(r["ns_median"]),
                     f"{_ns(r['ns_p10'])} - {_ns(r['ns_p90'])}", _ns(r["ns_min"]),
                     "-" if r.get("n_instructions") is None else str(r["n_instructions"]),
                     "-" if r.get("flops") is None else str(r["flops"]), libs])
    return rows


def _cost_machine(cost: dict) -> str:
    m = cost.get("machine", {})
    load = m.get("loadavg", {})
    return (f"measured {cost.get('measured')} on {m.get('cpu_count')} CPUs ({m.get('cpu')}), {m.get('gcc')}, "
            f"load average {load.get('before')} before / {load.get('after')} after")


def cost_table(cost: dict | None) -> list[str]:
    """The compute-cost lines of the printed table (none without it)."""
    if not cost:
        return []
    rows = [COST_HEAD] + cost_rows(cost)
    widths = [max(len(r[i]) for r in rows) for i in range(len(COST_HEAD))]
    lines = ["", f"compute cost per control step ({_cost_machine(cost)}):"]
    lines += ["  ".join(col.ljust(w) for col, w in zip(r, widths)) for r in rows]
    lines.insert(3, "  ".join("-" * w for w in widths))
    lines += [f"{e['controller']}: not measured ({e['error']})" for e in cost.get("errors", [])]
    return lines


def cost_markdown(cost: dict | None) -> list[str]:
    """The compute-cost section of ``bench.md`` (none without it)."""
    if not cost:
        return []
    st = cost.get("settings", {})
    out = ["", "## Compute cost per control step", "",
           f"Every controller of the registry, {_cost_machine(cost)}. Step laws: the law alone, CasADi-generated C "
           f"compiled with `{' '.join(st.get('cflags', []))}`, timed in a C loop of its own "
           f"({st.get('calls')} calls per sample, {st.get('repeats')} samples; inputs from each controller's run "
           f"of `{st.get('scenario')}` at t = {st.get('t_state')} s). Solver laws: the solve time of each control "
           "step of a closed-loop run. Written to `compute-cost.json` (the study's `--cost` input).", "",
           "| " + " | ".join(COST_HEAD) + " |", "|" + "---|" * len(COST_HEAD)]
    out += ["| " + " | ".join(r) + " |" for r in cost_rows(cost)]
    solver = [r for r in cost.get("rows", []) if r.get("engine") == "solver"]
    for r in solver:
        out.append(f"* `{r['controller']}`: p99 {_ns(r.get('ns_p99'))}, max {_ns(r['ns_max'])} per solve; "
                   f"iterations median {r.get('iterations_median')}, max {r.get('iterations_max')}; "
                   f"{r.get('failures')} failed solves of {r.get('control_steps')}.")
    for e in cost.get("errors", []):
        out.append(f"* `{e['controller']}`: not measured ({e['error']}).")
    out += [""] + [f"* {n}" for n in cost.get("notes", [])]
    return out
