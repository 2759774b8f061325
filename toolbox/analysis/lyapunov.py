"""Generated functions of the Lyapunov function L (31) and its derivative L_dot.

Three CasADi functions are generated from the derivation (the same memoised
:func:`derivation.derive.derive` result as the simulator's functions,
:func:`toolbox.codegen.functions._derivation`, through
:func:`toolbox.codegen.sx.to_casadi`) and kept in the verified, content-keyed
:class:`~toolbox.codegen.cache.FunctionCache`; the key is the one key scheme of the
code cache, :func:`toolbox.codegen.keys.function_key` (the model's canonical form, the
derivation and codegen sources, casadi's version, the compile flags) with the purpose
``"lyapunov_proof"`` and this module's digest, so the warm path (verified entries on
disk) never imports SymPy.

``<model>_lyapunov_errors``  L and L_dot in the *error coordinates* of the proof
    inputs  ``e`` (5: e1..e5), ``phit`` (p: phitilde_i = phi_i - W_i),
            ``ref`` (4: v_r, omega_r, vdot_r, omegadot_r), ``taud`` (2: taubar_d),
            ``gains`` (k1, k2, k3, k4_1, k4_2, kd_1, kd_2, gamma_1..p),
            ``params`` (the model's physical parameters, e.g. m, I, d, R, r),
            ``switches`` (sigma_W, rho_sign, rho_tanh, kappa, epsilon)
    outputs ``L``, ``L_dot``, ``scale`` (sum of |monomial| of the expanded
            L_dot: the size of what cancels, used by the tolerance),
            ``terms`` (the non-positive terms of the decomposition, derived
            switches), ``robust`` (e_c^T (taud - k_d rho(e_c))), ``leftover``
            (L_dot - sum(terms) - robust, switches as given), ``vc`` (2: the
            commanded velocity (21) at e), ``phi`` (p: the true parameters)
``<model>_lyapunov_orthant``  L_dot with ``sgn(e4), sgn(e5)`` replaced by a
    further input ``s`` (2): smooth in each closed orthant ``s_i e_i >= 0``,
    where it equals L_dot exactly (``e sgn(e) = |e| = s e`` there, also at
    ``e = 0``).  Used by the adversarial search (IPOPT needs derivatives).
``<model>_lyapunov_state``  L and L_dot in the *measured state*
    inputs  ``pose`` (x, y, theta), ``nu`` (v, omega), ``W`` (p), ``ref`` (7:
            x_r, y_r, theta_r, v_r, omega_r, vdot_r, omegadot_r), ``taud``,
            ``gains``, ``params``, ``switches``
    outputs ``L``, ``L_dot``, ``scale``, ``e`` (5), ``phit`` (p), ``Mbar`` (4: the
            reduced inertia matrix, column-major); the errors
            are e_M = Rot(theta)(q_r - q), e_c = v_c(e_M) - nu, phit = phi(params) - W.

One L / L_dot in the state.  ``L`` and ``L_dot`` of ``<model>_lyapunov_state`` *are* the
simulator's generated function ``<model>_lyapunov`` (:mod:`toolbox.codegen.functions`, the
one the simulation step records L and L_dot with), inlined (wheel angles, which L does not
depend on, are passed as zeros for models with nq > 3); the state function only adds the
tolerance ``scale``, ``e``, ``phit`` and ``Mbar``.  So the trajectory check evaluates exactly
the simulator's L: on the recorded samples the two are bit-identical (measured on every
verify scenario; before, a separate expansion of L_dot gave differences of 1e-14 in L and
relative 1e-9 in the finite-difference statistics).

Why the proof keeps its own functions in the *error* coordinates (``errors``, ``orthant``):
the region check and the adversarial search evaluate L_dot at points
``(e, phit, ref, taud)`` of a box, where no measured state exists.  Reaching them through
the state function would need a state built from each point (``q = q_r - Rot^T e_M``,
``nu = v_c(e) - e_c``, ``W = phi - phit``) and the state function's own ``e`` recomputed from
it, which rounds (measured on 2000 random points of the paper model: ``e_M`` comes back off by
up to 7e-16, and ``e4 = 0`` on a face of an orthant comes back nonzero in 1414 of them, so
``sgn(e4)`` takes a sign the point does not have), exactly where the sign robust term must be
evaluated as the point says.  The
orthant function also replaces ``sgn(e4), sgn(e5)`` by an input (IPOPT needs derivatives),
which no state function can do.  Both are built from the same SymPy ``L`` and ``L_dot`` of
the derivation (one source, expanded for the monomial ``scale``), under the one key scheme.

The controller the L_dot assumes is the derived torque law (25), (26), (29)
with the switches: ``sigma_W`` = +1 derived learning law, -1 as printed (38);
``rho_sign``/``rho_tanh`` the weights of sgn(e_c) and tanh(e_c/epsilon) in the
robust term; ``kappa`` = 1 the kinematic cross-term cancellation.
"""
from __future__ import annotations

