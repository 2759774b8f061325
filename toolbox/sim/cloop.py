"""Runs of the generated closed-loop step, driven by a small C loop (``engine='c'``).

What it is
----------
The one-step SX function of :mod:`toolbox.sim.integrator` (RK4 over plant, controller,
friction, events, noise, saturation) is generated to C by CasADi and compiled, in
one shared library, with :data:`DRIVER_SOURCE`: a loop over the steps of each run
that calls the generated step, with the runs of a batch handed out one at a time to
POSIX threads (an atomic counter: a thread slowed down by the shared machine takes fewer
runs; 30 batches of 64 line runs here: median 232 ns per run-step, interquartile range
226-254, max 378, against 252, 224-302 and 477 with a fixed half of the runs per thread).
Python calls it once per simulation (``ctypes``; the GIL is released during the
call) and the loop writes every output row straight into the caller's NumPy array.

Why, measured on this machine (2 shared cores; nn step, 831 instructions; see
``reports/bench``): CasADi's own route -- a compiled block of 1000 steps
(``mapaccum``), the blocks of a run chained by a second ``mapaccum``, a batch as a
``map(..., 'thread', 2)`` of the block -- costs ~0.5 us per step in one run and
~0.4-0.55 us per run-step in a 64-run batch: the threaded ``map`` barely scales and
every block call crosses the CasADi function machinery.  The same generated step in a
plain C loop costs ~0.35 us per step (one thread) and ~0.19 us per run-step with 64
runs in 2 threads.  The arithmetic of both engines is the same generated C code
compiled with the same flags, so they give bit-identical trajectories (tested).

The CasADi route stays: it is the engine without a C compiler (the virtual
machine) and ``engine='casadi'`` selects it (the bench measures both).

The campaign driver (:data:`METRICS_DRIVER_SOURCE`, :class:`MetricsLibrary`, used by
:mod:`toolbox.analysis.streaming`) is a second library of the same step: 4 runs per AVX2
register (the lane form of :mod:`toolbox.sim.lanes`), the metrics of
:func:`toolbox.analysis.metrics.compute_metrics` accumulated per run while it
integrates, no output row stored; per-run event rows (payload drop, friction step)
replace the stream's flags, so runs with different event times share a call.

Contract of the library (``nhbot_run``)::

    status = nhbot_run(n_steps, n_runs, n_threads, X0[n_runs x nx], C[n_runs x nc],
                       U[n_steps x nu], Y[n_runs x n_steps x ny], first_nan[n_runs],
                       first_bad[n_runs])

Run ``r`` starts at ``X0[r]`` with constants ``C[r]``; step ``k`` reads stream row
``U[k]`` and writes output row ``Y[r, k]`` (the outputs at the *start* of step k).
The step turns a diverging next state into NaN (``integrator.DIVERGENCE_LIMIT``); the
loop then stops that run, fills its remaining rows with NaN and records the first
NaN row in ``first_nan[r]`` (-1 if none).  ``first_bad[r]`` is the first row of ``Y[r]``
with a non-finite entry in any column (its exponent bits tested as the row is written;
-1 if none): the simulator's divergence rule needs no second pass over a run's output when
it is -1.  ``status``: 0 ok, 1 the generated step
returned an error, 2 out of memory, 3 bad arguments.  ``nhbot_sizes(out[4])`` gives
``nx, nc, nu, ny`` of the compiled step, which :class:`LoopLibrary` checks against
the layout it is given.
"""
from __future__ import annotations

import ctypes
import os
import subprocess
from pathlib import Path

import casadi as ca
import numpy as np

from toolbox.codegen.verified import LIB_MODE, mark_loaded
from toolbox.core.atomic import temp_dir

__all__ = ["DRIVER_SOURCE", "LoopLibrary", "compile_loop_library", "LoopError", "METRICS_DRIVER_SOURCE",
           "MetricsLibrary", "compile_metrics_library"]

