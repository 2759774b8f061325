"""The generated functions of a robot model: CasADi functions named ``<model>_<purpose>``.

Contract
--------
For every model of :func:`derivation.models.registry` (``'paper'``, ``'com'``,
``'paper-wheels'``; a ``-`` in the name becomes ``_`` in function names) this module
provides the functions of :data:`PURPOSES`, each with named inputs and outputs.
Everything numeric that may change between runs -- gains, physical parameters,
switches of the control law, the boundary layer epsilon -- is an *input*, never
a constant, so one compiled function serves every scenario.

Sizes: ``nq`` coordinates (3, or 5 with the wheel angles), ``p`` network weights
(the length of the model's ``phi``), ``npar`` physical parameters
(:attr:`ModelInfo.parameters`, e.g. ``m, I, d, R, r``), ``k`` constraints.
Vector layouts shared by all functions:

``ref``       ``[x_r, y_r, theta_r, v_r, omega_r, vdot_r, omegadot_r]`` (7)
``gains``     ``[k1, k2, k3, k4_1, k4_2, kd_1, kd_2, gamma_1 .. gamma_p]`` (7 + p)
``switches``  ``[sigma_W, rho_sign, rho_tanh, kappa, epsilon]`` (5)
``params``    the model's physical parameters in :attr:`ModelInfo.parameters` order
``taud``      the reduced-space disturbance ``tau_bar_d`` (2), e.g. Coulomb friction (39)

==============  =====================================================  ==========================================
purpose         inputs                                                 outputs
==============  =====================================================  ==========================================
``plant``       q, nu, tau, params, taud                               qdot = S nu, nudot = Mbar^-1 (Bbar tau -
                                                                       Cbar nu - taud)
``plant_full``  q, qdot, tau, params, taud                             qddot, lambda: ``M qdd + C qd = B tau -
                                                                       A^T lambda - tau_d`` with ``A qdd + Adot qd
                                                                       = 0``; ``tau_d = V^T taud``
``kinematics``  q, nu, qdot, params                                    S nu, V qdot (= nu), A qdot (constraint)
``tracking``    q, nu, ref, gains, params                              e (19), vc (21), vc_dot (closed form)
``nn``          q, nu, W, ref, gains, switches, params                 tau (wheels), Wdot, vc, ec
``nn_literal``  q, nu, W, ref, gains, params                           tau, Wdot, vc, ec -- (25), (26), (29), (38)
                                                                       as printed
``nominal``     q, nu, vc, vc_dot, params                              taubar = Mbar vc_dot + Cbar(q, nu) vc
``wheels``      q, taubar, params                                      tau = Bbar^-1 taubar
``lyapunov``    q, nu, W, ref, params, gains, switches, taud           L (31), L_dot (exact, along the closed loop
                                                                       of the derived law on this model)
``fierro_lewis  q, nu, W, ref, gains, settings, params                 tau (wheels), Wdot, vc, ec -- Fierro & Lewis
_h<n_h>``                                                              (1998), n_h hidden units (below)
==============  =====================================================  ==========================================

``fierro_lewis_h<n_h>`` (:func:`fierro_lewis_purpose`; :data:`SIZED_PURPOSES`): the two-layer
network law of :mod:`derivation.fierro_lewis` (its ``tau_bar``, ``W_dot``, ``V_dot``, taken as
derived, on the intermediates ``e``, ``v_c``, ``e_c``, ``vdot_c``), with ``n_h`` hidden units.
``n_h`` is structural (it is in the purpose, hence in the name and the cache key); everything
else is an input: ``W`` = the derivation's weight layout (W (n_h x 2) row-major, then V
(7 x n_h) row-major, 9 n_h entries), ``gains`` the shared layout (k1..k3 of v_c, K4; kd and
gamma unused), ``settings`` = ``[K_Z, Z_B, kappa_e, kappa, F_1..F_n_h, G_1..G_7]``
(:data:`FL_SETTING_NAMES`; F, G the diagonals of the tuning gains).  Outputs as ``nn``:
``tau = Bbar^-1 tau_bar``, ``Wdot`` (all 9 n_h weight rates, same layout), ``vc``, ``ec``.

How the expressions are composed.  The control laws of the derivation are written
in error coordinates; the functions evaluate the intermediates ``e = e_M(q, q_r)``,
``v_c(e)``, ``e_c = v_c - nu``, ``vdot_c`` and ``Y_c = Y(v_c, vdot_c)`` once and build
the outputs on them (CasADi composition instead of SymPy substitution and expansion:
the ``nn`` law is 187 instead of 345 instructions).  The ``nn`` law is taken in its
structure ``tau_bar = Y_c W + K4 e_c - gamma``, ``Wdot = sigma_W Gamma Y_c^T e_c`` only
after SymPy proves it identical to the derivation's ``tau_bar`` and ``learning_law``
(expanded difference zero); otherwise the derivation's expressions are used as they
are.  The tests compare every function with the derivation's own expressions in the
state, through SymPy's ``lambdify``.

``S, V``: the velocity basis and the velocity definitions of the derivation
(``V S = 1``, ``A S = 0``); ``tau_d = V^T taud`` is the generalized force whose
reduced form ``S^T tau_d`` is ``taud``, so the full and the reduced plant see the
same disturbance.

Access: :func:`compiled` (a compiled ``External``, through the content-hashed
:class:`~toolbox.codegen.cache.FunctionCache`), :func:`symbolic` (the SX
Function, for composing larger functions such as the simulation step), and
:func:`model_info` (sizes and names).  :func:`expressions` gives the SymPy
expressions the functions are made of (used by the backend tests).

Models.  ``model`` is a registry name (``'paper'``...), the handle of a registered user
model (:func:`toolbox.codegen.keys.register_model`, ``'<name>@<digest>'``; what
:func:`toolbox.model.loader.resolve_model` returns) or a
:class:`derivation.model.RobotModel` (e.g. a model factory's product in a test or a
user's own file); function names use the name as a C identifier (:func:`_ident`).

Build path and cache key.  SymPy and :mod:`derivation` are imported only inside
the build callables.  The key of ``<model>_<purpose>`` is
:func:`toolbox.codegen.keys.function_key` (the model's canonical form, the derivation
and codegen sources, casadi's version, the compile flags, the purpose): a model
changed under the same name gets new keys.  Every file is verified against its
entry's manifest before use (:mod:`toolbox.codegen.cache`).  Warm path: every entry
is in the cache (``.so``, ``.casadi``, the model's ``<model>_info_<key>.json`` and its
name's ``model_<name>_<hash>.json``), nothing imports SymPy.
"""
from __future__ import annotations

