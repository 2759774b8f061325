"""Closed-loop simulation: ``simulate(*, scenario, controller, ...) -> SimulationResult``.

The whole run -- plant, controller, reference samples, friction (39), payload
event, measurement noise, torque saturation, Lyapunov function -- is one call of
a CasADi function (:mod:`toolbox.integrator`): fixed-step RK4 with the step
``dt`` of the scenario, ``N`` steps on the grid ``t_k = k dt``.

Inputs prepared here with numpy (all seeded, all on the step grid):

* reference samples at ``t_k``, ``t_k + dt/2``, ``t_k + dt`` (``reference.sample``);
* the true physical parameters of each step (the payload drop at a step boundary);
* the friction levels ``[f1 + f(t), f2 + f(t)]`` (the friction step at a step boundary);
* Gaussian noise ``[x, y, theta, v, omega]`` added to the state the controller sees
  (one sample per step; with a hold, the sample of the control instant);
* the torque limit (``inf`` without one): each wheel torque is clipped to it.

Divergence (a non-finite state, or an entry beyond 1e6) is *reported*, not
raised: ``success = False``, ``message`` and ``diverged_at`` give the time; the
samples from there on are NaN.

``simulate_batch`` runs several variations of one scenario (initial states,
parameters, gains, ...: anything but the time grid, the reference, the event
times and the noise, which the runs share) together: one CasADi call per block of
1000 steps evaluates the block for every run, in two threads
(:func:`toolbox.integrator.run_batch`).

Settings: :class:`SimulationSettings` (frozen, JSON-able through ``to_dict``) is
recorded in ``result.settings``, plus ``timing`` (wall-clock seconds of the
build and of the run -- the only entry that changes between identical runs).
"""
from __future__ import annotations

import json
import math
import os
import time
from dataclasses import asdict, dataclass, field
from pathlib import Path
from typing import Any, Mapping, Sequence

import casadi as ca
import numpy as np

from . import functions as F
from .codegen.cache import CFLAGS, FunctionCache, content_hash, default_cache_dir
from .controllers import Controller, get_controller
from .errors import UsageError
from .integrator import (CHUNK, N_STREAM, StepPlan, build_chunk, build_step, call_buffered, layout, run_batch,
                         run_function)
from .plant import PLANT_KINDS, Plant
from .result import SimulationResult
from .scenario import Scenario, ScenarioError, load_scenario

__all__ = ["SimulationSettings", "simulate", "simulate_batch", "step_function", "STEP_CFLAGS",
           "SIMULATE_OPTIONS"]

REPO = Path(__file__).resolve().parents[1]
_STEP_SOURCES = ("toolbox/controllers.py", "toolbox/plant.py", "toolbox/integrator.py")

#: Compile flags of the compiled block.  Measured on the nn step (paper model, ~900
#: instructions, plain C loop): -O1 437 ns/step, -O2 413, -O3 412, -O2 -fno-math-errno
#: 421; compile 0.3-0.5 s each.  -O2: the run-time gain of -O3 at -O1's compile time.
STEP_CFLAGS: tuple[str, ...] = ("-O2", "-fPIC", "-shared")

#: keyword options of :func:`simulate` that ``--set`` may address (the CLI's list)
SIMULATE_OPTIONS = ("controller_model", "plant_model", "plant", "robust", "epsilon", "gamma", "W0",
                    "control_period", "plant_params", "controller_params", "lyapunov", "torque_limit")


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
    step_function: str = ""
    step_key: str = ""
    n_instructions: int | None = None
    casadi: str = ca.__version__

    def to_dict(self) -> dict:
        d = asdict(self)
        for k in ("gamma", "W0", "lyapunov"):
            d[k] = list(d[k])
        d["controller_params"] = dict(self.controller_params)
        d["plant_params"] = dict(self.plant_params)
        d["overrides"] = json.loads(json.dumps(dict(self.overrides), default=str))
        return d


