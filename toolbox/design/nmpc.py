"""Nonlinear model predictive tracking control: the optimal control problem as data, and
its CasADi solvers (no simulation here: the closed loop is :mod:`toolbox.sim.nmpc`).

Prediction model
    The controller model's reduced dynamics ``qdot = S(q) nu``, ``nudot = Mbar^-1 (Bbar tau -
    Cbar nu - taud)`` (the generated ``<model>_plant`` function), state ``x = [q, nu]``
    (``nq + 2``), input the wheel torques ``tau`` (2), held constant over a control period
    ``Tc`` (zero-order hold) and integrated with ``M`` RK4 sub-steps (``substeps``).  The
    physical parameters and the friction levels are NLP *parameters*: ``nmpc`` / ``nmpc-rti``
    pass the nominal parameters and zero friction (like ``computed-torque``), ``nmpc-oracle``
    the true current ones (payload after the drop) and the true friction levels.  Coulomb
    friction ``f sgn(nu)`` enters the prediction smoothed as ``f tanh(nu / FRICTION_EPS)``
    (``sgn`` has no useful derivative for a Newton-type solver).

OCP (multiple shooting; decision variables ``w = [x_0, u_0, x_1, u_1, ..., u_{N-1}, x_N]``,
stage-wise for fatrop)::

    min  sum_{k<N} l(x_k, u_k, r_k) + l_N(x_N, r_N)
    s.t. x_0 = x_meas,   x_{k+1} = F(x_k, u_k),   -b <= u_k <= b

    l   = q_pos |p - p_r|^2 + q_head |(cos th - cos th_r, sin th - sin th_r)|^2
          + (nu - nu_r)' diag(q_speed) (nu - nu_r) + r_tau |u|^2
    l_N = terminal_weight (the same state terms)

Cost choice: the position error in the world frame and the heading error as the cos/sin
difference (``= 2 (1 - cos e3)``).  Rotating the position error into the robot frame
(Kanayama's ``e1, e2``) changes nothing for equal along-/cross-track weights (the norm is
rotation invariant) but couples every position term to ``theta``; the cos/sin form is smooth
and 2 pi periodic (``theta`` is continuous, not wrapped, in the simulator: a plain
``(theta - theta_r)^2`` would punish a full turn), with a unique minimum at ``e3 = 0``.  Every
term is a squared residual, so the Gauss-Newton Hessian ``2 J_r' J_r`` is available (the RTI
variant uses it).

NLP parameters ``p = [x_meas (nx), r_0..r_N (5 each: x_r, y_r, theta_r, v_r, omega_r),
params (the model's), levels (2)]`` -- one built solver serves every run and step.

Solvers (:class:`NMPCSolver`)
    ``'nlp'``  the full NLP each period: ``fatrop`` (interior point on the stage structure,
               ``structure_detection = 'auto'``; the constraints are ordered stage by stage and
               flagged as equalities) with IPOPT as the fallback when fatrop is not available or
               does not build; warm start from the shifted previous solution.
    ``'rti'``  the real-time iteration: one SQP step per period (``sqpmethod``, ``max_iter = 1``,
               QP solver ``qrqp``, Gauss-Newton Hessian through ``hess_lag``, full step: no line
               search), warm-started from the shifted previous primal *and* dual solution.

Limits of one solve: ``max_iter`` iterations (CPU-independent: it decides the result) and a
wall time of :data:`SOLVE_TIME_LIMIT` (a safety net, recorded when hit: IPOPT stops itself,
fatrop has no such option, so the closed loop continues with IPOPT after a fatrop solve that
passed it).  The prediction's RK4 takes as many sub-steps as its stiffest rate needs
(:func:`prediction_stiffness`, :func:`stable_substeps`): the smoothed friction's slope over a
light robot's inertia can put one 0.05 s RK4 step far outside its stability region, and fatrop
then never returns (issue 19: a user robot with ``h |lambda| = 30``).
"""
from __future__ import annotations

import math
import time
from dataclasses import dataclass, field
from typing import Any

import casadi as ca
import numpy as np

