"""An independent second derivation through :mod:`sympy.physics.mechanics`.

The projection route of :mod:`derivation.dynamics` builds ``M``, ``C``, ``B``,
``S`` and the reduced ``Mbar``, ``Cbar``, ``Bbar`` by hand.  This module builds
the *same robot* again from the model data only -- frames, points, rigid bodies,
loads and velocity constraints -- and lets SymPy's own multibody code form the
equations of motion.  Nothing from :mod:`derivation.dynamics` is used here.

The mechanical system built from a :class:`~derivation.model.RobotModel`:

* inertial frame ``N`` with origin ``O``; robot frame ``B`` rotated by the
  heading ``theta`` about ``N.z``; the pose point ``P`` at ``x N.x + y N.y``;
* each :class:`~derivation.model.RigidBody` with non-zero mass or inertia: a
  mechanics ``RigidBody`` in frame ``B`` with its mass centre at
  ``P + a B.x + b B.y`` (``com = (a, b)``) and central inertia ``inertia`` about
  ``B.z`` (the only axis a planar chassis turns about);
* each entry ``(I_s, angle)`` of ``spins``: a massless rotor frame turned by
  ``angle`` about the lateral axis ``B.y``, with inertia ``I_s`` about that axis
  and its centre at the body's ``com``;
* a :class:`~derivation.model.Force`: the force ``scale * input * (dir_a B.x +
  dir_b B.y)`` at the robot-frame point ``P + a B.x + b B.y``;
* a :class:`~derivation.model.Torque`: a motor between the chassis and a frame
  turned by ``angle`` about ``B.y``: torque ``+scale*input*B.y`` on that frame
  and the reaction ``-scale*input*B.y`` on the chassis.  The reaction is about a
  horizontal axis and, since the chassis only yaws, does no work (it is kept
  because it is the physically right load, and it drops out by itself);
* the Pfaffian constraints ``A(q) qdot = 0`` as velocity constraints.

Three routes are offered (``route=``):

``"kane"`` (default)
    :class:`~sympy.physics.mechanics.KanesMethod` with the generalized speeds
    equal to the coordinate rates, ``u_i = qdot_i``.  ``len(constraints)`` of
    them are declared dependent (chosen automatically so that the block of
    ``A`` that multiplies them is invertible, preferring a constant
    determinant; pass ``dependent=`` to choose).  Kane's mass matrix then
    includes the differentiated constraints and gives *all* ``qddot``.  The
    velocity definitions ``V`` of the model enter only to express the state:
    ``qdot`` is the solution of ``A qdot = 0, V qdot = nu``.
``"kane-quasi"``
    KanesMethod with quasi-velocities as generalized speeds: ``u = [nu; w]``
    defined by the kinematic differential equations ``V qdot = nu`` and
    ``A qdot = w``, with ``w`` dependent and the velocity constraints ``w = 0``.
    The independent block of Kane's equations *is* the reduced dynamics in the
    model's ``nu = (v, omega)``: ``reduced_mass_matrix`` (``Mbar``) and
    ``reduced_forcing`` (``Bbar tau - Cbar nu``).
``"lagrange"``
    :class:`~sympy.physics.mechanics.LagrangesMethod` with ``nonhol_coneqs``
    and the Lagrangian ``L = T`` (planar, no potential); solving the augmented
    system gives ``qddot`` and the multipliers.

Sign of the multipliers.  ``LagrangesMethod.mass_matrix`` is ``[M, -A^T]``
(``lam_coeffs = -A``, SymPy issue #30215), so the multipliers ``lam_sympy``
obtained by solving ``mass_matrix_full * [qdot; qddot; lam] = forcing_full``
satisfy ``M qddot + C qdot = B tau + A^T lam_sympy``.  The project's convention
(eq. (1), :mod:`derivation.dynamics`) is ``M qddot + C qdot = B tau - A^T lam``,
so ``lam = -lam_sympy``; :attr:`MechanicsEquations.lam` is already in the
project's convention (and ``lam_sympy`` is kept beside it).  Note that SymPy's
own ``LagrangesMethod.eom`` uses the opposite sign to its ``mass_matrix``
(``eom = M qddot - f + A^T lam``): with ``eom`` the multipliers would coincide
with the project's.

All results are returned in the model's own symbols (coordinates, rate
symbols, ``nu``, inputs and parameters), so they can be subtracted from the
projection route's.  Numeric evaluators solve the linear systems with NumPy at
a point, which avoids symbolic inversion of the larger mass matrices.
"""
from __future__ import annotations

