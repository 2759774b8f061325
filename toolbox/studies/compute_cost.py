"""Compute cost per control step of every controller (issue 12): plain data, no files, no plots.

Two kinds of cost, one row (:class:`ComputeCost`) per controller of the registry
(:data:`toolbox.model.controllers.CONTROLLERS`, in its order):

``engine == "step"``    the SX law alone (:func:`law_function`: ``Controller.law`` on the measured
                        ``q, nu``, the weights, one reference sample, gains, switches and
                        parameters; outputs ``u`` -- wheel torques, or the velocity of the
                        kinematic robot -- and ``Wdot``), generated as C and timed in a plain C
                        loop of its own (:mod:`toolbox.codegen.harness`: ``calls`` calls between two
                        ``clock_gettime(CLOCK_MONOTONIC)`` readings, ``repeats`` times; compiled with
                        the simulator's step flags :data:`toolbox.sim.steps.STEP_CFLAGS`, kept in the
                        verified cache, run as a subprocess).  The inputs are a real state: the
                        controller's own closed-loop run of ``scenario`` (default ``line``) at
                        ``t_state`` (default 1 s), the gains, switches and parameters the simulator
                        gives it.  The robust term is fixed as the simulator's step fixes it (the
                        study's baseline ``sign``: the unused ``tanh`` term is dropped).  Also the
                        instruction count, flops and library calls of the law (operation counts of
                        its instruction list, :func:`toolbox.codegen.harness.op_counts`).
``engine == "solver"``  an optimisation-based law (NMPC): the solve time per control step of a
                        closed-loop run (``result.solver["solve_time"]``, s per control step;
                        ``"iterations"``, ``"success"``): median, p10/p90, p99, max, iterations
                        median/max, failures.

One control step = one evaluation of the law (the simulator's continuous control evaluates a
step law at each of the four RK4 stages of an integration step; a zero-order hold once per
control period), or one solve.  ``ns_median`` is the figure compared across controllers.

Nothing here asserts a speed: timings are measured, reported with the machine they were
measured on (:func:`machine_facts`: CPU model, load average before and after, gcc version).
"""
from __future__ import annotations

import math
import os
import platform
import time
from dataclasses import asdict, dataclass, field
from typing import Any, Callable, Mapping, Sequence

import numpy as np

from toolbox.errors import UsageError

__all__ = ["FORMAT", "ComputeCost", "ComputeCostResult", "LawInputs", "law_function", "law_inputs",
           "measure_step", "measure_solver", "measure_compute_cost", "machine_facts", "document_problems",
           "DEFAULT_CALLS", "DEFAULT_REPEATS"]

FORMAT = "nhbot-compute-cost/1"
#: calls between two clock readings, and repetitions (10^6 calls per controller)
DEFAULT_CALLS = 20_000
DEFAULT_REPEATS = 50
INPUT_NAMES = ("q", "nu", "W", "ref", "gains", "switches", "params")


@dataclass(frozen=True)
class ComputeCost:
    """The cost of one controller per control step (see the module docstring).

    Timing (ns per control step): ``ns_median``, ``ns_p10``, ``ns_p90``, ``ns_min``, ``ns_max``
    over ``repeats`` samples (``samples_ns``); for a step law each sample is the mean of ``calls``
    calls, ``overhead_ns`` the timed loop without the call; for a solver each sample is one
    control step's solve (``ns_p99`` too).  Counts (step laws): ``n_instructions``, ``flops``,
    ``library_calls`` (``{"sin": n, ...}``), ``other_ops``, ``op_counts`` (by CasADi op).
    Solver: ``iterations_median``, ``iterations_max``, ``failures``, ``control_steps``."""

    controller: str
    kind: str
    engine: str
    family: str
    scenario: str
    ns_median: float
    ns_p10: float
    ns_p90: float
    ns_min: float
    ns_max: float
    repeats: int
    samples_ns: tuple[float, ...] = ()
    t_state: float | None = None
    robust: str | None = None
    calls: int | None = None
    overhead_ns: float | None = None
    function: str | None = None
    n_instructions: int | None = None
    flops: int | None = None
    library_calls: Mapping[str, int] = field(default_factory=dict)
    other_ops: int | None = None
    op_counts: Mapping[str, int] = field(default_factory=dict)
    ns_p99: float | None = None
    iterations_median: float | None = None
    iterations_max: int | None = None
    failures: int | None = None
    control_steps: int | None = None
    control_period: float | None = None

    def to_dict(self) -> dict:
        d = asdict(self)
        d["samples_ns"] = list(self.samples_ns)
        d["library_calls"] = dict(self.library_calls)
        d["op_counts"] = dict(self.op_counts)
        return d

    def record(self) -> dict:
        """A flat row (no lists, no nested tables) for a DataFrame: library calls as ``lib_<name>``."""
        d = {k: v for k, v in self.to_dict().items() if k not in ("samples_ns", "library_calls", "op_counts")}
        d.update({f"lib_{k}": v for k, v in self.library_calls.items()})
        return d


