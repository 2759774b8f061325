"""Errata by computation: each printed equation of :mod:`derivation.printed` against the derivation.

``errata(derived)`` returns one record per printed entry for one model, with a
verdict that comes from a computation, never from a table:

``matches``        printed - derived simplifies to zero (or, for a bound or a
                   condition, a seeded search finds no counterexample);
``differs``        the difference is non-zero and no admissible parameter value
                   makes it vanish (a bound: a counterexample was found);
``inconsistent``   the printed formula cannot be evaluated (``ShapeError``) or
                   its shape is not the derived one;
``holds-only-if``  the difference vanishes identically in the state only under a
                   condition on a parameter (e.g. ``d = 0``) or on a symbol the
                   paper introduces (``theta_c = theta``); the condition is
                   substituted back and checked.

Method.  The placeholders of an abstract printed formula are replaced by the
model's derived matrices (a :class:`~derivation.printed.Placeholders` record);
both sides are brought to the same variables (``qdot -> S(q) nu``; relations of
motion along the derived motion ``nudot = Mbar^-1 (Bbar tau - Cbar nu -
tau_bar_d)``); the difference gets targeted simplification (expand, cancel,
trigsimp; never ``sympy.simplify``).  A non-zero difference is split into its
coefficients with respect to the state and solved for one candidate symbol at a
time.  Inequalities are checked by evaluating the derived ``L-dot`` along the
closed loop under the printed law on seeded random points of a box that
respects the stated assumptions (``|tau_bar_d| <= b_d``, (30), ``v_r > 0``,
``Mbar > 0``).

``derived`` is anything with ``.model`` (a :class:`~derivation.model.RobotModel`)
and ``.quantities`` (a dict of derived SymPy objects, see :class:`Context`).
"""
from __future__ import annotations

import itertools
import random
from dataclasses import dataclass, replace
from typing import Any, Callable

import numpy as np
import sympy as sp
from sympy.matrices.exceptions import ShapeError

from . import printed as pr
from . import symbols as sy

VERDICTS = ("matches", "differs", "inconsistent", "holds-only-if")

# Derived laws carry switches; errata compares with the derived values.
DERIVED_SWITCHES = {sy.sigma_W: 1, sy.rho_sign: 1, sy.rho_tanh: 0, sy.kappa: 1}
GAINS = (sy.k1, sy.k2, sy.k3, sy.k4_1, sy.k4_2, sy.kd_1, sy.kd_2, sy.eps, sy.b_d)

# free symbols used to state relations "for any value" (generic v_c, vc_dot,
# tau_bar, gamma, phitilde-dot)
vc1, vc2, vcd1, vcd2 = sp.symbols("v_c1 v_c2 vdot_c1 vdot_c2", real=True)
V_C = sp.Matrix([vc1, vc2])
VC_DOT = sp.Matrix([vcd1, vcd2])
TAU_BAR = sp.Matrix(sp.symbols("taubar_1 taubar_2", real=True))
GAMMA_ANY = sp.Matrix(sp.symbols("g_1 g_2", real=True))

NUMERIC_SAMPLES = 3000
SEED = 20240607


# ------------------------------------------------------------------ results
@dataclass(frozen=True)
class ErrataEntry:
    equation: str
    quantity: str
    kind: str
    verdict: str
    printed: str  # latex as printed
    derived: str  # latex of the derived counterpart
    difference: str  # latex (or a sentence: shape error, counterexample)
    explanation: str
    condition: str | None = None  # latex, for holds-only-if
    condition_expr: Any = None  # sympy Eq (or And of Eq), for holds-only-if
    condition_subs: dict | None = None  # the condition as a substitution {symbol: value}
    difference_expr: Any = None  # the simplified difference (sympy), when there is one

    def __post_init__(self):
        if self.verdict not in VERDICTS:
            raise ValueError(f"verdict must be one of {VERDICTS}, got {self.verdict!r}")

    def as_dict(self) -> dict:
        out = {
            "equation": self.equation, "quantity": self.quantity, "kind": self.kind, "verdict": self.verdict,
            "printed": self.printed, "derived": self.derived, "difference": self.difference,
            "explanation": self.explanation,
        }
        if self.condition is not None:
            out["condition"] = self.condition
        return out


# ------------------------------------------------------------------ symbolic helpers
def _latex(expr) -> str:
    if expr is None:
        return ""
    if isinstance(expr, str):
        return expr
    names = sy.latex_names(pr.LATEX_NAMES)
    try:
        return sp.latex(expr, symbol_names=names)
    except Exception:  # pragma: no cover - latex printing never decides a verdict
        return str(expr)


def _matrix(x) -> sp.Matrix:
    if isinstance(x, sp.MatrixBase):
        return sp.Matrix(x)
    if isinstance(x, sp.MatrixExpr):
        return sp.Matrix(x.as_explicit())
    return sp.Matrix([[sp.sympify(x)]])


def _s(x):
    """The scalar of a 1 x 1 matrix."""
    return x[0, 0] if getattr(x, "shape", None) == (1, 1) else x


def _has_division(e) -> bool:
    return any(isinstance(a, sp.Pow) and a.exp.is_negative and a.base.free_symbols for a in sp.preorder_traversal(e))


_TRIG = (sp.sin, sp.cos)


def _pythagoras(e) -> sp.Expr:
    """sin(x)^k -> sin(x)^(k-2) (1 - cos(x)^2), expanded: a canonical form of polynomials in sin and
    cos of plain arguments, so that coefficients with respect to sin, cos are meaningful."""
    if not e.has(sp.sin):
        return e
    for _ in range(8):
        new = sp.expand(e.replace(
            lambda x: x.is_Pow and isinstance(x.base, sp.sin) and x.exp.is_Integer and x.exp >= 2,
            lambda x: sp.sin(x.base.args[0]) ** (x.exp - 2) * (1 - sp.cos(x.base.args[0]) ** 2)))
        if new == e:
            break
        e = new
    return e


def _cheap(e) -> sp.Expr:
    """expand, sin^2 -> 1 - cos^2, and cancel when there is a denominator: cheap, and zero for most
    identities."""
    e = _pythagoras(sp.expand(sp.sympify(e)))
    if e != 0 and _has_division(e):
        num, den = sp.fraction(sp.cancel(sp.together(e)))
        num = _pythagoras(sp.expand(num))
        e = sp.expand(num / _pythagoras(sp.expand(den))) if num != 0 else sp.Integer(0)
        if _has_division(e):
            e = sp.cancel(sp.together(e))
    return e


def _symbolically_zero(e) -> bool:
    """Targeted simplification to zero (called only once a numeric test says zero)."""
    e = _cheap(e)
    if e == 0:
        return True
    if e.has(sp.sin, sp.cos, sp.tan):
        t = sp.expand(sp.expand_trig(e))
        if t == 0 or sp.trigsimp(t) == 0:
            return True
        if _cheap(sp.trigsimp(sp.factor_terms(t))) == 0:
            return True
    return sp.factor(e) == 0


def _tidy(e, limit: int = 40) -> sp.Expr:
    """A readable form of a non-zero difference (trigsimp/factor only on small expressions)."""
    e = _cheap(e)
    if e == 0 or sp.count_ops(e) > limit:
        return e
    if e.has(sp.sin, sp.cos, sp.tan) and sp.count_ops(e) <= limit // 2 and not _has_division(e):
        e = sp.trigsimp(e)
    if _has_division(e) or e.is_Add:
        f = sp.factor_terms(e)
        e = f if sp.count_ops(f) <= sp.count_ops(e) else e
    return e


def _reduce(e) -> sp.Expr:
    e = _cheap(e)
    if e == 0:
        return e
    if _numerically_zero(sp.Matrix([[e]])) and _symbolically_zero(e):
        return sp.Integer(0)
    return _tidy(e)


def _subs(x, mapping):
    if not mapping:
        return x
    if isinstance(x, sp.MatrixBase):
        return x.applyfunc(lambda e: sp.sympify(e).subs(mapping, simultaneous=True))
    return sp.sympify(x).subs(mapping, simultaneous=True)