import re
from dataclasses import asdict, dataclass
from pathlib import Path

import casadi as ca

from toolbox.codegen import keys
from toolbox.codegen.cache import FunctionCache, default_cache_dir

__all__ = [
    "PURPOSES", "EXTRA_PARAM_DEFAULTS", "ModelInfo", "model_names", "function_name", "function_key",
    "model_info", "compiled", "symbolic", "expressions", "default_cache", "source_digest",
    "GAIN_NAMES", "SWITCH_NAMES", "REFERENCE_NAMES", "SIZED_PURPOSES", "FL_SETTING_NAMES", "fierro_lewis_purpose",
]

REPO = Path(__file__).resolve().parents[2]

PURPOSES = ("plant", "plant_full", "kinematics", "tracking", "nn", "nn_literal", "nominal", "wheels",
            "lyapunov")
#: purposes with a structural size in their name: ``fierro_lewis_h<n_h>`` (:func:`fierro_lewis_purpose`)
SIZED_PURPOSES = ("fierro_lewis",)
_SIZED = re.compile(r"fierro_lewis_h([1-9][0-9]{0,3})")
#: the scalar head of the Fierro & Lewis law's ``settings`` input (then F_1..F_n_h, G_1..G_7)
FL_SETTING_NAMES = ("K_Z", "Z_B", "kappa_e", "kappa")

#: Known model names (checked against the derivation's registry by the tests); an
#: unknown name is looked up in the registry (which imports SymPy) before failing.
_KNOWN_MODELS = ("paper", "com", "paper-wheels")

REFERENCE_NAMES = ("x_r", "y_r", "theta_r", "v_r", "omega_r", "vdot_r", "omegadot_r")
SWITCH_NAMES = ("sigma_W", "rho_sign", "rho_tanh", "kappa", "epsilon")
GAIN_NAMES = ("k1", "k2", "k3", "k4_1", "k4_2", "kd_1", "kd_2")  # then gamma_1 .. gamma_p

#: Values of physical parameters that the scenario files do not give (a model
#: extension's parameters).  Choice: I_w = 1.25e-3 kg m^2 is a 1 kg uniform disc
#: of the scenarios' wheel radius r = 0.05 m (1/2 m r^2).
EXTRA_PARAM_DEFAULTS = {"I_w": 1.25e-3}