@dataclass(frozen=True)
class ComputeCostResult:
    """Every controller's :class:`ComputeCost`, the machine and the settings of the measurement."""

    rows: tuple[ComputeCost, ...]
    machine: Mapping[str, Any]
    settings: Mapping[str, Any]
    measured: str  # UTC, ISO 8601
    notes: tuple[str, ...] = ()
    #: ``(controller, message)`` of the controllers whose measurement failed (``errors="record"``)
    errors: tuple[tuple[str, str], ...] = ()

    def to_dict(self) -> dict:
        """The ``compute-cost.json`` document."""
        return {"format": FORMAT, "measured": self.measured, "machine": dict(self.machine),
                "settings": dict(self.settings), "rows": [r.to_dict() for r in self.rows],
                "errors": [{"controller": c, "error": m} for c, m in self.errors], "notes": list(self.notes)}

    def records(self) -> list[dict]:
        """One flat dict per controller (:meth:`ComputeCost.record`)."""
        return [r.record() for r in self.rows]

    def to_pandas(self):
        """The records as a ``pandas.DataFrame`` indexed by controller (needs pandas)."""
        import pandas as pd  # noqa: PLC0415

        return pd.DataFrame.from_records(self.records()).set_index("controller")

    def row(self, controller: str) -> ComputeCost:
        for r in self.rows:
            if r.controller == controller:
                return r
        raise KeyError(controller)


# --------------------------------------------------------------------------- the law alone


def _robust_of(controller, robust: str) -> str | None:
    return robust if controller.robust else None


def law_function(controller, model: str = "paper", *, robust: str = "sign", n_weights: int | None = None,
                 n_settings: int = 0, cache=None):
    """The SX law of ``controller`` (engine ``'step'``) alone, as a CasADi Function
    ``cost_<name>_<model>(q, nu, W, ref, gains, switches, params[, settings]) -> (u, Wdot)``.  With a
    robust term, ``rho_sign``, ``rho_tanh`` are fixed by ``robust`` as in the simulator's step (the
    ``switches`` input keeps its five entries; those two are ignored).  ``n_weights``: the size of
    the weight state (default: the model's regressor weights for a learning law, else 0; the
    simulator's layout gives it, :func:`law_inputs`); ``n_settings``: the size of the law's
    ``settings`` input, for a law that has one (``fierro-lewis``), else 0."""
    import casadi as ca  # noqa: PLC0415

    from toolbox.codegen import functions as F  # noqa: PLC0415
    from toolbox.model.controllers import ROBUST_CHOICES, Signals, get_controller  # noqa: PLC0415

    c = get_controller(controller) if isinstance(controller, str) else controller
    if c.engine != "step":
        raise ValueError(f"controller {c.name!r} has engine {c.engine!r}: no SX law to time")
    info = F.model_info(model, cache)
    p = (info.n_weights if c.learns else 0) if n_weights is None else int(n_weights)
    q, nu, W = ca.SX.sym("q", info.nq), ca.SX.sym("nu", 2), ca.SX.sym("W", p)
    ref, gains = ca.SX.sym("ref", len(F.REFERENCE_NAMES)), ca.SX.sym("gains", info.n_gains)
    switches, params = ca.SX.sym("switches", len(F.SWITCH_NAMES)), ca.SX.sym("params", info.n_params)
    sw = switches
    rob = _robust_of(c, robust)
    if rob is not None:
        rho_sign, rho_tanh = ROBUST_CHOICES[rob]
        sw = ca.vertcat(switches[0], rho_sign, rho_tanh, switches[3], switches[4])
    ins, names = [q, nu, W, ref, gains, switches, params], list(INPUT_NAMES)
    extra = {}
    if n_settings:
        settings = ca.SX.sym("settings", int(n_settings))
        ins.append(settings)
        names.append("settings")
        extra["settings"] = settings
    cmd = c.law(model, Signals(q, nu, W, ref, gains, sw, params, **extra), cache)
    Wdot = cmd.Wdot if c.learns else ca.SX(0, 1)
    outs = ca.cse([cmd.u, Wdot])
    name = f"cost_{c.name.replace('-', '_')}_{F._ident(model)}"
    return ca.Function(name, ins, outs, names, ["u", "Wdot"])