def _rate(expr, rates: dict):
    """d/dt of expr given {symbol: rate}."""
    if isinstance(expr, sp.MatrixBase):
        return expr.applyfunc(lambda e: _rate(e, rates))
    expr = sp.sympify(expr)
    return sum((sp.diff(expr, s_) * r_ for s_, r_ in rates.items() if expr.has(s_)), sp.Integer(0))


def _random_value(sym, rng: random.Random) -> float:
    if sym.is_positive:
        return rng.uniform(0.3, 2.5)
    return rng.uniform(-1.5, 1.5)


def _numerically_zero(M: sp.Matrix, points: int = 6, seed: int = 7) -> bool:
    """Every entry vanishes at ``points`` random points (positive symbols > 0)."""
    syms = sorted(set().union(*(sp.sympify(e).free_symbols for e in M)), key=str)
    if not syms:
        return all(abs(complex(sp.N(e))) < 1e-12 for e in M)
    f = sp.lambdify(syms, list(M), modules=["math", {"sign": np.sign, "Min": min, "Max": max}])
    rng = random.Random(seed)
    for _ in range(points):
        vals = [_random_value(s_, rng) for s_ in syms]
        try:
            out = f(*vals)
        except (ZeroDivisionError, ValueError):
            continue
        if any(abs(complex(o)) > 1e-9 * (1 + max(abs(v) for v in vals)) for o in out):
            return False
    return True


# ------------------------------------------------------------------ the derivation's view
class Context:
    """The derived quantities of one model, in the shapes errata needs.

    Reads from ``derived.quantities`` (with the switches set to their derived
    values): 'M', 'C', 'B', 'A', 'S', 'Sdot', 'lambda', 'Mbar', 'Cbar', 'Bbar',
    'Mbar_dot', 'Y', 'phi', 'e_M', 'error_dynamics', 'vc', 'vc_dot', 'tau_bar',
    'gamma', 'learning_law', 'L'.  Everything else (time derivatives along the
    motion, the closed loop under the printed law) is computed here.
    """

    def __init__(self, derived):
        self.derived = derived
        self.model = derived.model
        Q = {k: (_subs(v, DERIVED_SWITCHES) if isinstance(v, (sp.Basic, sp.MatrixBase)) else v)
             for k, v in derived.quantities.items()}
        self.Q = Q
        mdl = self.model
        self.q, self.qdot, self.qddot = mdl.q, mdl.qdot, mdl.qddot
        self.nu, self.nudot, self.tau = sp.Matrix(sy.nu), sp.Matrix(sy.nudot), mdl.input_symbols
        self.M, self.C, self.B, self.A = (_matrix(Q[k]) for k in ("M", "C", "B", "A"))
        self.S, self.Sdot = _matrix(Q["S"]), _matrix(Q["Sdot"])
        self.lam = _matrix(Q["lambda"])
        self.Mbar, self.Cbar, self.Bbar = (_matrix(Q[k]) for k in ("Mbar", "Cbar", "Bbar"))
        self.Mbar_dot = _matrix(Q["Mbar_dot"])
        self.Y, self.phi = _matrix(Q["Y"]), _matrix(Q["phi"])
        self.p = self.phi.rows
        self.W = sy.weights(self.p)
        self.phitilde = sy.parameter_errors(self.p)
        self.Gamma = sy.gamma_gains(self.p)
        self.n, self.k = self.M.rows, self.A.rows
        self.qdot_of_nu = dict(zip(self.qdot, self.S * self.nu))
        self.rates_q = dict(zip(self.q, self.S * self.nu))  # d/dt of functions of q along qdot = S nu
        self.C_nu = _subs(self.C, self.qdot_of_nu)
        self.tau_d = sp.Matrix(sp.symbols(f"taud_q1:{self.n + 1}", real=True))  # generalized disturbance
        self.constants = set(mdl.parameters) | set(GAINS) | set(self.Gamma.diagonal()) | {pr.k4_min, pr.kd_min}
        self.parameters = tuple(mdl.parameters)
        self.pose_rates = tuple(mdl.rate_of(p_) for p_ in mdl.pose)
        self._cache: dict = {}
        vc = _matrix(Q["vc"])
        # error coordinates of the closed loop: nu = v_c - e_c
        self.to_errors = {self.nu[0]: vc[0] - sy.e4, self.nu[1]: vc[1] - sy.e5}
        self.from_errors = {sy.e4: vc[0] - self.nu[0], sy.e5: vc[1] - self.nu[1]}

    # -- the motion ----------------------------------------------------------------
    def nudot_motion(self, tau_bar=None, tau_bar_d=None) -> sp.Matrix:
        """Reduced forward dynamics nudot = Mbar^-1 (tau_bar - Cbar nu - tau_bar_d)."""
        tau_bar = self.Bbar * self.tau if tau_bar is None else tau_bar
        tau_bar_d = sp.zeros(2, 1) if tau_bar_d is None else tau_bar_d
        return self.Mbar.LUsolve(tau_bar - self.Cbar * self.nu - tau_bar_d).applyfunc(sp.cancel)

    def ddt_motion(self, expr, nudot=None):
        """d/dt along qdot = S nu, with nudot given (default: the symbols nudot)."""
        nudot = self.nudot if nudot is None else nudot
        rates = dict(self.rates_q)
        rates.update(zip(self.nu, nudot))
        return _rate(expr, rates)

    def Mdot(self, qdot=None):
        rates = dict(zip(self.q, self.qdot if qdot is None else qdot))
        return _rate(self.M, rates)

    def Y_at(self, nu, nudot) -> sp.Matrix:
        return _subs(self.Y, dict(zip(list(self.nu) + list(self.nudot), list(nu) + list(nudot))))

    def Cbar_at(self, nu) -> sp.Matrix:
        return _subs(self.Cbar, dict(zip(self.nu, nu)))

    def env(self, **overrides) -> pr.Placeholders:
        """Placeholders filled with this model's derived matrices."""
        base = dict(
            M=self.M, C=self.C_nu, E=self.B, B=self.B, A=self.A, S=self.S, Sdot=self.Sdot, Mdot=self.Mdot(self.S * self.nu),
            F=sp.zeros(self.n, 1), G=sp.zeros(self.n, 1), tau_d=sp.zeros(self.n, 1), lam=self.lam,
            qdot=self.S * self.nu, qddot=self.S * self.nudot + self.Sdot * self.nu, nu=self.nu, nudot=self.nudot,
            tau=self.tau, Mbar=self.Mbar, Cbar=self.Cbar, Mbar_dot=self.Mbar_dot,
            Cbar_dot=self.ddt_motion(self.Cbar), tau_bar=self.Bbar * self.tau, tau_bar_d=sp.Matrix(sy.tau_d_bar),
            Y=self.Y, Yc=self.Y_at(V_C, VC_DOT), phi=self.phi, W=self.W, phitilde=self.phitilde,
            phitilde_dot=sp.Matrix(sp.symbols(f"phitildedot_1:{self.p + 1}", real=True)), Gamma=self.Gamma,
            v_c=V_C, vc_dot=VC_DOT, e_c=sp.Matrix(sy.e_c), k4=sp.Matrix(sy.K4), k_d=sp.Matrix(sy.Kd),
            gamma=GAMMA_ANY, k4_min=sp.Min(sy.k4_1, sy.k4_2), kd_min=sp.Min(sy.kd_1, sy.kd_2),
        )
        base.update(overrides)
        return replace(pr.PLACEHOLDERS, **base)

    # -- the closed loop ------------------------------------------------------------------
    def L_dot(self, *, e_dot, ec_dyn, phitilde_dot) -> sp.Expr:
        """d/dt of the derived L given e_M-dot, Mbar e_c-dot and phitilde-dot."""
        L = sp.sympify(_s(self.Q["L"]))
        out = sum((sp.diff(L, e_) * r_ for e_, r_ in zip(sy.e_M, e_dot)), sp.Integer(0))
        ec_dot = self.Mbar.LUsolve(ec_dyn)
        out += sum((sp.diff(L, e_) * r_ for e_, r_ in zip(sy.e_c, ec_dot)), sp.Integer(0))
        out += sum((sp.diff(L, f_) * r_ for f_, r_ in zip(self.phitilde, phitilde_dot)), sp.Integer(0))
        out += _rate(L, self.rates_q)  # L may depend on q through Mbar
        return out

    def ec_open_loop(self, tau_bar, v_c=V_C, vc_dot=VC_DOT) -> sp.Matrix:
        """Mbar e_c-dot = Mbar vc_dot + Cbar(nu) nu + tau_bar_d - tau_bar with nu = v_c - e_c."""
        nu = v_c - sp.Matrix(sy.e_c)
        return self.Mbar * vc_dot + self.Cbar_at(nu) * nu + sp.Matrix(sy.tau_d_bar) - tau_bar

    def printed_law(self) -> dict:
        """The closed loop under the printed law: v_c (21), tau_bar (25)-(26), gamma (29) read as
        -k_d sgn(e_c) - e'_c, learning as chosen in (33); error dynamics derived."""
        if "printed_law" in self._cache:
            return self._cache["printed_law"]
        e_c = sp.Matrix(sy.e_c)
        v_c = sp.Matrix(pr.entry("(21)", "vc").printed)
        nu = v_c - e_c
        e_dot = _subs(_matrix(self.Q["error_dynamics"]), dict(zip(self.nu, nu)))
        rates = dict(zip(sy.e_M, e_dot))
        rates.update({sy.v_r: sy.vdot_r, sy.omega_r: sy.omegadot_r})
        vc_dot = _rate(v_c, rates)
        Yc = self.Y_at(v_c, vc_dot)
        gamma = -sy.Kd * e_c.applyfunc(sp.sign) - pr.e_c_prime
        tau_bar = Yc * (self.phi - self.phitilde) + sy.K4 * e_c - gamma
        ec_dyn = self.ec_open_loop(tau_bar, v_c, vc_dot)
        phitilde_dot = -self.Gamma * Yc.T * e_c
        Ldot = _cheap(self.L_dot(e_dot=e_dot, ec_dyn=ec_dyn, phitilde_dot=phitilde_dot))
        law = dict(v_c=v_c, nu=nu, e_dot=e_dot, vc_dot=vc_dot, Yc=Yc, gamma=gamma, tau_bar=tau_bar, L_dot=Ldot)
        self._cache["printed_law"] = law
        return law

    def planar_rates(self):
        return {self.qdot[i]: (self.S * self.nu)[i] for i in range(self.n)}


