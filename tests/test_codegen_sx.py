"""The SymPy -> CasADi bridge, checked three ways on the same random inputs:
SymPy ``lambdify`` (numpy/scipy), the CasADi virtual machine, and compiled C
loaded through ``FunctionCache``."""

import math
import sys

import casadi as ca
import numpy as np
import pytest
import sympy as sp
from hypothesis import given, settings
from hypothesis import strategies as st
from numpy.testing import assert_allclose
from sympy.functions.elementary.piecewise import ExprCondPair

from toolbox.codegen.cache import FunctionCache, content_hash
from toolbox.codegen.sx import (
    SUPPORTED_NODES,
    UnknownSymbolError,
    UnsupportedExpression,
    sympy_symbols_to_sx,
    to_casadi,
)

RTOL, ATOL = 1e-10, 1e-12

# x, y: any sign; p, q: positive; u: inside (-1, 1).
x, y, p, q, u = SYMS = sp.symbols("x y p q u", real=True)
R = sp.Rational

CASES = {
    "numbers": 3 * x + R(2, 7) * y - sp.Float("0.125") * p + 5 + sp.Float(1.5, 30),
    "number_symbols": sp.pi * x + sp.E * y - sp.EulerGamma,
    "add_mul_div": x * y / (p + q) - x / p**2 - y,
    "pow_integer": x**3 + x**2 - p**-3 + q**-1 + x**7,
    "pow_half_integer": sp.sqrt(p) + p ** R(3, 2) + p ** R(-1, 2) + q ** R(5, 2) - p ** R(-3, 2),
    "pow_general": p ** R(1, 3) + p ** sp.Float(0.7) + p**q + q ** R(-2, 3) + p**x,
    "trig": sp.sin(x) * sp.cos(y) + sp.tan(u),
    "inverse_trig": sp.asin(u) + sp.acos(u / 2) + sp.atan(x),
    "atan2": sp.atan2(y, x) + sp.atan2(p, -q),
    "hyperbolic": sp.sinh(u) + sp.cosh(x / 3) + sp.tanh(3 * x) * y,
    "inverse_hyperbolic": sp.asinh(x) + sp.acosh(1 + p) + sp.atanh(u),
    "exp_log": sp.exp(u) * sp.log(p) - sp.log(1 + q**2),
    "erf": sp.erf(x) * y,
    "abs_sign": sp.Abs(x) * sp.sign(y) + sp.sign(x) - sp.Abs(x - y),
    "heaviside": sp.Heaviside(x) + 2 * sp.Heaviside(y, 0) + 3 * sp.Heaviside(x - y, 1),
    "min_max": sp.Min(x, y, u) + sp.Max(x, p) - sp.Min(x, 1),
    "floor_ceiling": sp.floor(x) + 10 * sp.ceiling(y),
    "mod": sp.Mod(x, p) + 10 * sp.Mod(y, -q),
    "piecewise_chain": sp.Piecewise((x**2, x < 0), (sp.sin(x), x <= 1), (sp.sqrt(x), True)),
    "piecewise_logic": sp.Piecewise(
        (1, sp.And(x > 0, y >= 0)),
        (2, sp.Or(sp.Eq(x, 0), sp.Eq(x, y))),
        (3, sp.Not(sp.And(x < 0, y < 0))),
        (4, sp.Xor(x > -1, y > -1)),
        (5, sp.Ne(x, 2)),
        (6, True),
    ),
    "piecewise_no_default": sp.Piecewise((x, x > 0), (-y, y > 0)),
    "piecewise_infinities": sp.Piecewise((sp.oo, x > 2.5), (-sp.oo, x < -2.5), (sp.nan, sp.Eq(y, 7)),
                                         (x, True)),
    # Built unevaluated: SymPy would otherwise drop the constant conditions.
    "piecewise_booleans": sp.Basic.__new__(sp.Piecewise, ExprCondPair(x, sp.false),
                                           ExprCondPair(y, sp.true)),
    "nested_mixed": sp.tanh(sp.Piecewise((sp.sign(x) * sp.sqrt(sp.Abs(x)), sp.Abs(x) < 2),
                                         (sp.atan2(y, x), True)))
                    + sp.Max(sp.sign(y), sp.Heaviside(x)) * p ** R(3, 2) / (1 + x**2),
}