# --------------------------------------------------------------------------- step functions


_STEP_MEMO: dict[tuple[str, str, str], tuple[ca.Function, dict]] = {}


def _step_key(plan: StepPlan) -> str:
    sources = [(REPO / rel).read_bytes() for rel in _STEP_SOURCES]
    return content_hash(F.source_digest(), *sources, json.dumps(plan.to_dict(), sort_keys=True),
                        " ".join(STEP_CFLAGS))


def step_function(plan: StepPlan, controller: Controller, cache: FunctionCache | None = None
                  ) -> tuple[ca.Function, dict]:
    """The compiled chunk of :data:`~toolbox.integrator.CHUNK` steps of ``plan`` and its
    metadata (``n_instructions`` of one step, build time).

    Cached on disk by content hash (:class:`FunctionCache` with :data:`STEP_CFLAGS`)
    and in the process; the one-step SX function is stored beside it as
    ``<plan>_<key>.casadi`` (see :func:`symbolic_step`)."""
    directory = cache.directory if cache is not None else default_cache_dir()
    key = _step_key(plan)
    memo_key = (str(directory), plan.name, key)
    if memo_key in _STEP_MEMO:
        return _STEP_MEMO[memo_key]
    step_cache = FunctionCache(directory, cflags=STEP_CFLAGS)
    meta_path = step_cache.directory / f"{plan.name}_{key}.json"
    name = f"{plan.name}_k{CHUNK}"

    def build():
        t0 = time.perf_counter()
        step = symbolic_step(plan, controller, cache)
        meta = {"n_instructions": step.n_instructions(), "build_s": time.perf_counter() - t0,
                "chunk": CHUNK, "plan": plan.to_dict()}
        F._write_atomic(meta_path, json.dumps(meta, indent=1))
        return build_chunk(step)

    t0 = time.perf_counter()
    fn = step_cache.get(name, key, build)
    meta = json.loads(meta_path.read_text()) if meta_path.exists() else {}
    meta.update(key=key, get_s=time.perf_counter() - t0, stats=dict(step_cache.stats))
    _STEP_MEMO[memo_key] = (fn, meta)
    return fn, meta


def symbolic_step(plan: StepPlan, controller: Controller, cache: FunctionCache | None = None) -> ca.Function:
    """The one-step SX function of ``plan`` (from ``<plan>_<key>.casadi``, or built)."""
    directory = cache.directory if cache is not None else default_cache_dir()
    fx_cache = cache if cache is not None else F.default_cache()
    path = Path(directory) / f"{plan.name}_{_step_key(plan)}.casadi"
    if path.exists():
        try:
            fn = ca.Function.load(str(path))
            if fn.name() == plan.name:
                return fn
        except RuntimeError:
            pass
    fn = build_step(plan, controller, fx_cache)
    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = path.with_name(f".tmp-{os.getpid()}-{path.name}")
    fn.save(str(tmp))
    os.replace(tmp, path)
    return fn


# --------------------------------------------------------------------------- validation


def _as_scenario(scenario) -> Scenario:
    if isinstance(scenario, Scenario):
        return scenario
    if isinstance(scenario, (str, Path)):
        return load_scenario(scenario)
    raise UsageError(f"scenario must be a Scenario, a scenario name or a TOML path, got {type(scenario).__name__}")


def _number(problems, name, value, *, positive=False, allow_none=False):
    if value is None and allow_none:
        return None
    if isinstance(value, bool) or not isinstance(value, (int, float)) or not math.isfinite(value):
        problems.append(f"{name} must be a finite number, got {value!r}")
        return None
    if positive and not value > 0:
        problems.append(f"{name} must be > 0, got {value!r}")
        return None
    return float(value)


