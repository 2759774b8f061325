"""The bench's floor section: the campaign engine against an arithmetic/transcendental floor, in one run.

What the lane step of the campaign engine computes per run-step is known exactly: the
operations of its emitted C (:func:`toolbox.sim.lanes.emit_lane_kernel`, after the run-constant
work went to the per-run prologue), counted by kind.  The *floor* is the time of a
micro-kernel doing that many operations per iteration on 4-lane AVX2 vectors, compiled here
with the lane engine's flags (``-O2 -ffp-contract=off``, ``#pragma GCC target("avx2")``, glibc
libmvec): every arithmetic op of the step (``+ - * neg 2x x^2 |x|`` and the selects and
comparisons of ``sign fmin fmax if_else``, one vector op each) as a multiply or add, every
division as a division and every ``sin cos tanh ...`` call as that libmvec call, spread evenly
over 8 independent accumulators (no memory traffic, no dependency longer than the code
needs), divided by 4 runs per vector.  It is a floor of this formulation of the loop on this
core: the engine cannot run its step faster than its operations at the core's throughput.
The campaign driver's own per-step work (metrics, divergence checks: :data:`DRIVER_OPS` vector
ops, counted from :data:`toolbox.sim.cloop.METRICS_DRIVER_SOURCE`) is added to the floor's
count.

Measured in the same process, alternating, one thread, on the bench's runs (the 20 s line):

``floor``          the micro-kernel per run-step, and the throughput of each kind alone (ns per
                   vector op or call, by its own kernel)
``engine``         the campaign library's call (:class:`toolbox.sim.cloop.MetricsLibrary`) per
                   run-step, threads = 1
``engine_exact``   the same driver with the run-constant work hoisted but every division kept
                   (``reciprocals=False``: bit-identical to the engine before the hoisting)
``engine_w8``      the engine's step on 8 runs per value (``width=8``: two groups of 4 runs
                   interleaved statement by statement, the same results): two independent
                   chains for the core to overlap.  Measured slower here (more values live
                   across each libmvec call, which clobbers every vector register, and the
                   driver's 64-byte vectors lower badly under AVX2): kept as the evidence
``peer``           the hand-vectorised AVX2 C of the same loop (:mod:`toolbox.studies.hand_peer`,
                   IAE and final error only), when the bench's loop is the one it is written for
``ratio``          engine / floor, of the minima over the repeats (the least disturbed on a
                   shared machine; ``ratio_median`` beside it); issue 22's target: <= 1.2
"""
from __future__ import annotations

import ctypes
import statistics
import subprocess
import tempfile
import time
from pathlib import Path
from typing import Any

import numpy as np

__all__ = ["DRIVER_OPS", "FLOOR_TARGET", "TRANSCENDENTAL", "floor_source", "step_counts", "floor_routes"]

#: issue 22's figure (reported, not asserted): the engine's time over the floor's
FLOOR_TARGET = 1.2

#: libmvec calls, by op
TRANSCENDENTAL = {"OP_SIN": "sin", "OP_COS": "cos", "OP_TAN": "tan", "OP_TANH": "tanh", "OP_EXP": "exp",
                  "OP_LOG": "log", "OP_ATAN": "atan", "OP_ASIN": "asin", "OP_ACOS": "acos", "OP_SINH": "sinh",
                  "OP_COSH": "cosh", "OP_LOG1P": "log1p", "OP_EXPM1": "expm1", "OP_ERF": "erf"}

#: vector ops per step of the campaign driver's loop outside the lane step (counted by hand in
#: METRICS_DRIVER_SOURCE: 29 splats of the stream row and 2 flag selects; divergence: 4 per
#: checked output (11) + 8; torque check 8; error 5 + sqrt 1; trapezoid 3 + Kahan 4; maximum 5;
#: torque sums 2 x (5 + Kahan 4); variation 5 + Kahan 4; the swap and the loop ~4)
DRIVER_OPS = 29 + 2 + 4 * 11 + 8 + 8 + 6 + 7 + 5 + 18 + 9 + 4