DRIVER_SOURCE = r"""
/* nhbot closed-loop driver: calls the CasADi-generated step STEP in a loop. */
#include <math.h>
#include <pthread.h>
#include <stdint.h>
#include <stdlib.h>
#include <string.h>
#include "nhbot_step.h"

#define NHBOT_CAT2(a, b) a##b
#define NHBOT_CAT(a, b) NHBOT_CAT2(a, b)
#define STEP_WORK NHBOT_CAT(STEP, _work)
#define STEP_SP_IN NHBOT_CAT(STEP, _sparsity_in)
#define STEP_SP_OUT NHBOT_CAT(STEP, _sparsity_out)

typedef struct {
  long n_steps, n_runs, nx, nc, nu, ny;
  long *next_run; /* shared by the threads: the next run to take */
  const double *X0, *C, *U;
  double *Y;
  long *first_nan, *first_bad;
  int status;
} nhbot_job;

/* 1 when one of the n entries is a NaN or an infinity (all exponent bits set) */
static int nhbot_nonfinite(const double *y, long n) {
  uint64_t bad = 0;
  for (long i = 0; i < n; ++i) {
    uint64_t b;
    memcpy(&b, y + i, sizeof b);
    bad |= (uint64_t)((b & 0x7ff0000000000000ULL) == 0x7ff0000000000000ULL);
  }
  return bad != 0;
}

static void *nhbot_work(void *p) {
  nhbot_job *j = (nhbot_job *)p;
  casadi_int sz_arg = 0, sz_res = 0, sz_iw = 0, sz_w = 0;
  j->status = 0;
  if (STEP_WORK(&sz_arg, &sz_res, &sz_iw, &sz_w)) { j->status = 1; return NULL; }
  const casadi_real **arg = malloc((sz_arg > 3 ? sz_arg : 3) * sizeof(*arg));
  casadi_real **res = malloc((sz_res > 3 ? sz_res : 3) * sizeof(*res));
  casadi_int *iw = malloc((sz_iw + 1) * sizeof(*iw));
  casadi_real *w = malloc((sz_w + 1) * sizeof(*w));
  double *x = malloc(j->nx * sizeof(double)), *xn = malloc(j->nx * sizeof(double));
  double *cn = malloc((j->nc + 1) * sizeof(double));
  if (!arg || !res || !iw || !w || !x || !xn || !cn) { j->status = 2; goto done; }
  for (;;) {
    /* runs are handed out one at a time: a thread delayed by the machine takes fewer */
    long r = __atomic_fetch_add(j->next_run, 1, __ATOMIC_RELAXED);
    if (r >= j->n_runs) break;
    double *Yr = j->Y + r * j->n_steps * j->ny;
    memcpy(x, j->X0 + r * j->nx, j->nx * sizeof(double));
    j->first_nan[r] = -1;
    long bad = -1;
    for (long k = 0; k < j->n_steps; ++k) {
      arg[0] = x; arg[1] = j->C + r * j->nc; arg[2] = j->U + k * j->nu;
      res[0] = xn; res[1] = cn; res[2] = Yr + k * j->ny;
      if (STEP(arg, res, iw, w, 0)) { j->status = 1; goto done; }
      if (bad < 0 && nhbot_nonfinite(Yr + k * j->ny, j->ny)) bad = k;
      double *t = x; x = xn; xn = t;
      if (isnan(x[0]) && k + 1 < j->n_steps) {  /* diverged: every entry of the state is NaN */
        j->first_nan[r] = k + 1;
        if (bad < 0) bad = k + 1;
        for (long i = (k + 1) * j->ny; i < j->n_steps * j->ny; ++i) Yr[i] = NAN;
        break;
      }
    }
    j->first_bad[r] = bad;
  }
done:
  free(arg); free(res); free(iw); free(w); free(x); free(xn); free(cn);
  return NULL;
}

int nhbot_sizes(long *out) {
  out[0] = STEP_SP_IN(0)[0]; out[1] = STEP_SP_IN(1)[0]; out[2] = STEP_SP_IN(2)[0];
  out[3] = STEP_SP_OUT(2)[0];
  return 0;
}

int nhbot_run(long n_steps, long n_runs, int n_threads, const double *X0, const double *C,
              const double *U, double *Y, long *first_nan, long *first_bad) {
  long sz[4];
  nhbot_sizes(sz);
  if (n_steps < 1 || n_runs < 1 || n_threads < 1) return 3;
  if (n_threads > n_runs) n_threads = (int)n_runs;
  if (n_threads > 64) n_threads = 64;
  pthread_t th[64];
  int started[64];
  nhbot_job jobs[64];
  long next_run = 0;
  for (int i = 0; i < n_threads; ++i) {
    jobs[i] = (nhbot_job){n_steps, n_runs, sz[0], sz[1], sz[2], sz[3], &next_run, X0, C, U, Y, first_nan,
                          first_bad, 0};
    started[i] = 0;
  }
  /* thread 0 is the calling thread; if a thread cannot start, the others take its runs */
  for (int i = 1; i < n_threads; ++i)
    started[i] = pthread_create(&th[i], NULL, nhbot_work, &jobs[i]) == 0;
  nhbot_work(&jobs[0]);
  for (int i = 1; i < n_threads; ++i) {
    if (started[i]) pthread_join(th[i], NULL);
  }
  int status = 0;
  for (int i = 0; i < n_threads; ++i) if ((started[i] || i == 0) && jobs[i].status > status) status = jobs[i].status;
  return status;
}
"""

