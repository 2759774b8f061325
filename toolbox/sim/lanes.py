"""SIMD lanes: C for 4 runs of one SX function at once, emitted from its instruction list.

:func:`emit_lane_function` walks ``fn.instruction_id/input/output/constant`` of a
CasADi SX function (the closed-loop step of :mod:`toolbox.sim.integrator`) and writes
a C function over GCC vector types, one run per lane of an AVX2 register::

    typedef double v4d __attribute__((vector_size(32)));
    static void NAME(const v4d *const *arg, v4d *const *res);

``arg[i][j]`` holds entry ``j`` of input ``i`` for the 4 runs; outputs likewise
(outputs listed in ``skip_outputs`` are not written; ``res[i]`` may then be NULL).
Every instruction becomes one statement on a fresh ``const v4d`` (SSA form: gcc
allocates the registers).  ``+ - * /``, ``sqrt``, ``fabs``, comparisons, ``sign``,
``fmin``/``fmax`` (C99 NaN rule: the non-NaN operand), ``if_else_zero`` are exact IEEE
lane operations, the same results as the scalar code.  ``sin cos tan tanh exp log
atan asin acos sinh cosh log1p expm1 erf`` call glibc's libmvec AVX2 variants
(``_ZGVdN4v_sin``..., declared here; link ``-lmvec -lm``), ``pow`` / ``atan2``
``_ZGVdN4vv_*``: these may differ from scalar libm in the last bits (libmvec: <= 4 ulp).
Operations without a vector form are evaluated lane by lane with the scalar libm
function; an op code not known here raises :class:`LaneError` (the caller then uses
the scalar engine), never a silent wrong result.

:func:`emit_lane_kernel` (what the campaign driver uses, :data:`CAMPAIGN_KERNEL`) splits the
step into a per-run prologue and the step by a dependency analysis on the instruction list
(:func:`levels`: a value is run-constant when all its operands are, starting from the
parameters/gains input): the run-constant work is done once per run, and a division by a
run-constant (or by a step-constant that divides several values, such as the mass after the
payload drop) becomes a multiplication by its reciprocal, computed once.  Hoisting alone
changes no bit; the reciprocals move results in the last bits (``a * (1 / d)`` is within
~1.5 ulp of ``a / d``): the step of the paper's ``nn`` loop goes from 42 divisions to 3.
sin and cos of one argument stay two libmvec calls: libmvec's ``_ZGVdN4vvv_sincos`` was
measured slower here (it scatters through a vector of pointers) and differs from them in the
last bits.

The lane code is compiled under ``#pragma GCC target("avx2")`` only: no ``-march=native``
and no FMA (``-ffp-contract=off``), because FMA contraction changes the last bits of
``a * b + c`` and makes results depend on the machine (:data:`LANE_CFLAGS`).  Whether
the CPU has AVX2 is checked at run time (``__builtin_cpu_supports``) by the driver of
:mod:`toolbox.sim.cloop` (:data:`~toolbox.sim.cloop.METRICS_DRIVER_SOURCE`), which
otherwise runs the CasADi-generated scalar step lane by lane.

Agreement measured: every exact op equals CasADi's generated scalar C bit for bit,
signed zeros and NaN included, and the libmvec ops are within 4 ulp of libm
(tests/test_lanes.py); the prologue changes no bit and a reciprocal moves a quotient by <= 2
ulp (tests/test_lanes.py, on a toy step with run- and step-constant divisors); the campaign metrics of the lane engine equal ``compute_metrics``
on the scalar engine's trajectory to <= 1e-12 relative (the final error, a ~1e-4 m
difference of O(1) positions, to <= 1e-13 absolute: tests/test_streaming.py); the IAE of
the bench's 64 runs of the 20 s line scenario differs from the scalar driver's by <= 3e-15
relative.
"""
from __future__ import annotations

import re
from dataclasses import dataclass
from pathlib import Path

import casadi as ca

__all__ = ["CAMPAIGN_KERNEL", "LANES", "LANE_CFLAGS", "LANE_PRELUDE", "Instr", "LaneError", "LaneKernel", "WIDE_PRELUDE", "emit_lane_function",
           "emit_lane_kernel", "emitter_digest", "levels", "program"]

