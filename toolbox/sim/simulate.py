"""Closed-loop simulation: ``simulate(*, scenario, controller, ...) -> SimulationResult``.

The whole run -- plant, controller, reference samples, friction (39), payload
event, measurement noise, torque saturation, Lyapunov function -- is one generated
step function (:mod:`toolbox.sim.integrator`: fixed-step RK4 with the step ``dt`` of the
scenario, ``N`` steps on the grid ``t_k = k dt``) called ``N + 1`` times in one call
from Python, by one of two engines (``engine=``):

* ``'c'`` (default with a C compiler): the step compiled with a small C driver that
  loops over the steps, and over the runs of a batch in POSIX threads
  (:mod:`toolbox.sim.cloop`);
* ``'casadi'``: compiled 1000-step blocks (``mapaccum``) chained by CasADi, a batch as
  a threaded ``map`` (:func:`toolbox.sim.integrator.run_batch`); without a compiler, the
  same functions in CasADi's virtual machine.

Both evaluate the same generated C code of the step, so they agree bit for bit
(tested); the C engine is ~1.8-2.5x faster for one run and ~2-3x for a 64-run batch
(``reports/bench``).

Inputs prepared here with numpy (all seeded, all on the step grid):

* reference samples at ``t_k``, ``t_k + dt/2``, ``t_k + dt`` (``reference.sample``);
* the true physical parameters of each step (the payload drop at a step boundary);
* the friction levels ``[f1 + f(t), f2 + f(t)]`` (the friction step at a step boundary);
* Gaussian noise ``[x, y, theta, v, omega]`` added to the state the controller sees
  (one sample per step; with a hold, the sample of the control instant);
* the torque limit (``inf`` without one): each wheel torque is clipped to it.

Divergence (a non-finite state or an entry beyond 1e6, or any other recorded value
that is not finite, e.g. ``L`` overflowing: the rule of :mod:`toolbox.sim.result`)
is *reported*, not raised: ``success = False``, ``message`` and ``diverged_at`` give
the time; the samples from there on are NaN.

``simulate_batch`` runs several variations of one scenario (initial states,
parameters, gains, ...: anything but the time grid, the reference, the event
times and the noise, which the runs share) together, in ``threads`` threads.  The
options are checked once for the batch; the results' arrays are read-only views of
the engine's output (no copies).

Options: one :class:`~toolbox.sim.options.SimOptions` (frozen, validated once, every
default in one place) per call; ``simulate(..., robust="tanh")`` builds it from the
keywords.  The step's inputs are packed only through the names of
:func:`toolbox.sim.integrator.layout` (``x``: plant, W, hold; ``c``: gains, switches,
parameters, friction, torque limit, dt; ``u``: the stream parts).  Before anything is
allocated, :mod:`toolbox.sim.memory` estimates what the run needs and refuses beyond
the memory limit, saying how to proceed (``record_every`` keeps every k-th sample).

Settings: :class:`SimulationSettings` (frozen, JSON-able through ``to_dict``) is
recorded in ``result.settings``, plus ``timing`` (wall-clock seconds of the
build and of the run -- the only entry that changes between identical runs).
"""
from __future__ import annotations

import math
import time
from dataclasses import dataclass, field, fields
from pathlib import Path
from typing import Any, Mapping, Sequence

import casadi as ca
import numpy as np

from toolbox.codegen import functions as F
from toolbox.codegen.cache import FunctionCache
from toolbox.core import checks, jsonio
from toolbox.core.broadcast import per_weight
from toolbox.errors import UsageError
from toolbox.model import fierro_lewis as FLS
from toolbox.model import loader as model_loader
from toolbox.model import plausibility
from toolbox.model import params as RP
from toolbox.model.controllers import CONTROLLERS, Controller, Signals, get_controller
from toolbox.model.plant import Plant
from toolbox.model.scenario_fast import FAST_KEYS, fast_overrides
from toolbox.model.scenario import Scenario, ScenarioError, load_scenario
from toolbox.sim import antiwindup as AW
from toolbox.sim.integrator import (CHUNK, DIVERGENCE_LIMIT, N_STREAM, STREAM_PARTS, Layout, StepPlan, call_buffered,
                                    layout, run_batch, run_function)
from toolbox.sim.memory import check_memory
from toolbox.sim.options import (BATCH_THREADS, DEFAULTS, ENGINES, MAX_THREADS, OPTION_NAMES, PARAMETER_DEFAULTS,
                                 SimOptions)
from toolbox.sim.result import SimulationResult, first_nonfinite_row, lyapunov_is_defined
from toolbox.sim.steps import STEP_CFLAGS, c_engine_available, loop_function, step_function, step_key, symbolic_step

__all__ = ["SimOptions", "SimulationSettings", "simulate", "simulate_batch", "step_function", "symbolic_step",
           "loop_function", "STEP_CFLAGS", "SIMULATE_OPTIONS", "ENGINES", "default_engine"]

#: keyword options of :func:`simulate` that ``--set`` may address (the CLI's list): every
#: :class:`~toolbox.sim.options.SimOptions` field but the scenario ``overrides``
SIMULATE_OPTIONS = tuple(name for name in OPTION_NAMES if name != "overrides")


@dataclass(frozen=True)
class SimulationSettings:
    """Everything that defines a run besides the scenario file (JSON-able via ``to_dict``)."""

    scenario: str
    controller: str
    controller_model: str
    plant: str
    plant_model: str
    robust: str | None
    epsilon: float | None
    gamma: tuple[float, ...]
    W0: tuple[float, ...]
    control_period: float | None
    dt: float
    n_steps: int
    t_final: float
    controller_params: Mapping[str, float]
    plant_params: Mapping[str, float]
    torque_limit: float | None
    lyapunov: tuple[str, ...]
    overrides: Mapping[str, Any] = field(default_factory=dict)
    record_every: int = 1
    step_function: str = ""
    step_key: str = ""
    n_instructions: int | None = None
    casadi: str = ca.__version__
    #: settings of a controller beyond gains/W0 (fierro-lewis: its [fierro_lewis] table), else empty
    controller_settings: Mapping[str, Any] = field(default_factory=dict)
    #: the learning-law remedies asked for (``freeze_when_saturated``, ``projection_bound``), else empty
    learning: Mapping[str, Any] = field(default_factory=dict)

    def to_dict(self) -> dict:
        # shallow (every field is immutable or converted below): dataclasses.asdict's recursive
        # deep copy was a third of the Python time per run of a batch
        d = {f.name: getattr(self, f.name) for f in fields(self)}
        if self.controller_settings:  # only for a controller that has them: other runs' settings are unchanged
            d["controller_settings"] = jsonio.to_jsonable(dict(self.controller_settings))
        else:
            d.pop("controller_settings")
        if self.learning:  # only with a remedy: the settings of every other run are unchanged
            d["learning"] = dict(self.learning)
        else:
            d.pop("learning")
        for k in ("gamma", "W0", "lyapunov"):
            d[k] = list(d[k])
        d["controller_params"] = dict(self.controller_params)
        d["plant_params"] = dict(self.plant_params)
        d["overrides"] = jsonio.to_jsonable(dict(self.overrides))
        return d


