"""Numerical verification of the Lyapunov decrease (Hu & Yang, section 2.3).

Two kinds of evidence, both from the generated functions of :mod:`toolbox.analysis.lyapunov`:

Region checks (:func:`run_region_check`)
    For a controller and a condition (the model's ``d``, the robust term, the
    disturbance bound, ...) L_dot of the closed-loop vector field is evaluated
    on N points of a :class:`~toolbox.analysis.region.Region` in one mapped call, then
    maximised locally from many starts with IPOPT
    (:func:`toolbox.analysis.adversarial.adversarial_search`).  A point *violates* when
    ``L_dot > tol_rel * scale + tol_abs`` (``scale``: the sum of the absolute
    values of the monomials of L_dot at the point, i.e. the size of what has
    to cancel).  Verdict: ``decrease-verified-on-region`` when no sample and no
    local maximum violates, else ``counterexample-found`` with the worst point.
    Sampling and local search are evidence, not proof; a verified verdict is
    backed by the symbolic decomposition of the derivation when its left-over
    is zero for the condition (reported in ``backed_by``).

Trajectory checks (:func:`run_trajectory_check`)
    Along a simulated run (``toolbox.sim.simulate.simulate``) L(t) and the exact
    L_dot(t) at every sample (measured state, the scenario's disturbance as
    taud), finite differences of L beside it on smooth segments, and the jumps
    of L at events that change the true parameters (payload drop: phi jumps,
    so phi_tilde and L jump; reported as jumps, not violations).

:func:`run_verify` runs both for :class:`VerifySettings` and returns a :class:`VerifyRun`
(plain data and arrays, no files); :mod:`toolbox.report.verify` renders and writes
``verify.json``, ``verify.md`` and the figures.
"""
from __future__ import annotations

import math
import time
from dataclasses import dataclass, field, replace
from typing import Any, Callable, Mapping, Sequence

import numpy as np

from toolbox.core import portable as pm
from toolbox.analysis.adversarial import adversarial_search
from toolbox.errors import UsageError, unknown_name
from toolbox.analysis.lyapunov import LyapunovFunctions, Switches, evaluate_state, lyapunov_functions
from toolbox.analysis.region import Region, point_names, sample_region
from toolbox.model.scenario import Scenario, load_scenario

__all__ = [
    "CONTROLLERS",
    "PAPER_SCENARIOS",
    "VERDICT_OK",
    "VERDICT_BAD",
    "Condition",
    "VerifySettings",
    "default_conditions",
    "run_region_check",
    "run_trajectory_check",
    "run_verify",
]

VERDICT_OK = "decrease-verified-on-region"
VERDICT_BAD = "counterexample-found"
PAPER_SCENARIOS = ("line", "circle", "ellipse")
# The controllers with a learning law, and the switches their L_dot is evaluated with.
CONTROLLERS: dict[str, dict] = {
    "nn": {"sigma_W": 1.0, "kappa": 1.0,
           "description": "derived learning law Wdot = +Gamma Y^T e_c (sigma_W = +1), kinematic cancellation"},
    "nn-printed": {"sigma_W": -1.0, "kappa": 1.0,
                   "description": "learning law as printed in (38), Wdot = -Gamma Y^T e_c (sigma_W = -1)"},
}
ROBUST = ("sign", "tanh")


# --------------------------------------------------------------------------- settings


@dataclass(frozen=True)
class Condition:
    """One region check: a controller and the circumstances it is checked under.

    ``b_d`` / ``v_r_min`` override the base region's; ``outside_assumptions``
    marks a check that asks, explicitly, for a region outside the proof's
    assumptions (it is refused otherwise).
    """

    label: str
    controller: str
    d: float = 0.0
    robust: str = "sign"
    epsilon: float = 0.05
    b_d: float | None = None
    v_r_min: float | None = None
    outside_assumptions: bool = False
    expect: str = ""  # what the symbolic result predicts, for the report

    def __post_init__(self) -> None:
        problems = []
        if self.controller not in CONTROLLERS:
            problems.append(str(unknown_name("controller", self.controller, CONTROLLERS)))
        if self.robust not in ROBUST:
            problems.append(f"unknown robust term {self.robust!r}; valid: {', '.join(ROBUST)}")
        if not (math.isfinite(self.epsilon) and self.epsilon > 0):
            problems.append(f"epsilon must be a finite number > 0, got {self.epsilon!r}")
        if not math.isfinite(self.d):
            problems.append(f"d must be finite, got {self.d!r}")
        if problems:
            raise UsageError(problems)

    def switches(self) -> Switches:
        c = CONTROLLERS[self.controller]
        if self.robust == "sign":
            return Switches(sigma_W=c["sigma_W"], kappa=c["kappa"], rho_sign=1.0, rho_tanh=0.0, epsilon=1.0)
        return Switches(sigma_W=c["sigma_W"], kappa=c["kappa"], rho_sign=0.0, rho_tanh=1.0, epsilon=self.epsilon)

    def region(self, base: Region) -> Region:
        changes: dict[str, Any] = {}
        if self.b_d is not None:
            changes["b_d"] = self.b_d
        if self.v_r_min is not None:
            changes["v_r_min"] = self.v_r_min
        if self.outside_assumptions:
            changes["allow_outside_assumptions"] = True
        return replace(base, **changes) if changes else base

    def to_dict(self) -> dict:
        d = {"label": self.label, "d": self.d, "robust": self.robust,
             "switches": self.switches().to_dict(), "outside_assumptions_requested": self.outside_assumptions}
        if self.robust == "tanh":
            d["epsilon"] = self.epsilon
        if self.b_d is not None:
            d["b_d"] = self.b_d
        if self.v_r_min is not None:
            d["v_r_min"] = self.v_r_min
        if self.expect:
            d["expected"] = self.expect
        return d


