"""Tracking: posture error, its dynamics, the Kanayama velocity law and its rate.

* ``e_M = Rot(theta) (q_r - q)`` — the posture error in the robot frame (19).
* its dynamics are *derived* by differentiating along the model's kinematics
  ``qdot = S(q) nu`` and the reference robot's (a unicycle), then rewritten in
  the error coordinates — for general ``d``;
* ``v_c`` is Kanayama et al.'s (1990) velocity law (the design the paper adopts);
* ``vdot_c`` in closed form: the chain rule through the derived error dynamics,
  so it needs the measured velocity ``nu`` and the reference's ``vdot_r``,
  ``omegadot_r`` — never a measured acceleration.
"""
from __future__ import annotations

from dataclasses import dataclass

import sympy as sp

from . import symbols as S
from .calculus import subs_matrix, tidy, time_derivative
from .dynamics import Dynamics


@dataclass(frozen=True)
class Tracking:
    e_M: sp.Matrix  # in q and the reference pose
    error_dynamics: sp.Matrix  # edot in (e, nu, v_r, omega_r) and the model's parameters
    vc: sp.Matrix  # in (e, v_r, omega_r, gains)
    vc_dot: sp.Matrix  # in (e, nu, reference, gains)
    errors_from_state: dict  # {e_i: expression in q, q_r}
    reference_from_errors: dict  # {x_r, y_r, theta_r: expression in q and e}


def rotation(theta) -> sp.Matrix:
    c, s = sp.cos(theta), sp.sin(theta)
    return sp.Matrix([[c, s, 0], [-s, c, 0], [0, 0, 1]])


def kanayama_law(e=S.e_M) -> sp.Matrix:
    """Kanayama, Kimura, Miyazaki & Noguchi (1990): a smooth velocity command."""
    e1, e2, e3 = e
    return sp.Matrix([S.v_r * sp.cos(e3) + S.k1 * e1, S.omega_r + S.k2 * S.v_r * e2 + S.k3 * S.v_r * sp.sin(e3)])


def derive_tracking(dyn: Dynamics) -> Tracking:
    model = dyn.model
    x, y, th = model.pose
    q_pose = sp.Matrix([x, y, th])
    q_ref = sp.Matrix([S.x_r, S.y_r, S.theta_r])
    e_M = rotation(th) * (q_ref - q_pose)
    # kinematics of the robot (pose rows of S nu) and of the reference robot (18)
    pose_index = [list(model.q).index(p) for p in model.pose]
    pose_rates = (dyn.S * model.nu).extract(pose_index, [0])
    rates = dict(zip(q_pose, pose_rates))
    rates.update({S.x_r: S.v_r * sp.cos(S.theta_r), S.y_r: S.v_r * sp.sin(S.theta_r), S.theta_r: S.omega_r})
    edot_state = time_derivative(e_M, rates)
    # rewrite in error coordinates: q_r = q + Rot(theta)^T e
    back = rotation(th).T * S.e_M
    reference_from_errors = {S.x_r: x + back[0], S.y_r: y + back[1], S.theta_r: th + S.e3}
    edot = subs_matrix(edot_state, reference_from_errors).applyfunc(lambda e: sp.expand(sp.expand_trig(e)))
    edot = tidy(edot)
    leftover = edot.free_symbols & {x, y, th}
    if leftover:
        raise ValueError(f"error dynamics still depend on {sorted(map(str, leftover))}: not invariant")
    vc = kanayama_law()
    vc_dot = tidy(
        vc.jacobian(S.e_M) * edot
        + sp.diff(vc, S.v_r) * S.vdot_r
        + sp.diff(vc, S.omega_r) * S.omegadot_r
    )
    errors_from_state = dict(zip(S.e_M, e_M))
    return Tracking(e_M, edot, vc, vc_dot, errors_from_state, reference_from_errors)
