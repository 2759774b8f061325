"""A complete sampled controller in C99: state struct, ``init``, ``step``, the reference table, no allocation.

:func:`controller_sources` writes, from a :class:`ControllerSpec` (numbers and CasADi SX functions;
:func:`toolbox.sim.deploy.controller_export` makes one from a registered controller and a scenario):

``<name>_controller.h``  the API::

    <name>_state s;                         /* the weights, the held weight rate, the last command */
    <name>_init(&s);                        /* W = W0, no step yet */
    int rc = <name>_step(&s, t, q, nu, tau_out);   /* 0: tau_out[0..1] is the command */

                         ``q``: the controller model's ``<NAME>_NQ`` coordinates (``x, y, theta``
                         first), ``nu = [v, omega]``, ``t`` in s, increasing, on the scenario's grid
                         ``k dt`` (``<NAME>_DT``); ``tau_out``: the saturated wheel torques (or the
                         velocity command of ``ideal-kinematic``).  Return codes ``<NAME>_OK``,
                         ``<NAME>_ERR_TIME`` (``t`` not after the previous step's), ``<NAME>_ERR_GRID``
                         (``t`` not a grid time within ``1e-9 dt`` or past the table's end),
                         ``<NAME>_ERR_INPUT`` (a non-finite input), ``<NAME>_ERR_DIVERGED`` (a
                         non-finite command or weight); on an error the state is unchanged.
``<name>_controller.c``  the law (CasADi-generated C of the step-wise controller's compiled law:
                         the same expression, so the same arithmetic), the constants (gains,
                         switches, parameters, torque limit, dt, settings), the initial weights and
                         the reference table, and the step: the weight integrator with the hold rule
                         of :class:`toolbox.sim.stepwise.LawController` (``W += dt Wdot_held`` per
                         elapsed grid step, addition by addition), the table row of ``t``, the law.
``<name>_plant.c/.h``    the simulation's plant (one RK4 step of ``dt`` with the command held, and the
                         measured ``q, nu``), CasADi-generated, for the example only
``main.c``               the example: the plant from the scenario's initial state, the controller
                         every control period, prints ``iae_position`` and ``final_position_error``
                         (``%.17g``) as :func:`toolbox.analysis.metrics.compute_metrics` defines them

The reference is a table, not a formula: the samples ``simulate`` uses at every grid time (7
numbers and the payload flag an oracle reads, ``8 (N + 1)`` doubles: ~4 MB of source for the 20 s
line), written with ``repr`` (the shortest literal that reads back to the same double).  The
reference's closed form compiled in C would read the same numbers only to round-off (NumPy's
vectorised ``sin`` is not libm's), and a table is also how a recorded or planned path reaches a
robot.  Hence ``step`` at grid times only (any multiple of ``dt``: the weights are integrated
over the elapsed steps with the held rate).

Build: ``gcc -std=c99 -Wall -Werror -O2 main.c <name>_controller.c <name>_plant.c -lm``.  In an
ISO mode (``-std=c99``) GCC does not contract ``a * b + c`` into an FMA; in a GNU mode or with
another compiler add ``-ffp-contract=off`` (the project's rule: no FMA in generated C).
"""
from __future__ import annotations

import math
import os
import re
import tempfile
from dataclasses import dataclass
from pathlib import Path

import casadi as ca
import numpy as np

from toolbox.codegen.standalone import standalone_sources

__all__ = ["ControllerSpec", "controller_sources", "c_double", "c_array", "GRID_TOLERANCE", "STATUS"]

#: a time within this fraction of dt of a grid time is that grid time (toolbox.sim.stepwise's)
GRID_TOLERANCE = 1e-9
#: the return codes of ``<name>_step``
STATUS = {"OK": 0, "ERR_TIME": 1, "ERR_GRID": 2, "ERR_INPUT": 3, "ERR_DIVERGED": 4}
_IDENT = re.compile(r"[A-Za-z_][A-Za-z0-9_]*\Z")
_CASADI_VERSION = getattr(ca, "__version__", "?")


