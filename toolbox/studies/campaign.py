"""Robustness campaigns: many closed-loop runs over sampled uncertain inputs, as plain data.

``load_spec(path_or_mapping, runs=None, seed=None) -> CampaignSpec`` validates a campaign
spec (TOML; every problem named in one :class:`~toolbox.errors.UsageError`) and
``run_campaign(spec, ...) -> CampaignResult`` runs it.

Spec (TOML)::

    name = "robustness"
    scenario = "line"                 # a name or a TOML path (relative to the spec file), or
                                      # [[scenario]] tables: base = "line", each with its own [scenario.vary.*]
    controllers = ["nn", "computed-torque"]
    nominal = "base"                  # the controllers' nominal params.* stay at the base scenario's
                                      # values (the plant gets the samples); "sampled": they follow them
    [sample]
    method = "sobol"                  # "random" | "sobol" | "halton" (scipy.stats.qmc, scrambled)
    seed = 1
    runs = 1000                       # samples per scenario (every controller sees the same ones)
    chunk = 256                       # runs per engine call / per file in DIR/chunks (optional)
    [options]                         # simulator options (SimOptions fields), for every run
    [vary."params.m"]                 # the name of the sampled column; the scenario key by default
    dist = "uniform"                  # see toolbox.studies.sampling
    low = 0.7
    high = 1.3
    mode = "scale"                    # "absolute" (default): key = draw; "offset": base + draw;
                                      # "scale": base * draw (base: the scenario's own value)
    keys = ["params.m"]               # optional: several keys set from the same draw

Every key is checked through the scenario validator at the ends of its distribution's
support: a distribution that makes a scenario invalid with positive probability (a
normal mass without a lower bound > 0, a payload time beyond ``T``) is bad input.

Pairing: the draws of a scenario depend only on (method, seed, scenario position,
runs): every controller sees the same samples, row for row.

Execution: the runs of a scenario are cut into chunks of ``chunk`` samples; each
(scenario, chunk, controller) is one task for the metrics engine
(:func:`toolbox.analysis.streaming.simulate_metrics`, no trajectories stored), run here in
threads (``scheduler="local"``, ``workers`` tasks at a time, each with ``threads``
engine threads) or as Dask tasks (``scheduler="dask"``: a ``LocalCluster``;
``"tcp://HOST:PORT"``: an existing scheduler).  With ``work_dir`` every finished
chunk is written atomically to ``work_dir/chunks`` as it completes (:mod:`toolbox.studies.chunks`),
and ``resume=True`` skips the chunks already there (a changed spec is refused): the
final table is the same, bit for bit, as an uninterrupted run's.
"""
from __future__ import annotations

import copy
import hashlib
import math
import os
import sys
import time
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Callable, Mapping, Sequence

import numpy as np

from toolbox.core import checks
from toolbox.core.names import file_stem
from toolbox.errors import UsageError
from toolbox.studies import sampling

__all__ = ["CampaignSpec", "CampaignResult", "Vary", "ScenarioPlan", "ChunkTask", "load_spec", "run_campaign",
           "run_chunk", "draws", "METRICS", "FLOAT_METRICS", "MODES", "SCHEDULERS", "ENGINES", "DEFAULT_CHUNK"]

FLOAT_METRICS = ("final_position_error", "iae_position", "max_position_error_after_event", "rms_wheel_torque",
                 "torque_variation_rate")
#: the metric columns of a campaign table (every metric of compute_metrics but weights_final)
METRICS = (*FLOAT_METRICS, "diverged", "diverged_at")
MODES = ("absolute", "offset", "scale")
SCHEDULERS = ("local", "dask")  # or tcp://HOST:PORT
ENGINES = ("streaming", "trajectory")
DEFAULT_CHUNK = 256
MAX_RUNS = 10_000_000

_TOP = {"name", "description", "scenario", "controllers", "sample", "options", "vary", "nominal"}
#: what the controllers' nominal model knows of a sampled physical parameter (``params.*``)
NOMINALS = ("base", "sampled")
_SAMPLE = {"method", "seed", "runs", "chunk"}
_VARY_EXTRA = ("mode", "keys")


# =========================================================================== the spec


@dataclass(frozen=True)
class Vary:
    """One sampled input: ``name`` (its column), the scenario ``keys`` it sets, how (``mode``)."""

    name: str
    keys: tuple[str, ...]
    dist: sampling.Distribution
    mode: str = "absolute"

    def values(self, draw: np.ndarray, base: Mapping[str, float]) -> dict[str, np.ndarray]:
        """The value of each key for the draws ``draw`` (``base``: the scenario's own values)."""
        out = {}
        for k in self.keys:
            if self.mode == "absolute":
                out[k] = draw
            elif self.mode == "offset":
                out[k] = base[k] + draw
            else:
                out[k] = base[k] * draw
        return out


@dataclass(frozen=True)
class ScenarioPlan:
    """A base scenario of the campaign and its sampled inputs (common ones first)."""

    label: str                 # the scenario's name (unique in the campaign)
    source: str                # as given in the spec
    data: Mapping[str, Any]    # the scenario as a plain dict (Scenario.to_dict): what the workers get
    vary: tuple[Vary, ...]

    @property
    def base_values(self) -> dict[str, float]:
        out = {}
        for v in self.vary:
            for k in v.keys:
                val = _get(self.data, k)
                if val is not None:
                    out[k] = float(val)
        return out

    def scenario(self):
        from toolbox.model.scenario import scenario_from_dict  # noqa: PLC0415

        return scenario_from_dict(copy.deepcopy(dict(self.data)), source=self.source)


