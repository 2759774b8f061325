"""Section 2 of Hu & Yang *as printed*: the only place where the paper's formulas are typed in.

Every formula-bearing numbered equation (1)-(38) is transcribed here faithfully,
errors included (sign errors, missing factors, the dot on C-bar in (8), theta_c
in (12), tau-bar = S^T tau after (6), k_d minus a vector in (29), ...).  Nothing
here is corrected; :mod:`derivation.errata` compares each entry with the
derivation *by computation*.

An entry is a :class:`PrintedEquation`.  Its ``kind`` says how to read
``printed``:

``definition``
    the printed value of a quantity the derivation also derives (``printed`` is
    a SymPy expression or Matrix, or a :class:`Formula`);
``relation``
    a claimed identity ``(lhs, rhs)``;
``inequality``
    a claimed bound ``(lhs, rhs)``, i.e. ``lhs <= rhs``;
``condition``
    an assumption or a design choice ``(lhs, rhs)`` read with ``op``
    (e.g. (2) ``A qdot = 0``, (30) ``min diag(k_d) > b_d``).

Equations that only name abstract matrices (M, C, B(E), A, S, tau_d, Y, ...) are
:class:`Formula` objects: plain Python over a :class:`Placeholders` record.  With
the default :data:`PLACEHOLDERS` (SymPy ``MatrixSymbol``s at the paper's sizes:
3 coordinates, 1 constraint, 2 inputs, 3 parameters) they give the symbolic
printed formula; :mod:`derivation.errata` calls them with a record of a model's
*derived* matrices instead.  A formula that is dimensionally inconsistent as
printed raises ``sympy.ShapeError`` when it is built -- which is how the
inconsistency is detected, not by a flag.

All symbols come from :mod:`derivation.symbols`; the few that the paper uses and
the derivation does not (theta_c of (12), the rates e1dot..e3dot that (32)-(35)
leave unevaluated, the reference rates of (18), k_4min and k_dmin of (35)) are
defined below.
"""
from __future__ import annotations

from dataclasses import dataclass, field, fields
from typing import Any, Callable

import sympy as sp

from . import symbols as sy

KINDS = ("definition", "relation", "inequality", "condition")

# --- symbols that appear only in the printed text ---------------------------------
theta_c = sp.Symbol("theta_c", real=True)  # (12) prints theta_c where (11) has theta
e1dot, e2dot, e3dot = sp.symbols("e1dot e2dot e3dot", real=True)  # (32)-(35) keep e_i-dot
e_dot = sp.Matrix([e1dot, e2dot, e3dot])
xdot_r, ydot_r, thetadot_r = sp.symbols("xdot_r ydot_r thetadot_r", real=True)  # (18)
k4_min = sp.Symbol("k_4min", positive=True)  # (35): min singular value of k_4
kd_min = sp.Symbol("k_dmin", positive=True)  # (35): min singular value of k_d
L_dot = sp.Symbol("Ldot", real=True)  # the left side "L-dot" of (32)-(37)

PRINTED_ONLY = (theta_c, e1dot, e2dot, e3dot, xdot_r, ydot_r, thetadot_r, k4_min, kd_min, L_dot)
LATEX_NAMES = {
    theta_c: r"\theta_c", e1dot: r"\dot{e}_1", e2dot: r"\dot{e}_2", e3dot: r"\dot{e}_3",
    xdot_r: r"\dot{x}_r", ydot_r: r"\dot{y}_r", thetadot_r: r"\dot{\theta}_r",
    k4_min: r"k_{4\min}", kd_min: r"k_{d\min}", L_dot: r"\dot{L}",
}


def _ms(name: str, rows: int, cols: int) -> sp.MatrixSymbol:
    return sp.MatrixSymbol(name, rows, cols)


# Sizes of the paper's robot: n = 3 coordinates, one constraint, two inputs, and
# the three parameters of phi in (17).
_N, _K, _U, _P = 3, 1, 2, 3


