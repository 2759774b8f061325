"""Robust gain tuning over a campaign's distribution: CMA-ES with the proof's conditions kept.

``load_tune_spec(path_or_mapping, models=None) -> TuneSpec`` validates a tuning spec (TOML;
every problem named in one :class:`~toolbox.errors.UsageError`; the format is documented in
``docs/tuning-format.md``) and ``tune(spec, ...) -> TuneResult`` runs it.

What it does:

* The samples are those of a campaign spec (its scenarios, ``[vary]``, ``[options]``,
  ``nominal`` and ``[sample]`` method and seed; :mod:`toolbox.studies.campaign`), drawn once
  with ``runs = tune + heldout``: rows ``0 .. tune-1`` of each scenario are the *tuning*
  samples, rows ``tune .. tune+heldout-1`` the *held-out* ones (disjoint by construction:
  different rows of one draw).
* Each free gain is searched in ``[low, high]`` (``scale = "log"``: log-uniform coordinates)
  through a coordinate ``u`` in ``[0, 1]``; CMA-ES (``cma``, pycma) works on ``u`` with the
  box as its bounds and starts at the scenarios' own (the paper's) gains.  The bounds are
  checked at load time against the proof's conditions (:func:`proof_problems`: ``k_d > b_d``,
  positive gains, ``Gamma`` positive definite, ``v_r > 0`` ...): no candidate can violate them,
  and the chosen one is checked again.
* Every candidate runs on *all* tuning samples (common random numbers), one engine call
  per scenario (:func:`toolbox.analysis.streaming.simulate_metrics`).  Its fitness is the
  objective's statistic when every constraint holds, else ``PENALTY * (1 + violation)``.
* The reported gain set is the best feasible candidate that passes the proof's conditions
  and, for the controllers ``verify`` has a Lyapunov decomposition of (``nn``), the region
  check (:func:`toolbox.analysis.verify.run_region_check`) whenever the scenario's own
  gains pass it; a failing candidate is skipped for the next one, never reported.
* Held-out evaluation: the tuned set, the scenario's gains (``paper``), the ``place`` /
  ``lqr`` designs of :func:`toolbox.studies.gain_study.study_gain_sets` and an untuned
  controller of the user's choice run on the held-out samples; the improvement of each is a
  paired bootstrap interval (:func:`paired_improvement`).

Resume and determinism: after every generation the state (``tune-state.json`` in the work
directory: the candidates asked and their fitness, plain JSON, no pickle) is written
atomically.  ``resume=True`` replays it: a new optimiser with the same seed is asked again
(each replayed population is compared with the stored one, bit for bit) and told the stored
fitness, so that the continuation is the uninterrupted run's, bit for bit.  The numbers of
the global NumPy generator that pycma uses are saved and restored around each evaluation.  A state
of another spec, another pycma, another version of the toolbox's source
(:func:`toolbox.studies.chunks.source_digest`) or a damaged one is refused.
"""
from __future__ import annotations

import copy
import hashlib
import json
import math
import os
import sys
import time
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Callable, Mapping, Sequence

import numpy as np

from toolbox.core import checks
from toolbox.errors import UsageError

__all__ = ["TuneSpec", "FreeGain", "Constraint", "TuneResult", "load_tune_spec", "tune", "GAINS", "STATISTICS",
           "statistic", "proof_problems", "paired_improvement", "pareto_front", "STATE_FILE", "PENALTY"]

#: tunable gains: name -> (where: "gains" | "fierro_lewis" | "option", key, kind: "scalar" | "vector")
GAINS: dict[str, tuple[str, str, str]] = {
    "k1": ("gains", "k1", "scalar"), "k2": ("gains", "k2", "scalar"), "k3": ("gains", "k3", "scalar"),
    "K4": ("gains", "K4", "vector"), "kd": ("gains", "kd", "vector"), "Gamma": ("gains", "Gamma", "vector"),
    "F": ("fierro_lewis", "F", "scalar"), "G": ("fierro_lewis", "G", "scalar"),
    "kappa": ("fierro_lewis", "kappa", "scalar"), "kappa_e": ("fierro_lewis", "kappa_e", "scalar"),
    "K_Z": ("fierro_lewis", "K_Z", "scalar"),
    "epsilon": ("option", "epsilon", "scalar"),
}
#: gains that may be 0 (kappa: no e-modification); every other one must be > 0
_NONNEGATIVE = ("kappa",)
STATISTICS = ("mean", "median", "p90", "p95", "max", "cvar90", "cvar95")
SCALES = ("log", "linear")
STATE_FILE = "tune-state.json"
STATE_FORMAT = "nhbot-tune-state/1"
#: the fitness of an infeasible candidate: PENALTY * (1 + its total violation)
PENALTY = 1e12
NOT_CHECKED = "not-checked"  # the region check's verdict where the runs have no robust term
DEFAULT_B_D = 0.8  # the region's default b_d (toolbox.analysis.region.Region)

_TOP = {"name", "description", "controller", "campaign", "samples", "free", "objective", "constraints",
        "guarantees", "optimizer", "compare"}


# =========================================================================== the spec


@dataclass(frozen=True)
class FreeGain:
    """One free gain: searched in ``[low, high]``; a vector gain's entries are tied (one value)."""

    name: str
    low: float
    high: float
    scale: str = "log"

    def value(self, u: float) -> float:
        u = min(max(float(u), 0.0), 1.0)
        if self.scale == "log":
            return float(self.low * (self.high / self.low) ** u)
        return float(self.low + (self.high - self.low) * u)

    def coordinate(self, value: float) -> float:
        """``u`` of ``value`` (clipped into ``[0, 1]``)."""
        if self.scale == "log":
            u = math.log(value / self.low) / math.log(self.high / self.low) if value > 0 else 0.0
        else:
            u = (value - self.low) / (self.high - self.low)
        return min(max(u, 0.0), 1.0)


@dataclass(frozen=True)
class Constraint:
    """``statistic(metric) <= max`` over the tuning samples."""

    metric: str
    statistic: str
    max: float