@dataclass(frozen=True)
class ModelInfo:
    """Sizes and names of a model's generated functions (JSON-able)."""

    model: str
    coordinates: tuple[str, ...]
    parameters: tuple[str, ...]
    weights: tuple[str, ...]
    phi: tuple[str, ...]  # the parameter combinations the weights estimate
    n_constraints: int
    gains: tuple[str, ...]

    @property
    def nq(self) -> int:
        return len(self.coordinates)

    @property
    def n_weights(self) -> int:
        return len(self.weights)

    @property
    def n_params(self) -> int:
        return len(self.parameters)

    @property
    def n_gains(self) -> int:
        return len(self.gains)


# --------------------------------------------------------------------------- names and keys


def model_names() -> tuple[str, ...]:
    """The registry's model names and the handles of the user models registered in this
    process (:func:`toolbox.codegen.keys.register_model`)."""
    return _KNOWN_MODELS + tuple(keys._REGISTERED)


def _ident(model) -> str:
    """The model's name as a C / CasADi identifier (:func:`toolbox.core.names.identifier`):
    every character other than a letter, a digit or ``_`` becomes ``_`` (``paper-wheels`` ->
    ``paper_wheels``; a user model's handle ``pioneer@1a2b..`` -> ``pioneer_1a2b..``), a
    leading non-letter gets a ``m_`` prefix; a name that would still not be valid (unicode,
    shell characters, ``../``, empty, too long) gets a digest suffix instead."""
    from toolbox.core.names import identifier  # noqa: PLC0415

    return identifier(keys.model_name(model))


def fierro_lewis_purpose(n_h: int) -> str:
    """The purpose of the Fierro & Lewis law with ``n_h`` hidden units: ``fierro_lewis_h<n_h>``."""
    if isinstance(n_h, bool) or not isinstance(n_h, int) or not 1 <= n_h <= 9999:
        raise ValueError(f"hidden-layer size must be an integer in 1..9999, got {n_h!r}")
    return f"fierro_lewis_h{n_h}"


def _known_purpose(purpose) -> bool:
    return purpose in PURPOSES or (isinstance(purpose, str) and _SIZED.fullmatch(purpose) is not None)


def function_name(model, purpose: str) -> str:
    """``<model>_<purpose>`` with ``-`` replaced by ``_``."""
    return f"{_ident(model)}_{purpose}"


def source_digest() -> str:
    """Hash of every source the generated functions depend on (and the casadi version)."""
    return keys.source_digest()


def function_key(model, purpose: str, cache: FunctionCache | None = None) -> str:
    """The content key of ``<model>_<purpose>`` (:func:`toolbox.codegen.keys.function_key`
    with the compile flags of ``cache``)."""
    cache = _cache(cache)
    return keys.function_key(model, purpose, cflags=cache.cflags, store=cache.store)


def _check(model, purpose: str | None = None) -> None:
    problems = []
    if isinstance(model, str):
        if model not in _KNOWN_MODELS and not keys.is_registered(model):
            from derivation.models import registry  # cold path: an unknown or new model

            if model not in registry():
                problems.append(f"unknown model {model!r}; valid: {', '.join(sorted(registry()))}")
    elif not all(hasattr(model, a) for a in ("name", "coordinates", "bodies", "inputs", "constraints")):
        problems.append(f"model must be a model name or a derivation.model.RobotModel, got {type(model).__name__}")
    if purpose is not None and not _known_purpose(purpose):
        problems.append(f"unknown purpose {purpose!r}; valid: {', '.join(PURPOSES)}, fierro_lewis_h<n_h>")
    if problems:
        raise ValueError("; ".join(problems))


_CACHES: dict[str, FunctionCache] = {}


def default_cache() -> FunctionCache:
    """One cache per process and directory: ``$NHBOT_CACHE`` (read at each call) or ``.cache/functions``."""
    directory = str(default_cache_dir())
    if directory not in _CACHES:
        _CACHES[directory] = FunctionCache(directory)
    return _CACHES[directory]


def _cache(cache: FunctionCache | None) -> FunctionCache:
    return default_cache() if cache is None else cache


# --------------------------------------------------------------------------- public access