LANES = 4
#: flags of the lane library (the avx2 target is set by a pragma around the lane code only)
LANE_CFLAGS: tuple[str, ...] = ("-O2", "-fPIC", "-shared", "-ffp-contract=off")
#: how the campaign driver (:data:`toolbox.sim.cloop.METRICS_DRIVER_SOURCE`) emits the closed-loop
#: step ``(x, c, u) -> (x_next, c_next, y)`` (:func:`emit_lane_kernel`): ``c`` (parameters, gains)
#: is constant over a run, ``u`` (the stream row) over a step, ``c_next`` is not written
CAMPAIGN_KERNEL = {"run_inputs": (1,), "step_inputs": (2,), "skip_outputs": (1,), "reciprocals": True, "width": 4}


class LaneError(ValueError):
    """The function uses an operation the lane emitter does not know."""


LANE_PRELUDE = r"""
typedef double v4d __attribute__((vector_size(32)));
typedef long long v4l __attribute__((vector_size(32)));
#define NH_SPLAT(a) ((v4d){(a), (a), (a), (a)})
#ifndef NH_NO_LANES
#pragma GCC push_options
#pragma GCC target("avx2")
extern v4d _ZGVdN4v_sin(v4d); extern v4d _ZGVdN4v_cos(v4d); extern v4d _ZGVdN4v_tan(v4d);
extern v4d _ZGVdN4v_tanh(v4d); extern v4d _ZGVdN4v_exp(v4d); extern v4d _ZGVdN4v_log(v4d);
extern v4d _ZGVdN4v_atan(v4d); extern v4d _ZGVdN4v_asin(v4d); extern v4d _ZGVdN4v_acos(v4d);
extern v4d _ZGVdN4v_sinh(v4d); extern v4d _ZGVdN4v_cosh(v4d); extern v4d _ZGVdN4v_log1p(v4d);
extern v4d _ZGVdN4v_expm1(v4d); extern v4d _ZGVdN4v_erf(v4d);
extern v4d _ZGVdN4vv_pow(v4d, v4d); extern v4d _ZGVdN4vv_atan2(v4d, v4d);
static inline v4d nh_sel(v4l m, v4d a, v4d b) { return (v4d)((m & (v4l)a) | (~m & (v4l)b)); }
static inline v4d nh_b2d(v4l m) { return (v4d)(m & (v4l)NH_SPLAT(1.0)); }
static inline v4d nh_fabs(v4d a) { return (v4d)((v4l)a & (v4l){0x7fffffffffffffffLL, 0x7fffffffffffffffLL,
                                                               0x7fffffffffffffffLL, 0x7fffffffffffffffLL}); }
static inline v4d nh_sqrt(v4d a) { return __builtin_ia32_sqrtpd256(a); }
/* casadi_sign: x<0 ? -1 : x>0 ? 1 : x (NaN and +-0 stay) */
static inline v4d nh_sign(v4d a) { return nh_sel(a < 0, NH_SPLAT(-1.0), nh_sel(a > 0, NH_SPLAT(1.0), a)); }
/* C99 fmin/fmax: a NaN operand gives the other one */
static inline v4d nh_fmin(v4d a, v4d b) { return nh_sel(b != b, a, nh_sel(a < b, a, b)); }
static inline v4d nh_fmax(v4d a, v4d b) { return nh_sel(b != b, a, nh_sel(a > b, a, b)); }
#define NH_LANEWISE1(f, a) ((v4d){f((a)[0]), f((a)[1]), f((a)[2]), f((a)[3])})
#define NH_LANEWISE2(f, a, b) ((v4d){f((a)[0], (b)[0]), f((a)[1], (b)[1]), f((a)[2], (b)[2]), f((a)[3], (b)[3])})
#pragma GCC pop_options
#endif
"""

