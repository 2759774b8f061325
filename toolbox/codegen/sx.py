"""The single SymPy -> CasADi SX bridge.

Contract
--------
``to_casadi(expr, symbol_map)`` converts a SymPy expression, a SymPy matrix, or
a list/tuple of them into CasADi ``SX``:

* a scalar expression gives a 1x1 ``SX``; a matrix gives a *dense* ``SX`` of
  the same shape (every entry is a structural nonzero, so generated C code has
  ``nnz == rows * cols`` for every output); a list/tuple gives a list of the
  converted items.  All items of a list share one memo, so subexpressions that
  are common to several outputs are converted once.
* ``symbol_map`` maps SymPy leaves to scalar ``SX`` (or plain numbers, which
  substitutes a value).  Keys are normally ``sympy.Symbol``, but any SymPy node
  may be used as an opaque leaf (e.g. ``dynamicsymbols`` ``q(t)`` or
  ``Derivative(q(t), t)``): the map is consulted before a node is interpreted.
* A ``Symbol`` that is not in the map raises ``UnknownSymbolError`` naming it.
* Every node type without a rule below raises ``UnsupportedExpression`` (a
  ``ValueError``) naming the node type and showing the subexpression.  Nothing
  is ever silently approximated or passed through ``lambdify``.

Supported nodes: Symbol, Integer, Rational, Float, NumberSymbol (pi, E, ...),
+-oo, nan, Add, Mul (negative powers collected into one division), Pow
(integer -> ``constpow``/division, half-integer -> ``sqrt``, other constants
-> ``constpow``, symbolic exponent -> ``power``), sin, cos, tan, asin, acos,
atan, atan2, sinh, cosh, tanh, asinh, acosh, atanh, exp, log, erf, Abs
(``fabs``), sign, Heaviside (with its value at zero), Min, Max, floor,
ceiling, Mod (SymPy/Python semantics: result has the sign of the divisor),
Piecewise (nested ``if_else``; no matching branch gives nan, as in SymPy), and
the conditions <, <=, >, >=, Eq, Ne, And, Or, Not, Xor, true, false.

The walk is iterative (explicit stack), so expression depth is limited only by
memory, and memoised on the SymPy node (SymPy nodes hash structurally, so
equal subtrees anywhere in the input are converted once and the SX graph
shares them).

``sympy_symbols_to_sx(symbols, prefix=None)`` creates one named scalar SX per
SymPy symbol and returns ``(column SX vector, symbol_map)``.
"""

from __future__ import annotations

import math
import re
from collections.abc import Callable, Iterable, Mapping
from functools import reduce
from numbers import Real

import casadi as ca
import sympy as sp

__all__ = [
    "UnsupportedExpression",
    "UnknownSymbolError",
    "SUPPORTED_NODES",
    "to_casadi",
    "sympy_symbols_to_sx",
]


class UnsupportedExpression(ValueError):
    """A SymPy node has no CasADi translation."""


class UnknownSymbolError(ValueError):
    """A SymPy symbol in the expression is missing from ``symbol_map``."""


def _show(node: sp.Basic, limit: int = 200) -> str:
    try:
        text = str(node)
    except RecursionError:
        text = f"<{type(node).__name__} too deep to print>"
    return text if len(text) <= limit else text[: limit - 3] + "..."


def _unsupported(node: sp.Basic) -> UnsupportedExpression:
    kind = type(node).__name__
    if isinstance(node, sp.core.function.AppliedUndef):
        kind = f"undefined function {kind} (map it as a leaf in symbol_map)"
    return UnsupportedExpression(f"unsupported SymPy node {kind}: {_show(node)}")


def _fold(op: Callable) -> Callable:
    return lambda node, args: reduce(op, args)


def _mod(x, y):
    # SymPy's Mod (like Python's %) takes the sign of the divisor; C fmod the
    # sign of the dividend, so express it through floor.
    return x - y * ca.floor(x / y)