from dataclasses import dataclass, field
from itertools import combinations
from typing import Callable

import numpy as np
import sympy as sp
from sympy.physics.mechanics import (
    KanesMethod,
    LagrangesMethod,
    Lagrangian,
    Particle,
    Point,
    ReferenceFrame,
    RigidBody as MechRigidBody,
    dynamicsymbols,
    inertia,
    msubs,
)

from .model import Force, RobotModel, Torque

ROUTES = ("kane", "kane-quasi", "lagrange")


class CrosscheckError(ValueError):
    """The model cannot be built in sympy.physics.mechanics as asked."""


# ----------------------------------------------------------------------------- system
@dataclass
class _System:
    """The mechanics objects built from a model (shared by every route)."""

    model: RobotModel
    q: list  # dynamicsymbols q_i(t), in the model's coordinate order
    to_dyn: dict  # model coordinate symbol -> q_i(t)
    N: ReferenceFrame
    B: ReferenceFrame
    O: Point
    P: Point
    bodies: list
    loads: list
    constraints: list  # A(q) qdot expressions in q_i(t), q_i'(t)


def _dyn(model: RobotModel, expr):
    """A model expression (coordinates, rates) in dynamicsymbols q(t), q'(t)."""
    t = dynamicsymbols._t
    mapping = {}
    for c in model.coordinates:
        f = dynamicsymbols(c.symbol.name)
        mapping[c.rate] = f.diff(t)
        mapping[c.symbol] = f
    return sp.sympify(expr).subs(mapping, simultaneous=True)


def build_system(model: RobotModel) -> _System:
    """Frames, points, bodies and loads of ``model`` in sympy.physics.mechanics."""
    model.validate()
    t = dynamicsymbols._t
    q = [dynamicsymbols(c.symbol.name) for c in model.coordinates]
    to_dyn = {c.symbol: f for c, f in zip(model.coordinates, q)}
    x, y, th = (to_dyn[p] for p in model.pose)

    N = ReferenceFrame("N")
    B = ReferenceFrame("B")
    B.orient_axis(N, N.z, th)
    O = Point("O")
    O.set_vel(N, 0)
    P = O.locatenew("P", x * N.x + y * N.y)
    P.set_vel(N, P.pos_from(O).dt(N))

    def robot_point(name, pair):
        a, b = (_dyn(model, e) for e in pair)
        pt = P.locatenew(name, a * B.x + b * B.y)
        pt.set_vel(N, pt.pos_from(O).dt(N))
        return pt

    def lateral_frame(name, angle):
        F = ReferenceFrame(name)
        F.orient_axis(B, B.y, _dyn(model, angle))
        return F

    bodies, loads = [], []
    for body in model.bodies:
        G = robot_point(f"G_{body.name}", body.com)
        mass, izz = sp.sympify(body.mass), sp.sympify(body.inertia)
        if izz != 0:
            bodies.append(MechRigidBody(body.name, G, B, mass, (inertia(B, 0, 0, izz), G)))
        elif mass != 0:
            bodies.append(Particle(body.name, G, mass))
        for k, (spin_inertia, angle) in enumerate(body.spins):
            W = lateral_frame(f"W_{body.name}_{k}", angle)
            bodies.append(
                MechRigidBody(f"{body.name}_spin{k}", G, W, 0, (inertia(W, 0, sp.sympify(spin_inertia), 0), G))
            )
    for k, u in enumerate(model.inputs):
        if isinstance(u, Force):
            pt = robot_point(f"F{k}", u.point)
            da, db = (_dyn(model, e) for e in u.direction)
            loads.append((pt, _dyn(model, u.scale) * u.input * (da * B.x + db * B.y)))
        elif isinstance(u, Torque):
            Tf = lateral_frame(f"T{k}", u.angle)
            torque = _dyn(model, u.scale) * u.input * B.y
            loads.append((Tf, torque))
            loads.append((B, -torque))  # reaction on the chassis (does no planar work)
        else:  # pragma: no cover - validate() already refuses this
            raise CrosscheckError(f"input {u!r}: must be a Force or a Torque")
    constraints = [_dyn(model, c) for c in model.constraints]
    return _System(model, q, to_dyn, N, B, O, P, bodies, loads, constraints)


