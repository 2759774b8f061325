"""The floor section of the bench's report (:mod:`toolbox.studies.floor_bench`): the campaign
engine against the arithmetic/transcendental floor of its own step, and the hand-vectorised
C peer, as text lines (``make bench`` prints them) and as ``bench.md`` lines."""
from __future__ import annotations

__all__ = ["floor_lines", "floor_markdown"]


def _ns(v: float | None) -> str:
    return "-" if v is None else f"{v * 1e9:.1f} ns"


def _rows(f: dict) -> list[list[str]]:
    low, med = f["min_seconds_per_step"], f["seconds_per_step"]
    labels = [("floor", "floor: the engine step's ops at this core's throughput"),
              ("engine", "campaign engine (prologue + reciprocals)"),
              ("engine_exact", "engine, every division kept (bit-identical to before)"),
              ("engine_w8", "engine, 8 runs per value (two registers)"),
              ("peer", "hand-vectorised AVX2 C peer (toolbox.studies.hand_peer)")]
    rows = []
    for key, label in labels:
        if key in low:
            rows.append([label, _ns(low[key]), _ns(med[key]), f"{low[key] / low['floor']:.2f}x"])
    return rows


_HEAD = ["route (1 thread)", "per run-step (min)", "(median)", "vs floor"]


def _counts(f: dict) -> str:
    p = f["per_run_step"]
    calls = ", ".join(f"{n:g} {name}" for name, n in sorted(p["calls"].items()))
    b = f["counts"]["before"]
    return (f"per run-step: {p['flops']:g} vector flops (step {f['counts']['after']['flops']} + driver "
            f"{f['driver_ops']} per 4 runs), {p['divisions']:g} divisions, {calls} "
            f"(CasADi's step as generated: {b['divisions']} divisions and "
            f"{sum(b['calls'].values())} calls per 4 runs; {f['counts']['reciprocals']} divisions became "
            f"multiplications by a reciprocal, {f['counts']['hoisted_values']} run-constant values moved to the "
            f"per-run prologue)")


def _throughput(f: dict) -> str:
    t = f["throughput_ns"]
    return "measured throughput: " + ", ".join(f"{k} {v:.3g} ns" for k, v in t.items()) + " per 4-lane op/call"


def _verdict(f: dict) -> str:
    t = f["target"]
    return (f"engine / floor: {f['ratio']:.2f}x (median {f['ratio_median']:.2f}x; target <= {t['target']:g}x: "
            f"{'met' if t['met'] else 'MISSED'}); speed-up over the exact-division engine "
            f"{f['speedup_over_exact']:.2f}x")


def floor_lines(f: dict | None) -> list[str]:
    """Text lines of the floor section (none when it was not measured)."""
    if not f:
        return []
    if "error" in f:
        return ["", f"floor section not available: {f['error']}"]
    rows = [_HEAD] + _rows(f)
    widths = [max(len(r[i]) for r in rows) for i in range(len(_HEAD))]
    lines = ["", f"engine floor ({f['runs']} runs x {f['rows_per_run']} rows, `{f['step_function']}`):"]
    lines += ["  ".join(col.ljust(w) for col, w in zip(r, widths)) for r in rows]
    lines.insert(3, "  ".join("-" * w for w in widths))
    lines += [_counts(f), _throughput(f), _verdict(f), _agreement(f)]
    return lines


def _agreement(f: dict) -> str:
    a = f["agreement"]
    out = (f"agreement with the exact-division engine: IAE {a['engine_vs_exact_iae_max_rel']:.2g} relative, final "
           f"error {a['engine_vs_exact_final_max_abs']:.2g} m; 8 runs per value bit-identical: "
           f"{'yes' if a['engine_equals_w8'] else 'NO'}")
    if "peer_iae_max_rel" in a:
        out += f"; hand peer IAE {a['peer_iae_max_rel']:.2g} relative"
    return out


def floor_markdown(f: dict | None) -> list[str]:
    """``bench.md`` lines of the floor section."""
    if not f:
        return []
    if "error" in f:
        return ["", "## Engine floor", "", f"Not available: {f['error']}"]
    out = ["", "## Engine floor (issue 22)", "",
           f"{f['runs']} runs of {f['rows_per_run']} rows (`{f['step_function']}`), one thread, {f['repeats']} "
           "alternating rounds; the floor is a micro-kernel doing the engine step's operations per iteration on "
           "4-lane AVX2 vectors (toolbox.studies.floor_bench).", "",
           "| " + " | ".join(_HEAD) + " |", "|" + "---|" * len(_HEAD)]
    out += ["| " + " | ".join(r) + " |" for r in _rows(f)]
    out += ["", f"* {_counts(f)}.", f"* {_throughput(f)}.", f"* {_verdict(f)}.", f"* {_agreement(f)}."]
    return out
