"""Speed of the closed loop, measured side by side in one run (``python -m toolbox bench``).

One scenario (default ``line``: dt = 1e-3, 20 000 steps), one controller (``nn``), one
robust term (default ``tanh``), through four routes that must agree on the trajectory:

``compiled``         :func:`toolbox.sim.simulate.simulate`: the whole run is one call of the
                     compiled RK4 step's engine (``engine``, default ``'c'``: the generated
                     step in a C loop, :mod:`toolbox.sim.cloop`; ``'casadi'``: compiled
                     1000-step blocks chained by CasADi, :mod:`toolbox.sim.integrator`).
``compiled_batch``   :func:`toolbox.sim.simulate.simulate_batch` with ``batch_runs`` (64)
                     variations of the initial pose (variation 0 is the scenario as is).
``numpy``            a plain Python loop over the steps, the right-hand side evaluated with
                     NumPy: ``sympy.lambdify(..., 'numpy', cse=True)`` of the derivation's
                     expressions ``<model>_nn`` and ``<model>_plant``
                     (:func:`toolbox.codegen.functions.expressions`), made at set-up time (not
                     timed).  The same closed loop as the simulator's step
                     (:func:`toolbox.sim.integrator.build_step`, continuous control): the nn law
                     evaluated at each of the four RK4 stages on the stage state (plant
                     *and* weights), references at ``t``, ``t + dt/2``, ``t + dt/2``,
                     ``t + dt``, Coulomb friction (39) ``levels * sign(nu)`` of the stage,
                     the friction step / payload change at a step boundary, the torque
                     limit as a clip, the weights integrated by the same RK4 weights.
``python_control``   :func:`toolbox.analysis.iosys.closed_loop` (Fig. 2 as ``control.nlsys`` blocks)
                     through ``control.input_output_response`` with ``solve_ivp`` RK45.

The agreement check compares the states ``[x, y, theta, v, omega, W]`` of every route on its
timed horizon with the ``compiled`` run (max absolute difference, tolerances in
:data:`TOLERANCES`).  All routes use the same robust term; the default is the smooth
``tanh`` (a variable-step solver and a discontinuous robust term ``sign`` do not mix).  The
Coulomb friction is part of the plant and stays a ``sign`` in every route.

Timing: wall clock (``time.perf_counter``), medians over repeats; set-up and the first
(warm-up) call -- compilation, library loading, building the python-control blocks,
lambdify -- are excluded and reported separately.  Nothing here asserts a speed.

:func:`profile_compiled` breaks the compiled route down, to show where the time goes:
both engines side by side through the public API (one run, and a batch), the C engine's
batch call in one and two threads, and the CasADi engine's pieces (one compiled
1000-step block, the whole-run call, ``run_batch`` in one and two threads).
"""
from __future__ import annotations

import math
import os
import platform
import statistics
import sys
import time
from dataclasses import asdict, dataclass, replace
from pathlib import Path
from typing import Any, Callable

import numpy as np

from toolbox.errors import UsageError

__all__ = ["BenchSettings", "TOLERANCES", "TARGETS", "STATE_NAMES", "NumpyLoop", "PythonControlLoop",
           "compiled_states", "batch_variations", "compare_routes", "run_bench", "profile_compiled",
           "REQUIRED_KEYS", "ROUTE_KEYS", "require_complete"]

#: Agreement tolerances (max |difference| of any state at any sample, vs ``compiled``).
#:
#: * ``compiled_batch``, ``casadi_engine``, ``casadi_engine_batch``: the same generated step
#:   code, called by another loop: equal (measured: 0; tests assert bit equality).
#: * ``numpy``: the same expressions, the same stage scheme, evaluated by NumPy in
#:   another operation order (lambdify's cse): round-off only (measured 3.4e-16 over 20 s).
#: * ``python_control``: RK45 at rtol = 1e-8, atol = 1e-10 against fixed-step RK4 at dt =
#:   1e-3.  The difference is the RK4 error at the Coulomb-friction switches (sign(v),
#:   sign(omega) jump as the robot starts from rest and when omega crosses 0): measured
#:   1.7e-5 on the first 0.5 s and 2.3e-5 on 3 s; the simulator itself moves by 1.5e-5 on
#:   the first 0.5 s when dt goes to 1e-4, so the difference is the fixed-step error, not
#:   python-control's.  Tolerance 1e-4 (valid for horizons of a few seconds; over 20 s the
#:   RK4 error grows to ~1.4e-4 by the dt = 1e-4 comparison).
TOLERANCES = {"compiled_batch": 1e-12, "numpy": 1e-9, "python_control": 1e-4, "casadi_engine": 1e-12,
              "casadi_engine_batch": 1e-12}

#: Targets to report against (not asserted).
#: ``batch_python_fraction``: Python around ``simulate_batch`` per run over its engine call per run;
#: ``metrics_fraction``: ``compute_metrics`` over the engine call (:mod:`toolbox.studies.metrics_bench`)
TARGETS = {"speedup_vs_numpy": 50.0, "speedup_vs_python_control": 300.0, "batch_seconds_per_step": 0.3e-6,
           "batch_python_fraction": 0.10, "metrics_fraction": 0.10}

STATE_NAMES = ("x", "y", "theta", "v", "omega")  # then W1 .. Wp

#: keys of bench.json (documented in the CLI); ``ROUTE_KEYS``: keys of every route entry
REQUIRED_KEYS = ("scenario", "steps", "instructions_per_step", "routes", "max_state_difference",
                 "speedup_vs_numpy", "speedup_vs_python_control", "machine", "notes")
ROUTE_KEYS = ("seconds_per_run", "seconds_per_step")
ROUTES = ("compiled", "compiled_batch", "numpy", "python_control")
#: untimed calls of a compiled route before its timed repeats (the first is reported as warm-up:
#: it compiles or loads the step; measured here, the next two are still ~2x slower than the rest)
WARMUP_CALLS = 3


# --------------------------------------------------------------------------- settings