@dataclass(frozen=True)
class ControllerSpec:
    """What :func:`controller_sources` needs (see :class:`toolbox.sim.deploy.ControllerExport`,
    which has these attributes)."""

    name: str
    law: ca.Function  # (m, c) -> (u, Wdot, vc)
    constants: np.ndarray
    W0: np.ndarray
    table: np.ndarray  # (N + 1, 8)
    dt: float
    control_period: float
    hold_every: int
    nq: int
    plant_step: ca.Function | None = None
    plant_output: ca.Function | None = None
    x0: np.ndarray | None = None
    s_friction: np.ndarray | None = None
    q0: np.ndarray | None = None  # the measured coordinates and speeds at t = 0 (the FMU's input starts)
    nu0: np.ndarray | None = None
    description: str = ""


def c_double(x: float) -> str:
    """A C literal that reads back as the double ``x`` (``repr``, with a ``.0`` for integers)."""
    x = float(x)
    if math.isnan(x):
        return "NAN"
    if math.isinf(x):
        return "INFINITY" if x > 0 else "-INFINITY"
    s = repr(x)
    return s if any(ch in s for ch in ".e") else s + ".0"


def c_array(decl: str, values, per_line: int = 4) -> str:
    """``decl = {v0, v1, ...};`` with :func:`c_double` literals (at least one entry: C has no empty arrays)."""
    vals = [c_double(v) for v in np.asarray(values, dtype=float).ravel()] or ["0.0"]
    rows = [", ".join(vals[i:i + per_line]) for i in range(0, len(vals), per_line)]
    return f"{decl} = {{\n  " + ",\n  ".join(rows) + "\n};\n"


def _casadi_c(functions: list[ca.Function], c_name: str) -> str:
    with tempfile.TemporaryDirectory(prefix=".tmp-controller-") as tmp:
        gen = ca.CodeGenerator(c_name, {"with_header": False, "main": False, "mex": False})
        for f in functions:
            gen.add(f)
        gen.generate(tmp + os.sep)
        return (Path(tmp) / c_name).read_text()


def _check(spec: ControllerSpec) -> None:
    # a spec is assembled by code (toolbox.sim.deploy), not typed by a user: a mismatch is a bug
    problems = []
    if not _IDENT.match(spec.name):
        problems.append(f"name {spec.name!r} is not a C identifier")
    p = spec.W0.size
    n_m = spec.nq + 2 + p + 8
    if spec.law.nnz_in(0) != n_m or spec.law.nnz_in(1) != spec.constants.size:
        problems.append(f"law inputs {spec.law.nnz_in(0)}, {spec.law.nnz_in(1)}: expected {n_m}, {spec.constants.size}")
    if spec.law.nnz_out(1) != p:
        problems.append(f"law Wdot has {spec.law.nnz_out(1)} entries, W0 {p}")
    if spec.table.ndim != 2 or spec.table.shape[1] != 8:
        problems.append(f"table must be (N + 1, 8), got {spec.table.shape}")
    if problems:
        raise ValueError("controller_sources: " + "; ".join(problems))