_STATUS = {1: "the generated step returned an error", 2: "out of memory in the C loop",
           3: "bad arguments to the C loop"}


class LoopError(RuntimeError):
    """The C loop failed (compile error, or a non-zero status at run time)."""


def compile_loop_library(step: ca.Function, so_path: Path, *, compiler: str = "gcc",
                         cflags: tuple[str, ...] = ("-O2", "-fPIC", "-shared")) -> Path:
    """Generate ``step`` to C, compile it with :data:`DRIVER_SOURCE` into ``so_path``.

    Built in a private temporary directory beside ``so_path`` (``.tmp-<pid>-*`` with the
    toolbox's marker, collected by the cache if the process is killed) and moved there with an atomic ``os.replace``
    (mode 0755).  The cache (:func:`toolbox.sim.steps.loop_function`) compiles into a
    temporary path and publishes it with its manifest."""
    so_path = Path(so_path)
    so_path.parent.mkdir(parents=True, exist_ok=True)
    with temp_dir(so_path.parent, str(os.getpid())) as tmp_path:
        tmp = str(tmp_path)
        gen = ca.CodeGenerator("nhbot_step.c", {"with_header": True})
        gen.add(step)
        gen.generate(tmp + os.sep)
        driver = Path(tmp) / "nhbot_driver.c"
        driver.write_text(DRIVER_SOURCE)
        tmp_so = Path(tmp) / so_path.name
        cmd = [compiler, *cflags, "-pthread", f"-DSTEP={step.name()}", "-I", tmp, str(driver),
               str(Path(tmp) / "nhbot_step.c"), "-o", str(tmp_so), "-lm"]
        proc = subprocess.run(cmd, capture_output=True, text=True)
        if proc.returncode != 0:
            raise LoopError(f"{' '.join(cmd)} failed ({proc.returncode}):\n{proc.stderr[-4000:]}")
        os.chmod(tmp_so, LIB_MODE)
        os.replace(tmp_so, so_path)
    return so_path


class LoopLibrary:
    """A compiled step plus driver (see the module docstring), loaded with ``ctypes``."""

    def __init__(self, path: str | os.PathLike, sizes: tuple[int, int, int, int]):
        self.path = Path(path)
        mark_loaded(self.path)  # dlopen keeps this path's library for the process: never rebuild under it
        self._dll = ctypes.CDLL(str(self.path))
        vp = ctypes.c_void_p
        self._dll.nhbot_run.restype = ctypes.c_int
        self._dll.nhbot_run.argtypes = [ctypes.c_long, ctypes.c_long, ctypes.c_int, vp, vp, vp, vp, vp, vp]
        self._dll.nhbot_sizes.restype = ctypes.c_int
        self._dll.nhbot_sizes.argtypes = [vp]
        got = np.zeros(4, dtype=np.int64)
        self._dll.nhbot_sizes(got.ctypes.data)
        self.sizes = tuple(int(v) for v in got)
        if self.sizes != tuple(sizes):
            raise LoopError(f"{self.path.name}: the compiled step has sizes (nx, nc, nu, ny) = {self.sizes}, "
                            f"the layout expects {tuple(sizes)}")

    def run(self, X0: np.ndarray, C: np.ndarray, U: np.ndarray, threads: int = 2, *, first_bad: bool = False
            ) -> tuple[np.ndarray, ...]:
        """``Y`` (n_runs, n_steps, ny) and ``first_nan`` (n_runs,) for runs ``X0`` (n_runs, nx)
        with constants ``C`` (n_runs, nc) over the shared stream ``U`` (n_steps, nu); with
        ``first_bad``, also the first row of each run with a non-finite entry (-1: none; the
        module docstring's contract)."""
        nx, nc, nu, ny = self.sizes
        X0 = np.ascontiguousarray(X0, dtype=np.float64)
        C = np.ascontiguousarray(C, dtype=np.float64)
        U = np.ascontiguousarray(U, dtype=np.float64)
        problems = []
        runs = X0.shape[0] if X0.ndim == 2 else "runs"
        if X0.ndim != 2 or X0.shape[1] != nx or X0.shape[0] < 1:
            problems.append(f"X0 must have shape (runs >= 1, {nx}), got {X0.shape}")
        if C.ndim != 2 or C.shape[1] != nc or (X0.ndim == 2 and C.shape[0] != X0.shape[0]):
            problems.append(f"C must have shape ({runs}, {nc}), got {C.shape}")
        if U.ndim != 2 or U.shape[1] != nu or U.shape[0] < 1:
            problems.append(f"U must have shape (steps >= 1, {nu}), got {U.shape}")
        if isinstance(threads, (bool, np.bool_)) or not isinstance(threads, (int, np.integer)) or threads < 1:
            problems.append(f"threads must be an integer >= 1, got {threads!r}")
        if problems:
            raise ValueError("; ".join(problems))
        n_runs, n_steps = X0.shape[0], U.shape[0]
        Y = np.empty((n_runs, n_steps, ny))
        first_nan = np.empty(n_runs, dtype=np.int64)
        bad = np.empty(n_runs, dtype=np.int64)
        status = self._dll.nhbot_run(n_steps, n_runs, int(threads), X0.ctypes.data, C.ctypes.data, U.ctypes.data,
                                     Y.ctypes.data, first_nan.ctypes.data, bad.ctypes.data)
        if status != 0:
            raise LoopError(f"{self.path.name}: {_STATUS.get(status, f'status {status}')}")
        return (Y, first_nan, bad) if first_bad else (Y, first_nan)


