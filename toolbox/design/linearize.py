"""Exact linearisation of the tracking loops about the reference.

Three loops, all in *error coordinates* (so that the reference robot is the
origin and a constant reference gives a time-invariant linearisation):

``"error"``       open-loop posture-error dynamics (20) ``edot = f(e, nu, r)`` with the
                  velocity ``nu = nu_r + dnu`` as input; states ``e1, e2, e3``, inputs
                  ``dv, domega``.  This is the plant that the kinematic gains are designed on.
``"kinematic"``   the kinematic closed loop (20)+(21): ``nu = v_c(e) - e_c`` with the velocity
                  error ``e_c = [e4, e5]`` as input (``e_c = 0`` is "perfect velocity
                  tracking"); states ``e1, e2, e3``.
``"closed"``      the full closed loop (20)+(23)+(25): posture error and velocity error with the
                  torque law, the network weights at their ideal value ``W = phi`` (no
                  estimation error); states ``e1 .. e5``, inputs the reduced-space disturbance
                  ``taud_1, taud_2``.
``"closed_weights"``  the same with the weights as states and the (derived) learning law
                  ``Wdot``; states ``e1 .. e5, W1 .. Wp``, linearised at ``W = phi``.

The Jacobians ``A = df/dx`` and ``B = df/du`` are computed *symbolically* by SymPy from the
derivation (:func:`derivation.derive.derive`) and evaluated through the project's single
SymPy -> CasADi bridge (:func:`toolbox.codegen.sx.to_casadi`): they are exact, not finite
differences.  The nonlinear right-hand side ``f`` comes out of the same function (the tests
compare ``A, B`` with central differences of it, and the kinematic loop also with an
independent NumPy transcription of (20)-(21)).

Robust term.  ``robust="none"`` drops ``gamma``'s ``rho`` part, ``robust="tanh"`` keeps
``k_d tanh(e_c / epsilon)`` whose slope at the origin is ``k_d / epsilon`` (it acts as an extra
velocity-loop gain); the ``sign`` variant is not differentiable at ``e_c = 0`` and is refused.
The kinematic cross-term cancellation (``kappa``) and the learning-law sign (``sigma_W``) are
parameters (default: the derived values 1, 1).  Friction (39) is a disturbance and is not part
of the linearisation.

Equilibrium.  ``x = 0`` (with ``W = phi``) is an equilibrium of every loop when ``d * omega_r
= 0``; otherwise ``edot_2 = -d omega_r`` there.  Every :class:`Linearization` carries ``f0 =
f(x0, u0)`` so that a caller can see it (``is_equilibrium``).

Time-varying references.  :func:`linearize_scenario` evaluates ``A(t), B(t)`` at sample times
of a scenario's reference (``v_r, omega_r, vdot_r, omegadot_r`` from ``reference.sample``).
Frozen-time eigenvalues of an LTV system do not by themselves prove its stability; they are
reported as a description of the local behaviour along the path.

Cost.  The first call per (model, loop) runs the derivation (about 2 s) and builds one CasADi
function; later calls in the process are microseconds.  SymPy and python-control are imported
only inside functions: ``import toolbox.design.linearize`` is cheap.
"""
from __future__ import annotations

import functools
import math
from dataclasses import dataclass, field
from typing import Any, Mapping, Sequence

import numpy as np

from toolbox.core.broadcast import per_weight
from toolbox.errors import UsageError
from toolbox.model.loader import scenario_parameter_values

__all__ = [
    "LOOPS",
    "ROBUST_VARIANTS",
    "Linearization",
    "linearize",
    "linearize_scenario",
    "nonlinear_rhs",
    "evaluate",
    "mbar",
    "signal_names",
    "damping_table",
    "gains_vector",
    "params_vector",
]

LOOPS = ("error", "kinematic", "closed", "closed_weights")
ROBUST_VARIANTS = ("none", "tanh")
REFERENCE_INPUTS = ("v_r", "omega_r", "vdot_r", "omegadot_r")
SWITCH_INPUTS = ("sigma_W", "rho_tanh", "kappa", "epsilon")


# --------------------------------------------------------------------------- result


