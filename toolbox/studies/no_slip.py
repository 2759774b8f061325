"""What the toolbox says about the no-slip assumption: the no-slip plant's result beside the MuJoCo
contact plant's at several friction coefficients (``python -m toolbox study --plant mujoco --mu 1,0.3,0.1``).

Per scenario and controller, :func:`no_slip_study` runs ``simulate`` on the no-slip (reduced)
plant and ``simulate(plant="mujoco")`` at each ``mu`` (``contact.mu``; the same model, controller
model and control period) and records

``iae``, ``diverged``, ``reason``      the tracking IAE, whether (and why: ``wheel runaway``, ``left the floor``)
                                       the run ended early
``slip_time``, ``peak_wheel_speed``    from :mod:`toolbox.analysis.contact_metrics`
``traction_demand``                    the no-slip run's largest ratio of the horizontal force a wheel's
                                       contact must carry -- its traction ``|tau_i| / r`` and half the
                                       centripetal force ``m v omega``, combined -- to its share of the weight
                                       ``m g / 2``: the friction coefficient the no-slip run needs (the mass
                                       centre on the axle, as in the scenarios: the wheels carry the weight
                                       and the lateral force equally)
``traction_margin``                    per MuJoCo run: the same force over ``mu N_i`` with the measured normal
                                       force ``N_i``, its largest value along the run (> 1: a wheel asks for
                                       more than the floor gives)
``rank``                               the controllers' order by IAE (diverged runs last) per scenario and plant

The headline per scenario says at which ``mu`` the no-slip result holds for each controller (no
divergence, IAE within :data:`IAE_TOLERANCE` of the no-slip plant's; how long the wheels slipped
is named) and where it fails; ``traction_demand`` predicts where slipping starts: the wheels roll
without slipping for ``mu`` above it.  The report is :mod:`toolbox.report.no_slip`.
"""
from __future__ import annotations

import math
from typing import Any, Sequence

import numpy as np

from toolbox.errors import UsageError

__all__ = ["no_slip_study", "IAE_TOLERANCE", "DEFAULT_MUS"]

#: the contact run's IAE within this fraction of the no-slip run's: the no-slip result holds
IAE_TOLERANCE = 0.05
DEFAULT_MUS = (1.0, 0.3, 0.1)
GRAVITY = 9.81


def _ranks(iae: dict[str, float | None]) -> dict[str, int]:
    order = sorted(iae, key=lambda c: (iae[c] is None, iae[c] if iae[c] is not None else 0.0, c))
    return {c: i + 1 for i, c in enumerate(order)}


def _wheel_forces(res, scn) -> np.ndarray:
    """``(N, 2)`` the horizontal force each wheel's contact must carry: the traction ``|tau_i| / r``
    and half the centripetal force ``m v omega`` (the lateral constraint force with the mass centre
    on the axle), combined as ``hypot``."""
    tau = np.asarray(res.tau, dtype=float)
    nu = np.asarray(res.nu, dtype=float)[: tau.shape[0]]
    lateral = 0.5 * scn.params.m * np.abs(nu[:, 0] * nu[:, 1])
    return np.hypot(np.abs(tau) / scn.params.r, lateral[:, None])


def _traction_demand(res, scn) -> float | None:
    F = _wheel_forces(res, scn)
    F = F[np.isfinite(F).all(axis=1)]
    if not F.size:
        return None
    return float(np.max(F) / (scn.params.m * GRAVITY / 2.0))


def _traction_margin(res, mu: float, scn) -> float | None:
    F = _wheel_forces(res, scn)
    nf = np.asarray(res.extras["normal_force"], dtype=float)[: F.shape[0]]
    ok = np.isfinite(F).all(axis=1) & np.isfinite(nf).all(axis=1) & (nf > 0).all(axis=1)
    if not ok.any() or mu <= 0:
        return None if mu > 0 else math.inf
    return float(np.max(F[ok] / (mu * nf[ok])))