# --------------------------------------------------------------------------- streaming metrics

#: The campaign driver: 4 runs per AVX2 register (the lane step ``nh_lane_step`` emitted by
#: :func:`toolbox.sim.lanes.emit_lane_kernel`, its run-constant work done once per group of 4 runs
#: by ``nh_lane_step_prologue``), metrics accumulated per run while it integrates, no trajectory.
#: Without AVX2 at run time (or compiled with ``-DNH_NO_LANES``) each lane runs the
#: CasADi-generated scalar step ``STEP`` (bit-identical to :data:`DRIVER_SOURCE`'s runs).
#: Contract (``nhbot_metrics``)::
#:
#:     status = nhbot_metrics(n_rows, n_runs, n_threads, X0[n_runs x nx], C[n_runs x nc],
#:                            U[n_rows x nu], EV[n_runs x 3], LAY[8], dt, k_half, OUT[n_runs x 8])
#:
#: ``n_rows = N + 1`` (steps plus the output row at t_N).  ``EV[r] = (k_payload, k_friction,
#: k_event)``: run r's stream has ``s_payload = (k >= k_payload)``, ``s_friction = (k >=
#: k_friction)`` (replacing the columns of ``U``) and its maximum error is taken over rows
#: ``k >= k_event``.  ``LAY = (u_payload, u_friction, u_xr, u_yr, y_x, y_y, y_tau, n_state)``:
#: columns in ``u`` and ``y`` (the state is ``y[0:n_state]``).  ``OUT[r] = (e_N, IAE, max
#: error from k_event (-inf if none), sum (tau_r^2 + tau_l^2) / 2 over the N steps, the same
#: with tau scaled by 2^-600, sum |dtau| over steps k_half..N-1, divergence row (-1 none), 0)``;
#: sums are compensated (Kahan).  Divergence: the first row k with a non-finite entry
#: outside the torque, or (k = 0) a state entry beyond 1e6, or a non-finite torque in row
#: k - 1 (the rule of :mod:`toolbox.sim.result`).  Status as ``nhbot_run``; ``nhbot_lanes()``
#: says 4 when the lane step runs here, 1 when the scalar fallback does.
METRICS_DRIVER_SOURCE = r"""
/* nhbot campaign driver: lane step + metrics accumulated in the loop. */
#include <math.h>
#include <float.h>
#include <pthread.h>
#include <stdlib.h>
#include <string.h>
#include "nhbot_step.h"
#include "nhbot_lanes.h"

#define NHBOT_CAT2(a, b) a##b
#define NHBOT_CAT(a, b) NHBOT_CAT2(a, b)
#define STEP_WORK NHBOT_CAT(STEP, _work)
#define STEP_SP_IN NHBOT_CAT(STEP, _sparsity_in)
#define STEP_SP_OUT NHBOT_CAT(STEP, _sparsity_out)
#ifdef NH_LANE_STEP_WIDTH
#define NL NH_LANE_STEP_WIDTH
#else
#define NL 4
#endif

/* NL runs per value (4: one AVX2 register, 8: two) */
typedef double v4 __attribute__((vector_size(8 * NL)));
typedef long long v4i __attribute__((vector_size(8 * NL)));

typedef struct {
  long n_rows, n_runs, nx, nc, nu, ny, k_half;
  double dt;
  long *next_group;
  const double *X0, *C, *U;
  const long *EV, *LAY;
  double *OUT;
  int lanes, status;
} nh_job;

static int nh_use_lanes(void) {
#ifdef NH_NO_LANES
  return 0;
#else
  __builtin_cpu_init();
  return __builtin_cpu_supports("avx2");
#endif
}

static inline v4 nh_kahan(v4 s, v4 *c, v4 v) {
  v4 y = v - *c, t = s + y;
  *c = (t - s) - y;
  return t;
}
static inline v4 nh_pick(v4i m, v4 a, v4 b) { return (v4)((m & (v4i)a) | (~m & (v4i)b)); }
static inline v4 nh_abs(v4 a) { return (v4)((v4i)a & ((v4i){0} + 0x7fffffffffffffffLL)); }

/* one step of the 4 lanes, with the scalar CasADi step, lane by lane */
static int nh_scalar_lanes(const nh_job *j, const v4 *x, const v4 *c, const v4 *u, v4 *xn, v4 *y,
                           const casadi_real **arg, casadi_real **res, casadi_int *iw, casadi_real *w,
                           double *buf) {
  double *xs = buf, *cs = xs + j->nx, *us = cs + j->nc, *xo = us + j->nu, *co = xo + j->nx, *yo = co + j->nc;
  for (int l = 0; l < NL; ++l) {
    for (long i = 0; i < j->nx; ++i) xs[i] = x[i][l];
    for (long i = 0; i < j->nc; ++i) cs[i] = c[i][l];
    for (long i = 0; i < j->nu; ++i) us[i] = u[i][l];
    arg[0] = xs; arg[1] = cs; arg[2] = us; res[0] = xo; res[1] = co; res[2] = yo;
    if (STEP(arg, res, iw, w, 0)) return 1;
    for (long i = 0; i < j->nx; ++i) xn[i][l] = xo[i];
    for (long i = 0; i < j->ny; ++i) y[i][l] = yo[i];
  }
  return 0;
}

__attribute__((target_clones("avx2", "default")))
static void *nh_work(void *p) {
  nh_job *j = (nh_job *)p;
  const long nx = j->nx, nc = j->nc, nu = j->nu, ny = j->ny, N = j->n_rows - 1;
  const long *L = j->LAY;
  const long u_pay = L[0], u_fric = L[1], u_xr = L[2], u_yr = L[3], y_x = L[4], y_y = L[5], y_tau = L[6],
             n_state = L[7];
  casadi_int sz_arg = 0, sz_res = 0, sz_iw = 0, sz_w = 0;
  j->status = 0;
  if (STEP_WORK(&sz_arg, &sz_res, &sz_iw, &sz_w)) { j->status = 1; return NULL; }
  const casadi_real **arg = malloc((sz_arg > 3 ? sz_arg : 3) * sizeof(*arg));
  casadi_real **res = malloc((sz_res > 3 ? sz_res : 3) * sizeof(*res));
  casadi_int *iw = malloc((sz_iw + 1) * sizeof(*iw));
  casadi_real *w = malloc((sz_w + 1) * sizeof(*w));
  double *buf = malloc((2 * nx + 2 * nc + nu + ny + 1) * sizeof(double));
  v4 *mem = aligned_alloc(8 * NL, 8 * NL * (2 * nx + nc + nu + ny + 1));
  if (!arg || !res || !iw || !w || !buf || !mem) { j->status = 2; goto done; }
  v4 *x = mem, *xn = x + nx, *c = xn + nx, *u = c + nc, *y = u + nu;
#ifndef NH_NO_LANES
  v4 hoist[NH_LANE_STEP_HOISTED];  /* the run-constant values of the lane step (its prologue) */
#endif
  const double big = DBL_MAX, lim = 1e6, scale = 0x1p-600;
  for (;;) {
    long g = __atomic_fetch_add(j->next_group, 1, __ATOMIC_RELAXED);
    long r0 = g * NL;
    if (r0 >= j->n_runs) break;
    long run[NL];
    v4 kp, kf, kev;
    for (int l = 0; l < NL; ++l) {
      long r = r0 + l < j->n_runs ? r0 + l : j->n_runs - 1;  /* padding lanes repeat the last run */
      run[l] = r;
      for (long i = 0; i < nx; ++i) x[i][l] = j->X0[r * nx + i];
      for (long i = 0; i < nc; ++i) c[i][l] = j->C[r * nc + i];
      kp[l] = (double)j->EV[3 * r]; kf[l] = (double)j->EV[3 * r + 1]; kev[l] = (double)j->EV[3 * r + 2];
    }
#ifndef NH_NO_LANES
    if (j->lanes == NL) {
      const v4 *a[3] = {x, c, u};
      nh_lane_step_prologue(a, hoist);
    }
#endif
    v4 zero = {0};
    v4 iae = zero, iae_c = zero, ss = zero, ss_c = zero, ss2 = zero, ss2_c = zero, var = zero, var_c = zero;
    v4 emax = zero - __builtin_inf(), e_prev = zero, e_fin = zero, tp0 = zero, tp1 = zero;
    v4i dead = {0};
    v4 divk = zero - 1;
    for (long k = 0; k < j->n_rows; ++k) {
      const double *Uk = j->U + k * nu;
      double kd = (double)k;
      for (long i = 0; i < nu; ++i) u[i] = zero + Uk[i];
      u[u_pay] = nh_pick(kd >= kp, zero + 1, zero);
      u[u_fric] = nh_pick(kd >= kf, zero + 1, zero);
#ifndef NH_NO_LANES
      if (j->lanes == NL) {
        const v4 *a[3] = {x, c, u};
        v4 *o[3] = {xn, NULL, y};
        nh_lane_step(a, o, hoist);
      } else
#endif
      if (nh_scalar_lanes(j, x, c, u, xn, y, arg, res, iw, w, buf)) { j->status = 1; goto done; }
      v4 *t = x; x = xn; xn = t;
      /* divergence (rule of toolbox.sim.result) */
      v4i bad = {0};
      for (long i = 0; i < ny; ++i) {
        if (i == y_tau || i == y_tau + 1) continue;
        bad |= ~(nh_abs(y[i]) <= big);
        if (k == 0 && i < n_state) bad |= ~(nh_abs(y[i]) <= lim);
      }
      v4i newly = bad & ~dead;
      divk = nh_pick(newly, zero + kd, divk);
      dead |= bad;
      if (k < N) {
        v4i tbad = (~(nh_abs(y[y_tau]) <= big) | ~(nh_abs(y[y_tau + 1]) <= big)) & ~dead;
        divk = nh_pick(tbad, zero + (kd + 1), divk);
        dead |= tbad;
      }
      /* position error and its integral (trapezoid on t_k = k dt) */
      v4 dx = u[u_xr] - y[y_x], dy = u[u_yr] - y[y_y];
      v4 e2 = dx * dx + dy * dy, e;
      for (int l = 0; l < NL; ++l) e[l] = __builtin_sqrt(e2[l]);
      if (k > 0) {
        double h = kd * j->dt - (kd - 1) * j->dt;
        iae = nh_kahan(iae, &iae_c, 0.5 * (e + e_prev) * h);
      }
      e_prev = e;
      v4i after = (kd >= kev) & (e > emax);
      emax = nh_pick(after, e, emax);
      if (k < N) {
        v4 t0 = y[y_tau], t1 = y[y_tau + 1];
        ss = nh_kahan(ss, &ss_c, (t0 * t0 + t1 * t1) / 2.0);
        v4 s0 = t0 * scale, s1 = t1 * scale;
        ss2 = nh_kahan(ss2, &ss2_c, (s0 * s0 + s1 * s1) / 2.0);
        if (k > j->k_half) var = nh_kahan(var, &var_c, nh_abs(t0 - tp0) + nh_abs(t1 - tp1));
        tp0 = t0; tp1 = t1;
      } else {
        e_fin = e;
      }
      int all_dead = 1;
      for (int l = 0; l < NL; ++l) all_dead &= dead[l] != 0;
      if (all_dead) break;
    }
    for (int l = 0; l < NL; ++l) {
      if (r0 + l >= j->n_runs) break;
      double *o = j->OUT + 8 * run[l];
      o[0] = e_fin[l]; o[1] = iae[l]; o[2] = emax[l]; o[3] = ss[l]; o[4] = ss2[l]; o[5] = var[l];
      o[6] = divk[l]; o[7] = 0;
    }
  }
done:
  free(arg); free(res); free(iw); free(w); free(buf); free(mem);
  return NULL;
}

int nhbot_lanes(void) { return nh_use_lanes() ? NL : 1; }

int nhbot_sizes(long *out) {
  out[0] = STEP_SP_IN(0)[0]; out[1] = STEP_SP_IN(1)[0]; out[2] = STEP_SP_IN(2)[0];
  out[3] = STEP_SP_OUT(2)[0];
  return 0;
}

int nhbot_metrics(long n_rows, long n_runs, int n_threads, const double *X0, const double *C, const double *U,
                  const long *EV, const long *LAY, double dt, long k_half, double *OUT) {
  long sz[4];
  nhbot_sizes(sz);
  if (n_rows < 1 || n_runs < 1 || n_threads < 1) return 3;
  long groups = (n_runs + NL - 1) / NL;
  if (n_threads > groups) n_threads = (int)groups;
  if (n_threads > 64) n_threads = 64;
  int lanes = nh_use_lanes() ? NL : 1;
  pthread_t th[64];
  int started[64];
  nh_job jobs[64];
  long next_group = 0;
  for (int i = 0; i < n_threads; ++i) {
    jobs[i] = (nh_job){n_rows, n_runs, sz[0], sz[1], sz[2], sz[3], k_half, dt, &next_group, X0, C, U, EV, LAY,
                       OUT, lanes, 0};
    started[i] = 0;
  }
  for (int i = 1; i < n_threads; ++i)
    started[i] = pthread_create(&th[i], NULL, nh_work, &jobs[i]) == 0;
  nh_work(&jobs[0]);
  for (int i = 1; i < n_threads; ++i) if (started[i]) pthread_join(th[i], NULL);
  int status = 0;
  for (int i = 0; i < n_threads; ++i) if ((started[i] || i == 0) && jobs[i].status > status) status = jobs[i].status;
  return status;
}
"""