@dataclass(frozen=True, eq=False)
class Linearization:
    """One linearisation ``xdot = A (x - x0) + B (u - u0) + f0`` about ``(x0, u0)``.

    ``point`` holds the reference values (``v_r, omega_r, vdot_r, omegadot_r``), ``t`` the
    reference time (None for a constant reference), ``settings`` the gains, parameters and
    switches used.  :meth:`ss` hands it to python-control with named signals.
    """

    loop: str
    model: str
    A: np.ndarray
    B: np.ndarray
    f0: np.ndarray
    x0: np.ndarray
    states: tuple[str, ...]
    inputs: tuple[str, ...]
    point: Mapping[str, float]
    t: float | None = None
    settings: Mapping[str, Any] = field(default_factory=dict)

    @property
    def poles(self) -> np.ndarray:
        """Eigenvalues of ``A``, sorted by real part then imaginary part."""
        ev = np.linalg.eigvals(self.A)
        return ev[np.lexsort((ev.imag, ev.real))]

    @property
    def is_equilibrium(self) -> bool:
        return bool(np.all(np.abs(self.f0) <= 1e-12 * (1 + np.abs(self.A).max())))

    @property
    def stable(self) -> bool:
        """All frozen-time poles strictly in the left half plane."""
        return bool(np.all(self.poles.real < 0))

    def ss(self, name: str | None = None):
        """The linearisation as a ``control.StateSpace`` (outputs = states), named signals."""
        import control

        n = len(self.states)
        return control.ss(self.A, self.B, np.eye(n), np.zeros((n, len(self.inputs))),
                          states=list(self.states), inputs=list(self.inputs),
                          outputs=list(self.states), name=name or f"{self.model}_{self.loop}_lin")

    def damp(self) -> list[dict]:
        """``control.damp`` of :meth:`ss`: one row per pole (pole, natural frequency, damping)."""
        import control

        wn, zeta, poles = control.damp(self.ss(), doprint=False)
        rows = [{"pole": complex(p), "wn": float(w), "zeta": float(z)} for w, z, p in zip(wn, zeta, poles)]
        rows.sort(key=lambda r: (r["pole"].real, r["pole"].imag))
        return rows


# --------------------------------------------------------------------------- symbolic side (lazy)


def _derivation(model: str):
    """The model's derivation, shared with the generated functions (one per process)."""
    from derivation.models import registry

    from toolbox.codegen import functions as F

    models = registry()
    if model not in models and not F.keys.is_registered(model):  # a user model's handle (toolbox.model.loader)
        raise UsageError(f"unknown model {model!r}; valid: {', '.join(sorted(models))}")
    return F._derivation(model)


@functools.lru_cache(maxsize=None)
def _symbolic(model: str, loop: str):
    """(states, inputs, rhs, x0 expressions, param symbols, gain symbols, weight symbols) in SymPy."""
    import sympy as sp
    from derivation import symbols as S

    D = _derivation(model)
    e, ec = list(S.e_M), list(S.e_c)
    vc = D["vc"]
    weights = list(D.control.W)
    phi = D["phi"]
    params = list(D.model.parameters)
    gains = [S.k1, S.k2, S.k3, S.k4_1, S.k4_2, S.kd_1, S.kd_2, *D.control.Gamma.diagonal()]
    dnu = list(sp.symbols("dv domega", real=True))
    taud = list(S.tau_d_bar)

    if loop == "error":
        nu_sub = {S.v: S.v_r + dnu[0], S.omega: S.omega_r + dnu[1]}
        rhs = D["error_dynamics"].subs(nu_sub, simultaneous=True)
        states, inputs, x0 = e, dnu, [0, 0, 0]
    elif loop == "kinematic":
        nu_sub = {S.v: vc[0] - S.e4, S.omega: vc[1] - S.e5}
        rhs = D["error_dynamics"].subs(nu_sub, simultaneous=True)
        states, inputs, x0 = e, ec, [0, 0, 0]
    elif loop in ("closed", "closed_weights"):
        nu_sub = {S.v: vc[0] - S.e4, S.omega: vc[1] - S.e5}
        taubar = sp.symbols("taubar_1 taubar_2", real=True)
        tau_bar = D["tau_bar"].subs(S.rho_sign, 0)
        if loop == "closed":
            tau_bar = tau_bar.subs(dict(zip(weights, phi)), simultaneous=True)
        Mbar_ecdot = D["ec_dynamics"].subs(dict(zip(taubar, tau_bar)), simultaneous=True)
        Mbar = D["Mbar"]
        ecdot = Mbar.LUsolve(Mbar_ecdot)
        edot = D["error_dynamics"]
        rows = [*edot, *ecdot]
        states, x0 = [*e, *ec], [0] * 5
        if loop == "closed_weights":
            rows += list(D["learning_law"])
            states += weights
            x0 += list(phi)
        rhs = sp.Matrix(rows).subs(nu_sub, simultaneous=True)
        inputs = taud
    else:  # pragma: no cover - guarded by linearize()
        raise UsageError(f"unknown loop {loop!r}; valid: {', '.join(LOOPS)}")
    rhs = sp.Matrix(rhs).subs(S.rho_sign, 0)
    known = set(states) | set(inputs) | set(params) | set(gains)
    known |= {S.v_r, S.omega_r, S.vdot_r, S.omegadot_r, S.sigma_W, S.rho_tanh, S.kappa, S.eps}
    stray = rhs.free_symbols - known
    if stray:
        raise ValueError(f"model {model!r}, loop {loop!r}: the error-coordinate dynamics still depend on "
                         f"{sorted(map(str, stray))} (not invariant along the reference)")
    return tuple(states), tuple(inputs), rhs, sp.Matrix(x0), tuple(params), tuple(gains), tuple(weights)