@dataclass(frozen=True)
class Placeholders:
    """The abstract quantities the printed formulas are written in.

    The defaults are symbols at the paper's sizes; errata builds a record with
    the same field names holding a model's derived (explicit) matrices.  Fields
    whose printed meaning is already concrete (``nu``, ``tau``, ``e_c``, ``k4``,
    ``k_d``, ``tau_bar_d``) default to the objects of :mod:`derivation.symbols`.
    """

    # (1)-(8): the constrained dynamics
    M: Any = _ms("M", _N, _N)
    C: Any = _ms("C", _N, _N)
    E: Any = _ms("E", _N, _U)  # (1) calls the input matrix E ...
    B: Any = _ms("B", _N, _U)  # ... (6) and (14) call it B
    A: Any = _ms("A", _K, _N)
    S: Any = _ms("S", _N, _N - _K)
    Sdot: Any = _ms(r"\dot{S}", _N, _N - _K)
    Mdot: Any = _ms(r"\dot{M}", _N, _N)
    F: Any = _ms("F", _N, 1)
    G: Any = _ms("G", _N, 1)
    tau_d: Any = _ms(r"\tau_d", _N, 1)
    lam: Any = _ms(r"\lambda", _K, 1)
    qdot: Any = _ms(r"\dot{q}", _N, 1)
    qddot: Any = _ms(r"\ddot{q}", _N, 1)
    nu: Any = sp.ImmutableMatrix(sy.nu)
    nudot: Any = sp.ImmutableMatrix(sy.nudot)
    tau: Any = sp.ImmutableMatrix(sy.tau)
    # reduced dynamics (7)-(8), (15)-(16)
    Mbar: Any = _ms(r"\bar{M}", 2, 2)
    Cbar: Any = _ms(r"\bar{C}", 2, 2)
    Mbar_dot: Any = _ms(r"\dot{\bar{M}}", 2, 2)
    Cbar_dot: Any = _ms(r"\dot{\bar{C}}", 2, 2)
    tau_bar: Any = _ms(r"\bar{\tau}", 2, 1)
    tau_bar_d: Any = sp.ImmutableMatrix(sy.tau_d_bar)
    # regressor and network (13), (16), (23)-(28), (31)-(38)
    Y: Any = _ms("Y", 2, _P)  # Y(v, vdot)
    Yc: Any = _ms(r"Y(v_c,\dot{v}_c)", 2, _P)  # the network's regressor, (26)
    Yphi: Any = _ms(r"Y\phi", 2, 1)  # the "Y phi" of (23), defined by (24)
    phi: Any = _ms(r"\phi", _P, 1)
    W: Any = _ms("W", _P, 1)
    phitilde: Any = _ms(r"\tilde{\phi}", _P, 1)
    phitilde_dot: Any = _ms(r"\dot{\tilde{\phi}}", _P, 1)
    Gamma: Any = _ms(r"\Gamma", _P, _P)
    # tracking and control (21)-(29)
    v_c: Any = _ms("v_c", 2, 1)
    vc_dot: Any = _ms(r"\dot{v}_c", 2, 1)
    ec_dot: Any = _ms(r"\dot{e}_c", 2, 1)
    e_c: Any = sp.ImmutableMatrix(sy.e_c)
    k4: Any = sp.ImmutableMatrix(sy.K4)  # "k_4 is a diagonal positive definite design matrix"
    k_d: Any = sp.ImmutableMatrix(sy.Kd)  # "k_d is a diagonal positive definite matrix"
    gamma: Any = _ms(r"\gamma", 2, 1)
    tau_NN: Any = _ms(r"\tau_{NN}", 2, 1)
    Ldot: Any = L_dot
    e_dot: Any = sp.ImmutableMatrix(e_dot)
    k4_min: Any = k4_min
    kd_min: Any = kd_min

    @classmethod
    def names(cls) -> tuple[str, ...]:
        return tuple(f.name for f in fields(cls))


PLACEHOLDERS = Placeholders()