_CONTEXTS: dict[int, Context] = {}


def context(derived) -> Context:
    if isinstance(derived, Context):
        return derived
    key = id(derived)
    ctx = _CONTEXTS.get(key)
    if ctx is None or ctx.derived is not derived:
        ctx = Context(derived)
        _CONTEXTS.clear()
        _CONTEXTS[key] = ctx
    return ctx


# ------------------------------------------------------------------ judging
class _Inconsistent(Exception):
    pass


def _evaluate(obj, env):
    """The value of a printed object (Formula or SymPy) with the placeholders of env."""
    try:
        return obj(env) if isinstance(obj, pr.Formula) else obj
    except ShapeError as exc:
        raise _Inconsistent(f"ShapeError: {exc}") from exc
    except TypeError as exc:
        if "matri" in str(exc).lower():
            raise _Inconsistent(f"{type(exc).__name__}: {exc}") from exc
        raise


def _is_scalar_zero(x) -> bool:
    return not isinstance(x, (sp.MatrixBase, sp.MatrixExpr)) and sp.sympify(x) == 0


def _as_pair(printed_val, derived_val) -> tuple[sp.Matrix, sp.Matrix]:
    """Both sides as matrices of one shape (a scalar 0 stands for the zero matrix)."""
    P = None if _is_scalar_zero(printed_val) else _matrix(printed_val)
    D = None if _is_scalar_zero(derived_val) else _matrix(derived_val)
    P = sp.zeros(*D.shape) if P is None and D is not None else (sp.zeros(1, 1) if P is None else P)
    D = sp.zeros(*P.shape) if D is None else D
    if P.shape != D.shape:
        raise _Inconsistent(f"shape: printed {P.shape[0]}x{P.shape[1]}, derived {D.shape[0]}x{D.shape[1]}")
    return P, D


@dataclass
class _Outcome:
    verdict: str
    difference: Any = None
    condition: Any = None
    detail: str = ""
    sentence: str = ""  # replaces the generated first sentence (used by custom judges)


def _candidates(ctx: Context, diff: sp.Matrix, extra=()) -> list:
    free = set().union(*(sp.sympify(e).free_symbols for e in diff))
    out = [s_ for s_ in extra if s_ in free]
    for p_ in ctx.parameters:
        if p_ in free and p_ not in out and (not p_.is_positive or p_ not in sy.PHYSICAL):
            out.append(p_)  # d (real), and parameters beyond the paper's (e.g. I_w)
    out += [k_ for k_ in (sy.k1, sy.k2, sy.k3) if k_ in free]
    return out


def _coefficient_equations(exprs, unknowns, constants) -> list | None:
    """Coefficients of the numerators with respect to everything that is neither a constant nor one of
    the unknowns (functions of the state, such as sin(theta) or sign(e4), count as generators)."""
    unknowns = set(unknowns)
    eqs = []
    for e in exprs:
        num = sp.expand(sp.numer(sp.together(sp.expand(e))))
        atoms = {}
        for f in num.atoms(sp.Function):
            if f.free_symbols - constants - unknowns and not f.free_symbols & unknowns:
                atoms[f] = sp.Dummy()
        num = num.xreplace(atoms)
        dummies = set(atoms.values())
        gens = sorted((s_ for s_ in num.free_symbols if s_ not in constants and s_ not in unknowns
                       and s_ not in dummies), key=str)
        gens += [g for g in dummies if num.has(g)]
        try:
            poly = sp.Poly(num, *gens) if gens else None
        except sp.PolynomialError:
            return None
        eqs += (poly.coeffs() if poly is not None else [num])
    return [q_ for q_ in eqs if q_ != 0]


def _plain_coefficients(exprs, unknowns, constants):
    """Coefficients with respect to the plain state symbols only (those that appear outside functions):
    lets a relation between a printed-only symbol and the state (theta_c = theta) be found."""
    unknowns = set(unknowns)
    eqs = []
    for e in exprs:
        num = sp.expand(sp.numer(sp.together(sp.expand(e))))
        inside = set().union(*(f.free_symbols for f in num.atoms(sp.Function))) if num.atoms(sp.Function) else set()
        gens = sorted((s_ for s_ in num.free_symbols - constants - unknowns if s_ not in inside), key=str)
        try:
            poly = sp.Poly(num, *gens) if gens else None
        except sp.PolynomialError:
            return None
        eqs += (poly.coeffs() if poly is not None else [num])
    return [q_ for q_ in eqs if q_ != 0]


def _condition_expr(cond: dict):
    eqs = [sp.Eq(k_, v_, evaluate=False) for k_, v_ in cond.items()]
    return eqs[0] if len(eqs) == 1 else sp.And(*eqs, evaluate=False)