def no_slip_study(scenarios: Sequence[str], controllers: Sequence[str], mus: Sequence[float] = DEFAULT_MUS, *,
                  model: str = "paper-wheels", control_period: float | None = 0.01, T: float | None = None,
                  progress=None) -> dict[str, Any]:
    """The document of the module docstring: ``{"mus", "model", "rows": [...], "headlines": {...}}``."""
    from toolbox.analysis.metrics import compute_metrics
    from toolbox.model.scenario import load_scenario
    from toolbox.sim.simulate import simulate

    problems = []
    mus = [float(m) for m in mus]
    if not mus or any(not (math.isfinite(m) and m >= 0) for m in mus):
        problems.append(f"--mu must be friction coefficients >= 0, got {mus}")
    if problems:
        raise UsageError(problems)
    rows = []
    for sname in scenarios:
        scn = load_scenario(sname)
        over = {} if T is None else {"T": T}
        if T is not None:
            for key, ev in (("friction.step.time", scn.friction and scn.friction.step), ("payload.time", scn.payload)):
                if ev and ev.time > T:
                    over[key] = T / 2
        for ctrl in controllers:
            kw: dict[str, Any] = dict(scenario=sname, controller=ctrl, plant_model=model, controller_model=model,
                                      overrides=over)
            if control_period is not None and not ctrl.startswith("nmpc"):
                kw["control_period"] = control_period
            if progress:
                progress(f"{sname} / {ctrl}: no-slip")
            base = simulate(**kw)
            mb = compute_metrics(base)
            row: dict[str, Any] = {"scenario": sname, "controller": ctrl,
                                   "no_slip": {"iae": mb["iae_position"], "diverged": mb["diverged"],
                                               "traction_demand": _traction_demand(base, scn.with_overrides(over))},
                                   "contact": {}}
            for mu in mus:
                if progress:
                    progress(f"{sname} / {ctrl}: mujoco, mu = {mu:g}")
                res = simulate(plant="mujoco", **{**kw, "overrides": {**over, "contact.mu": mu}})
                m = compute_metrics(res)
                iae = m["iae_position"]
                holds = (not m["diverged"] and iae is not None
                         and mb["iae_position"] is not None
                         and abs(iae - mb["iae_position"]) <= IAE_TOLERANCE * mb["iae_position"])
                row["contact"][f"{mu:g}"] = {
                    "iae": iae, "diverged": m["diverged"], "reason": m["divergence_reason"],
                    "slip_time": m["slip_time"], "peak_wheel_speed": m["peak_wheel_speed"],
                    "traction_margin": _traction_margin(res, mu, scn.with_overrides(over)), "no_slip_holds": bool(holds)}
            rows.append(row)
    # ranks per scenario: the no-slip plant, and each mu
    for sname in scenarios:
        mine = [r for r in rows if r["scenario"] == sname]
        rk = _ranks({r["controller"]: (None if r["no_slip"]["diverged"] else r["no_slip"]["iae"]) for r in mine})
        for r in mine:
            r["no_slip"]["rank"] = rk[r["controller"]]
        for mu in mus:
            key = f"{mu:g}"
            rk = _ranks({r["controller"]: (None if r["contact"][key]["diverged"] else r["contact"][key]["iae"])
                         for r in mine})
            for r in mine:
                r["contact"][key]["rank"] = rk[r["controller"]]
    return {"mus": mus, "model": model, "control_period": control_period, "T": T, "iae_tolerance": IAE_TOLERANCE,
            "rows": rows, "headlines": _headlines(rows, mus, scenarios)}


def _headlines(rows, mus, scenarios) -> dict[str, str]:
    out = {}
    for sname in scenarios:
        parts = []
        for r in (x for x in rows if x["scenario"] == sname):
            held = [mu for mu in mus if r["contact"][f"{mu:g}"]["no_slip_holds"]]
            failed = [mu for mu in mus if not r["contact"][f"{mu:g}"]["no_slip_holds"]]
            dem = r["no_slip"]["traction_demand"]
            txt = f"`{r['controller']}` (needs mu >= {dem:.2g})" if dem is not None else f"`{r['controller']}`"
            slips = [f"{mu:g}" for mu in held if r["contact"][f"{mu:g}"]["slip_time"] > 0]
            note = f" (slipping at mu = {', '.join(slips)})" if slips else ""
            if not failed:
                parts.append(f"{txt}: holds at every mu ({', '.join(f'{m:g}' for m in held)}){note}")
            else:
                why = []
                for mu in failed:
                    c = r["contact"][f"{mu:g}"]
                    why.append(f"mu = {mu:g}: " + (c["reason"] if c["diverged"] else
                                                    f"slips {c['slip_time']:.2g} s, IAE {c['iae']:.3g}"))
                parts.append(f"{txt}: holds at {', '.join(f'{m:g}' for m in held) or 'no mu tried'}{note}; "
                             f"fails at {'; '.join(why)}")
        out[sname] = "; ".join(parts)
    return out