def model_info(model, cache: FunctionCache | None = None) -> ModelInfo:
    """Sizes and names for ``model`` (from a verified JSON entry in the cache; derived on a miss)."""
    _check(model)
    cache = _cache(cache)
    key = function_key(model, "info", cache)
    name = f"{_ident(model)}_info"
    memo = (str(cache.directory), name, key)
    hit = _INFO_MEMO.get(memo)
    if hit is not None:
        return hit
    data = cache.read_json(name, key)
    info = None
    if isinstance(data, dict):
        try:
            info = ModelInfo(**{k: tuple(v) if isinstance(v, list) else v for k, v in data.items()})
        except TypeError:
            info = None  # a document of another layout: derive again
    if info is None:
        info = _derive_info(model)
        cache.write_json(name, key, asdict(info), inputs={"model_sha256": keys.model_digest(model, cache.store)})
    _INFO_MEMO[memo] = info
    return info


#: ModelInfo by (cache directory, name, content key): the JSON is read once per process
_INFO_MEMO: dict[tuple[str, str, str], ModelInfo] = {}


def _inputs(model, purpose: str, cache: FunctionCache) -> dict:
    return {"model": keys.model_name(model), "model_sha256": keys.model_digest(model, cache.store),
            "sources": keys.source_digest(), "purpose": purpose}


def compiled(model, purpose: str, cache: FunctionCache | None = None) -> ca.Function:
    """The compiled function ``<model>_<purpose>`` (the VM Function without a compiler)."""
    _check(model, purpose)
    cache = _cache(cache)
    name = function_name(model, purpose)
    return cache.get(name, function_key(model, purpose, cache), lambda: _build(model, purpose),
                     inputs=_inputs(model, purpose, cache))


def symbolic(model, purpose: str, cache: FunctionCache | None = None) -> ca.Function:
    """The SX Function ``<model>_<purpose>`` (read from the cache's verified ``.casadi``
    file, or built).

    Calling it on SX arguments inlines its expressions (used to compose the
    simulation step)."""
    _check(model, purpose)
    cache = _cache(cache)
    return cache.load_function(function_name(model, purpose), function_key(model, purpose, cache),
                               lambda: _build(model, purpose), inputs=_inputs(model, purpose, cache))


def expressions(model, purpose: str):
    """``(inputs, outputs)``: lists of ``(name, list of SymPy symbols)`` and
    ``(name, SymPy Matrix)`` that the function ``<model>_<purpose>`` is made of.
    Imports SymPy (cold path only)."""
    _check(model, purpose)
    inputs, defs, outputs = _expressions(model, purpose)
    return inputs, [(name, _substitute(defs, expr)) for name, expr in outputs]


# --------------------------------------------------------------------------- build path (SymPy)


_DERIVED: dict[str, object] = {}


def _robot_model(model):
    """The RobotModel of a name (the registry's factory) or the model itself."""
    if not isinstance(model, str):
        return model
    if keys.is_registered(model):
        return keys.registered_model(model)
    if model not in _ROBOTS:
        from derivation.models import registry

        _ROBOTS[model] = registry()[model]()
    return _ROBOTS[model]


_ROBOTS: dict[str, object] = {}


def _derivation(model):
    """``derive()`` of the model, memoised on its canonical form (not on its name)."""
    robot = _robot_model(model)
    digest = keys.model_digest(robot)
    if digest not in _DERIVED:
        from derivation.derive import derive

        _DERIVED[digest] = derive(robot)
    return _DERIVED[digest]


def _derive_info(model) -> ModelInfo:
    D = _derivation(model)
    p = D.control.n_weights
    return ModelInfo(
        model=keys.model_name(model),
        coordinates=tuple(str(s) for s in D.model.q),
        parameters=tuple(str(s) for s in D.model.parameters),
        weights=tuple(str(w) for w in D.control.W),
        phi=tuple(str(e) for e in D.regressor.phi),
        n_constraints=D.dynamics.A.rows,
        gains=(*GAIN_NAMES, *(f"gamma_{i + 1}" for i in range(p))),
    )


def _symbols(D):
    """The SymPy symbols of the shared vector layouts, for model ``D``."""
    from derivation import symbols as S

    c = D.control
    return {
        "q": list(D.model.q),
        "qdot": list(D.model.qdot),
        "nu": list(D.model.nu),
        "tau": list(S.tau),
        "params": list(D.model.parameters),
        "taud": list(S.tau_d_bar),
        "ref": list(S.REFERENCE),
        "W": list(c.W),
        "gains": [S.k1, S.k2, S.k3, S.k4_1, S.k4_2, S.kd_1, S.kd_2, *c.Gamma.diagonal()],
        "switches": [S.sigma_W, S.rho_sign, S.rho_tanh, S.kappa, S.eps],
    }


