"""The hand-vectorised C peer of the campaign engine: the paper model's ``nn`` loop written by hand.

What a performance engineer would write instead of the generated step: the closed loop of the
paper's reduced model under the ``nn`` controller with the ``tanh`` robust term (the bench's
configuration), typed in C over 4-lane AVX2 vectors (GCC vector extensions, glibc libmvec for
sin, cos and tanh), the run constants (``1 / r``, ``R / r``, ``1 / m``, ``1 / (I - m d^2)``,
``1 / epsilon``, ...) computed once per run by hand, sin and cos of the heading shared by the
controller and the plant, the same RK4 with the law evaluated at the four stages on the stage's
reference row, the same friction (``levels * sign(nu)``, the friction step and the payload drop
as per-run rows), the torque limit, the divergence rule (a new state beyond 1e6 or NaN ends the
run) and the IAE (trapezoid, compensated sum) and final error.  It reads the engine's inputs
(the rows of ``C`` in the step's layout: gains, switches, nominal/before/after parameters,
friction, limit, dt; ``U`` the stream) and is compiled at bench time with the lane engine's flags
(``-O2 -ffp-contract=off``, ``#pragma GCC target("avx2")``).

The formulas are the derivation's law for the paper model (``paper_nn``: the kinematic command
``v_c = k1 e1 + v_r cos e3``, ``w_c = w_r + k2 v_r e2 + k3 v_r sin e3``, its derivative along the
loop, ``tau_bar = Y W + K4 e_c + k_d tanh(e_c / epsilon) + kappa c_kin``, ``Wdot = sigma_W Gamma
Y^T e_c``, ``tau = Bbar^-1 tau_bar``) and plant (``M nudot = B tau - tau_d``), regrouped by hand:
the operation order differs from the generated step's, so the results agree to rounding grown
through the loop, not bit for bit (the bench states the measured difference).
"""
from __future__ import annotations

import ctypes
import subprocess
from pathlib import Path

import numpy as np

__all__ = ["PEER_SOURCE", "HandPeer"]