@dataclass(frozen=True)
class LawInputs:
    """The numbers a law sees at one control step ``k`` (time ``t``) of a real run, named as
    :data:`INPUT_NAMES`."""

    values: Mapping[str, np.ndarray]
    t: float
    k: int

    def arrays(self) -> list[np.ndarray]:
        """The inputs in the order of :func:`law_function` (``settings`` last, when present)."""
        names = list(INPUT_NAMES) + (["settings"] if "settings" in self.values else [])
        return [np.asarray(self.values[n], dtype=float) for n in names]

    @property
    def n_weights(self) -> int:
        return int(np.asarray(self.values["W"]).size)

    @property
    def n_settings(self) -> int:
        return int(np.asarray(self.values["settings"]).size) if "settings" in self.values else 0


def _prepared(scn, controller: str, robust: str, model: str, plant_model: str):
    from toolbox.sim import simulate as S  # noqa: PLC0415
    from toolbox.sim.integrator import layout  # noqa: PLC0415

    prep = S._prepare(scn, controller, **{**S._defaults(), "robust": robust, "lyapunov": False,
                                          "overrides": None, "controller_model": model,
                                          "plant_model": plant_model})
    assert prep.options is not None  # _prepare binds the options
    lay = layout(prep.plan, prep.options.cinfo, prep.options.pinfo)
    _, c = S._constants(prep, lay)
    return prep, lay, c


def law_inputs(controller: str, scenario="line", *, t_state: float = 1.0, robust: str = "sign",
               model: str = "paper", plant_model: str | None = None, result=None,
               control_period: float | None = None) -> LawInputs:
    """The law's inputs at ``t_state`` of ``controller``'s own closed-loop run of ``scenario``
    (``result``: that run, if already simulated).  Gains, switches and parameters are the ones the
    simulator packs for the run (its private ``_prepare`` / ``_constants``, read-only); an oracle
    gets the true parameters of that step (the payload change included).  The measured state is
    the recorded one (no noise); the kinematic robot's law sees ``nu = 0``, as in the step.
    ``model`` / ``plant_model``: the controller's and the simulated robot's models (default: the same)."""
    from toolbox.sim.simulate import simulate  # noqa: PLC0415

    scn = _scenario(scenario)
    plant_model = model if plant_model is None else plant_model
    prep, lay, c = _prepared(scn, controller, robust, model, plant_model)
    assert prep.options is not None
    cinfo, pinfo = prep.options.cinfo, prep.options.pinfo
    k = int(round(t_state / scn.dt))
    if not 0 <= k <= scn.n_steps:
        raise UsageError(f"t_state = {t_state:g} s is outside the scenario's horizon [0, {scn.t_final:g}] s")
    if result is None:
        result = simulate(scenario=scn, controller=controller, robust=robust, lyapunov=False,
                          controller_model=model, plant_model=plant_model, control_period=control_period)
    if not result.success and result.diverged_at is not None and result.diverged_at <= k * scn.dt:
        raise UsageError(f"{controller}: the run of {scn.name!r} diverges before t = {t_state:g} s "
                         f"({result.message}); choose another state")
    q = np.asarray(result.q[k], dtype=float)
    if cinfo.nq > 3:
        wheels = result.extras.get("wheel_angles")
        q = np.concatenate([q, np.asarray(wheels[k]) if wheels is not None else np.zeros(cinfo.nq - 3)])
    ctrl = prep.controller
    nu = np.asarray(result.nu[k], dtype=float) if ctrl.needs_dynamics else np.zeros(2)
    p = lay.sl("x", "W").stop - lay.sl("x", "W").start  # the weight state of the simulator's plan
    W = np.asarray(result.W[k], dtype=float)[:p] if p else np.zeros(0)
    ref = np.asarray(scn.reference.sample(np.array([k * scn.dt])), dtype=float)[0]
    part = lambda name: np.asarray(c[lay.sl("c", name)], dtype=float)  # noqa: E731
    params = part("params_nominal")
    if ctrl.true_model:
        after = scn.payload is not None and k >= scn.step_index(scn.payload.time)
        p_true = part("params_after") if after else part("params_before")
        params = np.array([p_true[pinfo.parameters.index(n)] if n in pinfo.parameters else params[j]
                           for j, n in enumerate(cinfo.parameters)])
    values = {"q": q, "nu": nu, "W": W, "ref": ref, "gains": part("gains"), "switches": part("switches"),
              "params": params}
    if "settings" in lay.c:  # a law with a settings input (fierro-lewis)
        values["settings"] = part("settings")
    return LawInputs(values, k * scn.dt, k)