def _error_definitions(D, with_velocity=True, with_phitilde=False):
    """The error coordinates as intermediate definitions, in evaluation order:
    ``e = e_M(q, q_r)`` (19), then ``e_c = v_c(e) - nu`` (22), then ``phitilde = phi - W``.

    The control-law expressions of the derivation are written in these
    coordinates; composing them in CasADi (instead of substituting in SymPy and
    expanding) keeps the generated code small: e, sin e3, v_c ... are computed once."""
    from derivation import symbols as S

    defs = [(e, D.tracking.errors_from_state[e]) for e in S.e_M]
    if with_velocity:
        vc = D.tracking.vc
        defs += [(S.e4, vc[0] - S.v), (S.e5, vc[1] - S.omega)]
    if with_phitilde:
        c = D.control
        defs += list(zip(c.phi_tilde, [ph - w for ph, w in zip(D.regressor.phi, c.W)]))
    return defs


def _substitute(defs, expr):
    """``expr`` with the intermediate definitions substituted (last defined first)."""
    import sympy as sp

    expr = sp.Matrix(expr)
    for sym, value in reversed(defs):
        expr = expr.xreplace({sym: value})
    return expr


def _command_definitions(D):
    """Intermediates of the torque laws: ``v_c`` (21), ``vdot_c`` (closed form) as symbols
    ``vc_i``, ``vcdot_i``, and ``Y_c = Y(v_c, vdot_c)`` in terms of them (shared by the
    torque law and the learning law, so it is computed once)."""
    import sympy as sp

    from derivation import symbols as S

    vc_s = sp.Matrix(sp.symbols("vc_1 vc_2", real=True))
    vcd_s = sp.Matrix(sp.symbols("vcdot_1 vcdot_2", real=True))
    defs = [(e, D.tracking.errors_from_state[e]) for e in S.e_M]
    defs += list(zip(vc_s, D.tracking.vc))
    defs += [(S.e4, vc_s[0] - S.v), (S.e5, vc_s[1] - S.omega)]
    defs += list(zip(vcd_s, D.tracking.vc_dot))
    Y_c = D.regressor.Y.xreplace({S.v: vc_s[0], S.omega: vc_s[1], S.vdot: vcd_s[0], S.omegadot: vcd_s[1]})
    return defs, Y_c, vc_s


def _same(defs, a, b) -> bool:
    """True when ``a`` (in intermediates) equals ``b`` (in the state) after substitution."""
    import sympy as sp

    diff = (_substitute(defs, a) - sp.Matrix(b)).applyfunc(sp.expand)
    return all(entry == 0 for entry in diff)


def _nn_law(D):
    """The derived law in its own structure: ``tau_bar = Y_c W + K4 e_c - gamma``
    (derivation.control) and ``Wdot = sigma_W Gamma Y_c^T e_c``.  Each is used only
    if it equals the derivation's expression in the state (``tau_bar_state``,
    ``learning_law_state``) identically; otherwise the derivation's expanded
    expression is used as is."""
    import sympy as sp

    from derivation import symbols as S

    defs, Y_c, _ = _command_definitions(D)
    c = D.control
    e_c = sp.Matrix(S.e_c)
    tau_bar = Y_c * c.W + S.K4 * e_c - D.quantities["gamma"]
    Wdot = S.sigma_W * c.Gamma * Y_c.T * e_c
    state_defs = _error_definitions(D)
    if not _same(defs, tau_bar, _substitute(state_defs, D.quantities["tau_bar"])):
        tau_bar = D.quantities["tau_bar"]
    if not _same(defs, Wdot, _substitute(state_defs, D.quantities["learning_law"])):
        Wdot = D.quantities["learning_law"]
    return defs, tau_bar, Wdot