_METRICS_COLUMNS = 8


def compile_metrics_library(step: ca.Function, so_path: Path, *, compiler: str = "gcc",
                            step_cflags: tuple[str, ...] = ("-O2", "-fPIC"), lanes: bool = True,
                            kernel: dict | None = None) -> Path:
    """Compile ``step`` (CasADi's C, with ``step_cflags``: the scalar engine's flags, so the
    scalar fallback is bit-identical to it), its lane form (:mod:`toolbox.sim.lanes`) and
    :data:`METRICS_DRIVER_SOURCE` (with :data:`~toolbox.sim.lanes.LANE_CFLAGS` and
    ``-fno-math-errno``, which lets the driver's ``sqrt`` vectorise; it changes no value)
    into ``so_path`` (linked ``-lmvec -lm``).  ``lanes=False`` builds the scalar-only
    variant (``-DNH_NO_LANES``, no libmvec).  ``kernel``: the options of
    :func:`~toolbox.sim.lanes.emit_lane_kernel` (default
    :data:`~toolbox.sim.lanes.CAMPAIGN_KERNEL`; the bench builds variants).  Atomic like
    :func:`compile_loop_library`."""
    from toolbox.sim.lanes import CAMPAIGN_KERNEL, LANE_CFLAGS, LANE_PRELUDE, WIDE_PRELUDE, emit_lane_kernel

    so_path = Path(so_path)
    so_path.parent.mkdir(parents=True, exist_ok=True)
    with temp_dir(so_path.parent, str(os.getpid())) as tmp_path:
        tmp = str(tmp_path)
        gen = ca.CodeGenerator("nhbot_step.c", {"with_header": True})
        gen.add(step)
        gen.generate(tmp + os.sep)
        header = ["#include <math.h>", LANE_PRELUDE, WIDE_PRELUDE]
        if lanes:
            header += ["#ifndef NH_NO_LANES", "#pragma GCC push_options", '#pragma GCC target("avx2")',
                       emit_lane_kernel(step, "nh_lane_step", **(kernel or CAMPAIGN_KERNEL)).source,
                       "#pragma GCC pop_options",
                       "#endif"]
        (Path(tmp) / "nhbot_lanes.h").write_text("\n".join(header) + "\n")
        driver = Path(tmp) / "nhbot_metrics.c"
        driver.write_text(METRICS_DRIVER_SOURCE)
        tmp_so = Path(tmp) / so_path.name
        obj = Path(tmp) / "nhbot_step.o"
        define = [] if lanes else ["-DNH_NO_LANES"]
        cmds = [[compiler, *step_cflags, "-c", "-I", tmp, str(Path(tmp) / "nhbot_step.c"), "-o", str(obj)],
                [compiler, *LANE_CFLAGS, "-fno-math-errno", "-pthread", f"-DSTEP={step.name()}", *define, "-I", tmp,
                 str(driver), str(obj), "-o", str(tmp_so), *(["-lmvec"] if lanes else []), "-lm"]]
        for cmd in cmds:
            proc = subprocess.run(cmd, capture_output=True, text=True)
            if proc.returncode != 0:
                raise LoopError(f"{' '.join(cmd)} failed ({proc.returncode}):\n{proc.stderr[-4000:]}")
        os.chmod(tmp_so, LIB_MODE)
        os.replace(tmp_so, so_path)
    return so_path