def _find_condition(ctx: Context, diff: sp.Matrix, extra=(), *, gain_pairs=False) -> dict | None:
    """{symbol: value} under which every entry of diff vanishes identically in the state: one candidate
    at a time, then pairs of parameters (e.g. d = 0 and I_w = 0), and with ``gain_pairs`` also pairs of a
    parameter and a gain.  When a gain is solved for, the reference speed v_r counts as a constant (a
    relation such as k3 v_r = k1/k2 is a condition for a constant-speed reference)."""
    nonzero = [e for e in diff if e != 0]
    cands = _candidates(ctx, diff, extra)
    params = [c_ for c_ in cands if c_ in ctx.parameters]
    pool = cands if gain_pairs else params
    groups = [(c_,) for c_ in cands] + list(itertools.combinations(pool, 2))
    for group in groups:
        dummies = {c_: (sp.Dummy(str(c_), real=True) if c_.is_positive else c_) for c_ in group}
        unknowns = set(dummies.values())
        exprs = [e.xreplace(dummies) for e in nonzero]
        constants = ctx.constants - set(group)
        if set(group) & set(GAINS):
            constants = constants | {sy.v_r}
        for split in (_coefficient_equations, _plain_coefficients):
            eqs = split(exprs, unknowns, constants)
            if not eqs or any(not q_.has(*unknowns) for q_ in eqs):
                continue  # an empty system, or a coefficient the candidates cannot touch
            try:
                sols = sp.solve(eqs, list(unknowns), dict=True)
            except (NotImplementedError, ValueError):
                continue
            back_map = {d_: c_ for c_, d_ in dummies.items()}
            for sol in sols:
                if any(dummies[c_] not in sol for c_ in group):
                    continue
                cond = {c_: sol[dummies[c_]].xreplace(back_map) for c_ in group}
                if any(v_.has(sp.I) or v_.free_symbols & set(group) for v_ in cond.values()):
                    continue
                if any(c_.is_positive and v_ == 0 and c_ in GAINS for c_, v_ in cond.items()):
                    continue  # a gain that must vanish is no condition
                back = _subs(diff, cond).applyfunc(_cheap)
                if _numerically_zero(back) and all(_symbolically_zero(b_) for b_ in back):
                    return cond
    return None


def _judge(ctx: Context, printed_val, derived_val, *, extra=(), to_nu=True) -> _Outcome:
    P, D = _as_pair(printed_val, derived_val)
    diff = (P - D).applyfunc(_cheap)
    detail = ""
    if any(e != 0 for e in diff) and to_nu and any(e.has(*ctx.qdot) or e.has(*ctx.qddot) for e in diff):
        bring = dict(ctx.qdot_of_nu)
        bring.update(zip(ctx.qddot, ctx.S * ctx.nudot + ctx.Sdot * ctx.nu))
        diff = _subs(diff, bring).applyfunc(_cheap)
        detail = "on admissible motions (qdot = S nu)"
    numeric_only = False
    out = []
    for e in diff:
        if e == 0:
            out.append(sp.Integer(0))
        elif _numerically_zero(sp.Matrix([[e]])):
            if not _symbolically_zero(e):
                numeric_only = True
            out.append(sp.Integer(0))
        else:
            out.append(_tidy(e))
    diff = sp.Matrix(diff.rows, diff.cols, out)
    if all(e == 0 for e in diff):
        if numeric_only:
            detail = (detail + "; " if detail else "") + "zero at random points, symbolic simplification incomplete"
        return _Outcome("matches", diff, detail=detail)
    cond = _find_condition(ctx, diff, extra)
    if cond is not None:
        return _Outcome("holds-only-if", diff, cond, detail)
    return _Outcome("differs", diff, detail=detail)


# ------------------------------------------------------------------ inequalities: seeded search
def _sampler(ctx: Context, syms, rng: np.random.Generator, n: int) -> dict:
    """Seeded samples of syms in a box that respects the paper's standing assumptions: |tau_bar_d| <= b_d,
    v_r > 0, positive gains, and a physical robot (Mbar positive definite)."""
    syms = list(dict.fromkeys(list(syms) + sorted(ctx.Mbar.free_symbols, key=str)))
    vals: dict = {}

    def put(s_, arr):
        if s_ in syms and s_ not in vals:
            vals[s_] = arr

    bd = rng.uniform(0.05, 2.0, n)
    vals[sy.b_d] = bd
    rad, ang = bd * np.sqrt(rng.uniform(0, 1, n)), rng.uniform(0, 2 * np.pi, n)
    put(sy.taud_1, rad * np.cos(ang))
    put(sy.taud_2, rad * np.sin(ang))
    put(sy.e3, rng.uniform(-np.pi, np.pi, n))
    put(sy.v_r, rng.uniform(0.05, 2.0, n))  # v_r > 0 (18)
    put(sy.m, rng.uniform(0.5, 20.0, n))
    put(sy.d, rng.uniform(-1.0, 1.0, n))
    for s_ in syms:
        if s_ in vals or s_ == sy.I:
            continue
        if str(s_).startswith("phitilde"):
            vals[s_] = rng.uniform(-5, 5, n)
        elif s_.is_positive:
            vals[s_] = rng.uniform(0.05, 5.0, n)
        else:
            vals[s_] = rng.uniform(-2.0, 2.0, n)
    if sy.I in syms:  # the smallest I that keeps Mbar positive definite, plus a margin
        others = [s_ for s_ in syms if s_ != sy.I]
        lo = np.zeros(n)
        for k_ in range(1, ctx.Mbar.rows + 1):
            minor = sp.expand(ctx.Mbar[:k_, :k_].det())
            if not minor.has(sy.I):
                continue
            a_, b_ = sp.Poly(minor, sy.I).all_coeffs() if sp.degree(minor, sy.I) == 1 else (None, None)
            if a_ is None:
                continue
            fa, fb = (sp.lambdify(others, x_, "numpy") for x_ in (a_, b_))
            args = [vals[s_] for s_ in others]
            aa = np.broadcast_to(np.asarray(fa(*args), dtype=float), (n,))
            bb = np.broadcast_to(np.asarray(fb(*args), dtype=float), (n,))
            with np.errstate(divide="ignore", invalid="ignore"):
                lo = np.maximum(lo, np.where(aa > 0, -bb / aa, 0.0))
        vals[sy.I] = lo + rng.uniform(0.05, 10.0, n)
    return vals


_OPS = {">": sp.StrictGreaterThan, ">=": sp.GreaterThan, "<": sp.StrictLessThan, "<=": sp.LessThan}


def _requirement(entry: pr.PrintedEquation, ctx: Context):
    """A printed condition (lhs op rhs) as a SymPy relational in the derived symbols."""
    lhs, rhs = (_s(_evaluate(x, ctx.env())) for x in entry.printed)
    return _OPS[entry.op](lhs, rhs)


def _search_bound(ctx: Context, lhs, rhs, *, fixed=None, require=(), n=NUMERIC_SAMPLES, seed=SEED):
    """Largest violation of lhs <= rhs on seeded samples that satisfy the relationals ``require``:
    (violation, point) or (None, None)."""
    fixed = fixed or {}
    lhs, rhs = sp.sympify(lhs).subs(fixed), sp.sympify(rhs).subs(fixed)
    require = [sp.sympify(q_).subs(fixed) for q_ in require]
    syms = sorted(set().union((lhs - rhs).free_symbols, lhs.free_symbols, rhs.free_symbols,
                              *(q_.free_symbols for q_ in require)), key=str)
    rng = np.random.default_rng(seed)
    pool = 4 * n if require else n
    vals = _sampler(ctx, syms, rng, pool)
    keep = np.ones(pool, dtype=bool)
    for q_ in require:
        f_ = sp.lambdify(syms, q_, "numpy")
        keep &= np.broadcast_to(np.asarray(f_(*[vals[s_] for s_ in syms]), dtype=bool), (pool,))
    idx = np.flatnonzero(keep)[:n]
    n = len(idx)
    if n == 0:
        raise ValueError("no sample satisfies the required conditions")
    vals = {s_: np.asarray(a_)[idx] for s_, a_ in vals.items()}
    args = [vals[s_] for s_ in syms]
    with np.errstate(all="ignore"):
        g = np.broadcast_to(np.asarray(sp.lambdify(syms, lhs - rhs, "numpy")(*args), dtype=float), (n,))
        size = sp.lambdify(syms, sp.Abs(lhs) + sp.Abs(rhs), "numpy")(*args)
        scale = 1.0 + np.broadcast_to(np.asarray(size, dtype=float), (n,))
    viol = np.where(np.isfinite(g), g / scale, -np.inf)
    i = int(np.argmax(viol))
    if viol[i] > 1e-9:
        share = float(np.mean(viol > 1e-9))
        return float(g[i]), {s_: float(vals[s_][i]) for s_ in syms} | {"share": share}
    return None, None


