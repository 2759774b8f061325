"""Small symbolic helpers shared by the derivation modules.

``tidy`` is the one simplification used on derived quantities: expand, cancel
and trigsimp, applied element-wise.  ``sympy.simplify`` is deliberately never
used (slow on the closed loop and not canonical).
"""
from __future__ import annotations

import sympy as sp


TRIGSIMP_MAX_OPS = 40  # above this, trigsimp costs seconds per entry: use a canonical expansion instead


def _pythagoras(expr, eliminate=sp.sin):
    """Rewrite even powers of sin(a) (or cos(a)) with sin^2 + cos^2 = 1."""
    other = sp.cos if eliminate is sp.sin else sp.sin
    return expr.replace(
        lambda e: e.is_Pow and isinstance(e.base, eliminate) and e.exp.is_Integer and e.exp >= 2,
        lambda e: (1 - other(e.base.args[0]) ** 2) ** (e.exp // 2) * e.base ** (e.exp % 2),
    )


def canonical(expr, eliminate=sp.sin):
    """A canonical polynomial form in sin/cos: expand, expand_trig, then remove
    even powers of ``eliminate`` (sin or cos) with Pythagoras, expand."""
    e = sp.expand(sp.expand_trig(sp.expand(sp.sympify(expr))))
    if e.has(eliminate):
        e = sp.expand(_pythagoras(e, eliminate))
    return e


def cancel(expr):
    """``sympy.cancel(expr)``, the same result, faster when the numerator's and the denominator's
    common factor lies in the denominator's symbols only (a physical parameter such as a wheel
    radius): that factor is found first as the gcd of the denominator with the numerator's
    coefficients in the other symbols (small polynomials), divided out, and ``sympy.cancel``
    then normalises the reduced fraction.  Without this, ``sympy.cancel`` runs one heuristic gcd
    over every symbol of the numerator, which takes ~45 s per constraint-force entry of a robot
    with ten parameters (examples/robots/pioneer.py) and 0.1 s this way."""
    expr = sp.sympify(expr)
    num, den = sp.fraction(sp.together(expr))
    others = sorted(num.free_symbols - den.free_symbols, key=sp.default_sort_key)
    if den.is_number or not den.free_symbols or not others:
        return sp.cancel(expr)
    try:
        coeffs = sp.Poly(num, *others).coeffs()
    except sp.PolynomialError:  # not a polynomial in those symbols (e.g. sin, cos in the denominator)
        return sp.cancel(expr)
    g = den
    for c in coeffs:
        g = sp.gcd(g, c)
        if g.is_number:
            break
    if g.is_number:
        return sp.cancel(expr)
    return sp.cancel(sp.expand(sp.cancel(num / g)) / sp.cancel(den / g))


def tidy(expr):
    """Targeted simplification, element-wise on matrices: trigsimp for small
    entries, a canonical expansion with common factors pulled out for large ones."""
    if isinstance(expr, sp.MatrixBase):
        return expr.applyfunc(tidy)
    expr = sp.sympify(expr)
    if not expr.free_symbols:
        return expr
    if not expr.has(sp.sin, sp.cos, sp.tan):
        return cancel(sp.expand(expr))
    if sp.count_ops(expr) <= TRIGSIMP_MAX_OPS:
        return sp.trigsimp(sp.cancel(sp.expand(expr)))
    return sp.factor_terms(canonical(expr))


def is_zero(expr) -> bool:
    """True when ``expr`` (scalar or matrix) is identically zero (rational
    functions of sin/cos of any arguments: canonical expansion over a common
    denominator)."""
    if isinstance(expr, sp.MatrixBase):
        return all(is_zero(e) for e in expr)
    e = sp.expand(sp.sympify(expr))
    if e == 0:
        return True
    num, _ = sp.fraction(sp.together(e))
    return canonical(num) == 0


def time_derivative(expr, rates: dict):
    """d/dt of ``expr`` given ``rates``: {symbol: its time derivative}."""
    if isinstance(expr, sp.MatrixBase):
        return expr.applyfunc(lambda e: time_derivative(e, rates))
    expr = sp.sympify(expr)
    return sum((sp.diff(expr, s) * rate for s, rate in rates.items() if expr.has(s)), sp.Integer(0))


def subs_matrix(expr, mapping: dict):
    """Simultaneous substitution (works on matrices and scalars)."""
    if isinstance(expr, sp.MatrixBase):
        return expr.applyfunc(lambda e: sp.sympify(e).subs(mapping, simultaneous=True))
    return sp.sympify(expr).subs(mapping, simultaneous=True)