# --------------------------------------------------------------------------- engines

_step_key = step_key  # the name the tests and the bench use


def default_engine() -> str:
    """``'c'`` when a C compiler is available, else ``'casadi'`` (its virtual machine)."""
    return "c" if c_engine_available() else "casadi"


def _engine(problems: list[str], engine: str | None) -> str | None:
    """The engine to use (``SimOptions`` checked the name); ``'c'`` needs a compiler."""
    if engine is None:
        return default_engine()
    if engine not in ENGINES:  # already reported by SimOptions
        return None
    if engine == "c" and not c_engine_available():
        problems.append("engine 'c' needs a C compiler (gcc on PATH, NHBOT_NO_COMPILE unset); "
                        "use engine='casadi'")
        return None
    return engine


# --------------------------------------------------------------------------- binding options to a run


def _as_scenario(scenario) -> Scenario:
    if isinstance(scenario, Scenario):
        return scenario
    if isinstance(scenario, (str, Path)):
        return load_scenario(scenario)
    raise UsageError(f"scenario must be a Scenario, a scenario name or a TOML path, got {type(scenario).__name__}")


def _weights(problems, name, value, n, *, source="", option=False, model=""):
    """A per-weight vector of length ``n``: the one broadcasting rule (:mod:`toolbox.core.broadcast`;
    ``option``: a ``gamma`` / ``W0`` option given in code, one number or exactly ``n`` values)."""
    return per_weight(name, value, n, problems, source=source, option=option, model=model)


_LAW_PARAMETERS: dict[tuple[str, str, int], tuple[str, ...]] = {}


def controller_parameters(controller: Controller, model: str, cache=None) -> tuple[str, ...]:
    """The physical parameters of ``model`` that ``controller``'s law depends on (read from
    the symbolic law: ``casadi.depends_on`` of its outputs on each parameter).  E.g. the
    ``nn`` laws use only ``d, R, r`` (the network learns the mass terms): a nominal ``m``
    would be ignored.  Memoised per process."""
    key = (controller.name, model, id(cache))
    if key not in _LAW_PARAMETERS and controller.engine == "solver":  # NMPC predicts with the whole model
        _LAW_PARAMETERS[key] = F.model_info(model, cache).parameters
    if key not in _LAW_PARAMETERS:
        info = F.model_info(model, cache)
        p = ca.SX.sym("p", info.n_params)
        fl = controller.family == "fierro_lewis"  # the parameters it uses do not depend on n_h: n_h = 1
        n_w = (FLS.n_weights(1) if fl else info.n_weights) if controller.learns else 0
        sig = Signals(ca.SX.sym("q", info.nq), ca.SX.sym("nu", 2), ca.SX.sym("W", n_w), ca.SX.sym("ref", 7),
                      ca.SX.sym("gains", info.n_gains), ca.SX.sym("switches", len(F.SWITCH_NAMES)), p,
                      ca.SX.sym("settings", FLS.n_settings(1)) if fl else None)
        cmd = controller.law(model, sig, cache)
        out = ca.vertcat(cmd.u, cmd.Wdot, cmd.vc)
        _LAW_PARAMETERS[key] = tuple(n for j, n in enumerate(info.parameters) if ca.depends_on(out, p[j]))
    return _LAW_PARAMETERS[key]


def _params(problems, what, names, valid, base: Mapping[str, float], given: Mapping[str, float] | None, *,
            model: str, user: str = "", needed: Sequence[str] | None = None,
            fallback: Mapping[str, float] | None = None):
    """Values of the parameters ``names`` of ``model``: ``given`` (only ``valid`` names, the
    model's parameters, accepted), else the scenario's / the model's nominal (``base``, see
    :mod:`toolbox.model.params`), else :data:`~toolbox.sim.options.PARAMETER_DEFAULTS`.
    ``needed`` (None: all) are the names that must have a value, the ``valid`` ones: one that
    need not (the controller's law does not use it, so a value given for it is refused) and has
    none takes ``fallback``'s value (the plant's; it is recorded, never used)."""
    given = dict(given or {})
    bad = sorted(set(given) - set(valid))
    for n in bad:
        kind = f"is not used by {user}" if n in names else f"is not a parameter of model {model!r}"
        problems.append(f"{what}.{n} {kind} (valid: {', '.join(valid) or 'none'})")
    out = {}
    for n in names:
        if n in given and n not in bad:
            out[n] = float(given[n])  # checked by SimOptions (finite; > 0 unless signed)
        elif n in base:
            out[n] = float(base[n])
        elif n in PARAMETER_DEFAULTS:
            out[n] = float(PARAMETER_DEFAULTS[n])
        elif needed is not None and n not in needed and fallback is not None and n in fallback:
            out[n] = float(fallback[n])  # not used by the law: recorded as the plant's value
        else:  # a user model's parameter without a nominal value
            problems.append(f"{what}: no value for parameter {n} of model {model_loader.describe(model)} "
                            f"(give it in the model's nominal values, the scenario's [params], "
                            f"--set params.{n}=VALUE or {what}={{'{n}': VALUE}})")
    return out


@dataclass(frozen=True)
class _Options:
    """The validated options bound to a controller (shared by a batch)."""

    controller: Controller
    controller_model: str
    plant_model: str
    plant_kind: str
    robust: str
    epsilon: float
    lyapunov: tuple[str, ...]
    cinfo: F.ModelInfo
    pinfo: F.ModelInfo
    cache: Any = None
    sim: SimOptions = field(default_factory=SimOptions)


@dataclass(frozen=True)
class _Prepared:
    scenario: Scenario
    controller: Controller
    settings: SimulationSettings
    plan: StepPlan
    hold_every: int  # steps per control period (1 = every step / continuous)
    cache: Any = None
    options: _Options | None = None
    fierro_lewis: FLS.FierroLewisSettings | None = None  # the fierro-lewis controller's settings
    warnings: tuple[str, ...] = ()  # plausibility warnings of the run (scenario's and binding's)


def _options(controller, sim: SimOptions | None, *, cache=None, problems: list[str]) -> _Options | None:
    """Bind ``sim`` to ``controller``; problems go to ``problems`` (None if any)."""
    n0 = len(problems)
    if cache is not None and not isinstance(cache, FunctionCache):
        problems.append(f"cache must be a toolbox.codegen.cache.FunctionCache or None (the default cache; its "
                        f"directory is NHBOT_CACHE), got {type(cache).__name__} {checks.show(cache)}")
    ctrl = None
    try:
        ctrl = get_controller(controller)
    except (ValueError, TypeError):  # an unknown name, or an unhashable one
        from toolbox.model.controllers import CONTROLLERS

        problems.append(f"unknown controller {checks.show(controller)}; valid: {', '.join(CONTROLLERS)}")
    if sim is None or len(problems) > n0:
        return None
    plant_kind = "kinematic" if ctrl.output == "velocity" else sim.plant
    available = ctrl.lyapunov if plant_kind != "kinematic" else ()
    if sim.lyapunov is None:  # L by default; L_dot (~+35 % instructions per step) on request
        lyap = tuple(n for n in available if n == "L")
    elif sim.lyapunov is False:
        lyap = ()
    elif sim.lyapunov is True:
        lyap = available
    else:
        lyap = tuple(sim.lyapunov)
        bad = [n for n in lyap if n not in available]
        if bad:
            problems.append(f"lyapunov signals {bad} are not defined for controller {ctrl.name!r} "
                            f"(available: {list(available) or 'none'})")
            return None
    return _Options(ctrl, sim.controller_model, sim.plant_model, plant_kind, sim.robust, sim.epsilon, lyap,
                    F.model_info(sim.controller_model, cache), F.model_info(sim.plant_model, cache), cache, sim)