import re
from dataclasses import dataclass
from pathlib import Path

import casadi as ca
import numpy as np

from toolbox.codegen import keys
from toolbox.codegen.cache import FunctionCache

__all__ = [
    "ERROR_INPUTS",
    "STATE_INPUTS",
    "SWITCH_NAMES",
    "LyapunovFunctions",
    "Switches",
    "lyapunov_functions",
    "function_key",
]

REPO = Path(__file__).resolve().parents[2]
ERROR_INPUTS = ("e", "phit", "ref", "taud", "gains", "params", "switches")
ERROR_OUTPUTS = ("L", "L_dot", "scale", "terms", "robust", "leftover", "vc", "phi")
STATE_INPUTS = ("pose", "nu", "W", "ref", "taud", "gains", "params", "switches")
STATE_OUTPUTS = ("L", "L_dot", "scale", "e", "phit", "Mbar")
SWITCH_NAMES = ("sigma_W", "rho_sign", "rho_tanh", "kappa", "epsilon")
GENERATOR_VERSION = "lyapunov-functions/1"


@dataclass(frozen=True)
class Switches:
    """The variant of the control law that L_dot is evaluated for."""

    sigma_W: float = 1.0
    rho_sign: float = 1.0
    rho_tanh: float = 0.0
    kappa: float = 1.0
    epsilon: float = 1.0  # used only when rho_tanh != 0 (must be > 0: tanh(e / epsilon))

    def __post_init__(self) -> None:
        problems = [f"switches.{n} must be a finite number, got {getattr(self, n)!r}"
                    for n in SWITCH_NAMES if not np.isfinite(getattr(self, n))]
        if np.isfinite(self.epsilon) and not self.epsilon > 0:
            problems.append(f"switches.epsilon must be > 0, got {self.epsilon!r}")
        if problems:
            raise ValueError("; ".join(problems))

    def as_array(self) -> np.ndarray:
        return np.array([getattr(self, n) for n in SWITCH_NAMES], dtype=float)

    def to_dict(self) -> dict:
        return {n: float(getattr(self, n)) for n in SWITCH_NAMES}


def _sanitize(name: str) -> str:
    return re.sub(r"\W+", "_", name).strip("_")


def function_key(model_name: str, cache: FunctionCache | None = None) -> str:
    """The key of the model's Lyapunov functions: :func:`toolbox.codegen.keys.function_key`
    with the purpose ``"lyapunov_proof"``, this generator's version and this module's digest."""
    cache = cache if cache is not None else FunctionCache()
    return keys.function_key(model_name, "lyapunov_proof",
                             {"generator": GENERATOR_VERSION, "module": keys.module_digest(__file__)},
                             cflags=cache.cflags, store=cache.store)


# --------------------------------------------------------------------------- building (SymPy)