def default_conditions(epsilon: float = 0.05, kd_min: float = 1.0, *,
                       leftover: Mapping[str, Any] | None = None) -> tuple[Condition, ...]:
    """The checks of the report (the brief's list, plus v_r outside its assumption).

    ``leftover``: :func:`leftover_summary` of a model without the paper's offset ``d`` (a user
    model): the first check is then the derived law at the model's own parameters, expected
    from that model's left-over of L_dot, and the ``d = 0.1`` check (a paper parameter) is left
    out."""
    if leftover is not None:
        name = leftover["model_name"]
        expect = ("verified: left-over 0 (derived law)" if leftover["zero"] else
                  f"the left-over of L_dot for {name!r} is not zero: {leftover['factored']} (in "
                  f"{', '.join(leftover['parameters']) or 'no parameter'}): decrease fails where it outweighs the "
                  "non-positive terms")
        head: tuple[Condition, ...] = (
            Condition(f"derived law, {name}'s parameters", "nn", expect=expect),
            Condition(f"printed law (38), {name}'s parameters", "nn-printed",
                      expect="counterexample: left-over 2 phit^T Y^T e_c"),
        )
    else:
        head = (
            Condition("derived law, d = 0", "nn", expect="verified: left-over 0 (derived laws, d = 0)"),
            Condition("printed law (38), d = 0", "nn-printed", expect="counterexample: left-over 2 phit^T Y^T e_c"),
            Condition("derived law, d = 0.1", "nn", d=0.1, expect="counterexample: left-over -2 k1 d e2 (...)"),
        )
    return head + (
        Condition(f"derived law, tanh layer eps = {epsilon:g}", "nn", robust="tanh", epsilon=epsilon,
                  expect="counterexample inside the layer |e_c,i| < eps atanh(b_d / k_d,i)"),
        Condition(f"derived law, b_d = {1.5 * kd_min:g} > k_d (outside (30))", "nn", b_d=1.5 * kd_min,
                  outside_assumptions=True, expect="counterexample for |e_c,i| < (b_d - k_d,i) / k4_i"),
        Condition("derived law, v_r down to -0.5 (outside v_r > 0)", "nn", v_r_min=-0.5,
                  outside_assumptions=True, expect="counterexample where v_r < 0 and sin(e3) != 0"),
    )


@dataclass(frozen=True)
class VerifySettings:
    """Everything :func:`run_verify` needs; validated on construction (one UsageError)."""

    controllers: tuple[str, ...] = ("nn", "nn-printed")
    scenarios: tuple[str, ...] = PAPER_SCENARIOS
    samples: int = 1_000_000
    seed: int = 0
    starts: int = 8  # per sign pattern: this many best samples and this many random points
    tol_rel: float = 1e-9
    tol_abs: float = 1e-12
    region: Region | None = None  # None: the default Region with the gains' k_d
    conditions: tuple[Condition, ...] | None = None  # None: default_conditions()
    gains_scenario: str = "line"  # where the region checks take gains and m, I, R, r from
    model: str = "paper"
    epsilon: float = 0.05
    threads: int = 2
    region_checks: bool = True
    trajectories: bool = True

    def __post_init__(self) -> None:
        problems = []
        for c in self.controllers:
            if c not in CONTROLLERS:
                problems.append(str(unknown_name("controller", c, CONTROLLERS)))
        if not self.controllers:
            problems.append("give at least one controller")
        if not isinstance(self.samples, int) or self.samples < 1:
            problems.append(f"samples must be an integer >= 1, got {self.samples!r}")
        if not isinstance(self.starts, int) or self.starts < 0:
            problems.append(f"starts must be an integer >= 0, got {self.starts!r}")
        for name in ("tol_rel", "tol_abs"):
            v = getattr(self, name)
            if not (isinstance(v, (int, float)) and math.isfinite(v) and v >= 0):
                problems.append(f"{name} must be a finite number >= 0, got {v!r}")
        if not (math.isfinite(self.epsilon) and self.epsilon > 0):
            problems.append(f"epsilon must be a finite number > 0, got {self.epsilon!r}")
        if not isinstance(self.threads, int) or self.threads < 1:
            problems.append(f"threads must be an integer >= 1, got {self.threads!r}")
        if problems:
            raise UsageError(problems)

    def to_dict(self) -> dict:
        return {"controllers": list(self.controllers), "scenarios": list(self.scenarios),
                "samples": self.samples, "seed": self.seed, "starts_per_pattern": self.starts,
                "tol_rel": self.tol_rel, "tol_abs": self.tol_abs, "gains_scenario": self.gains_scenario,
                "model": self.model, "epsilon": self.epsilon, "threads": self.threads}