def _nominal_parameters(opts: _Options) -> tuple[str, ...]:
    """The controller model's parameters whose *nominal* value the step uses: those of its
    law (only those the plant model lacks, for an oracle, which sees the true ones), and,
    when a Lyapunov signal is recorded, those the plant model lacks (the Lyapunov function
    takes the true parameters, nominal where the plant has none)."""
    law = controller_parameters(opts.controller, opts.controller_model, opts.cache)
    missing = [n for n in opts.cinfo.parameters if n not in opts.pinfo.parameters]
    used = [n for n in law if n in missing] if opts.controller.true_model else list(law)
    if opts.lyapunov:
        used += missing
    return tuple(n for n in opts.cinfo.parameters if n in used)


def _bind(opts: _Options, scn: Scenario, *, overrides, problems: list[str]) -> _Prepared | None:
    """The run of ``opts`` on the scenario ``scn`` (overrides already applied); problems go
    to ``problems`` (None if any)."""
    n0 = len(problems)
    sim = opts.sim
    ctrl, cinfo, pinfo = opts.controller, opts.cinfo, opts.pinfo
    # a built-in scenario's own [params] (the paper's robot's) never reach a user model
    scn = RP.for_models(scn, (opts.controller_model, opts.plant_model), keep=tuple(overrides or ()))
    if ctrl.gain_design == "lqr":
        # designed gains replace the scenario's k1..k3, unless the user set them explicitly
        from toolbox.design.gains import lqr_kinematic_overrides

        mine = {k: v for k, v in lqr_kinematic_overrides(scn, model=opts.controller_model).items()
                if k not in (overrides or {})}
        scn = scn.with_overrides(mine) if mine else scn
    p = cinfo.n_weights
    g = scn.gains
    fls = None
    if ctrl.family == "fierro_lewis":  # its own weights (W, V) and tuning gains: the [fierro_lewis] table
        fls, gam, w0 = _fierro_lewis_weights(problems, scn, sim)
    else:
        model = f" {model_loader.describe(opts.controller_model)}"
        gam = _weights(problems, "gamma", g.Gamma if sim.gamma is None else sim.gamma, p,
                       source="" if sim.gamma is not None else " (scenario gains.Gamma)",
                       option=sim.gamma is not None, model=model)
        w0 = _weights(problems, "W0", g.W0 if sim.W0 is None else sim.W0, p,
                      source="" if sim.W0 is not None else " (scenario gains.W0)", option=sim.W0 is not None,
                      model=model)
    hold_every = 1
    period = sim.control_period
    what = "control_period"
    if period is None and ctrl.engine == "solver":  # NMPC runs at its own period: the [nmpc] table's
        from toolbox.model.nmpc_settings import NMPCSettings

        period = (scn.nmpc or NMPCSettings()).control_period
        what = "nmpc.control_period" if scn.nmpc is not None else "nmpc.control_period (default)"
    if period is not None:
        ratio = period / scn.dt
        if not period <= scn.t_final:
            problems.append(f"{what} = {period!r} must not exceed the run's length T = {scn.t_final!r}")
        else:
            hold_every = int(round(ratio))
            if hold_every < 1 or abs(ratio - hold_every) > 1e-9 * max(1.0, ratio):
                problems.append(f"{what} = {period!r} must be a multiple of dt = {scn.dt!r}")
    limit = scn.torque_limit if sim.torque_limit is None else sim.torque_limit
    learning = _learning_remedies(problems, ctrl, sim, limit, opts.lyapunov)
    # one rule for every model (toolbox.model.params): a built-in model takes the scenario's m, I, R,
    # r, d; a user model its nominal values < the scenario's [params] < --set params.NAME=
    problems += RP.unknown_key_problems(scn, {"controller": (opts.controller_model, cinfo.parameters),
                                              "plant": (opts.plant_model, pinfo.parameters)})
    problems += RP.payload_problems(scn, opts.plant_model, pinfo.parameters)
    missing = RP.missing_paper_problems(opts.controller_model, scn, "controller model")
    missing += [p for p in RP.missing_paper_problems(opts.plant_model, scn, "plant model") if p not in missing]
    problems += missing
    ppar = cpar = {}
    if not missing:
        # (a user model run beside a built-in one on a built-in scenario: still its own values)
        keep = tuple(overrides or ())
        ppar = _params(problems, "plant_params", pinfo.parameters, pinfo.parameters,
                       RP.model_values(opts.plant_model, scn, keep=keep), sim.plant_params,
                       model=opts.plant_model)
        # controller_params: only the parameters the controller's law uses (a value it would
        # ignore is refused); only those need a value
        cbase = RP.model_values(opts.controller_model, scn, keep=keep)
        lacking = [n for n in cinfo.parameters if n not in cbase and n not in PARAMETER_DEFAULTS]
        used = _nominal_parameters(opts) if sim.controller_params or lacking else cinfo.parameters
        cpar = _params(problems, "controller_params", cinfo.parameters,
                       used if sim.controller_params else cinfo.parameters, cbase, sim.controller_params,
                       model=opts.controller_model, needed=used, fallback=ppar,
                       user=f"controller {ctrl.name!r} on model {opts.controller_model!r}")
    problems += model_loader.parameter_problems("controller parameter", opts.controller_model, cpar)
    problems += [p for p in model_loader.parameter_problems("plant parameter", opts.plant_model, ppar)
                 if p not in problems]
    warnings = scn.warnings
    if ppar and "m" in ppar and "I" in ppar and ctrl.needs_dynamics and ctrl.engine != "solver" \
            and model_loader.is_builtin(opts.plant_model):
        # the step against the velocity loop's time constant, at the plant's m and I (toolbox.model.plausibility)
        bad, more = plausibility.velocity_step_findings(dt=scn.dt, K4=g.K4, m=ppar["m"], I=ppar["I"],
                                                        payload=scn.payload)
        problems += bad
        warnings = (*warnings, *more)
    if len(problems) > n0:
        return None
    noisy = scn.noise is not None and (scn.noise.std_pose > 0 or scn.noise.std_velocity > 0)
    plan = StepPlan.for_controller(ctrl, controller_model=opts.controller_model, plant=opts.plant_kind,
                                   plant_model=opts.plant_model, hold=period is not None, lyapunov=opts.lyapunov,
                                   noise=noisy, robust=opts.robust, n_hidden=fls.n_h if fls is not None else 0,
                                   antiwindup=bool(learning))
    settings = SimulationSettings(
        scenario=scn.name, controller=ctrl.name, controller_model=opts.controller_model, plant=opts.plant_kind,
        plant_model=opts.plant_model, robust=opts.robust if ctrl.robust else None,
        epsilon=opts.epsilon if ctrl.robust else None, gamma=gam if ctrl.learns else (),
        W0=w0 if ctrl.learns else (), control_period=period, dt=scn.dt, n_steps=scn.n_steps,
        t_final=scn.t_final, controller_params=cpar, plant_params=ppar, torque_limit=limit,
        lyapunov=opts.lyapunov, overrides=dict(overrides or {}), record_every=sim.record_every,
        step_function=plan.name, controller_settings=fls.to_table() if fls is not None else {},
        learning=learning)
    return _Prepared(scn, ctrl, settings, plan, hold_every, opts.cache, opts, fls, tuple(warnings))