def step_counts(step, kernel: dict | None = None) -> dict[str, Any]:
    """The operations per call of the lane step of ``step`` (op -> count), before (CasADi's
    instruction list) and after the prologue and reciprocals, grouped into ``flops``,
    ``divisions``, ``sqrt`` and the libmvec calls."""
    from toolbox.sim.lanes import CAMPAIGN_KERNEL, emit_lane_kernel

    k = emit_lane_kernel(step, "nh_lane_step", **(kernel or CAMPAIGN_KERNEL))

    def group(counts):
        out = {"flops": 0, "divisions": 0, "sqrt": 0, "calls": {}}
        for op, n in counts.items():
            if op in TRANSCENDENTAL:
                out["calls"][TRANSCENDENTAL[op]] = out["calls"].get(TRANSCENDENTAL[op], 0) + n
            elif op == "OP_DIV":
                out["divisions"] += n
            elif op == "OP_SQRT":
                out["sqrt"] += n
            elif op == "OP_INV":
                out["divisions"] += n
            else:
                out["flops"] += n
        return out

    return {"after": group(k.counts), "before": group(k.counts_before), "hoisted_values": k.hoisted,
            "reciprocals": k.reciprocals, "ops": dict(sorted(k.counts.items()))}


def floor_source(flops: int, divisions: int, sqrt: int, calls: dict[str, int], name: str = "nh_floor") -> str:
    """C of ``double name(long iters)``: ``iters`` times the given operations on 4-lane vectors
    (module docstring), over 8 accumulators; returns a sum (so nothing is optimised away)."""
    from toolbox.sim.lanes import LANE_PRELUDE

    seq: list[str] = []
    special = ([("div", None)] * divisions + [("sqrt", None)] * sqrt
               + [("call", f) for f, n in sorted(calls.items()) for _ in range(n)])
    total = flops + len(special)
    # the special ops spread evenly among the flops
    at = {round((i + 0.5) * total / len(special)) if special else -1: op for i, op in enumerate(special)}
    j = 0
    for i in range(total):
        acc = f"a{i % 8}"
        if i in at and j < len(special):
            kind, f = special[j]
            j += 1
            if kind == "div":
                seq.append(f"{acc} = {acc} / m1;")
            elif kind == "sqrt":
                seq.append(f"{acc} = nh_sqrt(nh_fabs({acc}));")
            else:
                seq.append(f"{acc} = _ZGVdN4v_{f}({acc});")
        else:
            seq.append(f"{acc} = {acc} * m0;" if i % 2 == 0 else f"{acc} = {acc} + b0;")
    while j < len(special):  # rounding left some: at the end
        kind, f = special[j]
        j += 1
        seq.append("a0 = a0 / m1;" if kind == "div" else "a0 = nh_sqrt(nh_fabs(a0));" if kind == "sqrt"
                   else f"a0 = _ZGVdN4v_{f}(a0);")
    body = "\n    ".join(seq)
    return f"""#include <math.h>
{LANE_PRELUDE}
#pragma GCC push_options
#pragma GCC target("avx2")
double {name}(long iters) {{
  v4d a0 = NH_SPLAT(0.11), a1 = NH_SPLAT(0.23), a2 = NH_SPLAT(0.31), a3 = NH_SPLAT(0.47), a4 = NH_SPLAT(0.53),
      a5 = NH_SPLAT(0.61), a6 = NH_SPLAT(0.73), a7 = NH_SPLAT(0.89);
  const v4d m0 = NH_SPLAT(0.9999999), b0 = NH_SPLAT(1e-7), m1 = NH_SPLAT(1.0000001);
  for (long it = 0; it < iters; ++it) {{
    {body}
    __asm__ volatile("" : "+x"(a0), "+x"(a1), "+x"(a2), "+x"(a3), "+x"(a4), "+x"(a5), "+x"(a6), "+x"(a7));
  }}
  v4d s = a0 + a1 + a2 + a3 + a4 + a5 + a6 + a7;
  return s[0] + s[1] + s[2] + s[3];
}}
#pragma GCC pop_options
"""