def tolerance(scale, tol_rel: float, tol_abs: float):
    """The threshold L_dot must exceed to count as a violation."""
    return tol_rel * np.asarray(scale) + tol_abs


# --------------------------------------------------------------------------- region checks


def _params_with_d(fns: LyapunovFunctions, scenario: Scenario, d: float) -> np.ndarray:
    from toolbox.model.params import model_values

    # one rule (toolbox.model.params): a user model's nominal values < the scenario's [params];
    # the condition's d (if the model has one)
    values = {**model_values(fns.model, scenario), "d": d}
    missing = [n for n in fns.param_names if n not in values]
    if missing:
        raise UsageError(f"the scenario gives no value for the model parameters {', '.join(missing)}")
    return np.array([values[n] for n in fns.param_names], float)


def _layer_analysis(cond: Condition, region: Region, gains, Z, viol, best_val) -> dict | None:
    """Closed-form expectations at d = 0 for the derived law: the violating set and sup L_dot."""
    if cond.d != 0 or CONTROLLERS[cond.controller]["sigma_W"] != 1:
        return None
    k4 = np.asarray(gains.K4, float)
    kd = np.asarray(gains.kd, float)
    b = region.b_d
    out: dict[str, Any] = {}
    if cond.robust == "tanh":
        eps = cond.epsilon
        width = eps * np.arctanh(np.minimum(b / kd, 1 - 1e-16))
        e = np.linspace(0, float(width.max()) * 1.2 + 1e-12, 200001)
        sup = [float(np.max(b * e - kd[i] * e * pm.tanh(e / eps) - k4[i] * e**2)) for i in range(2)]
        out.update(kind="tanh boundary layer", epsilon=eps, layer_half_width=width.tolist(),
                   layer_rule="L_dot > 0 needs |e_c,i| < eps * atanh(b_d / k_d,i) for some i "
                              "(e_i (taud_i - k_d,i tanh(e_i/eps)) > 0 only there)")
    else:
        excess = np.maximum(b - kd, 0.0)
        if not excess.any():
            return None
        width = excess / k4
        sup = (excess**2 / (4 * k4)).tolist()
        out.update(kind="disturbance above k_d", layer_half_width=width.tolist(),
                   layer_rule="L_dot > 0 needs |e_c,i| < (b_d - k_d,i) / k4_i for some i")
    out["predicted_sup_L_dot"] = float(sum(sup))
    out["predicted_sup_rule"] = ("sum_i max_e [b_d |e| - k_d,i |e| rho(e) - k4_i e^2] at e1 = 0, sin(e3) = 0, "
                                 "taud_i = +-b_d (the other terms are <= 0 and vanish there)")
    out["found_sup_L_dot"] = best_val
    if viol.any():
        ec = np.abs(Z[viol][:, 3:5])
        inside = np.any(ec < width[None, :] * (1 + 1e-9), axis=1)
        out["violating_samples"] = int(viol.sum())
        out["max_abs_e_c_violating"] = ec.max(axis=0).tolist()
        out["fraction_violating_inside_layer"] = float(inside.mean())
    return out


def has_offset(fns: LyapunovFunctions) -> bool:
    """Whether the model has the paper's parameter ``d`` (the conditions vary it)."""
    return "d" in fns.param_names


def leftover_summary(fns: LyapunovFunctions) -> dict:
    """The left-over term of L_dot for the derived law (sigma_W = 1, kappa = 1) of ``fns``'s
    model, from the derivation (``L_dot_leftover_derived``): the expression, its factored form
    (SymPy ``factor``: e.g. ``(a m_b - l_c m_c)`` for a mass centre off the axle), the model
    parameters it contains and whether it is zero."""
    import sympy as sp  # noqa: PLC0415 - the report's text only

    from toolbox.model.loader import is_builtin, load_model  # noqa: PLC0415

    text = str(fns.meta.get("leftover_derived", ""))
    expr = sp.sympify(text) if text else sp.Integer(0)
    names = {str(x) for x in expr.free_symbols}
    params = [p for p in fns.param_names if p in names]
    model_name = fns.model if is_builtin(fns.model) else load_model(fns.model).name
    try:
        factored = str(sp.factor(expr))
    except (sp.PolynomialError, NotImplementedError, ValueError):  # pragma: no cover - kept as derived
        factored = text
    return {"model": fns.model, "model_name": model_name, "expression": text, "factored": factored,
            "parameters": params, "zero": bool(expr == 0),
            "source": "derivation.control (key 'L_dot_leftover_derived' of derive()): what is left of L_dot "
                      "after the non-positive terms and the robust group, for the derived law"}