class MetricsLibrary:
    """A compiled campaign library (:data:`METRICS_DRIVER_SOURCE`), loaded with ``ctypes``."""

    def __init__(self, path: str | os.PathLike, sizes: tuple[int, int, int, int]):
        self.path = Path(path)
        mark_loaded(self.path)
        self._dll = ctypes.CDLL(str(self.path))
        vp = ctypes.c_void_p
        self._dll.nhbot_metrics.restype = ctypes.c_int
        self._dll.nhbot_metrics.argtypes = [ctypes.c_long, ctypes.c_long, ctypes.c_int, vp, vp, vp, vp, vp,
                                            ctypes.c_double, ctypes.c_long, vp]
        self._dll.nhbot_sizes.argtypes = [vp]
        self._dll.nhbot_lanes.restype = ctypes.c_int
        got = np.zeros(4, dtype=np.int64)
        self._dll.nhbot_sizes(got.ctypes.data)
        self.sizes = tuple(int(v) for v in got)
        if self.sizes != tuple(sizes):
            raise LoopError(f"{self.path.name}: the compiled step has sizes (nx, nc, nu, ny) = {self.sizes}, "
                            f"the layout expects {tuple(sizes)}")
        #: runs per register on this CPU: 4 (AVX2 lanes) or 1 (the scalar fallback)
        self.lanes = int(self._dll.nhbot_lanes())

    def run(self, X0: np.ndarray, C: np.ndarray, U: np.ndarray, EV: np.ndarray, lay: np.ndarray, dt: float,
            k_half: int, threads: int = 2) -> np.ndarray:
        """``OUT`` (n_runs, 8) of the driver's contract for runs ``X0``/``C``, stream ``U``,
        per-run event rows ``EV`` (n_runs, 3) and columns ``lay`` (8,)."""
        nx, nc, nu, _ = self.sizes
        X0 = np.ascontiguousarray(X0, dtype=np.float64)
        C = np.ascontiguousarray(C, dtype=np.float64)
        U = np.ascontiguousarray(U, dtype=np.float64)
        EV = np.ascontiguousarray(EV, dtype=np.int64)
        lay = np.ascontiguousarray(lay, dtype=np.int64)
        n = X0.shape[0] if X0.ndim == 2 else 0
        problems = []
        if X0.ndim != 2 or X0.shape[1] != nx or n < 1:
            problems.append(f"X0 must have shape (runs >= 1, {nx}), got {X0.shape}")
        if C.shape != (n, nc):
            problems.append(f"C must have shape ({n}, {nc}), got {C.shape}")
        if U.ndim != 2 or U.shape[1] != nu or U.shape[0] < 1:
            problems.append(f"U must have shape (rows >= 1, {nu}), got {U.shape}")
        if EV.shape != (n, 3):
            problems.append(f"EV must have shape ({n}, 3), got {EV.shape}")
        if lay.shape != (8,):
            problems.append(f"lay must have 8 entries, got {lay.shape}")
        if problems:
            raise ValueError("; ".join(problems))
        out = np.empty((n, _METRICS_COLUMNS))
        status = self._dll.nhbot_metrics(U.shape[0], n, int(threads), X0.ctypes.data, C.ctypes.data, U.ctypes.data,
                                         EV.ctypes.data, lay.ctypes.data, float(dt), int(k_half), out.ctypes.data)
        if status != 0:
            raise LoopError(f"{self.path.name}: {_STATUS.get(status, f'status {status}')}")
        return out