@dataclass(frozen=True)
class BenchSettings:
    """What one bench measures (JSON-able via ``asdict``).  ``validate()`` raises
    :class:`~toolbox.errors.UsageError` listing every problem."""

    scenario: str = "line"
    controller: str = "nn"
    robust: str = "tanh"
    epsilon: float = 0.05
    repeats: int = 5  # compiled and compiled_batch
    slow_repeats: int = 3  # numpy and python_control
    batch_runs: int = 64
    threads: int = 2
    numpy_horizon: float | None = None  # seconds; None: the scenario's horizon
    pc_horizon: float | None = 2.0  # seconds; None: the scenario's horizon
    pc_rtol: float = 1e-8
    pc_atol: float = 1e-10
    pc_max_step: float = 0.01  # s (10 dt of the line scenario)
    profile: bool = True  # the compiled route's breakdown (profile_compiled)
    engine: str | None = None  # of the compiled routes; None: toolbox.sim.simulate.default_engine()
    campaign: bool = True  # the campaign section (toolbox.studies.campaign_bench): lanes, C batch, Numba
    memory_runs: tuple[int, ...] = (10_000, 100_000)  # runs of the campaign memory probes (() for none)
    memory_T: float = 0.02  # seconds per run of the memory probes
    dask_runs: int = 10_000  # runs of the Dask-vs-local-threads comparison (0: none; needs dask.distributed)
    #: resolved model names (toolbox.model.loader.resolve_model; None: the simulator's default, the paper's)
    plant_model: str | None = None
    controller_model: str | None = None

    def validate(self) -> "BenchSettings":
        problems = []

        def integer(name, low):
            v = getattr(self, name)
            if isinstance(v, bool) or not isinstance(v, int) or v < low:
                problems.append(f"{name} must be an integer >= {low}, got {v!r}")

        def positive(name, allow_none=False):
            v = getattr(self, name)
            if v is None and allow_none:
                return
            if isinstance(v, bool) or not isinstance(v, (int, float)) or not math.isfinite(v) or v <= 0:
                problems.append(f"{name} must be a finite number > 0{' (or None)' if allow_none else ''}, got {v!r}")

        integer("repeats", 1)
        integer("slow_repeats", 1)
        integer("batch_runs", 1)
        integer("threads", 1)
        for name in ("epsilon", "pc_rtol", "pc_atol", "pc_max_step"):
            positive(name)
        positive("numpy_horizon", allow_none=True)
        positive("memory_T")
        integer("dask_runs", 0)
        if not isinstance(self.memory_runs, (tuple, list)) or not all(
                isinstance(n, int) and not isinstance(n, bool) and n >= 1 for n in self.memory_runs):
            problems.append(f"memory_runs must be a list of integers >= 1, got {self.memory_runs!r}")
        positive("pc_horizon", allow_none=True)
        if self.robust not in ("sign", "tanh", "none"):
            problems.append(f"unknown robust term {self.robust!r}; valid: sign, tanh, none")
        if self.engine is not None:
            from toolbox.sim.simulate import ENGINES

            if self.engine not in ENGINES:
                problems.append(f"unknown engine {self.engine!r}; valid: {', '.join(ENGINES)}")
        for name in ("plant_model", "controller_model"):
            ref = getattr(self, name)
            if ref is not None:
                from toolbox.model.loader import ModelReferenceError, resolve_model

                try:
                    resolve_model(ref)
                except ModelReferenceError as exc:
                    problems.extend(f"{name}: {p}" for p in exc.problems)
        if self.controller not in ("nn", "nn-printed"):
            problems.append(f"the bench runs the nn law: controller must be 'nn' or 'nn-printed', got "
                            f"{self.controller!r}")
        if not problems:
            try:
                scn = _scenario(self.scenario)
            except UsageError as exc:
                problems.extend(exc.problems)
            else:
                if scn.noise is not None and (scn.noise.std_pose > 0 or scn.noise.std_velocity > 0):
                    problems.append(f"scenario {scn.name!r} has measurement noise: the routes are deterministic")
        if problems:
            raise UsageError(problems)
        return self


def _scenario(scenario):
    from toolbox.model.scenario import Scenario, ScenarioError, list_scenarios, load_scenario

    if isinstance(scenario, Scenario):
        return scenario
    try:
        return load_scenario(scenario)
    except ScenarioError as exc:
        raise UsageError(exc.problems) from None
    except (FileNotFoundError, OSError, ValueError) as exc:
        raise UsageError(f"unknown scenario {scenario!r} ({exc}); valid: {', '.join(list_scenarios())} "
                         "or a TOML file") from None


def require_complete(result, scenario: Any) -> None:
    """Refuse a scenario whose compiled run diverges: a bench times and compares whole runs, and
    the states after a divergence are NaN in every route (nothing to compare, a run cut short
    to time).  :class:`~toolbox.errors.UsageError` naming the scenario and where it diverged."""
    if result.success:
        return
    given = scenario if isinstance(scenario, (str, Path)) else getattr(scenario, "name", scenario)
    raise UsageError(f"bench: the run of scenario {str(given)!r} diverges ({result.message}): a bench times and "
                     "compares complete runs; choose a scenario whose run completes (initial pose closer to the "
                     "reference, other gains or a shorter T)")


def _steps(scn, horizon: float | None) -> int:
    """Steps of ``horizon`` seconds (the whole scenario for None), at most the scenario's."""
    if horizon is None:
        return scn.n_steps
    return max(1, min(scn.n_steps, int(round(horizon / scn.dt))))


# --------------------------------------------------------------------------- the routes


def _gains(scn, n_weights: int) -> np.ndarray:
    g = scn.gains
    gamma = list(g.Gamma)
    if len(gamma) != n_weights:
        gamma = gamma[:1] * n_weights  # a uniform vector is broadcast (as the simulator does)
    return np.array([g.k1, g.k2, g.k3, *g.K4, *g.kd, *gamma], dtype=float)


def _params(names, params, values: dict | None = None) -> np.ndarray:
    """The parameter vector of a model: ``values`` (a user model's, see
    :func:`model_values`) or the scenario's m, I, d, R, r and the defaults of the extra ones."""
    from toolbox.codegen.functions import EXTRA_PARAM_DEFAULTS

    base = {} if params is None else {"m": params.m, "I": params.I, "d": params.d, "R": params.R, "r": params.r}
    base.update(values or {})
    return np.array([base[n] if n in base else EXTRA_PARAM_DEFAULTS[n] for n in names], dtype=float)


