"""Time one generated CasADi function in a plain C loop of its own, and count its operations.

The cost of a control law per control step is measured on the law alone, outside the
simulator: :func:`build_harness` generates the function's C (``casadi.CodeGenerator``),
compiles it with :data:`HARNESS_SOURCE` (a C ``main``) into an executable, and keeps the
executable in the verified cache (:class:`~toolbox.codegen.verified.Store`, role ``.exe``;
key: the generated C, this harness source, the compiler, its version and the flags).
:func:`run_harness` runs the verified executable as a subprocess and parses what it prints.

The harness (stdin: ``calls repeats`` then every input's numbers in order)::

    out I v0 v1 ...      the outputs of one call (%.17g), for checking against CasADi
    overhead_ns X        one iteration of the timed loop without the call (per call)
    rep X                ns per call of one repetition (``calls`` calls between two
                         clock_gettime(CLOCK_MONOTONIC) readings), ``repeats`` lines
    sink X               the volatile sink (every call's first output entry is added to it)

The compiler cannot drop or hoist the calls: the function lives in its own translation
unit (no cross-unit inlining without LTO), each call reads its first input entry through a
``volatile`` zero added to it (the numbers stay exactly the given ones), and each call's first
output is added to a ``volatile`` sink.

Operation counts (:func:`op_counts`, :func:`flop_count`): the function's instruction list
(``Function.instruction_id``) by CasADi op code.  Flops count ``+ - * /``, negation,
``2x``, ``x^2``, ``1/x`` and ``sqrt`` as one each (:data:`FLOP_OPS`); library calls
(``sin cos tanh exp`` ...: :data:`LIBRARY_OPS`) and the rest (comparisons, ``fmin``/``fmax``,
``sign``, ``fabs``, conditionals: everything else but inputs, outputs, constants and
copies) are counted apart.
"""
from __future__ import annotations

import math
import os
import shutil
import statistics
import subprocess
from dataclasses import dataclass
from pathlib import Path
from typing import Sequence

import casadi as ca
import numpy as np

from toolbox.codegen.cache import CompileError, content_hash
from toolbox.codegen.verified import Store

__all__ = ["HARNESS_SOURCE", "FLOP_OPS", "LIBRARY_OPS", "MOVE_OPS", "HarnessRun", "op_names", "op_counts",
           "flop_count", "library_calls", "other_ops", "compiler_version", "harness_key", "build_harness",
           "run_harness", "HarnessError"]

#: op -> flops (all other ops: 0)
FLOP_OPS = {"OP_ADD": 1, "OP_SUB": 1, "OP_MUL": 1, "OP_DIV": 1, "OP_NEG": 1, "OP_TWICE": 1, "OP_SQ": 1,
            "OP_INV": 1, "OP_SQRT": 1, "OP_FMA": 2}
#: calls of the maths library (libm)
LIBRARY_OPS = ("OP_SIN", "OP_COS", "OP_TAN", "OP_TANH", "OP_EXP", "OP_LOG", "OP_POW", "OP_CONSTPOW",
               "OP_ATAN", "OP_ATAN2", "OP_ASIN", "OP_ACOS", "OP_SINH", "OP_COSH", "OP_ASINH", "OP_ACOSH",
               "OP_ATANH", "OP_LOG1P", "OP_EXPM1", "OP_ERF", "OP_HYPOT", "OP_FMOD", "OP_FLOOR", "OP_CEIL")
#: data movement: not an operation
MOVE_OPS = ("OP_INPUT", "OP_OUTPUT", "OP_CONST", "OP_PARAMETER", "OP_ASSIGN")