@dataclass(frozen=True)
class CampaignSpec:
    """A validated campaign spec (see the module doc); ``raw``: the spec as given."""

    name: str
    description: str
    scenarios: tuple[ScenarioPlan, ...]
    controllers: tuple[str, ...]
    method: str
    seed: int
    runs: int
    chunk: int
    options: Mapping[str, Any]
    raw: Mapping[str, Any] = field(compare=False, repr=False)
    nominal: str = "base"
    #: the robot models given by reference (``--model``/``--plant-model``/``--controller-model``,
    #: or ``[options]``): option name -> (the reference, portable: a file path made absolute; its
    #: handle in this process, :func:`toolbox.model.loader.resolve_model`). ``options`` hold the
    #: handles; a worker process resolves the references (:func:`run_chunk`)
    models: Mapping[str, tuple[str, str]] = field(default_factory=dict)

    def controller_options(self, index: int, controller: str) -> dict[str, Any]:
        """The simulator options of ``controller`` on the ``index``-th scenario: the spec's
        ``[options]``, and with ``nominal = "base"`` the base scenario's values of the sampled
        ``params.*`` that the controller's law uses, as its ``controller_params`` (the plant
        gets the sampled values, the controller keeps its nominal model; an oracle, which uses
        the true parameters, gets none)."""
        opts = dict(self.options)
        if self.nominal != "base":
            return opts
        plan = self.scenarios[index]
        sampled = [k.split(".", 1)[1] for v in plan.vary for k in v.keys if k.startswith("params.")]
        if not sampled:
            return opts
        from toolbox.model.controllers import get_controller  # noqa: PLC0415
        from toolbox.sim.options import DEFAULTS  # noqa: PLC0415
        from toolbox.sim.simulate import controller_parameters  # noqa: PLC0415

        ctrl = get_controller(controller)
        if ctrl.true_model:
            return opts
        law = controller_parameters(ctrl, opts.get("controller_model", DEFAULTS["controller_model"]))
        base = plan.base_values
        given = dict(opts.get("controller_params") or {})
        nominal = {n: base[f"params.{n}"] for n in sampled if n in law and f"params.{n}" in base}
        if nominal:
            opts["controller_params"] = {**nominal, **given}  # the user's explicit values win
        return opts

    def to_dict(self) -> dict:
        """The spec as JSON-able data (the effective runs, seed and chunk; the base scenarios in full)."""
        raw = copy.deepcopy(dict(self.raw))
        raw.setdefault("sample", {})
        raw["sample"] = {**raw["sample"], "runs": self.runs, "seed": self.seed, "method": self.method,
                         "chunk": self.chunk}
        out = {"spec": raw, "scenarios": {p.label: dict(p.data) for p in self.scenarios}}
        if self.models:  # the handles name the models' content: a changed model file is another campaign
            out["models"] = {k: {"reference": ref, "handle": h} for k, (ref, h) in sorted(self.models.items())}
        return out

    def portable_options(self, index: int, controller: str) -> dict[str, Any]:
        """:meth:`controller_options` with each model handle replaced by its reference (what
        another process, or ``python -m toolbox simulate --set``, can resolve)."""
        opts = self.controller_options(index, controller)
        for key, (ref, handle) in self.models.items():
            if opts.get(key) == handle:
                opts[key] = ref
        return opts

    @property
    def digest(self) -> str:
        """SHA-256 of :meth:`to_dict` (canonical JSON): what a resumed campaign must match."""
        from toolbox.core.jsonio import dumps  # noqa: PLC0415

        return hashlib.sha256(dumps(self.to_dict(), indent=None, sort_keys=True).encode()).hexdigest()


def _for_user_models(scn, options: Mapping[str, Any], vary: Sequence[Vary], problems: list[str], where: str):
    """The base scenario as the run's user models see it (one rule: :mod:`toolbox.model.params`):
    a built-in scenario's own ``[params]`` left out, and each sampled ``params.NAME`` that the
    scenario does not give restated with the plant model's value (its nominal one), so that
    ``mode = "scale"`` / ``"offset"`` scale the robot's own value."""
    from toolbox.model import loader  # noqa: PLC0415
    from toolbox.model import params as RP  # noqa: PLC0415
    from toolbox.model.scenario import ScenarioError  # noqa: PLC0415
    from toolbox.sim.options import DEFAULTS  # noqa: PLC0415

    models = tuple(options.get(k, DEFAULTS[k]) for k in MODEL_OPTIONS)
    if any(loader.is_builtin(m) for m in models):
        return scn
    scn = RP.for_models(scn, models)
    given = scn.param_values
    values = RP.model_values(options.get("plant_model", DEFAULTS["plant_model"]), scn, builtin_scenario=False)
    fill = {k: values[k.split(".", 1)[1]] for v in vary for k in v.keys
            if k.startswith("params.") and k.split(".", 1)[1] not in given and k.split(".", 1)[1] in values}
    if not fill:
        return scn
    try:
        return scn.with_overrides(fill)
    except ScenarioError as exc:  # pragma: no cover - the model's own values passed its checks
        problems.extend(f"{where}: {p}" for p in exc.problems)
        return scn


def _get(data: Mapping, key: str):
    node: Any = data
    for part in key.split("."):
        if not isinstance(node, Mapping) or part not in node:
            return None
        node = node[part]
    return node


def _read_spec(source) -> tuple[dict, Path | None, str]:
    import tomllib  # noqa: PLC0415

    if isinstance(source, Mapping):
        return copy.deepcopy(dict(source)), None, "<spec>"
    if not isinstance(source, (str, os.PathLike)) or source == "":
        raise UsageError(f"the campaign spec must be a CampaignSpec, a mapping (the TOML's tables) or the path "
                         f"of a TOML file, got {type(source).__name__} {checks.show(source)}")
    path = Path(os.fspath(source))
    try:
        missing = not path.exists()
    except (OSError, ValueError):
        missing = True
    if missing:  # the path as given and the directory a relative one is taken from
        raise UsageError(checks.missing_path("campaign spec", source))
    try:
        text = path.read_text(encoding="utf-8")
    except (OSError, UnicodeDecodeError, ValueError) as exc:
        raise UsageError(f"campaign spec {str(path)!r}: cannot read it ({getattr(exc, 'strerror', None) or exc})"
                         ) from None
    try:
        return tomllib.loads(text), path.parent, str(path)
    except tomllib.TOMLDecodeError as exc:
        raise UsageError(f"campaign spec {str(path)!r}: TOML syntax error: {exc}") from None
    except RecursionError:
        raise UsageError(f"campaign spec {str(path)!r}: nested too deeply") from None


def _parse_vary(where: str, table: Any, problems: list[str]) -> list[Vary]:
    if table is None:
        return []
    if not isinstance(table, Mapping):
        problems.append(f"{where} must be a table of [vary.\"KEY\"] tables, got {checks.show(table)}")
        return []
    out = []
    for name, t in table.items():
        w = f"{where}.{name!r}" if "." in name else f"{where}.{name}"
        n0 = len(problems)
        dist = sampling.parse_distribution(w, t, problems, extra=_VARY_EXTRA)
        if not isinstance(t, Mapping):
            continue
        mode = t.get("mode", "absolute")
        if mode not in MODES:
            problems.append(f"{w}.mode: unknown mode {checks.show(mode)} (valid: {', '.join(MODES)})")
        keys = t.get("keys", [name])
        if not isinstance(keys, list) or not keys or not all(isinstance(k, str) and k for k in keys):
            problems.append(f"{w}.keys must be a non-empty list of scenario keys, got {checks.show(keys)}")
        if len(problems) == n0 and dist is not None:
            out.append(Vary(name, tuple(keys), dist, mode))
    return out


