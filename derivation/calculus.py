"""Small symbolic helpers shared by the derivation modules.

``tidy`` is the one simplification used on derived quantities: expand, cancel
and trigsimp, applied element-wise.  ``sympy.simplify`` is deliberately never
used (slow on the closed loop and not canonical).
"""
from __future__ import annotations

import sympy as sp


def tidy(expr):
    """Targeted simplification, element-wise on matrices."""
    if isinstance(expr, sp.MatrixBase):
        return expr.applyfunc(tidy)
    expr = sp.sympify(expr)
    if not expr.has(sp.sin, sp.cos, sp.tan):
        return sp.cancel(sp.expand(expr)) if expr.free_symbols else expr
    out = sp.trigsimp(sp.expand(expr))
    if out.is_Add or out.is_Mul:
        out = sp.trigsimp(sp.cancel(out)) if any(a.is_Pow and a.exp.is_negative for a in sp.preorder_traversal(out) if isinstance(a, sp.Pow)) else out
    return out


def is_zero(expr) -> bool:
    """True when ``expr`` (scalar or matrix) simplifies to zero."""
    if isinstance(expr, sp.MatrixBase):
        return all(is_zero(e) for e in expr)
    e = sp.expand(sp.sympify(expr))
    if e == 0:
        return True
    e = sp.expand(sp.expand_trig(e))
    if e == 0:
        return True
    return sp.trigsimp(sp.cancel(e)) == 0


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