def _heaviside(node, args):
    x = args[0]
    h0 = args[1] if len(args) > 1 else ca.SX(0.5)
    return (x > 0) + h0 * (x == 0)


def _piecewise(node, args):
    # args = [e1, c1, e2, c2, ...]; SymPy gives nan where no condition holds.
    result = ca.SX(math.nan)
    for i in range(len(args) - 2, -1, -2):
        value, cond = args[i], args[i + 1]
        if isinstance(node.args[i // 2].cond, sp.logic.boolalg.BooleanTrue):
            result = value
        else:
            result = ca.if_else(cond, value, result)
    return result


def _unary(fn: Callable) -> Callable:
    return lambda node, args: fn(args[0])


def _binary(fn: Callable) -> Callable:
    return lambda node, args: fn(args[0], args[1])


# Exact node type -> rule(node, converted children), children as given by
# ``_children`` (``node.args``, except Piecewise: e1, c1, e2, c2, ...).
# Pow, Mul and atoms are handled separately.
_RULES: dict[type, Callable] = {
    sp.Add: _fold(lambda a, b: a + b),
    sp.sin: _unary(ca.sin),
    sp.cos: _unary(ca.cos),
    sp.tan: _unary(ca.tan),
    sp.asin: _unary(ca.asin),
    sp.acos: _unary(ca.acos),
    sp.atan: _unary(ca.atan),
    sp.atan2: _binary(ca.atan2),
    sp.sinh: _unary(ca.sinh),
    sp.cosh: _unary(ca.cosh),
    sp.tanh: _unary(ca.tanh),
    sp.asinh: _unary(ca.asinh),
    sp.acosh: _unary(ca.acosh),
    sp.atanh: _unary(ca.atanh),
    sp.exp: _unary(ca.exp),
    sp.log: _unary(ca.log),
    sp.erf: _unary(ca.erf),
    sp.Abs: _unary(ca.fabs),
    sp.sign: _unary(ca.sign),
    sp.Heaviside: _heaviside,
    sp.Min: _fold(ca.fmin),
    sp.Max: _fold(ca.fmax),
    sp.floor: _unary(ca.floor),
    sp.ceiling: _unary(ca.ceil),
    sp.Mod: _binary(_mod),
    sp.Piecewise: _piecewise,
    sp.StrictLessThan: _binary(lambda a, b: a < b),
    sp.LessThan: _binary(lambda a, b: a <= b),
    sp.StrictGreaterThan: _binary(lambda a, b: a > b),
    sp.GreaterThan: _binary(lambda a, b: a >= b),
    sp.Eq: _binary(ca.eq),
    sp.Ne: _binary(ca.ne),
    sp.And: _fold(ca.logic_and),
    sp.Or: _fold(ca.logic_or),
    sp.Not: _unary(ca.logic_not),
    sp.Xor: _fold(lambda a, b: ca.ne(ca.logic_not(a), ca.logic_not(b))),
}

#: Every SymPy node class the bridge translates (used by the tests to check
#: that each one is exercised).
SUPPORTED_NODES: tuple[type, ...] = (
    sp.Symbol,
    sp.Integer,
    sp.Rational,
    sp.Float,
    sp.NumberSymbol,
    sp.Mul,
    sp.Pow,
    type(sp.oo),
    type(sp.S.NegativeInfinity),
    type(sp.nan),
    type(sp.true),
    type(sp.false),
    *_RULES,
)


def _is_negative_number(e: sp.Basic) -> bool:
    return e.is_Number and e.is_extended_negative


def _children(node: sp.Basic) -> tuple[sp.Basic, ...]:
    """The nodes that must be converted before ``node`` (post-order walk)."""
    if isinstance(node, sp.Pow):
        return (node.base,) if node.exp.is_Number else node.args
    if isinstance(node, sp.Mul):
        # x * y**-2 is converted as x / y**2: each negative power becomes a
        # child with the positive exponent (new nodes, memoised like others).
        return tuple(
            sp.Pow(a.base, -a.exp) if isinstance(a, sp.Pow) and _is_negative_number(a.exp) else a
            for a in node.args
        )
    if isinstance(node, sp.Piecewise):
        return tuple(part for pair in node.args for part in (pair.expr, pair.cond))
    return node.args


def _pow(node: sp.Pow, args) -> ca.SX:
    base, e = args[0], node.exp
    if not e.is_Number:
        return ca.power(base, args[1])
    if e.is_Integer:
        n = int(e)
        if n == 0:
            return ca.SX(1.0)
        if n == -1:
            return 1 / base
        return ca.constpow(base, n) if n > 0 else 1 / ca.constpow(base, -n)
    if e.is_Rational and e.q == 2:
        p = int(e.p)
        root = ca.sqrt(base)
        mag = root if abs(p) == 1 else ca.constpow(root, abs(p))
        return mag if p > 0 else 1 / mag
    if e.is_Rational or e.is_Float:
        return ca.constpow(base, float(e))
    raise UnsupportedExpression(
        f"unsupported exponent {type(e).__name__} in Pow: {_show(node)}"
    )


def _mul(node: sp.Mul, args) -> ca.SX:
    num, den = [], []
    coeff = None
    for a, conv in zip(node.args, args):
        if isinstance(a, sp.Pow) and _is_negative_number(a.exp):
            den.append(conv)
        elif a == sp.S.NegativeOne:
            coeff = -1
        else:
            num.append(conv)
    out = reduce(lambda p, q: p * q, num) if num else ca.SX(1.0)
    if den:
        out = out / reduce(lambda p, q: p * q, den)
    return -out if coeff == -1 else out


def _atom(node: sp.Basic) -> ca.SX:
    if isinstance(node, sp.Symbol):
        raise UnknownSymbolError(
            f"symbol {node.name!r} is not in symbol_map; add an SX entry for it"
        )
    if isinstance(node, (sp.Rational, sp.Float, sp.NumberSymbol)):
        return ca.SX(float(node))
    if node is sp.S.Infinity:
        return ca.SX(math.inf)
    if node is sp.S.NegativeInfinity:
        return ca.SX(-math.inf)
    if node is sp.S.NaN:
        return ca.SX(math.nan)
    if node is sp.true:
        return ca.SX(1.0)
    if node is sp.false:
        return ca.SX(0.0)
    raise _unsupported(node)


def _rule_for(node: sp.Basic) -> Callable | None:
    if isinstance(node, sp.Pow):
        return _pow
    if isinstance(node, sp.Mul):
        return _mul
    # Exact type, not isinstance: a subclass may not mean the same thing.
    return _RULES.get(type(node))


def _validated_map(symbol_map: Mapping) -> dict:
    if not isinstance(symbol_map, Mapping):
        raise TypeError(f"symbol_map must be a mapping, got {type(symbol_map).__name__}")
    problems, out = [], {}
    for key, value in symbol_map.items():
        if not isinstance(key, sp.Basic):
            problems.append(f"key {key!r} is a {type(key).__name__}, not a SymPy node")
            continue
        if isinstance(value, Real):
            value = ca.SX(float(value))
        elif isinstance(value, (ca.SX, ca.DM)) and value.shape == (1, 1):
            value = ca.SX(value)
        else:
            problems.append(f"value for {key} must be a scalar casadi.SX or a number, "
                            f"got {type(value).__name__} {getattr(value, 'shape', '')}")
            continue
        out[key] = value
    if problems:
        raise ValueError("invalid symbol_map:\n  " + "\n  ".join(problems))
    return out


def _prehash(roots: list) -> None:
    """Compute (and let SymPy cache) every node's hash bottom-up.

    SymPy hashes lazily and recursively; hashing a deep, never-hashed node
    inside the walk below would recurse to the bottom of the tree.
    """
    done: set[int] = set()
    stack = list(roots)
    while stack:
        node = stack[-1]
        if id(node) in done:
            stack.pop()
            continue
        pending = [a for a in node.args if id(a) not in done]
        if pending:
            stack.extend(pending)
        else:
            hash(node)
            done.add(id(node))
            stack.pop()


def _convert_all(roots: list, memo: dict) -> None:
    """Convert every root (and its subtree) into ``memo``; iterative post-order."""
    _prehash(roots)
    for root in roots:
        if root in memo:
            continue
        stack = [(root, False)]
        while stack:
            node, expanded = stack.pop()
            if node in memo:
                continue
            if expanded:
                rule = _rule_for(node)
                args = [memo[c] for c in _children(node)]
                memo[node] = rule(node, args)
                continue
            if not node.args:
                memo[node] = _atom(node)
                continue
            if _rule_for(node) is None:
                raise _unsupported(node)
            stack.append((node, True))
            stack.extend((c, False) for c in _children(node) if c not in memo)


def _item_nodes(item):
    if isinstance(item, sp.MatrixBase):
        return list(item)
    return [item]


def _as_sympy(item):
    if isinstance(item, (sp.Basic, sp.MatrixBase)):
        return item
    if isinstance(item, (bool, Real)):
        return sp.sympify(item)
    raise TypeError(
        f"to_casadi expects SymPy expressions or matrices, got {type(item).__name__}"
    )


def _assemble(item, memo) -> ca.SX:
    if isinstance(item, sp.MatrixBase):
        rows, cols = item.shape
        out = ca.SX.zeros(rows, cols)
        for i in range(rows):
            for j in range(cols):
                out[i, j] = memo[item[i, j]]
        return ca.densify(out)
    return ca.SX(memo[item])


def to_casadi(expr, symbol_map: Mapping):
    """Convert ``expr`` (expression, Matrix, or list/tuple of them) to ``casadi.SX``.

    Returns an ``SX`` for a single expression or matrix, a list of ``SX`` for a
    list/tuple.  See the module docstring for the contract and error types.
    """
    memo = _validated_map(symbol_map)
    is_seq = isinstance(expr, (list, tuple))
    items = [_as_sympy(e) for e in (expr if is_seq else [expr])]
    _convert_all([n for it in items for n in _item_nodes(it)], memo)
    out = [_assemble(it, memo) for it in items]
    return out if is_seq else out[0]


def _sx_name(node: sp.Basic, prefix: str | None) -> str:
    raw = node.name if isinstance(node, sp.Symbol) else str(node)
    name = re.sub(r"\W+", "_", raw).strip("_") or "s"
    return f"{prefix}{name}" if prefix else name


def sympy_symbols_to_sx(symbols, prefix: str | None = None):
    """Create named scalar SX symbols for ``symbols``.

    Returns ``(vector, symbol_map)``: ``vector`` is a column ``SX`` (n x 1) in
    the order given and ``symbol_map`` maps each SymPy symbol to its entry.
    SX names are the SymPy names (characters other than letters, digits and
    ``_`` become ``_``), prefixed by ``prefix`` when given.
    """
    symbols = list(symbols)
    bad = [repr(s) for s in symbols if not isinstance(s, sp.Basic)]
    dupes = sorted({str(s) for s in symbols if symbols.count(s) > 1})
    if bad or dupes:
        msg = []
        if bad:
            msg.append(f"not SymPy symbols: {', '.join(bad)}")
        if dupes:
            msg.append(f"duplicate symbols: {', '.join(dupes)}")
        raise ValueError("; ".join(msg))
    sx = [ca.SX.sym(_sx_name(s, prefix)) for s in symbols]
    vector = ca.vertcat(*sx) if sx else ca.SX(0, 1)
    return vector, dict(zip(symbols, sx))