def _check_vary(plan_label: str, scn, vary: Sequence[Vary], problems: list[str]):
    """Every key of ``vary`` exists and stays valid at the ends of its support (the scenario
    validator decides); returns the scenario with every key at its median (None if invalid)."""
    from toolbox.model.scenario import ScenarioError  # noqa: PLC0415

    data = scn.to_dict()
    # each key is probed with the others at their medians (fixed ones at their value)
    context: dict[str, float] = {}
    for v in vary:
        for key in v.keys:
            base = checks.as_float(_get(data, key))
            if v.mode == "absolute" or base is not None:
                mid = float(v.dist.ppf(np.array([0.5]))[0])
                context[key] = mid if v.mode == "absolute" else (base + mid if v.mode == "offset" else base * mid)
    try:
        median = scn.with_overrides(context)
    except ScenarioError as exc:
        problems.extend(f"scenario {plan_label}: invalid with every sampled key at its median: {p}"
                        for p in exc.problems)
        return None
    seen: dict[str, str] = {}
    for v in vary:
        for key in v.keys:
            if key in seen:
                problems.append(f"scenario {plan_label}: key {key!r} is set by both vary.{seen[key]} and "
                                f"vary.{v.name}")
                continue
            seen[key] = v.name
            base = _get(data, key)
            if v.mode != "absolute" and (checks.as_float(base) is None):
                problems.append(f"scenario {plan_label}: vary.{v.name} mode {v.mode!r} needs a number at "
                                f"{key!r} in the base scenario, which has {checks.show(base)}")
                continue
            if base is not None and checks.as_float(base) is None:
                problems.append(f"scenario {plan_label}: vary.{v.name}: {key!r} is not a number in the scenario "
                                f"(it is {checks.show(base)}); only scalar keys can be sampled")
                continue
            for probe in v.dist.probes():
                value = probe if v.mode == "absolute" else (base + probe if v.mode == "offset" else base * probe)
                try:
                    scn.with_overrides({**context, key: float(value)})
                except ScenarioError as exc:
                    problems.extend(f"scenario {plan_label}: vary.{v.name} can set {key} = {value!r} "
                                    f"(an end of its distribution's support), which is invalid: {p}"
                                    for p in exc.problems)
                    break
    return median


def _check_binding(label: str, scn, options: Mapping[str, Mapping], problems: list[str]) -> None:
    """The simulator accepts the (median) scenario under every controller with its options
    (``{controller: options}``; e.g. a ``params.NAME`` the models do not have)."""
    from toolbox.sim.simulate import _prepare  # noqa: PLC0415 - the simulator's own binding check, no compiling

    for c, opts in options.items():
        try:
            _prepare(scn, c, **dict(opts))
        except UsageError as exc:
            problems.extend(f"scenario {label} under {c}: {p}" for p in exc.problems)


def portable_reference(ref: Any) -> Any:
    """A model reference that resolves from any working directory: ``path/to/robot.py:function``
    with the path made absolute (names and ``module:function`` as they are)."""
    if isinstance(ref, str) and ":" in ref:
        path, _, fn = ref.rpartition(":")
        if path.endswith(".py") and not os.path.isabs(path):
            return f"{os.path.abspath(path)}:{fn}"
    return ref


MODEL_OPTIONS = ("plant_model", "controller_model")


def _builtin_models_only(options: dict, where: str, problems: list[str]) -> None:
    """The spec's own ``[options]`` model names, resolved with the file rule of
    :func:`toolbox.model.loader.resolve_model` (``from_file``: a registry name only, never a
    Python reference, which would run code); a refused one is dropped from ``options``."""
    from toolbox.model.loader import ModelReferenceError, resolve_model  # noqa: PLC0415

    for key in MODEL_OPTIONS:
        if key in options:
            try:
                options[key] = resolve_model(options[key], from_file=where)
            except ModelReferenceError as exc:
                problems.extend(f"[options] {key}: {p}" for p in exc.problems)
                del options[key]


