"""The SIMD lane emitter (toolbox.sim.lanes): every op it emits against CasADi's own evaluation,
unknown ops refused, and the lane step of the campaign engine against the scalar engine."""
from __future__ import annotations

import ctypes
import subprocess
from pathlib import Path

import casadi as ca
import numpy as np
import pytest

from toolbox.codegen.cache import compiler_available
from toolbox.sim.lanes import LANE_CFLAGS, LANE_PRELUDE, LaneError, emit_lane_function

needs_gcc = pytest.mark.skipif(not compiler_available(), reason="the lane engine needs gcc")


def _has_avx2() -> bool:
    try:
        return " avx2" in Path("/proc/cpuinfo").read_text()
    except OSError:
        return False


needs_avx2 = pytest.mark.skipif(not _has_avx2(), reason="the CPU has no AVX2 (the scalar fallback runs)")

#: ops whose lane form is exact IEEE arithmetic: must equal the scalar result bit for bit
EXACT = {
    "add": lambda a, b: a + b, "sub": lambda a, b: a - b, "mul": lambda a, b: a * b, "div": lambda a, b: a / b,
    "neg": lambda a, b: -a, "twice": lambda a, b: 2 * a, "sq": lambda a, b: a ** 2, "sqrt": lambda a, b: ca.sqrt(ca.fabs(a)),
    "fabs": lambda a, b: ca.fabs(a), "sign": lambda a, b: ca.sign(a), "fmin": lambda a, b: ca.fmin(a, b),
    "fmax": lambda a, b: ca.fmax(a, b), "lt": lambda a, b: a < b, "le": lambda a, b: a <= b,
    "eq": lambda a, b: a == b, "ne": lambda a, b: a != b, "not": lambda a, b: ca.logic_not(a),
    "and": lambda a, b: ca.logic_and(a, b), "or": lambda a, b: ca.logic_or(a, b),
    "if_else": lambda a, b: ca.if_else(a > 0, b, 0), "inv": lambda a, b: 1 / a, "floor": lambda a, b: ca.floor(a),
    "const": lambda a, b: a + 0.1,
}
#: libmvec ops: a few ulp from libm
MVEC = {
    "sin": lambda a, b: ca.sin(a), "cos": lambda a, b: ca.cos(a), "tanh": lambda a, b: ca.tanh(a),
    "exp": lambda a, b: ca.exp(ca.fmin(a, 50)), "log": lambda a, b: ca.log(ca.fabs(a) + 1),
    "atan": lambda a, b: ca.atan(a), "atan2": lambda a, b: ca.atan2(a, b),
    "pow": lambda a, b: ca.power(ca.fabs(a) + 0.5, b),
}


def _harness(fn: ca.Function, tmp: Path) -> ctypes.CDLL:
    """A library ``run(in[4 x n_in], out[4 x n_out])`` around the lane form of ``fn`` (1 input, 1
    output), and ``run_scalar(in, out)`` around CasADi's generated C of ``fn`` (compiled with the
    scalar engine's flags: the reference, e.g. glibc's ``fmin`` keeps the second of two equal
    zeros where CasADi's virtual machine keeps the first)."""
    from toolbox.sim.steps import STEP_CFLAGS

    n_in, n_out = fn.nnz_in(0), fn.nnz_out(0)
    gen = ca.CodeGenerator("scalar_fn.c", {"with_header": True})
    gen.add(fn)
    gen.generate(str(tmp) + "/")
    (tmp / "s.c").write_text(f"""#include "scalar_fn.h"
void run_scalar(const double *in, double *out) {{
  const double *arg[1] = {{in}}; double *res[1] = {{out}}; long long iw[1]; double w[{fn.sz_w() + 1}];
  {fn.name()}(arg, res, iw, w, 0);
}}""")
    flags = [f for f in STEP_CFLAGS if f != "-shared"]
    subprocess.run(["gcc", *flags, "-c", "-I", str(tmp), str(tmp / "scalar_fn.c"), "-o", str(tmp / "a.o")],
                   check=True)
    subprocess.run(["gcc", *flags, "-c", "-I", str(tmp), str(tmp / "s.c"), "-o", str(tmp / "b.o")], check=True)
    src = ["#include <math.h>", LANE_PRELUDE, "#pragma GCC push_options", '#pragma GCC target("avx2")',
           emit_lane_function(fn, "lane_fn"),
           f"""void run(const double *in, double *out) {{
  v4d a[{n_in}], r[{n_out}];
  for (int i = 0; i < {n_in}; ++i) for (int l = 0; l < 4; ++l) a[i][l] = in[l * {n_in} + i];
  const v4d *arg[1] = {{a}}; v4d *res[1] = {{r}};
  lane_fn(arg, res);
  for (int i = 0; i < {n_out}; ++i) for (int l = 0; l < 4; ++l) out[l * {n_out} + i] = r[i][l];
}}""", "#pragma GCC pop_options"]
    (tmp / "h.c").write_text("\n".join(src))
    so = tmp / "h.so"
    subprocess.run(["gcc", *LANE_CFLAGS, str(tmp / "h.c"), str(tmp / "a.o"), str(tmp / "b.o"), "-o", str(so),
                    "-lmvec", "-lm"], check=True)
    lib = ctypes.CDLL(str(so))
    lib.run.argtypes = [ctypes.c_void_p, ctypes.c_void_p]
    lib.run_scalar.argtypes = [ctypes.c_void_p, ctypes.c_void_p]
    return lib