@dataclass(frozen=True)
class Formula:
    """A printed formula over :class:`Placeholders`.

    ``build(P)`` evaluates it with the record ``P``; a formula that is
    dimensionally inconsistent raises ``sympy.ShapeError`` (or ``TypeError`` for a
    matrix added to a scalar) for every record, including the symbolic one.
    """

    build: Callable[[Placeholders], Any]

    def __call__(self, env: Placeholders = PLACEHOLDERS):
        return self.build(env)

    def symbolic(self):
        return self.build(PLACEHOLDERS)


def _s(x):
    """The scalar of a 1 x 1 matrix expression (e.g. e_c^T k_4 e_c)."""
    if getattr(x, "shape", None) == (1, 1):
        return x[0, 0]
    return x


@dataclass(frozen=True)
class PrintedEquation:
    number: str  # "(14)"
    quantity: str  # what the entry is about ("B", "lambda", "equation of motion", ...)
    kind: str  # one of KINDS
    printed: Any  # Expr / Matrix / Formula, or (lhs, rhs) for relation, inequality, condition
    latex: str  # the formula exactly as printed
    note: str = ""  # reading of the transcription (never a verdict)
    op: str = "="  # how (lhs, rhs) is read: "=", "<=" (inequality), ">" ...

    def __post_init__(self):
        if self.kind not in KINDS:
            raise ValueError(f"kind must be one of {KINDS}, got {self.kind!r}")
        if self.kind != "definition" and not (isinstance(self.printed, tuple) and len(self.printed) == 2):
            raise ValueError(f"{self.number} {self.quantity}: a {self.kind} is printed as (lhs, rhs)")


# --- the transcription --------------------------------------------------------------
s, c = sp.sin(sy.theta), sp.cos(sy.theta)
m, I, d, R, r = sy.m, sy.I, sy.d, sy.R, sy.r
k1, k2, k3 = sy.k1, sy.k2, sy.k3
e1, e2, e3, e4, e5 = sy.e1, sy.e2, sy.e3, sy.e4, sy.e5
v_r, omega_r = sy.v_r, sy.omega_r
v1, omega = sy.v, sy.omega
norm_ec = sp.sqrt(e4**2 + e5**2)
e_c_prime = sp.Matrix([e4, k1 * e5 / (k3 * k3 * v_r)])  # (29), "k_3 k_3" as printed

_kin32 = 2 * k1 * e1 * e1dot + 2 * k1 * e2 * e2dot + 2 * k1 / k2 * sp.sin(e3)  # (32)-(35): no e3-dot


def _eq(number, quantity, kind, printed, latex, note="", op=None):
    if op is None:
        op = "<=" if kind == "inequality" else "="
    return PrintedEquation(number, quantity, kind, printed, latex, note, op)