@dataclass(frozen=True)
class TuneSpec:
    """A validated tuning spec (see the module doc); ``campaign``: the sampling, with
    ``runs = tune + heldout`` and the controllers to run."""

    name: str
    description: str
    controller: str
    campaign: Any  # CampaignSpec
    n_tune: int
    n_heldout: int
    free: tuple[FreeGain, ...]
    metric: str
    stat: str
    effort: str
    constraints: tuple[Constraint, ...]
    max_divergence: float
    b_d: float
    verify_samples: int
    seed: int
    generations: int
    population: int
    sigma0: float
    designs: tuple[str, ...]
    untuned: str | None
    bootstrap: int
    raw: Mapping[str, Any] = field(compare=False, repr=False)

    def to_dict(self) -> dict:
        return {"spec": copy.deepcopy(dict(self.raw)), "campaign": self.campaign.to_dict(),
                "cma": _cma_version()}

    @property
    def digest(self) -> str:
        from toolbox.core.jsonio import dumps  # noqa: PLC0415

        return hashlib.sha256(dumps(self.to_dict(), indent=None, sort_keys=True).encode()).hexdigest()

    @property
    def rows_tune(self) -> range:
        return range(0, self.n_tune)

    @property
    def rows_heldout(self) -> range:
        return range(self.n_tune, self.n_tune + self.n_heldout)


def _cma_version() -> str:
    try:
        import cma  # noqa: PLC0415
    except ImportError:
        return "missing"
    return str(cma.__version__)


def _read(source) -> tuple[dict, Path | None, str]:
    import tomllib  # noqa: PLC0415

    if isinstance(source, Mapping):
        return copy.deepcopy(dict(source)), None, "<spec>"
    if not isinstance(source, (str, os.PathLike)) or source == "":
        raise UsageError(f"the tuning spec must be a mapping (the TOML's tables) or the path of a TOML file, got "
                         f"{type(source).__name__} {checks.show(source)}")
    path = Path(os.fspath(source))
    try:
        text = path.read_text(encoding="utf-8")
    except (OSError, UnicodeDecodeError, ValueError) as exc:
        raise UsageError(f"tuning spec {str(path)!r}: cannot read it ({getattr(exc, 'strerror', None) or exc})"
                         ) from None
    try:
        return tomllib.loads(text), path.parent, str(path)
    except tomllib.TOMLDecodeError as exc:
        raise UsageError(f"tuning spec {str(path)!r}: TOML syntax error: {exc}") from None


def _table(data: Mapping, name: str, problems: list[str], valid: Sequence[str]) -> dict:
    t = data.get(name, {})
    if not isinstance(t, Mapping):
        problems.append(f"[{name}] must be a table, got {checks.show(t)}")
        return {}
    for k in sorted(set(t) - set(valid)):
        problems.append(f"unknown key {name}.{k} (valid: {', '.join(valid)})")
    return dict(t)


def _campaign_mapping(raw: Any, folder: Path | None, problems: list[str]) -> dict | None:
    """The campaign spec named by ``campaign`` (a TOML path relative to the tuning spec, or an
    inline table) as a mapping whose relative scenario files are made absolute."""
    import tomllib  # noqa: PLC0415

    if isinstance(raw, Mapping):
        data, base = copy.deepcopy(dict(raw)), folder
    elif isinstance(raw, str) and raw:
        path = Path(raw)
        if folder is not None and not path.is_absolute():
            path = folder / path
        try:
            data = tomllib.loads(path.read_text(encoding="utf-8"))
        except (OSError, UnicodeDecodeError) as exc:
            problems.append(f"campaign {raw!r}: cannot read {str(path)!r} "
                            f"({getattr(exc, 'strerror', None) or exc})")
            return None
        except tomllib.TOMLDecodeError as exc:
            problems.append(f"campaign {raw!r}: TOML syntax error: {exc}")
            return None
        base = path.parent
    else:
        problems.append(f"campaign must be the path of a campaign spec (TOML) or a [campaign] table, got "
                        f"{checks.show(raw)}")
        return None
    sc = data.get("scenario")
    entries = [{"base": sc}] if isinstance(sc, str) else sc
    if base is not None and isinstance(entries, list):
        for e in entries:
            if isinstance(e, dict) and isinstance(e.get("base"), str):
                b = e["base"]
                if (b.endswith(".toml") or "/" in b) and not Path(b).is_absolute():
                    e["base"] = str(base / b)
        data["scenario"] = entries
    return data


def proof_problems(controller: str, gains: Mapping[str, Any], *, b_d: float, v_r: float | None = None) -> list[str]:
    """The proof's conditions that ``gains`` (``{name: number or vector}``, the names of
    :data:`GAINS`) break for ``controller`` (empty: none).  Hu & Yang (``nn``, ``nn-printed``;
    ``derivation.control.CONDITIONS``): ``k1, k2, k3 > 0``, ``K4 > 0``, ``Gamma`` positive
    definite (diagonal: every entry > 0), ``k_d,i > b_d``, ``v_r > 0``.  Fierro & Lewis: ``F``,
    ``G`` positive definite, ``kappa >= 0``, ``K4 > 0``, ``k1..k3 > 0``.  Every other
    controller: the kinematic law's ``k1..k3 > 0`` and ``K4 > 0``."""
    out = []

    def entries(name):
        v = gains.get(name)
        if v is None:
            return None
        return [float(x) for x in (v if isinstance(v, (list, tuple, np.ndarray)) else [v])]

    for name in ("k1", "k2", "k3", "K4"):
        e = entries(name)
        if e is not None and not all(x > 0 for x in e):
            out.append(f"{name} = {e if len(e) > 1 else e[0]!r} must be > 0 (the proof's positive gains)")
    if controller in ("nn", "nn-printed"):
        e = entries("Gamma")
        if e is not None and not all(x > 0 for x in e):
            out.append(f"Gamma = {e!r} must be positive definite (every diagonal entry > 0)")
        e = entries("kd")
        if e is not None and not all(x > b_d for x in e):
            out.append(f"kd = {e!r} must exceed b_d = {b_d!r} in every entry (eq. (30): |taud_i| <= b_d < k_d,i)")
    if controller == "fierro-lewis":
        for name in ("F", "G", "K_Z"):
            e = entries(name)
            if e is not None and not all(x > 0 for x in e):
                out.append(f"{name} = {e!r} must be positive definite (> 0)")
        e = entries("kappa")
        if e is not None and not all(x >= 0 for x in e):
            out.append(f"kappa = {e!r} must be >= 0")
    if v_r is not None and not v_r > 0:
        out.append(f"the reference speed v_r = {v_r!r} must be > 0 (the kinematic law's proof)")
    return out