def _inputs() -> np.ndarray:
    """Pairs (a, b) with the awkward values: zeros of both signs, NaN, infinities, ties."""
    special = [0.0, -0.0, np.nan, np.inf, -np.inf, 1.0, -1.0, 2.5, -3.25, 1e-300, 1e300]
    a, b = np.meshgrid(special, special)
    rng = np.random.default_rng(0)
    ra, rb = rng.normal(scale=3, size=(2, 200))
    return np.column_stack([np.concatenate([a.ravel(), ra]), np.concatenate([b.ravel(), rb])])


def _lane_and_scalar(ops: dict, tmp: Path):
    x = ca.SX.sym("x", 2)
    out = ca.vertcat(*[f(x[0], x[1]) for f in ops.values()])
    fn = ca.Function("f", [x], [out])
    lib = _harness(fn, tmp)
    pairs = _inputs()
    pad = (-len(pairs)) % 4
    pairs = np.concatenate([pairs, pairs[:pad]])
    got = np.empty((len(pairs), len(ops)))
    for g in range(0, len(pairs), 4):
        block = np.ascontiguousarray(pairs[g:g + 4])
        res = np.empty((4, len(ops)))
        lib.run(block.ctypes.data, res.ctypes.data)
        got[g:g + 4] = res
    want = np.empty_like(got)
    for i, p in enumerate(pairs):
        p = np.ascontiguousarray(p)
        row = np.empty(len(ops))
        lib.run_scalar(p.ctypes.data, row.ctypes.data)
        want[i] = row
    return got, want


@needs_gcc
@needs_avx2
def test_exact_ops_equal_the_scalar_evaluation_bit_for_bit(tmp_path):
    got, want = _lane_and_scalar(EXACT, tmp_path)
    for j, name in enumerate(EXACT):
        same = (got[:, j] == want[:, j]) | (np.isnan(got[:, j]) & np.isnan(want[:, j]))
        assert same.all(), (name, got[~same, j][:5], want[~same, j][:5])
        # the sign of zero too (casadi_sign keeps -0; fabs clears it)
        finite = np.isfinite(want[:, j])
        assert np.array_equal(np.signbit(got[finite, j]), np.signbit(want[finite, j])), name


@needs_gcc
@needs_avx2
def test_libmvec_ops_are_within_a_few_ulp(tmp_path):
    got, want = _lane_and_scalar(MVEC, tmp_path)
    for j, name in enumerate(MVEC):
        g, w = got[:, j], want[:, j]
        assert np.array_equal(np.isnan(g), np.isnan(w)), name
        ok = np.isfinite(w)
        assert np.array_equal(g[~ok & ~np.isnan(w)], w[~ok & ~np.isnan(w)]), name
        ulp = np.abs(g[ok] - w[ok]) / np.spacing(np.maximum(np.abs(w[ok]), 1e-300))
        assert ulp.max() <= 4, (name, ulp.max())


