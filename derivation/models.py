"""Model factories: the robots the project derives.

``paper``
    The robot whose kinetic energy gives *exactly* the printed inertia matrix
    M(q) of eq. (14), with the printed constraint (9).  Working backwards from
    (14): the cross terms ``m d sin(theta)``, ``-m d cos(theta)`` put the mass
    centre a distance ``d`` *behind* the pose point, and (9) puts the wheel
    axle there too, so the mass centre lies on the axle; the ``I`` in the
    (3,3) entry is then the yaw inertia about the pose point ``(x, y)``, i.e.
    ``I = I_C + m d^2``.  (The paper's words say ``I`` is about the mass centre;
    that reading is the ``com`` model.)

``com``
    The paper's words: ``(x, y)`` is the mass centre C, ``I`` the inertia about
    C, and the axle a distance ``d`` behind C so that (9) holds.  This is the
    classical model of Fierro & Lewis (1998).

``with_wheel_inertia(base)``
    A user-level extension: adds each wheel's spin angle as a coordinate, a
    rolling constraint per wheel, the wheels' spin inertia ``I_w`` and motor
    torques acting on the spin angles.  It is built from the public API only.
"""
from __future__ import annotations

import sympy as sp

from . import symbols as S
from .model import PLANAR, Force, RigidBody, RobotModel, Torque, coordinate, forward_speed, lateral_no_slip

AXLE = (-S.d, 0)  # the wheel axle's midpoint in the robot frame (from (9))
RIGHT_WHEEL = (-S.d, -S.R)
LEFT_WHEEL = (-S.d, S.R)


def _wheel_forces():
    return (
        Force(S.tau_r, RIGHT_WHEEL, (1, 0), 1 / S.r),
        Force(S.tau_l, LEFT_WHEEL, (1, 0), 1 / S.r),
    )


def _planar_velocities():
    # v: forward speed of the pose point; omega: heading rate
    return ((S.v, forward_speed((0, 0))), (S.omega, S.thetadot))


def paper() -> RobotModel:
    return RobotModel(
        name="paper",
        description=(
            "Mass centre on the wheel axle, pose point (x, y) a distance d ahead of it, "
            "I = yaw inertia about (x, y): the robot whose kinetic energy gives the printed M(q) of (14)."
        ),
        coordinates=PLANAR,
        bodies=(RigidBody("chassis", S.m, S.I - S.m * S.d**2, com=AXLE),),
        inputs=_wheel_forces(),
        constraints=(lateral_no_slip(AXLE),),
        velocities=_planar_velocities(),
        parameters=S.PHYSICAL,
        notes=("I is the yaw inertia about the pose point; the inertia about the mass centre is I - m d^2.",),
    )


def com() -> RobotModel:
    return RobotModel(
        name="com",
        description=(
            "Pose point (x, y) at the mass centre C, I = yaw inertia about C, wheel axle a distance d "
            "behind C so that constraint (9) holds (the paper's words; Fierro & Lewis' model)."
        ),
        coordinates=PLANAR,
        bodies=(RigidBody("chassis", S.m, S.I, com=(0, 0)),),
        inputs=_wheel_forces(),
        constraints=(lateral_no_slip(AXLE),),
        velocities=_planar_velocities(),
        parameters=S.PHYSICAL,
    )


I_w = sp.Symbol("I_w", positive=True)  # spin inertia of one wheel about its axle


def with_wheel_inertia(base: RobotModel, spin_inertia: sp.Symbol = I_w, name: str | None = None) -> RobotModel:
    """``base`` plus two wheels' spin inertia, with the motor torques acting on
    the wheels' spin angles (a common extension of the paper's model)."""
    phi_r = coordinate("phi_r", r"\varphi_r")
    phi_l = coordinate("phi_l", r"\varphi_l")
    S.LATEX_NAMES[spin_inertia] = "I_w"
    planar_rates = tuple(c.rate for c in base.coordinates[:3])
    rolling = tuple(
        forward_speed(point, rates=planar_rates) - S.r * wheel.rate
        for point, wheel in ((RIGHT_WHEEL, phi_r), (LEFT_WHEEL, phi_l))
    )
    wheels = (
        RigidBody("wheel_r_spin", 0, 0, com=RIGHT_WHEEL, spins=((spin_inertia, phi_r.symbol),)),
        RigidBody("wheel_l_spin", 0, 0, com=LEFT_WHEEL, spins=((spin_inertia, phi_l.symbol),)),
    )
    return RobotModel(
        name=name or f"{base.name}-wheels",
        description=base.description + " Plus the spin inertia I_w of each wheel; motors drive the wheel angles.",
        coordinates=base.coordinates + (phi_r, phi_l),
        bodies=base.bodies + wheels,
        inputs=(Torque(S.tau_r, phi_r.symbol), Torque(S.tau_l, phi_l.symbol)),
        constraints=base.constraints + rolling,
        velocities=base.velocities,
        parameters=base.parameters + (spin_inertia,),
        pose=base.pose,
        notes=base.notes,
    )


def registry() -> dict:
    """The models ``python -m derivation`` knows by name."""
    return {
        "paper": paper,
        "com": com,
        "paper-wheels": lambda: with_wheel_inertia(paper()),
    }