def load_tune_spec(source, *, models: Mapping[str, Any] | None = None) -> TuneSpec:
    """Validate a tuning spec (a TOML path or a mapping); every problem at once as a
    :class:`UsageError`.  ``models``: ``{"plant_model": REF, "controller_model": REF}`` (what
    ``--model`` gives; a spec file names built-in models only)."""
    from toolbox.model.controllers import CONTROLLERS  # noqa: PLC0415
    from toolbox.studies import campaign as C  # noqa: PLC0415

    data, folder, where = _read(source)
    problems: list[str] = []
    for k in sorted(set(data) - _TOP):
        problems.append(f"unknown key {k!r} in the tuning spec (valid: {', '.join(sorted(_TOP))})")
    name = data.get("name", Path(where).stem if folder is not None else "tuning")
    if not isinstance(name, str) or not name:
        problems.append(f"name must be a non-empty string, got {checks.show(name)}")
    desc = data.get("description", "")
    if not isinstance(desc, str):
        problems.append(f"description must be a string, got {checks.show(desc)}")
    ctrl = data.get("controller")
    if not isinstance(ctrl, str) or ctrl not in CONTROLLERS:
        problems.append(f"controller: unknown controller {checks.show(ctrl)} (valid: {', '.join(CONTROLLERS)})")
        ctrl = None
    elif C.solver_controller(ctrl):
        problems.append(f"controller {ctrl!r} solves an optimisation per period (too slow to tune here); "
                        "tune a controller with a law")
    samples = _table(data, "samples", problems, ("tune", "heldout"))
    n_tune = checks.integer("samples.tune", samples.get("tune", 64), problems, minimum=2, maximum=1_000_000)
    n_held = checks.integer("samples.heldout", samples.get("heldout", 256), problems, minimum=2,
                            maximum=1_000_000)
    # ------------------------------------------------------------ objective and constraints
    obj = _table(data, "objective", problems, ("metric", "statistic", "effort"))
    metric = obj.get("metric", "iae_position")
    if metric not in C.FLOAT_METRICS:
        problems.append(f"objective.metric: unknown metric {checks.show(metric)} (valid: {', '.join(C.FLOAT_METRICS)})")
    stat = obj.get("statistic", "mean")
    if stat not in STATISTICS:
        problems.append(f"objective.statistic: unknown statistic {checks.show(stat)} (valid: {', '.join(STATISTICS)})")
    effort = obj.get("effort", "rms_wheel_torque")
    if effort not in C.FLOAT_METRICS:
        problems.append(f"objective.effort: unknown metric {checks.show(effort)} (valid: {', '.join(C.FLOAT_METRICS)})")
    cons_t = data.get("constraints", {})
    constraints: list[Constraint] = []
    max_div = 0.0
    if not isinstance(cons_t, Mapping):
        problems.append(f"[constraints] must be a table, got {checks.show(cons_t)}")
        cons_t = {}
    for k, v in cons_t.items():
        if k == "divergence_rate":
            got = checks.finite_number("constraints.divergence_rate", v, problems, minimum=0.0)
            if got is not None and got > 1:
                problems.append(f"constraints.divergence_rate = {got!r} is a share of runs: give 0 <= it <= 1")
            max_div = got if got is not None else 0.0
            continue
        if k not in C.FLOAT_METRICS:
            problems.append(f"constraints.{k}: unknown metric (valid: divergence_rate, {', '.join(C.FLOAT_METRICS)})")
            continue
        if not isinstance(v, Mapping) or "max" not in v:
            problems.append(f"constraints.{k} must be a table {{ statistic = ..., max = ... }}, got {checks.show(v)}")
            continue
        for kk in sorted(set(v) - {"statistic", "max"}):
            problems.append(f"unknown key constraints.{k}.{kk} (valid: statistic, max)")
        st = v.get("statistic", "max")
        if st not in STATISTICS:
            problems.append(f"constraints.{k}.statistic: unknown statistic {checks.show(st)} "
                            f"(valid: {', '.join(STATISTICS)})")
        mx = checks.finite_number(f"constraints.{k}.max", v["max"], problems)
        if mx is not None and st in STATISTICS:
            constraints.append(Constraint(k, st, mx))
    # ------------------------------------------------------------ guarantees, optimiser, comparison
    guar = _table(data, "guarantees", problems, ("b_d", "verify_samples"))
    b_d = checks.finite_number("guarantees.b_d", guar.get("b_d", DEFAULT_B_D), problems, minimum=0.0)
    v_samples = checks.integer("guarantees.verify_samples", guar.get("verify_samples", 20_000), problems,
                               minimum=100, maximum=10_000_000)
    opt = _table(data, "optimizer", problems, ("method", "seed", "generations", "population", "sigma0"))
    if opt.get("method", "cma-es") != "cma-es":
        problems.append(f"optimizer.method: unknown method {checks.show(opt.get('method'))} (valid: cma-es)")
    seed = checks.integer("optimizer.seed", opt.get("seed", 1), problems, minimum=1, maximum=2**31 - 1)
    gens = checks.integer("optimizer.generations", opt.get("generations", 10), problems, minimum=1, maximum=10_000)
    pop = checks.integer("optimizer.population", opt.get("population", 8), problems, minimum=2, maximum=1000)
    sigma0 = checks.finite_number("optimizer.sigma0", opt.get("sigma0", 0.25), problems, minimum=0.0, strict=True)
    if sigma0 is not None and sigma0 > 1:
        problems.append(f"optimizer.sigma0 = {sigma0!r}: the search coordinates are in [0, 1]; give 0 < sigma0 <= 1")
    cmp_t = _table(data, "compare", problems, ("designs", "controller", "bootstrap"))
    designs = cmp_t.get("designs", ["paper", "place", "lqr"])
    if not isinstance(designs, list) or not all(d in ("paper", "place", "lqr") for d in designs):
        problems.append(f"compare.designs must be a list of paper, place, lqr; got {checks.show(designs)}")
        designs = []
    untuned = cmp_t.get("controller")
    if untuned is not None and (not isinstance(untuned, str) or untuned not in CONTROLLERS
                                or C.solver_controller(untuned)):
        problems.append(f"compare.controller: unknown or unsupported controller {checks.show(untuned)} "
                        f"(valid: {', '.join(c for c in CONTROLLERS if not C.solver_controller(c))})")
        untuned = None
    n_boot = checks.integer("compare.bootstrap", cmp_t.get("bootstrap", 2000), problems, minimum=100,
                            maximum=100_000)
    # ------------------------------------------------------------ free gains
    free_t = data.get("free")
    free: list[FreeGain] = []
    if not isinstance(free_t, Mapping) or not free_t:
        problems.append(f"[free.NAME] tables are required: the gains to tune (valid names: {', '.join(GAINS)})")
        free_t = {}
    for g, t in free_t.items():
        w = f"free.{g}"
        if g not in GAINS:
            problems.append(f"{w}: unknown gain (valid: {', '.join(GAINS)})")
            continue
        if not isinstance(t, Mapping):
            problems.append(f"{w} must be a table {{ low = ..., high = ..., scale = \"log\" }}, got {checks.show(t)}")
            continue
        for kk in sorted(set(t) - {"low", "high", "scale"}):
            problems.append(f"unknown key {w}.{kk} (valid: low, high, scale)")
        n0 = len(problems)
        lo = checks.finite_number(f"{w}.low", t.get("low"), problems)
        hi = checks.finite_number(f"{w}.high", t.get("high"), problems)
        scale = t.get("scale", "log")
        if scale not in SCALES:
            problems.append(f"{w}.scale: unknown scale {checks.show(scale)} (valid: {', '.join(SCALES)})")
        if len(problems) > n0:
            continue
        if not lo < hi:
            problems.append(f"{w}: low = {lo!r} must be < high = {hi!r}")
            continue
        if scale == "log" and not lo > 0:
            problems.append(f"{w}: scale = \"log\" needs low > 0, got {lo!r}")
            continue
        if ctrl is not None and not (g == "kappa" and lo >= 0) and not lo > 0:
            problems.append(f"{w}: low = {lo!r} must be > 0 (a gain of the proof must be positive)")
            continue
        # the proof's conditions at both ends of the range (the conditions are monotone in each gain)
        for end in (lo, hi):
            for p in proof_problems(ctrl or "", {g: end}, b_d=b_d if b_d is not None else DEFAULT_B_D):
                problems.append(f"{w}: the range [{lo!r}, {hi!r}] breaks the proof's conditions: {p}")
        free.append(FreeGain(g, lo, hi, scale))
    names = [f.name for f in free]
    if ctrl == "fierro-lewis" and any(GAINS[n][0] == "gains" and n in ("kd", "Gamma") for n in names):
        problems.append("free: kd and Gamma are not used by fierro-lewis (tune F, G, kappa, kappa_e, K_Z, K4, k1..k3)")
    if ctrl is not None and ctrl != "fierro-lewis" and any(GAINS[n][0] == "fierro_lewis" for n in names):
        problems.append(f"free: F, G, kappa, kappa_e, K_Z are settings of fierro-lewis only, not of {ctrl!r}")
    # ------------------------------------------------------------ the campaign (sampling)
    camp = _campaign_mapping(data.get("campaign"), folder, problems)
    spec_c = None
    if camp is not None and ctrl is not None and n_tune is not None and n_held is not None:
        camp["controllers"] = [ctrl] + ([untuned] if untuned and untuned != ctrl else [])
        camp.setdefault("sample", {})
        if isinstance(camp["sample"], dict):
            camp["sample"]["runs"] = n_tune + n_held
        try:
            spec_c = C.load_spec(camp, models=models)
        except UsageError as exc:
            problems.extend(f"campaign: {p}" for p in exc.problems)
    if spec_c is not None and not problems:
        _check_ranges(spec_c, ctrl, free, b_d, problems)
    if problems:
        raise UsageError(list(dict.fromkeys(problems)))
    return TuneSpec(name, desc, ctrl, spec_c, n_tune, n_held, tuple(free), metric, stat, effort, tuple(constraints),
                    max_div, b_d, v_samples, seed, gens, pop, sigma0, tuple(designs), untuned, n_boot, data)