def test_unknown_op_is_refused():
    x = ca.SX.sym("x")
    fn = ca.Function("f", [x], [ca.erfinv(x)])
    with pytest.raises(LaneError, match="does not know"):
        emit_lane_function(fn, "lane_fn")


def test_non_sx_function_is_refused():
    x = ca.MX.sym("x")
    with pytest.raises(LaneError, match="SX"):
        emit_lane_function(ca.Function("f", [x], [2 * x]), "lane_fn")


@needs_gcc
@needs_avx2
def test_campaign_library_runs_four_lanes_here():
    from toolbox.sim import simulate as S
    from toolbox.sim.steps import metrics_function, metrics_key

    prep = S._prepare("line", "nn", **S._defaults())
    lib, meta = metrics_function(prep.plan, prep.controller)
    assert lib.lanes == 4 and meta["lanes"] == 4 and meta["lane_fallback"] == ""
    scalar, smeta = metrics_function(prep.plan, prep.controller, lanes=False)
    assert scalar.lanes == 1 and smeta["lanes"] == 1
    assert metrics_key(prep.plan, lanes=True) != metrics_key(prep.plan, lanes=False)


def _kinematic_plan():
    from toolbox.sim import simulate as S

    prep = S._prepare("circle", "kinematic", **S._defaults())
    return prep.plan, prep.controller