def _build(model: str, loop: str):
    """``(casadi.Function, metadata)`` from the derivation: ``(x, u, ref, p, g, sw) -> (f, A, B, x0)``
    with A, B SymPy's exact Jacobians of f."""
    import casadi as ca
    from derivation import symbols as S

    from toolbox.codegen.sx import sympy_symbols_to_sx, to_casadi

    states, inputs, rhs, x0, params, gains, weights = _symbolic(model, loop)
    A = rhs.jacobian(list(states))
    B = rhs.jacobian(list(inputs))
    ref_syms = (S.v_r, S.omega_r, S.vdot_r, S.omegadot_r)
    sw_syms = (S.sigma_W, S.rho_tanh, S.kappa, S.eps)
    groups = [states, inputs, ref_syms, params, gains, sw_syms]
    vecs, smap = [], {}
    for group in groups:
        vec, m = sympy_symbols_to_sx(group)
        vecs.append(vec)
        smap.update(m)
    f_sx, A_sx, B_sx, x0_sx = to_casadi([rhs, A, B, x0], smap)
    fn = ca.Function(_function_name(model, loop), vecs, [f_sx, A_sx, B_sx, x0_sx],
                     ["x", "u", "ref", "p", "g", "sw"], ["f", "A", "B", "x0"])
    meta = {"states": [str(s) for s in states], "inputs": [str(s) for s in inputs],
            "params": [str(s) for s in params], "gains": [str(s) for s in gains],
            "weights": [str(s) for s in weights]}
    return fn, meta


def _function_name(model: str, loop: str) -> str:
    from toolbox.codegen import functions as F

    return f"{F._ident(model)}_{loop}_linearization"


_FORMAT = "linearization/2"


@functools.lru_cache(maxsize=None)
def _function(model: str, loop: str):
    """``(casadi.Function, metadata)`` from the verified, content-keyed code cache: the key is
    :func:`toolbox.codegen.keys.function_key` (the model's canonical form, the derivation and
    codegen sources, casadi's version, the compile flags) for the purpose
    ``linearization_<loop>`` with this module's digest; the metadata is a JSON file of the
    same entry.  A warm process needs neither SymPy nor the derivation."""
    from toolbox.codegen import keys
    from toolbox.codegen.cache import FunctionCache

    _check_choice("loop", loop, LOOPS)
    if not isinstance(model, str) or not (keys.is_registered(model) or model.replace("-", "_").isidentifier()):
        raise UsageError(f"model must be a model name such as 'paper', got {model!r}")
    cache = FunctionCache()
    name = _function_name(model, loop)
    key = keys.function_key(model, f"linearization_{loop}",
                            {"format": _FORMAT, "module": keys.module_digest(__file__)},
                            cflags=cache.cflags, store=cache.store)
    inputs = {"model": model, "loop": loop, "format": _FORMAT}
    built = {}

    def build():
        fn, meta = _build(model, loop)
        built["meta"] = meta
        return fn

    fn = cache.get(name, key, build, inputs=inputs)
    meta = cache.read_json(name, key)
    if not isinstance(meta, dict) or not {"states", "inputs", "params", "gains", "weights"} <= set(meta):
        meta = built.get("meta") or _build(model, loop)[1]
        cache.write_json(name, key, meta, inputs=inputs)
    return fn, meta