def _learning_remedies(problems: list[str], ctrl: Controller, sim: SimOptions, limit,
                       lyapunov: tuple[str, ...] = ()) -> dict:
    """The remedies asked for (:mod:`toolbox.sim.antiwindup`) as ``{option: value}`` (empty: none);
    one that does not apply is a problem."""
    out: dict[str, Any] = {}
    if sim.freeze_when_saturated:
        out["freeze_when_saturated"] = True
    if sim.projection_bound is not None:
        out["projection_bound"] = sim.projection_bound
    if not out:
        return out
    if not (ctrl.learns and ctrl.family in AW.FAMILIES):
        valid = [n for n, c in CONTROLLERS.items() if c.learns and c.family in AW.FAMILIES]
        problems.extend(f"{name} applies to the learning laws {', '.join(valid)}, not to controller {ctrl.name!r}"
                        for name in out)
    if "freeze_when_saturated" in out and limit is None:
        problems.append("freeze_when_saturated needs a torque limit (the torque_limit option or the scenario's "
                        "torque_limit): without one no torque saturates and learning is never frozen")
    if "L_dot" in lyapunov:  # the generated L_dot is the derivative along the derived (unmodified) law
        problems.append(f"lyapunov L_dot is the derivative of L along the derived learning law, not along the law "
                        f"modified by {', '.join(out)}: record L only (lyapunov = ['L']); the modified law's "
                        "L_dot is the subject of the verify section 'learning-law remedies'")
    return out


def _fierro_lewis_weights(problems: list[str], scn: Scenario, sim: SimOptions):
    """``(settings, gamma, W0)`` of the fierro-lewis controller: the scenario's [fierro_lewis]
    table (absent: its defaults); W0 from the table (W(0) = W0, V(0) seeded), or the ``W0``
    option (9 n_h entries, or equal entries broadcast); ``gamma`` does not apply (its tuning
    gains are F and G) and is recorded empty."""
    fls = scn.fierro_lewis if scn.fierro_lewis is not None else FLS.FierroLewisSettings()
    if sim.gamma is not None:
        problems.append("gamma does not apply to controller 'fierro-lewis' (its tuning gains are "
                        "fierro_lewis.F and fierro_lewis.G: --set fierro_lewis.F=VALUE)")
    if sim.W0 is not None:
        w0 = _weights(problems, "W0", sim.W0, fls.n_weights, option=True)
        if w0 is None:
            problems[-1] = (f"W0 has {len(sim.W0)} entries but controller 'fierro-lewis' with n_h = {fls.n_h} has "
                            f"{fls.n_weights} weights (W: 2 n_h, then V: 7 n_h): give one number (the same for "
                            f"every weight) or exactly {fls.n_weights} values")
    else:
        w0 = tuple(float(w) for w in fls.initial_weights())
    return fls, (), w0


def _with_overrides(problems: list[str], scn: Scenario | None, overrides) -> Scenario | None:
    if scn is None or not overrides:
        return scn
    if all(k in FAST_KEYS for k in overrides):  # scalar keys: set into a copy, each value checked
        fast = fast_overrides(scn, overrides)
        if fast is not None:
            return fast
    try:  # anything else, or a value that breaks its rule: the full route names the problem
        return scn.with_overrides(dict(overrides))
    except ScenarioError as exc:
        problems.extend(exc.problems)
        return None


def _load(problems: list[str], scenario) -> Scenario | None:
    try:
        return _as_scenario(scenario)
    except UsageError as exc:
        problems.extend(exc.problems)
        return None


def _given_overrides(sim: SimOptions | None, options, kwargs: Mapping) -> Mapping | None:
    """The scenario overrides, also when the options are invalid (so that their problems are
    reported with the others)."""
    if sim is not None:
        return sim.overrides
    over = kwargs.get("overrides", getattr(options, "overrides", None))
    return over if isinstance(over, Mapping) and checks.nesting_depth(over) <= checks.MAX_NESTING else None


def _prepare_options(scenario, controller, sim: SimOptions | None, cache, problems: list[str],
                     overrides: Mapping | None = None) -> _Prepared | None:
    scn = _with_overrides(problems, _load(problems, scenario), overrides)
    opts = _options(controller, sim, cache=cache, problems=problems)
    if problems or scn is None or opts is None:
        return None
    return _bind(opts, scn, overrides=sim.overrides, problems=problems)


def _prepare(scenario, controller, *, cache=None, options: SimOptions | None = None, **kwargs) -> _Prepared:
    """One run, every argument checked (:class:`UsageError` listing every problem);
    ``kwargs`` are :class:`~toolbox.sim.options.SimOptions` fields."""
    problems: list[str] = []
    sim = SimOptions.collect(problems, options, **kwargs)
    prep = _prepare_options(scenario, controller, sim, cache, problems, _given_overrides(sim, options, kwargs))
    if problems:
        raise UsageError(list(dict.fromkeys(problems)))
    return prep


def _defaults() -> dict:
    """The defaults of the options :func:`_prepare` takes besides ``overrides``, ``engine``
    (for the tests and the bench)."""
    return {k: v for k, v in DEFAULTS.items() if k not in ("overrides", "engine")}


# --------------------------------------------------------------------------- numeric inputs

_U = Layout._ranges(STREAM_PARTS)  # the stream's part of every layout


def _u(name: str) -> slice:
    a, b = _U[name]
    return slice(a, b)


def _stream(scn: Scenario, hold_every: int) -> np.ndarray:
    """The per-step input ``U`` as a (N+1, N_STREAM) C-ordered array (column-major ``u`` per step),
    filled through the stream's part names (:data:`~toolbox.sim.integrator.STREAM_PARTS`).

    Row ``k`` is step ``k``; the extra row ``N`` only produces the outputs at
    ``t_N`` (its integration is discarded), so its references are all ``ref(t_N)``."""
    return _stream_and_reference(scn, hold_every)[0]