from toolbox.codegen import functions as F
from toolbox.errors import UsageError
from toolbox.model.nmpc_settings import NMPC_SOLVERS, NMPCSettings

__all__ = ["NMPCSettings", "NMPC_SOLVERS", "FRICTION_EPS", "N_REF_NODE", "OCP", "build_ocp", "NMPCSolver",
           "SolveOutput", "METHODS", "NOT_EXPORTABLE", "export_functions", "RK4_STEP_LIMIT", "MAX_SUBSTEPS",
           "SOLVE_TIME_LIMIT", "prediction_stiffness", "stable_substeps"]

#: smoothing speed of the friction sign in the prediction model (oracle), m/s and rad/s.
# choice: 1e-2: the sign is reached within 3 % at 2 cm/s, far below the reference speeds
FRICTION_EPS = 1e-2
#: reference entries per node: x_r, y_r, theta_r, v_r, omega_r (the first five reference columns)
N_REF_NODE = 5
#: solution methods of :class:`NMPCSolver`
METHODS = ("nlp", "rti")
#: the largest ``h |lambda|`` one RK4 sub-step of the prediction may take (``lambda``: the
#: prediction model's stiffest eigenvalue at rest, :func:`prediction_stiffness`)
# choice: 2.0: RK4 is stable on the negative real axis up to h |lambda| = 2.785; 2.0 keeps the
# stiff mode damped (|R(-2)| = 1/3).  Past 2.785 the one-period map amplifies that mode (by
# 3e4 per period for a light user robot on the line: h |lambda| = 30), the NLP's Jacobians grow
# like that to the power of the stage, and fatrop's search direction never returns (issue 19).
RK4_STEP_LIMIT = 2.0
#: the most RK4 sub-steps :func:`stable_substeps` asks for (the ``[nmpc]`` table's own limit)
MAX_SUBSTEPS = 100
#: the wall-time limit of one solve (s): a safety net, recorded when hit; the iteration limit
#: (``max_iter``) decides the result.  IPOPT stops itself (``max_wall_time``); fatrop has no such
#: option: a fatrop solve past the limit is recorded, and the closed loop continues with IPOPT.
# choice: 5 s, 50x the slowest warm-started solve of the paper's study (~0.1 s) and 5x a cold
# 15-sub-step solve on a light user robot (~1 s): it binds only on a solver that is lost
SOLVE_TIME_LIMIT = 5.0