def signal_names(loop: str, model: str = "paper") -> tuple[tuple[str, ...], tuple[str, ...]]:
    """``(state names, input names)`` of ``loop``."""
    meta = _function(model, loop)[1]
    return tuple(meta["states"]), tuple(meta["inputs"])


# --------------------------------------------------------------------------- numeric helpers


def _check_choice(kind: str, value: Any, valid: Sequence[str]) -> None:
    if value not in valid:
        raise UsageError(f"unknown {kind} {value!r}; valid: {', '.join(valid)}")


def _get(obj: Any, key: str):
    if isinstance(obj, Mapping):
        return obj.get(key)
    return getattr(obj, key, None)


def params_vector(params: Any, model: str = "paper") -> np.ndarray:
    """Physical parameters (a :class:`~toolbox.model.scenario.RobotParams` or a mapping) in the
    model's order; every missing or non-finite value is reported at once."""
    names = _function(model, "error")[1]["params"]
    out, problems = [], []
    for name in names:
        val = _get(params, name)
        if val is None and name == "d":
            val = 0.0
        if not isinstance(val, (int, float, np.floating, np.integer)) or not math.isfinite(val):
            problems.append(f"parameter {name} must be a finite number, got {val!r}")
            val = math.nan
        out.append(float(val))
    if problems:
        raise UsageError(problems)
    return np.array(out)


def gains_vector(gains: Any, model: str = "paper") -> np.ndarray:
    """``[k1, k2, k3, k4_1, k4_2, kd_1, kd_2, gamma_1..p]`` from a
    :class:`~toolbox.model.scenario.Gains` or a mapping with keys ``k1, k2, k3, K4, kd, Gamma``
    (``kd`` and ``Gamma`` optional: they do not enter every loop)."""
    n = len(_function(model, "error")[1]["weights"])
    problems: list[str] = []

    def scalar(key):
        val = _get(gains, key)
        if not isinstance(val, (int, float, np.floating, np.integer)) or not math.isfinite(val) or val <= 0:
            problems.append(f"gain {key} must be a finite number > 0, got {val!r}")
            return math.nan
        return float(val)

    def vector(key, length, default):
        val = _get(gains, key)
        if val is None:
            val = default
        try:
            arr = np.asarray(val, dtype=float).reshape(-1)
        except (TypeError, ValueError):
            problems.append(f"gain {key} must be {length} numbers, got {val!r}")
            return [math.nan] * length
        if arr.size == 1:
            arr = np.repeat(arr, length)
        if arr.size != length or not np.all(np.isfinite(arr)) or np.any(arr <= 0):
            problems.append(f"gain {key} must be {length} finite numbers > 0, got {val!r}")
            return [math.nan] * length
        return list(arr)

    k = [scalar("k1"), scalar("k2"), scalar("k3")]
    k4 = vector("K4", 2, None) if _get(gains, "K4") is not None else [1.0, 1.0]
    kd = vector("kd", 2, [1.0, 1.0])
    gamma = _gamma(_get(gains, "Gamma"), n, problems)
    if problems:
        raise UsageError(problems)
    return np.array([*k, *k4, *kd, *gamma])


def _gamma(val: Any, n: int, problems: list[str]) -> list[float]:
    """The learning rates for ``n`` weights: the scenario's rule (entries >= 0; one entry per
    weight, or equal entries broadcast: :func:`toolbox.core.broadcast.per_weight`)."""
    if val is None:
        return [1.0] * n
    try:
        arr = np.asarray(val, dtype=float).reshape(-1)
    except (TypeError, ValueError):
        problems.append(f"gain Gamma must be {n} numbers, got {val!r}")
        return [math.nan] * n
    if not np.all(np.isfinite(arr)) or np.any(arr < 0):
        problems.append(f"gain Gamma must be finite numbers >= 0, got {val!r}")
        return [math.nan] * n
    out = per_weight("gain Gamma", [float(x) for x in arr], n, problems)
    return [math.nan] * n if out is None else list(out)


