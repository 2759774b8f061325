"""Robot models as data.

A :class:`RobotModel` says *what the robot is* — generalized coordinates, rigid
bodies, where the inputs act, the Pfaffian constraints and the choice of
independent velocities — and nothing about its equations of motion.  Those are
derived from it in :mod:`derivation.dynamics`; nothing here is taken from the
paper.

Geometry is given in the *robot frame*: the frame attached to the pose point
``(x, y)`` with its first axis along the heading ``theta`` (forward) and its
second axis to the left.  A point ``(a, b)`` of the robot frame is at
``(x + a cos(theta) - b sin(theta), y + a sin(theta) + b cos(theta))``.
"""
from __future__ import annotations

from collections.abc import Mapping
from dataclasses import dataclass, field
from typing import Iterable

import sympy as sp

from . import symbols as S

Expr = sp.Expr


def _as_expr(value) -> sp.Expr:
    return sp.sympify(value)


class ModelError(ValueError):
    """An ill-posed robot model or one outside the supported class; ``problems`` lists each
    problem (every one names the assumption it breaks)."""

    def __init__(self, name: str, problems: list[str]):
        self.model_name = name
        self.problems = list(problems)
        super().__init__(f"ill-posed robot model {name!r}:\n  - " + "\n  - ".join(self.problems))


@dataclass(frozen=True)
class Coordinate:
    """A generalized coordinate and the symbol that stands for its rate."""

    symbol: sp.Symbol
    rate: sp.Symbol
    acceleration: sp.Symbol


@dataclass(frozen=True)
class RigidBody:
    """A rigid body carried by the robot.

    ``com`` is its mass centre in the robot frame; ``inertia`` its moment of
    inertia about the vertical axis through that mass centre (it turns with the
    heading).  ``spins`` adds rotations about other axes: pairs of (moment of
    inertia, angle expression), e.g. a wheel's spin about its axle.
    """

    name: str
    mass: Expr
    inertia: Expr
    com: tuple = (0, 0)
    spins: tuple = ()


@dataclass(frozen=True)
class Force:
    """An input that pushes the robot: a force ``scale * input`` along
    ``direction`` (robot frame) applied at ``point`` (robot frame), e.g. the
    traction of a driven wheel (``scale = 1/r``)."""

    input: sp.Symbol
    point: tuple
    direction: tuple = (1, 0)
    scale: Expr = 1


@dataclass(frozen=True)
class Torque:
    """An input torque ``scale * input`` acting on an angle expression of the
    coordinates (e.g. a motor on a wheel's spin angle)."""

    input: sp.Symbol
    angle: Expr
    scale: Expr = 1