def _scenario(scenario):
    from toolbox.studies.bench import _scenario as load  # noqa: PLC0415 - one loader for the bench's inputs

    return load(scenario)


def _stats(samples: Sequence[float]) -> dict:
    a = np.asarray(samples, dtype=float)
    return {"ns_median": float(np.median(a)), "ns_p10": float(np.quantile(a, 0.1)),
            "ns_p90": float(np.quantile(a, 0.9)), "ns_min": float(a.min()), "ns_max": float(a.max())}


def measure_step(controller: str, scenario="line", *, t_state: float = 1.0, robust: str = "sign",
                 model: str = "paper", plant_model: str | None = None, calls: int = DEFAULT_CALLS,
                 repeats: int = DEFAULT_REPEATS, cache_dir=None) -> ComputeCost:
    """The :class:`ComputeCost` of a step law (module docstring)."""
    from toolbox.codegen.cache import default_cache_dir  # noqa: PLC0415
    from toolbox.codegen.harness import (build_harness, flop_count, library_calls, op_counts,  # noqa: PLC0415
                                         other_ops, run_harness)
    from toolbox.model.controllers import get_controller  # noqa: PLC0415
    from toolbox.sim.steps import STEP_CFLAGS  # noqa: PLC0415

    c = get_controller(controller)
    scn = _scenario(scenario)
    inputs = law_inputs(controller, scn, t_state=t_state, robust=robust, model=model, plant_model=plant_model)
    fn = law_function(c, model, robust=robust, n_weights=inputs.n_weights, n_settings=inputs.n_settings)
    exe, _key = build_harness(fn, cache_dir if cache_dir is not None else default_cache_dir(), cflags=STEP_CFLAGS)
    run = run_harness(exe, inputs.arrays(), calls=calls, repeats=repeats)
    counts = op_counts(fn)
    return ComputeCost(
        controller=c.name, kind=c.kind, engine=c.engine, family=c.family, scenario=scn.name, repeats=repeats,
        samples_ns=run.samples, t_state=inputs.t, robust=_robust_of(c, robust), calls=calls,
        overhead_ns=run.overhead_ns, function=fn.name(), n_instructions=int(fn.n_instructions()),
        flops=flop_count(counts), library_calls=library_calls(counts), other_ops=other_ops(counts),
        op_counts=counts, **_stats(run.samples))