def _reference_point(v_r, omega_r, vdot_r, omegadot_r) -> tuple[np.ndarray, list[str]]:
    problems = []
    vals = {"v_r": v_r, "omega_r": omega_r, "vdot_r": vdot_r, "omegadot_r": omegadot_r}
    for key, val in vals.items():
        if not isinstance(val, (int, float, np.floating, np.integer)) or not math.isfinite(val):
            problems.append(f"{key} must be a finite number, got {val!r}")
    if not problems and v_r <= 0:
        problems.append(f"v_r must be > 0 (the Kanayama law (21) and the proof assume a moving reference), got {v_r!r}")
    return np.array([float(v) if not problems else math.nan for v in vals.values()]), problems


def linearize(loop: str = "kinematic", *, v_r: float, omega_r: float = 0.0, vdot_r: float = 0.0,
              omegadot_r: float = 0.0, gains: Any = None, params: Any = None, model: str = "paper",
              robust: str = "none", epsilon: float = 0.05, kappa: float = 1.0, sigma_W: float = 1.0,
              t: float | None = None) -> Linearization:
    """Exact linearisation of ``loop`` (see the module docstring) at the reference point
    ``(v_r, omega_r, vdot_r, omegadot_r)``.

    ``gains``: :class:`~toolbox.model.scenario.Gains` or mapping (``k1, k2, k3``; ``K4``, ``kd``,
    ``Gamma`` for the closed loops).  Not needed for ``loop="error"``.  ``params``:
    :class:`~toolbox.model.scenario.RobotParams` or mapping (``m, I, R, r, d``).
    """
    problems: list[str] = []
    if loop not in LOOPS:
        problems.append(f"unknown loop {loop!r}; valid: {', '.join(LOOPS)}")
    if robust not in ROBUST_VARIANTS:
        extra = " (sign(e_c) is not differentiable at e_c = 0; linearise 'tanh' instead)" if robust == "sign" else ""
        problems.append(f"unknown robust variant {robust!r}; valid: {', '.join(ROBUST_VARIANTS)}{extra}")
    if not isinstance(epsilon, (int, float)) or not math.isfinite(epsilon) or epsilon <= 0:
        problems.append(f"epsilon must be a finite number > 0, got {epsilon!r}")
    ref, ref_problems = _reference_point(v_r, omega_r, vdot_r, omegadot_r)
    problems += ref_problems
    if params is None:
        problems.append("params are required (m, I, R, r, d)")
    if gains is None and loop != "error":
        problems.append(f"gains are required for loop {loop!r}")
    if problems:
        raise UsageError(problems)
    p = params_vector(params, model)
    g = gains_vector(gains if gains is not None else {"k1": 1.0, "k2": 1.0, "k3": 1.0}, model)
    sw = np.array([sigma_W, 1.0 if robust == "tanh" else 0.0, kappa, epsilon], dtype=float)
    fn = _function(model, loop)[0]
    states, inputs = signal_names(loop, model)
    n, m = len(states), len(inputs)
    x0 = np.asarray(fn(np.zeros(n), np.zeros(m), ref, p, g, sw)[3]).reshape(-1)
    f, A, B, _ = fn(x0, np.zeros(m), ref, p, g, sw)
    settings = {"gains": dict(zip(["k1", "k2", "k3", "k4_1", "k4_2", "kd_1", "kd_2"], g[:7].tolist())),
                "params": dict(zip(_function(model, "error")[1]["params"], p.tolist())),
                "robust": robust, "epsilon": float(epsilon), "kappa": float(kappa), "sigma_W": float(sigma_W)}
    if loop == "error":
        settings.pop("gains")
    return Linearization(
        loop=loop, model=model, A=np.array(A, dtype=float), B=np.array(B, dtype=float),
        f0=np.asarray(f, dtype=float).reshape(-1), x0=x0, states=states, inputs=inputs,
        point=dict(zip(REFERENCE_INPUTS, ref.tolist())), t=t, settings=settings,
    )