#: two AVX2 registers per value (``width=8`` of :func:`emit_lane_kernel`): gcc splits every op of
#: the 64-byte vectors into two independent 256-bit ops (the same op on each half: the same
#: results per run), so two groups of 4 runs overlap in the core's pipelines; the libmvec calls
#: are made on each half.  Needs :data:`LANE_PRELUDE` before it.
WIDE_PRELUDE = r"""
typedef double v8d __attribute__((vector_size(64)));
typedef long long v8l __attribute__((vector_size(64)));
#define NH_SPLAT8(a) ((v8d){(a), (a), (a), (a), (a), (a), (a), (a)})
#ifndef NH_NO_LANES
#pragma GCC push_options
#pragma GCC target("avx2")
#define NH8_LO(a) __builtin_shufflevector((a), (a), 0, 1, 2, 3)
#define NH8_HI(a) __builtin_shufflevector((a), (a), 4, 5, 6, 7)
#define NH8_CAT(l, h) __builtin_shufflevector((l), (h), 0, 1, 2, 3, 4, 5, 6, 7)
#define NH8_V1(f) static inline v8d nh8_##f(v8d a) { \
    const v4d l = _ZGVdN4v_##f(NH8_LO(a)), h = _ZGVdN4v_##f(NH8_HI(a)); return NH8_CAT(l, h); }
#define NH8_V2(f) static inline v8d nh8_##f(v8d a, v8d b) { \
    const v4d l = _ZGVdN4vv_##f(NH8_LO(a), NH8_LO(b)), h = _ZGVdN4vv_##f(NH8_HI(a), NH8_HI(b)); return NH8_CAT(l, h); }
NH8_V1(sin) NH8_V1(cos) NH8_V1(tan) NH8_V1(tanh) NH8_V1(exp) NH8_V1(log) NH8_V1(atan) NH8_V1(asin) NH8_V1(acos)
NH8_V1(sinh) NH8_V1(cosh) NH8_V1(log1p) NH8_V1(expm1) NH8_V1(erf) NH8_V2(pow) NH8_V2(atan2)
static inline v8d nh8_sel(v8l m, v8d a, v8d b) { return (v8d)((m & (v8l)a) | (~m & (v8l)b)); }
static inline v8d nh8_b2d(v8l m) { return (v8d)(m & (v8l)NH_SPLAT8(1.0)); }
static inline v8d nh8_fabs(v8d a) { return (v8d)((v8l)a & ((v8l){0} + 0x7fffffffffffffffLL)); }
static inline v8d nh8_sqrt(v8d a) {
  const v4d l = __builtin_ia32_sqrtpd256(NH8_LO(a)), h = __builtin_ia32_sqrtpd256(NH8_HI(a)); return NH8_CAT(l, h); }
static inline v8d nh8_sign(v8d a) { return nh8_sel(a < 0, NH_SPLAT8(-1.0), nh8_sel(a > 0, NH_SPLAT8(1.0), a)); }
static inline v8d nh8_fmin(v8d a, v8d b) { return nh8_sel(b != b, a, nh8_sel(a < b, a, b)); }
static inline v8d nh8_fmax(v8d a, v8d b) { return nh8_sel(b != b, a, nh8_sel(a > b, a, b)); }
#define NH8_LANEWISE1(f, a) ((v8d){f((a)[0]), f((a)[1]), f((a)[2]), f((a)[3]), f((a)[4]), f((a)[5]), f((a)[6]), \
                                   f((a)[7])})
#define NH8_LANEWISE2(f, a, b) ((v8d){f((a)[0], (b)[0]), f((a)[1], (b)[1]), f((a)[2], (b)[2]), f((a)[3], (b)[3]), \
                                      f((a)[4], (b)[4]), f((a)[5], (b)[5]), f((a)[6], (b)[6]), f((a)[7], (b)[7])})
#pragma GCC pop_options
#endif
"""