def _header(spec: ControllerSpec) -> str:
    n, N = spec.name, spec.table.shape[0] - 1
    U = n.upper()
    p = spec.W0.size
    status = "\n".join(f"#define {U}_{k} {v}" for k, v in STATUS.items())
    return f"""/*
 * {n}_controller.h -- a sampled controller in C99, generated by nhbot (CasADi {_CASADI_VERSION}).
 * {spec.description}
 *
 *   {n}_state s;
 *   {n}_init(&s);                                   W = W0, no step yet
 *   rc = {n}_step(&s, t, q, nu, tau_out);           every control period, t = k dt
 *
 * q: the {spec.nq} coordinates of the controller model (x, y, theta first) [m, rad]; nu = [v, omega]
 * [m/s, rad/s]; tau_out: 2 doubles (the saturated wheel torques [N m], or the velocity command of
 * ideal-kinematic).  t must increase and be a grid time k dt, k = 0..{n.upper()}_N_STEPS (the reference
 * is the table of the scenario's samples at those times).  The weights advance over the elapsed
 * grid steps with the weight rate held since the previous step.  No allocation; reentrant (all state
 * in the struct).  Return codes below; on an error the state is unchanged.
 */
#ifndef {U}_CONTROLLER_H_
#define {U}_CONTROLLER_H_

#define {U}_NQ {spec.nq}
#define {U}_N_WEIGHTS {p}
#define {U}_N_STEPS {N}L
#define {U}_DT {c_double(spec.dt)}
#define {U}_CONTROL_PERIOD {c_double(spec.control_period)}
#define {U}_HOLD_EVERY {spec.hold_every}L
#define {U}_N_CONSTANTS {spec.constants.size}
{status}

typedef struct {{
  int started;                 /* 0 until the first step */
  double t;                    /* time of the last step [s] */
  double W[{max(p, 1)}];              /* the weights at t ({p} used) */
  double Wdot[{max(p, 1)}];           /* the weight rate, held until the next step */
  double u[2];                 /* the last command */
  double vc[2];                /* the last velocity command v_c */
}} {n}_state;

void {n}_init({n}_state *s);
int {n}_step({n}_state *s, double t, const double *q, const double *nu, double *tau_out);
/* row k of the reference table: [x_r, y_r, theta_r, v_r, omega_r, vdot_r, omegadot_r, s_payload],
   NULL outside 0..N_STEPS */
const double *{n}_reference(long k);
/* the law's constants c (gains, switches, parameters, torque limit, dt, settings) */
extern const double {n}_constants[{spec.constants.size}];

#endif /* {U}_CONTROLLER_H_ */
"""


