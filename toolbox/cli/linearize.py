"""``python -m toolbox linearize``: poles and damping of the exactly linearised loops, and the
gain-design study.

Without ``--out`` a short table is printed.  ``--out DIR`` writes ``DIR/linearization.md`` and
``DIR/linearization.json``; ``--gains-study`` adds ``DIR/gains.md`` and ``DIR/gains.json`` (the
paper's gains against designed ones, simulated with :func:`toolbox.sim.simulate.simulate`).
The files are written as one set after everything is computed
(:class:`toolbox.core.outputs.OutputSet`: other files in DIR are left alone; ``--out`` is
checked with every other flag before computing).  JSON: :mod:`toolbox.core.jsonio`.
"""
from __future__ import annotations

import argparse
import math

from toolbox.cli.args import integer, out_argument

HELP = "poles/damping of the exact linearisation about the reference; gain design study"

_LOOPS = ("error", "kinematic", "closed", "closed_weights")
_ROBUST = ("none", "tanh")
_DEFAULT_SCENARIOS = ("line", "circle", "ellipse")


def configure(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("--scenario", action="append", metavar="NAME",
                        help="scenario name or TOML path (repeatable; default: line, circle, ellipse)")
    parser.add_argument("--loop", action="append", metavar="LOOP",
                        help=f"loop to linearise, one of {', '.join(_LOOPS[1:])} (repeatable; default: kinematic, closed)")
    parser.add_argument("--robust", action="append", metavar="VARIANT",
                        help="robust term of the closed loops: none or tanh (repeatable; default: both)")
    parser.add_argument("--epsilon", type=float, default=0.05, help="tanh boundary layer (default 0.05)")
    parser.add_argument("--samples", type=integer, default=8,
                        help="sample times along a time-varying reference (default 8, over one lap)")
    parser.add_argument("--lap-samples", type=integer, default=200,
                        help="samples for the min/max over one lap of a time-varying reference (default 200)")
    out_argument(parser, help="write linearization.md/.json (and gains.md/.json) here")
    parser.add_argument("--gains-study", action="store_true",
                        help="also simulate the paper's gains against designed ones (needs --out)")
    parser.add_argument("--json", action="store_true", help="print the JSON instead of a table")
    from toolbox.cli.models import add_model_arguments

    add_model_arguments(parser, separate=False)


OWNED_FILES = ("linearization.json", "linearization.md", "gains.json", "gains.md")
MAX_SAMPLES = 10_000


def _outputs(args):
    from toolbox.core.outputs import OutputSet

    return None if args.out is None else OutputSet(args.out, files=OWNED_FILES)


def _validate(args) -> list[str]:
    from toolbox.cli.args import Checks

    checks = Checks()
    checks.output(_outputs(args))
    problems = checks.problems
    for loop in args.loop or ():
        if loop not in _LOOPS:
            problems.append(f"unknown loop {loop!r}; valid: {', '.join(_LOOPS)}")
    for rb in args.robust or ():
        if rb not in _ROBUST:
            extra = " (sign(e_c) is not differentiable at e_c = 0; use tanh)" if rb == "sign" else ""
            problems.append(f"unknown robust variant {rb!r}; valid: {', '.join(_ROBUST)}{extra}")
    if not (isinstance(args.epsilon, float) and math.isfinite(args.epsilon) and args.epsilon > 0):
        problems.append(f"--epsilon must be a finite number > 0, got {args.epsilon!r}")
    checks.integer("--samples", args.samples, low=1, high=MAX_SAMPLES)
    checks.integer("--lap-samples", args.lap_samples, low=2, high=MAX_SAMPLES)
    if args.gains_study and args.out is None:
        problems.append("--gains-study writes files: give --out DIR")
    if getattr(args, "model", None) is not None:
        from toolbox.cli.models import resolve_one

        args.model = resolve_one("--model", args.model, problems)
    return problems


def run(args) -> int:
    from toolbox.core import jsonio
    from toolbox.errors import UsageError
    from toolbox.model.scenario import ScenarioError, load_scenario

    problems = _validate(args)
    names = args.scenario or list(_DEFAULT_SCENARIOS)
    scenarios = []
    for name in names:
        try:
            scenarios.append(load_scenario(name))
        except (UsageError, ScenarioError) as exc:
            problems.extend(exc.problems)
    if problems:
        raise UsageError(problems)  # every problem at once, --out included, before computing
    from toolbox.design.linearize import scenario_poles

    loops = tuple(args.loop or ("kinematic", "closed"))
    robust = tuple(args.robust or _ROBUST)
    report = {
        "format": "nhbot-linearization/1",
        "method": "exact Jacobians (SymPy, toolbox.design.linearize) about the reference, e = 0, e_c = 0, W = phi; "
                  "damping by control.damp",
        "loops": list(loops), "robust": list(robust), "epsilon": args.epsilon,
        "scenarios": [scenario_poles(sc, loops=loops, robust=robust, epsilon=args.epsilon,
                                     n_samples=args.samples, n_lap=args.lap_samples,
                                     **({"model": args.model} if args.model else {})) for sc in scenarios],
    }
    if args.model:  # a model other than the default: named in the report, with its parameter values
        from toolbox.design.gains import model_parameter_values
        from toolbox.model.loader import is_builtin, load_model

        report["model"] = args.model
        if not is_builtin(args.model):  # the model's own parameters (not the paper's m, I, d)
            own = [str(p) for p in load_model(args.model).parameters]
            for entry, sc in zip(report["scenarios"], scenarios):
                values = model_parameter_values(args.model, sc)
                entry["params"] = {k: float(values[k]) for k in own if k in values}
    text = render_linearization(report)
    outputs = _outputs(args)
    if outputs is not None:
        files = {"linearization.json": jsonio.dumps(report, indent=1) + "\n", "linearization.md": text}
        if args.gains_study:
            from toolbox.studies.gain_study import run_gains_study

            study = run_gains_study(epsilon=args.epsilon, scenarios=tuple(names),
                                    **({"model": args.model} if args.model else {}))
            files["gains.json"] = jsonio.dumps(study, indent=1) + "\n"
            files["gains.md"] = render_gains(study)
        outputs.write(files)  # one set, after everything is computed
        print(f"wrote {outputs.out / 'linearization.md'} and .json")
        if args.gains_study:
            print(f"wrote {outputs.out / 'gains.md'} and .json")
    elif args.json:
        print(jsonio.dumps(report, indent=1))
    else:
        print(text, end="")
    return 0


# --------------------------------------------------------------------------- rendering


def _pole(r) -> str:
    if abs(r["im"]) < 1e-12:
        return f"{r['re']:.4f}"
    return f"{r['re']:.4f} {'+' if r['im'] > 0 else '-'} {abs(r['im']):.4f}j"


def _distinct(rows):
    """One row per conjugate pair (the one with im >= 0)."""
    return [r for r in rows if r["im"] >= -1e-12]


def render_linearization(report: dict) -> str:
    lines = ["# Linearised closed loop: poles, natural frequency, damping", "",
             "Exact linearisation (SymPy Jacobians of the derived error dynamics, `toolbox.design.linearize`) "
             "about the reference: posture error `e = 0`, velocity error `e_c = 0`, network weights at "
             "their ideal value `W = phi`.  Natural frequency `wn` and damping `zeta` from `control.damp`; "
             "one row per real pole or conjugate pair.", "",
             "* `kinematic`: (20) with `nu = v_c` (21), i.e. perfect velocity tracking; states e1..e3.",
             "* `closed/none`: (20) + (23) with the torque law (25), no robust term; states e1..e5.",
             f"* `closed/tanh`: the same with `k_d tanh(e_c / epsilon)`, epsilon = {report['epsilon']:g} "
             "(its slope `k_d / epsilon` adds to K4).",
             "* The sign robust term is not differentiable at `e_c = 0` and has no linearisation.",
             "* For a time-varying reference (ellipse) the poles are frozen-time eigenvalues of A(t) "
             "at sample times, plus their extremes over one lap: a description of the local behaviour, "
             "not by itself a proof of stability of the LTV system.", ""]
    model = report.get("model")
    if model is not None:  # the robot linearised, when it is not the default (paper) one
        from toolbox.model.loader import describe

        lines += [f"Robot model: {describe(model)}, with the parameter values of each scenario below "
                  "(its nominal values < the scenario's [params]).", ""]
    for sc in report["scenarios"]:
        g = sc["gains"]
        params = sc["params"]
        shown = ("m", "I", "d") if {"m", "I", "d"} <= set(params) else tuple(params)
        lines += [f"## {sc['scenario']}", "",
                  f"Gains k1 = {g['k1']:g}, k2 = {g['k2']:g}, k3 = {g['k3']:g}, K4 = {g['K4']}, kd = {g['kd']}; "
                  + ", ".join(f"{k} = {params[k]:g}" for k in shown) + ".", ""]
        for label, entry in sc["loops"].items():
            lines += [f"### {label}", "", "| t [s] | v_r | omega_r | pole | wn [rad/s] | zeta |",
                      "|---:|---:|---:|---:|---:|---:|"]
            for s in entry["samples"]:
                p = s["point"]
                first = True
                for r in _distinct(s["poles"]):
                    head = (f"| {s['t']:.3f} | {p['v_r']:.4f} | {p['omega_r']:.4f} " if first
                            else "| | | ")
                    lines.append(f"{head}| {_pole(r)} | {r['wn']:.4f} | {r['zeta']:.4f} |")
                    first = False
                if not s["equilibrium"]:
                    lines.append("| | | | (x = 0 is not an equilibrium here: d omega_r != 0) | | |")
            lines.append("")
            if "lap" in entry:
                lap = entry["lap"]
                lines += [f"Over one lap ({lap['samples']} samples, {lap['lap_time']:.3f} s): "
                          f"max Re(pole) = {lap['max_real']:.4f} (t = {lap['t_at_max_real']:.2f} s), "
                          f"min zeta = {lap['min_zeta']:.4f} (t = {lap['t_at_min_zeta']:.2f} s), "
                          f"wn in [{lap['wn_min']:.4f}, {lap['wn_max']:.4f}] rad/s; "
                          f"{'all frozen-time poles stable' if lap['all_stable'] else 'UNSTABLE frozen-time poles'}.",
                          ""]
    return "\n".join(lines) + "\n"


def _num(x, fmt=".4g") -> str:
    return "n/a" if x is None else format(x, fmt)


def render_gains(study: dict) -> str:
    spec = study["spec"]
    place = spec["place"]
    lines = [
        "# Gain design: the paper's gains against designed ones", "",
        f"Controller `{study['controller']}` (derived law), simulated with `toolbox.sim.simulate.simulate` "
        f"on each scenario's full horizon, robust term {', '.join(study['robust'])} "
        f"(tanh: epsilon = {study['epsilon']:g}).  Gains designed with `toolbox.design.gains` at each scenario's "
        "operating point (the reference's mean `(v_r, omega_r)` over the first lap; exact for the line "
        "and the circle):", "",
        f"* `place`: k1, k2, k3 of the Kanayama law (21) placing the linearised kinematic loop's poles at "
        f"`zeta = {place['zeta']:g}, omega_n = {place['omega_n']:g}` rad/s and a real pole at "
        f"{place['real_pole']:g} (the paper's gains give zeta 0.43-0.58); K4 as in the paper.",
        "* `lqr`: `control.lqr(A0, B0, I3, I2, method='scipy')` projected on the structure of (21) "
        "(exact on the line; the dropped share of the gain is given below); K4 as in the paper.",
        f"* `place+K4`: the `place` gains with {spec['velocity']}.",
        ("* `paper`: k1 = 1, k2 = 3, k3 = 2, K4 = 18 (both wheels' loops: 1.8 and 3.6 rad/s)." if "model" not in study
         else f"* `paper`: the scenario's own gains; model `{study['model']}` (its pose-point offset d and its "
              "Mbar at the scenario's parameters enter the designs)."), "",
        "Columns: `Re max`: the slowest pole of the linearised closed loop (`closed/none`, e1..e5; for "
        "the ellipse the maximum over one lap of frozen-time poles); `zeta min` its smallest damping; "
        "IAE: integral of the position error [m s]; final: position error at the end [m]; after event: "
        "largest position error after the friction step / payload drop [m]; RMS and max |tau|: wheel "
        "torque [N m]; chattering: torque variation rate over the second half of the run [N m / s].", "",
    ]
    for name, designs in study["designs"].items():
        v_r, w_r = study["operating_points"][name]
        lines += [f"## {name}", "", f"Operating point v_r = {v_r:.4g} m/s, omega_r = {w_r:.4g} rad/s.", ""]
        for label in ("place", "lqr"):
            d = designs[label]
            if d is None:
                continue
            g = d["gains"]
            extra = ""
            if d.get("projection_error") is not None:
                pe = d["projection_error"]
                extra = ("; the projection is exact" if pe < 1e-9 else
                         f"; the projection drops {100 * pe:.3g} % of the LQR gain (Frobenius norm)")
            poles = ", ".join(f"{re:.3f}{'+' if im >= 0 else '-'}{abs(im):.3f}j" if abs(im) > 1e-12 else f"{re:.3f}"
                              for re, im in d["poles"])
            lines.append(f"* `{label}`: k1 = {g['k1']:.4g}, k2 = {g['k2']:.4g}, k3 = {g['k3']:.4g} "
                         f"(kinematic poles {poles}){extra}.")
        vel = (designs.get("place+K4") or {}).get("velocity")
        if vel:
            lines.append(f"* `place+K4`: K4 = [{vel['K4'][0]:.4g}, {vel['K4'][1]:.4g}] "
                         f"(bandwidth {vel['bandwidth'][0]:.3g} rad/s, Mbar = diag({vel['Mbar'][0][0]:g}, "
                         f"{vel['Mbar'][1][1]:g})).")
        lines += ["", "| gains | robust | k1 | k2 | k3 | K4 | Re max | zeta min | IAE | final | after event "
                      "| RMS tau | max abs tau | chattering | status |",
                  "|---|---|---:|---:|---:|---|---:|---:|---:|---:|---:|---:|---:|---:|---|"]
        for r in (r for r in study["rows"] if r["scenario"] == name):
            m, lin = r["metrics"], r["linearized"]["closed/none"]
            lines.append(
                f"| {r['gains']} | {r['robust']} | {r['k'][0]:.3g} | {r['k'][1]:.3g} | {r['k'][2]:.3g} | "
                f"{r['K4'][0]:.3g}, {r['K4'][1]:.3g} | {lin['max_real']:.3f} | {lin['min_zeta']:.3f} | "
                f"{_num(m.get('iae_position'))} | {_num(m.get('final_position_error'))} | "
                f"{_num(m.get('max_position_error_after_event'))} | {_num(m.get('rms_wheel_torque'))} | "
                f"{_num(m.get('max_abs_torque'))} | {_num(m.get('torque_variation_rate'))} | {r['status']} |")
        lines += ["", *_findings(study, name), ""]
    return "\n".join(lines) + "\n"


def _findings(study: dict, name: str) -> list[str]:
    """Sentences computed from the rows (nothing hand-written about the numbers)."""
    rows = [r for r in study["rows"] if r["scenario"] == name and r["status"] == "ok"]
    out = []
    for rb in study["robust"]:
        sel = {r["gains"]: r for r in rows if r["robust"] == rb}
        if "paper" not in sel:
            continue
        base = sel["paper"]["metrics"]
        best = min(sel.values(), key=lambda r: r["metrics"]["iae_position"])
        bm = best["metrics"]
        out.append(
            f"* {rb}: lowest IAE with `{best['gains']}`: {bm['iae_position']:.3g} m s against "
            f"{base['iae_position']:.3g} for the paper's gains ({100 * (bm['iae_position'] / base['iae_position'] - 1):+.0f} %), "
            f"at {bm['rms_wheel_torque'] / base['rms_wheel_torque']:.2g}x the RMS torque and "
            f"{bm['max_abs_torque'] / base['max_abs_torque']:.2g}x the peak torque.")
    chat = {r["robust"]: [] for r in rows}
    for r in rows:
        chat[r["robust"]].append(r["metrics"]["torque_variation_rate"])
    if chat.get("sign") and chat.get("tanh"):
        sep = ("below sgn's for every gain set" if max(chat["tanh"]) < min(chat["sign"])
               else "overlapping sgn's range")
        out.append(f"* chattering (torque variation rate): {min(chat['sign']):.3g} to {max(chat['sign']):.3g} N m/s "
                   f"with sgn, {min(chat['tanh']):.3g} to {max(chat['tanh']):.3g} with tanh ({sep}).")
    return out