def _check_ranges(spec_c, ctrl: str, free: Sequence[FreeGain], b_d: float, problems: list[str]) -> None:
    """Every scenario accepts both ends of every free gain's range (the scenario validator decides),
    and the fixed gains keep the proof's conditions."""
    from toolbox.model.scenario import ScenarioError  # noqa: PLC0415
    from toolbox.design.gains import operating_point  # noqa: PLC0415

    for plan in spec_c.scenarios:
        scn = plan.scenario()
        base = base_gains(scn, free, ctrl)
        fixed = {k: v for k, v in _all_gains(scn).items() if k not in {f.name for f in free}}
        with np.errstate(all="ignore"):
            v_r, _ = operating_point(scn)
        for p in proof_problems(ctrl, fixed, b_d=b_d, v_r=float(v_r)):
            problems.append(f"scenario {plan.label}: a fixed gain or the reference breaks the proof's conditions: {p}")
        for f in free:
            for end in (f.low, f.high):
                over, _ = candidate_overrides(scn, free, {**base, f.name: end})
                try:
                    scn.with_overrides(over)
                except ScenarioError as exc:
                    problems.extend(f"free.{f.name} = {end!r} on scenario {plan.label}: {p}" for p in exc.problems)


# =========================================================================== gains <-> overrides


def _all_gains(scn) -> dict[str, Any]:
    g = scn.gains
    out: dict[str, Any] = {"k1": g.k1, "k2": g.k2, "k3": g.k3, "K4": list(g.K4), "kd": list(g.kd),
                           "Gamma": list(g.Gamma)}
    return out


def base_gains(scn, free: Sequence[FreeGain], controller: str, options: Mapping[str, Any] | None = None
               ) -> dict[str, float]:
    """The scenario's own value of each free gain (a vector's entries: their mean; a
    fierro-lewis setting: the scenario's ``[fierro_lewis]`` or the defaults)."""
    from toolbox.model import fierro_lewis as FLS  # noqa: PLC0415
    from toolbox.sim.options import DEFAULTS  # noqa: PLC0415

    out = {}
    for f in free:
        where, key, kind = GAINS[f.name]
        if where == "gains":
            v = getattr(scn.gains, key)
            out[f.name] = float(np.mean(v)) if kind == "vector" else float(v)
        elif where == "fierro_lewis":
            fl = scn.fierro_lewis
            v = getattr(fl, key) if fl is not None else FLS.DEFAULTS[key]
            out[f.name] = float(np.mean(v))
        else:
            out[f.name] = float((options or {}).get(key, DEFAULTS[key]))
    return out