HARNESS_SOURCE = r"""
/* nhbot compute-cost harness: time NH_FN in a plain loop (toolbox/codegen/harness.py) */
#include <stdio.h>
#include <stdlib.h>
#include <time.h>
#ifndef casadi_int
#define casadi_int long long int
#endif
int NH_FN(const double** arg, double** res, casadi_int* iw, double* w, int mem);
int NH_WORK(casadi_int* sz_arg, casadi_int* sz_res, casadi_int* sz_iw, casadi_int* sz_w);
int NH_NNZ_IN[] = {NH_NNZ_IN_LIST};
int NH_NNZ_OUT[] = {NH_NNZ_OUT_LIST};
static volatile double nh_zero = 0.0;
static volatile double nh_sink = 0.0;

static double nh_now(void) {
  struct timespec ts;
  clock_gettime(CLOCK_MONOTONIC, &ts);
  return (double)ts.tv_sec * 1e9 + (double)ts.tv_nsec;
}

int main(void) {
  long calls, repeats;
  if (scanf("%ld %ld", &calls, &repeats) != 2 || calls < 1 || repeats < 1) { fprintf(stderr, "bad header\n"); return 2; }
  const int n_in = (int)(sizeof(NH_NNZ_IN) / sizeof(int)), n_out = (int)(sizeof(NH_NNZ_OUT) / sizeof(int));
  casadi_int sz_arg, sz_res, sz_iw, sz_w;
  NH_WORK(&sz_arg, &sz_res, &sz_iw, &sz_w);
  const double** arg = calloc((size_t)(sz_arg > n_in ? sz_arg : n_in) + 1, sizeof(double*));
  double** res = calloc((size_t)(sz_res > n_out ? sz_res : n_out) + 1, sizeof(double*));
  casadi_int* iw = calloc((size_t)sz_iw + 1, sizeof(casadi_int));
  double* w = calloc((size_t)sz_w + 1, sizeof(double));
  double* in[64]; double* out[64];
  if (n_in > 64 || n_out > 64 || !arg || !res || !iw || !w) { fprintf(stderr, "too many inputs\n"); return 2; }
  for (int i = 0; i < n_in; ++i) {
    in[i] = calloc((size_t)NH_NNZ_IN[i] + 1, sizeof(double));
    for (int j = 0; j < NH_NNZ_IN[i]; ++j)
      if (scanf("%lf", &in[i][j]) != 1) { fprintf(stderr, "input %d: expected %d numbers\n", i, NH_NNZ_IN[i]); return 2; }
    arg[i] = in[i];
  }
  for (int i = 0; i < n_out; ++i) { out[i] = calloc((size_t)NH_NNZ_OUT[i] + 1, sizeof(double)); res[i] = out[i]; }
  const int first_in = NH_NNZ_IN[0] > 0 ? 0 : -1, first_out = NH_NNZ_OUT[0] > 0 ? 0 : -1;
  const double base = first_in == 0 ? in[0][0] : 0.0;
  if (NH_FN(arg, res, iw, w, 0) != 0) { fprintf(stderr, "function returned an error\n"); return 3; }
  for (int i = 0; i < n_out; ++i) {
    printf("out %d", i);
    for (int j = 0; j < NH_NNZ_OUT[i]; ++j) printf(" %.17g", out[i][j]);
    printf("\n");
  }
  /* the loop without the call: what the measurement itself costs per call */
  double t0 = nh_now();
  for (long k = 0; k < calls; ++k) {
    if (first_in == 0) in[0][0] = base + nh_zero;
    if (first_out == 0) nh_sink += out[0][0];
  }
  printf("overhead_ns %.6g\n", (nh_now() - t0) / (double)calls);
  for (long r = 0; r < repeats; ++r) {
    t0 = nh_now();
    for (long k = 0; k < calls; ++k) {
      if (first_in == 0) in[0][0] = base + nh_zero;
      NH_FN(arg, res, iw, w, 0);
      if (first_out == 0) nh_sink += out[0][0];
    }
    printf("rep %.6g\n", (nh_now() - t0) / (double)calls);
  }
  printf("sink %.17g\n", (double)nh_sink);
  return 0;
}
"""


class HarnessError(RuntimeError):
    """The harness did not run or printed something unexpected (an internal failure)."""


@dataclass(frozen=True)
class HarnessRun:
    """What one run of the harness printed: ``samples`` (ns per call, one per repetition),
    ``overhead_ns`` (the timed loop without the call, per call), ``outputs`` (one call's
    outputs), ``calls`` per repetition."""

    samples: tuple[float, ...]
    overhead_ns: float
    outputs: tuple[tuple[float, ...], ...]
    calls: int

    @property
    def median(self) -> float:
        return float(statistics.median(self.samples))

    @property
    def minimum(self) -> float:
        return float(min(self.samples))

    def quantile(self, q: float) -> float:
        return float(np.quantile(np.asarray(self.samples), q))