def _vector(problems, name, value, n, *, nonneg=False, source=""):
    """A vector of length n; a vector of one repeated value (or a scalar) is broadcast."""
    if isinstance(value, (int, float)) and not isinstance(value, bool):
        value = [value]
    try:
        vals = [float(v) for v in value]
    except (TypeError, ValueError):
        problems.append(f"{name} must be a list of numbers, got {value!r}")
        return None
    if not all(math.isfinite(v) for v in vals):
        problems.append(f"{name} must be finite, got {value!r}")
        return None
    if nonneg and any(v < 0 for v in vals):
        problems.append(f"{name} must be >= 0, got {value!r}")
        return None
    if len(vals) == n:
        return tuple(vals)
    if len(vals) >= 1 and len(set(vals)) == 1:
        return tuple(vals[:1] * n)  # a uniform vector is broadcast to the model's weight count
    problems.append(f"{name}{source} has {len(vals)} entries but the controller model has {n} weights "
                    "(give one entry per weight, or equal entries to broadcast)")
    return None


def _params(problems, what, names, base: Mapping[str, float], overrides: Mapping[str, float] | None):
    overrides = dict(overrides or {})
    unknown = sorted(set(overrides) - set(names))
    if unknown:
        problems.append(f"{what}: unknown parameter(s) {', '.join(unknown)} (valid: {', '.join(names)})")
    out = {}
    for n in names:
        if n in overrides and n not in unknown:
            v = _number(problems, f"{what}.{n}", overrides[n])
            out[n] = v if v is not None else math.nan
        elif n in base:
            out[n] = float(base[n])
        elif n in F.EXTRA_PARAM_DEFAULTS:
            out[n] = float(F.EXTRA_PARAM_DEFAULTS[n])
        else:  # pragma: no cover - every model parameter has a source
            problems.append(f"{what}: no value for parameter {n}")
    return out


@dataclass(frozen=True)
class _Prepared:
    scenario: Scenario
    controller: Controller
    settings: SimulationSettings
    plan: StepPlan
    hold_every: int  # steps per control period (1 = every step / continuous)
    cache: Any = None