def _backing(fns: LyapunovFunctions, cond: Condition, region: Region) -> dict:
    """Which symbolic result supports a decrease verdict for this condition (if any)."""
    sw = cond.switches()
    cases = fns.meta.get("leftover_cases", {})
    zero_d0 = cases.get("derived laws, d = 0", fns.meta.get("leftover_derived")) == "0"
    zero_any = fns.meta.get("leftover_derived") == "0"
    applies = (sw.sigma_W == 1 and sw.kappa == 1 and sw.rho_sign == 1 and sw.rho_tanh == 0
               and region.within_assumptions and (zero_any or (cond.d == 0 and zero_d0)))
    if not applies:
        reasons = []
        if sw.sigma_W != 1:
            reasons.append("sigma_W = -1: left-over 2 phit^T Y^T e_c")
        if sw.rho_tanh != 0:
            reasons.append("tanh robust term: e_c^T (taud - k_d tanh(e_c/eps)) is not <= 0 near e_c = 0")
        if cond.d != 0 and not zero_any and has_offset(fns):
            reasons.append(f"d = {cond.d:g}: left-over {fns.meta.get('leftover_derived')}")
        elif not zero_any and not (cond.d == 0 and zero_d0):
            reasons.append(f"the left-over of L_dot for model {fns.model!r} is not zero: "
                           f"{fns.meta.get('leftover_derived')}")
        if not region.within_assumptions:
            reasons.append("region outside the assumptions: " + "; ".join(region.outside))
        return {"symbolic": False, "reasons": reasons}
    return {
        "symbolic": True,
        "result": ("derivation.control.derive_control: L_dot = sum(L_dot_terms) + robust_group + L_dot_leftover "
                   "with L_dot_leftover = 0 for the derived switches (sigma_W = 1, kappa = 1)"
                   + ("" if zero_any else " at d = 0") + " (key 'L_dot_leftover_derived' of derive())"),
        "terms": fns.meta.get("terms", []),
        "robust_group": fns.meta.get("robust"),
        "why_non_positive": ("each L_dot_term is a negative coefficient times squares for v_r > 0 "
                             "(region: v_r >= v_r_min > 0); robust_group = sum_i e_i (taud_i - k_d,i sgn(e_i)) "
                             "<= sum_i |e_i| (b_d - k_d,i) <= 0 since |taud_i| <= b_d < k_d,i"),
        "proof_conditions": _proof_conditions(),
    }


def _proof_conditions() -> list[str]:
    """The proof's stated conditions, from the derivation (imported here: it loads SymPy)."""
    from derivation.control import CONDITIONS  # noqa: PLC0415

    return list(CONDITIONS)


def _closed_loop_state(fns: LyapunovFunctions, z: np.ndarray, c: np.ndarray, switches: Switches) -> dict:
    """The point as a closed-loop state: robot at the origin heading 0, the reference pose from e_M."""
    vals = fns.at_point(z, c)
    pt = fns.split_point(z)
    e = pt["e"]
    vc = np.asarray(vals["vc"])
    nu = vc - e[3:5]
    W = np.asarray(vals["phi"]) - pt["phit"]
    ref7 = np.array([e[0], e[1], e[2], *pt["ref"]])
    cs = fns.split_constants(c)
    st = fns.state(pose=np.zeros(3), nu=nu, W=W, ref=ref7, taud=pt["taud"], gains=cs["gains"],
                   params=cs["params"], switches=switches.as_array())
    return {
        "pose": {"x": 0.0, "y": 0.0, "theta": 0.0},
        "velocity": {"v": float(nu[0]), "omega": float(nu[1])},
        "commanded_velocity": {"v_c": float(vc[0]), "omega_c": float(vc[1])},
        "weights": [float(w) for w in W],
        "true_parameters_phi": [float(x) for x in vals["phi"]],
        "reference": dict(zip(("x_r", "y_r", "theta_r", "v_r", "omega_r", "vdot_r", "omegadot_r"),
                              map(float, ref7))),
        "taud": [float(x) for x in pt["taud"]],
        "L": float(vals["L"]),
        "decomposition": {
            "terms": dict(zip(fns.meta.get("terms", []), map(float, vals["terms"]))),
            "robust_group": float(vals["robust"]),
            "leftover": float(vals["leftover"]),
        },
        "L_dot_from_state_function": float(st["L_dot"]),
    }