def _fmt_point(point: dict) -> str:
    names = sy.latex_names(pr.LATEX_NAMES)
    items = sorted(((s_, v) for s_, v in point.items() if s_ != "share"), key=lambda kv: str(kv[0]))
    text = ", ".join(f"{sp.latex(s_, symbol_names=names)}={v:.3g}" for s_, v in items)
    if "share" in point:
        text += f" (violated at {100 * point['share']:.0f}% of the samples)"
    return text


# ------------------------------------------------------------------ the comparisons, one per entry
@dataclass
class _Pair:
    """What a comparator hands to the judge: printed and derived values of the same thing."""
    printed: Any
    derived: Any
    how: str  # how the two were brought together (one sentence)
    extra: tuple = ()
    to_nu: bool = True
    judge: Callable | None = None  # a custom judge (regressor test, seeded search)
    bring: dict | None = None  # a substitution applied to both sides first (e.g. to error coordinates)


COMPARATORS: dict[tuple[str, str], Callable[[pr.PrintedEquation, Context], _Pair]] = {}


def _register(number, quantity):
    def deco(fn):
        COMPARATORS[(number, quantity)] = fn
        return fn
    return deco


def _rel(entry, env, subs=None):
    """Both sides of a relation evaluated with env (a scalar 0 stays 0: the zero of the other side's shape)."""
    out = []
    for x in entry.printed:
        val = _evaluate(x, env)
        val = sp.Integer(0) if _is_scalar_zero(val) else _matrix(val)
        out.append(_subs(val, subs) if subs else val)
    return tuple(out)


MOTION = "along the derived motion qdot = S nu, nudot = Mbar^-1 (Bbar tau - Cbar nu - tau_bar_d)"


@_register("(1)", "equation of motion")
def _c1(entry, ctx):
    nudot = ctx.nudot_motion()
    env = ctx.env(qddot=ctx.S * nudot + ctx.Sdot * ctx.nu)
    lhs, rhs = _rel(entry, env)
    return _Pair(rhs, lhs, f"residual {MOTION}, with the derived lambda and F = G = tau_d = 0")


@_register("(2)", "constraint A qdot = 0")
def _c2(entry, ctx):
    lhs, rhs = _rel(entry, ctx.env())
    return _Pair(rhs, lhs, "A(q) qdot evaluated at qdot = S(q) nu with the derived A and S")


@_register("(3)", "A S = 0")
def _c3(entry, ctx):
    lhs, rhs = _rel(entry, ctx.env())
    return _Pair(rhs, lhs, "A S with the derived A and S")


def _nullspace_motion(ctx):
    """A general admissible qdot from an independent null-space basis of A, and nu = V qdot."""
    N = sp.Matrix.hstack(*ctx.A.nullspace())
    a = sp.Matrix(sp.symbols(f"a_1:{N.cols + 1}", real=True))
    qdot = N * a
    V = sp.Matrix([[sp.diff(sp.sympify(ex), r_) for r_ in ctx.qdot] for _, ex in ctx.model.velocities])
    return qdot, V * qdot


@_register("(4)", "qdot = S v")
@_register("(5)", "qdot = S v")
def _c4(entry, ctx):
    qdot, nu = _nullspace_motion(ctx)
    lhs, rhs = _rel(entry, ctx.env(qdot=qdot, nu=nu))
    return _Pair(rhs, lhs, "a general admissible qdot (null-space basis of the derived A) against S (V qdot),"
                           " V from the model's velocity definitions", to_nu=False)


@_register("(6)", "reduced dynamics")
def _c6(entry, ctx):
    tbd = ctx.S.T * ctx.tau_d
    env = ctx.env(nudot=ctx.nudot_motion(tau_bar_d=tbd), tau_d=ctx.tau_d)
    lhs, rhs = _rel(entry, env)
    return _Pair(rhs, lhs, f"residual {MOTION}, tau_bar_d = S^T tau_d for a generalized disturbance tau_d")


@_register("(6)", "Mbar")
def _c6m(entry, ctx):
    return _Pair(_evaluate(entry.printed, ctx.env()), ctx.Mbar, "S^T M S with the derived S, M against the derived Mbar")


@_register("(6)", "Cbar")
def _c6c(entry, ctx):
    return _Pair(_evaluate(entry.printed, ctx.env()), ctx.Cbar,
                 "S^T (M Sdot + C S) with the derived matrices (C at qdot = S nu) against the derived Cbar")


@_register("(6)", "tau_bar_d")
def _c6d(entry, ctx):
    power = (ctx.tau_d.T * ctx.S * ctx.nu)[0, 0]  # virtual power of tau_d along qdot = S nu
    derived = sp.Matrix([sp.diff(power, v_) for v_ in ctx.nu])
    return _Pair(_evaluate(entry.printed, ctx.env(tau_d=ctx.tau_d)), derived,
                 "S^T tau_d against the reduced force of a generalized disturbance tau_d (its virtual power)")


@_register("(6)", "tau_bar")
def _c6t(entry, ctx):
    return _Pair(_evaluate(entry.printed, ctx.env()), ctx.Bbar * ctx.tau,
                 "S^T tau against the derived reduced input Bbar tau = S^T B tau")


@_register("(7)", "reduced dynamics")
def _c7(entry, ctx):
    tbd = sp.Matrix(sy.tau_d_bar)
    env = ctx.env(nudot=ctx.nudot_motion(tau_bar_d=tbd))
    lhs, rhs = _rel(entry, env)
    return _Pair(rhs, lhs, f"residual {MOTION}, tau_bar read as the derived Bbar tau")


@_register("(8)", "Mbar_dot - 2 Cbar_dot")
def _c8(entry, ctx):
    lhs, rhs = _rel(entry, ctx.env())
    return _Pair(lhs, rhs, "both sides with the derived matrices; Cbar_dot = d/dt Cbar(q, nu) with nudot free,"
                           " Mdot = d/dt M along qdot = S nu")


@_register("(8)", "skew symmetry of Mbar_dot - 2 Cbar_dot")
def _c8s(entry, ctx):
    lhs, rhs = _rel(entry, ctx.env())
    return _Pair(rhs, lhs, "X + X^T for X = Mbar_dot - 2 Cbar_dot (dot on Cbar as printed), nudot free")


@_register("(8)", "skew symmetry of Mdot - 2C")
def _c8m(entry, ctx):
    env = ctx.env(Mdot=ctx.Mdot(), C=ctx.C)
    lhs, rhs = _rel(entry, env)
    return _Pair(rhs, lhs, "X + X^T for X = Mdot - 2C with the derived M, C at a general qdot", to_nu=False)


@_register("(9)", "constraint")
def _c9(entry, ctx):
    lhs, rhs = _rel(entry, ctx.env(), ctx.planar_rates())
    return _Pair(rhs, lhs, "the printed constraint evaluated at the derived admissible velocities qdot = S nu")


@_register("(10)", "A")
@_register("(11)", "S")
@_register("(14)", "M")
@_register("(14)", "B")
@_register("(15)", "Mbar")
@_register("(15)", "Cbar")
def _cdef(entry, ctx):
    key = {"A": "A", "S": "S", "M": "M", "B": "B", "Mbar": "Mbar", "Cbar": "Cbar"}[entry.quantity]
    return _Pair(_evaluate(entry.printed, ctx.env()), getattr(ctx, key), f"printed {key} against the derived {key}")


@_register("(14)", "C")
def _c14c(entry, ctx):
    return _Pair(_evaluate(entry.printed, ctx.env()), ctx.C, "printed C against the derived (Christoffel) C")


