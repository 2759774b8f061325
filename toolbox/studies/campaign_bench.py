"""The bench's campaign section: the engines of a metrics-only campaign side by side, in one run.

Same scenario, controller, robust term, ``batch_runs`` variations (initial poses, as the
batch route of :mod:`toolbox.studies.bench`) and ``threads`` for every route; wall clock,
medians (and minima) of ``repeats`` calls after a warm-up call, seconds per run-step
(call time / (runs x rows), rows = N + 1):

``c_batch``       the scalar C engine's batch call (:class:`toolbox.sim.cloop.LoopLibrary`, every
                  output row of every run stored: the trajectories ``simulate_batch`` returns)
``lanes``         the campaign engine's call (:class:`toolbox.sim.cloop.MetricsLibrary`: 4 runs per
                  AVX2 register, metrics accumulated, no trajectory)
``scalar_lanes``  the same driver with the scalar generated step (the fallback without AVX2)
``numba``         a ``numba.njit(parallel=True)`` loop of the same step
                  (:mod:`toolbox.studies.numba_loop`, IAE accumulated, no trajectory);
                  "numba not installed" when the optional ``bench`` extra is absent
``simulate_metrics``  the public call (:func:`toolbox.analysis.streaming.simulate_metrics`): binding
                  each variation (a validated scenario copy) + the lane engine

Ratios ``c_batch / lanes`` and ``numba / lanes`` (> 1: the campaign engine is faster), runs
per minute of the scenario, the targets of issue 11 (reported, not asserted:
:data:`CAMPAIGN_TARGETS`), the agreement of the engines' IAE with the scalar driver's,
and the peak memory of metrics-only campaigns of growing size (:func:`memory_probe`, each
in a fresh interpreter), and of ``run_campaign`` itself at the largest of them and 10x it
(:func:`campaign_memory`: 10^5 and 10^6 runs with the bench's defaults; issue 11's target
is <= 300 MiB at 10^6), and a Dask ``LocalCluster`` of two workers against the local threads on
the same 10^4-run campaign (:func:`dask_versus_local`; target: within 15 %), and the engine against the floor of its own
step and a hand-vectorised C peer (:mod:`toolbox.studies.floor_bench`, under ``floor``).  The machine's load
(``os.getloadavg``) before and after.
"""
from __future__ import annotations

import json
import os
import statistics
import subprocess
import sys
import time
from typing import Any

import numpy as np

__all__ = ["CAMPAIGN_TARGETS", "TRACE_RUNS", "campaign_routes", "memory_probe", "campaign_memory_probe",
           "campaign_memory", "dask_versus_local"]

#: issue 11's figures (not asserted): the campaign engine's call per run-step, its lead on Numba,
#: and the peak resident set of a 10^6-run metrics-only campaign (run_campaign, in its own process)
CAMPAIGN_TARGETS = {"lanes_seconds_per_step": 100e-9, "numba_over_lanes": 1.5, "campaign_peak_MiB": 300.0,
                    "dask_over_local": 1.15}


def _loadavg():
    try:
        return [round(v, 2) for v in os.getloadavg()]
    except OSError:  # pragma: no cover
        return None


def _inputs(settings, scn):
    """The prepared runs of the bench's batch variations: (prep, lay, X0, C, U, EV, cols, k_half)."""
    from toolbox.sim import simulate as S
    from toolbox.analysis import streaming as ST
    from toolbox.sim.integrator import layout
    from toolbox.studies.bench import batch_variations

    options = {"robust": settings.robust, "epsilon": settings.epsilon, "lyapunov": False}
    ctx = ST._Context(scn, settings.controller, options)
    groups, problems = ctx.bind(batch_variations(scn, settings.batch_runs), 0, settings.batch_runs,
                                ST._shared_signature)
    if ctx.problems or problems or len(groups) != 1:  # pragma: no cover - the batch variations share a stream
        raise RuntimeError(f"bench campaign: unexpected variations ({ctx.problems + problems}, {len(groups)} groups)")
    _, preps = groups[0]
    first = preps[0]
    lay = layout(first.plan, first.options.cinfo, first.options.pinfo)
    consts = [S._constants(p, lay) for p in preps]
    X0 = np.stack([x for x, _ in consts])
    C = np.stack([c for _, c in consts])
    U = S._stream(first.scenario, first.hold_every)
    t = first.scenario.time_grid()
    N = first.scenario.n_steps
    tol = 1e-9 * (t[-1] / N)
    EV = np.array([ST._event_rows(p.scenario, t, tol) for p in preps], dtype=np.int64)
    counted = np.flatnonzero(t[:-1] >= t[-1] / 2 - tol)
    return first, X0, C, U, EV, ST._columns(lay), int(counted[0]), options