def _literal_law(D):
    """(25), (26), (29), (38) exactly as printed, over the derivation's matrices;
    returns ``(intermediates, tau_bar, Wdot)``.

    * (26) ``tau_NN = Y(v_c, vdot_c) W`` with the model's derived regressor at the
      command (for the 'paper' model it is the printed Y of (17));
    * (29) ``gamma = -k_d - e'_c`` with ``k_d`` "a diagonal matrix" minus a vector is
      not defined; the most literal runnable reading takes ``-diag(k_d)`` as the
      vector ``-[kd_1, kd_2]`` (a constant torque bias), ``e'_c = [e4, k1 e5 / (k3 k3 v_r)]``;
    * (25) ``tau_bar = tau_NN + k_4 e_c - gamma``; (38) ``Wdot = -Gamma Y^T e_c``.
    """
    import dataclasses

    import sympy as sp

    from derivation import printed
    from derivation import symbols as S

    c = D.control
    defs, Y_c, _ = _command_definitions(D)
    P = dataclasses.replace(printed.PLACEHOLDERS, Yc=Y_c, W=c.W, Gamma=c.Gamma,
                            e_c=sp.Matrix(S.e_c), k4=sp.Matrix(S.K4), k_d=sp.Matrix([S.kd_1, S.kd_2]))
    tau_nn = sp.Matrix(printed.entry("(26)", "tau_NN").printed(P))
    gamma = sp.Matrix(printed.entry("(29)", "gamma").printed(P))
    P = dataclasses.replace(P, tau_NN=tau_nn, gamma=gamma)
    tau_bar = sp.Matrix(printed.entry("(25)", "tau_bar").printed(P))
    Wdot = sp.Matrix(printed.entry("(38)", "Wdot").printed(P))
    return defs, tau_bar, Wdot


_FL_MEMO: dict[tuple[str, int], object] = {}


def _fierro_lewis(model, n_h: int):
    """``derivation.fierro_lewis.derive_fierro_lewis`` on the model's Dynamics and Tracking
    stages (memoised per model digest and n_h; ~3 s for n_h = 10, the proof included)."""
    from derivation.fierro_lewis import derive_fierro_lewis, proof_holds

    key = (keys.model_digest(_robot_model(model)), n_h)
    if key not in _FL_MEMO:
        D = _derivation(model)
        fl = derive_fierro_lewis(D.dynamics, D.tracking, n_h)
        if not proof_holds(fl):  # pragma: no cover - the derivation's own check
            raise ValueError(f"{keys.model_name(model)}: the Fierro & Lewis Lyapunov cross terms do not cancel")
        _FL_MEMO[key] = fl
    return _FL_MEMO[key]


def _fierro_lewis_structured(fl):
    """The Fierro & Lewis law in its own structure, on intermediates computed once per
    evaluation: ``z = V^T x``, ``s = sigma(z)``, ``s' = s (1 - s)``, ``a = s - s' z``,
    ``||e_c||``, ``kappa_e ||e_c||``, ``||Z||_F``, ``b = s' (W e_c)``; then
    ``tau_bar = W^T s + K4 e_c - gamma`` (the derivation's :func:`torque_law`, :func:`robust_term`),
    ``Wdot_ij = F_i (a_i e_j - kappa_e ||e_c|| W_ij)``, ``Vdot_ki = G_k (x_k b_i - kappa_e ||e_c|| V_ki)``.

    Returns ``(intermediates, tau_bar, weight rates)`` when SymPy proves them identical to the
    derivation's ``tau_bar``, ``W_dot``, ``V_dot`` (both sides as polynomials in the sigmoid
    outputs and the two norms: the difference expands to zero), else None (the derivation's
    expressions are then used as they are).  About half the instructions of the expanded form
    (n_h = 10: the step of the closed loop 7560 -> ~4000)."""
    import sympy as sp

    from derivation import fierro_lewis as FLd
    from derivation import symbols as S

    n_h, W, V, F, G = fl.n_h, fl.W, fl.V, fl.F, fl.G
    x = fl.x
    e_c = sp.Matrix(S.e_c)
    z = sp.Matrix(sp.symbols(f"flz_1:{n_h + 1}", real=True))
    sg = sp.Matrix(sp.symbols(f"fls_1:{n_h + 1}", real=True))
    ds = sp.Matrix(sp.symbols(f"flds_1:{n_h + 1}", real=True))
    a = sp.Matrix(sp.symbols(f"fla_1:{n_h + 1}", real=True))
    b = sp.Matrix(sp.symbols(f"flb_1:{n_h + 1}", real=True))
    nec, ke, nZ = sp.symbols("fl_norm_ec fl_ke fl_norm_Z", nonnegative=True)
    zx = V.T * x
    norm_ec = sp.sqrt(S.e4**2 + S.e5**2)
    norm_Z = sp.sqrt(sum((w**2 for w in (*W, *V)), sp.Integer(0)))
    defs = [*zip(z, zx), *zip(sg, z.applyfunc(FLd.sigmoid)), *zip(ds, [si * (1 - si) for si in sg]),
            *zip(a, [sg[i] - ds[i] * z[i] for i in range(n_h)]), (nec, norm_ec), (ke, FLd.kappa_e * nec),
            (nZ, norm_Z), *zip(b, [ds[i] * (W[i, 0] * S.e4 + W[i, 1] * S.e5) for i in range(n_h)])]
    tau_bar = FLd.torque_law(sg, W, e_c, FLd.robust_term(e_c, nZ, fl.c_kin))
    W_dot = sp.Matrix(n_h, 2, lambda i, j: F[i, i] * (a[i] * e_c[j] - ke * W[i, j]))
    V_dot = sp.Matrix(FLd.N_IN, n_h, lambda k, i: G[k, k] * (x[k] * b[i] - ke * V[k, i]))
    # the proof: both sides in the atoms s_i, ||e_c||, ||Z||_F (the rest is polynomial)
    atoms = {**{fl.sigma[i]: sg[i] for i in range(n_h)}, norm_ec: nec, norm_Z: nZ}
    poly = {z[i]: zx[i] for i in range(n_h)}
    poly.update({ds[i]: sg[i] * (1 - sg[i]) for i in range(n_h)})
    poly.update({a[i]: sg[i] - sg[i] * (1 - sg[i]) * zx[i] for i in range(n_h)})
    poly.update({b[i]: sg[i] * (1 - sg[i]) * (W[i, 0] * S.e4 + W[i, 1] * S.e5) for i in range(n_h)})
    poly[ke] = FLd.kappa_e * nec
    mine = [*tau_bar, *FLd.flat(W_dot, V_dot)]
    theirs = [*fl.tau_bar, *fl.weight_rates]
    for m_expr, t_expr in zip(mine, theirs):
        t_expr = t_expr.xreplace(atoms)
        if t_expr.has(sp.exp) or any(p.exp == sp.Rational(1, 2) for p in t_expr.atoms(sp.Pow)):
            return None  # the derivation's expression is not in these atoms: use it as it is
        if sp.expand(m_expr.xreplace(poly) - t_expr) != 0:
            return None
    return defs, tau_bar, FLd.flat(W_dot, V_dot)