def run_region_check(fns: LyapunovFunctions, cond: Condition, base: Region, scenario: Scenario, *,
                     samples: int, seed: int = 0, starts: int = 8, tol_rel: float = 1e-9,
                     tol_abs: float = 1e-12, threads: int = 2, keep_points: bool = False) -> dict:
    """Sample L_dot over the region, search adversarially, and give a verdict (JSON-able dict)."""
    region = cond.region(base)
    sw = cond.switches()
    gains = fns.gains_vector(scenario.gains)
    params = _params_with_d(fns, scenario, cond.d)
    c = fns.constants(gains, params, sw)
    p = fns.n_weights
    names = point_names(p)
    t0 = time.perf_counter()
    Z = sample_region(region, samples, p, seed=seed)
    t_sample = time.perf_counter() - t0
    t0 = time.perf_counter()
    batch = fns.batch(samples, threads=threads)
    t_build = time.perf_counter() - t0
    t0 = time.perf_counter()
    Ld, scale = batch(Z, c)
    t_eval = time.perf_counter() - t0
    finite = np.isfinite(Ld)
    thr = tolerance(scale, tol_rel, tol_abs)
    viol = finite & (Ld > thr)
    order = np.argsort(-np.where(finite, Ld, -np.inf))
    lo, hi = region.bounds(p)
    rng = np.random.default_rng(seed + 1)
    obj_scale = max(1.0, float(np.max(np.abs(Ld[finite]))) if finite.any() else 1.0)
    search = adversarial_search(fns, lo, hi, c, sw, seeds=Z[order[: 64]], n_seeds=starts,
                                n_random=starts, rng=rng, objective_scale=obj_scale)
    search_viol = [m for m in search.maxima if m.L_dot > tolerance(m.scale, tol_rel, tol_abs)]
    i_best = int(order[0])
    best_sample = float(Ld[i_best])
    best_search = search.best
    if best_search is not None and best_search.L_dot > best_sample:
        z_best, val_best, sc_best, where = best_search.x, best_search.L_dot, best_search.scale, "search"
    else:
        z_best, val_best, sc_best, where = Z[i_best], best_sample, float(scale[i_best]), "sample"
    verdict = VERDICT_BAD if (viol.any() or search_viol) else VERDICT_OK
    notes = []
    if verdict == VERDICT_OK and val_best >= -float(tolerance(sc_best, tol_rel, tol_abs)):
        zp = dict(zip(names, map(float, z_best)))
        notes.append(
            "the largest L_dot found is 0 to within the tolerance, at e1 = {e1:.2g}, e3 = {e3:.2g}, "
            "e4 = {e4:.2g}, e5 = {e5:.2g} with e2 = {e2:.3g} free: L_dot is only negative SEMI-definite "
            "(every non-positive term, the robust group and the left-over vanish when e1 = e4 = e5 = 0 and "
            "sin e3 = 0, whatever e2 and phi_tilde), so the argument gives boundedness; convergence of e2 needs "
            "LaSalle/Barbalat and phi_tilde need not converge".format(**zp))
    argmax = {
        "found_by": where,
        "point": dict(zip(names, map(float, z_best))),
        "L_dot": float(val_best),
        "tolerance_at_point": float(tolerance(sc_best, tol_rel, tol_abs)),
        "scale_at_point": float(sc_best),
        "closed_loop_state": _closed_loop_state(fns, z_best, c, sw),
    }
    out = {
        "controller": cond.controller,
        "condition": cond.to_dict(),
        "region": region.to_dict(p),
        "samples": int(samples),
        "nonfinite_samples": int((~finite).sum()),
        "violations": int(viol.sum()),
        "violation_fraction": float(viol.mean()),
        "max_L_dot": float(val_best),
        "max_L_dot_samples": best_sample,
        "max_L_dot_search": None if best_search is None else float(best_search.L_dot),
        "argmax": argmax,
        "verdict": verdict,
        "search": {
            "method": "IPOPT (casadi.nlpsol) multi-start local maximisation of L_dot; "
                      + ("sign robust term: one smooth problem per orthant of (e4, e5) with sgn(e_i) = s_i "
                         "(exact there, faces included)" if sw.rho_sign else "smooth (tanh) L_dot, whole box"),
            "patterns": [list(pt) for pt in search.patterns],
            "solves": search.solves,
            "statuses": search.statuses,
            "local_maxima_violating": len(search_viol),
            "best_local_maxima": sorted((float(m.L_dot) for m in search.maxima), reverse=True)[:5],
            "wall_time_s": search.wall_time,
        },
        "backed_by": _backing(fns, cond, region) if verdict == VERDICT_OK else None,
        "notes": notes,
        "analysis": _layer_analysis(cond, region, scenario.gains, Z, viol, float(val_best)),
        "timings_s": {"sample": t_sample, "build_batch": t_build, "evaluate": t_eval,
                      "search": search.wall_time},
    }
    if keep_points:
        out["_points"] = {"Z": Z, "L_dot": Ld, "violating": viol}
    return out


# --------------------------------------------------------------------------- trajectories


def _taud_along(result, scenario: Scenario) -> tuple[np.ndarray, str]:
    """The reduced disturbance at every sample: the simulator's if it recorded one, else the
    scenario's Coulomb friction (39) at the recorded velocities."""
    n1 = result.t.size
    for key in ("taud", "tau_d", "taud_bar", "disturbance", "friction"):
        arr = result.extras.get(key)
        if arr is not None and np.shape(arr) == (n1, 2):
            return np.asarray(arr, float), f"result.extras[{key!r}]"
    if scenario.friction is None:
        return np.zeros((n1, 2)), "none (no friction in the scenario)"
    return scenario.friction.levels(result.t) * np.sign(result.nu), \
        "scenario friction (39): [(f1 + f(t)) sgn(v), (f2 + f(t)) sgn(omega)] at the recorded velocities"