def load_spec(source, *, runs: int | None = None, seed: int | None = None, chunk: int | None = None,
              models: Mapping[str, Any] | None = None) -> CampaignSpec:
    """Validate a campaign spec (a TOML path or a mapping; ``runs``/``seed``/``chunk`` replace
    the spec's); every problem is raised at once as a :class:`UsageError`.  ``models``:
    ``{"plant_model": REF, "controller_model": REF}`` (either), robot models for every run
    (a built-in name, ``module:function`` or ``path/to/robot.py:function``: what the
    command's ``--model``/``--plant-model``/``--controller-model`` give); they join the spec's
    ``[options]`` (naming one there too is a problem)."""
    from toolbox.model.controllers import CONTROLLERS  # noqa: PLC0415
    from toolbox.model.scenario import load_scenario  # noqa: PLC0415
    from toolbox.sim.options import SimOptions  # noqa: PLC0415

    data, folder, where = _read_spec(source)
    problems: list[str] = []
    for k in sorted(set(data) - _TOP):
        problems.append(f"unknown key {k!r} in the campaign spec (valid: {', '.join(sorted(_TOP))})")
    name = data.get("name", Path(where).stem if folder is not None else "campaign")
    if not isinstance(name, str) or not name:
        problems.append(f"name must be a non-empty string, got {checks.show(name)}")
    desc = data.get("description", "")
    if not isinstance(desc, str):
        problems.append(f"description must be a string, got {checks.show(desc)}")
    ctrls = data.get("controllers")
    if not isinstance(ctrls, list) or not ctrls:
        problems.append(f"controllers must be a non-empty list of names, got {checks.show(ctrls)} "
                        f"(valid: {', '.join(CONTROLLERS)})")
        ctrls = []
    for c in ctrls:
        if not isinstance(c, str) or c not in CONTROLLERS:
            problems.append(f"unknown controller {checks.show(c)} (valid: {', '.join(CONTROLLERS)})")
    if len(set(map(str, ctrls))) != len(ctrls):
        problems.append(f"controllers: a controller is listed twice ({ctrls})")
    sample = data.get("sample", {})
    if not isinstance(sample, Mapping):
        problems.append(f"[sample] must be a table, got {checks.show(sample)}")
        sample = {}
    for k in sorted(set(sample) - _SAMPLE):
        problems.append(f"unknown key sample.{k} (valid: {', '.join(sorted(_SAMPLE))})")
    method = sample.get("method", "random")
    if method not in sampling.METHODS:
        problems.append(f"sample.method: unknown method {checks.show(method)} (valid: {', '.join(sampling.METHODS)})")
    seed_v = checks.integer("seed" if seed is not None else "sample.seed", sample.get("seed", 0) if seed is None
                            else seed, problems, minimum=0, maximum=2**63 - 1)
    runs_v = checks.integer("--runs" if runs is not None else "sample.runs",
                            sample.get("runs") if runs is None else runs, problems, minimum=1, maximum=MAX_RUNS) \
        if (runs is not None or "runs" in sample) else None
    if runs_v is None and runs is None and "runs" not in sample:
        problems.append("sample.runs: the number of samples per scenario is required (or give --runs N)")
    nominal = data.get("nominal", "base")
    if nominal not in NOMINALS:
        problems.append(f"nominal: unknown value {checks.show(nominal)} (valid: {', '.join(NOMINALS)}: the "
                        "controllers' nominal parameters stay at the base scenario's, or follow the samples)")
    chunk_v = checks.integer("chunk" if chunk is not None else "sample.chunk",
                             sample.get("chunk", DEFAULT_CHUNK) if chunk is None else chunk, problems, minimum=1,
                             maximum=MAX_RUNS)
    options = data.get("options", {})
    options_ok = True
    if not isinstance(options, Mapping):
        problems.append(f"[options] must be a table of simulator options, got {checks.show(options)}")
        options = {}
    options = dict(options) if isinstance(options, Mapping) else options
    if isinstance(options, dict):  # a spec names built-in models only: a shared file never runs code
        _builtin_models_only(options, where, problems)
    for key, ref in dict(models or {}).items():
        if key not in MODEL_OPTIONS:
            raise TypeError(f"load_spec: models keys are {MODEL_OPTIONS}, got {key!r}")  # a caller's bug
        if ref is None:
            continue
        flag = "--" + key.replace("_", "-")
        if isinstance(options, dict) and key in options:
            problems.append(f"{flag} and the spec's [options] {key} both name the {key.split('_')[0]}'s model: "
                            "give one")
        elif isinstance(options, dict):
            options[key] = portable_reference(ref)
    handles: dict[str, tuple[str, str]] = {}
    if isinstance(options, Mapping):
        n0 = len(problems)
        sim = SimOptions.collect(problems, None, **dict(options))
        options_ok = len(problems) == n0
        if options_ok and sim is not None:
            for key in MODEL_OPTIONS:
                if key in options and getattr(sim, key) != options[key]:  # a reference, resolved
                    handles[key] = (portable_reference(options[key]), getattr(sim, key))
                    options[key] = getattr(sim, key)
    common = _parse_vary("vary", data.get("vary"), problems)
    raw_sc = data.get("scenario")
    if isinstance(raw_sc, str):
        raw_sc = [{"base": raw_sc}]
    if not isinstance(raw_sc, list) or not raw_sc:
        problems.append(f"scenario must be a scenario name or file, or [[scenario]] tables with base = ..., "
                        f"got {checks.show(raw_sc)}")
        raw_sc = []
    plans, medians = [], []
    for i, entry in enumerate(raw_sc):
        w = f"scenario[{i}]"
        if not isinstance(entry, Mapping) or not isinstance(entry.get("base"), str):
            problems.append(f"{w} must be a table with base = \"NAME\" or \"FILE.toml\", got {checks.show(entry)}")
            continue
        for k in sorted(set(entry) - {"base", "vary"}):
            problems.append(f"unknown key {w}.{k} (valid: base, vary)")
        own = _parse_vary(f"{w}.vary", entry.get("vary"), problems)
        base = entry["base"]
        ref = base
        if folder is not None and (base.endswith(".toml") or "/" in base) and not Path(base).is_absolute():
            ref = str(folder / base)
        try:
            scn = load_scenario(ref)
        except UsageError as exc:
            problems.extend(f"{w}: {p}" for p in exc.problems)
            continue
        names = {v.name for v in common}
        for v in own:
            if v.name in names:
                problems.append(f"{w}.vary.{v.name}: also in the common [vary] (give it once)")
        vary = (*common, *[v for v in own if v.name not in names])
        if options_ok and isinstance(options, Mapping):
            scn = _for_user_models(scn, options, vary, problems, w)
        median = _check_vary(scn.name, scn, vary, problems)
        medians.append(median)
        plans.append(ScenarioPlan(scn.name, base, scn.to_dict(), tuple(vary)))
    labels = [p.label for p in plans]
    if len(set(labels)) != len(labels):
        problems.append(f"scenario: a scenario is listed twice ({labels})")
    known = [c for c in ctrls if c in CONTROLLERS]
    if problems:  # the simulator's binding problems too, with the spec's options
        if options_ok:
            for plan, median in zip(plans, medians):
                if median is not None:
                    _check_binding(plan.label, median, {c: options for c in known}, problems)
        raise UsageError(list(dict.fromkeys(problems)))
    spec = CampaignSpec(name, desc, tuple(plans), tuple(ctrls), method, seed_v, runs_v, chunk_v, dict(options),
                        data, nominal, handles)
    for j, (plan, median) in enumerate(zip(plans, medians)):
        _check_binding(plan.label, median, {c: spec.controller_options(j, c) for c in known}, problems)
    if problems:
        raise UsageError(list(dict.fromkeys(problems)))
    return spec


# =========================================================================== samples


def plan_seed(seed: int, index: int) -> int:
    """The seed of the draws of the ``index``-th scenario of a campaign with ``seed``."""
    return int(np.random.SeedSequence([seed, index]).generate_state(1, dtype=np.uint64)[0])