def _inputs(n=64, seed=0):
    rng = np.random.default_rng(seed)
    cols = {
        "x": rng.uniform(-3, 3, n),
        "y": rng.uniform(-3, 3, n),
        "p": rng.uniform(0.1, 3, n),
        "q": rng.uniform(0.1, 3, n),
        "u": rng.uniform(-0.95, 0.95, n),
    }
    # Exact ties and boundaries, where sign/Abs/Heaviside/Piecewise/floor branch.
    edges = [
        dict(x=0.0, y=0.0), dict(x=0.0, y=1.5), dict(x=-1.5, y=0.0), dict(x=1.25, y=1.25),
        dict(x=2.0, y=-2.0), dict(x=1.0, y=-1.0), dict(x=-1.0, y=-1.0), dict(x=2.0, y=7.0),
        dict(x=3.0, y=-3.0), dict(x=-0.5, y=-2.5),
    ]
    for i, edge in enumerate(edges):
        for k, v in edge.items():
            cols[k][i] = v
    return np.array([cols[s.name] for s in SYMS])  # (5, n)


@pytest.fixture(scope="module")
def backends(tmp_path_factory):
    """Values of every case (rows) at every input column, from each backend."""
    names = list(CASES)
    exprs = [CASES[k] for k in names]
    X = _inputs()
    vec, smap = sympy_symbols_to_sx(SYMS)
    out = ca.vertcat(*to_casadi(exprs, smap))
    build = lambda: ca.Function("sx_cases", [vec], [out], ["s"], ["values"])  # noqa: E731

    lam = sp.lambdify(SYMS, exprs, modules=["scipy", "numpy"])
    with np.errstate(all="ignore"):
        ref = np.array([np.broadcast_to(v, X.shape[1]) for v in lam(*X)], dtype=float)
    vm = np.array(build().map(X.shape[1])(X))
    cache = FunctionCache(tmp_path_factory.mktemp("sx_cache"))
    compiled_fn = cache.get("sx_cases", content_hash(*map(sp.srepr, exprs)), build)
    assert cache.stats["compiled"] == 1
    compiled = np.array(compiled_fn.map(X.shape[1])(X))
    return names, ref, vm, compiled


@pytest.mark.parametrize("case", list(CASES))
def test_three_backends_agree(backends, case):
    names, ref, vm, compiled = backends
    i = names.index(case)
    assert np.isfinite(ref[i]).any(), "case must exercise finite values"
    assert_allclose(vm[i], ref[i], rtol=RTOL, atol=ATOL, err_msg=f"VM vs lambdify: {case}")
    assert_allclose(compiled[i], vm[i], rtol=RTOL, atol=ATOL, err_msg=f"C vs VM: {case}")


def test_every_supported_node_is_exercised():
    seen = set()
    for expr in CASES.values():
        seen.update(type(n) for n in sp.preorder_traversal(expr))
    missing = [cls.__name__ for cls in SUPPORTED_NODES
               if not any(issubclass(t, cls) for t in seen)]
    assert not missing, f"no test case uses: {missing}"


@settings(max_examples=60, deadline=None)
@given(st.floats(-5, 5), st.floats(-5, 5))
def test_hypothesis_branchy_expression(a, b):
    expr = sp.Piecewise((sp.sign(x) * sp.Abs(y) ** R(3, 2), x * y > 1),
                        (sp.tanh(x - y) + sp.atan2(y, x), True))
    vec, smap = sympy_symbols_to_sx([x, y])
    f = ca.Function("f", [vec], [to_casadi(expr, smap)])
    with np.errstate(all="ignore"):
        ref = float(sp.lambdify([x, y], expr, "numpy")(a, b))
    assert_allclose(float(f([a, b])), ref, rtol=RTOL, atol=ATOL)


@pytest.mark.parametrize("bad, node", [
    (x + sp.gamma(y), "gamma"),
    (sp.zeta(x) * 2, "zeta"),
    (sp.sin(sp.Function("f")(x)), "undefined function f"),
    (sp.Derivative(sp.Function("g")(x), x), "Derivative"),
    (sp.I * x, "ImaginaryUnit"),
    (sp.LambertW(p), "LambertW"),
    (sp.zoo * x, "ComplexInfinity"),
])
def test_unsupported_node_names_type_and_subexpression(bad, node):
    _, smap = sympy_symbols_to_sx(SYMS)
    with pytest.raises(UnsupportedExpression, match=node) as err:
        to_casadi(bad, smap)
    assert isinstance(err.value, ValueError)
    offending = [n for n in sp.preorder_traversal(bad) if str(n) in str(err.value)]
    assert offending, f"message does not show the subexpression: {err.value}"