def candidate_overrides(scn, free: Sequence[FreeGain], values: Mapping[str, float]
                        ) -> tuple[dict[str, Any], dict[str, Any]]:
    """``(scenario overrides, simulator options)`` setting the free gains to ``values``."""
    over: dict[str, Any] = {}
    opts: dict[str, Any] = {}
    for f in free:
        where, key, kind = GAINS[f.name]
        v = float(values[f.name])
        if where == "option":
            opts[key] = v
        elif kind == "vector":
            over[f"gains.{key}"] = [v] * len(getattr(scn.gains, key))
        else:
            over[f"{where}.{key}"] = v
    return over, opts


def gains_of(scn, overrides: Mapping[str, Any]) -> dict[str, Any]:
    """Every gain of the scenario with ``overrides`` applied (``{name: value}``)."""
    g = _all_gains(scn)
    for k, v in overrides.items():
        name = k.split(".", 1)[1]
        g[name] = v
    return g


# =========================================================================== statistics


def statistic(values: np.ndarray, name: str) -> float:
    """``name`` of ``values`` (NaN, a diverged run's metric, counts as +inf: a tail statistic
    of a set with divergences is infinite).  ``pXX``: the sample quantile (no interpolation,
    ``inverted_cdf``); ``cvarXX``: the mean of the worst ``ceil((1 - XX/100) n)`` values."""
    v = np.where(np.isnan(values), np.inf, np.asarray(values, dtype=float))
    if v.size == 0:
        return math.nan
    if name == "mean":
        return float(np.mean(v)) if np.all(np.isfinite(v)) else math.inf
    if name == "max":
        return float(np.max(v))
    if name == "median":
        return float(np.quantile(v, 0.5, method="inverted_cdf"))
    if name.startswith("p"):
        return float(np.quantile(v, int(name[1:]) / 100.0, method="inverted_cdf"))
    alpha = int(name[4:]) / 100.0
    k = max(1, math.ceil((1.0 - alpha) * v.size - 1e-9))
    top = np.sort(v)[-k:]
    return float(np.mean(top)) if np.all(np.isfinite(top)) else math.inf


def paired_improvement(base: np.ndarray, tuned: np.ndarray, stat: str, *, n_boot: int, seed: int) -> dict:
    """``stat(base) - stat(tuned)`` over the paired samples complete in both (positive: the
    tuned set is better), its percentile bootstrap 95 % interval (the pairs resampled together,
    ``n_boot`` times, from ``numpy.random.default_rng(seed)``) and the relative change."""
    base = np.asarray(base, float)
    tuned = np.asarray(tuned, float)
    ok = np.isfinite(base) & np.isfinite(tuned)
    b, t = base[ok], tuned[ok]
    out = {"pairs": int(ok.sum()), "excluded_pairs": int((~ok).sum()),
           "diverged_baseline": int(np.isnan(base).sum()), "diverged_tuned": int(np.isnan(tuned).sum())}
    if b.size < 2:
        return {**out, "improvement": None, "ci95": None, "relative": None, "baseline": None, "tuned": None}
    sb, st = statistic(b, stat), statistic(t, stat)
    rng = np.random.default_rng(seed)
    diffs = np.empty(n_boot)
    for i in range(n_boot):
        idx = rng.integers(0, b.size, size=b.size)
        diffs[i] = statistic(b[idx], stat) - statistic(t[idx], stat)
    lo, hi = np.percentile(diffs, [2.5, 97.5])
    return {**out, "baseline": sb, "tuned": st, "improvement": sb - st, "ci95": [float(lo), float(hi)],
            "relative": (sb - st) / sb if sb != 0 else None, "better": bool(lo > 0), "worse": bool(hi < 0)}


def pareto_front(points: Sequence[tuple[float, float]]) -> list[int]:
    """Indices of the non-dominated points (both coordinates minimised), by the first coordinate."""
    order = sorted(range(len(points)), key=lambda i: (points[i][0], points[i][1], i))
    front, best = [], math.inf
    for i in order:
        if points[i][1] < best:
            front.append(i)
            best = points[i][1]
    return front


# =========================================================================== evaluation


class Evaluator:
    """Runs gain sets on the tuning or the held-out samples (every scenario of the campaign)."""

    def __init__(self, spec: TuneSpec, threads: int = 2):
        from toolbox.studies import campaign as C  # noqa: PLC0415

        self.spec = spec
        self.threads = threads
        self.values = [C.draws(spec.campaign, j)[1] for j in range(len(spec.campaign.scenarios))]
        self.scenarios = [p.scenario() for p in spec.campaign.scenarios]
        self.runs = 0

    def variations(self, j: int, rows: range) -> list[dict[str, float]]:
        from toolbox.studies.campaign import variations  # noqa: PLC0415

        return variations(self.values[j], rows)

    def run(self, controller: str, rows: range, overrides: Sequence[Mapping[str, Any]],
            options: Sequence[Mapping[str, Any]] | None = None) -> dict[str, np.ndarray]:
        """The metrics of ``controller`` on ``rows`` of every scenario (concatenated in scenario
        order); ``overrides[j]`` / ``options[j]``: the gain overrides / extra options of scenario j.
        One engine call per scenario; the global NumPy generator is left as it was."""
        from toolbox.analysis.streaming import simulate_metrics  # noqa: PLC0415

        state = np.random.get_state()
        try:
            parts = []
            for j, scn in enumerate(self.scenarios):
                s = scn.with_overrides(dict(overrides[j])) if overrides[j] else scn
                extra = dict(options[j]) if options is not None else {}
                opts = {**self.spec.campaign.controller_options(j, controller), **extra}
                out = simulate_metrics(scenario=s, controller=controller, variations=self.variations(j, rows),
                                       threads=self.threads, **opts)
                parts.append(out)
                self.runs += len(rows)
            return {k: np.concatenate([np.asarray(p[k]) for p in parts]) for k in parts[0]}
        finally:
            np.random.set_state(state)

    def candidate(self, values: Mapping[str, float], rows: range) -> dict[str, np.ndarray]:
        over, opts = zip(*(candidate_overrides(s, self.spec.free, values) for s in self.scenarios))
        return self.run(self.spec.controller, rows, over, opts)


