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
from .model import (PLANAR, Force, ModelError, RigidBody, RobotModel, Torque, coordinate, forward_speed,
                    lateral_no_slip)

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


# --------------------------------------------------------------------------- the supported class

#: What the NN control law of the paper (and so the toolbox) supports, checked by
#: :func:`check_model`; each item is named in the message of a model that breaks it.
SUPPORTED_CLASS = (
    "planar: the first three coordinates are the pose (x, y, heading theta) of a point of the robot",
    "Pfaffian constraints A(q) qdot = 0 (linear and homogeneous in the rates) that leave exactly two "
    "independent speeds",
    "the two speeds are nu = (v, omega): v = the forward speed of the pose point (cos(theta) xdot + "
    "sin(theta) ydot), omega = the heading rate thetadot; other symbols for them are renamed to v, omega",
    "two inputs (Force or Torque), renamed to tau_r, tau_l in the order given",
    "parameters are plain symbols, not named like the toolbox's own symbols (gains, errors, reference, ...)",
    "nominal values (optional) are finite numbers for parameters of the model; a mass or an inertia "
    "(a parameter that is a body's mass, yaw inertia or spin inertia) must be > 0",
    "well posed (derivation.wellposed): expressions of bounded size; masses and inertias constant, >= 0 "
    "and carrying a parameter; [A; V] invertible and Mbar = S^T M S positive definite",
)


def _reserved_names() -> set[str]:
    names = {str(v) for v in vars(S).values() if isinstance(v, sp.Symbol)}
    names -= {str(p) for p in S.PHYSICAL}
    return names | {"t"}


def _reserved(name: str) -> bool:
    import re

    return name in _reserved_names() or re.fullmatch(
        r"(W|Wdot|gamma_|phitilde_|vc_|vcdot_|taubar_)\d+", name) is not None


def _mass_and_inertia_parameters(model: RobotModel) -> dict[str, str]:
    """``{parameter name: 'mass' | 'inertia'}`` for parameters that are a body's mass,
    yaw inertia or spin inertia on their own (a bare symbol)."""
    kinds: dict[str, str] = {}
    for body in model.bodies:
        for value, kind in [(body.mass, "mass"), (body.inertia, "inertia"),
                            *[(inertia, "inertia") for inertia, _ in body.spins]]:
            value = sp.sympify(value)
            if isinstance(value, sp.Symbol) and value in model.parameters:
                kinds.setdefault(str(value), kind)
    return kinds


def _number(value):
    if isinstance(value, bool):
        return None
    try:
        out = float(value)
    except (TypeError, ValueError, OverflowError):
        return None
    return out if out == out and abs(out) != float("inf") else None