_UNARY = {
    "OP_NEG": "(-{0})", "OP_TWICE": "(2. * {0})", "OP_SQ": "({0} * {0})", "OP_INV": "(1. / {0})",
    "OP_FABS": "nh_fabs({0})", "OP_SQRT": "nh_sqrt({0})", "OP_SIGN": "nh_sign({0})",
    "OP_NOT": "nh_b2d({0} == 0)", "OP_ASSIGN": "{0}",
    "OP_SIN": "_ZGVdN4v_sin({0})", "OP_COS": "_ZGVdN4v_cos({0})", "OP_TAN": "_ZGVdN4v_tan({0})",
    "OP_TANH": "_ZGVdN4v_tanh({0})", "OP_EXP": "_ZGVdN4v_exp({0})", "OP_LOG": "_ZGVdN4v_log({0})",
    "OP_ATAN": "_ZGVdN4v_atan({0})", "OP_ASIN": "_ZGVdN4v_asin({0})", "OP_ACOS": "_ZGVdN4v_acos({0})",
    "OP_SINH": "_ZGVdN4v_sinh({0})", "OP_COSH": "_ZGVdN4v_cosh({0})", "OP_LOG1P": "_ZGVdN4v_log1p({0})",
    "OP_EXPM1": "_ZGVdN4v_expm1({0})", "OP_ERF": "_ZGVdN4v_erf({0})",
    "OP_FLOOR": "NH_LANEWISE1(floor, {0})", "OP_CEIL": "NH_LANEWISE1(ceil, {0})",
    "OP_ASINH": "NH_LANEWISE1(asinh, {0})", "OP_ACOSH": "NH_LANEWISE1(acosh, {0})",
    "OP_ATANH": "NH_LANEWISE1(atanh, {0})",
}
_BINARY = {
    "OP_ADD": "({0} + {1})", "OP_SUB": "({0} - {1})", "OP_MUL": "({0} * {1})", "OP_DIV": "({0} / {1})",
    "OP_LT": "nh_b2d({0} < {1})", "OP_LE": "nh_b2d({0} <= {1})", "OP_EQ": "nh_b2d({0} == {1})",
    "OP_NE": "nh_b2d({0} != {1})", "OP_AND": "nh_b2d(({0} != 0) & ({1} != 0))",
    "OP_OR": "nh_b2d(({0} != 0) | ({1} != 0))", "OP_FMIN": "nh_fmin({0}, {1})", "OP_FMAX": "nh_fmax({0}, {1})",
    "OP_IF_ELSE_ZERO": "nh_sel({0} != 0, {1}, NH_SPLAT(0.0))",
    "OP_POW": "_ZGVdN4vv_pow({0}, {1})", "OP_CONSTPOW": "_ZGVdN4vv_pow({0}, {1})",
    "OP_ATAN2": "_ZGVdN4vv_atan2({0}, {1})", "OP_FMOD": "NH_LANEWISE2(fmod, {0}, {1})",
    "OP_COPYSIGN": "NH_LANEWISE2(copysign, {0}, {1})", "OP_HYPOT": "NH_LANEWISE2(hypot, {0}, {1})",
}


def _op_names() -> dict[int, str]:
    return {getattr(ca, n): n for n in dir(ca) if n.startswith("OP_") and isinstance(getattr(ca, n), int)}


def _check(fn: ca.Function) -> None:
    if not fn.is_a("SXFunction"):
        raise LaneError(f"{fn.name()}: the lane emitter needs an SX function")
    for i in range(fn.n_in()):
        if not fn.sparsity_in(i).is_dense():
            raise LaneError(f"{fn.name()}: input {fn.name_in(i)} is not dense")
    for i in range(fn.n_out()):
        if not fn.sparsity_out(i).is_dense():
            raise LaneError(f"{fn.name()}: output {fn.name_out(i)} is not dense")


@dataclass(frozen=True)
class Instr:
    """One instruction of the list in SSA form: ``var = op(args)`` (``var`` is ``t<k>``);
    ``OP_INPUT``: ``args = (input, entry)``; ``OP_OUTPUT``: ``args = (var,)``, ``out = (output,
    entry)``; ``OP_CONST``: ``value``."""

    k: int
    op: str
    var: str
    args: tuple
    out: tuple = ()
    value: float = 0.0