def _prepare(scenario, controller, *, plant_model, controller_model, robust, epsilon, gamma, W0,
             control_period, plant, overrides, plant_params, controller_params, lyapunov, torque_limit,
             cache=None) -> _Prepared:
    problems: list[str] = []
    try:
        scn = _as_scenario(scenario)
        if overrides:
            scn = scn.with_overrides(dict(overrides))
    except ScenarioError as exc:
        problems.extend(exc.problems)
        scn = None
    ctrl = None
    try:
        ctrl = get_controller(controller)
    except ValueError as exc:
        problems.append(str(exc))
    models = F.model_names()
    for what, m in (("plant_model", plant_model), ("controller_model", controller_model)):
        if m not in models:
            problems.append(f"unknown {what} {m!r}; valid: {', '.join(models)}")
    if plant not in PLANT_KINDS:
        problems.append(f"unknown plant {plant!r}; valid: {', '.join(k for k in PLANT_KINDS if k != 'kinematic')}")
    elif plant == "kinematic" and (ctrl is None or ctrl.output != "velocity"):
        problems.append("plant 'kinematic' is the ideal-kinematic controller's robot; "
                        "use plant='reduced' or 'full' for a torque controller")
    if robust not in ("sign", "tanh", "none"):
        problems.append(f"unknown robust term {robust!r}; valid: sign, tanh, none")
    eps = _number(problems, "epsilon", epsilon, positive=True)
    if problems:
        raise UsageError(problems)

    if ctrl.gain_design == "lqr":
        # designed gains replace the scenario's k1..k3, unless the user set them explicitly
        from .gains import lqr_kinematic_overrides

        mine = {k: v for k, v in lqr_kinematic_overrides(scn).items() if k not in (overrides or {})}
        scn = scn.with_overrides(mine) if mine else scn
    plant_kind = "kinematic" if ctrl.output == "velocity" else plant
    cinfo = F.model_info(controller_model, cache)
    pinfo = F.model_info(plant_model, cache)
    p = cinfo.n_weights
    g = scn.gains
    gam = _vector(problems, "gamma", g.Gamma if gamma is None else gamma, p, nonneg=True,
                  source="" if gamma is not None else " (scenario gains.Gamma)")
    w0 = _vector(problems, "W0", g.W0 if W0 is None else W0, p,
                 source="" if W0 is not None else " (scenario gains.W0)")
    hold_every = 1
    period = None
    if control_period is not None:
        period = _number(problems, "control_period", control_period, positive=True)
        if period is not None:
            ratio = period / scn.dt
            hold_every = int(round(ratio))
            if hold_every < 1 or abs(ratio - hold_every) > 1e-9 * max(1.0, ratio):
                problems.append(f"control_period = {period!r} must be a multiple of dt = {scn.dt!r}")
    limit = scn.torque_limit if torque_limit is None else _number(problems, "torque_limit", torque_limit,
                                                                   positive=True)
    base = {"m": scn.params.m, "I": scn.params.I, "d": scn.params.d, "R": scn.params.R, "r": scn.params.r}
    cpar = _params(problems, "controller_params", cinfo.parameters, base, controller_params)
    ppar = _params(problems, "plant_params", pinfo.parameters, base, plant_params)
    available = ctrl.lyapunov if plant_kind != "kinematic" else ()
    if lyapunov is None:  # L by default; L_dot (~+35 % instructions per step) on request
        lyap = tuple(n for n in available if n == "L")
    elif lyapunov is False:
        lyap = ()
    elif lyapunov is True:
        lyap = available
    else:
        lyap = tuple(lyapunov)
        bad = [n for n in lyap if n not in available]
        if bad:
            problems.append(f"lyapunov signals {bad} are not defined for controller {ctrl.name!r} "
                            f"(available: {list(available) or 'none'})")
    if problems:
        raise UsageError(problems)
    noisy = scn.noise is not None and (scn.noise.std_pose > 0 or scn.noise.std_velocity > 0)
    plan = StepPlan.for_controller(ctrl, controller_model=controller_model, plant=plant_kind,
                                   plant_model=plant_model, hold=period is not None, lyapunov=lyap,
                                   noise=noisy, robust=robust)
    settings = SimulationSettings(
        scenario=scn.name, controller=ctrl.name, controller_model=controller_model, plant=plant_kind,
        plant_model=plant_model, robust=robust if ctrl.robust else None, epsilon=eps if ctrl.robust else None,
        gamma=gam if ctrl.learns else (), W0=w0 if ctrl.learns else (), control_period=period, dt=scn.dt,
        n_steps=scn.n_steps, t_final=scn.t_final, controller_params=cpar, plant_params=ppar,
        torque_limit=limit, lyapunov=lyap, overrides=dict(overrides or {}), step_function=plan.name)
    return _Prepared(scn, ctrl, settings, plan, hold_every, cache)


# --------------------------------------------------------------------------- numeric inputs


def _stream(scn: Scenario, hold_every: int) -> np.ndarray:
    """The per-step input ``U`` as a (N+1, N_STREAM) C-ordered array (column-major ``u`` per step).

    Row ``k`` is step ``k``; the extra row ``N`` only produces the outputs at
    ``t_N`` (its integration is discarded), so its references are all ``ref(t_N)``."""
    N, dt = scn.n_steps, scn.dt
    k = np.arange(N + 1)
    t = k * dt
    times = np.empty((N + 1, 3))
    times[:, 0] = t
    times[:, 1] = t + dt / 2
    times[:, 2] = t + dt
    times[N, 1:] = t[N]
    refs = np.asarray(scn.reference.sample(times.reshape(-1)), dtype=float).reshape(N + 1, 21)
    U = np.zeros((N + 1, N_STREAM))
    U[:, 0:21] = refs
    if scn.payload is not None:
        U[:, 21] = k >= scn.step_index(scn.payload.time)
    if scn.friction is not None and scn.friction.step is not None:
        U[:, 22] = k >= scn.step_index(scn.friction.step.time)
    if scn.noise is not None and (scn.noise.std_pose > 0 or scn.noise.std_velocity > 0):
        rng = np.random.default_rng(scn.noise.seed)
        std = np.array([scn.noise.std_pose] * 3 + [scn.noise.std_velocity] * 2)
        U[:, 23:28] = rng.standard_normal((N + 1, 5)) * std
    U[:, 28] = (k % hold_every) == 0
    return U