SMOOTH_GUARD = 10  # intervals kept away from a sign change or an event on either side
SWITCH_MARGIN = 10.0  # |x| must exceed this many one-step excursions caused by a switching term


def _smooth_intervals(result, e_c: np.ndarray, events: Sequence[float], *, switch_jump: np.ndarray | None = None,
                      Mbar: np.ndarray | None = None, guard: int = SMOOTH_GUARD) -> np.ndarray:
    """Intervals [t_k, t_k+1] on which L is smooth, so that finite differences can be compared
    with the exact L_dot: at least ``guard`` intervals away from a sign change of v, omega, e4, e5
    (friction and the sign robust term switch there) and from an event, and with
    ``|v|, |omega|, |e4|, |e5|`` above ``SWITCH_MARGIN * dt * |Mbar^-1 J|`` at both ends, where
    ``J`` is the jump of the generalized force when the switching terms flip (``2 (k_d rho_sign
    + |taud|)``): closer to the switching surface a sliding-mode chatter can cross it between
    the RK4 stages of one step while both samples have the same sign."""
    X = np.column_stack([result.nu, e_c])
    s = np.sign(X)
    bad = ~(np.all(s[1:] == s[:-1], axis=1) & np.all(s != 0, axis=1)[1:] & np.all(s != 0, axis=1)[:-1])
    t = result.t
    for t_ev in events:
        bad |= (t[:-1] < t_ev + 1e-12) & (t[1:] > t_ev - 1e-12)
    if switch_jump is not None and Mbar is not None:
        dt = np.diff(t)
        Minv = np.linalg.inv(Mbar.reshape(-1, 2, 2, order="F")) if Mbar.ndim == 2 else None
        if Minv is not None and np.all(np.isfinite(Minv)):
            excursion = np.abs(np.einsum("kij,kj->ki", Minv, switch_jump))  # per sample, per velocity
            thr = SWITCH_MARGIN * np.concatenate([dt[:1], dt])[:, None] * excursion
            near = np.any(np.abs(X) < np.column_stack([thr, thr]), axis=1)
            bad |= near[1:] | near[:-1]
    if guard > 0 and bad.any():
        # dilate by ``guard`` on either side; slicing the full convolution keeps the length even
        # when the run has fewer intervals than the kernel (mode="same" returns max(M, N) samples)
        kernel = np.ones(2 * guard + 1)
        bad = np.convolve(bad.astype(float), kernel, mode="full")[guard:guard + bad.size] > 0
    return ~bad


