"""The files of a gain tuning (:func:`toolbox.studies.tuning.tune`): report, trace, front, tuned scenarios.

``write_tuning(result, out, command="")`` writes into ``out`` (only these names are replaced,
through :class:`~toolbox.core.outputs.OutputSet`):

``report.md`` / ``report.html``  headline: the improvement on the *held-out* samples against
                                 each baseline, with its paired bootstrap 95 % interval and
                                 the cost (the effort metric, e.g. RMS torque); the chosen
                                 gains, the proof's conditions and ``verify``'s verdict; the
                                 Pareto front; the optimiser's trace
``tuning.json``                  everything above as data
``trace.csv``                    one row per candidate evaluated (generation, gains, objective,
                                 effort, constraints, feasibility, fitness)
``tuned/<scenario>.toml``        each base scenario with the tuned gains: what ``simulate``,
                                 ``study`` and ``campaign`` take as is
``figures/pareto.png``           objective against effort of every feasible candidate (tuning
                                 samples), the front joined, the chosen point marked
``figures/trace.png``            the best objective so far per generation
``provenance.json``              command, time, platform, timings (volatile)
"""
from __future__ import annotations

import io
import math
import os
import platform
from typing import Mapping

import numpy as np

from toolbox.core.names import file_stem
from toolbox.report.campaign import LABELS, scenario_toml
from toolbox.report.study import (Bullets, Code, Heading, Image, Para, Table, format_value, render_html,
                                  render_markdown, source_hash, versions)

__all__ = ["TUNING_FILES", "TUNING_DIRS", "tuning_outputs", "write_tuning", "trace_csv"]

TUNING_FILES = ("trace.csv", "report.md", "report.html", "tuning.json", "provenance.json")
TUNING_DIRS = ("figures", "tuned")


def tuning_outputs(out, *, flag: str = "--out"):
    """The :class:`~toolbox.core.outputs.OutputSet` of a tuning in ``out`` (check it before running)."""
    from toolbox.core.outputs import OutputSet  # noqa: PLC0415

    return OutputSet(out, files=TUNING_FILES, subdirs=TUNING_DIRS, flag=flag)


def _label(metric: str) -> str:
    return LABELS.get(metric, metric)


def trace_csv(result) -> str:
    """The optimiser's trace as CSV (floats with ``repr``: read back exactly)."""
    names = [f.name for f in result.spec.free]
    cons = list(result.trace[0]["constraints"]) if result.trace else []
    head = ["generation", "index", *names, "objective", "effort", "divergence_rate", *cons, "feasible", "fitness"]
    lines = [",".join(head)]
    for r in result.trace:
        row = [r["generation"], r["index"], *[r["gains"][n] for n in names], r["objective"], r["effort"],
               r["divergence_rate"], *[r["constraints"][c] for c in cons], int(r["feasible"]), r["fitness"]]
        lines.append(",".join(repr(float(x)) if isinstance(x, float) else str(x) for x in row))
    return "\n".join(lines) + "\n"


def _figure(w: float, h: float):
    from matplotlib.backends.backend_agg import FigureCanvasAgg  # noqa: PLC0415
    from matplotlib.figure import Figure  # noqa: PLC0415

    fig = Figure(figsize=(w, h))
    FigureCanvasAgg(fig)
    return fig


def _png(fig) -> bytes:
    from toolbox.report.figures import png_metadata  # noqa: PLC0415

    buf = io.BytesIO()
    fig.savefig(buf, format="png", dpi=90, metadata=png_metadata(fig))
    return buf.getvalue()


def _pareto_figure(result) -> bytes:
    spec = result.spec
    fig = _figure(7.0, 4.6)
    ax = fig.add_subplot(1, 1, 1)
    feas = [r for r in result.trace if r["feasible"] and math.isfinite(r["objective"])]
    if feas:
        ax.scatter([r["effort"] for r in feas], [r["objective"] for r in feas], s=12, color="0.6",
                   label="feasible candidates")
    front = [result.trace[i] for i in result.pareto]
    if front:
        ax.plot([r["effort"] for r in front], [r["objective"] for r in front], "-o", color="C0", ms=4,
                label="Pareto front")
    if result.chosen is not None:
        ax.plot([result.chosen["effort"]], [result.chosen["objective"]], "*", color="C3", ms=14, label="chosen")
    start = [r for r in result.trace if r["generation"] == 0]
    ax.set_xlabel(f"mean {_label(spec.effort)}")
    ax.set_ylabel(f"{spec.stat} {_label(spec.metric)}")
    ax.set_title(f"{spec.name}: {spec.controller}, {spec.n_tune} tuning samples per scenario "
                 f"({len(result.trace)} candidates, {len(start)} per generation)", fontsize=9)
    ax.grid(True, alpha=0.3)
    ax.legend(fontsize=8)
    fig.tight_layout()
    return _png(fig)