def _controller_c(spec: ControllerSpec) -> str:
    n = spec.name
    U = n.upper()
    p, nq = spec.W0.size, spec.nq
    law = spec.law
    lname = law.name()
    sizes = {"arg": law.sz_arg(), "res": law.sz_res(), "iw": law.sz_iw(), "w": law.sz_w()}
    sz = {k: max(int(v), 1) for k, v in sizes.items()}
    casadi = _casadi_c([law], f"{n}_controller.c")
    tol = c_double(GRID_TOLERANCE)
    body = f"""
/* ---------------------------------------------------------------- the controller (nhbot) */
#include <math.h>
#include <string.h>
#include "{n}_controller.h"

{c_array(f"const double {n}_constants[{spec.constants.size}]", spec.constants)}
{c_array(f"static const double {n}_W0[{max(p, 1)}]", spec.W0)}
{c_array(f"static const double {n}_table[{spec.table.size}]", spec.table, per_line=8)}
const double *{n}_reference(long k) {{
  return (k >= 0 && k <= {U}_N_STEPS) ? {n}_table + 8 * k : 0;
}}

void {n}_init({n}_state *s) {{
  memset(s, 0, sizeof *s);
  memcpy(s->W, {n}_W0, sizeof {n}_W0);
}}

/* the grid row of t, or -1 (toolbox.sim.stepwise: round(t / dt), within 1e-9 dt) */
static long {n}_row(double t) {{
  double k = nearbyint(t / {U}_DT);
  if (!(k >= 0.0 && k <= (double){U}_N_STEPS)) return -1;
  if (fabs(t - k * {U}_DT) > {tol} * {U}_DT) return -1;
  return (long)k;
}}

/* W <- W + h Wdot, n times (the simulator's zero-order hold: one addition per plant step) */
static void {n}_advance(double *W, const double *Wdot, double elapsed) {{
  double n = nearbyint(elapsed / {U}_DT), h = {U}_DT, hw;
  long i, j;
  if (!(n >= 1.0 && fabs(elapsed - n * {U}_DT) <= {tol} * {U}_DT)) {{
    n = ceil(elapsed / {U}_DT);
    if (n < 1.0) n = 1.0;
    h = elapsed / n;
  }}
  for (i = 0; i < {U}_N_WEIGHTS; ++i) {{
    hw = h * Wdot[i];
    for (j = 0; j < (long)n; ++j) W[i] += hw;
  }}
}}

int {n}_step({n}_state *s, double t, const double *q, const double *nu, double *tau_out) {{
  double m[{nq + 2 + p + 8}], u[2], Wdot[{max(p, 1)}], vc[2], W[{max(p, 1)}];
  const casadi_real *arg[{sz["arg"]}];
  casadi_real *res[{sz["res"]}];
  casadi_int iw[{sz["iw"]}];
  casadi_real w[{sz["w"]}];
  const double *row;
  long k, i;
  if (!isfinite(t)) return {U}_ERR_INPUT;
  if (s->started && !(t > s->t)) return {U}_ERR_TIME;
  k = {n}_row(t);
  if (k < 0) return {U}_ERR_GRID;
  for (i = 0; i < {U}_NQ; ++i) if (!isfinite(q[i])) return {U}_ERR_INPUT;
  if (!isfinite(nu[0]) || !isfinite(nu[1])) return {U}_ERR_INPUT;
  memcpy(W, s->W, sizeof W);
  if (s->started) {{
    double elapsed = t - s->t;
    if (fabs(elapsed - {U}_DT) <= {tol} * {U}_DT) {{
      for (i = 0; i < {U}_N_WEIGHTS; ++i) W[i] += {U}_DT * s->Wdot[i];
    }} else {{
      {n}_advance(W, s->Wdot, elapsed);
    }}
  }}
  row = {n}_table + 8 * k;
  memcpy(m, q, {nq} * sizeof(double));
  m[{nq}] = nu[0];
  m[{nq + 1}] = nu[1];
  for (i = 0; i < {U}_N_WEIGHTS; ++i) m[{nq + 2} + i] = W[i];
  memcpy(m + {nq + 2 + p}, row, 8 * sizeof(double));
  arg[0] = m;
  arg[1] = {n}_constants;
  res[0] = u;
  res[1] = {"Wdot" if p else "0"};
  res[2] = vc;
  if ({lname}(arg, res, iw, w, 0) != 0) return {U}_ERR_DIVERGED;
  if (!isfinite(u[0]) || !isfinite(u[1])) return {U}_ERR_DIVERGED;
  for (i = 0; i < {U}_N_WEIGHTS; ++i) if (!isfinite(W[i])) return {U}_ERR_DIVERGED;
  memcpy(s->W, W, sizeof W);
  {"memcpy(s->Wdot, Wdot, sizeof Wdot);" if p else "(void)Wdot;"}
  s->u[0] = u[0]; s->u[1] = u[1];
  s->vc[0] = vc[0]; s->vc[1] = vc[1];
  s->t = t;
  s->started = 1;
  tau_out[0] = u[0];
  tau_out[1] = u[1];
  return {U}_OK;
}}
"""
    return casadi + body