def op_names() -> dict[int, str]:
    """CasADi op code -> ``OP_*`` name."""
    return {getattr(ca, n): n for n in dir(ca) if n.startswith("OP_") and isinstance(getattr(ca, n), int)}


def op_counts(fn: ca.Function) -> dict[str, int]:
    """Instructions of the SX function ``fn`` by op name (``OP_*``), sorted by name."""
    if not fn.is_a("SXFunction"):
        raise ValueError(f"{fn.name()}: operation counts need an SX function")
    names = op_names()
    counts: dict[str, int] = {}
    for k in range(fn.n_instructions()):
        op = names.get(fn.instruction_id(k), f"op {fn.instruction_id(k)}")
        counts[op] = counts.get(op, 0) + 1
    return dict(sorted(counts.items()))


def flop_count(counts: dict[str, int]) -> int:
    """Flops of an :func:`op_counts` table (:data:`FLOP_OPS` weights)."""
    return sum(FLOP_OPS.get(op, 0) * n for op, n in counts.items())


def library_calls(counts: dict[str, int]) -> dict[str, int]:
    """``{sin, cos, tanh, exp, ...: n}`` of an :func:`op_counts` table (only the ops present, plus
    sin, cos, tanh, exp always)."""
    out = {op[3:].lower(): counts.get(op, 0) for op in ("OP_SIN", "OP_COS", "OP_TANH", "OP_EXP")}
    for op in LIBRARY_OPS:
        if counts.get(op):
            out[op[3:].lower()] = counts[op]
    return out


def other_ops(counts: dict[str, int]) -> int:
    """Instructions that are neither flops, library calls nor data movement."""
    return sum(n for op, n in counts.items() if op not in FLOP_OPS and op not in LIBRARY_OPS and op not in MOVE_OPS)


def compiler_version(compiler: str = "gcc") -> str:
    """First line of ``compiler --version`` ('' when it cannot be run)."""
    try:
        proc = subprocess.run([compiler, "--version"], capture_output=True, text=True, timeout=30)
    except (OSError, subprocess.SubprocessError):
        return ""
    return proc.stdout.splitlines()[0].strip() if proc.returncode == 0 and proc.stdout else ""


def _generated_c(fn: ca.Function, directory: str) -> str:
    gen = ca.CodeGenerator(f"{fn.name()}.c", {"with_header": False})
    gen.add(fn)
    return Path(gen.generate(directory + os.sep)).read_text()


def _main_source(fn: ca.Function) -> str:
    nnz_in = ", ".join(str(fn.nnz_in(i)) for i in range(fn.n_in())) or "0"
    nnz_out = ", ".join(str(fn.nnz_out(i)) for i in range(fn.n_out())) or "0"
    return (f"#define NH_FN {fn.name()}\n#define NH_WORK {fn.name()}_work\n"
            f"#define NH_NNZ_IN_LIST {nnz_in}\n#define NH_NNZ_OUT_LIST {nnz_out}\n" + HARNESS_SOURCE)


def harness_key(c_source: str, main_source: str, cflags: Sequence[str], compiler: str, version: str) -> str:
    """The executable's content key."""
    return content_hash(c_source, main_source, " ".join(cflags), compiler, version)