def _stream_and_reference(scn: Scenario, hold_every: int) -> tuple[np.ndarray, np.ndarray]:
    """``U`` (:func:`_stream`) and the reference at the grid times ``t_k``, a C-contiguous
    (N+1, 7) array of its own (the results' ``reference``: contiguous rows make the metrics'
    pass over it 4x fewer cache lines than a view into ``U``).  The reference is sampled in one
    call at every time of the stream (grid times first, then the half steps, then the step ends)."""
    N, dt = scn.n_steps, scn.dt
    k = np.arange(N + 1)
    t = k * dt
    times = np.empty((3, N + 1))
    times[0] = t
    times[1] = t + dt / 2
    times[2] = t + dt
    times[1:, N] = t[N]
    raw = np.asarray(scn.reference.sample(times.reshape(-1)), dtype=float)
    if raw.base is not None or not raw.flags.c_contiguous:  # not an array of its own: a copy the results can keep
        raw = np.array(raw, dtype=float, order="C")
    refs = raw.reshape(3, N + 1, -1)
    del times
    U = np.zeros((N + 1, N_STREAM))
    for j, name in enumerate(("ref0", "refh", "ref1")):
        U[:, _u(name)] = refs[j]
    raw.setflags(write=False)  # the results keep a view of it: read-only down to the base, so that
    refs.setflags(write=False)  # toolbox.sim.result._frozen does not copy it per result
    ref0 = refs[0]
    del refs, raw
    if scn.payload is not None:
        U[:, _u("s_payload")] = (k >= scn.step_index(scn.payload.time))[:, None]
    if scn.friction is not None and scn.friction.step is not None:
        U[:, _u("s_friction")] = (k >= scn.step_index(scn.friction.step.time))[:, None]
    if scn.noise is not None and (scn.noise.std_pose > 0 or scn.noise.std_velocity > 0):
        rng = np.random.default_rng(scn.noise.seed)
        std = np.array([scn.noise.std_pose] * 3 + [scn.noise.std_velocity] * 2)
        U[:, _u("noise")] = rng.standard_normal((N + 1, 5)) * std
    U[:, _u("sample")] = ((k % hold_every) == 0)[:, None]
    return U, ref0


def _constants(prep: _Prepared, lay) -> tuple[np.ndarray, np.ndarray]:
    """``(x0, c)`` for one run, each part placed by its name in the layout."""
    scn, st = prep.scenario, prep.settings
    cinfo, pinfo = prep.options.cinfo, prep.options.pinfo
    g = scn.gains
    p_before = np.array([st.plant_params[n] for n in pinfo.parameters])
    p_after = p_before.copy()
    if scn.payload is not None:
        for name, value in (("m", scn.payload.m), ("I", scn.payload.I)):
            if name in pinfo.parameters:
                p_after[pinfo.parameters.index(name)] = value
    fr = scn.friction
    # the gamma part of the gains layout is the model's (fierro-lewis has none: zeros)
    gamma = st.gamma if prep.controller.learns and prep.fierro_lewis is None else (0.0,) * cinfo.n_weights
    parts_c = {
        "gains": [g.k1, g.k2, g.k3, *g.K4, *g.kd, *gamma],
        "switches": prep.controller.switches(st.robust or "none", st.epsilon or 1.0),
        "params_nominal": [st.controller_params[n] for n in cinfo.parameters],
        "params_before": p_before,
        "params_after": p_after,
        "friction": [fr.f1, fr.f2, fr.step.value if fr.step is not None else 0.0] if fr is not None else [0, 0, 0],
        "torque_limit": [math.inf if st.torque_limit is None else st.torque_limit],
        "dt": [scn.dt],
    }
    if prep.fierro_lewis is not None:
        parts_c["settings"] = prep.fierro_lewis.settings_vector()
    if prep.plan.antiwindup:  # the projection's centre: the run's initial weights
        lrn = st.learning
        parts_c["antiwindup"] = AW.constants(bool(lrn.get("freeze_when_saturated")), lrn.get("projection_bound"),
                                             st.W0)
    c = _pack(lay, "c", parts_c)
    plant = Plant(st.plant, st.plant_model)
    init = scn.initial
    xp0 = plant.initial_state(pinfo, np.array([init.x, init.y, init.theta]), np.array([init.v, init.omega]),
                              p_before, prep.cache)
    parts_x = {"plant": xp0, "W": np.array(st.W0, dtype=float)}  # a hold starts from zeros
    x0 = _pack(lay, "x", parts_x)
    return x0, c


def _pack(lay: Layout, which: str, parts: Mapping[str, Any]) -> np.ndarray:
    """The vector ``which`` of the layout with each named part set (the others 0); a part
    of the wrong size is a layout bug (RuntimeError)."""
    out = np.zeros(lay.size(which))
    for name, value in parts.items():
        value = np.asarray(value, dtype=float).reshape(-1)
        sl = lay.sl(which, name)
        if value.size != sl.stop - sl.start:  # pragma: no cover - layout invariant
            raise RuntimeError(f"layout mismatch: {which}.{name} has {value.size} entries, "
                               f"the layout {sl.stop - sl.start}")
        out[sl] = value
    return out


def _read_only_view(a: np.ndarray) -> np.ndarray:
    """A view of ``a`` after making ``a`` read-only: a view of a read-only base cannot be
    made writeable again (``a`` itself could, by whoever holds it: nobody does)."""
    a.setflags(write=False)
    return a.view()


# --------------------------------------------------------------------------- divergence

_STATE = ("q", "nu", "W")


def _all_columns_finite(Y: np.ndarray, lay, skip: tuple[str, ...]) -> bool:
    """True when every checked column of ``Y`` (all but ``skip``; ``tau`` included) holds only
    finite values: their sums are finite.  A non-finite entry makes the sum of its block
    non-finite, so True is exact; a sum that overflows finite values is False, and the caller
    then applies the exact row-by-row rule.  One pass over ``Y`` instead of an ``isfinite``
    array per signal (2 ms per 20 s run)."""
    spans = sorted(lay.y[name] for name in lay.y if name != "size" and (name not in skip or name == "tau"))
    merged: list[list[int]] = []
    for a, b in spans:  # contiguous column ranges: one whole-block sum each
        if merged and merged[-1][1] == a:
            merged[-1][1] = b
        else:
            merged.append([a, b])
    with np.errstate(over="ignore", invalid="ignore"):
        return all(bool(np.isfinite(Y[:, a:b].sum())) for a, b in merged)