def _main_c(spec: ControllerSpec) -> str:
    n = spec.name
    U = n.upper()
    ps, po, x0 = spec.plant_step, spec.plant_output, spec.x0
    assert ps is not None and po is not None and x0 is not None  # controller_sources checked
    nxp = x0.size
    fr = np.asarray(spec.s_friction, dtype=float)
    on = np.flatnonzero(fr != 0)
    k_fr = int(on[0]) if on.size else fr.size
    if not np.all(fr[k_fr:] == 1) or np.any(fr[:k_fr] != 0):
        raise ValueError("controller_sources: the friction flag is not a step 0 -> 1")

    def work(f, tag):
        return (f"  const casadi_real *{tag}_arg[{max(f.sz_arg(), 1)}];\n  casadi_real *{tag}_res[{max(f.sz_res(), 1)}];\n"
                f"  casadi_int {tag}_iw[{max(f.sz_iw(), 1)}];\n  casadi_real {tag}_w[{max(f.sz_w(), 1)}];\n")

    return f"""/*
 * main.c -- {n}: the controller of {n}_controller.c in a loop around the simulation's plant
 * ({n}_plant.c, one RK4 step of dt with the command held), from the scenario's initial state;
 * prints the integral of the position error (trapezoid rule on t_k = k dt) and its final value.
 * Build: gcc -std=c99 -Wall -Werror -O2 main.c {n}_controller.c {n}_plant.c -lm
 */
#include <math.h>
#include <stdio.h>
#include <string.h>
#include "{n}_controller.h"
#include "{n}_plant.h"

#define NXP {nxp}
#define FRICTION_STEP {k_fr}L  /* the friction step's first step (N_STEPS + 1: none) */

{c_array("static const double x0[NXP]", x0)}
static double position_error(const double *row, const double *q) {{
  double dx = row[0] - q[0], dy = row[1] - q[1], e = sqrt(dx * dx + dy * dy);
  return (e >= 1e-150 && e <= 1.7976931348623157e308) ? e : hypot(dx, dy);
}}

int main(void) {{
  {n}_state ctl;
  double xp[NXP], xn[NXP], q[{U}_NQ], nu[2], tau[2] = {{0.0, 0.0}}, s[2], e, e_prev = 0.0, iae = 0.0, t, t_prev = 0.0;
{work(ps, "ps")}{work(po, "po")}  long k;
  int rc;
  {n}_init(&ctl);
  memcpy(xp, x0, sizeof xp);
  for (k = 0; k <= {U}_N_STEPS; ++k) {{
    const double *row = {n}_reference(k);
    t = (double)k * {U}_DT;
    s[0] = row[7];
    s[1] = k >= FRICTION_STEP ? 1.0 : 0.0;
    po_arg[0] = xp; po_arg[1] = {n}_constants; po_arg[2] = s;
    po_res[0] = q; po_res[1] = nu;
    if ({po.name()}(po_arg, po_res, po_iw, po_w, 0) != 0) return 1;
    e = position_error(row, q);
    if (k > 0) iae += 0.5 * (e + e_prev) * (t - t_prev);
    e_prev = e;
    t_prev = t;
    if (k == {U}_N_STEPS) break;
    if (k % {U}_HOLD_EVERY == 0) {{
      rc = {n}_step(&ctl, t, q, nu, tau);
      if (rc != {U}_OK) {{
        fprintf(stderr, "{n}_step failed at t = %.17g: code %d\\n", t, rc);
        return 1;
      }}
    }}
    ps_arg[0] = xp; ps_arg[1] = tau; ps_arg[2] = {n}_constants; ps_arg[3] = s;
    ps_res[0] = xn;
    if ({ps.name()}(ps_arg, ps_res, ps_iw, ps_w, 0) != 0) return 1;
    memcpy(xp, xn, sizeof xp);
  }}
  printf("iae_position %.17g\\n", iae);
  printf("final_position_error %.17g\\n", e);
  printf("final_pose %.17g %.17g %.17g\\n", q[0], q[1], q[2]);
  return 0;
}}
"""


def controller_sources(spec: ControllerSpec, *, with_main: bool = True) -> dict[str, str]:
    """``{file name: text}``: ``<name>_controller.h/.c`` and, with the plant in ``spec`` and
    ``with_main``, ``<name>_plant.h/.c`` and ``main.c`` (module docstring)."""
    _check(spec)
    n = spec.name
    files = {f"{n}_controller.h": _header(spec), f"{n}_controller.c": _controller_c(spec)}
    if with_main and spec.plant_step is not None and spec.plant_output is not None and spec.x0 is not None:
        files.update(standalone_sources([spec.plant_step, spec.plant_output], f"{n}_plant"))
        files["main.c"] = _main_c(spec)
    return files