def measure_solver(controller: str, scenario="line", *, model: str = "paper", plant_model: str | None = None,
                   simulate: Callable | None = None, **options) -> ComputeCost:
    """The :class:`ComputeCost` of an optimisation-based law: the solve time per control step of a
    closed-loop run (``simulate`` defaults to :func:`toolbox.sim.simulate.simulate`; ``options``
    go to it).  The result must carry ``solver = {"solve_time": s per control step,
    "iterations": ..., "success": bool per step}``."""
    from toolbox.model.controllers import get_controller  # noqa: PLC0415

    c = get_controller(controller)
    if simulate is None:
        from toolbox.sim.simulate import simulate as run  # noqa: PLC0415
    else:
        run = simulate
    scn = _scenario(scenario)
    res = run(scenario=scn, controller=controller, controller_model=model,
              plant_model=model if plant_model is None else plant_model,
                   lyapunov=False, **options)
    solver = getattr(res, "solver", None)
    if not isinstance(solver, Mapping) or "solve_time" not in solver:
        raise RuntimeError(f"{controller}: the simulation result has no solver['solve_time'] (engine 'solver')")
    st = np.asarray(solver["solve_time"], dtype=float).reshape(-1)
    st = st[np.isfinite(st)]
    if st.size == 0:
        raise RuntimeError(f"{controller}: no finite solve time recorded")
    it = np.asarray(solver.get("iterations", []), dtype=float).reshape(-1)
    ok = np.asarray(solver.get("success", np.ones(st.size, bool)), dtype=bool).reshape(-1)
    ns = st * 1e9
    period = getattr(res, "settings", {}).get("control_period") if hasattr(res, "settings") else None
    return ComputeCost(
        controller=c.name, kind=c.kind, engine=c.engine, family=c.family, scenario=scn.name, repeats=int(ns.size),
        samples_ns=(), ns_p99=float(np.quantile(ns, 0.99)),
        iterations_median=float(np.median(it)) if it.size else None,
        iterations_max=int(it.max()) if it.size else None, failures=int((~ok).sum()), control_steps=int(ns.size),
        control_period=float(period) if isinstance(period, (int, float)) else None, **_stats(ns))


def machine_facts(load_before: Sequence[float] | None = None) -> dict:
    """CPU model and count, load average (``before`` as given, ``after`` now), gcc version, platform,
    Python and CasADi versions."""
    import casadi as ca  # noqa: PLC0415

    from toolbox.codegen.harness import compiler_version  # noqa: PLC0415
    from toolbox.studies.bench import _cpu_model, _loadavg  # noqa: PLC0415

    return {"cpu": _cpu_model(), "cpu_count": os.cpu_count(), "platform": platform.platform(),
            "python": platform.python_version(), "casadi": ca.__version__, "gcc": compiler_version("gcc"),
            "loadavg": {"before": list(load_before) if load_before is not None else None, "after": _loadavg()}}