@dataclass(frozen=True)
class OCP:
    """The optimal control problem of one controller model (see the module docstring).

    ``nlp``: ``{'x': w, 'p': p, 'f': J, 'g': g}`` (SX); ``residual``: the cost's residual
    vector (``J = |residual|^2``); ``lbx, ubx, lbg, ubg``: bounds (``g`` is all equalities);
    ``dynamics``: ``F(x, u, params, levels) -> x_next`` over one control period."""

    model: str
    settings: NMPCSettings
    bound: float
    nq: int
    nx: int
    nu: int
    n_params: int
    dynamics: ca.Function
    nlp: dict = field(repr=False)
    residual: ca.SX = field(repr=False)
    lbx: np.ndarray = field(repr=False)
    ubx: np.ndarray = field(repr=False)
    lbg: np.ndarray = field(repr=False)
    ubg: np.ndarray = field(repr=False)

    @property
    def N(self) -> int:
        return self.settings.N

    @property
    def n_w(self) -> int:
        return (self.N + 1) * self.nx + self.N * self.nu

    def x_index(self, k: int) -> slice:
        a = k * (self.nx + self.nu)
        return slice(a, a + self.nx)

    def u_index(self, k: int) -> slice:
        a = k * (self.nx + self.nu) + self.nx
        return slice(a, a + self.nu)

    def states(self, w: np.ndarray) -> np.ndarray:
        """``(N+1, nx)`` predicted states of ``w``."""
        return np.stack([np.asarray(w)[self.x_index(k)] for k in range(self.N + 1)])

    def inputs(self, w: np.ndarray) -> np.ndarray:
        """``(N, nu)`` planned torques of ``w``."""
        return np.stack([np.asarray(w)[self.u_index(k)] for k in range(self.N)])

    def pack_parameters(self, x_meas, refs, params, levels) -> np.ndarray:
        """``p`` from the measured state, the ``(N+1, 5)`` reference nodes, the model's
        parameters and the friction levels."""
        refs = np.asarray(refs, dtype=float)[:, :N_REF_NODE]
        if refs.shape != (self.N + 1, N_REF_NODE):  # pragma: no cover - internal contract
            raise ValueError(f"refs must have shape ({self.N + 1}, {N_REF_NODE}), got {refs.shape}")
        return np.concatenate([np.asarray(x_meas, float).ravel(), refs.ravel(), np.asarray(params, float).ravel(),
                               np.asarray(levels, float).ravel()])

    def initial_guess(self, x_meas) -> np.ndarray:
        """A cold start: every predicted state at the measurement, zero torques."""
        w = np.zeros(self.n_w)
        for k in range(self.N + 1):
            w[self.x_index(k)] = x_meas
        return w

    def shift(self, w: np.ndarray) -> np.ndarray:
        """The warm start for the next period: every stage moved one period on, the last state
        and torque repeated."""
        X, U = self.states(w), self.inputs(w)
        X = np.vstack([X[1:], X[-1:]])
        U = np.vstack([U[1:], U[-1:]])
        out = np.empty(self.n_w)
        for k in range(self.N):
            out[self.x_index(k)] = X[k]
            out[self.u_index(k)] = U[k]
        out[self.x_index(self.N)] = X[self.N]
        return out

    def shift_constraints(self, lam_g: np.ndarray) -> np.ndarray:
        """The constraint multipliers shifted as :meth:`shift` shifts the stages (blocks of
        ``nx``: the initial-state block, then one gap block per stage)."""
        lam = np.asarray(lam_g, float).reshape(self.N + 1, self.nx)
        return np.vstack([lam[1:], lam[-1:]]).ravel()


def _discrete_dynamics(model, settings: NMPCSettings, cache) -> ca.Function:
    info = F.model_info(model, cache)
    nq = info.nq
    plant = F.symbolic(model, "plant", cache)
    x = ca.SX.sym("x", nq + 2)
    u = ca.SX.sym("u", 2)
    prm = ca.SX.sym("params", info.n_params)
    lev = ca.SX.sym("levels", 2)

    def rhs(xs):
        nu = xs[nq:]
        out = plant(q=xs[:nq], nu=nu, tau=u, params=prm, taud=lev * ca.tanh(nu / FRICTION_EPS))
        return ca.vertcat(out["qdot"], out["nudot"])

    h = settings.control_period / settings.substeps
    xk = x
    for _ in range(settings.substeps):
        k1 = rhs(xk)
        k2 = rhs(xk + h / 2 * k1)
        k3 = rhs(xk + h / 2 * k2)
        k4 = rhs(xk + h * k3)
        xk = xk + h / 6 * (k1 + 2 * k2 + 2 * k3 + k4)
    return ca.Function(f"{F._ident(model)}_nmpc_dynamics", [x, u, prm, lev], [xk],
                       ["x", "u", "params", "levels"], ["x_next"])


def prediction_stiffness(model, params_sets, levels_sets, cache=None) -> float:
    """The prediction model's stiffest rate (1/s): the largest ``|lambda|`` of the Jacobian of
    ``xdot = (S(q) nu, nudot)`` with respect to ``x`` at rest (``nu = 0``: where the smoothed
    friction ``f tanh(nu / FRICTION_EPS)`` is steepest, slope ``f / FRICTION_EPS``), over every
    ``params`` of ``params_sets`` and friction ``levels`` of ``levels_sets`` and the headings
    0, pi/2, pi, 3 pi/2 (the other coordinates at 0)."""
    info = F.model_info(model, cache)
    plant = F.symbolic(model, "plant", cache)
    x = ca.SX.sym("x", info.nq + 2)
    prm, lev = ca.SX.sym("params", info.n_params), ca.SX.sym("levels", 2)
    nu = x[info.nq:]
    out = plant(q=x[:info.nq], nu=nu, tau=ca.DM.zeros(2), params=prm, taud=lev * ca.tanh(nu / FRICTION_EPS))
    jac = ca.Function("nmpc_stiffness", [x, prm, lev], [ca.jacobian(ca.vertcat(out["qdot"], out["nudot"]), x)])
    worst = 0.0
    for params in params_sets:
        for levels in levels_sets:
            for theta in (0.0, 0.5 * math.pi, math.pi, 1.5 * math.pi):
                x0 = np.zeros(info.nq + 2)
                x0[2] = theta
                A = np.asarray(jac(x0, np.asarray(params, float), np.asarray(levels, float)))
                lam = np.abs(np.linalg.eigvals(A)) if np.all(np.isfinite(A)) else np.array([math.inf])
                worst = max(worst, float(np.max(lam)))
    return worst


