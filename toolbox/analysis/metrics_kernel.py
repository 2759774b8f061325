"""The trajectory metrics' compiled kernel: one pass in C over a result's strided columns.

:func:`toolbox.analysis.metrics.compute_metrics` reads a whole trajectory (20,001 rows
for the 20 s line).  In NumPy each metric is a few array passes over strided views
(the state columns are views into the engine's output block, the reference a view
into the input stream), about 0.8 ms per run, 10-20 % of the simulation itself.  The
two functions of :data:`KERNEL_SOURCE` do the same work in two passes:

``nh_all_finite(rows, cols, a, s0, s1)``
    1 when no entry of the strided 2-D array ``a`` is a NaN or an infinity (its exponent
    bits are tested, so huge finite values are finite: no "maybe" on overflow).
``nh_track(n1, t, st, q, q0, q1, r, r0, r1, tau, a0, a1, k_event, k_first, out)``
    the position error ``e_k = sqrt(dx^2 + dy^2)`` (``hypot`` where the squares over- or underflow),
    its last value, its trapezoid integral on ``t``, its maximum over ``k >= k_event``
    (NaN when ``k_event >= n1`` or one of those errors is NaN), the sum of ``tau_r^2 + tau_l^2`` over the steps and the
    total variation ``sum |d tau_r| + |d tau_l|`` over the steps after ``k_first``;
    strides in elements.  Sums are compensated (Kahan), as in the campaign engine's C driver
    (:mod:`toolbox.sim.cloop`).

The NumPy implementation in :mod:`toolbox.analysis.metrics` stays the definition and the
fallback; the two agree to rounding (tests: ``tests/test_metrics_kernel.py``, 1e-13
relative on fuzzed inputs, and bit for bit on the decisions: divergence, None).

Build and cache.  The library is compiled once per source and flags into the verified
cache (:class:`~toolbox.codegen.verified.Store`, ``$NHBOT_CACHE`` or ``.cache/functions``;
entry ``metrics_kernel_<key>.so``, key: the source and the flags) and loaded with ``ctypes``
after its digest is checked.  Flags: ``-O3`` (the finiteness test vectorises) and
``-ffp-contract=off`` (no fused multiply-add, so the numbers do not depend on the CPU).
:func:`kernel` returns None, and the metrics use NumPy, when no verified library is cached
and there is no compiler (``NHBOT_NO_COMPILE=1`` or no ``gcc``) or the cache directory
cannot be written; a compiler that fails on this fixed source is an internal error and
raises.
"""
from __future__ import annotations

import ctypes
import os
import subprocess
import sys
import threading
from pathlib import Path

import numpy as np

from toolbox.codegen.verified import CacheDirectoryError, Store, mark_loaded

# toolbox.codegen.cache (content_hash, the compiler check, the cache directory, CompileError) imports
# CasADi: it is imported where the kernel is first looked up, so that importing the metrics (and the
# study plan above them) costs no CasADi

__all__ = ["KERNEL_SOURCE", "KERNEL_CFLAGS", "kernel_key", "kernel", "MetricsKernel"]