def draws(spec: CampaignSpec, index: int) -> tuple[dict[str, np.ndarray], dict[str, np.ndarray]]:
    """``(draw columns by vary name, value columns by scenario key)`` of the ``index``-th
    scenario: ``spec.runs`` rows, the same for every controller."""
    plan = spec.scenarios[index]
    u = sampling.uniforms(spec.method, spec.runs, len(plan.vary), plan_seed(spec.seed, index))
    base = plan.base_values
    drawn, values = {}, {}
    for j, v in enumerate(plan.vary):
        x = np.asarray(v.dist.ppf(u[:, j]), dtype=float)
        drawn[v.name] = x
        values.update(v.values(x, base))
    return drawn, values


def variations(values: Mapping[str, np.ndarray], rows: range) -> list[dict[str, float]]:
    """The scenario overrides of each sample in ``rows``."""
    return [{k: float(col[i]) for k, col in values.items()} for i in rows]


# =========================================================================== tasks


@dataclass(frozen=True)
class ChunkTask:
    """One engine call: the samples ``start:stop`` of one scenario (as data) under one controller.

    ``values`` holds the scenario keys' values of those samples only (arrays), so that a
    campaign's tasks stay small in memory and in a Dask message; :attr:`variations` builds
    the override mappings when the task runs."""

    key: str
    plan: int
    chunk: int
    controller: str
    scenario: Mapping[str, Any]
    source: str
    values: Mapping[str, np.ndarray]
    options: Mapping[str, Any]
    threads: int
    engine: str = "streaming"
    #: model handle -> its reference, for a worker process that has not resolved it yet
    models: Mapping[str, str] = field(default_factory=dict)

    @property
    def n(self) -> int:
        return len(next(iter(self.values.values()))) if self.values else 0

    @property
    def variations(self) -> list[dict[str, float]]:
        return variations(self.values, range(self.n))


def _metrics_by_trajectory(*, scenario, controller, variations, threads, **options) -> dict[str, np.ndarray]:
    """The same metrics as :func:`toolbox.analysis.streaming.simulate_metrics`, computed
    independently from full trajectories: one :func:`~toolbox.sim.simulate.simulate_batch`
    per group of variations that share an input stream, then
    :func:`~toolbox.analysis.metrics.compute_metrics` per run.  The cross-check of the
    streaming engine (slow: it stores every trajectory)."""
    from toolbox.analysis.metrics import compute_metrics  # noqa: PLC0415
    from toolbox.sim.simulate import simulate_batch  # noqa: PLC0415

    n = len(variations)
    out = {m: np.full(n, np.nan) for m in FLOAT_METRICS}
    out["diverged"] = np.zeros(n, dtype=bool)
    out["diverged_at"] = np.full(n, np.nan)
    out["status"] = np.zeros(n, dtype=np.int8)
    groups: dict[tuple, list[int]] = {}
    events = ("payload.time", "friction.step.time", "T", "dt")
    for i, var in enumerate(variations):
        groups.setdefault(tuple((k, var.get(k)) for k in events), []).append(i)
    for idx in groups.values():
        results = simulate_batch(scenario=scenario, controller=controller, variations=[variations[i] for i in idx],
                                 threads=threads, **options)
        for i, res in zip(idx, results):
            m = compute_metrics(res)
            for name in FLOAT_METRICS:
                out[name][i] = math.nan if m[name] is None else m[name]
            out["diverged"][i] = m["diverged"]
            out["diverged_at"][i] = math.nan if m["diverged_at"] is None else m["diverged_at"]
            out["status"][i] = 1 if m["diverged"] else 0
    return out


def solver_controller(name: str) -> bool:
    """Whether ``name``'s law is an optimisation solved per control period (``Controller.engine
    == "solver"``, the NMPC family): its runs go one by one through ``simulate_batch`` +
    ``compute_metrics`` (:func:`toolbox.analysis.streaming.simulate_metrics` routes them),
    with either campaign engine."""
    from toolbox.model.controllers import CONTROLLERS  # noqa: PLC0415

    ctrl = CONTROLLERS.get(name)
    return ctrl is not None and getattr(ctrl, "engine", "step") == "solver"


def run_chunk(task: ChunkTask, progress: Callable[[int], Any] | None = None) -> dict[str, np.ndarray]:
    """The metric arrays of one task (runs in a worker: everything it needs is in ``task``;
    the compiled step is built or loaded from the content-keyed cache of the process).
    ``progress(k)``: called after runs finish (per run for a solver controller), never
    more than ``task.n`` in all."""
    from toolbox.model.scenario import scenario_from_dict  # noqa: PLC0415

    _resolve_models(task.models)
    scn = scenario_from_dict(copy.deepcopy(dict(task.scenario)), source=task.source)
    extra: dict[str, Any] = {}
    if task.engine == "trajectory" and not solver_controller(task.controller):
        fn: Callable = _metrics_by_trajectory
    else:
        from toolbox.analysis.streaming import simulate_metrics as fn  # noqa: PLC0415

        if progress is not None and solver_controller(task.controller):
            extra["progress"] = progress
    out = fn(scenario=scn, controller=task.controller, variations=task.variations, threads=task.threads,
             **dict(task.options), **extra)
    return {m: np.asarray(out[m]) for m in (*METRICS, "status")}


def _resolve_models(models: Mapping[str, str]) -> None:
    """Register the user models of a task in this process (a Dask worker's first task loads them
    from their references); a reference that gives other content here than where the campaign
    was started is refused (the runs would not be the spec's)."""
    if not models:
        return
    from toolbox.codegen import keys  # noqa: PLC0415
    from toolbox.model.loader import resolve_model  # noqa: PLC0415

    for handle, ref in models.items():
        if keys.is_registered(handle):
            continue
        got = resolve_model(ref)
        if got != handle:
            raise UsageError(f"model {ref!r} gives {got} in this process (a worker), but {handle} where the "
                             "campaign was started: the model file or its nominal values differ between machines")