def _build_all(model_name: str, cache: FunctionCache | None = None) -> dict:
    """The three Functions, built from the derivation (imports SymPy).  ``L`` and ``L_dot`` of
    ``<model>_lyapunov_state`` are the simulator's generated ``<model>_lyapunov`` function
    (:mod:`toolbox.codegen.functions`, read through ``cache``), inlined."""
    import sympy as sp

    from derivation import symbols as S
    from derivation.models import registry

    from toolbox.codegen import functions as F
    from toolbox.codegen.sx import sympy_symbols_to_sx, to_casadi

    models = registry()
    if model_name not in models and not F.keys.is_registered(model_name):  # or a user model's handle
        raise ValueError(f"unknown model {model_name!r}; valid: {', '.join(sorted(models))}")
    D = F._derivation(model_name)  # one derivation per process, shared with the simulator's functions
    q = D.quantities
    ctrl = D.control
    p = ctrl.n_weights
    gains = [S.k1, S.k2, S.k3, S.k4_1, S.k4_2, S.kd_1, S.kd_2, *ctrl.Gamma.diagonal()]
    switches = [S.sigma_W, S.rho_sign, S.rho_tanh, S.kappa, S.eps]
    params = list(D.model.parameters)
    groups = {
        "e": [*S.e_M, *S.e_c],
        "phit": list(ctrl.phi_tilde),
        "ref": [S.v_r, S.omega_r, S.vdot_r, S.omegadot_r],
        "taud": list(S.tau_d_bar),
        "gains": gains,
        "params": params,
        "switches": switches,
    }
    sx, smap = {}, {}
    for name, syms in groups.items():
        sx[name], m = sympy_symbols_to_sx(syms)
        smap.update(m)

    L = q["L"][0, 0]
    L_dot = sp.expand(q["L_dot"][0, 0])
    bad = [str(a) for a in L_dot.atoms(sp.sign) if a.args[0] not in (S.e4, S.e5)]
    if bad or L_dot.has(sp.Abs):
        raise ValueError(f"L_dot has non-smooth nodes other than sgn(e4), sgn(e5): {bad}")
    scale = sum((sp.Abs(t) for t in sp.Add.make_args(L_dot)), sp.Integer(0))
    terms = q["L_dot_terms"]
    terms = sp.Matrix(list(terms)) if terms.cols else sp.Matrix([0])
    robust = q["robust_group"][0, 0]
    leftover = q["L_dot_leftover"][0, 0]

    name = _sanitize(model_name)
    ins = [sx[k] for k in ERROR_INPUTS]
    out = to_casadi([L, L_dot, scale, terms, robust, leftover, q["vc"], q["phi"]], smap)
    f_err = ca.Function(f"{name}_lyapunov_errors", ins, out, list(ERROR_INPUTS), list(ERROR_OUTPUTS))

    s = ca.SX.sym("s", 2)
    omap = dict(smap)
    omap[sp.sign(S.e4)] = s[0]
    omap[sp.sign(S.e5)] = s[1]
    Ld_orth = to_casadi(L_dot, omap)
    f_orth = ca.Function(f"{name}_lyapunov_orthant", [*ins, s], [Ld_orth], [*ERROR_INPUTS, "s"], ["L_dot"])

    # measured state -> error coordinates
    pose_syms = list(D.model.pose)
    pose, pmap = sympy_symbols_to_sx(pose_syms)
    nu, nmap = sympy_symbols_to_sx(list(D.model.nu))
    W, wmap = sympy_symbols_to_sx(list(ctrl.W))
    ref7, rmap = sympy_symbols_to_sx(list(S.REFERENCE))
    base = {**{k: v for k, v in smap.items() if k not in set(groups["e"]) | set(groups["phit"])
               and k not in set(groups["ref"])}, **pmap, **nmap, **wmap, **rmap}
    eM = to_casadi(q["e_M"], base)
    emap = {**base, S.e1: eM[0], S.e2: eM[1], S.e3: eM[2]}
    vc = to_casadi(q["vc"], emap)
    emap[S.e4] = vc[0] - nu[0]
    emap[S.e5] = vc[1] - nu[1]
    phi = to_casadi(q["phi"], base)
    for i, pt in enumerate(ctrl.phi_tilde):
        emap[pt] = phi[i] - W[i]
    # L and L_dot in the state: the one generated function the simulator records them with
    nq = len(D.model.q)
    q_all = ca.vertcat(pose, ca.SX.zeros(nq - len(pose_syms))) if nq > len(pose_syms) else pose
    ly = F.symbolic(model_name, "lyapunov", cache)(q=q_all, nu=nu, W=W, ref=ref7, params=sx["params"],
                                                   gains=sx["gains"], switches=sx["switches"], taud=sx["taud"])
    L_s, Ld_s = ly["L"], ly["L_dot"]
    sc_s, Mb = to_casadi([scale, q["Mbar"]], emap)
    e_s = ca.vertcat(eM, vc - nu)
    f_state = ca.Function(
        f"{name}_lyapunov_state",
        [pose, nu, W, ref7, sx["taud"], sx["gains"], sx["params"], sx["switches"]],
        [L_s, Ld_s, sc_s, e_s, phi - W, ca.reshape(Mb, 4, 1)],
        list(STATE_INPUTS), list(STATE_OUTPUTS),
    )
    meta = {
        "model": model_name,
        "n_weights": p,
        "params": [str(s_) for s_ in params],
        "gains": [str(s_) for s_ in gains],
        "terms": [str(t) for t in terms],
        "robust": str(robust),
        "leftover_derived": str(q["L_dot_leftover_derived"][0, 0]),
        "leftover_cases": {k: str(v) for k, v in ctrl.leftover_cases.items()},
        "phi": [str(x) for x in q["phi"]],
    }
    return {"errors": f_err, "orthant": f_orth, "state": f_state, "meta": meta}