def assess(spec: TuneSpec, m: Mapping[str, np.ndarray]) -> dict:
    """Objective, effort, constraint statistics, feasibility and fitness of one candidate's metrics."""
    div = float(np.mean(np.asarray(m["diverged"], bool)))
    obj = statistic(m[spec.metric], spec.stat)
    eff = statistic(m[spec.effort], "mean")
    cons = {}
    violation = max(0.0, div - spec.max_divergence)
    for c in spec.constraints:
        v = statistic(m[c.metric], c.statistic)
        cons[f"{c.statistic}({c.metric})"] = v
        if not v <= c.max:
            violation += min(1e6, (v - c.max) / max(abs(c.max), 1e-12)) if math.isfinite(v) else 1e6
    feasible = violation == 0.0 and math.isfinite(obj)
    fitness = obj if feasible else PENALTY * (1.0 + violation + (0.0 if math.isfinite(obj) else 1.0))
    return {"objective": obj, "effort": eff, "divergence_rate": div, "constraints": cons,
            "feasible": bool(feasible), "fitness": float(fitness)}


# =========================================================================== the proof's checks


def _verify_controller(controller: str) -> bool:
    from toolbox.analysis.verify import CONTROLLERS  # noqa: PLC0415

    return controller in CONTROLLERS


def region_verdict(spec: TuneSpec, scn, *, samples: int, threads: int = 2,
                   options: Mapping[str, Any] | None = None) -> dict:
    """The region check of ``verify`` (:func:`toolbox.analysis.verify.run_region_check`) for the
    tuned controller with ``scn``'s gains: the derived law, the runs' robust term (the campaign's
    ``[options]`` with ``options``, e.g. a tuned ``epsilon``, over them: ``sign`` or ``tanh``; with
    ``none`` there is nothing to check), the scenario's ``d`` (a model with the paper's offset), the
    region of the defaults with ``b_d`` of the spec and the gains' ``k_d``."""
    from toolbox.analysis.lyapunov import lyapunov_functions  # noqa: PLC0415
    from toolbox.analysis.region import Region  # noqa: PLC0415
    from toolbox.analysis.verify import Condition, has_offset, run_region_check  # noqa: PLC0415
    from toolbox.sim.options import DEFAULTS  # noqa: PLC0415

    model = spec.campaign.options.get("controller_model", DEFAULTS["controller_model"])
    fns = lyapunov_functions(model)
    # the scenario's own offset d for a model that has the paper's d (the check then sees the run's robot)
    d = float(scn.params.d) if has_offset(fns) and scn.params is not None and scn.params.d is not None else 0.0
    opts = {**DEFAULTS, **dict(spec.campaign.options), **dict(options or {})}
    if opts["robust"] not in ("sign", "tanh"):
        return {"verdict": NOT_CHECKED, "max_L_dot": math.nan, "violations": 0, "samples": 0, "region": None,
                "backed_by": None, "note": f"robust = {opts['robust']!r}: the proof's robust group is absent, the "
                                          "decrease is not claimed"}
    cond = Condition("tuned gains", spec.controller, d=d, robust=opts["robust"], epsilon=float(opts["epsilon"]))
    region = Region(kd=tuple(scn.gains.kd), b_d=spec.b_d)
    r = run_region_check(fns, cond, region, scn, samples=samples, seed=0, starts=4, threads=threads)
    return {"verdict": r["verdict"], "max_L_dot": r["max_L_dot"], "violations": r["violations"],
            "samples": r["samples"], "region": r["region"], "backed_by": r["backed_by"]}


def check_candidate(spec: TuneSpec, evaluator: Evaluator, values: Mapping[str, float], *,
                    baseline_verdicts: Sequence[str | None], threads: int = 2,
                    verifier: Callable | None = None) -> dict:
    """The proof's conditions and (``nn``) the region check of a candidate on every scenario:
    ``{"ok": bool, "problems": [...], "verify": [per scenario]}``.  The region check must be
    verified wherever the scenario's own gains are (``baseline_verdicts``)."""
    from toolbox.analysis.verify import VERDICT_OK  # noqa: PLC0415
    from toolbox.design.gains import operating_point  # noqa: PLC0415

    verifier = verifier or region_verdict
    problems, per = [], []
    for j, scn in enumerate(evaluator.scenarios):
        over, opts = candidate_overrides(scn, spec.free, values)
        tuned = scn.with_overrides(over)
        with np.errstate(all="ignore"):
            v_r, _ = operating_point(tuned)
        label = spec.campaign.scenarios[j].label
        problems += [f"{label}: {p}" for p in proof_problems(spec.controller, gains_of(scn, over), b_d=spec.b_d,
                                                              v_r=float(v_r))]
        if _verify_controller(spec.controller):
            res = verifier(spec, tuned, samples=spec.verify_samples, threads=threads, options=opts)
            per.append({"scenario": label, **res, "paper_gains_verdict": baseline_verdicts[j]})
            if baseline_verdicts[j] == VERDICT_OK and res["verdict"] != VERDICT_OK:
                problems.append(f"{label}: verify's region check gives {res['verdict']} (max L_dot "
                                f"{res['max_L_dot']:.3g}) where the scenario's own gains are verified")
    return {"ok": not problems, "problems": problems, "verify": per}


# =========================================================================== the optimiser


@dataclass
class TuneResult:
    """The outcome of :func:`tune` (plain data; :mod:`toolbox.report.tuning` writes it)."""

    spec: TuneSpec
    trace: list[dict]                   # every candidate evaluated, in order
    chosen: dict | None                 # the reported candidate (a trace entry + its checks), or None
    rejected: list[dict]                # better candidates refused by the checks, with why
    heldout: dict                       # label -> metrics arrays on the held-out rows
    comparisons: list[dict]             # paired improvements against each baseline
    pareto: list[int]                   # trace indices of the Pareto front (tuning samples)
    tuned_scenarios: dict               # label -> scenario dict with the tuned gains
    baseline_gains: dict                # label -> {scenario label -> gain values}
    timings: dict
    info: dict