@dataclass(frozen=True, repr=False)
class RobotModel:
    """Everything that defines a wheeled robot, as data.

    ``constraints`` are expressions that vanish along admissible motions and
    must be linear and homogeneous in the coordinate rates (Pfaffian,
    ``A(q) qdot = 0``).  ``velocities`` define the independent velocities as
    expressions linear in the rates (for the paper: ``v`` = forward speed of the
    pose point, ``omega`` = heading rate); ``S(q)`` is obtained by inverting
    ``[A; V]``, which avoids the singular bases that a null-space computation
    produces.
    """

    name: str
    description: str
    coordinates: tuple
    bodies: tuple
    inputs: tuple
    constraints: tuple
    velocities: tuple  # ((symbol, expression in rates), ...)
    parameters: tuple  # physical parameter symbols (m, I, d, R, r, ...)
    pose: tuple = (S.x, S.y, S.theta)
    notes: tuple = field(default_factory=tuple)
    #: nominal parameter values ``((name, value), ...)`` (a mapping is accepted and
    #: stored in this form): the numbers a simulation uses unless a scenario's
    #: ``[params]`` or the command line gives others.  Numbers only: they do not enter
    #: the derived equations (the parameters stay symbols), so not the cache keys either.
    nominal: tuple = ()

    def __post_init__(self) -> None:
        nominal = self.nominal
        if isinstance(nominal, Mapping):
            nominal = tuple(nominal.items())
        try:
            nominal = tuple((str(k), v) for k, v in nominal)
        except (TypeError, ValueError):
            nominal = (("<nominal>", nominal),)  # reported by problems()
        object.__setattr__(self, "nominal", nominal)

    def __repr__(self) -> str:
        return (f"RobotModel({self.name!r}: {len(self.coordinates)} coordinates "
                f"({', '.join(str(c.symbol) for c in self.coordinates)}), {len(self.bodies)} bodies, "
                f"{len(self.inputs)} inputs, {len(self.constraints)} constraints, "
                f"parameters {', '.join(map(str, self.parameters))})")

    __str__ = __repr__

    @property
    def nominal_values(self) -> dict:
        """``{parameter name: nominal value}`` (see ``nominal``)."""
        return dict(self.nominal)

    # -- convenient views ---------------------------------------------------------
    @property
    def q(self) -> sp.Matrix:
        return sp.Matrix([c.symbol for c in self.coordinates])

    @property
    def qdot(self) -> sp.Matrix:
        return sp.Matrix([c.rate for c in self.coordinates])

    @property
    def qddot(self) -> sp.Matrix:
        return sp.Matrix([c.acceleration for c in self.coordinates])

    @property
    def nu(self) -> sp.Matrix:
        return sp.Matrix([s for s, _ in self.velocities])

    @property
    def input_symbols(self) -> sp.Matrix:
        return sp.Matrix([u.input for u in self.inputs])

    # -- geometry -------------------------------------------------------------------
    def world_point(self, point) -> sp.Matrix:
        """World position of a robot-frame point (a, b)."""
        a, b = (_as_expr(p) for p in point)
        x, y, th = self.pose
        return sp.Matrix([x + a * sp.cos(th) - b * sp.sin(th), y + a * sp.sin(th) + b * sp.cos(th)])

    def world_direction(self, direction) -> sp.Matrix:
        a, b = (_as_expr(p) for p in direction)
        th = self.pose[2]
        return sp.Matrix([a * sp.cos(th) - b * sp.sin(th), a * sp.sin(th) + b * sp.cos(th)])

    def rate_of(self, expr) -> sp.Expr:
        """d/dt of an expression of the coordinates (chain rule)."""
        expr = _as_expr(expr)
        return sum((sp.diff(expr, c.symbol) * c.rate for c in self.coordinates), sp.Integer(0))

    def point_velocity(self, point) -> sp.Matrix:
        return self.world_point(point).applyfunc(self.rate_of)

    # -- validation -----------------------------------------------------------------
    def problems(self) -> list[str]:
        """Every problem of the model description (empty when well posed).  An expression too
        large (:func:`derivation.wellposed.size_problems`) is reported alone, before any work."""
        from .wellposed import size_problems

        found: list[str] = size_problems(self)
        if found:
            return found
        q = [c.symbol for c in self.coordinates]
        rates = [c.rate for c in self.coordinates]
        if len(set(q)) != len(q):
            found.append("coordinates: a coordinate symbol appears twice")
        for p in self.pose:
            if p not in q:
                found.append(f"pose: {p} is not one of the coordinates {q}")
        n, k = len(q), len(self.constraints)
        if not self.bodies:
            found.append("bodies: the model has no rigid body")
        if k >= n:
            found.append(f"constraints: {k} constraints leave no motion for {n} coordinates")
        if len(self.velocities) != n - k:
            found.append(
                f"velocities: {len(self.velocities)} independent velocities given, but {n} coordinates"
                f" with {k} constraints leave {n - k}"
            )
        known = set(q) | set(rates) | set(self.parameters)
        inputs = {u.input for u in self.inputs}
        for i, c in enumerate(self.constraints):
            c = _as_expr(c)
            unknown = c.free_symbols - known
            if unknown:
                found.append(f"constraint {i}: unknown symbols {sorted(map(str, unknown))}")
            if c.subs({rt: 0 for rt in rates}) != 0 and sp.simplify(c.subs({rt: 0 for rt in rates})) != 0:
                found.append(f"constraint {i}: not homogeneous in the rates (A(q) qdot = 0 form): {c}")
            for a in rates:
                for b in rates:
                    if sp.simplify(sp.diff(c, a, b)) != 0:
                        found.append(f"constraint {i}: not linear in the rates ({a}, {b}): {c}")
                        break
                else:
                    continue
                break
        for sym, expr in self.velocities:
            expr = _as_expr(expr)
            unknown = expr.free_symbols - known
            if unknown:
                found.append(f"velocity {sym}: unknown symbols {sorted(map(str, unknown))}")
            if any(sp.simplify(sp.diff(expr, a, b)) != 0 for a in rates for b in rates):
                found.append(f"velocity {sym}: definition is not linear in the rates: {expr}")
        for body in self.bodies:
            exprs = [_as_expr(body.mass), _as_expr(body.inertia), *map(_as_expr, body.com)]
            for inertia, angle in body.spins:
                exprs += [_as_expr(inertia), _as_expr(angle)]
            unknown = set().union(*(e.free_symbols for e in exprs)) - set(q) - set(self.parameters)
            if unknown:
                found.append(f"body {body.name}: unknown symbols {sorted(map(str, unknown))}")
            if len(body.com) != 2:
                found.append(f"body {body.name}: com must be a robot-frame pair (a, b), got {body.com}")
        for u in self.inputs:
            if isinstance(u, Force):
                parts = [*u.point, *u.direction, u.scale]
                if len(u.point) != 2 or len(u.direction) != 2:
                    found.append(f"input {u.input}: point and direction must be robot-frame pairs")
            elif isinstance(u, Torque):
                parts = [u.angle, u.scale]
            else:
                found.append(f"input {u!r}: must be a Force or a Torque")
                continue
            unknown = set().union(*(_as_expr(p).free_symbols for p in parts)) - set(q) - set(self.parameters)
            if unknown:
                found.append(f"input {u.input}: unknown symbols {sorted(map(str, unknown))}")
        if len(inputs) != len(self.inputs):
            found.append("inputs: an input symbol appears twice")
        return found

    def validate(self) -> "RobotModel":
        """``self`` when :meth:`problems` and then the well-posedness checks of the derivation's
        solves (:func:`derivation.wellposed.problems`) find nothing, else :class:`ModelError`
        (a ValueError)."""
        from .wellposed import problems as wellposed_problems

        found = self.problems() or wellposed_problems(self)
        if found:
            raise ModelError(self.name, found)
        return self