def _timed(fn, repeats: int, per: float) -> dict:
    fn()  # warm-up
    samples = []
    out = None
    for _ in range(repeats):
        t0 = time.perf_counter()
        out = fn()
        samples.append(time.perf_counter() - t0)
    return {"seconds_per_step": statistics.median(samples) / per, "min_seconds_per_step": min(samples) / per,
            "samples_s": [round(s, 6) for s in samples]}, out


def dask_versus_local(runs: int = 10_000, *, pairs: int = 2, say=lambda msg: None) -> dict[str, Any]:
    """``run_campaign`` of ``runs`` samples of the 20 s line under ``nn`` (mass and initial x drawn),
    local threads (one task at a time, 2 engine threads) against a ``dask.distributed.LocalCluster``
    of 2 workers (1 engine thread each), side by side, ``pairs`` times alternating, after a warm-up
    that compiles/loads the engine; the tables must be bit-identical.  Issue 11's target: Dask
    within 15 % of the local threads."""
    from toolbox.studies import campaign as C  # noqa: PLC0415

    try:
        import dask.distributed  # noqa: F401, PLC0415
    except ImportError:
        return {"error": "dask.distributed not installed (the cluster extra)"}
    spec = {"name": "dask-vs-local", "scenario": "line", "controllers": ["nn"],
            "sample": {"method": "sobol", "seed": 7, "runs": runs, "chunk": 256},
            "vary": {"mass": {"keys": ["params.m"], "dist": "uniform", "low": 0.7, "high": 1.3, "mode": "scale"},
                     "initial.x": {"dist": "uniform", "low": -0.2, "high": 0.2, "mode": "offset"}}}
    C.run_campaign(C.load_spec({**spec, "sample": {**spec["sample"], "runs": 8}}))
    routes = {"local": {"scheduler": "local", "workers": 1, "threads": 2},
              "dask": {"scheduler": "dask", "workers": 2, "threads": 1}}
    seconds: dict[str, list[float]] = {k: [] for k in routes}
    ref, identical = None, True
    load_before = _loadavg()
    for _ in range(pairs):
        for name, kw in routes.items():
            say(f"campaign: {runs} runs, {name}")
            t0 = time.perf_counter()
            res = C.run_campaign(C.load_spec(spec), **kw)
            seconds[name].append(time.perf_counter() - t0)
            iae = np.asarray(res.columns["iae_position"])
            identical = identical and (ref is None or np.array_equal(iae, ref))
            ref = iae if ref is None else ref
    ratios = [d / loc for d, loc in zip(seconds["dask"], seconds["local"])]
    return {"runs": runs, "routes": {k: {**routes[k], "seconds": seconds[k]} for k in routes},
            "ratios_dask_over_local": ratios, "ratio_median": statistics.median(ratios),
            "bit_identical": bool(identical), "loadavg": {"before": load_before, "after": _loadavg()}}