def stable_substeps(settings: NMPCSettings, stiffness: float) -> int:
    """The RK4 sub-steps per control period that keep ``h |lambda| <= RK4_STEP_LIMIT`` for the
    rate ``stiffness`` (never fewer than ``settings.substeps``; ``MAX_SUBSTEPS + 1``: not
    reachable, or not finite)."""
    if not math.isfinite(stiffness):
        return MAX_SUBSTEPS + 1
    need = math.ceil(settings.control_period * stiffness / RK4_STEP_LIMIT - 1e-9)
    return max(settings.substeps, min(need, MAX_SUBSTEPS + 1))


def _state_residual(s: NMPCSettings, x: ca.SX, r: ca.SX, nq: int, scale: float = 1.0) -> ca.SX:
    """The residuals whose squares are the state terms of the cost (``scale`` multiplies the
    weights: the terminal cost)."""
    wp, wh = math.sqrt(scale * s.q_position), math.sqrt(scale * s.q_heading)
    ws = [math.sqrt(scale * q) for q in s.q_speed]
    th, th_r = x[2], r[2]
    return ca.vertcat(wp * (x[0] - r[0]), wp * (x[1] - r[1]), wh * (ca.cos(th) - ca.cos(th_r)),
                      wh * (ca.sin(th) - ca.sin(th_r)), ws[0] * (x[nq] - r[3]), ws[1] * (x[nq + 1] - r[4]))


def build_ocp(model, settings: NMPCSettings, *, bound: float | None = None, cache=None) -> OCP:
    """The OCP on controller model ``model`` (``bound``: the torque bound, default
    ``settings.torque_bound``)."""
    if not isinstance(settings, NMPCSettings):
        raise UsageError(f"settings must be NMPCSettings, got {type(settings).__name__}")
    b = float(settings.torque_bound if bound is None else bound)
    if not (math.isfinite(b) and b > 0):
        raise UsageError(f"the NMPC torque bound must be a finite number > 0, got {bound!r}")
    info = F.model_info(model, cache)
    nq, nx, nu, N = info.nq, info.nq + 2, 2, settings.N
    dyn = _discrete_dynamics(model, settings, cache)
    n_p = nx + (N + 1) * N_REF_NODE + info.n_params + 2
    p = ca.SX.sym("p", n_p)
    x_meas = p[:nx]
    refs = [p[nx + k * N_REF_NODE: nx + (k + 1) * N_REF_NODE] for k in range(N + 1)]
    prm = p[nx + (N + 1) * N_REF_NODE: n_p - 2]
    lev = p[n_p - 2:]
    X = [ca.SX.sym(f"x{k}", nx) for k in range(N + 1)]
    U = [ca.SX.sym(f"u{k}", nu) for k in range(N)]
    w, g, res = [], [X[0] - x_meas], []
    rt = math.sqrt(settings.r_torque)
    for k in range(N):
        w += [X[k], U[k]]
        res += [_state_residual(settings, X[k], refs[k], nq), rt * U[k]]
        g.append(X[k + 1] - dyn(X[k], U[k], prm, lev))  # gap of stage k (stage order for fatrop)
    w.append(X[N])
    res.append(_state_residual(settings, X[N], refs[N], nq, settings.terminal_weight))
    wv, gv, rv = ca.vertcat(*w), ca.vertcat(*g), ca.vertcat(*res)
    nlp = {"x": wv, "p": p, "f": ca.sumsqr(rv), "g": gv}
    n_w = wv.shape[0]
    lbx, ubx = np.full(n_w, -np.inf), np.full(n_w, np.inf)
    for k in range(N):
        a = k * (nx + nu) + nx
        lbx[a:a + nu], ubx[a:a + nu] = -b, b
    zeros = np.zeros(gv.shape[0])
    return OCP(model=model, settings=settings, bound=b, nq=nq, nx=nx, nu=nu, n_params=info.n_params, dynamics=dyn,
               nlp=nlp, residual=rv, lbx=lbx, ubx=ubx, lbg=zeros, ubg=zeros.copy())