def _trace_figure(result) -> bytes:
    spec = result.spec
    fig = _figure(7.0, 3.6)
    ax = fig.add_subplot(1, 1, 1)
    gens = sorted({r["generation"] for r in result.trace})
    best, cur = [], math.inf
    for g in gens:
        vals = [r["objective"] for r in result.trace if r["generation"] == g and r["feasible"]]
        cur = min([cur, *vals])
        best.append(cur)
    ax.plot(gens, best, "-o", ms=3, label="best feasible so far")
    for g in gens:
        vals = [r["objective"] for r in result.trace if r["generation"] == g and r["feasible"]]
        ax.scatter([g] * len(vals), vals, s=6, color="0.6")
    ax.set_xlabel("generation")
    ax.set_ylabel(f"{spec.stat} {_label(spec.metric)} (tuning samples)")
    ax.grid(True, alpha=0.3)
    ax.legend(fontsize=8)
    fig.tight_layout()
    return _png(fig)


def _fmt_ci(p: Mapping | None) -> str:
    if not p or p.get("improvement") is None:
        return "n/a"
    lo, hi = p["ci95"]
    rel = "" if p.get("relative") is None else f" ({100 * p['relative']:+.1f} %)"
    return f"{format_value(p['improvement'])}{rel} [{format_value(lo)}, {format_value(hi)}]"


def _headline(result) -> list[str]:
    spec = result.spec
    if result.chosen is None:
        return [f"No tuned gain set is reported: none of the best feasible candidates passed the proof's checks "
                f"({len(result.rejected)} refused; see below)."]
    out = []
    for c in result.comparisons:
        if "note" in c:
            out.append(f"Against {c['baseline']}: {c['note']}.")
            continue
        o, e = c["objective"], c["effort"]
        if o.get("improvement") is None:
            out.append(f"Against {c['baseline']}: too few complete pairs.")
            continue
        verdict = "better" if o["better"] else ("worse" if o["worse"] else "not distinguishable")
        out.append(f"Against {c['baseline']}: {spec.stat} {_label(spec.metric)} {format_value(o['baseline'])} -> "
                   f"{format_value(o['tuned'])}, improvement {_fmt_ci(o)} on {o['pairs']} held-out pairs "
                   f"({verdict}); cost: mean {_label(spec.effort)} {format_value(e.get('baseline'))} -> "
                   f"{format_value(e.get('tuned'))} (change {_fmt_ci(e)}, positive = less effort); divergence "
                   f"rate {c['divergence_rate']['baseline']:.3g} -> {c['divergence_rate']['tuned']:.3g}.")
    return out