def program(fn: ca.Function) -> list[Instr]:
    """The instruction list of ``fn`` with the work-vector slots renamed to one variable per
    instruction (CasADi reuses slots; here every value has its own name)."""
    _check(fn)
    ops = _op_names()
    cur: dict[int, str] = {}
    prog: list[Instr] = []
    unknown: set[str] = set()
    for k in range(fn.n_instructions()):
        op = ops.get(fn.instruction_id(k), f"op {fn.instruction_id(k)}")
        ins, outs = fn.instruction_input(k), fn.instruction_output(k)
        if op == "OP_OUTPUT":
            prog.append(Instr(k, op, "", (cur[ins[0]],), (outs[0], outs[1])))
            continue
        var = f"t{k}"
        if op == "OP_INPUT":
            prog.append(Instr(k, op, var, (ins[0], ins[1])))
        elif op == "OP_CONST":
            prog.append(Instr(k, op, var, (), value=float(fn.instruction_constant(k))))
        elif op in _UNARY:
            prog.append(Instr(k, op, var, (cur[ins[0]],)))
        elif op in _BINARY:
            prog.append(Instr(k, op, var, (cur[ins[0]], cur[ins[1]])))
        else:
            unknown.add(op)
            continue
        cur[outs[0]] = var
    if unknown:
        raise LaneError(f"{fn.name()}: the lane emitter does not know {', '.join(sorted(unknown))}")
    return prog


def levels(prog: list[Instr], run_inputs: tuple[int, ...], step_inputs: tuple[int, ...] = ()) -> dict[str, int]:
    """The variability of every value: 0 *run-constant* (a constant, an entry of an input in
    ``run_inputs``, or an op all of whose operands are run-constant), 1 *step-constant* (a
    function of run-constants and of the inputs in ``step_inputs`` only: the same in every
    stage of one step), 2 otherwise (it depends on the other inputs: the state)."""
    lev: dict[str, int] = {}
    for ins in prog:
        if ins.op == "OP_OUTPUT":
            continue
        if ins.op == "OP_CONST":
            lev[ins.var] = 0
        elif ins.op == "OP_INPUT":
            lev[ins.var] = 0 if ins.args[0] in run_inputs else 1 if ins.args[0] in step_inputs else 2
        else:
            lev[ins.var] = max(lev[a] for a in ins.args)
    return lev


def _const_expr(value: float) -> str:
    expr = f"NH_SPLAT({value!r})"
    return expr.replace("inf", "__builtin_inf()").replace("nan", "__builtin_nan(\"\")")


def _expr(ins: Instr, name) -> str:
    if ins.op == "OP_INPUT":
        return f"arg[{ins.args[0]}][{ins.args[1]}]"
    if ins.op == "OP_CONST":
        return _const_expr(ins.value)
    table = _UNARY if ins.op in _UNARY else _BINARY
    return table[ins.op].format(*(name(a) for a in ins.args))


def emit_lane_function(fn: ca.Function, name: str, *, skip_outputs: tuple[int, ...] = ()) -> str:
    """C source of ``static void name(const v4d *const *arg, v4d *const *res)`` computing
    ``fn`` for 4 runs (module docstring); needs :data:`LANE_PRELUDE` before it.  Only
    dense vector inputs/outputs are supported (as the step has)."""
    lines = [f"static void {name}(const v4d *const *arg, v4d *const *res) {{"]
    for ins in program(fn):
        if ins.op == "OP_OUTPUT":
            if ins.out[0] not in skip_outputs:
                lines.append(f"  res[{ins.out[0]}][{ins.out[1]}] = {ins.args[0]};")
        else:
            lines.append(f"  const v4d {ins.var} = {_expr(ins, str)};")
    lines.append("}")
    return "\n".join(lines) + "\n"


@dataclass(frozen=True)
class LaneKernel:
    """The lane form of a step split into a per-run prologue and the step (:func:`emit_lane_kernel`).

    ``source``: C of ``static void <name>_prologue(const v4d *const *arg, v4d *h)`` (the
    run-constant values the step needs, from the run inputs only, into ``h[0:hoisted]``) and
    ``static void <name>(const v4d *const *arg, v4d *const *res, const v4d *h)``, and
    ``#define <NAME>_HOISTED hoisted`` (at least 1, the size of ``h``).  ``counts``: the
    step's operations per call (op name -> count; ``OP_INPUT``/``OP_CONST`` not counted),
    ``counts_before``: the same of the instruction list as CasADi gives it (every op in the
    step).  ``reciprocals``: divisions turned into multiplications by a reciprocal."""

    source: str
    hoisted: int
    counts: dict[str, int]
    counts_before: dict[str, int]
    reciprocals: int