def evaluate(loop: str = "kinematic", *, x, u, v_r: float, omega_r: float = 0.0, vdot_r: float = 0.0,
             omegadot_r: float = 0.0, gains: Any = None, params: Any = None, model: str = "paper",
             robust: str = "none", epsilon: float = 0.05, kappa: float = 1.0,
             sigma_W: float = 1.0) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """``(f, A, B)`` of ``loop`` at any state ``x`` and input ``u`` (not only the reference):
    the nonlinear right-hand side and its exact Jacobians.  For checks against finite
    differences and for simulating the error system."""
    _check_choice("loop", loop, LOOPS)
    _check_choice("robust variant", robust, ROBUST_VARIANTS)
    p = params_vector(params, model)
    g = gains_vector(gains if gains is not None else {"k1": 1.0, "k2": 1.0, "k3": 1.0}, model)
    sw = np.array([sigma_W, 1.0 if robust == "tanh" else 0.0, kappa, epsilon], dtype=float)
    ref = np.array([v_r, omega_r, vdot_r, omegadot_r], dtype=float)
    f, A, B, _ = _function(model, loop)[0](np.asarray(x, float), np.asarray(u, float), ref, p, g, sw)
    return np.asarray(f, dtype=float).reshape(-1), np.array(A, dtype=float), np.array(B, dtype=float)


def nonlinear_rhs(loop: str = "kinematic", **kwargs) -> np.ndarray:
    """The nonlinear right-hand side ``f(x, u)`` of ``loop`` (keywords of :func:`evaluate`)."""
    return evaluate(loop, **kwargs)[0]


def linearize_scenario(scenario: Any, loop: str = "closed", *, times: Sequence[float] | None = None,
                       gains: Any = None, model: str = "paper", robust: str = "none",
                       epsilon: float = 0.05, kappa: float = 1.0, sigma_W: float = 1.0) -> list[Linearization]:
    """Linearisations of ``loop`` along ``scenario``'s reference at ``times`` (default: ``t = 0``
    only when the reference's ``v_r, omega_r`` are constant, else 8 samples over the first lap).

    ``scenario`` is a :class:`~toolbox.model.scenario.Scenario` or a scenario name; ``gains``
    defaults to the scenario's.  The physical parameters are the scenario's nominal ones
    (before any payload change).
    """
    if isinstance(scenario, str):
        from toolbox.model.scenario import load_scenario

        scenario = load_scenario(scenario)
    ref = scenario.reference
    if times is None:
        times = default_times(scenario)
    times = [float(t) for t in np.atleast_1d(np.asarray(times, dtype=float))]
    rows = ref.sample(np.asarray(times))
    out = []
    for t, row in zip(times, rows):
        out.append(linearize(loop, v_r=float(row[3]), omega_r=float(row[4]), vdot_r=float(row[5]),
                             omegadot_r=float(row[6]), gains=gains if gains is not None else scenario.gains,
                             params=scenario_parameter_values(model, scenario), model=model, robust=robust,
                             epsilon=epsilon,
                             kappa=kappa, sigma_W=sigma_W, t=t))
    return out


def reference_is_constant(scenario: Any, n: int = 64, tol: float = 1e-9) -> bool:
    """True when ``v_r`` and ``omega_r`` are constant over the run (line, circle)."""
    t = np.linspace(0.0, scenario.t_final, n)
    s = scenario.reference.sample(t)
    return bool(np.ptp(s[:, 3]) <= tol * (1 + abs(s[0, 3])) and np.ptp(s[:, 4]) <= tol * (1 + abs(s[0, 4])))


def lap_time(scenario: Any) -> float:
    lap = getattr(scenario.reference, "lap_time", None)
    lap = lap() if callable(lap) else lap
    return float(lap) if lap else float(scenario.t_final)


def default_times(scenario: Any, n: int = 8) -> list[float]:
    if reference_is_constant(scenario):
        return [0.0]
    return list(np.linspace(0.0, lap_time(scenario), n, endpoint=False))


def damping_table(lin: Linearization) -> list[dict]:
    """JSON-able rows ``{re, im, wn, zeta}`` of :meth:`Linearization.damp`."""
    return [{"re": r["pole"].real, "im": r["pole"].imag, "wn": r["wn"], "zeta": r["zeta"]} for r in lin.damp()]