def run_trajectory_check(fns: LyapunovFunctions, result, scenario: Scenario, controller: str, *,
                         robust: str = "sign", epsilon: float = 0.05, tol_rel: float = 1e-9,
                         tol_abs: float = 1e-12, region: Region | None = None) -> tuple[dict, dict]:
    """L(t), exact L_dot(t), finite differences and jumps along ``result``; with ``region``,
    also how much of the run lies inside the region box (e3 taken modulo 2 pi).

    Returns (JSON-able summary, arrays for the figures)."""
    from toolbox.model.params import model_values, values_at

    values = model_values(fns.model, scenario)  # one rule: a user model's nominal < the scenario's [params]
    cond = Condition("trajectory", controller, d=values.get("d", 0.0), robust=robust, epsilon=epsilon)
    sw = cond.switches()
    t = result.t
    n1 = t.size
    gains = fns.gains_vector(scenario.gains)
    params = np.array([fns.params_vector(values_at(fns.model, scenario, float(tk), values)) for tk in t])
    taud, taud_source = _taud_along(result, scenario)
    W = result.W if result.W.shape[1] == fns.n_weights else np.zeros((n1, fns.n_weights))
    ev = evaluate_state(fns, pose=result.q, nu=result.nu, W=W, ref=result.reference, taud=taud,
                        gains=gains, params=params, switches=sw)
    L, Ld, scale = ev["L"], ev["L_dot"], ev["scale"]
    finite = np.isfinite(L) & np.isfinite(Ld)
    thr = tolerance(scale, tol_rel, tol_abs)
    pos = finite & (Ld > thr)
    # events that change the true parameters: L jumps there
    jumps = []
    param_events = []
    if scenario.payload is not None:
        t_ev = scenario.payload.time
        k = int(np.searchsorted(t, t_ev - 1e-9 * scenario.dt))
        if k < n1:
            before = evaluate_state(fns, pose=result.q[k:k + 1], nu=result.nu[k:k + 1], W=W[k:k + 1],
                                    ref=result.reference[k:k + 1], taud=taud[k:k + 1], gains=gains,
                                    params=fns.params_vector(values), switches=sw)
            jumps.append({"time": float(t[k]), "label": f"payload change m = {scenario.payload.m:g}, "
                                                          f"I = {scenario.payload.I:g} (phi jumps)",
                          "L_before": float(before["L"][0]), "L_after": float(L[k]),
                          "delta_L": float(L[k] - before["L"][0]),
                          "phit_before": np.asarray(before["phit"]).ravel().tolist(),
                          "phit_after": np.asarray(ev["phit"][k]).ravel().tolist()})
            param_events.append(float(t[k]))
    other_events = [(float(te), label) for te, label in scenario.events
                    if scenario.payload is None or abs(te - scenario.payload.time) > 1e-12]
    # finite differences of L against the trapezoid of the exact L_dot on smooth intervals
    dt = np.diff(t)
    fd = np.diff(L) / dt
    trap = 0.5 * (Ld[1:] + Ld[:-1])
    jump = 2.0 * (np.asarray(scenario.gains.kd, float)[None, :] * sw.rho_sign + np.abs(taud))
    smooth = _smooth_intervals(result, ev["e"][:, 3:5], [te for te, _ in scenario.events],
                               switch_jump=jump, Mbar=ev["Mbar"]) & np.isfinite(fd) & np.isfinite(trap)
    if smooth.any():
        err = np.abs(fd - trap)[smooth]
        ref_scale = max(float(np.max(np.abs(trap[smooth]))), 1e-300)
        rel = err / np.maximum(np.abs(trap[smooth]), 1e-3 * ref_scale)
        fd_summary = {"intervals_compared": int(smooth.sum()), "intervals_total": int(smooth.size),
                      "max_abs_error": float(err.max()), "median_abs_error": float(np.median(err)),
                      "max_abs_error_over_max_abs_L_dot": float(err.max() / ref_scale),
                      "max_rel_error": float(rel.max()), "median_rel_error": float(np.median(rel)),
                      "rule": "(L[k+1] - L[k]) / dt against (L_dot[k] + L_dot[k+1]) / 2 on intervals at least "
                              f"{SMOOTH_GUARD} steps away from a sign change of v, omega, e4, e5 and from an "
                              f"event, with |v|, |omega|, |e4|, |e5| above {SWITCH_MARGIN:g} dt |Mbar^-1 J| "
                              "(J: the jump of the switching forces), i.e. away from sliding-mode chatter; "
                              "O(dt^2) agreement expected when the simulator applies the control law "
                              "continuously"}
    else:
        fd_summary = {"intervals_compared": 0, "intervals_total": int(smooth.size)}
    # the flow's share of the change of L: L(T) - L(0) minus the jumps
    jump_total = sum(j["delta_L"] for j in jumps)
    k_max = int(np.nanargmax(np.where(finite, Ld, -np.inf))) if finite.any() else 0
    summary = {
        "scenario": scenario.name,
        "controller": controller,
        "robust": robust,
        "switches": sw.to_dict(),
        "samples": int(n1),
        "nonfinite_samples": int((~finite).sum()),
        "success": bool(result.success),
        "fraction_L_dot_positive": float(pos[finite].mean()) if finite.any() else None,
        "samples_L_dot_positive": int(pos.sum()),
        "max_L_dot": float(Ld[k_max]) if finite.any() else None,
        "max_L_dot_time": float(t[k_max]),
        "L0": float(L[0]),
        "L_final": float(L[-1]),
        "L_max": float(np.nanmax(L)),
        "jumps": jumps,
        "L_change_by_flow": float(L[-1] - L[0] - jump_total),
        "other_events": [{"time": te, "label": label, "effect": "taud steps: L_dot jumps, L is continuous"}
                         for te, label in other_events],
        "taud_source": taud_source,
        "max_abs_taud": np.max(np.abs(taud), axis=0).tolist(),
        "finite_difference_check": fd_summary,
    }
    if region is not None:
        e = np.array(ev["e"], float)
        e[:, 2] = np.pi - np.mod(np.pi - e[:, 2], 2 * np.pi)  # L and L_dot are 2 pi-periodic in e3
        Zt = np.column_stack([e, ev["phit"], result.reference[:, 3:7], taud])
        lo, hi = region.bounds(fns.n_weights)
        inside = np.all((Zt >= lo) & (Zt <= hi), axis=1)
        names = point_names(fns.n_weights)
        outside_by = {n: float(np.mean((Zt[:, j] < lo[j]) | (Zt[:, j] > hi[j])))
                      for j, n in enumerate(names) if np.any((Zt[:, j] < lo[j]) | (Zt[:, j] > hi[j]))}
        summary["fraction_in_region"] = float(inside[finite].mean()) if finite.any() else None
        summary["outside_region_by_coordinate"] = outside_by
    for key, mine in (("L", L), ("L_dot", Ld)):  # the simulator's own record, if any (a cross-check)
        theirs = result.extras.get(key)
        if theirs is not None and np.shape(theirs) == mine.shape and np.isfinite(theirs).any():
            summary[f"max_abs_diff_to_simulator_{key}"] = float(np.nanmax(np.abs(np.asarray(theirs) - mine)))
    arrays = {"t": t, "L": L, "L_dot": Ld, "fd": fd, "fd_t": 0.5 * (t[1:] + t[:-1]), "smooth": smooth,
              "positive": pos, "jumps": [(j["time"], j["delta_L"]) for j in jumps],
              "events": list(scenario.events)}
    return summary, arrays