# ----------------------------------------------------------------------------- results
@dataclass
class MechanicsEquations:
    """Equations of motion of a model formed by sympy.physics.mechanics.

    Symbolic attributes are in the model's symbols.  The state on the
    constraint manifold is ``(q, nu)``; ``qdot_of_nu`` is ``qdot`` there
    (the solution of ``A qdot = 0, V qdot = nu``).

    ``mass_matrix``/``forcing``
        the linear system the route solves, ``mass_matrix * unknowns = forcing``
        with ``unknowns`` = ``qddot`` (``"kane"``), ``[nudot; wdot]``
        (``"kane-quasi"``) or ``[qddot; lam_sympy]`` (``"lagrange"``); its
        entries depend on ``q``, the rate symbols (or ``nu``), inputs and
        parameters.
    """

    model: RobotModel
    route: str
    method: object  # the KanesMethod / LagrangesMethod instance
    system: _System
    mass_matrix: sp.Matrix
    forcing: sp.Matrix
    dependent: tuple = ()  # rate symbols declared dependent ("kane")
    reduced_mass_matrix: sp.Matrix | None = None  # "kane-quasi": Mbar
    reduced_forcing: sp.Matrix | None = None  # "kane-quasi": Bbar tau - Cbar nu
    _cache: dict = field(default_factory=dict, repr=False)

    # -- state substitution ---------------------------------------------------------
    @property
    def qdot_of_nu(self) -> sp.Matrix:
        """qdot on the manifold: the solution of ``A qdot = 0, V qdot = nu`` (computed on first use)."""
        if "qdot_of_nu" not in self._cache:
            self._cache["qdot_of_nu"] = _qdot_of_nu(self.model)
        return self._cache["qdot_of_nu"]

    @property
    def on_manifold(self) -> dict:
        """{rate symbol: expression in nu}."""
        return dict(zip(self.model.qdot, self.qdot_of_nu))

    def _in_nu(self, expr):
        if self.route == "kane-quasi":
            return expr  # already in nu
        return expr.subs(self.on_manifold, simultaneous=True)

    # -- symbolic results -------------------------------------------------------------
    def solution(self) -> sp.Matrix:
        """``mass_matrix^{-1} forcing`` on the manifold, symbolically (no simplification)."""
        if "solution" not in self._cache:
            MM = self._in_nu(self.mass_matrix)
            F = self._in_nu(self.forcing)
            self._cache["solution"] = MM.LUsolve(F)
        return self._cache["solution"]

    def qddot(self) -> sp.Matrix:
        """Accelerations of all coordinates in (q, nu, tau, parameters), unsimplified."""
        n = len(self.model.coordinates)
        if self.route == "kane-quasi":
            nudot = self.reduced_mass_matrix.LUsolve(self.reduced_forcing)
            S = self.qdot_of_nu.jacobian(self.model.nu)
            Sdot = S.applyfunc(self.model.rate_of).subs(self.on_manifold, simultaneous=True)
            return Sdot * self.model.nu + S * nudot
        return self.solution()[:n, :]

    def lam(self) -> sp.Matrix:
        """Constraint multipliers in the project's convention (``M qddot + C qdot = B tau - A^T lam``)."""
        return -self.lam_sympy()

    def lam_sympy(self) -> sp.Matrix:
        """Multipliers as SymPy's ``mass_matrix_full`` defines them (``... = B tau + A^T lam_sympy``)."""
        if self.route != "lagrange":
            raise CrosscheckError(f"route {self.route!r} has no multipliers; use route='lagrange'")
        n = len(self.model.coordinates)
        return self.solution()[n:, :]

    # -- numeric evaluators ------------------------------------------------------------
    def numeric(self) -> Callable:
        """``f(q, nu, tau, params) -> (qddot, lam_or_None)`` with NumPy arrays, ordered as
        ``model.q``, ``model.nu``, ``model.input_symbols``, ``model.parameters``.

        ``qdot`` is obtained by solving ``[A; V] qdot = [0; nu]`` numerically; the
        route's mass matrix is then solved at the point with ``numpy.linalg.solve``.
        """
        if "numeric" in self._cache:
            return self._cache["numeric"]
        m = self.model
        n, k = len(m.coordinates), len(m.constraints)
        rates = list(m.qdot)
        A = sp.Matrix([[sp.diff(sp.sympify(c), r) for r in rates] for c in m.constraints])
        V = sp.Matrix([[sp.diff(sp.sympify(e), r) for r in rates] for _, e in m.velocities])
        frame_f = sp.lambdify([list(m.q), list(m.parameters)], A.col_join(V), "numpy")
        q_args = [list(m.q), list(m.nu) if self.route == "kane-quasi" else rates,
                  list(m.input_symbols), list(m.parameters)]
        MM_f = sp.lambdify(q_args, self.mass_matrix, "numpy")
        F_f = sp.lambdify(q_args, self.forcing, "numpy")
        if self.route == "kane-quasi":
            # d/dt qdot = d/dt (S nu): use Kane's full kinematics q' = S nu
            S = self.qdot_of_nu.jacobian(m.nu)
            Sdot_nu = S.applyfunc(m.rate_of).subs(self.on_manifold, simultaneous=True) * m.nu
            S_f = sp.lambdify([list(m.q), list(m.parameters)], S, "numpy")
            Sdn_f = sp.lambdify([list(m.q), list(m.nu), list(m.parameters)], Sdot_nu, "numpy")

        def f(qv, nuv, tauv, pv):
            qv, nuv, tauv, pv = (np.asarray(a, dtype=float).ravel() for a in (qv, nuv, tauv, pv))
            if self.route == "kane-quasi":
                MM = np.asarray(MM_f(qv, nuv, tauv, pv), dtype=float)
                F = np.asarray(F_f(qv, nuv, tauv, pv), dtype=float).ravel()
                sol = np.linalg.solve(MM, F)
                nudot = sol[: len(nuv)]
                qdd = (np.asarray(Sdn_f(qv, nuv, pv), dtype=float).ravel()
                       + np.asarray(S_f(qv, pv), dtype=float) @ nudot)
                return qdd, None
            frame = np.asarray(frame_f(qv, pv), dtype=float)
            qd = np.linalg.solve(frame, np.concatenate([np.zeros(k), nuv]))
            MM = np.asarray(MM_f(qv, qd, tauv, pv), dtype=float)
            F = np.asarray(F_f(qv, qd, tauv, pv), dtype=float).ravel()
            sol = np.linalg.solve(MM, F)
            lam = -sol[n:] if self.route == "lagrange" else None  # project's sign
            return sol[:n], lam

        self._cache["numeric"] = f
        return f