def model_values(model: str, scn) -> dict:
    """A user model's parameter values on ``scn`` (its nominal values < the scenario's ``[params]``,
    as the simulator takes them); empty for a built-in model."""
    from toolbox.model.loader import is_builtin, scenario_parameter_values

    return {} if is_builtin(model) else dict(scenario_parameter_values(model, scn))


def model_kwargs(settings: "BenchSettings") -> dict:
    """``plant_model`` / ``controller_model`` keywords of the simulator for the models given."""
    return {k: getattr(settings, k) for k in ("plant_model", "controller_model") if getattr(settings, k) is not None}


def _models(settings: "BenchSettings") -> tuple[str, str]:
    """(controller model, plant model) of the routes (the simulator's default: the paper's)."""
    return settings.controller_model or "paper", settings.plant_model or "paper"


def compiled_states(result) -> np.ndarray:
    """``[x, y, theta, v, omega, W...]`` of a :class:`~toolbox.sim.result.SimulationResult`, (N+1, 5+p)."""
    return np.column_stack([result.q, result.nu, result.W])


def _simulate(settings: BenchSettings, scn, **extra):
    from toolbox.sim.simulate import simulate

    return simulate(scenario=scn, controller=settings.controller, robust=settings.robust,
                    epsilon=settings.epsilon, lyapunov=False,
                    **{"engine": settings.engine, **model_kwargs(settings), **extra})


def batch_variations(scn, n: int) -> list[dict]:
    """``n`` scenario overrides: the scenario as is, then initial poses on a spiral around it
    (up to 0.5 m and 0.5 rad away)."""
    init = scn.initial
    out: list[dict] = [{}]
    for i in range(1, n):
        a = 2 * math.pi * i / max(n - 1, 1)
        r = 0.5 * i / max(n - 1, 1)
        out.append({"initial.x": init.x + r * math.cos(a), "initial.y": init.y + r * math.sin(a),
                    "initial.theta": init.theta + 0.5 * math.sin(3 * a)})
    return out


class NumpyLoop:
    """The closed loop of the simulator's continuous-control nn step as a Python RK4 loop over
    NumPy (see the module docstring).  Set-up (SymPy expressions, lambdify) happens here."""

    def __init__(self, scenario, *, controller: str = "nn", robust: str = "tanh", epsilon: float = 0.05,
                 model: str = "paper", plant_model: str | None = None):
        import sympy as sp

        from toolbox.codegen import functions as F
        from toolbox.model.controllers import get_controller

        t0 = time.perf_counter()
        self.scenario = scn = _scenario(scenario)
        plant_model = model if plant_model is None else plant_model
        ctrl = get_controller(controller)
        info = F.model_info(model)
        pinfo = F.model_info(plant_model)
        ins, outs = F.expressions(model, "nn")
        outs = dict(outs)
        self._nn_inputs = [name for name, _ in ins]
        # the coordinates q: the plant's (the pose first, then e.g. wheel angles, which start at 0);
        # the controller sees the first nq of them (the pose), padded with zeros if it has more
        self.nq, self.nq_ctrl = int(pinfo.nq), int(len(list(dict(ins)["q"])))
        self._nn = sp.lambdify([list(s) for _, s in ins], [outs["tau"], outs["Wdot"]], modules="numpy", cse=True)
        ins, outs = F.expressions(plant_model, "plant")
        outs = dict(outs)
        self._plant_inputs = [name for name, _ in ins]
        self._plant = sp.lambdify([list(s) for _, s in ins], [outs["qdot"], outs["nudot"]], modules="numpy",
                                  cse=True)
        if self._nn_inputs != ["q", "nu", "W", "ref", "gains", "switches", "params"] or \
                self._plant_inputs != ["q", "nu", "tau", "params", "taud"]:  # pragma: no cover - layout contract
            raise RuntimeError(f"unexpected inputs {self._nn_inputs} / {self._plant_inputs}")
        self.n_weights = info.n_weights
        self.gains = _gains(scn, info.n_weights)
        self.switches = np.array(ctrl.switches(robust, epsilon), dtype=float)
        self.p_nominal = _params(info.parameters, scn.params, model_values(model, scn))
        self.p_before = _params(pinfo.parameters, scn.params, model_values(plant_model, scn))
        self.p_after = self.p_before.copy()
        self.k_payload = None
        if scn.payload is not None:
            for name, value in (("m", scn.payload.m), ("I", scn.payload.I)):
                if name in pinfo.parameters:
                    self.p_after[list(pinfo.parameters).index(name)] = value
            self.k_payload = scn.step_index(scn.payload.time)
        fr = scn.friction
        self.f_base = np.array([fr.f1, fr.f2]) if fr is not None else np.zeros(2)
        self.f_step = fr.step.value if fr is not None and fr.step is not None else 0.0
        self.k_friction = scn.step_index(fr.step.time) if fr is not None and fr.step is not None else None
        self.limit = math.inf if scn.torque_limit is None else float(scn.torque_limit)
        W0 = list(scn.gains.W0)
        if len(W0) != info.n_weights:
            W0 = W0[:1] * info.n_weights
        init = scn.initial
        self.x0 = np.array([init.x, init.y, init.theta, *([0.0] * (self.nq - 3)), init.v, init.omega], dtype=float)
        self.W0 = np.array(W0, dtype=float)
        self.setup_s = time.perf_counter() - t0

    def _f(self, x, W, ref, levels, p_true):
        n = self.nq
        q, nu = x[:n], x[n:n + 2]
        qc = q[:self.nq_ctrl] if n >= self.nq_ctrl else np.concatenate([q, np.zeros(self.nq_ctrl - n)])
        tau, Wdot = self._nn(qc, nu, W, ref, self.gains, self.switches, self.p_nominal)
        tau = np.clip(tau[:, 0], -self.limit, self.limit)
        qdot, nudot = self._plant(q, nu, tau, p_true, levels * np.sign(nu))
        return np.concatenate([qdot[:, 0], nudot[:, 0]]), Wdot[:, 0]

    def run(self, n_steps: int | None = None) -> np.ndarray:
        """States ``[x, y, theta, v, omega, W]`` at ``t_0 .. t_n`` ((n+1, 5+p))."""
        scn = self.scenario
        n = scn.n_steps if n_steps is None else int(n_steps)
        dt = h = scn.dt
        t = np.arange(n) * dt
        ref0 = scn.reference.sample(t)
        refh = scn.reference.sample(t + dt / 2)
        ref1 = scn.reference.sample(t + dt)
        out = np.empty((n + 1, 5 + self.n_weights))
        pose_nu = np.r_[0:3, self.nq:self.nq + 2]  # [x, y, theta, v, omega] of the state
        x, W = self.x0.copy(), self.W0.copy()
        out[0, :5], out[0, 5:] = x[pose_nu], W
        f = self._f
        for k in range(n):
            levels = self.f_base + (self.f_step if self.k_friction is not None and k >= self.k_friction else 0.0)
            p = self.p_after if self.k_payload is not None and k >= self.k_payload else self.p_before
            k1, w1 = f(x, W, ref0[k], levels, p)
            k2, w2 = f(x + h / 2 * k1, W + h / 2 * w1, refh[k], levels, p)
            k3, w3 = f(x + h / 2 * k2, W + h / 2 * w2, refh[k], levels, p)
            k4, w4 = f(x + h * k3, W + h * w3, ref1[k], levels, p)
            x = x + h / 6 * (k1 + 2 * k2 + 2 * k3 + k4)
            W = W + h / 6 * (w1 + 2 * w2 + 2 * w3 + w4)
            if not np.all(np.abs(x) <= 1e6) or not np.all(np.abs(W) <= 1e6):  # the simulator's divergence rule
                x, W = x * np.nan, W * np.nan
            out[k + 1, :5], out[k + 1, 5:] = x[pose_nu], W
        return out