def coordinate(name: str, latex: str | None = None) -> Coordinate:
    """Make a new generalized coordinate with its rate and acceleration symbols."""
    sym = sp.Symbol(name, real=True)
    rate = sp.Symbol(f"{name}dot", real=True)
    acc = sp.Symbol(f"{name}ddot", real=True)
    if latex:
        S.LATEX_NAMES[rate] = rf"\dot{{{latex}}}"
        S.LATEX_NAMES[acc] = rf"\ddot{{{latex}}}"
    return Coordinate(sym, rate, acc)


PLANAR = (
    Coordinate(S.x, S.xdot, S.xddot),
    Coordinate(S.y, S.ydot, S.yddot),
    Coordinate(S.theta, S.thetadot, S.thetaddot),
)


def lateral_no_slip(point, pose=(S.x, S.y, S.theta), rates=(S.xdot, S.ydot, S.thetadot)) -> sp.Expr:
    """The velocity of robot-frame ``point`` normal to the heading (it must vanish
    at a wheel axle: rolling without side slip)."""
    a, b = (_as_expr(p) for p in point)
    _, _, th = pose
    xd, yd, thd = rates
    # velocity of the point: (xd - (a sin + b cos) thd, yd + (a cos - b sin) thd)
    vx = xd - (a * sp.sin(th) + b * sp.cos(th)) * thd
    vy = yd + (a * sp.cos(th) - b * sp.sin(th)) * thd
    return sp.trigsimp(sp.expand(-sp.sin(th) * vx + sp.cos(th) * vy))


def forward_speed(point=(0, 0), pose=(S.x, S.y, S.theta), rates=(S.xdot, S.ydot, S.thetadot)) -> sp.Expr:
    """The velocity of robot-frame ``point`` along the heading."""
    a, b = (_as_expr(p) for p in point)
    _, _, th = pose
    xd, yd, thd = rates
    return sp.cos(th) * xd + sp.sin(th) * yd - b * thd


def unknown_symbols(exprs: Iterable[sp.Expr], allowed: Iterable[sp.Symbol]) -> set:
    allowed = set(allowed)
    out: set = set()
    for e in exprs:
        out |= _as_expr(e).free_symbols - allowed
    return out