def _es(spec: TuneSpec, x0: Sequence[float]):
    try:
        import cma  # noqa: PLC0415
    except ImportError:
        raise UsageError("tuning needs pycma: pip install 'nhbot[tune]' (or pip install cma==4.6.0)") from None
    opts = {"seed": spec.seed, "popsize": spec.population, "bounds": [0.0, 1.0], "verbose": -9,
            "verb_log": 0, "verb_disp": 0, "maxiter": spec.generations}
    if len(x0) == 1:  # pycma needs 2 coordinates: a 1-D search runs with a dummy second one
        x0 = [*x0, 0.5]
    return cma.CMAEvolutionStrategy(list(map(float, x0)), spec.sigma0, opts)


def _load_state(path: Path, spec: TuneSpec) -> list[dict]:
    try:
        state = json.loads(path.read_text(encoding="utf-8"))
    except (OSError, ValueError) as exc:
        raise UsageError(f"--resume: cannot read {str(path)!r} ({exc})") from None
    if not isinstance(state, dict) or state.get("format") != STATE_FORMAT:
        raise UsageError(f"--resume: {str(path)!r} is not a tuning state ({STATE_FORMAT})")
    if state.get("digest") != spec.digest:
        raise UsageError(f"--resume: {str(path)!r} belongs to another tuning spec (or another cma version); "
                         "run without --resume to start again")
    if state.get("source") != _source_digest():
        raise UsageError(f"--resume: {str(path)!r} was computed by another version of the toolbox's source "
                         "(a resumed search would mix the results of two versions); run without --resume")
    gens = state.get("generations")
    names = {f.name for f in spec.free}

    def good(g) -> bool:
        if not (isinstance(g, dict) and isinstance(g.get("X"), list) and isinstance(g.get("records"), list)
                and len(g["X"]) == len(g["records"]) == spec.population):
            return False
        return all(isinstance(r, dict) and isinstance(r.get("fitness"), float) and math.isfinite(r["fitness"])
                   and isinstance(r.get("gains"), dict) and set(r["gains"]) == names
                   and all(k in r for k in ("objective", "effort", "feasible", "constraints", "divergence_rate"))
                   for r in g["records"])

    if not isinstance(gens, list) or not all(good(g) for g in gens) or len(gens) > spec.generations:
        raise UsageError(f"--resume: {str(path)!r} is not a complete tuning state of this spec (damaged or "
                         "edited); run without --resume")
    return gens


def _source_digest() -> str:
    from toolbox.studies.chunks import source_digest  # noqa: PLC0415

    return source_digest()


def _progress(total: int, quiet: bool):
    disable = quiet or bool(os.environ.get("CI")) or not (hasattr(sys.stderr, "isatty") and sys.stderr.isatty())
    from tqdm import tqdm  # noqa: PLC0415

    return tqdm(total=total, unit="cand", desc="tune", disable=disable, dynamic_ncols=True)


def tune(spec: TuneSpec | Mapping | str | os.PathLike, *, work_dir: str | os.PathLike | None = None,
         resume: bool = False, threads: int = 2, quiet: bool = True, max_checks: int = 5,
         models: Mapping[str, Any] | None = None,
         verifier: Callable | None = None, _fail_after_generations: int | None = None) -> TuneResult:
    """Tune ``spec`` (a :class:`TuneSpec` or what :func:`load_tune_spec` takes); see the module doc.

    ``models``: robot models when ``spec`` is not loaded yet (:func:`load_tune_spec`).
    ``work_dir``: where ``tune-state.json`` is written after each generation; ``resume``: replay
    it and continue.  ``max_checks``: the best feasible candidates tried against the proof's
    checks before giving up (then ``chosen`` is None).  ``verifier`` (tests): replaces
    :func:`region_verdict`.  ``_fail_after_generations`` (tests): raise after that many
    generations are written (a "kill")."""
    from toolbox.core.atomic import atomic_write_text  # noqa: PLC0415

    t0 = time.perf_counter()
    problems: list[str] = []
    if isinstance(spec, TuneSpec) and models:
        problems.append("models: a loaded TuneSpec has its models already (give them to load_tune_spec)")
    elif not isinstance(spec, TuneSpec):
        try:
            spec = load_tune_spec(spec, models=models)
        except UsageError as exc:
            problems += exc.problems
    checks.integer("threads", threads, problems, minimum=1, maximum=256)
    if resume and work_dir is None:
        problems.append("resume needs the work directory (--out DIR) of the earlier run")
    if problems:
        raise UsageError(problems)
    assert isinstance(spec, TuneSpec)  # loaded above (for the type checker)
    ev = Evaluator(spec, threads=threads)
    free = spec.free
    base = base_gains(ev.scenarios[0], free, spec.controller, spec.campaign.options)
    x0 = [f.coordinate(base[f.name]) for f in free]
    state_path = Path(work_dir) / STATE_FILE if work_dir is not None else None
    stored = _load_state(state_path, spec) if resume and state_path is not None and state_path.exists() else []
    es = _es(spec, x0)
    gens: list[dict] = []
    trace: list[dict] = []
    bar = _progress(spec.generations * spec.population, quiet)
    t_opt = time.perf_counter()
    evaluations = 0
    try:
        g = 0
        while g < spec.generations and not es.stop():
            X = es.ask()
            U = [list(map(float, x[:len(free)])) for x in X]
            if g < len(stored):
                if [list(map(float, x)) for x in X] != stored[g]["X"]:
                    raise UsageError(f"--resume: generation {g} asked other candidates than the stored run "
                                     "(another cma or NumPy version?): run without --resume")
                records = stored[g]["records"]
            else:
                records = []
                for i, u in enumerate(U):
                    vals = {f.name: f.value(ui) for f, ui in zip(free, u)}
                    rec = {"generation": g, "index": i, "u": u, "gains": vals,
                           **assess(spec, ev.candidate(vals, spec.rows_tune))}
                    records.append(rec)
                    evaluations += 1
                    bar.update(1)
            if g < len(stored):
                bar.update(len(records))
            es.tell(X, [r["fitness"] for r in records])
            gens.append({"X": [list(map(float, x)) for x in X], "records": records})
            trace.extend(records)
            if state_path is not None and g >= len(stored):
                state_path.parent.mkdir(parents=True, exist_ok=True)
                atomic_write_text(state_path, json.dumps({"format": STATE_FORMAT, "digest": spec.digest,
                                                          "source": _source_digest(), "generations": gens},
                                                         allow_nan=True))
            g += 1
            if _fail_after_generations is not None and g >= _fail_after_generations and g > len(stored):
                raise RuntimeError(f"injected failure after {g} generations")
    finally:
        bar.close()
    t_opt = time.perf_counter() - t_opt
    # ------------------------------------------------------------ choose: best feasible that passes the checks
    t_chk = time.perf_counter()
    verifier_fn = verifier or region_verdict
    baseline_verdicts: list[str | None] = []
    if _verify_controller(spec.controller):
        for scn in ev.scenarios:
            baseline_verdicts.append(verifier_fn(spec, scn, samples=spec.verify_samples, threads=threads,
                                                 options={})["verdict"])
    else:
        baseline_verdicts = [None] * len(ev.scenarios)
    feasible = sorted((i for i, r in enumerate(trace) if r["feasible"]), key=lambda i: (trace[i]["fitness"], i))
    chosen: dict | None = None
    rejected: list[dict] = []
    seen: set[tuple] = set()
    for i in feasible:
        key = tuple(sorted(trace[i]["gains"].items()))
        if key in seen:
            continue
        seen.add(key)
        if len(rejected) >= max_checks:
            break
        res = check_candidate(spec, ev, trace[i]["gains"], baseline_verdicts=baseline_verdicts, threads=threads,
                              verifier=verifier_fn)
        if res["ok"]:
            chosen = {"trace_index": i, **trace[i], "checks": res}
            break
        rejected.append({"trace_index": i, **trace[i], "checks": res})
    t_chk = time.perf_counter() - t_chk
    # ------------------------------------------------------------ held-out evaluation
    t_held = time.perf_counter()
    held, comps, tuned_scn, baseline_gains = _heldout(spec, ev, chosen, base)
    t_held = time.perf_counter() - t_held
    pts = [(r["objective"], r["effort"]) for r in trace]
    fe = [i for i, r in enumerate(trace) if r["feasible"] and math.isfinite(r["objective"])]
    pareto = [fe[k] for k in pareto_front([pts[i] for i in fe])]
    timings = {"total_s": time.perf_counter() - t0, "optimise_s": t_opt, "checks_s": t_chk, "heldout_s": t_held,
               "evaluations_run": evaluations, "evaluations_reused": len(trace) - evaluations,
               "evaluations_per_min": (60.0 * evaluations / t_opt) if evaluations and t_opt > 0 else None,
               "samples_per_evaluation": spec.n_tune * len(spec.campaign.scenarios), "threads": threads}
    info = {"name": spec.name, "controller": spec.controller, "digest": spec.digest, "seed": spec.seed,
            "cma": _cma_version(), "tune_rows": [spec.rows_tune.start, spec.rows_tune.stop],
            "heldout_rows": [spec.rows_heldout.start, spec.rows_heldout.stop],
            "scenarios": [p.label for p in spec.campaign.scenarios], "start": base,
            "baseline_verdicts": baseline_verdicts, "generations_run": len(gens),
            "stop": {k: str(v) for k, v in es.stop().items()}}
    return TuneResult(spec, trace, chosen, rejected, held, comps, pareto, tuned_scn, baseline_gains, timings, info)