class _UserModelScenario:
    """A scenario as :mod:`toolbox.analysis.iosys` reads it, with the parameter values of user
    models by name: ``params`` the controller model's, ``params_at(t)`` the plant model's (a payload
    change replaces m and I where the model has them).  Every other attribute is the scenario's."""

    def __init__(self, scn, model: str, plant_model: str):
        from toolbox.model.params import model_values as values  # one rule for every model

        self._scn = scn
        self.params = values(model, scn) if scn.params is None else _values_by_name(model, scn, scn.params)
        self._plant = plant_model

    def params_at(self, t: float):
        from toolbox.model.params import values_at

        if self._scn.params is None:
            return values_at(self._plant, self._scn, t)
        return _values_by_name(self._plant, self._scn, self._scn.params_at(t))

    def __getattr__(self, name):
        return getattr(self._scn, name)


def _values_by_name(model: str, scn, params) -> dict:
    """Every parameter value of ``model`` by name: the user model's values with the scenario's
    (possibly payload-changed) m, I, R, r, d."""
    return {**model_values(model, scn), "m": params.m, "I": params.I, "d": params.d, "R": params.R, "r": params.r}


class PythonControlLoop:
    """The Fig. 2 interconnection (:func:`toolbox.analysis.iosys.closed_loop`) run by
    ``control.input_output_response`` (``solve_ivp`` RK45).  Set-up (importing python-control,
    building the blocks) happens here."""

    def __init__(self, scenario, *, controller: str = "nn", robust: str = "tanh", epsilon: float = 0.05,
                 rtol: float = 1e-8, atol: float = 1e-10, max_step: float = 0.01, method: str = "RK45",
                 model: str = "paper", plant_model: str | None = None):
        t0 = time.perf_counter()
        import control  # noqa: F401  (about 1 s: part of the set-up)

        from toolbox.analysis import iosys

        self.scenario = scn = _scenario(scenario)
        plant_model = model if plant_model is None else plant_model
        blocks_scn = _UserModelScenario(scn, model, plant_model) if (model_values(model, scn) or
                                                                      model_values(plant_model, scn)) else scn
        models = {"model": model, "plant_model": plant_model}
        self.sys = iosys.closed_loop(blocks_scn, controller, robust=robust, epsilon=epsilon, **models)
        self.x0 = iosys.initial_state(blocks_scn, controller, sys=self.sys, **models)
        labels = list(self.sys.state_labels)
        n_w = sum(1 for s in labels if s.startswith("torque_W"))
        names = [f"robot_{s}" for s in STATE_NAMES] + [f"torque_W{i + 1}" for i in range(n_w)]
        self._order = [labels.index(s) for s in names]
        self.solver = {"method": method, "rtol": rtol, "atol": atol, "max_step": max_step}
        self.setup_s = time.perf_counter() - t0

    def run(self, n_steps: int | None = None) -> np.ndarray:
        """States ``[x, y, theta, v, omega, W]`` at ``t_0 .. t_n`` ((n+1, 5+p))."""
        import control

        scn = self.scenario
        n = scn.n_steps if n_steps is None else int(n_steps)
        t = np.arange(n + 1) * scn.dt
        s = self.solver
        resp = control.input_output_response(
            self.sys, t, 0.0, self.x0, solve_ivp_method=s["method"],
            solve_ivp_kwargs={"rtol": s["rtol"], "atol": s["atol"], "max_step": s["max_step"]}, return_states=True)
        return np.asarray(resp.states, dtype=float)[self._order].T


def _max_diff(a: np.ndarray, b: np.ndarray) -> tuple[float, list[float]]:
    n = min(len(a), len(b))
    d = np.abs(a[:n] - b[:n])
    per = np.where(np.isnan(d), np.inf, d).max(axis=0)
    return float(per.max()), [float(v) for v in per]


def _agreement(name: str, states: np.ndarray, ref: np.ndarray, dt: float) -> dict:
    worst, per = _max_diff(states, ref)
    tol = TOLERANCES[name]
    return {"max_state_difference": worst, "per_state": per, "tolerance": tol,
            "horizon_s": round((min(len(states), len(ref)) - 1) * dt, 12), "ok": bool(worst <= tol)}