def _constants(prep: _Prepared, lay) -> tuple[np.ndarray, np.ndarray]:
    """``(x0, c)`` for one run."""
    scn, st = prep.scenario, prep.settings
    cinfo = F.model_info(st.controller_model, prep.cache)
    pinfo = F.model_info(st.plant_model, prep.cache)
    g = scn.gains
    gains = [g.k1, g.k2, g.k3, *g.K4, *g.kd, *(st.gamma if prep.controller.learns else (0.0,) * cinfo.n_weights)]
    switches = prep.controller.switches(st.robust or "none", st.epsilon or 1.0)
    p_nom = [st.controller_params[n] for n in cinfo.parameters]
    p_before = np.array([st.plant_params[n] for n in pinfo.parameters])
    p_after = p_before.copy()
    if scn.payload is not None:
        for name, value in (("m", scn.payload.m), ("I", scn.payload.I)):
            if name in pinfo.parameters:
                p_after[pinfo.parameters.index(name)] = value
    fr = scn.friction
    friction = [fr.f1, fr.f2, fr.step.value if fr.step is not None else 0.0] if fr is not None else [0, 0, 0]
    limit = math.inf if st.torque_limit is None else st.torque_limit
    c = np.concatenate([gains, switches, p_nom, p_before, p_after, friction, [limit, scn.dt]]).astype(float)
    plant = Plant(st.plant, st.plant_model)
    init = scn.initial
    xp0 = plant.initial_state(pinfo, np.array([init.x, init.y, init.theta]), np.array([init.v, init.omega]),
                              p_before, prep.cache)
    parts = [xp0, np.array(st.W0, dtype=float)]
    if prep.plan.hold:
        parts.append(np.zeros(lay.size("x") - xp0.size - len(st.W0)))
    x0 = np.concatenate(parts)
    if x0.size != lay.size("x") or c.size != lay.size("c"):  # pragma: no cover - layout invariant
        raise RuntimeError(f"layout mismatch: x0 {x0.size} vs {lay.size('x')}, c {c.size} vs {lay.size('c')}")
    return x0, c


def _result(prep: _Prepared, lay, Y: np.ndarray, U: np.ndarray, meta: dict, timing: dict) -> SimulationResult:
    scn, st = prep.scenario, prep.settings
    N = scn.n_steps
    t = scn.time_grid()
    col = lambda name: Y[:, lay.sl("y", name)]  # noqa: E731
    q_all = col("q")
    state = np.column_stack([q_all, col("nu"), col("W")])
    bad = ~np.all(np.isfinite(state), axis=1) | np.any(np.abs(state) > 1e6, axis=1)
    diverged_at = None
    success, message = True, "ok"
    Y = Y.copy()
    if bad.any():
        k = int(np.argmax(bad))
        diverged_at = float(t[k])
        success = False
        message = f"state diverged (non-finite or |entry| > 1e6) at t = {diverged_at:.6g} s (step {k})"
        Y[k:] = np.nan
        if k > 0:  # the torque of the step into the divergence is not meaningful either
            Y[k - 1, lay.sl("y", "tau")] = np.nan
    extras = {}
    for name in (*st.lyapunov, "constraint_drift"):
        if name in lay.y:
            extras[name] = col(name)[:, 0]
    if lay.nq > 3:
        extras["wheel_angles"] = col("q")[:, 3:]
    settings = st.to_dict()
    g = scn.gains
    settings["gains"] = {"k1": g.k1, "k2": g.k2, "k3": g.k3, "K4": list(g.K4), "kd": list(g.kd)}
    settings["step_key"] = meta.get("key", "")
    settings["n_instructions"] = meta.get("n_instructions")
    settings["timing"] = timing
    return SimulationResult(
        scenario=scn.name, controller=prep.controller.name, t=t, q=col("q")[:, :3], nu=col("nu"),
        W=col("W"), tau=col("tau")[:N], reference=U[:, 0:7], vc=col("vc"), extras=extras,
        events=scn.events, settings=settings, success=success, message=message, diverged_at=diverged_at)