def campaign_routes(settings, scn, *, repeats: int = 5, memory_runs: tuple[int, ...] = (10_000, 100_000),
                    memory_T: float = 0.02, numba: bool = True, dask_runs: int = 0,
                    progress=None) -> dict[str, Any]:
    """Every route of the module docstring on ``settings`` (a :class:`~toolbox.studies.bench.BenchSettings`)."""
    from toolbox.sim.steps import loop_function, metrics_function, symbolic_step
    from toolbox.analysis.streaming import simulate_metrics
    from toolbox.studies.bench import batch_variations
    from toolbox.studies.numba_loop import NumbaLoop, numba_available

    say = progress or (lambda msg: None)
    load_before = _loadavg()
    prep, X0, C, U, EV, cols, k_half, options = _inputs(settings, scn)
    R, th, rows, N, dt = X0.shape[0], settings.threads, U.shape[0], scn.n_steps, scn.dt
    per = R * rows
    routes: dict[str, Any] = {}
    lib, meta = metrics_function(prep.plan, prep.controller)
    scalar, _ = metrics_function(prep.plan, prep.controller, lanes=False)
    loop, _ = loop_function(prep.plan, prep.controller)
    say(f"campaign: scalar C batch call ({R} runs, trajectories stored)")
    routes["c_batch"], _ = _timed(lambda: loop.run(X0, C, U, th), repeats, per)
    say(f"campaign: lane engine call ({lib.lanes} runs per register, metrics only)")
    routes["lanes"], out_lanes = _timed(lambda: lib.run(X0, C, U, EV, cols, dt, k_half, th), repeats, per)
    routes["lanes"]["lanes"] = lib.lanes
    routes["lanes"]["fallback"] = meta.get("lane_fallback", "")
    say("campaign: scalar driver call (the fallback without AVX2)")
    routes["scalar_lanes"], out_scalar = _timed(lambda: scalar.run(X0, C, U, EV, cols, dt, k_half, th),
                                                max(1, repeats // 2), per)
    variations = batch_variations(scn, R)
    say("campaign: simulate_metrics (binding + lane engine)")
    routes["simulate_metrics"], _ = _timed(
        lambda: simulate_metrics(scenario=scn, controller=settings.controller, variations=variations, threads=th,
                                 **options), repeats, per)
    routes["simulate_metrics"]["python_seconds_per_run"] = (
        (routes["simulate_metrics"]["seconds_per_step"] - routes["lanes"]["seconds_per_step"]) * rows)
    iae = out_scalar[:, 1]
    agreement = {"lanes_iae_max_rel": float(np.max(np.abs(out_lanes[:, 1] - iae) / np.abs(iae)))}
    if numba and numba_available():
        say("campaign: Numba loop (compile, then time)")
        import numba as nb

        nl = NumbaLoop(symbolic_step(prep.plan, prep.controller), th)
        nl.run(X0[:1], C[:1], U[:2], EV[:1], cols, dt)
        routes["numba"], out_numba = _timed(lambda: nl.run(X0, C, U, EV, cols, dt), repeats, per)
        routes["numba"].update(compile_s=round(nl.compile_s, 3), threads=nl.threads, numba=nb.__version__)
        agreement["numba_iae_max_rel"] = float(np.max(np.abs(out_numba[:, 0] - iae) / np.abs(iae)))
    else:
        routes["numba"] = {"available": False, "message": "numba not installed (pip install 'nhbot[bench]')"
                           if not numba_available() else "not run"}
    lanes_step = routes["lanes"]["seconds_per_step"]
    ratios = {"c_batch_over_lanes": routes["c_batch"]["seconds_per_step"] / lanes_step,
              "scalar_lanes_over_lanes": routes["scalar_lanes"]["seconds_per_step"] / lanes_step}
    if "seconds_per_step" in routes["numba"]:
        ratios["numba_over_lanes"] = routes["numba"]["seconds_per_step"] / lanes_step
    targets = {"lanes_seconds_per_step": {"target": CAMPAIGN_TARGETS["lanes_seconds_per_step"],
                                          "measured": lanes_step,
                                          "met": lanes_step <= CAMPAIGN_TARGETS["lanes_seconds_per_step"]}}
    if "numba_over_lanes" in ratios:
        targets["numba_over_lanes"] = {"target": CAMPAIGN_TARGETS["numba_over_lanes"],
                                       "measured": ratios["numba_over_lanes"],
                                       "met": ratios["numba_over_lanes"] >= CAMPAIGN_TARGETS["numba_over_lanes"]}
    from toolbox.studies.floor_bench import floor_routes

    try:
        floor = floor_routes(settings, scn, repeats=repeats, progress=say)
    except Exception as exc:  # noqa: BLE001 - optional like the others: the bench reports why it is missing
        floor = {"error": f"{type(exc).__name__}: {exc}"}
    campaign_mem = campaign_memory(memory_runs, memory_T, say) if memory_runs else None
    dask_cmp = dask_versus_local(dask_runs, say=say) if dask_runs else None
    if dask_cmp is not None and "ratio_median" in dask_cmp:
        targets["dask_over_local"] = {"target": CAMPAIGN_TARGETS["dask_over_local"],
                                      "measured": dask_cmp["ratio_median"], "runs": dask_runs,
                                      "met": dask_cmp["ratio_median"] <= CAMPAIGN_TARGETS["dask_over_local"]}
    if campaign_mem is not None and "peak_MiB" in campaign_mem.get("largest", {}):
        targets["campaign_peak_MiB"] = {"target": CAMPAIGN_TARGETS["campaign_peak_MiB"],
                                        "measured": campaign_mem["largest"]["peak_MiB"],
                                        "runs": campaign_mem["largest"]["runs"],
                                        "met": campaign_mem["largest"]["peak_MiB"] <= CAMPAIGN_TARGETS["campaign_peak_MiB"]}
    memory = []
    for n in memory_runs:
        say(f"campaign: peak memory of a metrics-only campaign of {n} runs (T = {memory_T:g} s)")
        memory.append(memory_probe(n, memory_T, settings))
    if memory_runs:
        say(f"campaign: peak memory, {memory_runs[0]} runs of 10 x T")
        memory.append(memory_probe(memory_runs[0], 10 * memory_T, settings))
    return {"runs": R, "threads": th, "rows_per_run": rows, "steps": N, "routes": routes, "ratios": ratios,
            "runs_per_minute": {"lanes_call": 60.0 / (lanes_step * rows),
                                "simulate_metrics": 60.0 / (routes["simulate_metrics"]["seconds_per_step"] * rows)},
            "targets": targets, "agreement": agreement, "memory": memory, "campaign_memory": campaign_mem,
            "dask": dask_cmp, "floor": floor,
            "step_function": prep.plan.name,
            "loadavg": {"before": load_before, "after": _loadavg()}}


_CHILD = r"""
import json, sys, time, tracemalloc
from toolbox.model.scenario import load_scenario
from toolbox.analysis.streaming import simulate_metrics
n, T, controller, robust, epsilon, scenario = int(sys.argv[1]), float(sys.argv[2]), sys.argv[3], sys.argv[4], float(sys.argv[5]), sys.argv[6]
trace = sys.argv[7] == "1"
def hwm():  # peak resident set of this process (VmHWM; ru_maxrss would include the parent's peak before exec)
    for line in open("/proc/self/status"):
        if line.startswith("VmHWM:"):
            return int(line.split()[1]) * 1024
scn = load_scenario(scenario)
over = {"T": T}  # the events move to T / 2 (they must fall within the run)
if scn.friction is not None and scn.friction.step is not None:
    over["friction.step.time"] = T / 2
if scn.payload is not None:
    over["payload.time"] = T / 2
opts = dict(robust=robust, epsilon=epsilon, lyapunov=False, overrides=over)
simulate_metrics(scenario=scenario, controller=controller, variations=[{}] * 4, **opts)  # load the engine
base = hwm()
variations = [{"initial.x": 2.0 + 1e-6 * (i % 1000)} for i in range(n)]
if trace:
    tracemalloc.start()
t0 = time.perf_counter()
out = simulate_metrics(scenario=scenario, controller=controller, variations=variations, **opts)
wall = time.perf_counter() - t0
peak = tracemalloc.get_traced_memory()[1] if trace else None
rss = hwm()
print(json.dumps({"runs": n, "T": T, "tracemalloc_peak_bytes": peak, "peak_rss_growth_bytes": rss - base,
                  "peak_rss_bytes": rss, "seconds": wall, "tracemalloc": trace,
                  "diverged": int(out["diverged"].sum())}))
"""

#: above this many runs the probe measures the resident set only (tracemalloc slows the binding of
#: each variation ~10x: 10^4 runs took 107 s under it on the shared machine, against ~10 s)
TRACE_RUNS = 2_000


def memory_probe(runs: int, T: float, settings) -> dict:
    """Peak memory of ``simulate_metrics`` over ``runs`` variations of ``settings.scenario`` cut
    to ``T`` seconds (its events moved to ``T / 2``), in a fresh interpreter: the growth of the
    peak resident set (``VmHWM``) over the process after loading the engine, and, up to
    :data:`TRACE_RUNS` runs, the ``tracemalloc`` peak of the call (Python and NumPy
    allocations, including the variations' list)."""
    from pathlib import Path

    root = Path(__file__).resolve().parents[2]
    env = {**os.environ, "PYTHONPATH": os.pathsep.join(filter(None, [str(root), os.environ.get("PYTHONPATH")]))}
    scenario = settings.scenario if isinstance(settings.scenario, str) else str(settings.scenario)
    proc = subprocess.run([sys.executable, "-c", _CHILD, str(runs), repr(float(T)), settings.controller,
                           settings.robust, repr(float(settings.epsilon)), scenario, "1" if runs <= TRACE_RUNS else "0"],
                          capture_output=True, text=True, env=env, timeout=3600)
    if proc.returncode != 0:
        return {"runs": runs, "T": T, "error": proc.stderr.strip().splitlines()[-1] if proc.stderr.strip()
                else f"exit {proc.returncode}"}
    return json.loads(proc.stdout.strip().splitlines()[-1])


_CAMPAIGN_CHILD = r"""
import json, sys, time
from toolbox.studies import campaign as C
n, T = int(sys.argv[1]), float(sys.argv[2])
def hwm():  # peak resident set of this process, bytes (VmHWM; ru_maxrss would include the forking parent's peak)
    for line in open("/proc/self/status"):
        if line.startswith("VmHWM:"):
            return int(line.split()[1]) * 1024
spec = {"name": "memory", "scenario": "line", "controllers": ["nn"],
        "sample": {"method": "random", "seed": 1, "runs": n, "chunk": 2048},
        "vary": {"T": {"dist": "fixed", "value": T}, "friction.step.time": {"dist": "fixed", "value": T / 2},
                 "mass": {"keys": ["params.m"], "dist": "uniform", "low": 0.7, "high": 1.3, "mode": "scale"},
                 "initial.x": {"dist": "uniform", "low": -0.2, "high": 0.2, "mode": "offset"}}}
C.run_campaign(C.load_spec({**spec, "sample": {**spec["sample"], "runs": 4}}))  # load the engine
base = hwm()
t0 = time.perf_counter()
res = C.run_campaign(C.load_spec(spec))
wall = time.perf_counter() - t0
peak = hwm()
print(json.dumps({"runs": n, "T": T, "rows": res.n_rows, "seconds": wall, "baseline_bytes": base, "peak_rss_bytes": peak,
                  "diverged": int(res.columns["diverged"].sum())}))
"""


def campaign_memory_probe(runs: int, T: float) -> dict:
    """Peak resident set of ``run_campaign`` (metrics only, no files) of ``runs`` samples of the
    line scenario cut to ``T`` seconds under ``nn``, in a fresh interpreter: its ``VmHWM`` (the
    whole process: interpreter, NumPy/CasADi/SciPy, the compiled engine, the table), and the
    baseline after a 4-run campaign loaded the engine; MiB = 2^20 bytes."""
    from pathlib import Path

    root = Path(__file__).resolve().parents[2]
    env = {**os.environ, "PYTHONPATH": os.pathsep.join(filter(None, [str(root), os.environ.get("PYTHONPATH")]))}
    proc = subprocess.run([sys.executable, "-c", _CAMPAIGN_CHILD, str(runs), repr(float(T))], capture_output=True,
                          text=True, env=env, timeout=7200)
    if proc.returncode != 0:
        return {"runs": runs, "T": T, "error": proc.stderr.strip().splitlines()[-1] if proc.stderr.strip()
                else f"exit {proc.returncode}"}
    out = json.loads(proc.stdout.strip().splitlines()[-1])
    out["peak_MiB"] = out["peak_rss_bytes"] / 2 ** 20
    out["baseline_MiB"] = out["baseline_bytes"] / 2 ** 20
    return out


def campaign_memory(memory_runs, T: float, say=lambda msg: None) -> dict:
    """:func:`campaign_memory_probe` at the largest of ``memory_runs`` and at 10x it (the bench's
    defaults: 10^5 and 10^6 runs), and the growth of the peak per 10^5 rows between the two."""
    top = max(memory_runs)
    probes = []
    for n in (top, 10 * top):
        say(f"campaign: peak memory of run_campaign with {n} runs (T = {T:g} s, metrics only)")
        probes.append(campaign_memory_probe(n, T))
    out: dict[str, Any] = {"probes": probes, "largest": probes[-1]}
    if all("peak_rss_bytes" in p for p in probes):
        a, b = probes
        out["MiB_per_1e5_rows"] = (b["peak_MiB"] - a["peak_MiB"]) / ((b["rows"] - a["rows"]) / 1e5)
    return out
