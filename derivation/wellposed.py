"""Well-posedness of a robot model, checked before any SymPy solve.

:meth:`derivation.model.RobotModel.problems` checks the *form* of a model (Pfaffian
constraints, known symbols, pairs); this module checks what the derivation's two solves
and the regressor need, cheaply and before them, so that an ill-posed model gets a
:class:`~derivation.model.ModelError` naming the assumption it breaks instead of a SymPy
traceback (``NonInvertibleMatrixError`` from ``LUsolve``) or minutes of algebra:

``size``  (:func:`size_problems`)
    every expression of the model (a body's mass, inertia, mass centre, spins; a
    constraint; a velocity definition; an input's point, direction, scale) has at most
    :data:`MAX_NODES` nodes and no integer power above :data:`MAX_POWER` of a compound base,
    the model at most :data:`MAX_TOTAL_NODES` and :data:`MAX_COORDINATES` coordinates: the derived
    quantities grow much faster than the model (an inertia with 300 nodes costs minutes).
    Counted without recursion, stopping at the limit.
``bodies``  (:func:`body_problems`)
    a body's mass, yaw inertia and spin inertias are constants (they do not depend on a
    coordinate or a rate), not negative (a number below 0, an expression SymPy knows to be
    negative, or one negative at the model's nominal values), and every term of one that is
    not zero carries a physical parameter (the regressor ``Y phi`` of the NN law needs one
    in each term: a bare number has nothing to learn).
``solves``  (:func:`solve_problems`)
    at :data:`POINTS` random exact points (every coordinate's sine and cosine from the
    rational parametrisation of :mod:`derivation.zero`, other symbols random rationals of
    their sign, parameters with a nominal value at that value) the frame ``[A; V]`` is
    invertible (else ``S`` does not exist: the velocity definitions do not complete the
    constraints to a basis) and the reduced mass matrix ``Mbar = S^T M S`` is positive
    definite (else ``Mbar.LUsolve`` fails: an admissible motion carries no kinetic energy).
    Points where a body's mass or inertia is negative (an unphysical draw of the
    parameters, e.g. ``I - m d^2`` of the ``paper`` model) are skipped.  The frame is
    called singular only when it is singular at *every* point tried (as the derivation's
    own test); ``Mbar`` is refused at the first usable point where it is not positive
    definite (with masses and inertias >= 0 it is positive semi-definite, so that means
    singular there: exactly, not within a tolerance, when every entry is rational).

:func:`problems` runs them in this order, each only when the previous ones found
nothing (the later ones need a well-formed, small model).
"""
from __future__ import annotations

import random

import sympy as sp

__all__ = ["MAX_NODES", "MAX_TOTAL_NODES", "POINTS", "problems", "size_problems", "body_problems",
           "solve_problems"]

#: Largest expression accepted in a model (tree nodes; the largest of the built-in and example
#: models has 17; an inertia of 95 nodes takes 16 s to derive, one of 295 nodes 90 s).
MAX_NODES = 120
#: Largest model accepted (the sum over its expressions; the example pioneer.py has 81).
MAX_TOTAL_NODES = 1200
#: Most generalized coordinates accepted (the frame [A; V] is inverted symbolically).
MAX_COORDINATES = 16
#: Highest integer power of a compound base (``(m + d)**1000`` has 5 nodes but expands to 1001 terms).
MAX_POWER = 12
#: Usable random points at which the solves are checked.
POINTS = 4
_DRAWS = 40
_SEED = 20261222
_DIGITS = 60


def _count_nodes(expr, limit: int) -> int:
    """Nodes of a SymPy tree, counted iteratively, stopping past ``limit`` (returns limit + 1)."""
    return _walk(expr, limit)[0]


def _walk(expr, limit: int):
    """``(nodes, first power of a compound base above MAX_POWER or None)``, counted iteratively,
    stopping past ``limit`` nodes (then the count is ``limit + 1``)."""
    count, stack, power = 0, [expr], None
    while stack:
        node = stack.pop()
        count += 1
        if count > limit:
            return limit + 1, power
        if (power is None and isinstance(node, sp.Pow) and node.exp.is_Integer and abs(int(node.exp)) > MAX_POWER
                and not node.base.is_Atom):
            power = node
        stack.extend(getattr(node, "args", ()))
    return count, power


def _items(value) -> tuple:
    """``tuple(value)``, or ``()`` for something that is not a sequence (named by RobotModel.problems())."""
    try:
        return tuple(value)
    except TypeError:
        return ()