def _heldout(spec: TuneSpec, ev: Evaluator, chosen: dict | None, base: Mapping[str, float]):
    """Run the tuned set and every baseline on the held-out rows; paired improvements."""
    from toolbox.design.gains import DesignError  # noqa: PLC0415
    from toolbox.sim.options import DEFAULTS  # noqa: PLC0415
    from toolbox.studies.gain_study import study_gain_sets  # noqa: PLC0415

    rows = spec.rows_heldout
    n = len(ev.scenarios)
    held: dict[str, dict] = {}
    gains: dict[str, dict] = {}
    notes: dict[str, str] = {}
    tuned_scn: dict[str, dict] = {}
    if chosen is not None:
        over, opts = zip(*(candidate_overrides(s, spec.free, chosen["gains"]) for s in ev.scenarios))
        held["tuned"] = ev.run(spec.controller, rows, over, opts)
        gains["tuned"] = {p.label: gains_of(s, o) for p, s, o in zip(spec.campaign.scenarios, ev.scenarios, over)}
        for p, s, o in zip(spec.campaign.scenarios, ev.scenarios, over):
            d = s.with_overrides(o).to_dict()
            d["name"] = f"{s.name}-tuned"
            d["description"] = (f"{s.name} with the gains tuned by {spec.name!r} for {spec.controller} "
                                f"({', '.join(f'{k} = {v:.6g}' for k, v in chosen['gains'].items())})")
            tuned_scn[p.label] = d
    model = spec.campaign.options.get("controller_model", DEFAULTS["controller_model"])
    for d in spec.designs:
        label = f"{d} gains"
        if d == "paper":
            over = [{} for _ in range(n)]
        else:
            try:
                over = [study_gain_sets(s, model=model)[d]["overrides"] for s in ev.scenarios]
            except DesignError as exc:
                notes[label] = f"not available: {'; '.join(exc.problems)}"
                continue
        held[label] = ev.run(spec.controller, rows, over)
        gains[label] = {p.label: gains_of(s, o) for p, s, o in zip(spec.campaign.scenarios, ev.scenarios, over)}
    if spec.untuned is not None:
        label = f"untuned {spec.untuned}"
        held[label] = ev.run(spec.untuned, rows, [{} for _ in range(n)])
        gains[label] = {p.label: _all_gains(s) for p, s in zip(spec.campaign.scenarios, ev.scenarios)}
    comps = []
    if "tuned" in held:
        for k, (label, m) in enumerate((k, v) for k, v in held.items() if k != "tuned"):
            row = {"baseline": label, "controller": spec.untuned if label.startswith("untuned") else spec.controller,
                   "metric": spec.metric, "statistic": spec.stat,
                   "objective": paired_improvement(m[spec.metric], held["tuned"][spec.metric], spec.stat,
                                                   n_boot=spec.bootstrap, seed=spec.seed + 1000 + k),
                   "effort": paired_improvement(m[spec.effort], held["tuned"][spec.effort], "mean",
                                                n_boot=spec.bootstrap, seed=spec.seed + 2000 + k),
                   "divergence_rate": {"baseline": float(np.mean(m["diverged"])),
                                       "tuned": float(np.mean(held["tuned"]["diverged"]))}}
            comps.append(row)
    for label, note in notes.items():
        comps.append({"baseline": label, "note": note})
    return held, comps, tuned_scn, gains