def build_document(result, command: str) -> list:
    spec = result.spec
    t = result.timings
    blocks: list = [Heading(1, f"Gain tuning {spec.name}: {spec.controller}")]
    if spec.description:
        blocks.append(Para(spec.description))
    blocks.append(Para(
        f"Objective: {spec.stat} of {_label(spec.metric)} over {spec.n_tune} tuning samples per scenario "
        f"(scenarios: {', '.join(result.info['scenarios'])}); constraints: divergence rate <= "
        f"{spec.max_divergence:g}" + "".join(f", {c.statistic}({c.metric}) <= {c.max:g}" for c in spec.constraints)
        + f". Every improvement below is measured on {spec.n_heldout} held-out samples per scenario (rows "
        f"{spec.rows_heldout.start}..{spec.rows_heldout.stop - 1} of the campaign's draw; the tuning used rows "
        f"{spec.rows_tune.start}..{spec.rows_tune.stop - 1}: disjoint), with a paired bootstrap 95 % interval "
        f"({spec.bootstrap} resamples); positive = the tuned set is better."))
    blocks.append(Heading(2, "Headline (held-out samples)"))
    blocks.append(Bullets(_headline(result)))
    if result.chosen is not None:
        rows = [[c["baseline"], c.get("controller", ""), _fmt_ci(c.get("objective")), _fmt_ci(c.get("effort")),
                 f"{c['divergence_rate']['baseline']:.3g} / {c['divergence_rate']['tuned']:.3g}"
                 if "divergence_rate" in c else c.get("note", "")] for c in result.comparisons]
        blocks.append(Table(["baseline", "controller", f"improvement of {spec.stat} {spec.metric} [95 % CI]",
                             f"reduction of mean {spec.effort} [95 % CI]", "divergence rate (baseline / tuned)"],
                            rows, source="comparisons"))
    blocks.append(Heading(2, "Chosen gains and their guarantees"))
    if result.chosen is not None:
        ch = result.chosen
        start = result.info["start"]
        def at_bound(f) -> str:
            u = f.coordinate(ch["gains"][f.name])
            return "low" if u < 0.01 else ("high" if u > 0.99 else "")

        blocks.append(Table(["gain", "start (scenario's)", "tuned", "range", "scale", "at a bound"],
                            [[f.name, format_value(start[f.name]), format_value(ch["gains"][f.name]),
                              f"[{f.low:g}, {f.high:g}]", f.scale, at_bound(f)] for f in spec.free], source="gains"))
        if any(at_bound(f) for f in spec.free):
            blocks.append(Para("A gain at a bound of its range (within 1 % of the search coordinate): the optimum "
                               "may lie outside the range; widen it if the proof's conditions allow."))
        items = [f"Proof's conditions (positive gains, Gamma positive definite, k_d > b_d = {spec.b_d:g}, "
                 "v_r > 0): all hold" if not ch["checks"]["problems"] else "; ".join(ch["checks"]["problems"])]
        for v in ch["checks"]["verify"]:
            if v.get("note"):
                items.append(f"verify region check on {v['scenario']}: {v['verdict']} ({v['note']})")
                continue
            items.append(f"verify region check on {v['scenario']}: {v['verdict']} ({v['samples']} samples + "
                         f"local search, max L_dot {v['max_L_dot']:.3g}; the scenario's own gains: "
                         f"{v['paper_gains_verdict']})")
        if any(v["paper_gains_verdict"] == "counterexample-found" for v in ch["checks"]["verify"]):
            items.append("verify finds a counterexample at the scenario's own gains too (a user model: the "
                         "left-over term of L_dot of its geometry, see python -m toolbox verify --model; the "
                         "paper's robot with d != 0; the tanh boundary layer): the decrease is not guaranteed "
                         "there whatever the gains, and the tuned set is reported with that verdict, not as "
                         "verified")
        if not ch["checks"]["verify"]:
            items.append(f"verify has no Lyapunov decomposition of {spec.controller!r} (region checks exist for "
                         "nn and nn-printed): only the sign conditions above are checked")
        blocks.append(Bullets(items))
        blocks.append(Para("Tuned scenario files (run them as is with simulate, study or campaign): "
                           + ", ".join(f"tuned/{file_stem(k)}.toml" for k in result.tuned_scenarios)))
    if result.rejected:
        blocks.append(Para("Better candidates refused by the checks (never reported): "
                           + "; ".join(f"#{r['trace_index']}: {' / '.join(r['checks']['problems'])}"
                                       for r in result.rejected)))
    blocks.append(Heading(2, "Pareto front (tuning samples)"))
    blocks.append(Image("figures/pareto.png", f"{spec.stat} {spec.metric} against mean {spec.effort}; the star: "
                        "the chosen (best objective that passed the checks)"))
    front = [result.trace[i] for i in result.pareto]
    blocks.append(Table(["#", *[f.name for f in spec.free], spec.metric, spec.effort],
                        [[str(i), *[format_value(r["gains"][f.name]) for f in spec.free],
                          format_value(r["objective"]), format_value(r["effort"])]
                         for i, r in zip(result.pareto, front)], source="pareto"))
    blocks.append(Heading(2, "Optimiser"))
    blocks.append(Image("figures/trace.png", "best feasible objective per generation (grey: each candidate)"))
    blocks.append(Bullets([
        f"CMA-ES (pycma {result.info['cma']}), seed {spec.seed}, population {spec.population}, "
        f"{result.info['generations_run']} generations, sigma0 {spec.sigma0:g} in the [0, 1] coordinates of "
        "each range; every candidate on the same tuning samples (common random numbers)",
        f"{len(result.trace)} candidates, {t['samples_per_evaluation']} runs each (the wall times and the "
        "candidates per minute are in provenance.json: they vary from run to run)",
        f"stop: {', '.join(f'{k}' for k in result.info['stop']) or 'generations done'}",
    ]))
    if command:
        blocks.append(Code(command, "sh"))
    return blocks