def tasks(spec: CampaignSpec, *, threads: int = 2, engine: str = "streaming",
          drawn: Sequence[tuple[dict, dict]] | None = None) -> list[ChunkTask]:
    """Every task of the campaign, in a fixed order (scenario, chunk, controller).  ``drawn``:
    :func:`draws` of every scenario, when the caller has them (the tasks' values are read-only
    views of those columns, not copies)."""
    out = []
    for j, plan in enumerate(spec.scenarios):
        _, values = drawn[j] if drawn is not None else draws(spec, j)
        opts = {ctrl: spec.controller_options(j, ctrl) for ctrl in spec.controllers}
        models = {h: ref for ref, h in spec.models.values()}
        for c in range(-(-spec.runs // spec.chunk)):
            rows = range(c * spec.chunk, min((c + 1) * spec.chunk, spec.runs))
            part = {k: _read_only_view(col[rows.start:rows.stop]) for k, col in values.items()}
            for ctrl in spec.controllers:
                key = f"{j:02d}-{file_stem(plan.label)}/{ctrl}/{c:06d}"  # a name is data, not a path
                out.append(ChunkTask(key, j, c, ctrl, plan.data, plan.source, part, opts[ctrl], threads, engine,
                                     models))
    return out


# =========================================================================== result


def _read_only_view(a: np.ndarray) -> np.ndarray:
    """A read-only view of ``a`` (strided views stay views: no copy)."""
    v = a.view()
    v.setflags(write=False)
    return v


def _frozen(a: np.ndarray) -> np.ndarray:
    a = np.ascontiguousarray(a)
    a.setflags(write=False)
    return a


@dataclass(frozen=True)
class CampaignResult:
    """The table of a campaign: one row per (scenario, sample, controller), columns as
    read-only arrays (``columns``: ``scenario``, ``sample``, ``controller``, ``draw.NAME``
    per sampled input, ``value.KEY`` per scenario key set, every metric, ``status``).
    ``info``: spec, seed, engine, versions (deterministic); ``timings``: wall-clock
    seconds (volatile)."""

    spec: CampaignSpec
    columns: Mapping[str, np.ndarray]
    info: Mapping[str, Any]
    timings: Mapping[str, Any]

    @property
    def n_rows(self) -> int:
        return len(self.columns["sample"])

    def to_pandas(self, start: int = 0, stop: int | None = None):
        """A ``pandas.DataFrame`` of the table's rows ``start:stop`` (default all; a copy)."""
        import pandas as pd  # noqa: PLC0415

        return pd.DataFrame({k: np.array(v[start:stop]) for k, v in self.columns.items()})

    def select(self, scenario: str, controller: str, columns: Sequence[str] | None = None) -> dict[str, np.ndarray]:
        """The columns (all, or the ``columns`` named) of one (scenario, controller), rows in sample
        order.  Naming the columns keeps a large table's selection small (the report's statistics)."""
        mask = (self.columns["scenario"] == scenario) & (self.columns["controller"] == controller)
        names = self.columns if columns is None else columns
        return {k: self.columns[k][mask] for k in names}


STATUS_NAMES = {0: "ok", 1: "diverged"}


class _Table:
    """The campaign table being filled: every column allocated once at its final size, in
    (scenario, sample, controller) order; the sampled columns are filled at once, each chunk's
    metrics as it arrives (:meth:`put`: nothing but the table is held, whatever the number of
    chunks)."""

    def __init__(self, spec: CampaignSpec, drawn: Sequence[tuple[Mapping, Mapping]] | None = None):
        self.spec = spec
        self.draw_names = list(dict.fromkeys(v.name for p in spec.scenarios for v in p.vary))
        self.keys = list(dict.fromkeys(k for p in spec.scenarios for v in p.vary for k in v.keys))
        nc, n = len(spec.controllers), spec.runs
        self.total = total = n * nc * len(spec.scenarios)
        cols: dict[str, np.ndarray] = {"scenario": np.empty(total, dtype=object),
                                       "sample": np.empty(total, dtype=np.int64),
                                       "controller": np.empty(total, dtype=object)}
        for name in self.draw_names:
            cols[f"draw.{name}"] = np.full(total, np.nan)
        for key in self.keys:
            cols[f"value.{key}"] = np.full(total, np.nan)
        self._present: list[set[str]] = []
        for j, plan in enumerate(spec.scenarios):
            got, values = drawn[j] if drawn is not None else draws(spec, j)
            self._present.append(set(values))
            off = j * n * nc
            cols["scenario"][off:off + n * nc] = plan.label
            cols["sample"][off:off + n * nc] = np.repeat(np.arange(n), nc)
            for ci, ctrl in enumerate(spec.controllers):  # rows: sample-major, controllers in spec order
                rows = slice(off + ci, off + n * nc, nc)
                cols["controller"][rows] = ctrl
                for name in self.draw_names:
                    if name in got:
                        cols[f"draw.{name}"][rows] = got[name]
                for key in self.keys:
                    if key in values:
                        cols[f"value.{key}"][rows] = values[key]
        self.cols = cols
        self.status = np.zeros(total, dtype=np.int64)
        self.filled: set[tuple[int, int, int]] = set()
        self._index = {c: i for i, c in enumerate(spec.controllers)}

    def values(self, plan: int) -> dict[str, np.ndarray]:
        """The scenario keys' values of scenario ``plan``, one per sample: read-only (strided)
        views of the table's ``value.KEY`` columns (what :func:`draws` gave, the same numbers)."""
        spec, nc = self.spec, len(self.spec.controllers)
        off = plan * spec.runs * nc
        keys = [k for v in spec.scenarios[plan].vary for k in v.keys]
        return {k: _read_only_view(self.cols[f"value.{k}"][off:off + spec.runs * nc:nc]) for k in keys
                if k in self._present[plan]}

    def put(self, plan: int, chunk: int, controller: str, out: Mapping[str, np.ndarray]) -> None:
        """The metrics of one chunk (task ``plan``, ``chunk``, ``controller``) into their rows."""
        spec, nc = self.spec, len(self.spec.controllers)
        ci = self._index[controller]
        off = plan * spec.runs * nc
        a = off + chunk * spec.chunk * nc + ci
        b = off + min((chunk + 1) * spec.chunk, spec.runs) * nc
        for m in METRICS:
            col = self.cols.get(m)
            if col is None:
                col = self.cols[m] = np.empty(self.total, dtype=np.asarray(out[m]).dtype)
            col[a:b:nc] = out[m]
        self.status[a:b:nc] = out["status"]
        self.filled.add((plan, chunk, ci))

    def columns(self) -> dict[str, np.ndarray]:
        """The finished table (every chunk put), columns in their fixed order, read-only."""
        spec = self.spec
        n_chunks = -(-spec.runs // spec.chunk)
        missing = len(spec.scenarios) * n_chunks * len(spec.controllers) - len(self.filled)
        if missing:  # pragma: no cover - run_campaign puts every task
            raise RuntimeError(f"campaign table: {missing} chunks were not filled")
        status, self.status = self.status, None
        if status.size and status.min() < 0:  # pragma: no cover - the engines give 0 or 1
            raise RuntimeError(f"unknown run status {int(status.min())}")
        top = int(status.max(initial=0))
        names = np.array([STATUS_NAMES.get(s, str(s)) for s in range(top + 1)], dtype=object)
        self.cols["status"] = names[status]
        del status
        order = ["scenario", "sample", "controller", *[f"draw.{d}" for d in self.draw_names],
                 *[f"value.{k}" for k in self.keys], *METRICS, "status"]
        return {k: _frozen(self.cols[k]) for k in order}


def _assemble(spec: CampaignSpec, results: Mapping[str, Mapping[str, np.ndarray]],
              drawn: Sequence[tuple[Mapping, Mapping]] | None = None) -> dict[str, np.ndarray]:
    """The table from the chunk results (keyed by task key), in (scenario, sample, controller) order."""
    table = _Table(spec, drawn)
    for j, plan in enumerate(spec.scenarios):
        for ctrl in spec.controllers:
            for c in range(-(-spec.runs // spec.chunk)):
                table.put(j, c, ctrl, results[f"{j:02d}-{plan.label}/{ctrl}/{c:06d}"])
    return table.columns()


# =========================================================================== running


def _progress(total: int, quiet: bool):
    disable = quiet or bool(os.environ.get("CI")) or not (hasattr(sys.stderr, "isatty") and sys.stderr.isatty())
    from tqdm import tqdm  # noqa: PLC0415

    return tqdm(total=total, unit="run", desc="campaign", disable=disable, smoothing=0.1, dynamic_ncols=True)


def check_scheduler(scheduler: str, problems: list[str]) -> None:
    """``local``, ``dask``, or the address of a Dask scheduler (``tcp://HOST:PORT``; also ``tls://``,
    ``inproc://``)."""
    if scheduler in SCHEDULERS:
        return
    if isinstance(scheduler, str) and "://" in scheduler:
        proto, _, rest = scheduler.partition("://")
        if proto in ("tcp", "tls", "inproc", "ws", "wss", "ucx") and rest:
            return
    problems.append(f"--scheduler: unknown scheduler {checks.show(scheduler)} "
                    "(valid: local, dask, tcp://HOST:PORT)")


def work_dir_problems(work_dir, problems: list[str]) -> None:
    """``work_dir`` of :func:`run_campaign`: None, or a path (str / os.PathLike) that is a directory
    or can become one, and whose ``chunks`` is a directory or absent (checked before any run)."""
    if work_dir is None:
        return
    if not isinstance(work_dir, (str, os.PathLike)) or work_dir == "":
        problems.append(f"work_dir must be the path of a directory (or None: no chunks kept), got "
                        f"{type(work_dir).__name__} {checks.show(work_dir)}")
        return
    path = Path(os.fspath(work_dir))
    for p in (path, *path.parents):
        if p.exists():
            if not p.is_dir():
                problems.append(f"work_dir {str(path)!r}: {str(p)!r} is not a directory (the chunks are written "
                                f"to {str(path / 'chunks')!r})")
            elif p == path and (path / "chunks").exists() and not (path / "chunks").is_dir():
                problems.append(f"work_dir {str(path)!r}: its 'chunks' is not a directory (the chunks are "
                                "written there)")
            return


def run_campaign(spec: CampaignSpec | Mapping | str | os.PathLike, *, work_dir: str | os.PathLike | None = None,
                 resume: bool = False, scheduler: str = "local", workers: int = 1, threads: int = 2,
                 engine: str = "streaming", quiet: bool = True, dask_processes: bool = False,
                 _fail_after_chunks: int | None = None) -> CampaignResult:
    """Run ``spec`` (a :class:`CampaignSpec`, or what :func:`load_spec` takes) and return its table.

    ``work_dir``: where finished chunks are written (``work_dir/chunks``), as they complete;
    ``resume``: reuse the chunks there (refused when they belong to another spec).  Without
    ``resume`` old chunks are replaced.  ``scheduler``: ``"local"`` (``workers`` tasks at a
    time in threads of this process), ``"dask"`` (a ``dask.distributed.LocalCluster`` of
    ``workers`` workers; ``dask_processes``: worker processes rather than threads), or
    ``"tcp://HOST:PORT"`` (an existing Dask scheduler).  ``threads``: engine threads per task.
    ``engine``: ``"streaming"`` (:func:`toolbox.analysis.streaming.simulate_metrics`) or
    ``"trajectory"`` (full trajectories + ``compute_metrics``: the slow cross-check).
    ``_fail_after_chunks`` (tests): raise after writing that many chunks (a "kill")."""
    from toolbox.studies import chunks as store  # noqa: PLC0415

    t_start = time.perf_counter()
    problems: list[str] = []
    if not isinstance(spec, CampaignSpec):
        try:
            spec = load_spec(spec)
        except UsageError as exc:  # with the other arguments' problems, at once
            problems += exc.problems
    check_scheduler(scheduler, problems)
    checks.integer("workers", workers, problems, minimum=1, maximum=1024)
    checks.integer("threads", threads, problems, minimum=1, maximum=256)
    checks.one_of("engine", engine, ENGINES, problems)
    if resume and work_dir is None:
        problems.append("resume needs a work directory (--out DIR) holding the chunks of the earlier run")
    work_dir_problems(work_dir, problems)
    if problems:
        raise UsageError(problems)
    table = _Table(spec)  # the draws, once, into the table's columns
    drawn = [({}, table.values(j)) for j in range(len(spec.scenarios))]
    todo = tasks(spec, threads=threads, engine=engine, drawn=drawn)  # their values: views of the table's
    have: set[str] = set()
    st = None
    if work_dir is not None:
        st = store.ChunkStore(Path(work_dir) / "chunks", digest=spec.digest, engine=engine,
                              keys=[t.key for t in todo])
        reused = st.open(resume=resume)
        for t in todo:
            got = reused.pop(t.key, None)
            if got is not None and all(len(got.get(m, ())) == t.n for m in (*METRICS, "status")):
                table.put(t.plan, t.chunk, t.controller, got)
                have.add(t.key)
        del reused
    pending = [t for t in todo if t.key not in have]
    n_written = [0]
    bar = _progress(sum(t.n for t in todo), quiet)
    bar.update(sum(t.n for t in todo if t.key in have))
    shown: dict[str, int] = {}  # runs of a running task already on the bar (a solver controller's, per run)

    def progress_for(task: ChunkTask) -> Callable[[int], None]:
        def step(k: int) -> None:
            shown[task.key] = shown.get(task.key, 0) + k
            bar.update(k)
        return step

    def done(task: ChunkTask, out: Mapping[str, np.ndarray]) -> None:
        table.put(task.plan, task.chunk, task.controller, out)
        if st is not None:
            st.write(task.key, out)
        n_written[0] += 1
        bar.update(task.n - shown.pop(task.key, 0))
        if _fail_after_chunks is not None and n_written[0] >= _fail_after_chunks:
            raise RuntimeError(f"injected failure after {n_written[0]} chunks")

    t_run = time.perf_counter()
    try:
        if scheduler == "local":
            _run_local(pending, workers, done, progress_for)
        else:
            _run_dask(pending, scheduler, workers, dask_processes, done)
    finally:
        bar.close()
    t_run = time.perf_counter() - t_run
    n_todo, n_pending, pending_runs = len(todo), len(pending), sum(t.n for t in pending)
    del todo, pending, drawn  # the tasks' views of the values
    cols = table.columns()  # the same arrays as the table's (no copy)
    n_runs = spec.runs * len(spec.scenarios) * len(spec.controllers)
    info = {"name": spec.name, "spec": spec.to_dict(), "spec_sha256": spec.digest, "seed": spec.seed,
            "method": spec.method, "runs_per_scenario": spec.runs, "rows": n_runs, "engine": engine,
            "chunk": spec.chunk, "controllers": list(spec.controllers),
            "scenarios": [p.label for p in spec.scenarios]}
    timings = {"total_s": time.perf_counter() - t_start, "run_s": t_run, "scheduler": scheduler,
               "workers": workers, "threads": threads, "chunks_run": n_pending,
               "chunks_reused": n_todo - n_pending,
               "runs_per_s": (pending_runs / t_run) if t_run > 0 else None}
    return CampaignResult(spec, cols, info, timings)


def _run_local(pending: Sequence[ChunkTask], workers: int, done, progress_for=None) -> None:
    def run(t: ChunkTask):
        return run_chunk(t, progress_for(t) if progress_for is not None else None)

    if workers == 1:
        for t in pending:
            done(t, run(t))
        return
    from concurrent.futures import FIRST_COMPLETED, ThreadPoolExecutor, wait  # noqa: PLC0415

    with ThreadPoolExecutor(max_workers=workers) as pool:
        it = iter(pending)
        running = {}
        for t in it:  # at most 2 x workers queued: chunk results stay few in memory
            running[pool.submit(run, t)] = t
            if len(running) >= 2 * workers:
                break
        while running:
            finished, _ = wait(running, return_when=FIRST_COMPLETED)
            for f in finished:
                t = running.pop(f)
                done(t, f.result())
                nxt = next(it, None)
                if nxt is not None:
                    running[pool.submit(run, nxt)] = nxt


def _run_dask(pending: Sequence[ChunkTask], scheduler: str, workers: int, processes: bool, done) -> None:
    try:
        from dask.distributed import Client, LocalCluster, as_completed  # noqa: PLC0415
    except ImportError:
        raise UsageError(f"--scheduler {scheduler} needs dask.distributed: pip install 'nhbot[cluster]' "
                         "(or pip install 'dask[distributed]')") from None
    cluster = None
    try:
        if scheduler == "dask":
            cluster = LocalCluster(n_workers=workers, threads_per_worker=1, processes=processes,
                                   dashboard_address=None)  # no dashboard server: ~0.2-0.4 s of start-up and close
            client = Client(cluster)
        else:
            try:
                client = Client(scheduler, timeout="20s")
            except OSError as exc:
                raise UsageError(f"--scheduler {scheduler}: cannot connect to the Dask scheduler ({exc})") from None
        with client:
            futures = client.map(run_chunk, list(pending), pure=False)
            by_future = dict(zip(futures, pending))
            for fut in as_completed(futures):
                done(by_future.pop(fut), fut.result())
                fut.release()
    finally:
        if cluster is not None:
            cluster.close()


# =========================================================================== worst samples


def primary_controller(spec: CampaignSpec) -> str:
    """The controller the worst samples are ranked by: ``nn`` when the campaign has it, else the first."""
    return "nn" if "nn" in spec.controllers else spec.controllers[0]


def worst_samples(result: CampaignResult, k: int, *, metric: str = "iae_position") -> dict[str, list[int]]:
    """Per scenario, the ``k`` samples where :func:`primary_controller` does worst: diverged
    runs first (earliest first), then the largest ``metric``; ties by sample index."""
    ctrl = primary_controller(result.spec)
    out = {}
    for plan in result.spec.scenarios:
        rows = result.select(plan.label, ctrl, ("sample", "diverged", "diverged_at", metric))
        div = rows["diverged"].astype(bool)
        at = np.where(div, rows["diverged_at"], np.inf)
        val = np.where(np.isnan(rows[metric]), -np.inf, rows[metric])
        order = np.lexsort((rows["sample"], -val, at, ~div))
        out[plan.label] = [int(rows["sample"][i]) for i in order[:k]]
    return out


def sample_scenario(spec: CampaignSpec, label: str, sample: int):
    """The scenario of one sample (the base with its overrides) as a validated :class:`Scenario`."""
    j = [p.label for p in spec.scenarios].index(label)
    _, values = draws(spec, j)
    var = variations(values, range(sample, sample + 1))[0]
    return spec.scenarios[j].scenario().with_overrides(var), var


def worst_trajectories(result: CampaignResult, k: int) -> dict[str, list[dict]]:
    """The ``k`` worst samples of each scenario (:func:`worst_samples`) re-run with full
    trajectories: per scenario a list of ``{"sample", "scenario" (Scenario), "overrides",
    "runs": {controller: SimulationResult}}``."""
    from toolbox.sim.simulate import simulate  # noqa: PLC0415

    out: dict[str, list[dict]] = {}
    if k <= 0:
        return out
    for label, samples in worst_samples(result, k).items():
        items = []
        for s in samples:
            scn, var = sample_scenario(result.spec, label, s)
            j = [p.label for p in result.spec.scenarios].index(label)
            runs = {c: simulate(scenario=scn, controller=c, **result.spec.controller_options(j, c))
                    for c in result.spec.controllers}
            items.append({"sample": s, "scenario": scn, "overrides": var, "runs": runs})
        out[label] = items
    return out