def _mark_divergence(lay, Y: np.ndarray, lyapunov: bool = True, *, all_finite: bool | None = None
                     ) -> tuple[int | None, str]:
    """The row of ``Y`` (N+1, ny) at which the run diverged, by the rule of
    :mod:`toolbox.sim.result` (:func:`~toolbox.sim.result.first_nonfinite_row`: the first
    non-finite recorded value; the step turns a state beyond
    :data:`~toolbox.sim.integrator.DIVERGENCE_LIMIT` into NaN, and the initial row is checked
    against the limit here), and the message; ``(None, "ok")`` if it did not.  From that row
    on ``Y`` is set to NaN in place, with the torque of the step into it.  ``all_finite``: the
    engine's own finding that every entry of ``Y`` is finite (True: no pass over ``Y`` here; the
    rule's columns are among them), or None (not known: one pass)."""
    n1 = Y.shape[0]
    skip = ("size", "tau") if lyapunov else ("size", "tau", "L", "L_dot")
    samples = {name: Y[:, lay.sl("y", name)] for name in lay.y if name not in skip}
    tau = Y[:, lay.sl("y", "tau")]
    state0 = np.concatenate([samples[name][0] for name in _STATE])
    state_bad = not (np.all(np.isfinite(state0)) and np.all(np.abs(state0) <= DIVERGENCE_LIMIT))
    if not state_bad and (all_finite or _all_columns_finite(Y, lay, skip)):
        return None, "ok"  # the usual case, decided by one pass over Y (the exact rule below otherwise)
    if state_bad:
        k = 0
    else:
        k = first_nonfinite_row(n1, list(samples.values()), [tau])
        if k is None:
            return None, "ok"
        state_bad = not all(np.all(np.isfinite(samples[name][k])) for name in _STATE)
    if state_bad:
        what = "state diverged (non-finite or |entry| > 1e6)"
    else:
        bad = [name for name, a in samples.items() if not np.all(np.isfinite(a[k]))]
        if not np.all(np.isfinite(tau[k - 1])):
            bad.append("tau")
        what = f"diverged: non-finite {', '.join(bad)} (the state is finite)"
    Y[k:] = np.nan
    if k > 0:  # the torque of the step into the divergence is not meaningful either
        tau[k - 1] = np.nan
    return k, what


def _result(prep: _Prepared, lay, Y: np.ndarray, reference: np.ndarray, meta: dict, timing: dict,
            diverged: tuple[int | None, str], t: np.ndarray, t_row: np.ndarray) -> SimulationResult:
    """The result of one run from its output rows ``Y`` (the kept samples, already marked by
    :func:`_mark_divergence`): the result's arrays are views of ``Y``.  ``t``: the kept
    sample times; ``t_row``: the full grid (the divergence row is a full-grid index)."""
    scn, st = prep.scenario, prep.settings
    col = lambda name: Y[:, lay.sl("y", name)]  # noqa: E731
    k, what = diverged
    diverged_at = None
    success, message = True, "ok"
    if k is not None:
        diverged_at = float(t_row[k])
        success = False
        message = f"{what} at t = {diverged_at:.6g} s (step {k})"
    extras = {}
    # L is undefined with a Gamma entry <= 0 (its weight term is 1/2 W~' Gamma^-1 W~): the
    # step still computes it (one compiled plan per batch), but it is not handed out
    lyap = st.lyapunov if lyapunov_is_defined(st.gamma) else ()
    for name in (*lyap, "constraint_drift"):
        if name in lay.y:
            extras[name] = col(name)[:, 0]
    if lay.nq > 3:
        extras["wheel_angles"] = col("q")[:, 3:]
    settings = st.to_dict()
    if lyap != st.lyapunov:
        settings["lyapunov"] = []
        settings["lyapunov_note"] = (f"{', '.join(st.lyapunov)} not recorded: the Lyapunov function is undefined "
                                     "with a learning gain Gamma <= 0 (weight term 1/2 W~' Gamma^-1 W~)")
    g = scn.gains
    settings["gains"] = {"k1": g.k1, "k2": g.k2, "k3": g.k3, "K4": list(g.K4), "kd": list(g.kd)}
    settings["step_key"] = meta.get("key", "")
    settings["n_instructions"] = meta.get("n_instructions")
    settings["engine"] = meta.get("engine", "casadi")
    settings["timing"] = timing
    if prep.warnings:  # plausibility warnings of the run (toolbox.model.plausibility); absent when none
        settings["warnings"] = list(prep.warnings)
    return SimulationResult(
        scenario=scn.name, controller=prep.controller.name, t=t, q=col("q")[:, :3], nu=col("nu"),
        W=col("W"), tau=col("tau")[: t.size - 1], reference=reference, vc=col("vc"), extras=extras,
        events=scn.events, settings=settings, success=success, message=message, diverged_at=diverged_at)


# --------------------------------------------------------------------------- public API