@_register("(14)", "lambda")
def _c14l(entry, ctx):
    return _Pair(_evaluate(entry.printed, ctx.env()), ctx.lam,
                 "printed lambda against the derived constraint force (M qddot + C qdot = B tau - A^T lambda)")


@_register("(14)", "tau")
def _c14t(entry, ctx):
    return _Pair(_evaluate(entry.printed, ctx.env()), ctx.tau, "printed input vector against the model's inputs")


@_register("(12)", "kinematics")
def _c12(entry, ctx):
    lhs, rhs = _rel(entry, ctx.env(), ctx.planar_rates())
    return _Pair(rhs, lhs, "the printed kinematics against the pose rates of the derived qdot = S nu",
                 extra=(pr.theta_c,))


@_register("(13)", "regressor dynamics")
def _c13(entry, ctx):
    tbd = sp.Matrix(sy.tau_d_bar)
    nudot = ctx.nudot_motion(tau_bar_d=tbd)
    env = ctx.env(Y=ctx.Y_at(ctx.nu, nudot))
    lhs, rhs = _rel(entry, env)
    return _Pair(rhs, lhs, f"residual with the derived Y, phi {MOTION}, tau_bar = Bbar tau")


@_register("(16)", "regressor dynamics")
def _c16(entry, ctx):
    lhs, rhs = _rel(entry, ctx.env())
    return _Pair(rhs, lhs, "the derived Y phi against Mbar vdot + Cbar v, identically in v, vdot")


def _regressor_test(ctx, Y):
    """Is there a constant phi* with Y phi* = Mbar nudot + Cbar nu?  Returns (ok, condition, violated
    coefficient equations)."""
    target = ctx.Mbar * ctx.nudot + ctx.Cbar * ctx.nu
    unknowns = sp.symbols(f"phistar_1:{Y.cols + 1}")
    resid = Y * sp.Matrix(unknowns) - target
    constants = ctx.constants | set(unknowns)
    eqs = _coefficient_equations(list(resid), (), constants) or []
    bad = [e_ for e_ in eqs if not (e_.free_symbols & set(unknowns))]
    if not eqs or (not bad and sp.solve(eqs, unknowns, dict=True)):
        return True, None, []
    cands = _candidates(ctx, sp.Matrix(eqs))
    params = [c_ for c_ in cands if c_ in ctx.parameters]
    for group in [(c_,) for c_ in cands] + list(itertools.combinations(params, 2)):
        dummies = {c_: (sp.Dummy(str(c_), real=True) if c_.is_positive else c_) for c_ in group}
        back_map = {d_: c_ for c_, d_ in dummies.items()}
        sols = sp.solve([e_.xreplace(dummies) for e_ in eqs], list(unknowns) + list(dummies.values()), dict=True)
        for sol in sols:
            if all(dummies[c_] in sol and not sol[dummies[c_]].free_symbols & set(unknowns) for c_ in group):
                return False, {c_: sol[dummies[c_]].xreplace(back_map) for c_ in group}, bad
    return False, None, bad


def _judge_regressor(ctx, pair):
    ok, cond, bad = _regressor_test(ctx, _matrix(pair.printed))
    diff = sp.Matrix(bad) if bad else None  # coefficients that would have to vanish
    if ok:
        return _Outcome("matches", sp.zeros(1, 1), detail="some constant phi gives Y phi = Mbar vdot + Cbar v")
    if cond is not None:
        return _Outcome("holds-only-if", diff, cond, "listed: the coefficients of Mbar vdot + Cbar v that no"
                                                      " constant phi reaches")
    return _Outcome("differs", diff, detail="no constant phi gives Y phi = Mbar vdot + Cbar v; listed: the"
                                            " coefficients that involve no phi and would have to vanish")


@_register("(17)", "Y")
def _c17y(entry, ctx):
    target = ctx.Mbar * ctx.nudot + ctx.Cbar * ctx.nu
    return _Pair(_evaluate(entry.printed, ctx.env()), target, "is the printed Y a regressor of the derived"
                 " Mbar vdot + Cbar v (some constant phi with Y phi = Mbar vdot + Cbar v)?", judge=_judge_regressor)


@_register("(17)", "phi")
def _c17p(entry, ctx):
    Yp = _matrix(pr.entry("(17)", "Y").printed)
    phi = _matrix(_evaluate(entry.printed, ctx.env()))
    try:
        val = Yp * phi
    except ShapeError as exc:
        raise _Inconsistent(f"ShapeError: {exc}") from exc
    return _Pair(val, ctx.Mbar * ctx.nudot + ctx.Cbar * ctx.nu,
                 "printed Y (17) times printed phi against the derived Mbar vdot + Cbar v")


@_register("(18)", "reference kinematics")
def _c18(entry, ctx):
    eM = _matrix(ctx.Q["e_M"])
    lhs, rhs = _rel(entry, ctx.env())
    ref = {sy.x_r: sy.x + sp.cos(sy.theta) * sy.e1 - sp.sin(sy.theta) * sy.e2,
           sy.y_r: sy.y + sp.sin(sy.theta) * sy.e1 + sp.cos(sy.theta) * sy.e2, sy.theta_r: sy.theta + sy.e3}
    rates = dict(ctx.rates_q)
    rates.update(zip((sy.x_r, sy.y_r, sy.theta_r), rhs))
    edot = _subs(_rate(eM, rates), ref).applyfunc(lambda e: sp.trigsimp(sp.expand(sp.expand_trig(e))))
    derived = _matrix(ctx.Q["error_dynamics"])
    return _Pair(edot, derived, "d/dt of the derived e_M with the robot on qdot = S nu and the reference moving as"
                                " printed, against the derived error dynamics")


@_register("(19)", "e_M")
def _c19(entry, ctx):
    return _Pair(_evaluate(entry.printed, ctx.env()), ctx.Q["e_M"], "printed e_M against the derived e_M")


@_register("(20)", "error dynamics")
def _c20(entry, ctx):
    return _Pair(_evaluate(entry.printed, ctx.env()), ctx.Q["error_dynamics"],
                 "printed error dynamics against d/dt e_M derived for the model (general d)")


@_register("(21)", "vc")
def _c21(entry, ctx):
    return _Pair(_evaluate(entry.printed, ctx.env()), ctx.Q["vc"], "printed v_c against the derived v_c")


@_register("(22)", "e_c")
def _c22(entry, ctx):
    env = ctx.env(nu=V_C - sp.Matrix(sy.e_c))
    return _Pair(_evaluate(entry.printed, env), sp.Matrix(sy.e_c),
                 "v_c - v with the derivation's v = v_c - e_c against [e4, e5]")


def _ec_env(ctx, tau_bar, **kw):
    nu = V_C - sp.Matrix(sy.e_c)
    ec_dyn = ctx.ec_open_loop(tau_bar)
    return ctx.env(nu=nu, Cbar=ctx.Cbar_at(nu), tau_bar=tau_bar, ec_dot=ctx.Mbar.LUsolve(ec_dyn), **kw), ec_dyn


@_register("(23)", "velocity error dynamics")
def _c23(entry, ctx):
    if "ec_dynamics" in ctx.Q:  # the derivation's own open-loop e_c dynamics, in (e, nu, taubar)
        ec_dyn = _matrix(ctx.Q["ec_dynamics"])
        taubar = sorted((s_ for s_ in ec_dyn.free_symbols if str(s_).startswith("taubar")), key=str)
        vc, vcd = _matrix(ctx.Q["vc"]), _matrix(ctx.Q["vc_dot"])
        env = ctx.env(tau_bar=sp.Matrix(taubar), Yphi=ctx.Mbar * vcd + ctx.Cbar * vc)
        _, rhs = _rel(entry, env)
        return _Pair(rhs, ec_dyn, "the derived open-loop rhs of Mbar e_c-dot (v = v_c - e_c, derived v_c and its"
                                  " rate) against the printed one with Y phi as (24) defines it", bring=ctx.to_errors)
    nu = V_C - sp.Matrix(sy.e_c)
    env, _ = _ec_env(ctx, TAU_BAR, Yphi=ctx.Mbar * VC_DOT + ctx.Cbar_at(nu) * V_C)
    lhs, rhs = _rel(entry, env)
    return _Pair(rhs, lhs, "Mbar e_c-dot from (7) with v = v_c - e_c for any tau_bar, v_c, vc_dot; Y phi as (24)"
                           " defines it")


