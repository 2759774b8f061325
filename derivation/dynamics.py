"""Equations of motion from the constrained Lagrangian (the projection route).

From a :class:`~derivation.model.RobotModel` (data) this derives

* ``M(q)``   the inertia matrix, the Hessian of the kinetic energy in the rates;
* ``C(q, qdot)`` from the Christoffel symbols of ``M``;
* ``B(q)``   the input matrix, from the virtual power of the inputs;
* ``A(q)``   the constraint Jacobian of ``A(q) qdot = 0``;
* ``S(q)``   a basis of the admissible velocities, ``qdot = S(q) nu``, obtained by
  inverting ``[A; V]`` where ``V`` defines the independent velocities ``nu``
  (no ``Matrix.nullspace()``, which gives a basis singular at ``sin(theta) = 0``);
* ``lambda`` the constraint force, with the convention of eq. (1):
  ``M qddot + C qdot = B tau - A^T lambda``;
* the reduced ``Mbar = S^T M S``, ``Cbar = S^T (M Sdot + C S)``, ``Bbar = S^T B``
  and the skew-symmetry of ``d/dt Mbar - 2 Cbar``.
"""
from __future__ import annotations

from dataclasses import dataclass

import sympy as sp

from . import symbols as S
from .calculus import is_zero, subs_matrix, tidy
from .model import Force, ModelError, RobotModel, Torque
from .zero import is_identically_zero


@dataclass(frozen=True)
class Dynamics:
    model: RobotModel
    kinetic_energy: sp.Expr
    M: sp.Matrix
    C: sp.Matrix
    B: sp.Matrix
    A: sp.Matrix
    V: sp.Matrix
    S: sp.Matrix
    Sdot: sp.Matrix
    lam: sp.Matrix
    Mbar: sp.Matrix
    Cbar: sp.Matrix
    Bbar: sp.Matrix
    Mbar_dot: sp.Matrix
    skew: sp.Matrix
    frame_det: sp.Expr  # det [A; V]: S is regular wherever this is non-zero

    @property
    def qdot_of_nu(self) -> dict:
        """{rate symbol: its expression in nu} on the constraint manifold."""
        return dict(zip(self.model.qdot, self.S * self.model.nu))

    def nudot(self, tau=None, tau_d=None) -> sp.Matrix:
        """nudot = Mbar^{-1} (Bbar tau - Cbar nu - tau_d) (reduced forward dynamics)."""
        tau = self.model.input_symbols if tau is None else tau
        tau_d = sp.zeros(self.Mbar.rows, 1) if tau_d is None else tau_d
        return tidy(self.Mbar.LUsolve(self.Bbar * tau - self.Cbar * self.model.nu - tau_d))

    def qddot(self, tau=None) -> sp.Matrix:
        """Accelerations of all coordinates along the constrained motion."""
        return tidy(self.Sdot * self.model.nu + self.S * self.nudot(tau))


def kinetic_energy(model: RobotModel) -> sp.Expr:
    return tidy(sp.expand(kinetic_energy_raw(model)))


def kinetic_energy_raw(model: RobotModel) -> sp.Expr:
    """The kinetic energy as built (not simplified): :func:`kinetic_energy` before ``tidy``."""
    heading_rate = model.rate_of(model.pose[2])
    T = sp.Integer(0)
    for body in model.bodies:
        vel = model.point_velocity(body.com)
        T += sp.Rational(1, 2) * body.mass * (vel.T * vel)[0, 0]
        T += sp.Rational(1, 2) * body.inertia * heading_rate**2
        for inertia, angle in body.spins:
            T += sp.Rational(1, 2) * inertia * model.rate_of(angle) ** 2
    return T


def inertia_matrix(model: RobotModel, T: sp.Expr) -> sp.Matrix:
    return tidy(sp.hessian(T, list(model.qdot)))


def coriolis_matrix(model: RobotModel, M: sp.Matrix) -> sp.Matrix:
    """C_kj = sum_i c_ijk qdot_i with the Christoffel symbols of the first kind
    c_ijk = 1/2 (dM_kj/dq_i + dM_ki/dq_j - dM_ij/dq_k)."""
    q, qd = list(model.q), list(model.qdot)
    n = len(q)
    C = sp.zeros(n, n)
    for k in range(n):
        for j in range(n):
            C[k, j] = sum(
                (sp.Rational(1, 2) * (sp.diff(M[k, j], q[i]) + sp.diff(M[k, i], q[j]) - sp.diff(M[i, j], q[k])) * qd[i]
                 for i in range(n)),
                sp.Integer(0),
            )
    return tidy(C)