def measure_compute_cost(controllers: Sequence[str] | None = None, *, scenario="line", t_state: float = 1.0,
                         robust: str = "sign", model: str = "paper", plant_model: str | None = None,
                         calls: int = DEFAULT_CALLS,
                         repeats: int = DEFAULT_REPEATS, solver_options: Mapping[str, Any] | None = None,
                         simulate: Callable | None = None, cache_dir=None,
                         progress: Callable[[str], None] | None = None, errors: str = "raise") -> ComputeCostResult:
    """Every controller's cost (default: the whole registry, in its order); see the module docstring.
    A controller whose measurement fails raises (``errors="raise"``: an internal failure, not the
    user's input), or is listed in :attr:`ComputeCostResult.errors` with the exception's message
    (``errors="record"``: the bench reports what it could measure)."""
    if errors not in ("raise", "record"):
        raise ValueError(f"errors must be 'raise' or 'record', got {errors!r}")
    from toolbox.model.controllers import CONTROLLERS, get_controller  # noqa: PLC0415
    from toolbox.studies.bench import _loadavg  # noqa: PLC0415

    problems = []
    if isinstance(calls, bool) or not isinstance(calls, int) or calls < 1:
        problems.append(f"calls must be an integer >= 1, got {calls!r}")
    if isinstance(repeats, bool) or not isinstance(repeats, int) or repeats < 1:
        problems.append(f"repeats must be an integer >= 1, got {repeats!r}")
    if not isinstance(t_state, (int, float)) or isinstance(t_state, bool) or not math.isfinite(t_state):
        problems.append(f"t_state must be a finite number, got {t_state!r}")
    names = list(controllers) if controllers is not None else list(CONTROLLERS)
    for n in names:
        try:
            get_controller(n)
        except UsageError as exc:
            problems.extend(exc.problems)
    if problems:
        raise UsageError(problems)
    scn = _scenario(scenario)
    load_before = _loadavg()
    measured = time.strftime("%Y-%m-%dT%H:%M:%SZ", time.gmtime())
    rows = []
    failed: list[tuple[str, str]] = []
    for n in names:
        c = get_controller(n)
        if progress is not None:
            progress(f"compute cost: {n} ({c.engine})")
        try:
            if c.engine == "step":
                rows.append(measure_step(n, scn, t_state=t_state, robust=robust, model=model, plant_model=plant_model,
                                         calls=calls, repeats=repeats, cache_dir=cache_dir))
            else:
                rows.append(measure_solver(n, scn, model=model, plant_model=plant_model, simulate=simulate,
                                           **dict(solver_options or {})))
        except Exception as exc:  # noqa: BLE001 - errors="record": the bench lists what could not be measured
            if errors == "raise":
                raise
            failed.append((n, f"{type(exc).__name__}: {exc}"))
    steps = [r for r in rows if r.engine == "step"]
    notes = [
        f"Step laws: the law alone (CasADi-generated C, {', '.join(_cflags())}), {calls} calls per sample, "
        f"{repeats} samples; inputs from each controller's own run of {scn.name!r} at t = {t_state:g} s; "
        f"robust term {robust!r} where it applies (fixed as in the simulator's step).",
        "One control step = one evaluation of the law; the simulator's continuous control evaluates it at each "
        "of the four RK4 stages of an integration step.",
        "ns per call includes the call itself and the harness loop (overhead_ns: the loop without the call).",
    ]
    if any(r.engine == "solver" for r in rows):
        notes.append("Solver laws: the solve time of each control step of a closed-loop run of "
                     f"{scn.name!r} (samples = control steps).")
    if steps:
        notes.append("Speed is measured on a shared machine: see machine.loadavg; ns_min is the least noisy figure.")
    settings = {"scenario": scn.name, "t_state": t_state, "robust": robust, "model": model,
                "plant_model": model if plant_model is None else plant_model, "calls": calls,
                "repeats": repeats, "cflags": list(_cflags()), "controllers": names,
                "solver_options": {k: v for k, v in dict(solver_options or {}).items()
                                   if isinstance(v, (int, float, str, bool, type(None)))}}
    return ComputeCostResult(tuple(rows), machine_facts(load_before), settings, measured, tuple(notes),
                             tuple(failed))


def _cflags() -> tuple[str, ...]:
    from toolbox.sim.steps import STEP_CFLAGS  # noqa: PLC0415

    return tuple(f for f in STEP_CFLAGS if f != "-shared")


# --------------------------------------------------------------------------- reading the document back

_NUMBER_KEYS = ("ns_median", "ns_p10", "ns_p90", "ns_min", "ns_max")


def document_problems(doc: Any) -> list[str]:
    """What makes ``doc`` unusable as a ``compute-cost.json`` document (empty: usable)."""
    if not isinstance(doc, Mapping):
        return [f"expected a JSON object, got {type(doc).__name__}"]
    problems = []
    if doc.get("format") != FORMAT:
        problems.append(f"format must be {FORMAT!r}, got {doc.get('format')!r}")
    if not isinstance(doc.get("measured"), str):
        problems.append("'measured' (the date of the measurement) is missing")
    machine = doc.get("machine")
    if not isinstance(machine, Mapping) or not isinstance(machine.get("cpu"), str):
        problems.append("'machine' with 'cpu' is missing")
    rows = doc.get("rows")
    if not isinstance(rows, list) or not rows:
        problems.append("'rows' must be a non-empty list")
        return problems
    for i, r in enumerate(rows):
        if not isinstance(r, Mapping) or not isinstance(r.get("controller"), str):
            problems.append(f"rows[{i}]: an object with 'controller' is expected")
            continue
        for k in _NUMBER_KEYS:
            v = r.get(k)
            if isinstance(v, bool) or not isinstance(v, (int, float)) or not math.isfinite(v) or v <= 0:
                problems.append(f"rows[{i}] ({r['controller']}): {k} must be a positive number, got {v!r}")
        if r.get("kind") not in ("controller", "bound"):
            problems.append(f"rows[{i}] ({r['controller']}): kind must be 'controller' or 'bound', got "
                            f"{r.get('kind')!r}")
        if len(problems) > 12:
            problems.append("... (further problems not listed)")
            break
    return problems