# --------------------------------------------------------------------------- the run


@dataclass
class VerifyRun:
    settings: VerifySettings
    region: Region
    checks: list = field(default_factory=list)
    trajectories: list = field(default_factory=list)
    arrays: dict = field(default_factory=dict)  # (scenario, controller) -> trajectory arrays
    points: dict = field(default_factory=dict)  # check index -> sampled points (for figures)
    meta: dict = field(default_factory=dict)
    timings: dict = field(default_factory=dict)
    notes: list = field(default_factory=list)
    leftover: dict = field(default_factory=dict)  # leftover_summary() for a model without the paper's d

    def to_json(self) -> dict:
        s = self.settings
        extra = {"leftover": self.leftover} if self.leftover else {}
        return {**extra,
            "format": "nhbot-lyapunov-verify/1",
            "region": {**self.region.to_dict(self.meta.get("n_weights")),
                       "coordinates": list(point_names(self.meta.get("n_weights", 0))),
                       "gains_from_scenario": s.gains_scenario,
                       "note": "checks may override b_d, v_r_min (see each check's region)"},
            "tolerance": {"rule": "violation when L_dot > tol_rel * scale + tol_abs; scale = sum of |monomials| "
                                  "of the expanded L_dot at the point (the size of the terms that cancel)",
                          "tol_rel": s.tol_rel, "tol_abs": s.tol_abs},
            "checks": [{k: v for k, v in c.items() if not k.startswith("_")} for c in self.checks],
            "trajectories": self.trajectories,
            "settings": s.to_dict(),
            "functions": self.meta,
            "timings_s": self.timings,
            "notes": self.notes,
            "evidence_statement": EVIDENCE,
        }


EVIDENCE = ("Sampling and local (IPOPT) search are evidence, not proof: a decrease verdict means no sample "
            "and no local maximum found had L_dot above the tolerance. It is backed by a proof only where "
            "the symbolic decomposition of the derivation has a zero left-over for the condition "
            "(see each check's backed_by). A counterexample is a point where the exact generated L_dot "
            "exceeds the tolerance: it refutes L_dot <= 0 on that region for that condition.")


def _default_simulate() -> Callable:
    from toolbox.sim.simulate import simulate  # noqa: PLC0415 - imported only when trajectories run

    return simulate


def run_verify(settings: VerifySettings, *, simulate: Callable | None = None,
               fns: LyapunovFunctions | None = None, progress: Callable[[str], None] | None = None,
               keep_points: bool = True) -> VerifyRun:
    say = progress or (lambda msg: None)
    t_all = time.perf_counter()
    t0 = time.perf_counter()
    fns = fns or lyapunov_functions(settings.model)
    t_fns = time.perf_counter() - t0
    gscen = load_scenario(settings.gains_scenario)
    region = settings.region or Region(kd=gscen.gains.kd)
    if tuple(region.kd) != tuple(float(k) for k in gscen.gains.kd):
        region = replace(region, kd=tuple(gscen.gains.kd))
    run = VerifyRun(settings, region, meta={**fns.meta, "key": fns.key,
                                             "functions": [fns.errors.name(), fns.orthant.name(), fns.state.name()]})
    run.timings["load_functions"] = t_fns
    if not has_offset(fns):  # a user model: its own left-over term of L_dot, its own parameters
        run.leftover = leftover_summary(fns)
    conditions = settings.conditions or default_conditions(settings.epsilon, min(gscen.gains.kd),
                                                           leftover=run.leftover or None)
    if settings.region_checks:
        for cond in conditions:
            if cond.controller not in settings.controllers:
                continue
            say(f"region check: {cond.controller} / {cond.label}")
            res = run_region_check(fns, cond, region, gscen, samples=settings.samples, seed=settings.seed,
                                   starts=settings.starts, tol_rel=settings.tol_rel, tol_abs=settings.tol_abs,
                                   threads=settings.threads, keep_points=keep_points)
            if keep_points:
                run.points[len(run.checks)] = res.pop("_points")
            run.checks.append(res)
    if settings.trajectories:
        sim = simulate or _default_simulate()
        for name in settings.scenarios:
            sc = load_scenario(name)
            for ctrl in settings.controllers:
                say(f"trajectory: {name} / {ctrl}")
                t0 = time.perf_counter()
                models = {} if settings.model == "paper" else {"plant_model": settings.model,
                                                                 "controller_model": settings.model}
                result = sim(scenario=sc, controller=ctrl, **models)
                t_sim = time.perf_counter() - t0
                t0 = time.perf_counter()
                summary, arrays = run_trajectory_check(fns, result, sc, ctrl, tol_rel=settings.tol_rel,
                                                       tol_abs=settings.tol_abs, region=run.region)
                summary["timings_s"] = {"simulate": t_sim, "evaluate": time.perf_counter() - t0}
                run.trajectories.append(summary)
                run.arrays[(name, ctrl)] = arrays
    run.timings["total"] = time.perf_counter() - t_all
    return run