def _labelled_expressions(model):
    """(label, raw value) of every expression of the model."""
    for body in _items(model.bodies):
        name = getattr(body, "name", body)
        yield f"body {name}: mass", getattr(body, "mass", 0)
        yield f"body {name}: inertia", getattr(body, "inertia", 0)
        for i, part in enumerate(_items(getattr(body, "com", ()))):
            yield f"body {name}: com[{i}]", part
        for j, spin in enumerate(_items(getattr(body, "spins", ()))):
            for what, part in zip(("inertia", "angle"), _items(spin)):
                yield f"body {name}: spin {j} {what}", part
    for i, c in enumerate(_items(model.constraints)):
        yield f"constraint {i}", c
    for pair in map(_items, _items(model.velocities)):
        if len(pair) == 2:
            yield f"velocity {pair[0]}", pair[1]
    for u in _items(model.inputs):
        for what in ("point", "direction"):
            for i, part in enumerate(_items(getattr(u, what, ()))):
                yield f"input {getattr(u, 'input', u)}: {what}[{i}]", part
        for what in ("angle", "scale"):
            if hasattr(u, what):
                yield f"input {getattr(u, 'input', u)}: {what}", getattr(u, what)


def _short(expr, limit: int = 60) -> str:
    text = str(expr)
    return text if len(text) <= limit else text[:limit - 3] + "..."


def size_problems(model) -> list[str]:
    """An expression larger than :data:`MAX_NODES`, a model larger than :data:`MAX_TOTAL_NODES`, more
    coordinates than :data:`MAX_COORDINATES`."""
    found, total = [], 0
    n = len(_items(model.coordinates))
    if n > MAX_COORDINATES:
        found.append(f"coordinates: {n} generalized coordinates (limit {MAX_COORDINATES}; the frame [A; V] is "
                     "inverted symbolically)")
    for label, raw in _labelled_expressions(model):
        try:
            expr = sp.sympify(raw)
        except (sp.SympifyError, TypeError, ValueError, SyntaxError):
            continue  # not an expression: named by RobotModel.problems()
        size, power = _walk(expr, MAX_NODES)
        total += size
        if size > MAX_NODES:
            found.append(f"{label}: expression too large (more than {MAX_NODES} nodes, the limit of a model "
                         "expression; the derived equations grow much faster): simplify it or give the "
                         "quantity its own parameter")
        elif power is not None:
            base = _short(power.base)
            found.append(f"{label}: the power ({base})**{power.exp} is too high (a compound base to more than "
                         f"the power {MAX_POWER} expands to too many terms): give the quantity its own parameter")
    if not found and total > MAX_TOTAL_NODES:
        found.append(f"model too large: its expressions have {total} nodes together (limit {MAX_TOTAL_NODES})")
    return found


def _body_quantities(body):
    yield "mass", body.mass
    yield "inertia", body.inertia
    for j, (inertia, _angle) in enumerate(body.spins):
        yield f"spin {j} inertia", inertia


def _nominal_subs(model) -> dict:
    values = {}
    named = {str(p): p for p in model.parameters}
    for name, value in model.nominal:
        if name in named:
            try:
                values[named[name]] = sp.Rational(float(value))
            except (TypeError, ValueError, OverflowError):
                continue  # named by check_model's nominal rule
    return values


def body_problems(model) -> list[str]:
    """Masses and inertias that are not constants, negative, or carry no parameter."""
    found = []
    coordinates = {c.symbol for c in model.coordinates} | {c.rate for c in model.coordinates}
    params = set(model.parameters)
    nominal = _nominal_subs(model)
    for body in model.bodies:
        for what, raw in _body_quantities(body):
            value = sp.sympify(raw)
            where = f"body {body.name}: {what} {value}"
            moving = sorted(map(str, value.free_symbols & coordinates))
            if moving:
                found.append(f"{where} depends on {', '.join(moving)} (a coordinate or a rate): a rigid body's mass "
                             "and inertias are constants")
                continue
            if value.is_number:
                if value.is_extended_real is not True or value.is_negative or not value.is_finite:
                    found.append(f"{where} must be a real number >= 0 (a mass or an inertia)")
                    continue
            elif value.is_extended_negative or (value.free_symbols <= set(nominal)
                                                and sp.N(value.xreplace(nominal), _DIGITS) < 0):
                found.append(f"{where} is negative{'' if value.is_extended_negative else ' at the nominal values'}"
                             ": a mass or an inertia must be >= 0")
                continue
            bare = [t for t in sp.Add.make_args(sp.expand(value)) if t != 0 and not t.free_symbols & params]
            if bare:
                found.append(f"{where}: the term {bare[0]} carries no physical parameter (the NN law learns "
                             "the parameters: make it a parameter, with a nominal value)")
    return found


# --------------------------------------------------------------------------- the solves at exact points

def _point(symbols, coordinates, nominal, rng: random.Random) -> tuple[dict, dict]:
    """(trig substitution, symbol substitution) of one random exact point."""
    trig, values = {}, {}
    for q in coordinates:
        t = sp.Rational(rng.randint(-97, 97), rng.randint(1, 89))
        trig[sp.sin(q)] = 2 * t / (1 + t**2)
        trig[sp.cos(q)] = (1 - t**2) / (1 + t**2)
        values[q] = sp.Rational(rng.randint(-97, 97), rng.randint(1, 89))  # a coordinate outside sin/cos
    for s in symbols:
        if s in nominal:
            values[s] = nominal[s]
        elif s not in values:
            value = sp.Rational(rng.randint(1, 97), rng.randint(1, 89))
            values[s] = value if s.is_positive or s.is_nonnegative or rng.random() < 0.5 else -value
    return trig, values