# --------------------------------------------------------------------------- loading (no SymPy when warm)


class LyapunovFunctions:
    """The generated L / L_dot functions of one model (see the module docstring).

    ``errors``, ``state``  compiled (or VM) Functions, called by keyword
    ``orthant``            the serialized SX Function (differentiable) for IPOPT
    ``meta``               decomposition labels, saved beside the functions
    """

    def __init__(self, model: str = "paper", cache: FunctionCache | None = None):
        self.model = model
        self.cache = cache if cache is not None else FunctionCache()
        self.key = function_key(model, self.cache)
        name = _sanitize(model)
        built: dict = {}
        inputs = {"model": model, "purpose": "lyapunov_proof", "generator": GENERATOR_VERSION}

        def builder(kind):
            def build():
                if not built:
                    built.update(_build_all(model, self.cache))
                return built[kind]
            return build

        self.errors = self.cache.get(f"{name}_lyapunov_errors", self.key, builder("errors"), inputs=inputs)
        self.state = self.cache.get(f"{name}_lyapunov_state", self.key, builder("state"), inputs=inputs)
        self.orthant = self.cache.load_function(f"{name}_lyapunov_orthant", self.key, builder("orthant"),
                                                inputs=inputs, symbolic=True)
        meta = self.cache.read_json(f"{name}_lyapunov_meta", self.key)
        if not isinstance(meta, dict) or not {"n_weights", "params", "gains"} <= set(meta):
            if not built:
                built.update(_build_all(model, self.cache))
            meta = built["meta"]
            self.cache.write_json(f"{name}_lyapunov_meta", self.key, meta, inputs=inputs)
        self.meta = meta
        self.n_weights = int(self.meta["n_weights"])
        self.param_names = tuple(self.meta["params"])
        self.gain_names = tuple(self.meta["gains"])
        self._maps: dict = {}

    # -- vectors of constants
    def gains_vector(self, gains) -> np.ndarray:
        """``gains`` (a :class:`toolbox.model.scenario.Gains`) in the order of the input ``gains``."""
        from toolbox.core.broadcast import per_weight
        from toolbox.errors import UsageError

        problems: list[str] = []
        Gamma = per_weight("gains.Gamma", gains.Gamma, self.n_weights, problems)  # the one broadcasting rule
        if Gamma is None:
            raise UsageError(problems)
        return np.asarray([gains.k1, gains.k2, gains.k3, *gains.K4, *gains.kd, *Gamma], dtype=float)

    def params_vector(self, params) -> np.ndarray:
        """Physical parameters (object with attributes, or mapping) in the model's order."""
        get = params.get if isinstance(params, dict) else (lambda k: getattr(params, k))
        return np.array([float(get(n)) for n in self.param_names])

    # -- points and constants
    @property
    def point_dim(self) -> int:
        """Length of a point: e (5), phit (p), ref (4), taud (2)."""
        return 11 + self.n_weights

    def constants(self, gains, params, switches: Switches) -> np.ndarray:
        """``[gains, params, switches]``: the inputs shared by every point."""
        return np.concatenate([np.asarray(gains, float), np.asarray(params, float), switches.as_array()])

    def split_point(self, z) -> dict:
        """A point (see :func:`toolbox.analysis.region.point_names`) as the function's inputs."""
        z = np.asarray(z, float)
        p = self.n_weights
        return {"e": z[:5], "phit": z[5:5 + p], "ref": z[5 + p:9 + p], "taud": z[9 + p:11 + p]}

    def split_constants(self, c) -> dict:
        c = np.asarray(c, float)
        ng, npar = len(self.gain_names), len(self.param_names)
        return {"gains": c[:ng], "params": c[ng:ng + npar], "switches": c[ng + npar:]}

    def at_point(self, z, c) -> dict:
        """Every output of ``<model>_lyapunov_errors`` at one point, as floats / lists."""
        res = self.errors(**self.split_point(z), **self.split_constants(c))
        out = {}
        for k in ERROR_OUTPUTS:
            a = np.asarray(res[k], float).ravel()
            out[k] = float(a[0]) if a.size == 1 and k not in ("terms", "vc", "phi") else a.tolist()
        return out

    # -- batched evaluation
    def batch(self, n: int, *, threads: int = 2) -> "BatchEvaluator":
        """An evaluator of (L_dot, scale) on ``n`` points in one mapped call (cached per n)."""
        key = (int(n), int(threads))
        if key not in self._maps:
            if len(self._maps) >= 4:
                self._maps.clear()
            self._maps[key] = BatchEvaluator(self, int(n), threads=int(threads))
        return self._maps[key]

    def evaluate_points(self, Z: np.ndarray, c: np.ndarray, *, threads: int = 2) -> tuple[np.ndarray, np.ndarray]:
        """(L_dot, scale) at every row of ``Z`` (shape (N, point_dim))."""
        return self.batch(np.shape(Z)[0], threads=threads)(Z, c)


