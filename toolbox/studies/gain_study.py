"""The gain study: the paper's gains against designed ones, simulated on each scenario.

The gain *sets* are closed-form designs of :mod:`toolbox.design.gains` at the scenario's
operating point (:func:`study_gain_sets`, no simulation); :func:`run_gains_study` simulates each
set with :func:`toolbox.sim.simulate.simulate`, computes its metrics and the linearised loop's
poles, and returns plain data (the ``nhbot-gains-study/1`` mapping).  No files are written here:
the CLI (``python -m toolbox linearize --gains-study``) renders and writes
``reports/control/gains.{json,md}``.

A run that raises is a row with ``status = "failed"`` and the message; the study never stops
on a bad run.
"""
from __future__ import annotations

from typing import Any, Sequence

import numpy as np

from toolbox.analysis.metrics import compute_metrics
from toolbox.design.gains import (design_offset, design_kinematic_gains, design_velocity_gain,
                                  model_parameter_values, operating_point)
from toolbox.design.linearize import lap_extremes, linearize, reference_is_constant, summarize
from toolbox.model.scenario import load_scenario
from toolbox.sim.simulate import simulate

__all__ = ["STUDY_PLACE", "STUDY_LQR", "STUDY_SEPARATION", "study_gain_sets", "run_gains_study"]

# The designed sets of the study (documented in reports/control/gains.md):
STUDY_PLACE = {"zeta": 0.8, "omega_n": 2.0, "real_pole": -2.0}  # faster and better damped than the paper's
STUDY_LQR = {"method": "lqr"}  # Q = I3, R = I2
STUDY_SEPARATION = 3.0  # velocity-loop bandwidth = 3 x the kinematic loop's largest natural frequency


def _scenario(scenario: Any):
    return load_scenario(scenario) if isinstance(scenario, str) else scenario


def study_gain_sets(scenario: Any, model: str | None = None) -> dict[str, dict]:
    """The gain sets compared on ``scenario`` (a name or a Scenario):
    ``{label: {"overrides": .., "design": ..}}`` for ``paper``, ``place``, ``lqr``, ``place+K4``.
    ``model``: a resolved model name (:func:`toolbox.model.loader.resolve_model`; default the
    paper's): a user model's pose-point offset and ``Mbar`` at its parameters enter the design."""
    sc = _scenario(scenario)
    v_r, w_r = operating_point(sc)
    d, _ = design_offset(sc, model)
    place = design_kinematic_gains(v_r=v_r, omega_r=w_r, d=d, **STUDY_PLACE)
    lqr = design_kinematic_gains(v_r=v_r, omega_r=w_r, d=d, **STUDY_LQR)
    bw = STUDY_SEPARATION * max(abs(p) for p in place.poles)
    vel = design_velocity_gain(bw, params=model_parameter_values(model, sc), model=model or "paper")
    return {
        "paper": {"overrides": {}, "design": None},
        "place": {"overrides": place.overrides(), "design": place.to_dict()},
        "lqr": {"overrides": lqr.overrides(), "design": lqr.to_dict()},
        "place+K4": {"overrides": {**place.overrides(), **vel.overrides()},
                     "design": {**place.to_dict(), "velocity": vel.to_dict()}},
    }


def run_gains_study(*, scenarios: Sequence[str] = ("line", "circle", "ellipse"), controller: str = "nn",
                    robust: Sequence[str] = ("sign", "tanh"), epsilon: float = 0.05,
                    horizon: float | None = None, model: str | None = None) -> dict:
    """Simulate every gain set of :func:`study_gain_sets` on each scenario (``horizon``: override
    ``T``) and collect metrics and the linearised loop's poles (plain, JSON-able data).
    ``model``: a resolved model name (default the paper's), the plant's and the controller's."""
    rows = []
    lin_model = {"model": model} if model is not None else {}
    sim_models = {"plant_model": model, "controller_model": model} if model is not None else {}
    for name in scenarios:
        base = _scenario(name)
        if horizon is not None:
            base = base.with_overrides({"T": float(horizon)})
        v_r, w_r = operating_point(base)
        for label, spec in study_gain_sets(base, model).items():
            sc = base.with_overrides(spec["overrides"]) if spec["overrides"] else base
            lin = {}
            for rb in ("none", "tanh"):
                key = f"closed/{rb}"
                if reference_is_constant(sc):
                    s = summarize(linearize("closed", v_r=v_r, omega_r=w_r, gains=sc.gains,
                                            params=model_parameter_values(model, sc), robust=rb, epsilon=epsilon,
                                            **lin_model))
                    lin[key] = {"max_real": s["max_real"], "min_zeta": s["min_zeta"], "wn_max": s["wn_range"][1]}
                else:
                    lap = lap_extremes(sc, "closed", n=100, gains=sc.gains, robust=rb, epsilon=epsilon, **lin_model)
                    lin[key] = {"max_real": lap["max_real"], "min_zeta": lap["min_zeta"], "wn_max": lap["wn_max"]}
            for rb in robust:
                try:
                    res = simulate(scenario=sc, controller=controller, robust=rb, epsilon=epsilon, **sim_models)
                    metrics = compute_metrics(res)
                    metrics["max_abs_torque"] = (float(np.nanmax(np.abs(res.tau))) if res.tau.size else None)
                    status = "ok" if res.success and not metrics["diverged"] else "diverged"
                    message = res.message
                except Exception as exc:  # noqa: BLE001 - a failed run is a row, not a crash of the study
                    metrics, status, message = {}, "failed", f"{type(exc).__name__}: {exc}"
                metrics.pop("weights_final", None)
                rows.append({"scenario": base.name, "gains": label, "robust": rb,
                             "k": [sc.gains.k1, sc.gains.k2, sc.gains.k3], "K4": list(sc.gains.K4),
                             "linearized": lin, "metrics": metrics, "status": status, "message": message})
    out = {
        "format": "nhbot-gains-study/1",
        "controller": controller, "epsilon": epsilon, "robust": list(robust), "horizon": horizon,
        "designs": {_scenario(name).name: {k: v["design"] for k, v in study_gain_sets(name, model).items()}
                    for name in scenarios},
        "operating_points": {_scenario(name).name: operating_point(_scenario(name)) for name in scenarios},
        "spec": {"place": STUDY_PLACE, "lqr": {"Q": "I3", "R": "I2"},
                 "velocity": f"bandwidth = {STUDY_SEPARATION:g} x the kinematic loop's largest |pole|, K4 = bandwidth * diag(Mbar)"},
        "rows": rows,
    }
    if model is not None:  # a model other than the default: named in the study
        out["model"] = model
    return out