def compare_routes(scenario="line", *, horizon: float = 0.5, batch_runs: int = 4, controller: str = "nn",
                   robust: str = "tanh", epsilon: float = 0.05, rtol: float = 1e-8, atol: float = 1e-10,
                   max_step: float = 0.01, plant_model: str | None = None,
                   controller_model: str | None = None) -> dict:
    """Agreement of the routes with ``compiled`` over the first ``horizon`` seconds (no timing):
    ``{route: {max_state_difference, per_state, tolerance, horizon_s, ok}}``.

    The compiled single run and the batch cover the whole scenario (the scenario is not
    changed); only their first ``horizon`` seconds are compared."""
    from toolbox.sim.simulate import simulate_batch

    settings = BenchSettings(scenario=scenario, controller=controller, robust=robust, epsilon=epsilon,
                             plant_model=plant_model, controller_model=controller_model).validate()
    ctrl_model, pl_model = _models(settings)
    scn = _scenario(scenario)
    n = _steps(scn, horizon)
    first = _simulate(settings, scn)
    require_complete(first, scenario)
    ref = compiled_states(first)[: n + 1]
    batch = simulate_batch(scenario=scn, controller=controller, robust=robust, epsilon=epsilon, lyapunov=False,
                           variations=batch_variations(scn, batch_runs), **model_kwargs(settings))
    out = {"compiled_batch": _agreement("compiled_batch", compiled_states(batch[0])[: n + 1], ref, scn.dt)}
    out["numpy"] = _agreement("numpy", NumpyLoop(scn, controller=controller, robust=robust, epsilon=epsilon,
                                                 model=ctrl_model, plant_model=pl_model).run(n), ref, scn.dt)
    pc = PythonControlLoop(scn, controller=controller, robust=robust, epsilon=epsilon, rtol=rtol, atol=atol,
                           max_step=max_step, model=ctrl_model, plant_model=pl_model)
    out["python_control"] = _agreement("python_control", pc.run(n), ref, scn.dt)
    return out


# --------------------------------------------------------------------------- timing


def _timed(fn: Callable[[], Any], repeats: int) -> tuple[list[float], Any]:
    samples, last = [], None
    for _ in range(repeats):
        t0 = time.perf_counter()
        last = fn()
        samples.append(time.perf_counter() - t0)
    return samples, last


def _route_entry(samples: list[float], *, steps_timed: int, steps: int, runs: int = 1, **extra) -> dict:
    """Per run and per step figures from wall-clock samples of ``runs`` runs of ``steps_timed``
    steps each; scaled to ``steps`` per run when the timed horizon is shorter."""
    med = statistics.median(samples)
    per_step = med / (runs * steps_timed)
    entry = {"seconds_per_run": per_step * steps, "seconds_per_step": per_step,
             "min_seconds_per_run": min(samples) / (runs * steps_timed) * steps,
             "seconds_per_call": med, "samples_s": [round(s, 6) for s in samples], "repeats": len(samples),
             "steps_timed": steps_timed, "scaled": steps_timed != steps}
    entry.update(extra)
    return entry


def _progress(msg: str, progress: bool) -> None:
    if progress:
        print(f"bench: {msg}", file=sys.stderr, flush=True)