def _at(expr: sp.Expr, trig: dict, values: dict):
    """``expr`` (trigonometry already expanded) at the point: an exact rational, else a
    60-digit float (None at a pole or for a value that is not a finite real number)."""
    e = expr.xreplace(trig).xreplace(values)
    if e.has(sp.zoo, sp.nan, sp.oo, -sp.oo):
        return None
    if e.is_Rational:
        return e
    e = sp.N(e, _DIGITS)
    return e if e.is_number and e.is_finite and e.is_extended_real else None


def _is_zero_value(x) -> bool:
    return x == 0 if x.is_Rational else abs(x) < sp.Float("1e-40", _DIGITS)


def _show(values: dict) -> str:
    return ", ".join(f"{s} = {v}" for s, v in sorted(values.items(), key=lambda kv: str(kv[0])))


def solve_problems(model) -> list[str]:
    """``[A; V]`` singular at every point, or ``Mbar`` not positive definite at one (see the module doc)."""
    from .dynamics import kinetic_energy_raw

    qdot = list(model.qdot)
    coords = [c.symbol for c in model.coordinates]
    A = sp.Matrix([[sp.diff(sp.sympify(c), r) for r in qdot] for c in model.constraints])
    V = sp.Matrix([[sp.diff(sp.sympify(e), r) for r in qdot] for _, e in model.velocities])
    frame = A.col_join(V).applyfunc(sp.expand_trig)
    T = sp.expand_trig(kinetic_energy_raw(model))  # M = its Hessian in the rates, taken at each point
    quantities = [sp.expand_trig(sp.sympify(v)) for body in model.bodies for _, v in _body_quantities(body)]
    symbols = set().union(frame.free_symbols, T.free_symbols, *(v.free_symbols for v in quantities))
    symbols = sorted(symbols - set(coords) - set(qdot), key=str)
    shown = [q for q in coords if q in frame.free_symbols | T.free_symbols]
    nominal = _nominal_subs(model)
    k = A.rows
    rng = random.Random(_SEED)
    usable = singular = 0
    for _ in range(_DRAWS):
        trig, values = _point(symbols, coords, nominal, rng)
        masses = [_at(v, trig, values) for v in quantities]
        if any(m is None or m < 0 for m in masses):
            continue  # unphysical parameters at this draw
        entries = [_at(e, trig, values) for e in frame]
        T_point = sp.expand(T.xreplace(trig).xreplace(values))
        if any(x is None for x in entries) or T_point.has(sp.zoo, sp.nan, sp.oo, -sp.oo):
            continue  # a pole
        F = sp.Matrix(frame.rows, frame.cols, entries)
        Mv = sp.hessian(T_point, qdot).applyfunc(lambda x: x if x.is_Rational else sp.N(x, _DIGITS))
        usable += 1
        if _is_zero_value(F.det()):
            singular += 1
        else:
            S_ = F.inv()[:, k:]
            Mbar = (S_.T * Mv * S_).applyfunc(lambda x: x if x.is_Rational else sp.N(x, _DIGITS))
            minors = [Mbar[:i, :i].det() for i in range(1, Mbar.rows + 1)]
            if any(_is_zero_value(d) or d < 0 for d in minors):
                shown_mbar = [[x if x.is_Rational else sp.N(x, 6) for x in row] for row in Mbar.tolist()]
                config = ", ".join(f"tan({q}/2) = {trig[sp.sin(q)] / (1 + trig[sp.cos(q)])}" for q in shown)
                return [f"mass matrix: the reduced mass matrix Mbar = S^T M S is not positive definite "
                        f"(Mbar = {shown_mbar}) at {config}; {_show({s: values[s] for s in symbols})}: "
                        "an admissible motion (v, omega) carries no kinetic energy; every independent speed "
                        "must move a mass or "
                        "an inertia (Mbar.LUsolve of the derivation needs Mbar invertible)"]
        if usable >= POINTS:
            break
    if usable and singular == usable:
        return [f"velocities: the frame [A; V] (constraint rows A, velocity definitions V) is singular at every "
                f"one of {usable} random configurations tried (det = 0): the velocity definitions do not complete "
                "the constraints to a basis, S (qdot = S nu) does not span the admissible velocities"]
    return []


def problems(model) -> list[str]:
    """Every well-posedness problem of ``model`` (a model whose form :meth:`RobotModel.problems`
    and the supported class accept); empty when the derivation's solves will succeed."""
    found = size_problems(model)
    if not found:
        found = body_problems(model)
    if not found:
        found = solve_problems(model)
    return found