@dataclass(frozen=True)
class SolveOutput:
    """One solve: the primal ``w``, the multipliers, the status string, the iterations, the
    wall time (s), and whether the solver reports success (for the RTI: the QP step was taken
    and is finite)."""

    w: np.ndarray
    lam_g: np.ndarray
    lam_x: np.ndarray
    f: float
    status: str
    iterations: int
    solve_time: float
    success: bool
    #: the solve took longer than the solver's wall-time limit (IPOPT stopped itself; fatrop cannot)
    time_limit_hit: bool = False


class NMPCSolver:
    """A built solver of ``ocp`` (``method`` ``'nlp'`` or ``'rti'``; ``solver`` the NLP
    solver of ``'nlp'``: ``'fatrop'`` with IPOPT as the fallback, or ``'ipopt'``).
    ``self.solver`` names the solver actually used, ``self.note`` why a fallback happened."""

    def __init__(self, ocp: OCP, method: str = "nlp", solver: str | None = None, *, max_iter: int | None = None,
                 time_limit: float = SOLVE_TIME_LIMIT):
        problems = []
        if method not in METHODS:
            problems.append(f"method must be one of {', '.join(METHODS)}, got {method!r}")
        solver = ocp.settings.solver if solver is None else solver
        if method == "nlp" and solver not in NMPC_SOLVERS:
            problems.append(f"solver must be one of {', '.join(NMPC_SOLVERS)}, got {solver!r}")
        if problems:
            raise UsageError(problems)
        self.ocp, self.method = ocp, method
        # the RTI does one SQP step per period (max_iter given: more, e.g. to iterate it to convergence)
        default = 1 if method == "rti" else ocp.settings.max_iter
        self.max_iter = int(default if max_iter is None else max_iter)
        self.time_limit = float(time_limit)
        self.note = ""
        if method == "rti":
            self.solver = "sqpmethod+qrqp"
            self.function = self._rti()
        else:
            self.solver, self.function = self._nlp(solver)

    # -- construction
    def _nlp(self, solver: str):
        s, n_g = self.ocp.settings, self.ocp.nlp["g"].shape[0]
        base: dict[str, Any] = {"expand": True, "print_time": False, "error_on_fail": False}
        if solver == "fatrop":
            if not ca.has_nlpsol("fatrop"):
                self.note = "fatrop is not available in this CasADi build: IPOPT is used"
            else:
                opts: dict[str, Any] = {**base, "structure_detection": "auto", "equality": [True] * n_g, "debug": False,
                        "fatrop": {"print_level": 0, "max_iter": self.max_iter, "tol": s.tol}}
                try:
                    return "fatrop", ca.nlpsol("nmpc_fatrop", "fatrop", self.ocp.nlp, opts)
                except RuntimeError as exc:  # the structure is not one fatrop handles
                    self.note = f"fatrop did not build ({str(exc).splitlines()[-1][:200]}): IPOPT is used"
        opts = {**base, "ipopt": {"print_level": 0, "sb": "yes", "max_iter": self.max_iter, "tol": s.tol,
                                  "warm_start_init_point": "yes", "mu_init": 1e-3,
                                  "max_wall_time": self.time_limit}}
        return "ipopt", ca.nlpsol("nmpc_ipopt", "ipopt", self.ocp.nlp, opts)

    def _rti(self) -> ca.Function:
        nlp = self.ocp.nlp
        w, p = nlp["x"], nlp["p"]
        J = ca.jacobian(self.ocp.residual, w)
        lam_f = ca.SX.sym("lam_f")
        lam_g = ca.SX.sym("lam_g", nlp["g"].shape[0])
        H = ca.triu(lam_f * 2 * ca.mtimes(J.T, J))  # Gauss-Newton: the constraints' curvature left out
        hess = ca.Function("nmpc_gn_hess", [w, p, lam_f, lam_g], [H], ["x", "p", "lam_f", "lam_g"], ["hess"])
        opts: dict[str, Any] = {"expand": True, "print_time": False, "error_on_fail": False, "qpsol": "qrqp",
                "qpsol_options": {"print_iter": False, "print_header": False, "print_info": False,
                                  "error_on_fail": False},
                "hess_lag": hess, "max_iter": self.max_iter,
                "max_iter_ls": 0, "print_header": False, "print_iteration": False, "print_status": False,
                "tol_pr": self.ocp.settings.tol, "tol_du": self.ocp.settings.tol}
        return ca.nlpsol("nmpc_rti", "sqpmethod", nlp, opts)

    # -- solving
    def solve(self, p: np.ndarray, w0: np.ndarray, lam_g0: np.ndarray | None = None,
              lam_x0: np.ndarray | None = None) -> SolveOutput:
        ocp = self.ocp
        args = dict(x0=w0, p=p, lbx=ocp.lbx, ubx=ocp.ubx, lbg=ocp.lbg, ubg=ocp.ubg)
        if lam_g0 is not None:
            args["lam_g0"] = lam_g0
        if lam_x0 is not None:
            args["lam_x0"] = lam_x0
        t0 = time.perf_counter()
        try:
            sol = self.function(**args)
            error = None
        except RuntimeError as exc:  # a solver that raises despite error_on_fail = False
            sol, error = None, str(exc).splitlines()[-1][:200]
        dt = time.perf_counter() - t0
        if sol is None:
            nan = np.full(ocp.n_w, np.nan)
            return SolveOutput(nan, np.full(ocp.lbg.size, np.nan), nan.copy(), math.nan, f"error: {error}", 0, dt,
                               False, dt > self.time_limit)
        st = self.function.stats()
        w = np.asarray(sol["x"]).ravel()
        status = st.get("return_status", "unknown")
        if not isinstance(status, str):  # fatrop: an integer code, and CasADi's unified status
            status = f"{self.solver} status {status} ({st.get('unified_return_status', '?')})"
        iters = int(st.get("iter_count", 0) or 0)
        finite = bool(np.all(np.isfinite(w)))
        if self.method == "rti":
            # one SQP step is the design: reaching the cap of 1 is a success when the QP was solved and the
            # step is finite (a tiny step: converged); with more iterations allowed the cap is a failure
            good = {"Solve_Succeeded", "Search_Direction_Becomes_Too_Small"}
            if self.max_iter == 1:
                good.add("Maximum_Iterations_Exceeded")
            ok = finite and status in good
        else:
            ok = finite and bool(st.get("success", False))
        hit = dt > self.time_limit or status == "Maximum_WallTime_Exceeded"
        return SolveOutput(w, np.asarray(sol["lam_g"]).ravel(), np.asarray(sol["lam_x"]).ravel(),
                           float(sol["f"]), status, iters, dt, ok, hit)