PEER_SOURCE = r"""
#include <math.h>
typedef double v4d __attribute__((vector_size(32)));
typedef long long v4l __attribute__((vector_size(32)));
#pragma GCC push_options
#pragma GCC target("avx2")
extern v4d _ZGVdN4v_sin(v4d); extern v4d _ZGVdN4v_cos(v4d); extern v4d _ZGVdN4v_tanh(v4d);
#define S(a) ((v4d){(a), (a), (a), (a)})
static inline v4d sel(v4l m, v4d a, v4d b) { return (v4d)((m & (v4l)a) | (~m & (v4l)b)); }
static inline v4d sgn(v4d a) { return sel(a < 0, S(-1.0), sel(a > 0, S(1.0), a)); }
static inline v4d vmin(v4d a, v4d b) { return sel(a < b, a, b); }
static inline v4d vmax(v4d a, v4d b) { return sel(a > b, a, b); }

typedef struct {  /* per run (lane) constants */
  v4d k1, k2, k3, k41, k42, kd1, kd2, g1, g2, g3, sw, kap, ieps, dn, Rn, rn, rn_half_over_R, two_k1_over_k2;
  v4d m[2], iI[2], d[2], r_inv[2], R_over_r[2];  /* the plant's, before/after the payload drop */
  v4d f0, f1, f2, lim;
} run_t;

/* the law: torques and weight rates at state (x, y, th, v, w, W) on reference row ref */
static inline void law(const run_t *p, v4d x, v4d y, v4d cth, v4d sth, v4d th, v4d v, v4d w, const v4d *W,
                       const double *ref, v4d *tau, v4d *Wd) {
  const v4d ex = S(ref[0]) - x, ey = S(ref[1]) - y, e3 = S(ref[2]) - th;
  const v4d vr = S(ref[3]), wr = S(ref[4]), vrd = S(ref[5]), wrd = S(ref[6]);
  const v4d e1 = ex * cth + ey * sth, e2 = ey * cth - ex * sth;
  const v4d c3 = _ZGVdN4v_cos(e3), s3 = _ZGVdN4v_sin(e3);
  const v4d vc = p->k1 * e1 + vr * c3, wc = wr + p->k2 * vr * e2 + p->k3 * vr * s3;
  const v4d ec1 = vc - v, ec2 = wc - w;
  /* along the loop: e1' = w e2 - v + vr c3, e2' = -w e1 + vr s3 (d = 0: see -d w), e3' = wr - w */
  const v4d a1 = vrd * c3 + vr * s3 * (w - wr) + p->k1 * (w * e2 - v + vr * c3);
  const v4d a2 = wrd + p->k2 * (vrd * e2 + vr * (vr * s3 - w * e1 - p->dn * w))
                 + p->k3 * (vrd * s3 + vr * c3 * (wr - w));
  const v4d F1 = W[0] * a1 + p->k41 * ec1 + p->kd1 * _ZGVdN4v_tanh(ec1 * p->ieps) + p->kap * (S(2.0) * p->k1 * e1);
  const v4d F2 = (W[1] - W[2]) * a2 + p->k42 * ec2 + p->kd2 * _ZGVdN4v_tanh(ec2 * p->ieps)
                 + p->kap * (S(2.0) * p->dn * p->k1 * e2 + p->two_k1_over_k2 * s3);
  /* Bbar^-1: tau_r = r (F1 / 2 + F2 / (2 R)), tau_l = r (F1 / 2 - F2 / (2 R)) */
  const v4d half = S(0.5) * p->rn * F1, turn = p->rn_half_over_R * F2;
  tau[0] = vmin(vmax(half + turn, -p->lim), p->lim);
  tau[1] = vmin(vmax(half - turn, -p->lim), p->lim);
  const v4d ya = p->sw * a2 * ec2;
  Wd[0] = p->g1 * (p->sw * a1 * ec1); Wd[1] = p->g2 * ya; Wd[2] = -(p->g3 * ya);
}

/* the plant: (x, y, th, v, w)' */
static inline void plant(const run_t *p, int after, v4d cth, v4d sth, v4d v, v4d w, const v4d *tau, v4d fric,
                         v4d *dx) {
  const v4d d = p->d[after];
  const v4d td0 = (p->f0 + fric) * sgn(v), td1 = (p->f1 + fric) * sgn(w);
  dx[0] = v * cth - d * w * sth; dx[1] = v * sth + d * w * cth; dx[2] = w;
  dx[3] = ((tau[0] + tau[1]) * p->r_inv[after] - td0) * p->m[after];
  dx[4] = ((tau[0] - tau[1]) * p->R_over_r[after] - td1) * p->iI[after];
}

static inline v4d kahan(v4d s, v4d *c, v4d v) { v4d y = v - *c, t = s + y; *c = (t - s) - y; return t; }

/* n_rows = N + 1; C rows in the step's layout (35 columns), EV = (k_payload, k_friction, -) per run;
   OUT[r] = (final error, IAE, divergence row or -1) */
int nh_peer(long n_rows, long n_runs, const double *X0, const double *C, const double *U, long nu, const long *EV,
            double dt, double *OUT) {
  const long N = n_rows - 1;
  for (long r0 = 0; r0 < n_runs; r0 += 4) {
    run_t p;
    v4d X[8], kp, kf;
    for (int l = 0; l < 4; ++l) {
      const long r = r0 + l < n_runs ? r0 + l : n_runs - 1;
      const double *c = C + 35 * r;
      p.k1[l] = c[0]; p.k2[l] = c[1]; p.k3[l] = c[2]; p.k41[l] = c[3]; p.k42[l] = c[4]; p.kd1[l] = c[5];
      p.kd2[l] = c[6]; p.g1[l] = c[7]; p.g2[l] = c[8]; p.g3[l] = c[9]; p.sw[l] = c[10]; p.kap[l] = c[13];
      p.ieps[l] = 1.0 / c[14]; p.dn[l] = c[17]; p.Rn[l] = c[18]; p.rn[l] = c[19];
      p.rn_half_over_R[l] = 0.5 * c[19] / c[18]; p.two_k1_over_k2[l] = 2.0 * c[0] / c[1];
      for (int a = 0; a < 2; ++a) {
        const double *q = c + 20 + 5 * a;  /* m, I, d, R, r */
        p.m[a][l] = 1.0 / q[0]; p.iI[a][l] = 1.0 / (q[1] - q[0] * q[2] * q[2]); p.d[a][l] = q[2];
        p.r_inv[a][l] = 1.0 / q[4]; p.R_over_r[a][l] = q[3] / q[4];
      }
      p.f0[l] = c[30]; p.f1[l] = c[31]; p.f2[l] = c[32]; p.lim[l] = c[33];
      for (int i = 0; i < 8; ++i) X[i][l] = X0[8 * r + i];
      kp[l] = (double)EV[3 * r]; kf[l] = (double)EV[3 * r + 1];
    }
    v4d iae = S(0.0), iae_c = S(0.0), e_prev = S(0.0), e = S(0.0), divk = S(-1.0);
    v4l dead = {0, 0, 0, 0};
    for (long k = 0; k < n_rows; ++k) {
      const double *u = U + k * nu;
      const double kd = (double)k;
      const v4d dx0 = S(u[0]) - X[0], dy0 = S(u[1]) - X[1];
      e = dx0 * dx0 + dy0 * dy0;
      for (int l = 0; l < 4; ++l) e[l] = sqrt(e[l]);
      if (k > 0) iae = kahan(iae, &iae_c, S(0.5) * (e + e_prev) * S(kd * dt - (kd - 1) * dt));
      e_prev = e;
      if (k == N) break;
      /* the payload drop: one plant parameter set or the other, per lane */
      const v4l pay = S(kd) >= kp;
      const v4d fric = sel(S(kd) >= kf, p.f2, S(0.0));
      const double h = dt;
      v4d W0[3] = {X[5], X[6], X[7]}, Ws[3], xs[5], K[4][5], Wk[4][3], T[4][2];
      for (int i = 0; i < 5; ++i) xs[i] = X[i];
      for (int i = 0; i < 3; ++i) Ws[i] = W0[i];
      for (int s = 0; s < 4; ++s) {
        const double *ref = u + (s == 0 ? 0 : s == 3 ? 14 : 7);
        const v4d cth = _ZGVdN4v_cos(xs[2]), sth = _ZGVdN4v_sin(xs[2]);
        law(&p, xs[0], xs[1], cth, sth, xs[2], xs[3], xs[4], Ws, ref, T[s], Wk[s]);
        v4d k0[5], k1[5];
        plant(&p, 0, cth, sth, xs[3], xs[4], T[s], fric, k0);
        plant(&p, 1, cth, sth, xs[3], xs[4], T[s], fric, k1);
        for (int i = 0; i < 5; ++i) K[s][i] = sel(pay, k1[i], k0[i]);
        if (s < 3) {
          const v4d hs = S(s == 2 ? h : h / 2);
          for (int i = 0; i < 5; ++i) xs[i] = X[i] + hs * K[s][i];
          for (int i = 0; i < 3; ++i) Ws[i] = W0[i] + hs * Wk[s][i];
        }
      }
      v4l bad = {0, 0, 0, 0};
      for (int i = 0; i < 8; ++i) {
        const v4d kk = i < 5 ? K[0][i] + S(2.0) * K[1][i] + S(2.0) * K[2][i] + K[3][i]
                             : Wk[0][i - 5] + S(2.0) * Wk[1][i - 5] + S(2.0) * Wk[2][i - 5] + Wk[3][i - 5];
        X[i] = X[i] + S(h / 6) * kk;
        const v4d a = sel(X[i] < 0, -X[i], X[i]);
        bad |= ~(a <= S(1e6));
      }
      divk = sel(bad & ~dead, S(kd + 1), divk);
      dead |= bad;
      if (dead[0] && dead[1] && dead[2] && dead[3]) break;
    }
    for (int l = 0; l < 4 && r0 + l < n_runs; ++l) {
      double *o = OUT + 3 * (r0 + l);
      o[0] = e[l]; o[1] = iae[l]; o[2] = divk[l];
    }
  }
  return 0;
}
#pragma GCC pop_options
"""