def _fierro_lewis_law(model, D, n_h: int):
    """``(inputs, intermediates, outputs)`` of ``fierro_lewis_h<n_h>``: the derivation's
    ``tau_bar``, ``W_dot``, ``V_dot`` (in e, e_c, vc, vcdot, nu, weights, gains) on the
    intermediates of :func:`_command_definitions` (the same vc_i, vcdot_i symbols), in the
    structure of :func:`_fierro_lewis_structured` when proved identical, else as derived."""
    import sympy as sp

    from derivation import fierro_lewis as FLd
    from derivation import symbols as S

    fl = _fierro_lewis(model, n_h)
    defs, _, vc_s = _command_definitions(D)
    if list(vc_s) != list(FLd.VC):  # pragma: no cover - one set of symbols by construction
        raise ValueError("the Fierro & Lewis stage and the code generator name v_c differently")
    sym = _symbols(D)
    settings = [FLd.K_Z, FLd.Z_B, FLd.kappa_e, S.kappa, *fl.F.diagonal(), *fl.G.diagonal()]
    inputs = [("q", sym["q"]), ("nu", sym["nu"]), ("W", list(fl.weights)), ("ref", sym["ref"]),
              ("gains", sym["gains"]), ("settings", settings), ("params", sym["params"])]
    structured = _fierro_lewis_structured(fl)
    if structured is not None:
        fl_defs, tau_bar, rates = structured
        defs = defs + fl_defs
    else:  # pragma: no cover - the structured form is proved for every built-in model
        tau_bar, rates = fl.tau_bar, fl.weight_rates
    tau_w = D.dynamics.Bbar.LUsolve(sp.Matrix(tau_bar))
    outputs = [("tau", tau_w), ("Wdot", sp.Matrix(rates)), ("vc", D.tracking.vc), ("ec", sp.Matrix(S.e_c))]
    return inputs, defs, outputs