@needs_gcc
@pytest.mark.slow
def test_campaign_library_is_verified_before_loading_and_rebuilt_when_corrupt(tmp_cache, monkeypatch):
    import toolbox.sim.steps as steps

    plan, ctrl = _kinematic_plan()
    monkeypatch.setattr(steps, "_METRICS_MEMO", {})
    lib, meta = steps.metrics_function(plan, ctrl)
    assert meta["stats"]["compiled"] == 1
    (so,) = [p for p in tmp_cache.iterdir() if "_lanes_" in p.name and p.suffix == ".so"]
    assert steps.metrics_key(plan) in so.name
    monkeypatch.setattr(steps, "_METRICS_MEMO", {})
    _, meta = steps.metrics_function(plan, ctrl)
    assert meta["stats"]["loaded"] == 1 and meta["stats"]["compiled"] == 0
    data = bytearray(so.read_bytes())
    data[len(data) // 2] ^= 0xFF
    so.write_bytes(bytes(data))
    monkeypatch.setattr(steps, "_METRICS_MEMO", {})
    lib2, meta = steps.metrics_function(plan, ctrl)
    assert meta["stats"]["rejected"] >= 1 and meta["stats"]["compiled"] == 1
    assert lib2.lanes == lib.lanes


@needs_gcc
@pytest.mark.slow
def test_without_a_lane_form_the_scalar_variant_is_built(tmp_cache, monkeypatch):
    import toolbox.sim.steps as steps
    from toolbox.sim.cloop import compile_metrics_library
    from toolbox.analysis.streaming import simulate_metrics

    def no_lanes(step, path, *, lanes=True, **kw):
        if lanes:
            raise LaneError("the lane emitter does not know OP_TEST")
        return compile_metrics_library(step, path, lanes=False, **kw)

    plan, ctrl = _kinematic_plan()
    monkeypatch.setattr(steps, "_METRICS_MEMO", {})
    monkeypatch.setattr(steps, "compile_metrics_library", no_lanes)
    lib, meta = steps.metrics_function(plan, ctrl)
    assert lib.lanes == 1 and "OP_TEST" in meta["lane_fallback"]
    got = simulate_metrics(scenario="circle", controller="kinematic", variations=[{}, {"initial.x": 0.2}],
                           overrides={"T": 0.5})
    want = simulate_metrics(scenario="circle", controller="kinematic", variations=[{}, {"initial.x": 0.2}],
                            overrides={"T": 0.5}, metrics_engine="reference")
    np.testing.assert_allclose(got["iae_position"], want["iae_position"], rtol=1e-12)


def _toy():
    """``f(x, c, u)`` with run-constant (of ``c``), step-constant (of ``c`` and ``u``) and varying parts."""
    x, c, u = ca.SX.sym("x", 2), ca.SX.sym("c", 2), ca.SX.sym("u", 1)
    m = c[0] + u[0] * (c[1] - c[0])  # step-constant: divides three values
    g = ca.sin(2 * c[1]) / c[0]  # run-constant
    out = ca.vertcat(x[0] / c[0] + g * x[1], x[0] / m, x[1] / m, (x[0] * x[1]) / m, x[1] / (x[0] + 3),
                     c[1] / c[0], x[1] / 3.0)
    return ca.Function("toy", [x, c, u], [out, c * 2])


def test_levels_find_the_run_and_step_constant_values():
    from toolbox.sim.lanes import emit_lane_kernel, levels, program

    fn = _toy()
    prog = program(fn)
    lev = levels(prog, run_inputs=(1,), step_inputs=(2,))
    by_op: dict[str, set] = {}
    for ins in prog:
        if ins.op != "OP_OUTPUT":
            by_op.setdefault(ins.op, set()).add(lev[ins.var])
    assert by_op["OP_SIN"] == {0}  # sin(2 c1): a function of the run's constants only
    assert by_op["OP_TWICE"] == {0}
    assert by_op["OP_INPUT"] == {0, 1, 2}
    divs = sorted(lev[ins.args[1]] for ins in prog if ins.op == "OP_DIV")
    # denominators: c0 (x0/c0, sin/c0, c1/c0), m (three times), x0 + 3 (varying), the constant 3.0
    assert divs == [0, 0, 0, 0, 1, 1, 1, 2]
    k = emit_lane_kernel(fn, "toy_lanes", run_inputs=(1,), step_inputs=(2,), skip_outputs=(1,))
    # in the step: x0/c0 and x1/3 by hoisted reciprocals, the three by m by one reciprocal per step;
    # sin(2 c1)/c0 and c1/c0 are run-constant (the prologue's, exact divisions); x1/(x0 + 3) stays
    assert k.reciprocals == 5
    assert k.counts["OP_DIV"] == 2 and "OP_SIN" not in k.counts and k.counts_before["OP_SIN"] == 1
    assert k.hoisted == 5  # g, c1 - c0 (in m), 1/c0, 1/3, c1/c0 (an output)
    exact = emit_lane_kernel(fn, "toy_exact", run_inputs=(1,), step_inputs=(2,), skip_outputs=(1,),
                             reciprocals=False)
    assert exact.reciprocals == 0 and exact.counts["OP_DIV"] == 6


def _kernel_harness(fn, tmp: Path) -> ctypes.CDLL:
    """``run_<v>(x[4 x 2], c[4 x 2], u[4], out[4 x 7])`` for v = plain (emit_lane_function), exact and
    recip (emit_lane_kernel without and with reciprocals)."""
    from toolbox.sim.lanes import WIDE_PRELUDE, emit_lane_kernel

    parts = ["#include <math.h>", LANE_PRELUDE, WIDE_PRELUDE, "#pragma GCC push_options", '#pragma GCC target("avx2")',
             emit_lane_function(fn, "plain", skip_outputs=(1,))]
    for name, rec in (("exact", False), ("recip", True)):
        parts.append(emit_lane_kernel(fn, name, run_inputs=(1,), step_inputs=(2,), skip_outputs=(1,),
                                      reciprocals=rec).source)
    for name in ("plain", "exact", "recip"):
        call = "plain(arg, res);" if name == "plain" else \
            f"v4d h[{name.upper()}_HOISTED]; {name}_prologue(arg, h); {name}(arg, res, h);"
        parts.append(f"""void run_{name}(const double *x, const double *c, const double *u, double *out) {{
  v4d a0[2], a1[2], a2[1], r0[7];
  for (int l = 0; l < 4; ++l) {{
    for (int i = 0; i < 2; ++i) {{ a0[i][l] = x[l * 2 + i]; a1[i][l] = c[l * 2 + i]; }}
    a2[0][l] = u[l];
  }}
  const v4d *arg[3] = {{a0, a1, a2}}; v4d *res[2] = {{r0, 0}};
  {call}
  for (int i = 0; i < 7; ++i) for (int l = 0; l < 4; ++l) out[l * 7 + i] = r0[i][l];
}}""")
    # 8 runs per value (two registers): run_wide(x[8 x 2], c[8 x 2], u[8], out[8 x 7])
    parts.append(emit_lane_kernel(fn, "wide", run_inputs=(1,), step_inputs=(2,), skip_outputs=(1,),
                                  width=8).source)
    parts.append("""void run_wide(const double *x, const double *c, const double *u, double *out) {
  v8d a0[2], a1[2], a2[1], r0[7], h[WIDE_HOISTED];
  for (int l = 0; l < 8; ++l) {
    for (int i = 0; i < 2; ++i) { a0[i][l] = x[l * 2 + i]; a1[i][l] = c[l * 2 + i]; }
    a2[0][l] = u[l];
  }
  const v8d *arg[3] = {a0, a1, a2}; v8d *res[2] = {r0, 0};
  wide_prologue(arg, h); wide(arg, res, h);
  for (int i = 0; i < 7; ++i) for (int l = 0; l < 8; ++l) out[l * 7 + i] = r0[i][l];
}""")
    parts.append("#pragma GCC pop_options")
    (tmp / "k.c").write_text("\n".join(parts))
    so = tmp / "k.so"
    subprocess.run(["gcc", *LANE_CFLAGS, str(tmp / "k.c"), "-o", str(so), "-lmvec", "-lm"], check=True)
    lib = ctypes.CDLL(str(so))
    for name in ("plain", "exact", "recip", "wide"):
        getattr(lib, f"run_{name}").argtypes = [ctypes.c_void_p] * 4
    return lib


@needs_gcc
@needs_avx2
def test_hoisted_kernel_is_bit_identical_reciprocals_within_two_ulp_and_width_8_the_same(tmp_path):
    fn = _toy()
    lib = _kernel_harness(fn, tmp_path)
    rng = np.random.default_rng(3)
    worst = 0.0
    for _ in range(50):
        x = rng.normal(scale=2, size=(4, 2))
        c = rng.uniform(0.3, 3, size=(4, 2)) * rng.choice([-1, 1], size=(4, 2))
        u = rng.choice([0.0, 1.0, 0.37], size=4)
        outs = {}
        for name in ("plain", "exact", "recip"):
            out = np.empty((4, 7))
            getattr(lib, f"run_{name}")(np.ascontiguousarray(x).ctypes.data, np.ascontiguousarray(c).ctypes.data,
                                        np.ascontiguousarray(u).ctypes.data, out.ctypes.data)
            outs[name] = out
        want = np.array([np.asarray(fn(x[l], c[l], u[l])[0]).ravel() for l in range(4)])  # CasADi's own evaluation
        assert np.array_equal(outs["exact"], outs["plain"])  # hoisting moves work, changes no bit
        # the lane form computes f (sin: libmvec against libm, a few ulp, amplified by cancellations)
        np.testing.assert_allclose(outs["plain"], want, rtol=1e-12, atol=1e-13)
        # a * (1/d) against a / d: two roundings instead of one (outputs 1, 2, 3, 6 are one quotient)
        q = [1, 2, 3, 6]
        ulp = np.abs(outs["recip"][:, q] - outs["exact"][:, q]) / np.spacing(np.abs(outs["exact"][:, q]))
        worst = max(worst, float(ulp.max()))
        # output 0, x0/c0 + g x1: that ulp relative to its terms; 4, 5 are divisions kept
        terms = np.abs(x[:, 0] / c[:, 0]) + np.abs(outs["exact"][:, 0] - x[:, 0] / c[:, 0])
        assert np.all(np.abs(outs["recip"][:, 0] - outs["exact"][:, 0]) <= 4 * np.spacing(terms))
        assert np.array_equal(outs["recip"][:, 4:6], outs["exact"][:, 4:6])
        # 8 runs per value: the 4-run results of both halves, bit for bit
        wide = np.empty((8, 7))
        xx, cc, uu = (np.ascontiguousarray(np.concatenate([v, v[::-1]])) for v in (x, c, u))
        lib.run_wide(xx.ctypes.data, cc.ctypes.data, uu.ctypes.data, wide.ctypes.data)
        assert np.array_equal(wide, np.concatenate([outs["recip"], outs["recip"][::-1]]))
    assert worst <= 2.0
    assert worst > 0  # the reciprocal route does move last bits (the test sees the difference)