@_register("(24)", "Y phi")
def _c24(entry, ctx):
    nu = V_C - sp.Matrix(sy.e_c)
    env = ctx.env(Cbar=ctx.Cbar_at(nu))
    lhs, rhs = _rel(entry, env)
    return _Pair(lhs, rhs, "the derived regressor at (v_c, vc_dot) times phi against Mbar vc_dot + Cbar(v) v_c,"
                           " v = v_c - e_c")


def _derived_Yc(ctx):
    return ctx.Y_at(_matrix(ctx.Q["vc"]), _matrix(ctx.Q["vc_dot"]))


@_register("(25)", "tau_bar")
def _c25(entry, ctx):
    env = ctx.env(tau_NN=_derived_Yc(ctx) * ctx.W, gamma=_matrix(ctx.Q["gamma"]))
    return _Pair(_evaluate(entry.printed, env), ctx.Q["tau_bar"],
                 "tau_NN + k4 e_c - gamma with the derived network output and gamma against the derived tau_bar", bring=ctx.to_errors)


@_register("(26)", "tau_NN")
def _c26(entry, ctx):
    env = ctx.env(Yc=_derived_Yc(ctx))
    nn = _matrix(ctx.Q["tau_bar"]) - sy.K4 * sy.e_c + _matrix(ctx.Q["gamma"])
    return _Pair(_evaluate(entry.printed, env), nn, "Y(v_c, vc_dot) W with the derived regressor against the network"
                                                   " part of the derived tau_bar (tau_bar - K4 e_c + gamma)", bring=ctx.to_errors)


@_register("(27)", "closed-loop velocity error dynamics")
def _c27(entry, ctx):
    Yc = ctx.Y_at(V_C, VC_DOT)
    tau_bar = Yc * (ctx.phi - ctx.phitilde) + sy.K4 * sy.e_c - GAMMA_ANY
    env, _ = _ec_env(ctx, tau_bar)
    lhs, rhs = _rel(entry, env)
    return _Pair(rhs, lhs, "Mbar e_c-dot from (7) under tau_bar = Y(v_c, vc_dot) W + k4 e_c - gamma, W = phi -"
                           " phitilde, for any gamma, v_c, vc_dot")


@_register("(28)", "phitilde")
def _c28(entry, ctx):
    env = ctx.env(W=ctx.phi - ctx.phitilde)
    return _Pair(_evaluate(entry.printed, env), ctx.phitilde,
                 "phi - W at the derivation's W = phi - phitilde (the substitution its L-dot uses)")


@_register("(29)", "gamma")
def _c29(entry, ctx):
    return _Pair(_evaluate(entry.printed, ctx.env()), ctx.Q["gamma"], "printed gamma against the derived gamma")


def _robust_part(ctx):
    """The derived robustifying term without the kinematic cross-term cancellation (kappa = 0)."""
    return _subs(_matrix(ctx.derived.quantities["gamma"]), {**DERIVED_SWITCHES, sy.kappa: 0})


def _judge_condition30(ctx, pair):
    # the condition is sufficient if, for every |tau_bar_d| <= b_d, the derived robust term dominates it
    claim = (sy.e_c.T * (sp.Matrix(sy.tau_d_bar) + _robust_part(ctx)))[0, 0]
    viol, point = _search_bound(ctx, claim, sp.Integer(0), require=[pair.printed])
    if viol is None:
        return _Outcome("matches", sp.zeros(1, 1), sentence=(
            f"The condition suffices: under it and |tau_bar_d| <= b_d, e_c^T (tau_bar_d + gamma) <= 0 at all"
            f" {NUMERIC_SAMPLES} seeded samples (derived gamma without the kinematic cancellation, kappa = 0)."))
    found = f"counterexample e_c^T (tau_bar_d + gamma) = {viol:.3g} > 0 at {_fmt_point(point)}"
    return _Outcome("differs", found, sentence=f"The condition does not make the derived robust term dominate the"
                                               f" disturbance: {found}.")


@_register("(30)", "k_d > b_d")
def _c30(entry, ctx):
    return _Pair(_requirement(entry, ctx), _robust_part(ctx), "is (30) sufficient for the derived robust term to"
                 " dominate the disturbance?", judge=_judge_condition30)


@_register("(31)", "L")
def _c31(entry, ctx):
    env = ctx.env()
    return _Pair(_evaluate(entry.printed, env), ctx.Q["L"], "printed L with the derived Mbar against the derived L")


E_DOT = sp.Matrix(pr.e_dot)


def _ldot_generic(ctx, phitilde_dot=None, gamma=GAMMA_ANY):
    Yc = ctx.Y_at(V_C, VC_DOT)
    tau_bar = Yc * (ctx.phi - ctx.phitilde) + sy.K4 * sy.e_c - gamma
    ec_dyn = ctx.ec_open_loop(tau_bar)
    env = ctx.env(Cbar=ctx.Cbar_at(V_C - sp.Matrix(sy.e_c)), gamma=gamma)
    if phitilde_dot is None:
        phitilde_dot = env.phitilde_dot
    return ctx.L_dot(e_dot=E_DOT, ec_dyn=ec_dyn, phitilde_dot=phitilde_dot), env


@_register("(32)", "L_dot")
def _c32(entry, ctx):
    Ld, env = _ldot_generic(ctx)
    _, rhs = _rel(entry, env)
    return _Pair(rhs, Ld, "d/dt of the derived L along the closed loop (7), (25), (26) for any gamma and"
                          " phitilde-dot, with e_i-dot left as symbols as printed")


@_register("(33)", "learning condition")
def _c33(entry, ctx):
    Yc = _derived_Yc(ctx)
    env = ctx.env(Yc=Yc, phitilde_dot=-_matrix(ctx.Q["learning_law"]))
    lhs, rhs = _rel(entry, env)
    return _Pair(rhs, lhs, "Y^T e_c + Gamma^-1 phitilde-dot at phitilde-dot = -Wdot of the derived learning law", bring=ctx.to_errors)


@_register("(34)", "L_dot")
def _c34(entry, ctx):
    Yc = ctx.Y_at(V_C, VC_DOT)
    Ld, env = _ldot_generic(ctx, phitilde_dot=-ctx.Gamma * Yc.T * sy.e_c)
    _, rhs = _rel(entry, env)
    return _Pair(rhs, Ld, "d/dt of the derived L along the closed loop with (33) chosen, for any gamma, e_i-dot"
                          " left as symbols")


@_register("(35)", "L_dot")
def _c35(entry, ctx):
    Yc = ctx.Y_at(V_C, VC_DOT)
    gamma = -sy.Kd * sy.e_c.applyfunc(sp.sign) - pr.e_c_prime
    Ld, env = _ldot_generic(ctx, phitilde_dot=-ctx.Gamma * Yc.T * sy.e_c, gamma=gamma)
    _, rhs = _rel(entry, env)
    return _Pair(rhs, Ld, "d/dt of the derived L with (33) and gamma = -k_d sgn(e_c) - e'_c")