# ----------------------------------------------------------------------------- helpers
def _to_model(model: RobotModel, system: _System, expr, speeds: dict | None = None):
    """Replace q''(t), q'(t), q(t) (and the speeds u(t)) by the model's symbols."""
    t = dynamicsymbols._t
    mapping = {}
    for c, f in zip(model.coordinates, system.q):
        mapping[f.diff(t, 2)] = c.acceleration
        mapping[f.diff(t)] = c.rate
    if speeds:
        mapping.update(speeds)
    mapping.update({f: c.symbol for c, f in zip(model.coordinates, system.q)})
    return msubs(expr, mapping)


def _velocity_frame(model: RobotModel):
    rates = list(model.qdot)
    A = sp.Matrix([[sp.diff(sp.sympify(c), r) for r in rates] for c in model.constraints])
    V = sp.Matrix([[sp.diff(sp.sympify(e), r) for r in rates] for _, e in model.velocities])
    return A, V


def _qdot_of_nu(model: RobotModel) -> sp.Matrix:
    """qdot on the manifold: the solution of A qdot = 0, V qdot = nu."""
    A, V = _velocity_frame(model)
    rhs = sp.zeros(A.rows, 1).col_join(model.nu)
    sol = A.col_join(V).LUsolve(rhs)
    return sol.applyfunc(lambda e: sp.trigsimp(sp.cancel(sp.expand(e))))