KERNEL_SOURCE = r"""
/* nhbot trajectory metrics kernel (toolbox/analysis/metrics_kernel.py) */
#include <math.h>
#include <float.h>
#include <string.h>
#include <stdint.h>

#define NH_EXP 0x7ff0000000000000ULL
#define NL 4 /* independent accumulators: the sums' dependency chains overlap */

static inline uint64_t nh_bits(double x) { uint64_t b; memcpy(&b, &x, sizeof b); return b; }

/* 1 when no entry is a NaN or an infinity (all exponent bits set) */
__attribute__((target_clones("avx2", "default")))
int nh_all_finite(long rows, long cols, const double *a, long s0, long s1) {
  uint64_t bad = 0;
  for (long r = 0; r < rows; ++r) {
    const double *p = a + r * s0;
    if (s1 == 1) {
      for (long c = 0; c < cols; ++c) bad |= (uint64_t)((nh_bits(p[c]) & NH_EXP) == NH_EXP);
    } else {
      for (long c = 0; c < cols; ++c) bad |= (uint64_t)((nh_bits(p[c * s1]) & NH_EXP) == NH_EXP);
    }
  }
  return bad == 0;
}

/* A sum of positive terms in NL lanes of plain partial sums, each flushed every NB additions into one
   compensated (Kahan) total: the partials' chains overlap, and the error stays at a few ulps */
#define NB 32
typedef struct { double p[NL], s, c; } nh_sum;
static inline void nh_flush(nh_sum *a) {
  double v = (a->p[0] + a->p[1]) + (a->p[2] + a->p[3]);
  double y = v - a->c, t = a->s + y;
  a->c = (t - a->s) - y;
  a->s = t;
  a->p[0] = a->p[1] = a->p[2] = a->p[3] = 0.0;
}
static inline double nh_total(nh_sum *a) { nh_flush(a); return a->s; }

/* sqrt(dx^2 + dy^2), or hypot where the squares over- or underflow (e outside [NH_TINY, DBL_MAX]) */
#define NH_TINY 1e-150
static inline double nh_err(const double *q, long q0, long q1, const double *r, long r0, long r1, long k) {
  double dx = r[k * r0] - q[k * q0], dy = r[k * r0 + r1] - q[k * q0 + q1];
  double e = sqrt(dx * dx + dy * dy);
  return e >= NH_TINY && e <= DBL_MAX ? e : hypot(dx, dy);
}

static inline uint64_t nh_bad(const double *p, long n) {
  uint64_t bad = 0;
  for (long c = 0; c < n; ++c) bad |= (uint64_t)((nh_bits(p[c]) & NH_EXP) == NH_EXP);
  return bad;
}

/* one pass over the rows: sample k's position error, the trapezoid (k-1, k), step k-1's torque, and
   chunk k-1 of the block (blen entries checked for finiteness in chunks of bw, in step with the rows) */
__attribute__((target_clones("avx2", "default")))
int nh_track(long n1, const double *t, long st, const double *q, long q0, long q1, const double *r, long r0,
             long r1, const double *tau, long a0, long a1, long k_event, long k_first, const double *blk,
             long blen, long bw, double *out) {
  if (n1 < 1 || blen < 0 || (blen > 0 && bw < 1)) return 1;
  nh_sum iae = {{0}, 0, 0}, ss = {{0}, 0, 0}, var = {{0}, 0, 0};
  double emax[NL] = {-INFINITY, -INFINITY, -INFINITY, -INFINITY};
  uint64_t bad = 0;
  int nan_max = 0; /* a NaN error from k_event on: the maximum is NaN (as NumPy's max) */
  long done = 0; /* block entries checked */
  double e_prev = nh_err(q, q0, q1, r, r0, r1, 0);
  if (k_event <= 0) { emax[0] = e_prev; nan_max |= e_prev != e_prev; }
  const long v0 = k_first + 1 > 1 ? k_first + 1 : 1; /* variation: the jumps into steps v0 .. n1-2 */
  long k = 1, it = 0;
  for (; k + NL <= n1; k += NL) {
    double e[NL];
    for (int l = 0; l < NL; ++l) e[l] = nh_err(q, q0, q1, r, r0, r1, k + l);
    for (int l = 0; l < NL; ++l) {
      const long i = k + l;
      iae.p[l] += 0.5 * (e[l] + (l ? e[l - 1] : e_prev)) * (t[i * st] - t[(i - 1) * st]);
      if (i >= k_event) {
        if (e[l] > emax[l]) emax[l] = e[l];
        nan_max |= e[l] != e[l];
      }
      const double *p = tau + (i - 1) * a0; /* step i-1 */
      ss.p[l] += p[0] * p[0] + p[a1] * p[a1];
      if (i - 1 >= v0) var.p[l] += fabs(p[0] - p[-a0]) + fabs(p[a1] - p[a1 - a0]);
    }
    e_prev = e[NL - 1];
    if (done < blen) {
      long m = blen - done < NL * bw ? blen - done : NL * bw;
      bad |= nh_bad(blk + done, m);
      done += m;
    }
    if (++it == NB) { nh_flush(&iae); nh_flush(&ss); nh_flush(&var); it = 0; }
  }
  for (; k < n1; ++k) {
    double e = nh_err(q, q0, q1, r, r0, r1, k);
    iae.p[0] += 0.5 * (e + e_prev) * (t[k * st] - t[(k - 1) * st]);
    if (k >= k_event) {
      if (e > emax[0]) emax[0] = e;
      nan_max |= e != e;
    }
    const double *p = tau + (k - 1) * a0;
    ss.p[0] += p[0] * p[0] + p[a1] * p[a1];
    if (k - 1 >= v0) var.p[0] += fabs(p[0] - p[-a0]) + fabs(p[a1] - p[a1 - a0]);
    e_prev = e;
  }
  if (done < blen) bad |= nh_bad(blk + done, blen - done);
  double m = fmax(fmax(emax[0], emax[1]), fmax(emax[2], emax[3]));
  out[0] = e_prev; out[1] = nh_total(&iae); out[2] = k_event < n1 && !nan_max ? m : NAN; out[3] = nh_total(&ss);
  out[4] = nh_total(&var); out[5] = bad ? 0.0 : 1.0;
  return 0;
}
"""

