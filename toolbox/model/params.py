"""A robot's parameter values: one place, one rule (issue 19).

The values a run gives the parameters of a resolved model (a built-in name or a user
model's handle, :func:`toolbox.model.loader.resolve_model`):

* a **built-in model** (``paper``, ``com``, ``paper-wheels``) takes ``m, I, R, r`` (required)
  and ``d`` (default 0) from the scenario's ``[params]``, as the paper's scenarios give them;
* a **user model** takes its own ``nominal`` values, overridden by the scenario's ``[params]``,
  overridden by ``--set params.NAME=`` (an override of the scenario).  A *built-in* scenario's
  own ``[params]`` are the paper's robot's: they never reach a user model (its wheel radius
  and half-track stay its own); only what the user sets (``--set params.NAME=``) does.

A ``[params]`` key that no model of the run declares is an error naming the models' keys;
``m, I, R, r, d`` are accepted (the format's documented keys) only when a built-in model is run.
The simulator (:func:`toolbox.sim.simulate._bind`) and every other command (verification,
linearisation, study, campaign, bench, FMU, reports) take the values from :func:`model_values`
(:func:`values_at` after a payload change), so they agree.  A built-in model's scenario
without ``m, I, R, r`` is named by :func:`missing_paper_problems`.
"""
from __future__ import annotations

from functools import lru_cache
from pathlib import Path
from typing import Any, Mapping, Sequence

from toolbox.model import loader
from toolbox.model.scenario import SCENARIO_DIR, Scenario

__all__ = ["PAPER_KEYS", "is_builtin_scenario", "for_models", "model_values", "values_at", "unknown_key_problems",
           "missing_paper_problems", "payload_problems", "template_params"]

#: the ``[params]`` keys of the paper's robot (the format's documented keys)
PAPER_KEYS = ("m", "I", "R", "r", "d")


def is_builtin_scenario(scn: Scenario) -> bool:
    """Whether ``scn`` was loaded from one of the shipped scenario files (``toolbox/scenarios/``)."""
    src = getattr(scn, "source", None)
    if not src:
        return False
    try:
        path = Path(src).resolve()
    except (OSError, ValueError):
        return False
    return path.parent == SCENARIO_DIR and path.suffix == ".toml" and path.is_file()


@lru_cache(maxsize=16)
def _builtin_params(source: str) -> tuple[tuple[str, float], ...]:
    from toolbox.model.scenario import load_scenario

    return tuple(load_scenario(Path(source)).param_values.items())


def for_models(scn: Scenario, models: Sequence[str], keep: Sequence[str] = ()) -> Scenario:
    """``scn`` as the models ``models`` (resolved names) see it: a built-in scenario run with
    user models only loses its own ``[params]`` entries (the paper's robot's; an entry whose
    value an override changed, or a key in ``keep`` (the run's overrides), stays)."""
    if any(loader.is_builtin(m) for m in models) or not is_builtin_scenario(scn):
        return scn
    own = dict(_builtin_params(str(Path(scn.source).resolve())))
    keep = {k.split(".", 1)[1] for k in keep if isinstance(k, str) and k.startswith("params.")}
    drop = {f"params.{k}": None for k, v in scn.param_values.items()
            if k in own and own[k] == v and k not in keep}
    return scn.with_overrides(drop) if drop else scn


def model_values(name: str, scn: Scenario, *, builtin_scenario: bool | None = None,
                 keep: Sequence[str] = ()) -> dict[str, float]:
    """The values ``scn`` gives the parameters of the resolved model ``name`` (see the module
    doc; nothing is checked here: :func:`unknown_key_problems`, :func:`missing_paper_problems`
    and the simulator's binding name the problems).  For a user model and a built-in
    scenario, the scenario's own ``[params]`` are left out (as :func:`for_models` does; ``keep``:
    the run's override keys, which stay)."""
    given = dict(scn.param_values)
    if loader.is_builtin(name):
        p = scn.params
        out = {"d": 0.0} if p is None else {"m": p.m, "I": p.I, "R": p.R, "r": p.r, "d": p.d}
        return {**out, **{k: v for k, v in given.items() if k not in out}}
    if builtin_scenario is None:
        builtin_scenario = is_builtin_scenario(scn)
    if builtin_scenario:
        given = dict(for_models(scn, [name], keep=keep).param_values)
    return {**loader.nominal_values(name), **given}