def test_unknown_symbol_is_named():
    w = sp.Symbol("omega_r")
    _, smap = sympy_symbols_to_sx([x])
    with pytest.raises(UnknownSymbolError, match="'omega_r'"):
        to_casadi(x + sp.sin(w), smap)


def test_invalid_symbol_map_reports_every_problem():
    a = ca.SX.sym("a", 2)
    with pytest.raises(ValueError) as err:
        to_casadi(x + y, {x: a, "y": ca.SX.sym("y")})
    assert "'y'" in str(err.value) and "x" in str(err.value)


def test_numbers_in_map_substitute_values():
    vec, smap = sympy_symbols_to_sx([x])
    smap[p] = 2.5
    f = ca.Function("f", [vec], [to_casadi(x * p, smap)])
    assert_allclose(float(f(2.0)), 5.0, rtol=RTOL)


def test_any_node_can_be_a_leaf():
    t = sp.Symbol("t")
    theta = sp.Function("theta")(t)
    dtheta = theta.diff(t)
    th, om = ca.SX.sym("theta"), ca.SX.sym("omega")
    out = to_casadi(sp.sin(theta) * dtheta**2, {theta: th, dtheta: om})
    f = ca.Function("f", [th, om], [out])
    assert_allclose(float(f(0.3, 2.0)), math.sin(0.3) * 4.0, rtol=RTOL)


def test_matrix_shape_is_preserved_and_dense():
    vec, smap = sympy_symbols_to_sx([x, y])
    M = sp.Matrix([[x, 0, sp.sin(y)], [x * y, 1, 0]])
    out = to_casadi(M, smap)
    assert out.shape == (2, 3)
    assert out.nnz() == 6
    f = ca.Function("f", [vec], [out])
    expected = np.array(sp.lambdify([x, y], M, "numpy")(0.7, -1.2), dtype=float)
    assert_allclose(np.array(f([0.7, -1.2])), expected, rtol=RTOL, atol=ATOL)


def test_list_input_gives_list_and_column_vector_matrix():
    _, smap = sympy_symbols_to_sx([x, y])
    out = to_casadi([sp.Matrix([x, y, x * y]), x + 1, sp.ImmutableMatrix([[x, y]])], smap)
    assert isinstance(out, list)
    assert [o.shape for o in out] == [(3, 1), (1, 1), (1, 2)]


def test_shared_subexpressions_are_converted_once():
    # A DAG of depth 40 whose tree would have 2**40 leaves.
    e = x
    for _ in range(40):
        e = sp.sin(e) + sp.cos(e)
    vec, smap = sympy_symbols_to_sx([x])
    f = ca.Function("f", [vec], [to_casadi(e, smap)])
    assert f.n_instructions() < 400
    v = 0.3
    for _ in range(40):
        v = math.sin(v) + math.cos(v)
    assert_allclose(float(f(0.3)), v, rtol=RTOL)


def test_deep_expression_needs_no_recursion():
    # Built unevaluated: evaluated construction of deep trees is quadratic in
    # SymPy (it re-queries assumptions down the whole tree at every level).
    depth = 5000  # five times Python's default recursion limit
    e = x
    for i in range(depth):
        if i % 2:
            e = sp.Add(sp.sin(e, evaluate=False), 1, evaluate=False)
        else:
            e = sp.Mul(sp.cos(e, evaluate=False), R(1, 2), evaluate=False)
    assert sys.getrecursionlimit() < 2 * depth
    vec, smap = sympy_symbols_to_sx([x])
    f = ca.Function("f", [vec], [to_casadi(e, smap)])
    v = 0.2
    for i in range(depth):
        v = math.sin(v) + 1 if i % 2 else math.cos(v) / 2
    assert_allclose(float(f(0.2)), v, rtol=RTOL)


def test_sympy_symbols_to_sx_names_and_order():
    theta, v_r = sp.symbols("theta v_r")
    vec, smap = sympy_symbols_to_sx([theta, v_r], prefix="q_")
    assert vec.shape == (2, 1)
    assert [smap[theta].name(), smap[v_r].name()] == ["q_theta", "q_v_r"]
    assert ca.is_equal(vec[1], smap[v_r])
    empty, m = sympy_symbols_to_sx([])
    assert empty.shape == (0, 1) and m == {}
    with pytest.raises(ValueError, match="duplicate"):
        sympy_symbols_to_sx([theta, theta])