def simulate(*, scenario, controller: str, plant_model: str = DEFAULTS["plant_model"],
             controller_model: str = DEFAULTS["controller_model"], robust: str = DEFAULTS["robust"],
             epsilon: float = DEFAULTS["epsilon"], gamma: Sequence[float] | None = DEFAULTS["gamma"],
             W0: Sequence[float] | None = DEFAULTS["W0"], control_period: float | None = DEFAULTS["control_period"],
             plant: str = DEFAULTS["plant"], overrides: Mapping[str, Any] | None = None,
             plant_params: Mapping[str, float] | None = DEFAULTS["plant_params"],
             controller_params: Mapping[str, float] | None = DEFAULTS["controller_params"],
             lyapunov: bool | Sequence[str] | None = DEFAULTS["lyapunov"],
             torque_limit: float | None = DEFAULTS["torque_limit"], engine: str | None = DEFAULTS["engine"],
             record_every: int = DEFAULTS["record_every"], memory_limit: int | None = DEFAULTS["memory_limit"],
             freeze_when_saturated: bool = DEFAULTS["freeze_when_saturated"],
             projection_bound: float | None = DEFAULTS["projection_bound"], options: SimOptions | None = None, cache: FunctionCache | None = None,
             **unknown: Any) -> SimulationResult:
    """Simulate ``scenario`` (a :class:`Scenario`, a name or a TOML path) under ``controller``.

    The options are the fields of :class:`~toolbox.sim.options.SimOptions` (the defaults
    shown come from there), given as keywords, or as ``options=`` (then only the keywords
    given with a value other than their default replace its fields); an unknown keyword is
    a :class:`~toolbox.errors.UsageError` naming the valid ones: ``plant_model`` / ``controller_model`` (``'paper'``, ``'com'``,
    ``'paper-wheels'``, or any model reference of :mod:`toolbox.model.loader`: a RobotModel,
    ``'module:function'``, ``'path/to/robot.py:function'``), ``plant`` (``'reduced'`` | ``'full'``; ignored for
    ``ideal-kinematic``, whose robot is kinematic; ``'mujoco'``: contact physics in MuJoCo, the
    step-wise controller closed around it, :mod:`toolbox.sim.mujoco_plant`, settings in the
    scenario's ``[contact]`` table; ``engine`` and ``memory_limit`` do not apply), ``robust``, ``epsilon``
    (the robust term of the ``nn`` laws), ``gamma``, ``W0`` (default: the scenario's, whose vector of one
    repeated value is broadcast to the controller model's weight count; given here: one
    number for every weight, or exactly one value per weight), ``control_period``
    (``None``: continuous control, evaluated at every RK4 stage; else a zero-order hold
    with that period, a multiple of dt), ``overrides`` (scenario overrides,
    ``{"gains.k1": 2.0, "dt": 0.002}``), ``plant_params`` / ``controller_params`` (true /
    nominal physical parameters that differ from the scenario's, e.g. ``{"d": 0.1}``, or
    ``I_w`` of ``paper-wheels``; a nominal parameter the controller's law does not use is
    an error naming those it uses), ``lyapunov`` (which of ``L``, ``L_dot`` to record;
    default ``L`` where defined), ``torque_limit`` (overrides the scenario's),
    ``engine`` (``'c'``: the generated step in a C loop, ``'casadi'``: compiled blocks
    chained by CasADi; default :func:`default_engine`; both give the same trajectory),
    ``record_every`` (keep every k-th sample, and the last one), ``memory_limit``
    (bytes; default half the physical memory), ``freeze_when_saturated`` / ``projection_bound`` (the
    learning-law remedies of :mod:`toolbox.sim.antiwindup`: no learning while a wheel torque is
    saturated; ``|W - W(0)| <= projection_bound`` by the projection operator; ``nn`` laws only).

    Bad arguments raise :class:`~toolbox.errors.UsageError` listing every problem (also a
    run that would need more memory than the limit: the message says how to proceed);
    a diverging run returns a result with ``success = False``.
    """
    given = dict(plant_model=plant_model, controller_model=controller_model, robust=robust, epsilon=epsilon,
                 gamma=gamma, W0=W0, control_period=control_period, plant=plant, overrides=overrides,
                 plant_params=plant_params, controller_params=controller_params, lyapunov=lyapunov,
                 torque_limit=torque_limit, engine=engine, record_every=record_every, memory_limit=memory_limit,
                 freeze_when_saturated=freeze_when_saturated, projection_bound=projection_bound)
    if options is not None:  # keywords left at their default keep the options' values
        given = {k: v for k, v in given.items() if not _is_default(k, v)}
    kwargs = {**given, **unknown}
    problems: list[str] = []
    sim = SimOptions.collect(problems, options, **kwargs)
    if sim is not None and sim.plant == "mujoco" and not problems:  # contact physics (toolbox.sim.mujoco_plant)
        return _simulate_mujoco(scenario, controller, sim, cache)
    eng = _engine(problems, sim.engine) if sim is not None else None
    prep = _prepare_options(scenario, controller, sim, cache, problems, _given_overrides(sim, options, kwargs))
    if problems:
        _raise(problems)
    if prep.controller.engine == "solver":  # NMPC: the solver at its control period (toolbox.sim.nmpc)
        from toolbox.sim.nmpc import run_nmpc

        return run_nmpc(prep, cache)
    return _run([prep], cache, engine=eng)[0]


def _simulate_mujoco(scenario, controller, sim: SimOptions, cache, overrides=None) -> SimulationResult:
    """``plant='mujoco'``: the step-wise controller around MuJoCo (imported only here)."""
    from toolbox.sim.mujoco_plant import simulate_mujoco

    kw = {k: v for k, v in sim.to_dict().items() if v is not None and k not in ("engine", "memory_limit", "plant")}
    kw["plant_model"], kw["controller_model"] = sim.plant_model, sim.controller_model
    # the learning-law remedies (toolbox.sim.antiwindup) live in the simulator's compiled step; around
    # MuJoCo the step-wise controller's loop has its own guard: learning frozen while saturated
    if kw.pop("freeze_when_saturated", False):
        kw["anti_windup"] = True
    if kw.pop("projection_bound", None) is not None:
        raise UsageError("projection_bound does not apply to the mujoco plant (the projection is compiled into the "
                         "simulator's step); toolbox.sim.mujoco_plant.simulate_mujoco(..., weight_bound=) projects W "
                         "onto |W| <= weight_bound between control steps")
    if overrides is not None:
        kw["overrides"] = overrides
    if sim.lyapunov is None:
        kw.pop("lyapunov", None)
    return simulate_mujoco(scenario=scenario, controller=controller, cache=cache, **kw)


def _is_default(name: str, value: Any) -> bool:
    default = None if name == "overrides" else DEFAULTS[name]
    return value is default or (type(value) is type(default) and isinstance(value, (str, int, float))
                                and value == default)


def simulate_batch(*, scenario, controller: str, variations: Sequence[Mapping[str, Any]],
                   threads: int = BATCH_THREADS, options: SimOptions | None = None,
                   cache: FunctionCache | None = None, **kwargs: Any) -> list[SimulationResult]:
    """Run ``len(variations)`` variations of ``scenario`` in one call (``threads`` in parallel).

    Each variation is a mapping of scenario overrides (e.g. ``{"initial.x": 1.5}``,
    ``{"params.m": 12.0}``) applied on top of the ``overrides`` option; the other
    options (keywords or ``options=``, as for :func:`simulate`) apply to every run.
    The runs share the time grid, the reference, the event times and the noise
    sequence (one input stream); a variation that changes them is rejected.
    The options are checked and the scenario is loaded once; each variation costs a
    scenario copy with its overrides (~0.3 ms) and its constants."""
    problems: list[str] = []
    sim = SimOptions.collect(problems, options, **kwargs)
    if sim is not None and sim.plant == "mujoco" and not problems and isinstance(variations, Sequence) \
            and not isinstance(variations, (str, bytes)) and variations and all(isinstance(v, Mapping) for v in variations):
        base_over = dict(sim.overrides)  # MuJoCo: one run after the other
        return [_simulate_mujoco(scenario, controller, sim, cache, {**base_over, **dict(v)}) for v in variations]
    eng = _engine(problems, sim.engine) if sim is not None else None
    if not isinstance(variations, Sequence) or isinstance(variations, (str, bytes)) or not variations:
        problems.append("variations must be a non-empty list of override mappings "
                        "(an empty dict is the scenario as is)")
        variations = []
    threads = checks.integer("threads", threads, problems, minimum=1, maximum=MAX_THREADS) or 1
    opts = _options(controller, sim, cache=cache, problems=problems)
    base = _load(problems, scenario)
    base_over = dict(_given_overrides(sim, options, kwargs) or {})
    preps = []
    for i, var in enumerate(variations):
        if not isinstance(var, Mapping):
            problems.append(f"variation {i}: must be a mapping of scenario overrides, got {checks.show(var)}")
            continue
        mine: list[str] = []
        over = {**base_over, **dict(var)}
        scn = _with_overrides(mine, base, over)
        if opts is not None and scn is not None:
            preps.append(_bind(opts, scn, overrides=over, problems=mine))
        problems.extend(f"variation {i}: {p}" for p in mine)
    if problems:
        _raise(problems)
    sig0 = _stream_signature(preps[0])
    for i, prep in enumerate(preps[1:], 1):
        if _stream_signature(prep) != sig0 or prep.plan != preps[0].plan:
            problems.append(f"variation {i} changes what the runs share (time grid, reference, event times, "
                            "noise, or the controller/plant/models)")
    if problems:
        _raise(problems)
    if preps[0].controller.engine == "solver":  # NMPC: one run after the other (toolbox.sim.nmpc)
        from toolbox.sim.nmpc import run_nmpc

        return [run_nmpc(prep, cache) for prep in preps]
    return _run(preps, cache, threads=threads, engine=eng)