PRINTED: tuple[PrintedEquation, ...] = (
    # ---------------------------------------------------------------- 2.1 dynamics
    _eq("(1)", "equation of motion", "relation",
        (Formula(lambda P: P.M * P.qddot + P.C * P.qdot + P.F + P.G + P.tau_d),
         Formula(lambda P: P.E * P.tau - P.A.T * P.lam)),
        r"M(q)\ddot{q} + C(q,\dot{q})\dot{q} + F(\dot{q}) + G(q) + \tau_d = E(q)\tau - A^T(q)\lambda",
        "E(q) of (1) is called B in (6) and (14)."),
    _eq("(2)", "constraint A qdot = 0", "condition",
        (Formula(lambda P: P.A * P.qdot), sp.Integer(0)),
        r"A(q)\dot{q} = 0"),
    _eq("(3)", "A S = 0", "relation",
        (Formula(lambda P: P.A * P.S), sp.Integer(0)),
        r"A(q)S(q) = 0"),
    _eq("(4)", "qdot = S v", "relation",
        (Formula(lambda P: P.qdot), Formula(lambda P: P.S * P.nu)),
        r"\dot{q} = S(q)v(t)"),
    _eq("(5)", "qdot = S v", "relation",
        (Formula(lambda P: P.qdot), Formula(lambda P: P.S * P.nu)),
        r"\dot{q} = Sv"),
    _eq("(6)", "reduced dynamics", "relation",
        (Formula(lambda P: P.S.T * P.M * P.S * P.nudot + P.S.T * (P.M * P.Sdot + P.C * P.S) * P.nu
                 + P.S.T * P.tau_d),
         Formula(lambda P: P.S.T * P.B * P.tau)),
        r"S^T MS\dot{v} + S^T (M\dot{S} + CS)v + S^T \tau_d = S^T B\tau"),
    _eq("(6)", "Mbar", "definition", Formula(lambda P: P.S.T * P.M * P.S),
        r"\bar{M} = S^T MS", "Definition printed after (6)."),
    _eq("(6)", "Cbar", "definition", Formula(lambda P: P.S.T * (P.M * P.Sdot + P.C * P.S)),
        r"\bar{C} = S^T (M\dot{S} + CS)", "Definition printed after (6)."),
    _eq("(6)", "tau_bar_d", "definition", Formula(lambda P: P.S.T * P.tau_d),
        r"\bar{\tau}_d = S^T \tau_d", "Definition printed after (6)."),
    _eq("(6)", "tau_bar", "definition", Formula(lambda P: P.S.T * P.tau),
        r"\bar{\tau} = S^T \tau", "Definition printed after (6); (6) itself has S^T B tau."),
    _eq("(7)", "reduced dynamics", "relation",
        (Formula(lambda P: P.Mbar * P.nudot + P.Cbar * P.nu + P.tau_bar_d), Formula(lambda P: P.tau_bar)),
        r"\bar{M}\dot{v} + \bar{C}v + \bar{\tau}_d = \bar{\tau}"),
    _eq("(8)", "Mbar_dot - 2 Cbar_dot", "relation",
        (Formula(lambda P: P.Mbar_dot - 2 * P.Cbar_dot),
         Formula(lambda P: P.Sdot.T * P.M * P.S - (P.Sdot.T * P.M * P.S).T + P.S.T * (P.Mdot - 2 * P.C) * P.S)),
        r"\dot{\bar{M}} - 2\dot{\bar{C}} = \dot{S}^T MS - (\dot{S}^T MS)^T + S^T (\dot{M} - 2C)S",
        "The dot on C-bar is printed on both sides of the sentence and in (8)."),
    _eq("(8)", "skew symmetry of Mbar_dot - 2 Cbar_dot", "relation",
        (Formula(lambda P: (P.Mbar_dot - 2 * P.Cbar_dot) + (P.Mbar_dot - 2 * P.Cbar_dot).T), sp.Integer(0)),
        r"(\dot{\bar{M}} - 2\dot{\bar{C}}) \text{ is skew symmetric}",
        "The claim of the sentences around (8), with the dot on C-bar as printed."),
    _eq("(8)", "skew symmetry of Mdot - 2C", "relation",
        (Formula(lambda P: (P.Mdot - 2 * P.C) + (P.Mdot - 2 * P.C).T), sp.Integer(0)),
        r"(\dot{M} - 2C) \text{ is skew symmetric}",
        "The premise stated after (8)."),
    _eq("(9)", "constraint", "condition",
        (sy.ydot * c - sy.xdot * s - d * sy.thetadot, sp.Integer(0)),
        r"\dot{y}_c \cos \theta - \dot{x}_c \sin \theta - d\dot{\theta} = 0",
        "x_c, y_c read as the pose coordinates x, y."),
    _eq("(10)", "A", "definition", sp.Matrix([[-s, c, -d]]),
        r"A(q) = [-\sin \theta \quad \cos \theta \quad -d]"),
    _eq("(11)", "S", "definition", sp.Matrix([[c, -d * s], [s, d * c], [0, 1]]),
        r"S(q) = \begin{bmatrix} \cos \theta & -d \sin \theta \\ \sin \theta & d \cos \theta \\ 0 & 1 \end{bmatrix}"),
    _eq("(12)", "kinematics", "relation",
        (sp.Matrix([sy.xdot, sy.ydot, sy.thetadot]),
         sp.Matrix([[sp.cos(theta_c), -d * sp.sin(theta_c)], [sp.sin(theta_c), d * sp.cos(theta_c)], [0, 1]])
         * sp.Matrix([v1, omega])),
        r"\dot{q} = \begin{bmatrix} \dot{x} \\ \dot{y} \\ \dot{\theta} \end{bmatrix} = \begin{bmatrix} \cos \theta_c"
        r" & -d \sin \theta_c \\ \sin \theta_c & d \cos \theta_c \\ 0 & 1 \end{bmatrix} \begin{bmatrix} v_1 \\"
        r" \omega \end{bmatrix}",
        "theta_c is a symbol of its own here; (11) has theta."),
    _eq("(13)", "regressor dynamics", "relation",
        (Formula(lambda P: P.Y * P.phi + P.tau_bar_d), Formula(lambda P: P.tau_bar)),
        r"Y(v, \dot{v})\phi + \bar{\tau}_d = \bar{\tau}"),
    _eq("(14)", "M", "definition",
        sp.Matrix([[m, 0, m * d * s], [0, m, -m * d * c], [m * d * s, -m * d * c, I]]),
        r"M(q) = \begin{bmatrix} m & 0 & md \sin \theta \\ 0 & m & -md \cos \theta \\ md \sin \theta & -md \cos"
        r" \theta & I \end{bmatrix}"),
    _eq("(14)", "C", "definition",
        sp.Matrix([[0, 0, m * d * sy.thetadot * c], [0, 0, m * d * sy.thetadot * s], [0, 0, 0]]),
        r"C(q, \dot{q}) = \begin{bmatrix} 0 & 0 & md\dot{\theta} \cos \theta \\ 0 & 0 & md\dot{\theta} \sin"
        r" \theta \\ 0 & 0 & 0 \end{bmatrix}"),
    _eq("(14)", "B", "definition",
        sp.Matrix([[c, c], [-s, s], [R, -R]]) / r,
        r"B(q) = \frac{1}{r} \begin{bmatrix} \cos \theta & \cos \theta \\ -\sin \theta & \sin \theta \\ R & -R"
        r" \end{bmatrix}"),
    _eq("(14)", "lambda", "definition",
        -m * (sy.xdot * c + sy.ydot * s) * sy.thetadot,
        r"\lambda = -m(\dot{x}_c \cos \theta + \dot{y}_c \sin \theta)\dot{\theta}",
        "In the convention of (1): M qddot + C qdot = B tau - A^T lambda."),
    _eq("(14)", "tau", "definition", sp.Matrix([sy.tau_r, sy.tau_l]),
        r"\tau = \begin{bmatrix} \tau_r \\ \tau_l \end{bmatrix}"),
    _eq("(15)", "Mbar", "definition", sp.diag(m, I - m * d**2),
        r"\bar{M} = \begin{bmatrix} m & 0 \\ 0 & I - md^2 \end{bmatrix}"),
    _eq("(15)", "Cbar", "definition", sp.zeros(2, 2),
        r"\bar{C} = \begin{bmatrix} 0 & 0 \\ 0 & 0 \end{bmatrix}"),
    _eq("(16)", "regressor dynamics", "relation",
        (Formula(lambda P: P.Mbar * P.nudot + P.Cbar * P.nu), Formula(lambda P: P.Y * P.phi)),
        r"\bar{M}\dot{v} + \bar{C}v = Y\phi"),
    _eq("(17)", "Y", "definition", sp.Matrix([[sy.vdot, 0, 0], [0, sy.omegadot, -sy.omegadot]]),
        r"Y = \begin{bmatrix} \dot{v}_1 & 0 & 0 \\ 0 & \dot{\omega} & -\dot{\omega} \end{bmatrix}",
        "A regressor is not unique: Y is judged by whether some constant phi gives Y phi = Mbar vdot + Cbar v."),
    _eq("(17)", "phi", "definition", sp.Matrix([m, I, -m * d**2]),
        r"\phi = [m \quad I \quad -md^2]^T",
        "Judged together with the printed Y: Y phi against Mbar vdot + Cbar v."),
    # ---------------------------------------------------------------- 2.2 control
    _eq("(18)", "reference kinematics", "condition",
        (sp.Matrix([xdot_r, ydot_r, thetadot_r]), sp.Matrix([v_r * sp.cos(sy.theta_r), v_r * sp.sin(sy.theta_r), omega_r])),
        r"q_r = [x_r \ y_r \ \theta_r]^T, \ \dot{x}_r = v_r \cos \theta_r, \ \dot{y}_r = v_r \sin \theta_r, \ "
        r"\dot{\theta}_r = \omega_r",
        "The reference is a unicycle; v_r > 0."),
    _eq("(19)", "e_M", "definition",
        sp.Matrix([[c, s, 0], [-s, c, 0], [0, 0, 1]]) * sp.Matrix([sy.x_r - sy.x, sy.y_r - sy.y, sy.theta_r - sy.theta]),
        r"e_M = \begin{bmatrix} e_1 \\ e_2 \\ e_3 \end{bmatrix} = \begin{bmatrix} \cos \theta & \sin \theta & 0"
        r" \\ -\sin \theta & \cos \theta & 0 \\ 0 & 0 & 1 \end{bmatrix} \begin{bmatrix} x_r - x \\ y_r - y \\"
        r" \theta_r - \theta \end{bmatrix}"),
    _eq("(20)", "error dynamics", "definition",
        sp.Matrix([omega * e2 - v1 + v_r * sp.cos(e3), -omega * e1 + v_r * sp.sin(e3), omega_r - omega]),
        r"\dot{e}_M = \begin{bmatrix} \omega e_2 - v_1 + v_r \cos e_3 \\ -\omega e_1 + v_r \sin e_3 \\ \omega_r"
        r" - \omega \end{bmatrix}"),
    _eq("(21)", "vc", "definition",
        sp.Matrix([v_r * sp.cos(e3) + k1 * e1, omega_r + k2 * v_r * e2 + k3 * v_r * sp.sin(e3)]),
        r"v_c = \begin{bmatrix} v_r \cos e_3 + k_1 e_1 \\ \omega_r + k_2 v_r e_2 + k_3 v_r \sin e_3 \end{bmatrix}"),
    _eq("(22)", "e_c", "definition", Formula(lambda P: P.v_c - P.nu),
        r"e_c = \begin{bmatrix} e_4 \\ e_5 \end{bmatrix} = v_c - v"),
    _eq("(23)", "velocity error dynamics", "relation",
        (Formula(lambda P: P.Mbar * P.ec_dot),
         Formula(lambda P: -P.Cbar * P.e_c - P.tau_bar + P.Yphi + P.tau_bar_d)),
        r"\bar{M}\dot{e}_c = -\bar{C}e_c - \bar{\tau} + Y\phi + \bar{\tau}_d",
        "Y phi here is the one defined by (24): Mbar vc_dot + Cbar v_c."),
    _eq("(24)", "Y phi", "relation",
        (Formula(lambda P: P.Yc * P.phi), Formula(lambda P: P.Mbar * P.vc_dot + P.Cbar * P.v_c)),
        r"Y\phi = \bar{M}\dot{v}_c + \bar{C}v_c",
        "'which is the regressor dynamics introduced in Eq. (16)': the regressor at (v_c, vc_dot), the one the"
        " network uses in (26); C-bar is that of (7), at the robot's velocity."),
    _eq("(25)", "tau_bar", "definition", Formula(lambda P: P.tau_NN + P.k4 * P.e_c - P.gamma),
        r"\bar{\tau} = \tau_{NN} + k_4 e_c - \gamma"),
    _eq("(26)", "tau_NN", "definition", Formula(lambda P: P.Yc * P.W),
        r"\tau_{NN} = Y(v_c, \dot{v}_c)W"),
    _eq("(27)", "closed-loop velocity error dynamics", "relation",
        (Formula(lambda P: P.Mbar * P.ec_dot),
         Formula(lambda P: -(P.k4 + P.Cbar) * P.e_c + P.Yc * P.phitilde + P.tau_bar_d + P.gamma)),
        r"\bar{M}\dot{e}_c = -(k_4 + \bar{C})e_c + Y\tilde{\phi} + \bar{\tau}_d + \gamma"),
    _eq("(28)", "phitilde", "definition", Formula(lambda P: P.phi - P.W),
        r"\tilde{\phi} = \phi - W"),
    _eq("(29)", "gamma", "definition",
        Formula(lambda P: -P.k_d - e_c_prime),
        r"\gamma(t) = -k_d - [e_4, \frac{k_1 e_5}{k_3 k_3 v_r}]^T = -k_d - e'_c",
        "k_d is 'a diagonal positive definite matrix'; e'_c = [e_4, k_1 e_5/(k_3 k_3 v_r)]^T."),
    _eq("(30)", "k_d > b_d", "condition",
        (Formula(lambda P: sp.Min(*[P.k_d[i, i] for i in range(P.k_d.shape[0])])), sy.b_d),
        r"\min(\text{diag}(k_d)) > b_d",
        "With the disturbance bound |tau_bar_d| <= b_d.", op=">"),
    # ---------------------------------------------------------------- 2.3 learning and stability
    _eq("(31)", "L", "definition",
        Formula(lambda P: k1 * (e1**2 + e2**2) + 2 * k1 / k2 * (1 - sp.cos(e3))
                + sp.Rational(1, 2) * (_s(P.e_c.T * P.Mbar * P.e_c) + _s(P.phitilde.T * P.Gamma**-1 * P.phitilde))),
        r"L = k_1(e_1^2 + e_2^2) + \frac{2k_1}{k_2}(1 - \cos e_3) + \frac{1}{2}(e_c^T \bar{M}e_c +"
        r" \tilde{\phi}^T \Gamma^{-1} \tilde{\phi})"),
    _eq("(32)", "L_dot", "relation",
        (L_dot, Formula(lambda P: _kin32 - _s(P.e_c.T * P.k4 * P.e_c)
                        + sp.Rational(1, 2) * _s(P.e_c.T * (P.Mbar - 2 * P.Cbar) * P.e_c)
                        + _s(P.phitilde.T * (P.Yc.T * P.e_c + P.Gamma**-1 * P.phitilde_dot))
                        + _s(P.e_c.T * P.tau_bar_d) + _s(P.e_c.T * P.gamma))),
        r"\dot{L} = 2k_1 e_1 \dot{e}_1 + 2k_1 e_2 \dot{e}_2 + \frac{2k_1}{k_2} \sin e_3 - e_c^T k_4 e_c +"
        r" \frac{1}{2} e_c^T (\bar{M} - 2\bar{C}) e_c + \tilde{\phi}^T (Y^T e_c + \Gamma^{-1} \dot{\tilde{\phi}})"
        r" + e_c^T \bar{\tau}_d + e_c^T \gamma",
        "For any robustifying term gamma and any phitilde-dot; e_i-dot left unevaluated as printed."),
    _eq("(33)", "learning condition", "condition",
        (Formula(lambda P: P.Yc.T * P.e_c + P.Gamma**-1 * P.phitilde_dot), sp.Integer(0)),
        r"Y^T e_c + \Gamma^{-1} \dot{\tilde{\phi}} = 0"),
    _eq("(34)", "L_dot", "relation",
        (L_dot, Formula(lambda P: _kin32 - _s(P.e_c.T * P.k4 * P.e_c) + _s(P.e_c.T * P.tau_bar_d)
                        + _s(P.e_c.T * P.gamma))),
        r"\dot{L} = 2k_1 e_1 \dot{e}_1 + 2k_1 e_2 \dot{e}_2 + \frac{2k_1}{k_2} \sin e_3 - e_c^T k_4 e_c + e_c^T"
        r" \bar{\tau}_d + e_c^T \gamma",
        "After choosing (33); any gamma."),
    _eq("(35)", "L_dot", "relation",
        (L_dot, Formula(lambda P: _kin32 - _s(P.e_c.T * e_c_prime) - _s(P.e_c.T * P.k4 * P.e_c)
                        - _s(P.e_c * (P.k_d - P.tau_bar_d)))),
        r"\dot{L} = 2k_1 e_1 \dot{e}_1 + 2k_1 e_2 \dot{e}_2 + \frac{2k_1}{k_2} \sin e_3 - e_c^T e'_c - e_c^T k_4"
        r" e_c - e_c (k_d - \bar{\tau}_d)",
        "First line of (35), after substituting (29)."),
    _eq("(35)", "L_dot bound", "inequality",
        (L_dot, Formula(lambda P: _kin32 - _s(P.e_c.T * P.k4 * P.e_c) - P.k4_min * norm_ec**2
                        - norm_ec * (P.kd_min - sy.b_d))),
        r"\dot{L} \leq 2k_1 e_1 \dot{e}_1 + 2k_1 e_2 \dot{e}_2 + \frac{2k_1}{k_2} \sin e_3 - e_c^T k_4 e_c - k_{4"
        r" \min} \|e_c\|^2 - \|e_c\| (k_{d \min} - b_d)",
        "Second line of (35); k_4min, k_dmin are the minimum singular values of k_4, k_d."),
    _eq("(36)", "L_dot bound", "inequality",
        (L_dot, Formula(lambda P: 2 * k1 * e1 * (omega * e2 - v1 + v_r * sp.cos(e3)) - _s(P.e_c.T * e_c_prime)
                        + 2 * k1 * e2 * (v_r * sp.sin(e3) - omega * e1) + 2 * k3 * v_r * (omega_r - omega) * sp.sin(e3)
                        - P.k4_min * norm_ec**2 - norm_ec**2 * (P.kd_min - sy.b_d))),
        r"\dot{L} \leq 2k_1 e_1 (\omega e_2 - v_1 + v_r \cos e_3) - e_c^T e'_c + 2k_1 e_2 (v_r \sin e_3 - \omega"
        r" e_1) + 2k_3 v_r (\omega_r - \omega) \sin e_3 - k_{4 \min} \|e_c\|^2 - \|e_c\|^2 (k_{d \min} - b_d)"),
    _eq("(37)", "L_dot bound", "inequality",
        (L_dot, Formula(lambda P: -k1**2 * e1**2 - k1 * k3 / k2 * v_r * sp.sin(e3)**2 - (k1 * e1 + e4)**2
                        - k1 / (k2 * k3 * v_r) * (k3 * v_r * sp.sin(e3) + e5)**2 - norm_ec**2 * P.k4_min
                        - norm_ec * (P.kd_min - sy.b_d))),
        r"\dot{L} \leq -k_1^2 e_1^2 - \frac{k_1 k_3}{k_2} v_r \sin e_3^2 - (k_1 e_1 + e_4)^2 - \frac{k_1}{k_2 k_3"
        r" v_r} (k_3 v_r \sin e_3 + e_5)^2 - \|e_c\|^2 k_{4 \min} - \|e_c\| (k_d - b_d)",
        "sin e_3^2 read as sin^2 e_3; the scalar k_d - b_d read as k_dmin - b_d, as the sentence after (37)"
        " ('Since k_d > b_d (Eq. (30))') does."),
    _eq("(38)", "Wdot", "definition", Formula(lambda P: -P.Gamma * P.Yc.T * P.e_c),
        r"\dot{W} = -\Gamma Y^T e_c"),
)


def by_number(number: str) -> list[PrintedEquation]:
    """The entries of equation ``number`` ("(14)" or "14")."""
    key = number if number.startswith("(") else f"({number})"
    return [e for e in PRINTED if e.number == key]


def entry(number: str, quantity: str) -> PrintedEquation:
    for e in by_number(number):
        if e.quantity == quantity:
            return e
    raise KeyError(f"no printed entry {number} {quantity!r}; entries of {number}: "
                   f"{[e.quantity for e in by_number(number)]}")


def numbers() -> tuple[str, ...]:
    seen: list[str] = []
    for e in PRINTED:
        if e.number not in seen:
            seen.append(e.number)
    return tuple(seen)