class BatchEvaluator:
    """``(L_dot, scale)`` of ``<model>_lyapunov_errors`` on N points in ONE call.

    The compiled function is wrapped as ``h(z, c)`` (z a point, c the constants),
    then mapped in three levels: a serial map over a block of columns, a serial
    map over the blocks, and a ``'thread'`` map over ``threads`` parts (CasADi's
    ``map(N, 'thread', n)`` does the same split, but it cannot leave the
    constants un-repeated, and one flat map over 1e6 columns takes ~10 s to
    construct here, against ~2 s for the nested one).  Inputs and outputs are
    passed with :meth:`casadi.Function.buffer` as memoryviews of numpy arrays
    (no copy: a C-ordered (N, dim) array is the column-major (dim, N) matrix),
    because converting a 1e6-column numpy matrix to a ``DM`` takes seconds.
    N is padded to a multiple of ``threads * block`` with zero points.
    """

    def __init__(self, fns: LyapunovFunctions, n: int, *, threads: int = 2, block: int = 1000):
        if n < 1:
            raise ValueError(f"the number of points must be >= 1, got {n}")
        self.n = n
        self.dim = fns.point_dim
        f = fns.errors
        z = ca.MX.sym("z", self.dim)
        c = ca.MX.sym("c", len(fns.gain_names) + len(fns.param_names) + len(SWITCH_NAMES))
        res = f(**{k: v for k, v in zip(ERROR_INPUTS, _split_mx(fns, z, c))})
        h = ca.Function(f"{f.name()}_point", [z, c], [res["L_dot"], res["scale"]], ["z", "c"], ["L_dot", "scale"])
        threads = max(1, min(threads, n))
        block = max(1, min(block, -(-n // threads)))
        per = -(-n // (threads * block))
        self.padded = threads * block * per
        inner = h.map(f"{h.name()}_b", "serial", block, [1], [])
        middle = inner.map(f"{h.name()}_m", "serial", per, [1], []) if per > 1 else inner
        self.fn = middle.map(f"{h.name()}_t", "thread", threads, [1], []) if threads > 1 else middle
        self.threads = threads

    def __call__(self, Z: np.ndarray, c: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        Z = np.asarray(Z, dtype=float)
        if Z.shape != (self.n, self.dim):
            raise ValueError(f"points must have shape ({self.n}, {self.dim}), got {Z.shape}")
        if self.padded != self.n:
            Zp = np.zeros((self.padded, self.dim))
            Zp[: self.n] = Z
        else:
            Zp = np.ascontiguousarray(Z)
        c = np.ascontiguousarray(c, dtype=float)
        out0 = np.empty(self.padded)
        out1 = np.empty(self.padded)
        buf, run = self.fn.buffer()
        buf.set_arg(0, memoryview(Zp))
        buf.set_arg(1, memoryview(c))
        buf.set_res(0, memoryview(out0))
        buf.set_res(1, memoryview(out1))
        run()
        return out0[: self.n].copy(), out1[: self.n].copy()


def _split_mx(fns: LyapunovFunctions, z, c):
    p = fns.n_weights
    ng, npar = len(fns.gain_names), len(fns.param_names)
    return (z[:5], z[5:5 + p], z[5 + p:9 + p], z[9 + p:11 + p], c[:ng], c[ng:ng + npar], c[ng + npar:])


def evaluate_state(fns: LyapunovFunctions, *, pose, nu, W, ref, taud, gains, params, switches: Switches) -> dict:
    """L, L_dot, scale, e, phit, Mbar along samples of the measured state (rows are samples).

    ``params`` may be one vector or one row per sample (a payload change);
    ``gains`` is one vector.  One mapped call of ``<model>_lyapunov_state``.
    """
    pose = np.atleast_2d(np.asarray(pose, float))
    n = pose.shape[0]
    params = np.asarray(params, float)
    if params.ndim == 1:
        params = np.tile(params, (n, 1))
    cols = {"pose": pose, "nu": nu, "W": W, "ref": ref, "taud": taud, "params": params}
    cols = {k: np.ascontiguousarray(np.asarray(v, float).reshape(n, -1)) for k, v in cols.items()}
    f = fns.state
    names = list(STATE_INPUTS)
    fm = f.map(f"{f.name()}_traj", "serial", n, [names.index("gains"), names.index("switches")], [])
    buf, run = fm.buffer()
    keep = []
    for i, name in enumerate(names):
        arr = cols[name] if name in cols else (np.ascontiguousarray(gains, float) if name == "gains"
                                               else switches.as_array())
        if name == "W" and arr.shape[1] == 0:
            arr = np.zeros((n, fns.n_weights))
        keep.append(arr)
        buf.set_arg(i, memoryview(arr))
    outs = {}
    for j, name in enumerate(STATE_OUTPUTS):
        rows = f.size1_out(j)
        outs[name] = np.empty((n, rows)) if rows > 1 else np.empty(n)
        buf.set_res(j, memoryview(outs[name]))
    run()
    return outs


_INSTANCES: dict = {}


def lyapunov_functions(model: str = "paper", cache: FunctionCache | None = None) -> LyapunovFunctions:
    """Shared :class:`LyapunovFunctions` per (model, cache directory)."""
    key = (model, None if cache is None else str(cache.directory))
    if key not in _INSTANCES:
        _INSTANCES[key] = LyapunovFunctions(model, cache)
    return _INSTANCES[key]
