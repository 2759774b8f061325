"""``no-slip.md``: the no-slip plant beside the MuJoCo contact plant (:mod:`toolbox.studies.no_slip`)."""
from __future__ import annotations

import math

__all__ = ["render_markdown", "OUTPUT_FILES"]

#: the files ``study --plant mujoco`` writes (the index, no-slip.json, last)
OUTPUT_FILES = ("no-slip.md", "no-slip.json")


def _f(v, fmt=".3g") -> str:
    if v is None:
        return "-"
    if isinstance(v, float) and math.isinf(v):
        return "inf"
    return format(v, fmt)


def render_markdown(doc: dict) -> str:
    """``no-slip.md``: the headline per scenario and one table row per scenario, controller and plant."""
    mus = [f"{m:g}" for m in doc["mus"]]
    out = ["# The no-slip assumption: the no-slip plant beside MuJoCo's contact physics", "",
           f"Model `{doc['model']}`, control period {doc['control_period']} s"
           + (f", T = {doc['T']:g} s" if doc["T"] else "") + f"; friction coefficients mu = {', '.join(mus)}. "
           f"The no-slip result *holds* at a mu when the contact run does not diverge and its IAE is "
           f"within {doc['iae_tolerance']:.0%} of the no-slip plant's. `traction demand`: the no-slip run's largest "
           "horizontal wheel force (traction |tau| / r with half the centripetal force m v omega) over a wheel's "
           "weight share m g / 2, i.e. the mu it needs; `margin`: the contact run's largest such force over mu N "
           "with the measured normal force N.", ""]
    for s, h in doc["headlines"].items():
        out.append(f"* **{s}**: {h}")
    out += ["", "| scenario | controller | plant | IAE [m s] | rank | diverged | slip time [s] | peak wheel speed "
                "[rad/s] | traction demand / margin | holds |", "|" + "---|" * 10]
    for r in doc["rows"]:
        ns = r["no_slip"]
        out.append(f"| {r['scenario']} | {r['controller']} | no-slip | {_f(ns['iae'])} | {ns['rank']} | "
                   f"{'yes' if ns['diverged'] else 'no'} | - | - | {_f(ns['traction_demand'])} | - |")
        for mu in mus:
            c = r["contact"][mu]
            out.append(f"| | | mujoco mu = {mu} | {_f(c['iae'])} | {c['rank']} | "
                       f"{c['reason'] if c['diverged'] else 'no'} | {_f(c['slip_time'])} | "
                       f"{_f(c['peak_wheel_speed'])} | {_f(c['traction_margin'])} | "
                       f"{'yes' if c['no_slip_holds'] else 'no'} |")
    return "\n".join(out) + "\n"