def _raise(problems: list[str]):
    # one message for repeated problems (e.g. a bad option seen by every variation)
    raise UsageError(list(dict.fromkeys(problems)))


def _stream_signature(prep: _Prepared):
    s = prep.scenario
    return (s.n_steps, s.dt, jsonio.dumps(s.reference.to_spec(), indent=None, sort_keys=True),
            None if s.payload is None else s.payload.time,
            None if s.friction is None or s.friction.step is None else s.friction.step.time,
            s.noise, prep.hold_every)


# --------------------------------------------------------------------------- the run


def _kept_rows(n_total: int, every: int) -> np.ndarray | None:
    """The rows a result keeps: every ``every``-th and the last (None: all of them)."""
    if every == 1:
        return None
    idx = np.arange(0, n_total, every)
    if idx[-1] != n_total - 1:
        idx = np.append(idx, n_total - 1)
    return idx


def _run(preps: list[_Prepared], cache, threads: int = BATCH_THREADS, engine: str = "casadi"
         ) -> list[SimulationResult]:
    """Run the prepared runs (which share one stream and plan): estimate the memory, build or
    load the engine, make the inputs, run, mark divergences, build the results.  With
    ``record_every > 1`` the runs go through the engine ``threads`` at a time and only their
    kept rows are copied out (see :mod:`toolbox.sim.memory`)."""
    first = preps[0]
    scn, sim = first.scenario, first.options.sim
    lay = layout(first.plan, first.options.cinfo, first.options.pinfo)
    n_total = scn.n_steps + 1  # the extra step gives the outputs at t_N
    n = len(preps)
    limit, source = sim.memory_limit_bytes()
    check_memory(n_steps=scn.n_steps, dt=scn.dt, T=scn.T, nu=lay.size("u"), ny=lay.size("y"), runs=n,
                 threads=threads, engine=engine, record_every=sim.record_every, limit=limit, limit_source=source)
    t0 = time.perf_counter()
    if engine == "c":
        lib, meta = loop_function(first.plan, first.controller, cache)
        chunk = None
    else:
        chunk, meta = step_function(first.plan, first.controller, cache)
        lib = None
    t_step = time.perf_counter() - t0
    t0 = time.perf_counter()
    U, ref0 = _stream_and_reference(scn, first.hold_every)
    consts = [_constants(p, lay) for p in preps]
    X0 = np.stack([x for x, _ in consts])
    C = np.stack([c for _, c in consts])
    U_pad = None
    if engine != "c":
        n_chunks = -(-n_total // CHUNK)
        # padding steps (repeating the last row) only fill the last chunk; their outputs are dropped
        U_pad = np.concatenate([U, np.repeat(U[-1:], n_chunks * CHUNK - n_total, axis=0)])
    t_inputs = time.perf_counter() - t0
    kept = _kept_rows(n_total, sim.record_every)
    t_row = _read_only_view(scn.time_grid())  # the runs share the time grid (checked by simulate_batch)
    t_kept = t_row if kept is None else _read_only_view(t_row[kept])
    ref = _read_only_view(ref0) if kept is None else _read_only_view(np.ascontiguousarray(ref0[kept]))
    del ref0
    group = n if kept is None else max(1, min(threads, n))
    rows, marks, t_fn, t_run = [], [], 0.0, 0.0
    for g0 in range(0, n, group):
        Ys, finite, tf, tr = _engine_rows(engine, lib, chunk, X0[g0:g0 + group], C[g0:g0 + group], U, U_pad,
                                          threads, n_total)
        t_fn, t_run = t_fn + tf, t_run + tr
        marks += [_mark_divergence(lay, Y_, lyapunov_is_defined(p.settings.gamma), all_finite=f)
                  for Y_, p, f in zip(Ys, preps[g0:g0 + group], finite)]
        if kept is None:
            # the results' arrays are views of the engine's output array: made read-only, not copied
            out = Ys[0]
            while out.base is not None:
                out = out.base
            out.setflags(write=False)
            for Y_ in Ys:  # views made before keep their own flag
                Y_.setflags(write=False)
            rows += Ys
        else:
            for Y_ in Ys:
                rows.append(_read_only_view(Y_[kept]))  # a copy of the kept rows; the full output is freed
            del Ys
    timing = {"step_function_s": round(t_step, 6), "inputs_s": round(t_inputs, 6),
              "run_function_s": round(t_fn, 6), "run_s": round(t_run, 6), "runs_in_call": n,
              "steps_per_run": n_total, "threads": min(threads, n), "engine": engine}
    stats = meta.get("stats", {})
    # every result gets its own timing dict (a user may edit one result's settings)
    return [_result(p, lay, Y_, ref, meta, {**timing, "cache": dict(stats)}, mark, t_kept, t_row)
            for p, Y_, mark in zip(preps, rows, marks)]


def _engine_rows(engine, lib, chunk, X0, C, U, U_pad, threads, n_total):
    """The engine's output rows ``(N+1, ny)`` of each run of ``X0``/``C``, per run whether the
    engine found every entry finite (the C engine tests each row as it writes it; None: not known,
    the CasADi engine), and the seconds spent building the CasADi run function and running."""
    n = X0.shape[0]
    t_fn = 0.0
    if engine == "c":
        t0 = time.perf_counter()
        # the rows after a divergence are NaN (see _mark_divergence)
        Yr, _, first_bad = lib.run(X0, C, U, threads, first_bad=True)
        return list(Yr), [bool(b < 0) for b in first_bad], t_fn, time.perf_counter() - t0
    n_chunks = U_pad.shape[0] // CHUNK
    t0 = time.perf_counter()
    if n == 1:
        fn = run_function(chunk, n_chunks)
        t_fn = time.perf_counter() - t0
        t0 = time.perf_counter()
        (Y,) = call_buffered(fn, [X0[0], C[0], U_pad])
        return [Y[:n_total]], [None], t_fn, time.perf_counter() - t0
    th = min(threads, n)
    n_pad = -(-n // th) * th
    X0p = np.concatenate([X0, np.repeat(X0[-1:], n_pad - n, axis=0)])
    Cp = np.concatenate([C, np.repeat(C[-1:], n_pad - n, axis=0)])
    t_fn = time.perf_counter() - t0
    t0 = time.perf_counter()
    Yb = run_batch(chunk, X0p, Cp, U_pad, th)
    t_run = time.perf_counter() - t0
    # (block, run, step, out) -> (run, block * step, out): one copy, then views per run
    Yr = np.ascontiguousarray(Yb.transpose(1, 0, 2, 3)).reshape(n_pad, -1, Yb.shape[-1])
    del Yb
    return [Yr[i, :n_total] for i in range(n)], [None] * n, t_fn, t_run