def unknown_key_problems(scn: Scenario, models: Mapping[str, tuple[str, Sequence[str]]]) -> list[str]:
    """A problem for each ``[params]`` key of ``scn`` that no model of the run declares
    (``models``: role -> (resolved name, its parameter names)); the paper's keys are
    accepted when a built-in model is run."""
    keys = scn.param_values.keys()
    builtin = any(loader.is_builtin(name) for name, _ in models.values())
    if builtin and all(k in PAPER_KEYS for k in keys):  # the paper's scenarios: the hot path of a batch
        return []
    known = {n for _, names in models.values() for n in names}
    if builtin:
        known |= set(PAPER_KEYS)
    seen: dict[str, list[str]] = {}
    for role, (name, names) in models.items():
        seen.setdefault(name, [role, ", ".join(names)]).append(role)
    if len(seen) == 1:
        (name, (_, names, *_)), = seen.items()
        which = f"model {loader.describe(name)}: {names}"
    else:
        which = "; ".join(f"{info[0]} model {loader.describe(name)}: {info[1]}" for name, info in seen.items())
    hint = "" if any(loader.is_builtin(n) for n in seen) else \
        "; `python -m toolbox scenarios --template NAME --model FILE:robot` writes a scenario with the model's own"
    return [f"params.{n} is not a parameter of the models run ({which}{hint})"
            for n in sorted(set(keys) - known)]


def missing_paper_problems(name: str, scn: Scenario, role: str = "model") -> list[str]:
    """For a built-in model, a problem for each of ``m, I, R, r`` the scenario does not give."""
    if not loader.is_builtin(name) or scn.params is not None:
        return []
    given = scn.param_values
    return [f"missing key params.{k} ({role} {name!r} takes m, I, R, r, d from the scenario's [params])"
            for k in ("m", "I", "R", "r") if k not in given]


def payload_problems(scn: Scenario, plant_model: str, names: Sequence[str]) -> list[str]:
    """A user's ``[payload]`` (new ``m``, ``I`` from its time on) for a user plant model that has
    neither parameter would change nothing: a problem naming the model's parameters.  (A built-in
    scenario's payload drop stays an event of the run: its time is where the metrics after the
    event start.)"""
    if scn.payload is None or loader.is_builtin(plant_model) or "m" in names or "I" in names \
            or is_builtin_scenario(scn):
        return []
    return [f"payload sets m and I, which plant model {loader.describe(plant_model)} does not have "
            f"(its parameters: {', '.join(names)}): the payload would change nothing; remove the [payload] table"]


def template_params(name: str) -> list[tuple[str, Any, str]]:
    """``(key, value or None, comment)`` of the ``[params]`` table of a scenario template for
    the resolved model ``name``: its parameters with their nominal values."""
    model = loader.load_model(name)
    nominal = loader.nominal_values(name)
    kinds = loader.parameter_kinds(name)
    out = []
    for p in model.parameters:
        k = str(p)
        kind = kinds.get(k)
        note = {"mass": "a mass [kg], > 0", "inertia": "an inertia [kg m^2], > 0",
                "positive": "declared positive, > 0"}.get(kind, "")
        out.append((k, nominal.get(k), note))
    return out


def values_at(name: str, scn: Scenario, t: float, values: Mapping[str, float] | None = None) -> dict[str, float]:
    """The true values at time ``t`` of the parameters of the resolved model ``name``:
    :func:`model_values` (or ``values``), with the payload's ``m``, ``I`` from its time on
    (as the simulator applies them: only to a model that has parameters of those names)."""
    out = dict(model_values(name, scn) if values is None else values)
    pl = scn.payload
    if pl is not None and t >= pl.time:
        for k, v in (("m", pl.m), ("I", pl.I)):
            if k in out or loader.is_builtin(name):
                out[k] = v
    return out