def _jsonable_result(result) -> dict:
    spec = result.spec
    return {"format": "nhbot-tuning/1", **result.info, "spec": spec.to_dict(), "source_hash": source_hash(),
            "versions": {k: v for k, v in versions().items() if k != "platform"},
            "objective": {"metric": spec.metric, "statistic": spec.stat, "effort": spec.effort},
            "constraints": [{"metric": c.metric, "statistic": c.statistic, "max": c.max} for c in spec.constraints]
            + [{"metric": "divergence_rate", "max": spec.max_divergence}],
            "free": [{"name": f.name, "low": f.low, "high": f.high, "scale": f.scale} for f in spec.free],
            "chosen": result.chosen, "rejected": result.rejected, "comparisons": result.comparisons,
            "baseline_gains": result.baseline_gains, "pareto": result.pareto,
            "heldout_summary": {k: {"objective": _stat(spec, v[spec.metric]), "effort_mean": _mean(v[spec.effort]),
                                    "divergence_rate": float(np.mean(v["diverged"]))}
                                for k, v in result.heldout.items()},
            "trace": result.trace}


def _stat(spec, v):
    from toolbox.studies.tuning import statistic  # noqa: PLC0415

    x = statistic(np.asarray(v), spec.stat)
    return x if math.isfinite(x) else None


def _mean(v):
    v = np.asarray(v, float)
    return float(np.nanmean(v)) if np.isfinite(v).any() else None


def write_tuning(result, out, *, command: str = "") -> None:
    """Write the tuning's files into ``out`` (a folder path or a checked :func:`tuning_outputs`)."""
    from datetime import datetime, timezone  # noqa: PLC0415

    from toolbox.core.outputs import OutputSet  # noqa: PLC0415

    outputs = out if isinstance(out, OutputSet) else tuning_outputs(out)
    outputs.check()
    with outputs.staging() as stage:
        stage.mkdir("figures")
        stage.write_bytes("figures/pareto.png", _pareto_figure(result))
        stage.write_bytes("figures/trace.png", _trace_figure(result))
        stage.mkdir("tuned")
        for label, data in result.tuned_scenarios.items():
            header = (f"Scenario {label} with the gains tuned by {result.spec.name!r} for {result.spec.controller} "
                      "(python -m toolbox tune).\n"
                      f"Run: python -m toolbox simulate --scenario tuned/{file_stem(label)}.toml --controller "
                      f"{result.spec.controller}")
            stage.write_text(f"tuned/{file_stem(label)}.toml", scenario_toml(data, header=header))
        stage.write_text("trace.csv", trace_csv(result))
        blocks = build_document(result, command)
        stage.write_text("report.md", render_markdown(blocks))
        root = stage.root
        stage.write_text("report.html", render_html(blocks, title=f"Tuning {result.spec.name}",
                                                    image_loader=lambda rel: (root / rel).read_bytes()))
        stage.write_json("tuning.json", _jsonable_result(result))
        stage.write_json("provenance.json", {
            "format": "nhbot-provenance/1", "command": command,
            "created": datetime.now(timezone.utc).isoformat(timespec="seconds"),
            "platform": platform.platform(), "cpus": os.cpu_count(),
            "load_average": list(os.getloadavg()) if hasattr(os, "getloadavg") else None,
            "timings_s": dict(result.timings)})


def summary_line(result) -> str:
    """One line for the command's output."""
    if result.chosen is None:
        return f"tune {result.spec.name}: no gain set passed the checks"
    g = ", ".join(f"{k} = {v:.4g}" for k, v in result.chosen["gains"].items())
    first = next((c for c in result.comparisons if "objective" in c), None)
    tail = "" if first is None else f"; held-out vs {first['baseline']}: {_fmt_ci(first['objective'])}"
    return f"tune {result.spec.name}: {result.spec.controller} {g}{tail}"