def _expressions(model, purpose: str):
    """``(inputs, intermediates, outputs)``: intermediates are ``(symbol, expression)``
    definitions evaluated in order before the outputs (see :func:`_error_definitions`)."""
    import sympy as sp

    D = _derivation(model)
    Q = D.quantities
    sym = _symbols(D)
    dyn = D.dynamics
    nu = sp.Matrix(sym["nu"])
    tau = sp.Matrix(sym["tau"])
    taud = sp.Matrix(sym["taud"])
    qdot = sp.Matrix(sym["qdot"])

    def ins(*names):
        return [(n, sym[n]) for n in names]

    if purpose == "plant":
        nudot = dyn.Mbar.LUsolve(dyn.Bbar * tau - dyn.Cbar * nu - taud)
        return ins("q", "nu", "tau", "params", "taud"), [], [("qdot", dyn.S * nu), ("nudot", nudot)]
    if purpose == "plant_full":
        M, C, B, A = dyn.M, dyn.C, dyn.B, dyn.A
        f = B * tau - C * qdot - dyn.V.T * taud
        Adot = sp.zeros(*A.shape)
        for qi, qdi in zip(D.model.q, D.model.qdot):
            Adot += sp.diff(A, qi) * qdi
        Minv_f = M.LUsolve(f)
        Minv_At = M.LUsolve(A.T)
        lam = (A * Minv_At).LUsolve(A * Minv_f + Adot * qdot)
        qddot = Minv_f - Minv_At * lam
        return ins("q", "qdot", "tau", "params", "taud"), [], [("qddot", qddot), ("lambda", lam)]
    if purpose == "kinematics":
        return ins("q", "nu", "qdot", "params"), [], [("qdot_of_nu", dyn.S * nu), ("nu_of_qdot", dyn.V * qdot),
                                                       ("constraint", dyn.A * qdot)]
    if purpose == "tracking":
        defs = _error_definitions(D, with_velocity=False)
        e = sp.Matrix([d[0] for d in defs])
        return (ins("q", "nu", "ref", "gains", "params"), defs,
                [("e", e), ("vc", D.tracking.vc), ("vc_dot", D.tracking.vc_dot)])
    if purpose in ("nn", "nn_literal"):
        from derivation import symbols as S

        if purpose == "nn":
            defs, tau_bar, Wdot = _nn_law(D)
            inputs = ins("q", "nu", "W", "ref", "gains", "switches", "params")
        else:
            defs, tau_bar, Wdot = _literal_law(D)
            inputs = ins("q", "nu", "W", "ref", "gains", "params")
        tau_w = dyn.Bbar.LUsolve(sp.Matrix(tau_bar))
        return inputs, defs, [("tau", tau_w), ("Wdot", sp.Matrix(Wdot)), ("vc", D.tracking.vc),
                              ("ec", sp.Matrix(S.e_c))]
    if purpose == "nominal":
        vcs = sp.Matrix(sp.symbols("vc_1 vc_2", real=True))
        vcd = sp.Matrix(sp.symbols("vcdot_1 vcdot_2", real=True))
        taubar = dyn.Mbar * vcd + dyn.Cbar * vcs
        return ([*ins("q", "nu"), ("vc", list(vcs)), ("vc_dot", list(vcd)), *ins("params")], [],
                [("taubar", taubar)])
    if purpose == "wheels":
        tb = sp.Matrix(sp.symbols("taubar_1 taubar_2", real=True))
        return [*ins("q"), ("taubar", list(tb)), *ins("params")], [], [("tau", dyn.Bbar.LUsolve(tb))]
    if purpose == "lyapunov":
        defs = _error_definitions(D, with_phitilde=True)
        return (ins("q", "nu", "W", "ref", "params", "gains", "switches", "taud"), defs,
                [("L", sp.Matrix(Q["L"])), ("L_dot", sp.Matrix(Q["L_dot"]))])
    sized = _SIZED.fullmatch(purpose)
    if sized is not None:
        return _fierro_lewis_law(model, D, int(sized.group(1)))
    raise ValueError(f"unknown purpose {purpose!r}")  # pragma: no cover - checked by _check


def _build(model, purpose: str) -> ca.Function:
    """SymPy expressions -> SX Function ``<model>_<purpose>`` (cold path)."""
    from toolbox.codegen.sx import sympy_symbols_to_sx, to_casadi

    inputs, defs, outputs = _expressions(model, purpose)
    symbol_map, in_sx, in_names = {}, [], []
    for name, symbols in inputs:
        vec, smap = sympy_symbols_to_sx(symbols)
        overlap = set(smap) & set(symbol_map)
        if overlap:  # pragma: no cover - layouts are disjoint by construction
            raise ValueError(f"{model}_{purpose}: symbols {sorted(map(str, overlap))} in two inputs")
        symbol_map.update(smap)
        in_sx.append(vec)
        in_names.append(name)
    for sym, expr in defs:  # intermediates, in order: each may use the ones before
        symbol_map[sym] = to_casadi(expr, symbol_map)
    out_sx = to_casadi([expr for _, expr in outputs], symbol_map)
    out_names = [name for name, _ in outputs]
    return ca.Function(function_name(model, purpose), in_sx, out_sx, in_names, out_names)