# --------------------------------------------------------------------------- public API


def simulate(*, scenario, controller: str, plant_model: str = "paper", controller_model: str = "paper",
             robust: str = "sign", epsilon: float = 0.05, gamma: Sequence[float] | None = None,
             W0: Sequence[float] | None = None, control_period: float | None = None, plant: str = "reduced",
             overrides: Mapping[str, Any] | None = None, plant_params: Mapping[str, float] | None = None,
             controller_params: Mapping[str, float] | None = None, lyapunov: bool | Sequence[str] | None = None,
             torque_limit: float | None = None, cache: FunctionCache | None = None) -> SimulationResult:
    """Simulate ``scenario`` (a :class:`Scenario`, a name or a TOML path) under ``controller``.

    ``plant_model`` / ``controller_model``: the robot model simulated / assumed by
    the controller (``'paper'``, ``'com'``, ``'paper-wheels'``).  ``plant``: ``'reduced'``
    or ``'full'`` (the constrained equations; ignored for ``ideal-kinematic``, whose
    robot is kinematic).  ``robust``, ``epsilon``: the robust term of the ``nn``
    laws.  ``gamma``, ``W0``: learning gains and initial weights (default: the
    scenario's; a uniform vector is broadcast to the controller model's weight
    count).  ``control_period``: ``None`` for continuous control (evaluated at
    every RK4 stage), else a zero-order hold with that period (a multiple of dt).
    ``overrides``: scenario overrides (``{"gains.k1": 2.0, "dt": 0.002}``).
    ``plant_params`` / ``controller_params``: physical parameters of the plant
    (true) / of the controller (nominal) that differ from the scenario's (e.g.
    ``{"d": 0.1}``, or ``I_w`` of ``paper-wheels``).  ``lyapunov``: which of
    ``L``, ``L_dot`` to record (default: all the controller defines).
    ``torque_limit``: overrides the scenario's saturation.

    Bad arguments raise :class:`~toolbox.errors.UsageError` listing every problem;
    a diverging run returns a result with ``success = False``.
    """
    prep = _prepare(scenario, controller, plant_model=plant_model, controller_model=controller_model,
                    robust=robust, epsilon=epsilon, gamma=gamma, W0=W0, control_period=control_period,
                    plant=plant, overrides=overrides, plant_params=plant_params,
                    controller_params=controller_params, lyapunov=lyapunov, torque_limit=torque_limit,
                    cache=cache)
    return _run([prep], cache)[0]