_VALUE = re.compile(r"\b((?:r_)?t\d+)\b")
_MEMORY = re.compile(r"\b((?:arg\[\d+\]|h)\[\d+\])")


def _two_groups(step: list[str]) -> str:
    """The 4-run step ``step`` (header, statements, footer) over 8 runs as two interleaved
    4-run groups: every statement twice, on the low and the high half (``t_a``, ``t_b``) of
    the ``v8d`` inputs, one after the other, so the core has two independent chains to
    overlap; the halves meet again in the outputs.  The same operations per run."""
    out = [_widen(step[0])]
    for line in step[1:-2]:
        if line.startswith("  res["):
            target, value = line[2:-1].split(" = ")
            if _VALUE.fullmatch(value):
                out.append(f"  {target} = NH8_CAT({value}_a, {value}_b);")
            else:
                out.append(f"  {target} = {value};")
            continue
        for half, pick in (("a", "NH8_LO"), ("b", "NH8_HI")):
            out.append(_MEMORY.sub(rf"{pick}(\1)", _VALUE.sub(rf"\1_{half}", line)))
    return "\n".join(out + step[-2:])


def _widen(src: str) -> str:
    """The 4-run lane code ``src`` over :data:`WIDE_PRELUDE`'s 8-run vectors (the same op per run)."""
    src = src.replace("v4d", "v8d").replace("NH_SPLAT(", "NH_SPLAT8(").replace("NH_LANEWISE", "NH8_LANEWISE")
    src = re.sub(r"\b_ZGVdN4vv?_(\w+)\(", r"nh8_\1(", src)
    return re.sub(r"\bnh_(sel|b2d|fabs|sqrt|sign|fmin|fmax)\(", r"nh8_\1(", src)