def choose_dependent(model: RobotModel) -> tuple:
    """Rate symbols to declare dependent: the block of ``A`` multiplying them must be
    invertible.  A block with a determinant free of the coordinates is preferred
    (no singular configurations); among equals, later coordinates are taken."""
    A, _ = _velocity_frame(model)
    rates = list(model.qdot)
    k, n = A.rows, len(rates)
    coords = set(model.q)
    fallback = None
    for cols in combinations(reversed(range(n)), k):
        det = sp.trigsimp(sp.expand(A[:, list(cols)].det()))
        if det == 0:
            continue
        if not (det.free_symbols & coords):
            return tuple(rates[c] for c in sorted(cols))
        if fallback is None:
            fallback = tuple(rates[c] for c in sorted(cols))
    if fallback is None:
        raise CrosscheckError(f"model {model.name!r}: the constraint Jacobian has no invertible {k}x{k} block")
    return fallback


def vanishes(expr) -> bool:
    """True when ``expr`` (scalar or matrix) is identically zero.

    Rational functions of ``sin(a)``, ``cos(a)`` of plain symbols ``a`` are
    decided exactly: with ``s_a = sin(a)``, ``c_a = cos(a)`` the numerator must
    reduce to zero modulo ``s_a^2 + c_a^2 - 1`` (faster and surer than
    ``trigsimp``).  Anything else falls back to expand + cancel + trigsimp."""
    if isinstance(expr, sp.MatrixBase):
        return all(vanishes(e) for e in expr)
    e = sp.sympify(expr)
    if e == 0:
        return True
    trig = e.atoms(sp.sin, sp.cos)
    args = {f.args[0] for f in trig}
    if e.has(sp.tan, sp.cot, sp.sec, sp.csc) or not all(isinstance(a, sp.Symbol) for a in args):
        return sp.trigsimp(sp.cancel(sp.expand(e))) == 0
    sc = {a: (sp.Dummy(f"s_{a}"), sp.Dummy(f"c_{a}")) for a in args}
    e = e.subs({f: sc[f.args[0]][0 if isinstance(f, sp.sin) else 1] for f in trig}, simultaneous=True)
    num, _ = sp.fraction(sp.cancel(sp.together(e)))
    if not args:
        return sp.expand(num) == 0
    gens = [g for a in args for g in sc[a]]
    ideal = [s_ ** 2 + c_ ** 2 - 1 for s_, c_ in sc.values()]
    _, rem = sp.reduced(sp.expand(num), ideal, *gens)
    return sp.expand(rem) == 0


# ----------------------------------------------------------------------------- routes
def mechanics_equations(model: RobotModel, route: str = "kane", dependent=None) -> MechanicsEquations:
    """Form the equations of motion of ``model`` with sympy.physics.mechanics.

    ``route`` is one of ``"kane"`` (generalized speeds = coordinate rates, some of
    them dependent), ``"kane-quasi"`` (generalized speeds = ``nu`` and the
    constraint quasi-velocities) or ``"lagrange"`` (LagrangesMethod with
    ``nonhol_coneqs``, gives the multipliers).  ``dependent`` (``"kane"`` only):
    the rate symbols to declare dependent; chosen by :func:`choose_dependent`
    when omitted.
    """
    if route not in ROUTES:
        raise CrosscheckError(f"route must be one of {ROUTES}, got {route!r}")
    if dependent is not None and route != "kane":
        raise CrosscheckError(f"dependent= only applies to route='kane', got route={route!r}")
    system = build_system(model)
    if route == "kane":
        return _kane_rates(model, system, dependent)
    if route == "kane-quasi":
        return _kane_quasi(model, system)
    return _lagrange(model, system)


def lagrange_equations(model: RobotModel) -> MechanicsEquations:
    """``mechanics_equations(model, route="lagrange")``: LagrangesMethod with the
    Pfaffian constraints as ``nonhol_coneqs``; ``.lam()`` gives the multipliers in
    the project's convention."""
    return mechanics_equations(model, route="lagrange")