def run_bench(settings: BenchSettings | None = None, *, progress: bool = False) -> dict:
    """Measure every route (see the module docstring); returns the ``bench.json`` document."""
    import casadi as ca

    from toolbox.sim.simulate import simulate_batch

    settings = (settings or BenchSettings()).validate()
    scn = _scenario(settings.scenario)
    N = scn.n_steps
    load_before = _loadavg()
    started = time.time()
    warmup: dict[str, float] = {}
    routes: dict[str, dict] = {}
    agreement: dict[str, dict] = {}
    notes: list[str] = []

    # -- compiled single run
    _progress("compiled: warm-up (compile or load the step)", progress)
    t0 = time.perf_counter()
    res = _simulate(settings, scn)
    warmup["compiled_s"] = time.perf_counter() - t0
    require_complete(res, settings.scenario)  # before anything else is measured
    for _ in range(WARMUP_CALLS - 1):  # the first few calls after the build are slower (allocator, caches)
        _simulate(settings, scn)
    instructions = res.settings.get("n_instructions")
    ref = compiled_states(res)
    _progress(f"compiled: {settings.repeats} runs", progress)
    calls: list[float] = []

    def one():
        r = _simulate(settings, scn)
        calls.append(r.settings["timing"]["run_s"])
        return r

    samples, _ = _timed(one, settings.repeats)
    call = statistics.median(calls)
    routes["compiled"] = _route_entry(samples, steps_timed=N, steps=N, call_seconds_per_run=call,
                                      call_seconds_per_step=call / N,
                                      python_seconds_per_run=statistics.median(samples) - call,
                                      step_function=res.settings.get("step_function"),
                                      engine=res.settings.get("engine"))

    # -- batch
    variations = batch_variations(scn, settings.batch_runs)
    kw = dict(scenario=scn, controller=settings.controller, robust=settings.robust, epsilon=settings.epsilon,
              lyapunov=False, variations=variations, threads=settings.threads, engine=settings.engine,
              **model_kwargs(settings))
    ctrl_model, pl_model = _models(settings)
    _progress(f"compiled_batch: warm-up ({settings.batch_runs} runs)", progress)
    t0 = time.perf_counter()
    batch = simulate_batch(**kw)
    warmup["compiled_batch_s"] = time.perf_counter() - t0
    simulate_batch(**kw)
    agreement["compiled_batch"] = _agreement("compiled_batch", compiled_states(batch[0]), ref, scn.dt)
    failed = [i for i, r in enumerate(batch) if not r.success]
    if failed:
        notes.append(f"batch runs {failed} did not succeed")
    del batch
    _progress(f"compiled_batch: {settings.repeats} batches", progress)
    bcalls: list[float] = []

    def one_batch():
        rs = simulate_batch(**kw)
        bcalls.append(rs[0].settings["timing"]["run_s"])

    samples, _ = _timed(one_batch, settings.repeats)
    bcall = statistics.median(bcalls)
    R = settings.batch_runs
    routes["compiled_batch"] = _route_entry(samples, steps_timed=N, steps=N, runs=R,
                                            threads=settings.threads, engine=res.settings.get("engine"),
                                            call_seconds_per_step=bcall / (R * N),
                                            python_seconds_per_run=(statistics.median(samples) - bcall) / R)
    routes["compiled_batch"] = {"runs": R, **routes["compiled_batch"]}

    # -- the trajectory metrics beside the engine calls that made the trajectories
    from toolbox.studies.metrics_bench import metrics_cost

    _progress(f"metrics: compute_metrics after {settings.repeats} runs and {settings.repeats} batches", progress)
    metrics = metrics_cost(lambda: _simulate(settings, scn), lambda: simulate_batch(**kw), repeats=settings.repeats,
                           threads=settings.threads)

    # -- one ctl.step call of the step-wise controllers from Python (toolbox.studies.stepwise_bench)
    from toolbox.studies.stepwise_bench import stepwise_cost

    _progress("stepwise: ctl.step per call, replaying a run", progress)
    try:
        stepwise = stepwise_cost(scn, repeats=settings.repeats, model=ctrl_model, plant_model=pl_model)
    except Exception as exc:  # noqa: BLE001 - optional like the profile: the bench reports why it is missing
        stepwise = {"error": f"{type(exc).__name__}: {exc}"}

    # -- a 20 s closed loop around the MuJoCo contact plant (toolbox.studies.mujoco_bench)
    _progress("mujoco: a 20 s closed loop around the contact plant", progress)
    try:
        from toolbox.studies.mujoco_bench import mujoco_cost

        mujoco_doc = mujoco_cost(scn, repeats=min(settings.repeats, 3))
    except Exception as exc:  # noqa: BLE001 - optional like the profile: the bench reports why it is missing
        mujoco_doc = {"error": f"{type(exc).__name__}: {exc}"}

    # -- the campaign engine beside the C batch and a Numba loop (toolbox.studies.campaign_bench)
    campaign: dict[str, Any] = {}
    if settings.campaign and model_kwargs(settings):
        campaign = {"error": "skipped: the campaign engines are measured on the paper's model (with --model the "
                             "other routes run the models given)"}
    elif settings.campaign:
        from toolbox.studies.campaign_bench import campaign_routes

        try:
            campaign = campaign_routes(settings, scn, repeats=settings.repeats,
                                       memory_runs=tuple(settings.memory_runs), memory_T=settings.memory_T,
                                       dask_runs=settings.dask_runs,
                                       progress=lambda msg: _progress(msg, progress))
        except Exception as exc:  # noqa: BLE001 - optional like the profile: the bench reports why it is missing
            campaign = {"error": f"{type(exc).__name__}: {exc}"}

    # -- numpy
    n_np = _steps(scn, settings.numpy_horizon)
    _progress("numpy: set-up (SymPy expressions, lambdify)", progress)
    loop = NumpyLoop(scn, controller=settings.controller, robust=settings.robust, epsilon=settings.epsilon,
                     model=ctrl_model, plant_model=pl_model)
    t0 = time.perf_counter()
    loop.run(min(10, n_np))
    warmup["numpy_s"] = time.perf_counter() - t0
    _progress(f"numpy: {settings.slow_repeats} runs of {n_np} steps", progress)
    samples, states = _timed(lambda: loop.run(n_np), settings.slow_repeats)
    routes["numpy"] = _route_entry(samples, steps_timed=n_np, steps=N, setup_s=loop.setup_s,
                                   horizon_s=n_np * scn.dt)
    agreement["numpy"] = _agreement("numpy", states, ref, scn.dt)

    # -- python-control
    n_pc = _steps(scn, settings.pc_horizon)
    _progress("python_control: set-up (import control, build the blocks)", progress)
    pc = PythonControlLoop(scn, controller=settings.controller, robust=settings.robust, epsilon=settings.epsilon,
                           rtol=settings.pc_rtol, atol=settings.pc_atol, max_step=settings.pc_max_step,
                           model=ctrl_model, plant_model=pl_model)
    t0 = time.perf_counter()
    pc.run(min(10, n_pc))
    warmup["python_control_s"] = time.perf_counter() - t0
    _progress(f"python_control: {settings.slow_repeats} runs of {n_pc} steps", progress)
    samples, states = _timed(lambda: pc.run(n_pc), settings.slow_repeats)
    routes["python_control"] = _route_entry(samples, steps_timed=n_pc, steps=N, setup_s=pc.setup_s,
                                            horizon_s=n_pc * scn.dt, solver=dict(pc.solver))
    agreement["python_control"] = _agreement("python_control", states, ref, scn.dt)

    # -- breakdown of the compiled route
    profile: dict[str, Any] = {}
    if settings.profile:
        _progress("profile: compiled route breakdown", progress)
        try:
            profile = profile_compiled(settings, scn, ref=ref, repeats=settings.repeats)
        except Exception as exc:  # noqa: BLE001 - a profile is optional; the bench reports why it is missing
            profile = {"error": f"{type(exc).__name__}: {exc}"}
        for name, value in profile.pop("agreement", {}).items():
            agreement[name] = value

    comp = routes["compiled"]["seconds_per_run"]
    speed_np = routes["numpy"]["seconds_per_run"] / comp
    speed_pc = routes["python_control"]["seconds_per_run"] / comp
    batch_step = routes["compiled_batch"]["seconds_per_step"]
    # Python around simulate_batch per run, over the engine call per run
    batch_python = routes["compiled_batch"]["python_seconds_per_run"] / (routes["compiled_batch"]["call_seconds_per_step"] * N)
    targets = {
        "speedup_vs_numpy": {"target": TARGETS["speedup_vs_numpy"], "measured": speed_np,
                             "met": speed_np >= TARGETS["speedup_vs_numpy"]},
        "speedup_vs_python_control": {"target": TARGETS["speedup_vs_python_control"], "measured": speed_pc,
                                      "met": speed_pc >= TARGETS["speedup_vs_python_control"]},
        "batch_seconds_per_step": {"target": TARGETS["batch_seconds_per_step"], "measured": batch_step,
                                   "met": batch_step <= TARGETS["batch_seconds_per_step"]},
        "batch_python_fraction": {"target": TARGETS["batch_python_fraction"], "measured": batch_python,
                                  "met": batch_python < TARGETS["batch_python_fraction"]},
        "metrics_fraction": {k: metrics[k] for k in ("target", "measured", "met")},
    }
    notes += _notes(settings, scn, routes, n_np, n_pc)
    doc = {
        "scenario": scn.name,
        **({"models": {"controller": ctrl_model, "plant": pl_model}} if model_kwargs(settings) else {}),
        "controller": settings.controller,
        "robust": settings.robust,
        "epsilon": settings.epsilon,
        "dt": scn.dt,
        "steps": N,
        "instructions_per_step": instructions,
        "routes": routes,
        "max_state_difference": {k: v["max_state_difference"] for k, v in agreement.items()},
        "agreement": agreement,
        "agreement_ok": all(v["ok"] for v in agreement.values()),
        "speedup_vs_numpy": speed_np,
        "speedup_vs_python_control": speed_pc,
        "speedup_call_only": {"vs_numpy": routes["numpy"]["seconds_per_run"] / call,
                              "vs_python_control": routes["python_control"]["seconds_per_run"] / call},
        "targets": targets,
        "warmup_s": warmup,
        "profile": profile,
        "metrics": metrics,
        "stepwise": stepwise,
        "mujoco": mujoco_doc,
        "campaign": campaign,
        "settings": asdict(settings),
        "machine": _machine(load_before),
        "started": time.strftime("%Y-%m-%dT%H:%M:%S", time.localtime(started)),
        "casadi": ca.__version__,
        "notes": notes,
    }
    return doc