def _compile(sources: dict[str, str], tmp: Path) -> ctypes.CDLL:
    from toolbox.sim.lanes import LANE_CFLAGS

    parts = []
    for name, src in sources.items():
        (tmp / f"{name}.c").write_text(src)
        parts.append(str(tmp / f"{name}.c"))
    so = tmp / "floor.so"
    proc = subprocess.run(["gcc", *LANE_CFLAGS, *parts, "-o", str(so), "-lmvec", "-lm"], capture_output=True,
                          text=True)
    if proc.returncode != 0:
        raise RuntimeError(f"floor kernels: gcc failed:\n{proc.stderr[-2000:]}")
    lib = ctypes.CDLL(str(so))
    for name in sources:
        fn = getattr(lib, name)
        fn.restype = ctypes.c_double
        fn.argtypes = [ctypes.c_long]
    return lib


def _per_iter(fn, iters: int) -> float:
    t0 = time.perf_counter()
    fn(iters)
    return (time.perf_counter() - t0) / iters


def floor_routes(settings, scn, *, repeats: int = 5, progress=None) -> dict[str, Any]:
    """The module docstring's measurements on ``settings`` (a :class:`~toolbox.studies.bench.BenchSettings`)."""
    from toolbox.sim.cloop import MetricsLibrary, compile_metrics_library
    from toolbox.sim.lanes import CAMPAIGN_KERNEL
    from toolbox.sim.steps import STEP_CFLAGS, metrics_function, symbolic_step
    from toolbox.studies.campaign_bench import _inputs, _loadavg

    say = progress or (lambda msg: None)
    load_before = _loadavg()
    prep, X0, C, U, EV, cols, k_half, _ = _inputs(settings, scn)
    step = symbolic_step(prep.plan, prep.controller)
    counts = step_counts(step)
    exact_counts = step_counts(step, {**CAMPAIGN_KERNEL, "reciprocals": False})
    after = counts["after"]
    flops = after["flops"] + DRIVER_OPS
    lib, meta = metrics_function(prep.plan, prep.controller)
    per = X0.shape[0] * U.shape[0]
    with tempfile.TemporaryDirectory(prefix="nhbot-floor-") as tmp_name:
        tmp = Path(tmp_name)
        say("floor: compiling the micro-kernels and the exact-division engine")
        kinds = {"nh_floor": (flops, after["divisions"], after["sqrt"], after["calls"]),
                 "nh_floor_exact": (exact_counts["after"]["flops"] + DRIVER_OPS, exact_counts["after"]["divisions"],
                                    exact_counts["after"]["sqrt"], exact_counts["after"]["calls"]),
                 "nh_only_flops": (1000, 0, 0, {}), "nh_only_div": (0, 200, 0, {})}
        for f in after["calls"]:
            kinds[f"nh_only_{f}"] = (0, 0, 0, {f: 64})
        floors = _compile({n: floor_source(*a, name=n) for n, a in kinds.items()}, tmp)
        variants = {"engine_w8": {**CAMPAIGN_KERNEL, "width": 8},
                    "engine_exact": {**CAMPAIGN_KERNEL, "width": 4, "reciprocals": False}}
        libs = {"engine": lib}
        for name, kernel in variants.items():
            so = tmp / f"{name}.so"
            compile_metrics_library(step, so, step_cflags=tuple(f for f in STEP_CFLAGS if f != "-shared"),
                                    kernel=kernel)
            libs[name] = MetricsLibrary(so, lib.sizes)
        peer = None
        if prep.plan.name.startswith("step_nn_tanh_paper_reduced_paper"):  # the loop the peer is written for
            from toolbox.studies.hand_peer import HandPeer

            peer = HandPeer(tmp)
        if any(v.lanes < 4 for v in libs.values()):
            return {"error": f"the lane engine does not run here (lanes = {lib.lanes}): no floor to compare",
                    "counts": counts}
        dt = scn.dt
        # the floor kernels run as long as an engine call (its groups of 4 runs x rows): the same
        # exposure to the machine's load
        iters = -(-X0.shape[0] // 4) * U.shape[0]
        samples: dict[str, list[float]] = {k: [] for k in ("floor", "floor_exact", *libs,
                                                            *(("peer",) if peer is not None else ()))}
        unit: dict[str, list[float]] = {k: [] for k in kinds if k.startswith("nh_only_")}
        outs = {k: v.run(X0, C, U, EV, cols, dt, k_half, 1) for k, v in libs.items()}  # warm-up
        peer_out = peer.run(X0, C, U, EV, dt) if peer is not None else None
        floors.nh_floor(1000)
        say(f"floor: {repeats} alternating rounds of the engines and the floor kernels (1 thread)")
        for _ in range(repeats):  # alternating: the machine's load moves all alike
            for k, v in libs.items():
                t0 = time.perf_counter()
                v.run(X0, C, U, EV, cols, dt, k_half, 1)
                samples[k].append((time.perf_counter() - t0) / per)
            if peer is not None:
                t0 = time.perf_counter()
                peer.run(X0, C, U, EV, dt)
                samples["peer"].append((time.perf_counter() - t0) / per)
            samples["floor"].append(_per_iter(floors.nh_floor, iters) / 4)
            samples["floor_exact"].append(_per_iter(floors.nh_floor_exact, iters) / 4)
            for k in unit:
                n_ops = kinds[k][0] + kinds[k][1] + sum(kinds[k][3].values())
                unit[k].append(_per_iter(getattr(floors, k), max(1000, iters // 50)) / n_ops)
    med = {k: statistics.median(v) for k, v in samples.items()}
    low = {k: min(v) for k, v in samples.items()}
    throughput = {k.removeprefix("nh_only_"): statistics.median(v) for k, v in unit.items()}
    model = (flops * throughput["flops"] + after["divisions"] * throughput["div"]
             + sum(n * throughput[f] for f, n in after["calls"].items())) / 4
    # minima: the least disturbed of the repeats (the machine is shared); medians beside them
    ratio = low["engine"] / low["floor"]
    iae = outs["engine_exact"][:, 1]
    agreement = {"engine_vs_exact_iae_max_rel": float(np.max(np.abs(outs["engine"][:, 1] - iae) / np.abs(iae))),
                 "engine_vs_exact_final_max_abs": float(np.max(np.abs(outs["engine"][:, 0]
                                                                     - outs["engine_exact"][:, 0]))),
                 "engine_equals_w8": bool(np.array_equal(outs["engine"], outs["engine_w8"]))}
    if peer_out is not None:
        ok = outs["engine"][:, 6] < 0  # runs that did not diverge
        ref = outs["engine"][ok]
        agreement.update(peer_iae_max_rel=float(np.max(np.abs(peer_out[ok, 1] - ref[:, 1]) / np.abs(ref[:, 1]))),
                         peer_final_max_abs=float(np.max(np.abs(peer_out[ok, 0] - ref[:, 0]))),
                         peer_same_divergence=bool(np.array_equal(peer_out[:, 2] < 0, ok)))
    return {
        "runs": int(X0.shape[0]), "rows_per_run": int(U.shape[0]), "threads": 1, "repeats": repeats,
        "step_function": prep.plan.name, "robust": settings.robust,
        "counts": counts, "driver_ops": DRIVER_OPS,
        "per_run_step": {"flops": flops / 4, "divisions": after["divisions"] / 4, "sqrt": after["sqrt"] / 4,
                         "calls": {f: n / 4 for f, n in after["calls"].items()}},
        "throughput_ns": {k: v * 1e9 for k, v in throughput.items()},
        "seconds_per_step": med, "min_seconds_per_step": low, "samples_s_per_step": samples,
        "ratio_median": med["engine"] / med["floor"],
        "floor_from_throughputs_s": model,
        "ratio": ratio, "ratio_w8": low["engine_w8"] / low["floor"],
        "ratio_exact": low["engine_exact"] / low["floor_exact"],
        "speedup_over_exact": low["engine_exact"] / low["engine"], "lanes": lib.lanes,
        "target": {"target": FLOOR_TARGET, "measured": ratio, "met": ratio <= FLOOR_TARGET},
        "agreement": agreement, "peer": "toolbox.studies.hand_peer" if peer_out is not None else
        f"not run: the hand peer is written for the paper model's nn loop with the tanh term, not {prep.plan.name}",
        "engine_key": meta.get("key"),
        "loadavg": {"before": load_before, "after": _loadavg()},
    }