def build_harness(fn: ca.Function, directory: str | os.PathLike, *, cflags: Sequence[str],
                  compiler: str = "gcc") -> tuple[Path, str]:
    """The verified harness executable of ``fn`` in the cache ``directory`` (built on a miss) and its
    key.  ``cflags``: the compile flags (``-shared`` is dropped: this is an executable).  Raises
    :class:`~toolbox.codegen.cache.CompileError` when the compiler fails or is missing."""
    if shutil.which(compiler) is None:
        raise CompileError(f"{compiler}: no C compiler on PATH (the compute-cost harness needs one)")
    for i in range(fn.n_in()):
        if not fn.sparsity_in(i).is_dense():
            raise ValueError(f"{fn.name()}: input {fn.name_in(i)} is not dense")
    flags = tuple(f for f in cflags if f != "-shared")
    store = Store(directory).open()
    version = compiler_version(compiler)
    with store.temp_dir() as tmp:
        c_source = _generated_c(fn, tmp)
        main = _main_source(fn)
        key = harness_key(c_source, main, flags, compiler, version)
        stem = f"harness_{fn.name()}_{key}"
        path = store.lookup(stem, ".exe")
        if path is not None:
            return path, key
        c_path, main_path = Path(tmp) / f"{fn.name()}.c", Path(tmp) / "nh_harness_main.c"
        main_path.write_text(main)
        exe = Path(tmp) / f"{stem}.exe"
        cmd = [compiler, *flags, str(c_path), str(main_path), "-o", str(exe), "-lm"]
        proc = subprocess.run(cmd, capture_output=True, text=True)
        if proc.returncode != 0:
            raise CompileError(f"{' '.join(cmd)} failed ({proc.returncode}):\n{proc.stderr[-4000:]}")
        path, _ = store.publish(stem, ".exe", exe, inputs={"function": fn.name(), "cflags": list(flags),
                                                          "compiler": compiler, "compiler_version": version,
                                                          "casadi": ca.__version__})
    checked = store.lookup(stem, ".exe")
    if checked is None:  # pragma: no cover - a fresh publish that does not verify
        raise HarnessError(f"{path}: the published harness does not verify")
    return checked, key


def run_harness(path: str | os.PathLike, inputs: Sequence[np.ndarray], *, calls: int, repeats: int,
                timeout: float = 600.0) -> HarnessRun:
    """Run the verified harness ``path`` on ``inputs`` (one array per function input, column-major
    numbers) and parse its output."""
    if calls < 1 or repeats < 1:
        raise ValueError(f"calls and repeats must be >= 1, got {calls}, {repeats}")
    numbers = [f"{calls} {repeats}"]
    for a in inputs:
        flat = np.asarray(a, dtype=float).reshape(-1, order="F")
        if not np.all(np.isfinite(flat)):
            raise ValueError("the harness inputs must be finite")
        numbers.append(" ".join(repr(float(v)) for v in flat))
    try:
        proc = subprocess.run([str(path)], input="\n".join(numbers) + "\n", capture_output=True, text=True,
                              timeout=timeout)
    except (OSError, subprocess.SubprocessError) as exc:
        raise HarnessError(f"{path}: could not run ({exc})") from None
    if proc.returncode != 0:
        raise HarnessError(f"{path} exited with {proc.returncode}: {proc.stderr.strip()[-2000:]}")
    return parse_output(proc.stdout, calls=calls, repeats=repeats)


def parse_output(text: str, *, calls: int, repeats: int) -> HarnessRun:
    """The :class:`HarnessRun` of the harness's stdout (module docstring); anything else is a
    :class:`HarnessError`."""
    samples: list[float] = []
    outputs: dict[int, tuple[float, ...]] = {}
    overhead = math.nan
    sink = None
    for line in text.splitlines():
        parts = line.split()
        if not parts:
            continue
        try:
            if parts[0] == "out":
                outputs[int(parts[1])] = tuple(float(v) for v in parts[2:])
            elif parts[0] == "overhead_ns":
                overhead = float(parts[1])
            elif parts[0] == "rep":
                samples.append(float(parts[1]))
            elif parts[0] == "sink":
                sink = float(parts[1])
            else:
                raise ValueError(line)
        except (ValueError, IndexError):
            raise HarnessError(f"unexpected harness output line {line!r}") from None
    if len(samples) != repeats or sink is None or not math.isfinite(overhead):
        raise HarnessError(f"harness output incomplete: {len(samples)} of {repeats} repetitions, "
                           f"sink {'present' if sink is not None else 'missing'}")
    if not all(math.isfinite(s) and s > 0 for s in samples):
        raise HarnessError(f"harness timings not positive and finite: {samples[:5]}")
    return HarnessRun(tuple(samples), overhead, tuple(outputs[i] for i in sorted(outputs)), calls)