def _notes(settings, scn, routes, n_np, n_pc) -> list[str]:
    pc = routes["python_control"]
    notes = [
        f"All routes run the {settings.controller} law with the {settings.robust!r} robust term (epsilon = "
        f"{settings.epsilon:g}); the Coulomb friction (39) stays sign(nu) in every route. The compiled routes "
        "record no Lyapunov signal (lyapunov=False), so every route computes the same closed loop.",
        f"Timings are wall-clock medians: {settings.repeats} repeats for the compiled routes, "
        f"{settings.slow_repeats} for numpy and python_control; set-up and the first calls are excluded "
        f"(warmup_s: the first call; {WARMUP_CALLS} untimed calls of the single compiled run, 2 of the batch, "
        "one short run of numpy and python_control; setup_s). The machine is shared: see machine.loadavg; "
        "min_seconds_per_run is the least noisy figure.",
        f"steps = {scn.n_steps} per run (the compiled call integrates one more step to give the outputs at t_N); "
        "seconds_per_step = seconds_per_run / steps; for the batch, seconds per run-step "
        "(batch wall time / (runs x steps)).",
        "compiled seconds_per_run is the whole simulate() call (validation, input stream, result object); "
        "call_seconds_per_run is the engine call alone (settings['timing']['run_s']). Engine of the compiled "
        f"routes: {routes['compiled'].get('engine')!r} ('c': the generated step in a C loop, the runs of a "
        "batch split over POSIX threads; 'casadi': compiled 1000-step blocks chained by CasADi).",
        f"python_control: solve_ivp {pc['solver']['method']} at rtol = {pc['solver']['rtol']:g}, atol = "
        f"{pc['solver']['atol']:g}, max_step = {pc['solver']['max_step']:g} s.",
    ]
    if n_pc < scn.n_steps:
        notes.append(f"python_control was timed over the first {n_pc * scn.dt:g} s ({n_pc} steps) of "
                     f"{scn.t_final:g} s; its per-run figures are the per-step time x {scn.n_steps} (scaled). "
                     "The start is the cheap part: from t = 5.6 s on, omega sticks at 0 under the Coulomb friction "
                     "(the fixed-step runs switch sign(omega) hundreds of times) and RK45 at this tolerance all but "
                     "stops there. Measured while writing the bench: the full 20 s did not finish within 600 s, and "
                     "the window 5.6-5.7 s alone, started from the compiled state, did not finish within 11 min. "
                     "The speed-up against python-control is therefore a lower bound.")
    if n_np < scn.n_steps:
        notes.append(f"numpy was timed over the first {n_np * scn.dt:g} s ({n_np} steps); per-run figures scaled.")
    return notes


def _loadavg() -> list[float] | None:
    try:
        return [round(v, 2) for v in os.getloadavg()]
    except OSError:  # pragma: no cover - not on every platform
        return None


def _cpu_model() -> str:
    try:
        for line in Path("/proc/cpuinfo").read_text().splitlines():
            if line.startswith("model name"):
                return line.split(":", 1)[1].strip()
    except OSError:  # pragma: no cover
        pass
    return platform.processor()


def _machine(load_before) -> dict:
    import casadi
    import scipy
    import sympy

    versions = {"python": platform.python_version(), "numpy": np.__version__, "casadi": casadi.__version__,
                "scipy": scipy.__version__, "sympy": sympy.__version__}
    try:
        import control

        versions["control"] = control.__version__
    except ImportError:  # pragma: no cover
        pass
    return {"cpu_count": os.cpu_count(), "cpu": _cpu_model(), "platform": platform.platform(), **versions,
            "loadavg": {"before": load_before, "after": _loadavg()},
            "env": {k: os.environ[k] for k in ("OPENBLAS_CORETYPE", "OPENBLAS_L2_SIZE", "OMP_NUM_THREADS")
                    if k in os.environ}}


# --------------------------------------------------------------------------- profile of the compiled route