def simulate_batch(*, scenario, controller: str, variations: Sequence[Mapping[str, Any]],
                   threads: int = 2, **options) -> list[SimulationResult]:
    """Run ``len(variations)`` variations of ``scenario`` in one call (``threads`` in parallel).

    Each variation is a mapping of scenario overrides (e.g. ``{"initial.x": 1.5}``,
    ``{"params.m": 12.0}``) applied on top of ``options["overrides"]``; the
    other keyword options are those of :func:`simulate` and apply to every run.
    The runs share the time grid, the reference, the event times and the noise
    sequence (one input stream); a variation that changes them is rejected."""
    if not variations:
        raise UsageError("variations is empty: give at least one (an empty dict is the scenario as is)")
    if not isinstance(threads, int) or threads < 1:
        raise UsageError(f"threads must be an integer >= 1, got {threads!r}")
    base_over = dict(options.pop("overrides", None) or {})
    cache = options.pop("cache", None)
    preps, problems = [], []
    for i, var in enumerate(variations):
        try:
            preps.append(_prepare(scenario, **{"controller": controller, **_defaults(), **options,
                                               "overrides": {**base_over, **dict(var)}, "cache": cache}))
        except UsageError as exc:
            problems.extend(f"variation {i}: {p}" for p in exc.problems)
    if problems:
        raise UsageError(problems)
    sig0 = _stream_signature(preps[0])
    for i, prep in enumerate(preps[1:], 1):
        if _stream_signature(prep) != sig0 or prep.plan != preps[0].plan:
            problems.append(f"variation {i} changes what the runs share (time grid, reference, event times, "
                            "noise, or the controller/plant/models)")
    if problems:
        raise UsageError(problems)
    return _run(preps, cache, threads=threads)


def _defaults() -> dict:
    return dict(plant_model="paper", controller_model="paper", robust="sign", epsilon=0.05, gamma=None, W0=None,
                control_period=None, plant="reduced", plant_params=None, controller_params=None, lyapunov=None,
                torque_limit=None)


def _stream_signature(prep: _Prepared):
    s = prep.scenario
    return (s.n_steps, s.dt, json.dumps(s.reference.to_spec(), sort_keys=True, default=str),
            None if s.payload is None else s.payload.time,
            None if s.friction is None or s.friction.step is None else s.friction.step.time,
            s.noise, prep.hold_every)


def _run(preps: list[_Prepared], cache, threads: int = 2) -> list[SimulationResult]:
    first = preps[0]
    t0 = time.perf_counter()
    chunk, meta = step_function(first.plan, first.controller, cache)
    t_step = time.perf_counter() - t0
    cinfo = F.model_info(first.plan.controller_model, cache)
    pinfo = F.model_info(first.plan.plant_model, cache)
    lay = layout(first.plan, cinfo, pinfo)
    n_total = first.scenario.n_steps + 1  # the extra step gives the outputs at t_N
    n_chunks = -(-n_total // CHUNK)
    t0 = time.perf_counter()
    U = _stream(first.scenario, first.hold_every)
    # padding steps (repeating the last row) only fill the last chunk; their outputs are dropped
    U_pad = np.concatenate([U, np.repeat(U[-1:], n_chunks * CHUNK - n_total, axis=0)])
    consts = [_constants(p, lay) for p in preps]
    t_inputs = time.perf_counter() - t0
    n = len(preps)
    t0 = time.perf_counter()
    if n == 1:
        fn = run_function(chunk, n_chunks)
        t_fn = time.perf_counter() - t0
        t0 = time.perf_counter()
        (Y,) = call_buffered(fn, [consts[0][0], consts[0][1], U_pad])
        t_run = time.perf_counter() - t0
        Ys = [Y[:n_total]]
    else:
        th = min(threads, n)
        n_pad = -(-n // th) * th
        consts_p = consts + [consts[-1]] * (n_pad - n)
        X0 = np.stack([x for x, _ in consts_p])
        C = np.stack([c for _, c in consts_p])
        t_fn = time.perf_counter() - t0
        t0 = time.perf_counter()
        Yb = run_batch(chunk, X0, C, U_pad, th)
        t_run = time.perf_counter() - t0
        Ys = [Yb[:, i].reshape(-1, Yb.shape[-1])[:n_total] for i in range(n)]
    timing = {"step_function_s": round(t_step, 6), "inputs_s": round(t_inputs, 6),
              "run_function_s": round(t_fn, 6), "run_s": round(t_run, 6), "runs_in_call": n,
              "steps_per_run": n_total, "cache": meta.get("stats", {})}
    return [_result(p, lay, Y_, U, meta, timing) for p, Y_ in zip(preps, Ys)]