def _kane_rates(model, system, dependent) -> MechanicsEquations:
    t = dynamicsymbols._t
    rates = list(model.qdot)
    dependent = tuple(dependent) if dependent is not None else choose_dependent(model)
    unknown = [d for d in dependent if d not in rates]
    if unknown or len(set(dependent)) != len(model.constraints):
        raise CrosscheckError(
            f"dependent must be {len(model.constraints)} distinct rate symbols of {rates}, got {dependent}"
        )
    u = [dynamicsymbols(f"u_{c.symbol.name}") for c in model.coordinates]
    rate_to_u = dict(zip(rates, u))
    u_dep = [rate_to_u[d] for d in dependent]
    u_ind = [ui for ui in u if ui not in u_dep]
    qd = [f.diff(t) for f in system.q]
    kd = [ui - qdi for ui, qdi in zip(u, qd)]
    vc = [msubs(c, dict(zip(qd, u))) for c in system.constraints]
    kane = KanesMethod(system.N, q_ind=system.q, u_ind=u_ind, kd_eqs=kd, u_dependent=u_dep,
                       velocity_constraints=vc)
    kane.kanes_equations(system.bodies, system.loads)
    speeds = dict(zip(u, rates))
    MM = _to_model(model, system, kane.mass_matrix, speeds)
    F = _to_model(model, system, kane.forcing, speeds)
    # Kane orders the speeds as u_ind + u_dep: reorder columns to the coordinate order
    order = u_ind + u_dep
    perm = [order.index(ui) for ui in u]
    MM = MM[:, perm]
    return MechanicsEquations(model, "kane", kane, system, MM, F, dependent)


def _kane_quasi(model, system) -> MechanicsEquations:
    t = dynamicsymbols._t
    p, k = len(model.velocities), len(model.constraints)
    nu_dyn = [dynamicsymbols(f"nu_{s.name}") for s in model.nu]
    w_dyn = [dynamicsymbols(f"w{i + 1}") for i in range(k)]
    # qdot = [A; V]^{-1} [w; nu]: solve once, symbolically, and tidy
    A, V = _velocity_frame(model)
    frame_inv = A.col_join(V).LUsolve(sp.eye(k + p)).applyfunc(lambda e: sp.trigsimp(sp.cancel(sp.expand(e))))
    speeds_model = sp.Matrix([*[sp.Symbol(f"_w{i}") for i in range(k)], *model.nu])
    qdot_expr = frame_inv * speeds_model
    dyn_speeds = {s: f for s, f in zip(speeds_model, [*w_dyn, *nu_dyn])}
    qd = [f.diff(t) for f in system.q]
    kd = [qdi - _dyn(model, e).subs(dyn_speeds) for qdi, e in zip(qd, qdot_expr)]
    kane = KanesMethod(system.N, q_ind=system.q, u_ind=nu_dyn, kd_eqs=kd, u_dependent=w_dyn,
                       velocity_constraints=list(w_dyn))
    kane.kanes_equations(system.bodies, system.loads)
    back = {**{f: s for f, s in zip(nu_dyn, model.nu)}, **{f: 0 for f in w_dyn}}
    MM = _to_model(model, system, kane.mass_matrix, back)
    F = _to_model(model, system, kane.forcing, back)
    tidy = lambda e: sp.trigsimp(sp.cancel(sp.expand(e)))  # noqa: E731
    Mbar = MM[:p, :p].applyfunc(tidy)
    Fbar = F[:p, :].applyfunc(tidy)
    out = MechanicsEquations(model, "kane-quasi", kane, system, MM, F,
                             reduced_mass_matrix=Mbar, reduced_forcing=Fbar)
    out._cache["qdot_of_nu"] = frame_inv[:, k:] * model.nu
    return out


def _lagrange(model, system) -> MechanicsEquations:
    L = Lagrangian(system.N, *system.bodies)
    lm = LagrangesMethod(L, system.q, forcelist=system.loads, bodies=system.bodies, frame=system.N,
                         nonhol_coneqs=system.constraints)
    lm.form_lagranges_equations()
    n = len(model.coordinates)
    # mass_matrix_full * [qdot; qddot; lam] = forcing_full; drop the kinematic block
    MM = _to_model(model, system, lm.mass_matrix_full[n:, n:])
    F = _to_model(model, system, lm.forcing_full[n:, :])
    return MechanicsEquations(model, "lagrange", lm, system, MM, F)


__all__ = [
    "ROUTES",
    "CrosscheckError",
    "MechanicsEquations",
    "build_system",
    "choose_dependent",
    "lagrange_equations",
    "mechanics_equations",
    "vanishes",
]
