"""Variations of a validated scenario without rebuilding it: the hot path of batches and campaigns.

``fast_overrides(scn, {"params.m": 9.5, ...})`` gives what ``scn.with_overrides(...)`` gives
(the same normalised fields, bit for bit, the same ``_input`` and notes) for the scalar keys of
:data:`FAST_KEYS`, each value checked by the validator's own rule for its key; for anything
else (another key, a value that breaks its rule, an absent table) it returns None and the
caller takes the full route, whose message names the problem.  A full validation costs
~0.3 ms per variation (two dictionary walks and every check of the file); this costs a few
microseconds per key.  Used by :func:`toolbox.sim.simulate.simulate_batch` and by the
campaign's sample binding (:mod:`toolbox.analysis.streaming`); ``tests/test_batch_binding.py``
and ``tests/test_streaming.py`` compare both routes.
"""
from __future__ import annotations

from typing import Any, Mapping

from toolbox.core import checks
from toolbox.model import plausibility
from toolbox.model.scenario import _on_grid

__all__ = ["FAST_KEYS", "fast_overrides"]

#: scenario keys a variation can set without rebuilding the scenario (``Context.bind(fast=True)``):
#: key -> (table attribute, sub-table attribute or "", field, the validator's rule). Rules, as in
#: :func:`toolbox.model.scenario._parse`: ">0", ">=0", "" (any finite number), "event" (an event
#: time: finite, 0 <= t <= T, rounded to the step grid, its step <= N), "angle" (radians, |v| <= 2 pi:
#: :func:`toolbox.model.plausibility.radian_angle_problem`)
FAST_KEYS: dict[str, tuple[str, str, str, str]] = {
    **{f"params.{n}": ("params", "", n, ">0") for n in ("m", "I", "R", "r")},
    "params.d": ("params", "", "d", ""),
    **{f"initial.{n}": ("initial", "", n, "") for n in ("x", "y", "v", "omega")},
    "initial.theta": ("initial", "", "theta", "angle"),
    **{f"gains.{n}": ("gains", "", n, ">0") for n in ("k1", "k2", "k3")},
    "friction.f1": ("friction", "", "f1", ">=0"),
    "friction.f2": ("friction", "", "f2", ">=0"),
    "friction.step.value": ("friction", "step", "value", ""),
    "friction.step.time": ("friction", "step", "time", "event"),
    "payload.m": ("payload", "", "m", ">0"),
    "payload.I": ("payload", "", "I", ">0"),
    "payload.time": ("payload", "", "time", "event"),
}


def fast_overrides(tmpl, var: Mapping[str, Any]):
    """``tmpl`` (a validated :class:`~toolbox.model.scenario.Scenario`) with the values of
    ``var`` (keys of :data:`FAST_KEYS`) set, or None when a value breaks its key's rule or
    its table is absent (the caller then takes the full route, which names the problem).

    The values are normalised as the validator does (``float``, event times rounded onto the
    grid by the validator's own ``_on_grid``), so that the run's constants are bit for bit
    those of ``tmpl.with_overrides(var)``; ``_input`` (the values as given) and ``notes``
    follow the sample, so that a later ``with_overrides`` of the result starts from it."""
    fields: dict[tuple[str, str], dict[str, float]] = {}
    notes = list(tmpl.notes)
    raw = dict(tmpl._input) if tmpl._input is not None else None
    copied: set[tuple[str, ...]] = set()  # the tables of raw already copied for this sample
    n_steps = tmpl.n_steps
    for key, value in var.items():
        table, sub, name, rule = FAST_KEYS[key]
        v = checks.as_float(value)
        if v is None or (rule == ">0" and not v > 0) or (rule == ">=0" and not v >= 0) or checks.is_subnormal(v) \
                or (rule == "angle" and abs(v) > plausibility.TWO_PI):
            return None
        if key in _PHYSICAL and not checks.physical_magnitude(key, v, [], positive=key in _PHYSICAL_POSITIVE):
            return None  # the validator's magnitude rule (toolbox.model.scenario._parse)
        if notes:
            label = f"{key} = "
            notes = [n for n in notes if not n.startswith(label)]
        if rule == "event":
            if not (0.0 <= v <= tmpl.T):
                return None
            k_ev, t_round, exact = _on_grid(v, tmpl.dt)
            if k_ev > n_steps:
                return None
            if not exact:
                notes.append(f"{key} = {v!r} is not on a step boundary: rounded to step {k_ev}, t = {t_round!r}")
            v = t_round
        fields.setdefault((table, sub), {})[name] = v
        if raw is not None:  # the path to the value copied, the rest shared (nobody mutates it)
            node = raw
            parts = _KEY_PARTS[key]
            for i, part in enumerate(parts[:-1]):
                child = node.get(part)
                if not isinstance(child, dict):
                    raw = None
                    break
                if parts[:i + 1] not in copied:
                    node[part] = child = dict(child)
                    copied.add(parts[:i + 1])
                node = child
            if raw is not None:
                node[parts[-1]] = value
    new_parts: dict[str, Any] = {}
    for (table, sub), values in sorted(fields.items(), key=lambda kv: kv[0][1]):  # a table, then its sub-table
        obj = new_parts.get(table, getattr(tmpl, table))
        inner = getattr(obj, sub) if (obj is not None and sub) else obj
        if inner is None:
            return None
        inner = _replaced(inner, values)
        new_parts[table] = _replaced(obj, {sub: inner}) if sub else inner
    warnings = tmpl.warnings
    if not _STEP_KEYS.isdisjoint(var):  # the step rule's inputs changed: the validator's rule again
        bad, warnings = plausibility.step_findings(
            dt=tmpl.dt, gains=new_parts.get("gains", tmpl.gains), params=new_parts.get("params", tmpl.params),
            reference=tmpl.reference)
        if bad:
            return None
        warnings = tuple(warnings)
    out = _replaced(tmpl, new_parts, validate=False)
    object.__setattr__(out, "notes", tuple(dict.fromkeys(notes)))
    object.__setattr__(out, "warnings", warnings)
    object.__setattr__(out, "_input", raw)
    return out


_KEY_PARTS = {k: tuple(k.split(".")) for k in FAST_KEYS}
#: the keys whose values enter the scenario's step rule (toolbox.model.plausibility.step_findings)
_STEP_KEYS = frozenset(("gains.k1", "gains.k2", "gains.k3", "params.d"))
#: keys whose values the validator bounds to physical magnitudes (:func:`toolbox.core.checks.physical_magnitude`)
_PHYSICAL = frozenset({*(f"params.{n}" for n in ("m", "I", "R", "r", "d")),
                       *(f"initial.{n}" for n in ("x", "y", "v", "omega"))})
_PHYSICAL_POSITIVE = frozenset(f"params.{n}" for n in ("m", "I", "R", "r"))


def _replaced(obj, values: Mapping[str, Any], *, validate: bool = True):
    """A copy of the frozen dataclass ``obj`` with ``values`` set: ``dataclasses.replace``
    when its class normalises in ``__post_init__`` (and ``validate``), else a shallow copy
    with the fields set (the same object ``replace`` would build, ~3x cheaper). Without
    ``validate`` (the Scenario: its ``__post_init__`` re-validates what the caller has checked
    key by key), always the copy."""
    import copy
    import dataclasses

    if validate and hasattr(type(obj), "__post_init__"):
        return dataclasses.replace(obj, **values)
    out = copy.copy(obj)
    for k, v in values.items():
        object.__setattr__(out, k, v)
    return out