def _judge_bound(ctx, pair):
    lhs, rhs = pair.printed
    require = [_requirement(pr.entry("(30)", "k_d > b_d"), ctx)]
    viol, point = _search_bound(ctx, lhs, rhs, require=require)
    diagnosis = _bound_at_rest(ctx, lhs, rhs)
    if viol is None:
        return _Outcome("matches", sp.zeros(1, 1),
                        detail=f"no counterexample at {NUMERIC_SAMPLES} seeded samples; {diagnosis}")
    found = f"counterexample L-dot - bound = {viol:.3g} > 0 at {_fmt_point(point)}"
    also = []
    for cand in [p_ for p_ in ctx.parameters if p_ == sy.d or p_ not in sy.PHYSICAL]:
        if cand in sp.sympify(lhs - rhs).free_symbols:
            v2, p2 = _search_bound(ctx, lhs, rhs, fixed={cand: 0}, require=require)
            if v2 is None:
                return _Outcome("holds-only-if", found, {cand: sp.Integer(0)},
                                f"no counterexample at {NUMERIC_SAMPLES} seeded samples once {cand} = 0; {diagnosis}")
            also.append(f"it fails also with {cand} = 0 (L-dot - bound = {v2:.3g} at {_fmt_point(p2)})")
    return _Outcome("differs", found, detail="; ".join(also + [diagnosis]))


def _bound_at_rest(ctx, lhs, rhs) -> str:
    """Diagnosis (not a verdict): the bound against L-dot at e_c = 0 without disturbance, where the
    printed bound should be exact; a condition that makes them equal is searched as for relations."""
    rest = {sy.e4: 0, sy.e5: 0, sy.taud_1: 0, sy.taud_2: 0}
    gap = _cheap(sp.sympify(rhs - lhs).subs(rest))
    if gap == 0 or _numerically_zero(sp.Matrix([[gap]])):
        return "at e_c = 0 the bound equals L-dot"
    cond = _find_condition(ctx, sp.Matrix([[gap]]), gain_pairs=True)
    text = f"at e_c = 0, bound - L-dot = {_describe(_tidy(gap), 160)}"
    if cond:
        text += f", which vanishes only if {_describe(cond)}"
    return text


def _bound_pair(entry, ctx):
    law = ctx.printed_law()
    env = ctx.env(e_dot=law["e_dot"])
    rhs = _evaluate(entry.printed[1], env)
    planar = {sy.v: law["nu"][0], sy.omega: law["nu"][1], pr.e1dot: law["e_dot"][0], pr.e2dot: law["e_dot"][1],
              pr.e3dot: law["e_dot"][2]}
    rhs = sp.sympify(_s(rhs)).subs(planar, simultaneous=True)
    return _Pair((law["L_dot"], rhs), law["L_dot"],
                 "the derived L-dot along the closed loop under the printed law (v_c (21), tau_bar (25)-(26),"
                 " gamma (29) read as -k_d sgn(e_c) - e'_c, learning as chosen in (33)), e-dot derived,"
                 " against the printed bound on seeded samples with |tau_bar_d| <= b_d and (30)",
                 judge=_judge_bound)


for _q in ("(35)", "(36)", "(37)"):
    COMPARATORS[(_q, "L_dot bound")] = _bound_pair


@_register("(38)", "Wdot")
def _c38(entry, ctx):
    env = ctx.env(Yc=_derived_Yc(ctx))
    return _Pair(_evaluate(entry.printed, env), ctx.Q["learning_law"], "printed learning law against the derived one", bring=ctx.to_errors)


# ------------------------------------------------------------------ public API
def _explain(entry, outcome: _Outcome, how: str) -> str:
    """A short generated sentence citing the computed difference (the verdict is not decided here)."""
    v = outcome.verdict
    where = f" ({outcome.detail})" if outcome.detail else ""
    diff = _describe(outcome.difference)
    cond = _describe(outcome.condition)
    if entry.kind == "inequality":
        short = _describe(outcome.difference, 1000).split(" at ")[0]
        text = {
            "matches": f"The printed bound holds{where}.",
            "differs": f"The printed bound fails ({short} at a sampled point, given under difference)"
                       + (f"; {outcome.detail}." if outcome.detail else "."),
            "holds-only-if": f"The printed bound fails in general ({short}); {outcome.detail}.",
            "inconsistent": f"The printed bound cannot be evaluated: {outcome.detail}.",
        }[v]
    elif outcome.sentence:
        text = outcome.sentence
    else:
        text = {
            "matches": f"Printed and derived agree{where}.",
            "differs": f"Printed minus derived is {diff}{where}; no admissible value of a parameter removes it.",
            "holds-only-if": f"Printed minus derived is {diff}{where}; it vanishes identically only if {cond}.",
            "inconsistent": f"The printed formula cannot be evaluated: {outcome.detail.rstrip('.')}.",
        }[v]
    text += f" Compared: {how}."
    if entry.note:
        text += f" Reading: {entry.note}"
    return text


def _describe(x, limit=220) -> str:
    """Plain-text form of a difference: the non-zero entries of a matrix with their positions."""
    if x is None:
        return ""
    if isinstance(x, str):
        s_ = x
    elif isinstance(x, dict):
        s_ = " and ".join(f"{sp.sstr(k_)} = {sp.sstr(v_)}" for k_, v_ in x.items())
    elif isinstance(x, sp.MatrixBase):
        if x.shape == (1, 1):
            s_ = sp.sstr(x[0, 0])
        else:
            parts = [f"[{i + 1},{j + 1}]: {sp.sstr(x[i, j])}" for i in range(x.rows) for j in range(x.cols)
                     if x[i, j] != 0]
            s_ = "entries " + "; ".join(parts)
    else:
        s_ = sp.sstr(x)
    return s_ if len(s_) <= limit else s_[:limit] + " ..."


def compare(entry: pr.PrintedEquation, derived) -> ErrataEntry:
    """The verdict for one printed entry against the derivation of one model."""
    ctx = context(derived)
    try:
        fn = COMPARATORS[(entry.number, entry.quantity)]
    except KeyError:
        raise KeyError(f"no comparison defined for {entry.number} {entry.quantity!r}; known: "
                       f"{sorted(COMPARATORS)}") from None
    derived_latex = ""
    try:
        pair = fn(entry, ctx)
        derived_latex = _latex(_show(pair.derived))
        if pair.bring:
            pair = replace(pair, printed=_bring(pair.printed, pair.bring), derived=_bring(pair.derived, pair.bring))
        outcome = pair.judge(ctx, pair) if pair.judge else _judge(ctx, pair.printed, pair.derived, extra=pair.extra,
                                                                      to_nu=pair.to_nu)
        how = pair.how
    except _Inconsistent as exc:
        outcome, how = _Outcome("inconsistent", str(exc), detail=str(exc)), "the printed formula with the derived matrices"
        if not derived_latex:
            derived_latex = _latex(_show(_fallback_derived(entry, ctx)))
    diff = outcome.difference
    return ErrataEntry(
        equation=entry.number, quantity=entry.quantity, kind=entry.kind, verdict=outcome.verdict,
        printed=entry.latex, derived=derived_latex,
        difference=diff if isinstance(diff, str) else _latex(diff),
        explanation=_explain(entry, outcome, how),
        condition=_latex(_condition_expr(outcome.condition)) if outcome.condition else None,
        condition_expr=_condition_expr(outcome.condition) if outcome.condition else None,
        condition_subs=dict(outcome.condition) if outcome.condition else None,
        difference_expr=None if isinstance(diff, str) else diff,
    )


def _bring(x, mapping):
    return x if _is_scalar_zero(x) else _subs(_matrix(x), mapping)


def _show(x):
    if isinstance(x, sp.core.relational.Relational):
        return x
    if isinstance(x, tuple):
        return x[0]
    if isinstance(x, sp.MatrixBase) and x.shape == (1, 1):
        return _reduce(x[0, 0])
    if isinstance(x, sp.MatrixBase):
        return x.applyfunc(_tidy)
    return x


def _fallback_derived(entry, ctx):
    return {"tau_bar": ctx.Bbar * ctx.tau, "gamma": ctx.Q.get("gamma"), "L_dot": None}.get(entry.quantity)


def errata(derived, entries=None) -> list[dict]:
    """One record per printed entry (default: all of :data:`derivation.printed.PRINTED`) for one model."""
    entries = pr.PRINTED if entries is None else entries
    return [compare(e, derived).as_dict() for e in entries]


__all__ = ["VERDICTS", "DERIVED_SWITCHES", "ErrataEntry", "Context", "context", "compare", "errata", "COMPARATORS"]