KERNEL_CFLAGS: tuple[str, ...] = ("-O3", "-ffp-contract=off", "-fPIC", "-shared")

_MEMO: dict[tuple, "MetricsKernel | None"] = {}
_LOCK = threading.Lock()
_notice_shown = False


def kernel_key() -> str:
    """Content key of the library: the source and the flags."""
    from toolbox.codegen.cache import content_hash  # noqa: PLC0415 - see the imports

    return content_hash(KERNEL_SOURCE, " ".join(KERNEL_CFLAGS))


class MetricsKernel:
    """The loaded library (``ctypes``); the methods take float64 arrays of any strides."""

    def __init__(self, path: str | Path):
        self.path = Path(path)
        self._dll = ctypes.CDLL(str(self.path))
        mark_loaded(self.path)
        vp, lg = ctypes.c_void_p, ctypes.c_long
        self._finite = self._dll.nh_all_finite
        self._finite.restype = ctypes.c_int
        self._finite.argtypes = [lg, lg, vp, lg, lg]
        self._track = self._dll.nh_track
        self._track.restype = ctypes.c_int
        self._track.argtypes = [lg, vp, lg, vp, lg, lg, vp, lg, lg, vp, lg, lg, lg, lg, vp, lg, lg, vp]

    def all_finite(self, a: np.ndarray) -> bool:
        """No NaN or infinity in ``a`` (float64, 0-, 1- or 2-D, any strides)."""
        a = _float64(a)
        if a.size == 0:
            return True
        if a.ndim < 2:
            a = a.reshape(1, -1) if a.ndim == 0 or a.flags.c_contiguous else a[:, None]
        rows, cols = a.shape
        s0, s1 = (s // 8 for s in a.strides)
        return bool(self._finite(rows, cols, a.ctypes.data, s0, s1))

    def track(self, t: np.ndarray, q: np.ndarray, ref: np.ndarray, tau: np.ndarray, k_event: int,
              k_first: int, block: np.ndarray | None = None) -> tuple[float, float, float, float, float, bool]:
        """``(e_final, iae, e_max_from_k_event, sum of tau_r^2 + tau_l^2, variation after k_first,
        block_finite)``: ``q``'s and ``ref``'s first two columns are the positions, ``tau`` has one
        row fewer than ``t``; ``block`` (1-D, contiguous, optional) is checked for finiteness in the
        same pass (True without one)."""
        t, q, ref, tau = (_float64(a) for a in (t, q, ref, tau))
        n1 = t.shape[0]
        if not (t.ndim == 1 and q.ndim == ref.ndim == tau.ndim == 2 and q.shape[0] == ref.shape[0] == n1
                and tau.shape[0] == n1 - 1 and q.shape[1] >= 2 and ref.shape[1] >= 2
                and (n1 == 1 or tau.shape[1] >= 2)):
            raise ValueError(f"track: inconsistent shapes t {t.shape}, q {q.shape}, ref {ref.shape}, tau {tau.shape}")
        if tau.size == 0:  # no steps: a placeholder the loop never reads
            tau = np.zeros((1, 2))
        if block is None:
            blk, blen, bw = 0, 0, 1
        else:
            if block.dtype != np.float64 or block.ndim != 1 or not block.flags.c_contiguous:
                raise ValueError("track: block must be a contiguous 1-D float64 array")
            blk, blen, bw = block.ctypes.data, block.size, max(1, -(-block.size // n1))
        out = np.empty(6)
        status = self._track(n1, t.ctypes.data, t.strides[0] // 8, q.ctypes.data, *(s // 8 for s in q.strides),
                             ref.ctypes.data, *(s // 8 for s in ref.strides), tau.ctypes.data,
                             *(s // 8 for s in tau.strides), int(k_event), int(k_first), blk, blen, bw,
                             out.ctypes.data)
        if status:  # pragma: no cover - guarded by the checks above
            raise RuntimeError(f"nh_track returned {status}")
        return (*(float(v) for v in out[:5]), bool(out[5]))


def _float64(a) -> np.ndarray:
    """``a`` as float64, aligned (data and strides whole elements; a copy only when it is not:
    a view of a byte buffer at an odd offset, say)."""
    a = np.asarray(a, dtype=np.float64)
    if not a.flags.aligned:
        a = np.array(a, dtype=np.float64, order="C")
    return a


def kernel(directory: str | Path | None = None, *, compile: bool | None = None) -> MetricsKernel | None:
    """The verified, loaded kernel from the cache ``directory`` (default: the function cache),
    built on a miss; None when it cannot be had here (module doc).  Memoised per directory.
    ``compile``: allow building (default: when a compiler is available)."""
    if directory is None:  # the hot path (every compute_metrics call): no file system access on a hit
        fast = ("default", os.environ.get("NHBOT_CACHE", ""), compile)
        if fast in _MEMO:
            return _MEMO[fast]
    from toolbox.codegen.cache import compiler_available, default_cache_dir  # noqa: PLC0415 - see the imports

    if directory is None:
        _MEMO[fast] = kernel(default_cache_dir(), compile=compile)
        return _MEMO[fast]
    directory = Path(directory)
    memo = (str(directory.resolve()) if directory.exists() else str(directory.absolute()), compile)
    if memo in _MEMO:
        return _MEMO[memo]
    with _LOCK:
        if memo not in _MEMO:
            _MEMO[memo] = _get(directory, compiler_available() if compile is None else compile)
    return _MEMO[memo]


def _get(directory: Path, can_compile: bool) -> MetricsKernel | None:
    stem = f"metrics_kernel_{kernel_key()}"
    store = Store(directory)
    try:
        path = store.lookup(stem, ".so") if directory.is_dir() else None
        if path is not None:
            try:
                return MetricsKernel(path)
            except OSError:
                pass  # verified but not loadable here (another architecture): rebuild under a new name
        if not can_compile:
            return None
        store.open()
        tmp = store.temp_file(".so")
    except OSError as exc:  # the cache cannot be written: the NumPy path, said once
        _notice(f"notice: metrics kernel not cached ({exc}); trajectory metrics use NumPy")
        return None
    except CacheDirectoryError as exc:  # an unusable NHBOT_CACHE (a file, a dangling link): the metrics
        # have their NumPy definition, so they do not fail over it (the simulator names it as an error)
        _notice(f"notice: metrics kernel not cached ({'; '.join(exc.problems)}); trajectory metrics use NumPy")
        return None
    with store.temp_dir() as build:
        src = Path(build) / "nhbot_metrics_kernel.c"
        src.write_text(KERNEL_SOURCE)
        cmd = ["gcc", *KERNEL_CFLAGS, str(src), "-o", str(tmp), "-lm"]
        proc = subprocess.run(cmd, capture_output=True, text=True)
    if proc.returncode != 0:
        from toolbox.codegen.cache import CompileError  # noqa: PLC0415 - see the imports

        tmp.unlink(missing_ok=True)
        raise CompileError(f"{' '.join(cmd)} failed ({proc.returncode}):\n{proc.stderr[-4000:]}")
    path, _ = store.publish(stem, ".so", tmp, inputs={"kernel": "metrics", "cflags": list(KERNEL_CFLAGS)},
                            keep_existing=path is None)
    checked = store.lookup(stem, ".so")
    if checked is None:  # pragma: no cover - a fresh publish that does not verify
        raise RuntimeError(f"{path}: the published metrics kernel does not verify")
    return MetricsKernel(checked)


def _notice(msg: str) -> None:
    global _notice_shown
    if not _notice_shown:
        _notice_shown = True
        print(msg, file=sys.stderr, flush=True)