def _class_problems(model: RobotModel) -> list[str]:
    from .zero import is_identically_zero

    found: list[str] = []
    coords = [c.symbol for c in model.coordinates]
    rates = {c.symbol: c.rate for c in model.coordinates}
    if len(model.pose) != 3:
        found.append(f"planar: pose must be (x, y, heading), got {len(model.pose)} entries")
    elif tuple(coords[:3]) != tuple(model.pose):
        found.append(f"planar: the first three coordinates must be the pose {tuple(map(str, model.pose))} "
                     f"in this order, got {tuple(map(str, coords[:3]))}")
    n, k = len(coords), len(model.constraints)
    if n - k != 2:
        found.append(f"two independent speeds: {n} coordinates with {k} constraints leave {n - k} "
                     "(the NN law needs exactly two: v and omega)")
    if len(model.inputs) != 2:
        found.append(f"two inputs: the model has {len(model.inputs)} "
                     f"({', '.join(str(getattr(u, 'input', u)) for u in model.inputs)}); the NN law maps the "
                     "two reduced torques to exactly two inputs (B_bar must be square)")
    if len(model.velocities) == 2 and len(model.pose) == 3 and all(p in rates for p in model.pose):
        x, y, th = model.pose
        wanted = (sp.cos(th) * rates[x] + sp.sin(th) * rates[y], rates[th])
        what = ("the forward speed of the pose point, cos(theta) xdot + sin(theta) ydot", "the heading rate")
        for i, ((sym, expr), want, desc) in enumerate(zip(model.velocities, wanted, what)):
            try:
                same = is_identically_zero(sp.sympify(expr) - want)
            except (TypeError, ValueError, sp.SympifyError):
                same = False
            if not same:
                found.append(f"speeds: velocity {i + 1} ({sym}) must be {desc}, got {expr}: the tracking law "
                             "and its Lyapunov proof are written for nu = (v, omega)")
    seen = set()
    for p in model.parameters:
        if not isinstance(p, sp.Symbol):
            found.append(f"parameters: {p} is not a plain symbol")
            continue
        if str(p) in seen:
            found.append(f"parameters: {p} appears twice")
        seen.add(str(p))
        if _reserved(str(p)):
            found.append(f"parameters: the name {p} is one of the toolbox's own symbols (gains, errors, "
                         "reference, speeds, weights); rename it")
    kinds = _mass_and_inertia_parameters(model)
    params = {str(p) for p in model.parameters}
    for name, value in model.nominal:
        if name not in params:
            found.append(f"nominal: {name} is not a parameter of the model (parameters: "
                         f"{', '.join(sorted(params)) or 'none'})")
            continue
        v = _number(value)
        if v is None:
            found.append(f"nominal: {name} must be a finite number, got {value!r}")
        elif name in kinds and not v > 0:
            found.append(f"nominal: {name} is {'a mass' if kinds[name] == 'mass' else 'an inertia'} "
                         f"and must be > 0, got {v!r}")
        elif any(str(p) == name and p.is_positive for p in model.parameters) and not v > 0:
            found.append(f"nominal: {name} is declared positive and must be > 0, got {v!r}")
    return found


def _renamed(model: RobotModel) -> RobotModel:
    """``model`` with its speed and input symbols renamed to v, omega and tau_r, tau_l."""
    mapping: dict = {}
    for (sym, _), target in zip(model.velocities, (S.v, S.omega)):
        if sym != target:
            mapping[sym] = target
    for u, target in zip(model.inputs, (S.tau_r, S.tau_l)):
        if u.input != target:
            mapping[u.input] = target
    if not mapping:
        return model
    import dataclasses

    rep = lambda e: sp.sympify(e).xreplace(mapping)  # noqa: E731
    inputs = tuple(dataclasses.replace(u, input=rep(u.input)) for u in model.inputs)
    velocities = tuple((rep(s), e) for s, e in model.velocities)
    note = "renamed for the control law: " + ", ".join(f"{a} -> {b}" for a, b in mapping.items())
    return dataclasses.replace(model, inputs=inputs, velocities=velocities, notes=(*model.notes, note))


def check_model(model) -> RobotModel:
    """``model`` checked against the well-posedness rules (:meth:`RobotModel.problems`) and
    the supported class (:data:`SUPPORTED_CLASS`), with user-named speeds and inputs renamed
    to ``v, omega`` and ``tau_r, tau_l``.  Raises :class:`~derivation.model.ModelError` (a
    ValueError) naming every problem; does no derivation work (cheap): then the well-posedness
    of the derivation's solves (:mod:`derivation.wellposed`: expression size, masses and
    inertias, ``[A; V]`` invertible and ``Mbar`` positive definite at random exact points)."""
    if not isinstance(model, RobotModel):
        raise ModelError(getattr(model, "name", type(model).__name__),
                         [f"a model must be a derivation.model.RobotModel, got {type(model).__name__}"])
    found = model.problems()
    found += [p for p in _class_problems(model) if p not in found]
    clash = sorted(str(s) for s in ({S.v, S.omega, S.tau_r, S.tau_l} & set(model.parameters)))
    if clash:
        found.append(f"parameters: {', '.join(clash)} are the speeds'/inputs' names")
    if not found:
        from .wellposed import problems as wellposed_problems

        found = wellposed_problems(model)
    if found:
        raise ModelError(model.name, found)
    return _renamed(model)