def emit_lane_kernel(fn: ca.Function, name: str, *, run_inputs: tuple[int, ...], step_inputs: tuple[int, ...] = (),
                     skip_outputs: tuple[int, ...] = (), reciprocals: bool = True, width: int = 4) -> LaneKernel:
    """The lane form of ``fn`` with its run-constant work hoisted into a prologue (run once per
    group of 4 runs) by a dependency analysis on the instruction list (:func:`levels`):

    * every run-constant value (0) used by the step is computed in the prologue and read from
      ``h``; this changes no bit (the same operations on the same operands, done once);
    * ``reciprocals=True``: a division ``a / d`` by a run-constant ``d`` becomes ``a * (1 / d)``
      with ``1 / d`` in the prologue, and by a step-constant ``d`` (1) that divides at least two
      values, ``a * r`` with ``r = 1 / d`` computed once in the step.  ``a * (1 / d)`` is not
      ``a / d`` in the last bits (<= 1.5 ulp apart, two roundings instead of one); the same
      IEEE results otherwise for every finite ``d`` of normal size, zeros, infinities and NaN.

    Outputs in ``skip_outputs`` are not written (``res[i]`` may be NULL).  ``width``: runs per
    value, 4 (``v4d``, one AVX2 register) or 8 (``v8d`` of :data:`WIDE_PRELUDE`, two registers:
    the same operations per run, so the same results; ``#define <NAME>_WIDTH`` says which)."""
    if width not in (4, 8):
        raise ValueError(f"width must be 4 or 8, got {width!r}")
    prog = program(fn)
    lev = levels(prog, run_inputs, step_inputs)
    uses: dict[str, int] = {}
    for ins in prog:
        if ins.op == "OP_DIV":
            uses[ins.args[1]] = uses.get(ins.args[1], 0) + 1
    recip = {d for d, n in uses.items() if reciprocals and (lev[d] == 0 or (lev[d] == 1 and n >= 2))}
    # the run-constant values the step reads (operands of a varying op, or an output)
    needed: list[str] = []
    seen: set[str] = set()

    def need(v: str) -> None:
        if v not in seen:
            seen.add(v)
            needed.append(v)

    for ins in prog:
        if ins.op == "OP_OUTPUT":
            if ins.out[0] not in skip_outputs and lev[ins.args[0]] == 0:
                need(ins.args[0])
        elif ins.op not in ("OP_INPUT", "OP_CONST") and lev[ins.var] > 0:
            for j, a in enumerate(ins.args):
                if lev[a] == 0:
                    need("r_" + a if ins.op == "OP_DIV" and j == 1 and a in recip else a)
    defs = {ins.var: ins for ins in prog if ins.op != "OP_OUTPUT"}
    # a hoisted input or constant is read in place (a load or an immediate, like h[i])
    slot = {v: i for i, v in enumerate(v for v in needed
                                       if v.startswith("r_") or defs[v].op not in ("OP_INPUT", "OP_CONST"))}
    pro = [f"static void {name}_prologue(const v4d *const *arg, v4d *h) {{"]
    pro += [f"  const v4d {ins.var} = {_const_expr(ins.value)};" for ins in prog if ins.op == "OP_CONST"]
    for ins in prog:
        if ins.op != "OP_OUTPUT" and lev[ins.var] == 0:
            if ins.op != "OP_CONST":
                pro.append(f"  const v4d {ins.var} = {_expr(ins, str)};")
            if ins.var in recip:
                pro.append(f"  const v4d r_{ins.var} = 1. / {ins.var};")
    pro += [f"  h[{i}] = {v};" for v, i in slot.items()]
    pro += ["  (void)arg; (void)h;", "}"]

    def ref(v: str) -> str:
        if v in slot:
            return f"h[{slot[v]}]"
        return v

    step = [f"static void {name}(const v4d *const *arg, v4d *const *res, const v4d *h) {{"]
    counts: dict[str, int] = {}
    before: dict[str, int] = {}
    made: set[str] = set()
    for ins in prog:
        if ins.op == "OP_OUTPUT":
            if ins.out[0] not in skip_outputs:
                step.append(f"  res[{ins.out[0]}][{ins.out[1]}] = {ref(ins.args[0])};")
            continue
        if ins.op not in ("OP_INPUT", "OP_CONST"):
            before[ins.op] = before.get(ins.op, 0) + 1
        if lev[ins.var] == 0:
            if ins.op == "OP_CONST" or (ins.op == "OP_INPUT" and ins.var in seen):
                step.append(f"  const v4d {ins.var} = {_expr(ins, str)};")
            continue
        if ins.op == "OP_DIV" and ins.args[1] in recip:
            d = ins.args[1]
            if lev[d] == 1 and d not in made:
                made.add(d)
                step.append(f"  const v4d r_{d} = 1. / {d};")
                counts["OP_DIV"] = counts.get("OP_DIV", 0) + 1
            step.append(f"  const v4d {ins.var} = ({ref(ins.args[0])} * {ref('r_' + d)});")
            counts["OP_MUL"] = counts.get("OP_MUL", 0) + 1
            continue
        if ins.op not in ("OP_INPUT", "OP_CONST"):
            counts[ins.op] = counts.get(ins.op, 0) + 1
        step.append(f"  const v4d {ins.var} = {_expr(ins, ref)};")
    step += ["  (void)h;", "}"]
    n = max(1, len(slot))
    if width == 8:
        src = _widen("\n".join(pro)) + "\n" + _two_groups(step) + "\n"
    else:
        src = "\n".join(pro) + "\n" + "\n".join(step) + "\n"
    src = f"#define {name.upper()}_HOISTED {n}\n#define {name.upper()}_WIDTH {width}\n" + src
    n_recip = sum(1 for ins in prog if ins.op == "OP_DIV" and ins.args[1] in recip and lev[ins.var] > 0)
    return LaneKernel(src, len(slot), counts, before, n_recip)


def emitter_digest() -> str:
    """Digest of this module's source (part of the lane library's cache key)."""
    from toolbox.codegen.cache import content_hash

    return content_hash(Path(__file__).read_bytes())