class HandPeer:
    """:data:`PEER_SOURCE` compiled into ``directory`` with the lane engine's flags."""

    def __init__(self, directory: Path):
        from toolbox.sim.lanes import LANE_CFLAGS

        src = Path(directory) / "hand_peer.c"
        so = Path(directory) / "hand_peer.so"
        src.write_text(PEER_SOURCE)
        proc = subprocess.run(["gcc", *LANE_CFLAGS, "-fno-math-errno", str(src), "-o", str(so), "-lmvec", "-lm"],
                              capture_output=True, text=True)
        if proc.returncode != 0:
            raise RuntimeError(f"hand peer: gcc failed:\n{proc.stderr[-2000:]}")
        self._dll = ctypes.CDLL(str(so))
        vp = ctypes.c_void_p
        self._dll.nh_peer.restype = ctypes.c_int
        self._dll.nh_peer.argtypes = [ctypes.c_long, ctypes.c_long, vp, vp, vp, ctypes.c_long, vp, ctypes.c_double,
                                      vp]

    def run(self, X0: np.ndarray, C: np.ndarray, U: np.ndarray, EV: np.ndarray, dt: float) -> np.ndarray:
        """``(n_runs, 3)``: final error, IAE, divergence row (-1: none) per run (the engine's inputs)."""
        X0, C, U = (np.ascontiguousarray(a, dtype=np.float64) for a in (X0, C, U))
        EV = np.ascontiguousarray(EV, dtype=np.int64)
        if X0.shape[1] != 8 or C.shape[1] != 35 or U.shape[1] < 21:
            raise ValueError(f"hand peer: the paper model's nn layout is (8, 35, >= 21), got "
                             f"{X0.shape[1]}, {C.shape[1]}, {U.shape[1]}")
        out = np.empty((X0.shape[0], 3))
        self._dll.nh_peer(U.shape[0], X0.shape[0], X0.ctypes.data, C.ctypes.data, U.ctypes.data, U.shape[1],
                          EV.ctypes.data, float(dt), out.ctypes.data)
        return out