def mbar(params: Any, model: str = "paper") -> np.ndarray:
    """The nominal reduced inertia ``Mbar`` (2x2) at ``params``: the closed loop's disturbance
    input block is ``d e_c_dot / d taud = Mbar^{-1}`` exactly, so ``Mbar`` is its inverse (the
    gains do not enter it)."""
    lin = linearize("closed", v_r=1.0, gains={"k1": 1.0, "k2": 1.0, "k3": 1.0, "K4": [1.0, 1.0]},
                    params=params, model=model)
    return np.linalg.inv(lin.B[3:5, :])


# --------------------------------------------------------------------------- summaries (for reports)


def summarize(lin: Linearization) -> dict:
    """JSON-able summary: poles with natural frequency and damping (``control.damp``)."""
    rows = damping_table(lin)
    return {
        "loop": lin.loop, "t": lin.t, "point": dict(lin.point), "states": list(lin.states),
        "poles": rows, "stable": lin.stable, "equilibrium": lin.is_equilibrium,
        "max_real": max(r["re"] for r in rows), "min_zeta": min(r["zeta"] for r in rows),
        "wn_range": [min(r["wn"] for r in rows), max(r["wn"] for r in rows)],
    }


def lap_extremes(scenario: Any, loop: str, *, n: int = 200, **kwargs) -> dict:
    """Frozen-time pole statistics of ``loop`` over one lap of ``scenario``'s reference."""
    times = np.linspace(0.0, lap_time(scenario), n, endpoint=False)
    lins = linearize_scenario(scenario, loop, times=times, **kwargs)
    max_re = np.array([lin.poles.real.max() for lin in lins])
    rows = [damping_table(lin) for lin in lins]
    zeta = np.array([min(r["zeta"] for r in rr) for rr in rows])
    wn = np.array([[r["wn"] for r in rr] for rr in rows])
    return {
        "loop": loop, "samples": int(n), "lap_time": lap_time(scenario),
        "max_real": float(max_re.max()), "t_at_max_real": float(times[int(np.argmax(max_re))]),
        "min_real_of_slowest": float(max_re.min()),
        "min_zeta": float(zeta.min()), "t_at_min_zeta": float(times[int(np.argmin(zeta))]),
        "wn_min": float(wn.min()), "wn_max": float(wn.max()),
        "all_stable": bool(np.all(max_re < 0)),
    }


def scenario_poles(scenario: Any, *, loops: Sequence[str] = ("kinematic", "closed"),
                   robust: Sequence[str] = ("none", "tanh"), epsilon: float = 0.05, gains: Any = None,
                   n_samples: int = 8, n_lap: int = 200, model: str = "paper") -> dict:
    """Poles / damping of the linearised loops of one scenario (with its gains unless ``gains``):
    one point for a constant reference, ``n_samples`` points and lap extremes otherwise."""
    if isinstance(scenario, str):
        from toolbox.model.scenario import load_scenario

        scenario = load_scenario(scenario)
    constant = reference_is_constant(scenario)
    times = [0.0] if constant else list(np.linspace(0.0, lap_time(scenario), n_samples, endpoint=False))
    g = gains if gains is not None else scenario.gains
    out = {"scenario": scenario.name, "constant_reference": constant,
           "gains": {"k1": _get(g, "k1"), "k2": _get(g, "k2"), "k3": _get(g, "k3"),
                     "K4": list(_get(g, "K4") or []), "kd": list(_get(g, "kd") or [])},
           "params": scenario_parameter_values(model, scenario),
           "epsilon": epsilon, "loops": {}}
    for loop in loops:
        variants = robust if loop.startswith("closed") else ("none",)
        for rb in variants:
            label = loop if not loop.startswith("closed") else f"{loop}/{rb}"
            lins = linearize_scenario(scenario, loop, times=times, gains=g, model=model, robust=rb,
                                      epsilon=epsilon)
            entry = {"loop": loop, "robust": rb if loop.startswith("closed") else None,
                     "samples": [summarize(lin) for lin in lins]}
            if not constant:
                entry["lap"] = lap_extremes(scenario, loop, n=n_lap, gains=g, model=model, robust=rb,
                                            epsilon=epsilon)
            out["loops"][label] = entry
    return out