def profile_compiled(settings: BenchSettings, scn, *, ref: np.ndarray | None = None, repeats: int = 5) -> dict:
    """Where the compiled route's time goes (medians of ``repeats``; seconds per step):

    * ``engines``: :func:`~toolbox.sim.simulate.simulate` and :func:`~toolbox.sim.simulate.simulate_batch`
      (``batch_runs`` variations) with each engine, ``'c'`` and ``'casadi'``, side by side:
      whole call and engine call alone (``settings['timing']['run_s']``);
    * ``c_threads``: the C engine's batch call alone (``LoopLibrary.run``, the same
      ``batch_runs`` runs) in 1 and ``threads`` threads;
    * CasADi engine pieces: ``block_call`` (one compiled 1000-step block), ``run_call`` (the
      whole-run call: blocks chained by an unrolled ``mapaccum``),
      ``batch_core_seconds_per_step`` (``run_batch`` in 1 and ``threads`` CasADi threads);
    * ``compiled_robust_sign``: ``simulate`` with the ``sign`` robust term, for comparison;
    * ``agreement``: the CasADi engine's single run and first batch run against ``ref``.

    Uses the simulator's private input helpers (``_prepare``, ``_stream``, ``_constants``):
    read-only, and the bench reports an ``error`` entry if they change."""
    from toolbox.sim import simulate as S
    from toolbox.sim.integrator import CHUNK, call_buffered, layout, run_batch, run_function

    prep = S._prepare(scn, settings.controller, **{**S._defaults(), "robust": settings.robust,
                                                    "epsilon": settings.epsilon, "lyapunov": False,
                                                    "overrides": None, **model_kwargs(settings)})
    chunk, meta = S.step_function(prep.plan, prep.controller)
    lay = layout(prep.plan, prep.options.cinfo, prep.options.pinfo)
    U = S._stream(prep.scenario, prep.hold_every)
    x0, c = S._constants(prep, lay)
    n_total = U.shape[0]
    n_chunks = -(-n_total // CHUNK)
    U_pad = np.ascontiguousarray(np.concatenate([U, np.repeat(U[-1:], n_chunks * CHUNK - n_total, axis=0)]))
    out: dict[str, Any] = {"steps_per_call": n_total, "block_steps": CHUNK, "step_function": prep.plan.name,
                           "instructions_per_step": meta.get("n_instructions")}
    R, th, N = settings.batch_runs, settings.threads, scn.n_steps

    def med_min(fn, n, per):
        samples, _ = _timed(fn, n)
        return {"seconds_per_step": statistics.median(samples) / per, "min_seconds_per_step": min(samples) / per}

    # -- both engines through the public API
    kw = dict(scenario=scn, controller=settings.controller, robust=settings.robust, epsilon=settings.epsilon,
              lyapunov=False, **model_kwargs(settings))
    variations = batch_variations(scn, R)
    engines: dict[str, Any] = {}
    agreement: dict[str, dict] = {}
    for engine in ([S.default_engine()] if S.default_engine() == "casadi" else ["c", "casadi"]):
        entry: dict[str, Any] = {}
        first = S.simulate(**kw, engine=engine)
        calls: list[float] = []

        def single(engine=engine, calls=calls):
            calls.append(S.simulate(**kw, engine=engine).settings["timing"]["run_s"])

        samples, _ = _timed(single, repeats)
        entry["single"] = {"seconds_per_run": statistics.median(samples), "min_seconds_per_run": min(samples),
                           "call_seconds_per_step": statistics.median(calls) / N}
        batch = S.simulate_batch(**kw, variations=variations, threads=th, engine=engine)
        bcalls: list[float] = []

        def many(engine=engine, bcalls=bcalls):
            bcalls.append(S.simulate_batch(**kw, variations=variations, threads=th,
                                           engine=engine)[0].settings["timing"]["run_s"])

        samples, _ = _timed(many, repeats)
        entry["batch"] = {"runs": R, "threads": th, "seconds_per_step": statistics.median(samples) / (R * N),
                          "min_seconds_per_step": min(samples) / (R * N),
                          "call_seconds_per_step": statistics.median(bcalls) / (R * N)}
        engines[engine] = entry
        if engine == "casadi" and ref is not None:
            agreement["casadi_engine"] = _agreement("casadi_engine", compiled_states(first), ref, scn.dt)
            agreement["casadi_engine_batch"] = _agreement("casadi_engine_batch", compiled_states(batch[0]), ref,
                                                          scn.dt)
        del batch
    out["engines"] = engines

    # -- the C engine's call alone, 1 and `threads` threads
    if "c" in engines:
        lib, _ = S.loop_function(prep.plan, prep.controller)
        X0, C = np.tile(x0, (R, 1)), np.tile(c, (R, 1))
        out["c_threads"] = {}
        for t in sorted({1, th}):
            lib.run(X0, C, U, t)
            out["c_threads"][f"threads_{t}"] = med_min(lambda t=t: lib.run(X0, C, U, t), repeats, R * n_total)

    # -- the CasADi engine's pieces
    fn = run_function(chunk, n_chunks)
    call_buffered(fn, [x0, c, U_pad])
    out["run_call"] = med_min(lambda: call_buffered(fn, [x0, c, U_pad]), repeats, n_total)
    block = np.ascontiguousarray(U_pad[:CHUNK])
    call_buffered(chunk, [x0, c, block])
    out["block_call"] = med_min(lambda: call_buffered(chunk, [x0, c, block]), 10 * repeats, CHUNK)
    X0, C = np.tile(x0, (R, 1)), np.tile(c, (R, 1))
    core = {}
    for t in sorted({1, th}):
        if R % t:
            continue
        run_batch(chunk, X0[:t], C[:t], U_pad, t)
        core[f"threads_{t}"] = med_min(lambda t=t: run_batch(chunk, X0, C, U_pad, t), repeats, R * n_total)
    out["batch_core_seconds_per_step"] = core

    t0 = time.perf_counter()
    res_sign = _simulate(replace(settings, robust="sign"), scn)
    warm = time.perf_counter() - t0
    samples, _ = _timed(lambda: _simulate(replace(settings, robust="sign"), scn), repeats)
    out["compiled_robust_sign"] = {"seconds_per_run": statistics.median(samples),
                                   "seconds_per_step": statistics.median(samples) / scn.n_steps,
                                   "instructions_per_step": res_sign.settings.get("n_instructions"),
                                   "warmup_s": warm}
    out["agreement"] = agreement
    return out