def input_matrix(model: RobotModel) -> sp.Matrix:
    """B_ij = d^2 P / (d qdot_i d u_j), P = virtual power of the inputs."""
    power = sp.Integer(0)
    for u in model.inputs:
        if isinstance(u, Force):
            power += u.scale * u.input * (model.world_direction(u.direction).T * model.point_velocity(u.point))[0, 0]
        elif isinstance(u, Torque):
            power += u.scale * u.input * model.rate_of(u.angle)
    power = sp.expand(power)
    rows = [[sp.diff(power, qd, u.input) for u in model.inputs] for qd in model.qdot]
    return tidy(sp.Matrix(rows))


def velocity_basis(model: RobotModel, A: sp.Matrix) -> tuple[sp.Matrix, sp.Matrix, sp.Matrix, sp.Expr]:
    """S with A S = 0 and V S = 1 from the velocity definitions V qdot = nu.

    Also returns Z, the first k columns of [A; V]^{-1}: A Z = 1, so that
    Z^T A^T lambda = lambda extracts the multiplier without inverting A A^T."""
    V = sp.Matrix([[sp.diff(sp.sympify(expr), qd) for qd in model.qdot] for _, expr in model.velocities])
    frame = A.col_join(V)
    det = tidy(frame.det())
    if is_zero(det):
        raise ModelError(model.name, ["the velocity definitions do not complete the constraints to a basis "
                                      "(det [A; V] = 0): S does not span the admissible velocities"])
    k = A.rows
    inverse = tidy(frame.LUsolve(sp.eye(frame.rows)))
    return inverse[:, k:], V, inverse[:, :k], det


def derive_dynamics(model: RobotModel) -> Dynamics:
    model.validate()
    nu = model.nu
    T = kinetic_energy(model)
    M = inertia_matrix(model, T)
    C = coriolis_matrix(model, M)
    B = input_matrix(model)
    A = tidy(sp.Matrix([[sp.diff(sp.sympify(c), qd) for qd in model.qdot] for c in model.constraints]))
    S_, V, Z, det = velocity_basis(model, A)
    problems = []
    if not is_identically_zero(A * S_):  # symbolic, confirmed at exact points: never a false "not zero"
        problems.append("A S != 0: the chosen S does not lie in the null space of A")
    if not is_identically_zero(V * S_ - sp.eye(S_.cols)):
        problems.append("V S != 1: the velocity definitions are not recovered from S")
    if problems:
        raise ModelError(model.name, problems)
    on_manifold = dict(zip(model.qdot, S_ * nu))
    Sdot = tidy(subs_matrix(S_.applyfunc(model.rate_of), on_manifold))
    C_nu = subs_matrix(C, on_manifold)
    Mbar = tidy(S_.T * M * S_)
    Cbar = tidy(S_.T * (M * Sdot + C_nu * S_))
    Bbar = tidy(S_.T * B)
    Mbar_dot = tidy(subs_matrix(Mbar.applyfunc(model.rate_of), on_manifold))
    skew = tidy(Mbar_dot - 2 * Cbar)
    # constraint force: A^T lambda = B tau - M qddot - C qdot along the motion
    nudot = tidy(Mbar.LUsolve(Bbar * model.input_symbols - Cbar * nu))
    qddot = Sdot * nu + S_ * nudot
    constraint_force = B * model.input_symbols - M * qddot - C_nu * (S_ * nu)  # = A^T lambda
    lam = tidy(Z.T * constraint_force)
    if not is_identically_zero(A.T * lam - constraint_force):
        raise ValueError(f"model {model.name!r}: the constraint force is not of the form A^T lambda")
    return Dynamics(model, T, M, C, B, A, V, S_, Sdot, lam, Mbar, Cbar, Bbar, Mbar_dot, skew, det)


def is_skew(Mat: sp.Matrix) -> bool:
    return is_zero(Mat + Mat.T)


__all__ = ["Dynamics", "derive_dynamics", "kinetic_energy", "is_skew", "S"]