# --------------------------------------------------------------------------- C export

#: why the full-NLP variants' solvers are not exported
NOT_EXPORTABLE = ("fatrop and IPOPT are compiled libraries behind CasADi's plugin interface: CasADi generates C for "
                  "the functions they evaluate, not for the solvers themselves")


def export_functions(controller_name: str, model, settings: NMPCSettings | None = None, cache=None
                     ) -> tuple[list[ca.Function], str]:
    """The CasADi functions to export as standalone C for an NMPC controller, and the README text.

    ``nmpc-rti``: the whole real-time-iteration solver (``sqpmethod`` + ``qrqp`` with its
    Gauss-Newton Hessian) as one function, plus the prediction model.  ``nmpc``, ``nmpc-oracle``:
    the solver cannot be exported (:data:`NOT_EXPORTABLE`); exported are the prediction model and
    the NLP functions an NLP solver calls (cost, its gradient, constraints, their Jacobian, the
    Hessian of the Lagrangian), to be linked with a fatrop or IPOPT build."""
    settings = NMPCSettings() if settings is None else settings
    ocp = build_ocp(model, settings, cache=cache)
    stem = f"{F._ident(model)}_{controller_name.replace('-', '_')}"
    dyn = ocp.dynamics
    dyn = ca.Function(f"{stem}_dynamics", [dyn.sx_in(i) for i in range(dyn.n_in())], dyn.call(
        [dyn.sx_in(i) for i in range(dyn.n_in())]), dyn.name_in(), dyn.name_out())
    w, p, f, g = ocp.nlp["x"], ocp.nlp["p"], ocp.nlp["f"], ocp.nlp["g"]
    layout = [
        f"Settings: {settings.to_table()} (the defaults of the scenario's [nmpc] table); torque bound +-{ocp.bound:g} "
        "N m (the lbx/ubx of the torques).",
        f"w (decision variables, {ocp.n_w}): [x_0, u_0, x_1, u_1, ..., u_{ocp.N - 1}, x_{ocp.N}], x = [q ({ocp.nq}), "
        f"v, omega], u = [tau_r, tau_l]",
        f"p (parameters, {p.shape[0]}): [x_meas ({ocp.nx}), r_0..r_{ocp.N} (x_r, y_r, theta_r, v_r, omega_r each), "
        f"params ({', '.join(F.model_info(model, cache).parameters)}), friction levels (2)]",
        f"g ({g.shape[0]}, all = 0): [x_0 - x_meas, then x_(k+1) - F(x_k, u_k) for k = 0..{ocp.N - 1}]",
        f"{dyn.name()}(x, u, params, levels) -> x_next: RK4 ({settings.substeps} sub-step(s)) over "
        f"Tc = {settings.control_period:g} s with the torque held",
    ]
    if controller_name.endswith("-rti"):
        fn = NMPCSolver(ocp, "rti").function  # the nlpsol Function itself: CasADi generates sqpmethod + qrqp
        text = [f"{stem}: the real-time iteration of controller {controller_name!r} on model {model!r} as standalone "
                "C: one SQP step (sqpmethod, QP solver qrqp, Gauss-Newton Hessian, full step) per call.",
                f"  {fn.name()}(x0, p, lbx, ubx, lbg, ubg, lam_x0, lam_g0) -> (x, f, g, lam_x, lam_g, lam_p), the "
                "nlpsol calling convention; warm start: x0, lam_x0, lam_g0 = the previous solution shifted by one "
                "stage, x_0 block = the measurement.", *layout]
        return [fn, dyn], "\n".join(text) + "\n"
    lam_f, lam_g = ca.SX.sym("lam_f"), ca.SX.sym("lam_g", g.shape[0])
    fns = [dyn,
           ca.Function(f"{stem}_nlp_f", [w, p], [f], ["w", "p"], ["f"]),
           ca.Function(f"{stem}_nlp_grad_f", [w, p], [ca.gradient(f, w)], ["w", "p"], ["grad_f"]),
           ca.Function(f"{stem}_nlp_g", [w, p], [g], ["w", "p"], ["g"]),
           ca.Function(f"{stem}_nlp_jac_g", [w, p], [ca.jacobian(g, w)], ["w", "p"], ["jac_g"]),
           ca.Function(f"{stem}_nlp_hess_l", [w, p, lam_f, lam_g],
                       [ca.triu(ca.hessian(lam_f * f + ca.dot(lam_g, g), w)[0])], ["w", "p", "lam_f", "lam_g"],
                       ["hess_l_upper"])]
    text = [f"{stem}: the NLP of controller {controller_name!r} on model {model!r}.",
            f"NOT exported: the solver ({settings.solver}, IPOPT as the fallback): {NOT_EXPORTABLE}.  Exported: the "
            "prediction model and the NLP functions such a solver calls; solve min f(w, p) s.t. g(w, p) = 0, "
            "lbx <= w <= ubx with them (or export nmpc-rti for a self-contained solver).", *layout]
    return fns, "\n".join(text) + "\n"
