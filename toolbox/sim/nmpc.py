"""The NMPC closed loop: the solver at its own control period, the plant at the scenario's dt.

Every control period ``Tc = H dt`` (the ``[nmpc]`` table's ``control_period``, or the
``control_period`` option):

1. *measure*: the plant state at the control instant ``t_i`` (``i = j H``) in the controller
   model's coordinates, plus the stream's noise sample of step ``i`` -- exactly what a
   zero-order-hold controller of the compiled step sees;
2. *solve* the OCP of :mod:`toolbox.design.nmpc` with the reference nodes ``r(t_i + k Tc)``,
   warm-started from the shifted previous solution (the RTI variant also from its shifted
   multipliers);
3. *hold* the first planned torque (clipped to the OCP's bound, which an interior-point solution
   may pass by its tolerance, and to the scenario's torque limit, as every controller's) over the
   next ``H`` plant steps.

The plant is the compiled step's own arithmetic: the SX step function of
:func:`toolbox.sim.integrator.build_step` for a zero-order-hold plan, whose held input
``u_hold`` (and ``vc_hold``) the loop sets and whose ``sample`` flag is 0 on every step, so the
step's own law is never applied.  Friction (39), the payload drop, the friction step, the
reduced or full plant and the divergence rule are therefore identical to every other
controller's; the ``H`` steps of a period run as one CasADi ``mapaccum`` call (in CasADi's
virtual machine: the same expression as the compiled C, possibly differing in the last bits).

The first period of ``nmpc-rti`` has no previous solution to start from: it iterates the SQP
method to convergence (up to ``max_iter``) from the cold guess, every later period does one
step (the usual RTI initialisation; its solve time is the first entry of ``solve_time``).

``vc`` (the result's command) is the speed the plan predicts at the end of the period
(``nu`` of ``x_1``): the NMPC's analogue of a velocity command.

Solver failures are recorded, never hidden: ``result.solver`` holds, per control step,
``solve_time`` (s), ``iterations``, ``success`` (bool), ``status`` (the solver's return
status), ``fallback`` (``'none'``; on a failure ``'previous-plan'``: the previous successful
plan's torque for this period; ``'iterate'``: the failed solver's own first torque, when no
plan exists yet and it is finite; ``'zero'``: no usable torque at all), and ``t`` (the control
instants).  A run in which every solve failed has ``success = False`` and says so.

Limits (:mod:`toolbox.design.nmpc`): every solve stops at ``max_iter`` iterations; a solve past
the wall-time limit is recorded (``time_limit_hit`` per step, ``time_limit_hits`` in the
summary) and, for fatrop (which cannot stop itself), the rest of the run is solved by IPOPT
(``max_wall_time``).  Before the first solve the prediction's RK4 sub-steps are raised to what
its stiffest rate at rest needs (:func:`~toolbox.design.nmpc.stable_substeps`, over the
parameters and friction levels the run will predict with; recorded as ``substeps`` and
``stiffness_per_s`` in the summary); a rate no ``MAX_SUBSTEPS`` make stable runs on IPOPT.
"""
from __future__ import annotations

import dataclasses
import functools
import math
import time
from pathlib import Path
from typing import Any

import casadi as ca
import numpy as np

from toolbox.design.nmpc import (MAX_SUBSTEPS, SOLVE_TIME_LIMIT, NMPCSettings, NMPCSolver, build_ocp,
                                 prediction_stiffness, stable_substeps)
from toolbox.model.controllers import get_controller
from toolbox.sim.integrator import StepPlan, call_buffered, layout
from toolbox.sim.memory import check_memory
from toolbox.sim.result import SimulationResult

__all__ = ["FALLBACKS", "nmpc_settings", "method_of", "plant_plan", "run_nmpc", "solver_for"]

#: what the loop applied when a solve failed (see the module docstring)
FALLBACKS = ("none", "previous-plan", "iterate", "zero")


def nmpc_settings(scenario) -> NMPCSettings:
    """The scenario's ``[nmpc]`` settings (the defaults without the table)."""
    return scenario.nmpc if getattr(scenario, "nmpc", None) is not None else NMPCSettings()


def method_of(controller) -> str:
    """``'rti'`` for ``nmpc-rti``, else ``'nlp'``."""
    return "rti" if controller.name.endswith("-rti") else "nlp"


def plant_plan(plan: StepPlan) -> StepPlan:
    """The zero-order-hold step that simulates the plant of ``plan`` under a held torque (the
    ``kinematic`` family's step: its law is computed but never sampled)."""
    return StepPlan(family="kinematic", output="torque", true_model=False, learns=False,
                    controller_model=plan.controller_model, plant=plan.plant, plant_model=plan.plant_model, hold=True,
                    lyapunov=(), noise=False, robust=None)


@functools.lru_cache(maxsize=16)
def _solver(model: str, settings: NMPCSettings, bound: float, method: str, max_iter: int | None,
            time_limit: float) -> NMPCSolver:
    # memo key: the model reference and the settings (substeps included: see _stable_settings)
    return NMPCSolver(build_ocp(model, settings, bound=bound), method, max_iter=max_iter, time_limit=time_limit)


def solver_for(model: str, settings: NMPCSettings, bound: float, method: str, max_iter: int | None = None
               ) -> NMPCSolver:
    """The built solver (memoised per process: a fatrop build with ``expand`` takes ~0.1 s), with
    the wall-time limit :data:`~toolbox.design.nmpc.SOLVE_TIME_LIMIT` (this module's name: read
    per call)."""
    return _solver(model, settings, float(bound), method, max_iter, float(SOLVE_TIME_LIMIT))


def _stable_settings(settings: NMPCSettings, model, params_sets, levels_sets) -> tuple[NMPCSettings, dict]:
    """``settings`` with the RK4 sub-steps the prediction needs (and IPOPT when no sub-step count
    up to ``MAX_SUBSTEPS`` is stable), and the record of that decision."""
    rate = prediction_stiffness(model, params_sets, levels_sets)
    need = stable_substeps(settings, rate)
    info: dict[str, Any] = {"stiffness_per_s": rate, "substeps": min(need, MAX_SUBSTEPS),
                            "substeps_asked": settings.substeps}
    if need > MAX_SUBSTEPS:
        info["note"] = (f"the prediction's stiffest rate {rate:.3g} 1/s needs more than {MAX_SUBSTEPS} RK4 sub-steps "
                        f"per {settings.control_period:g} s: IPOPT (it stops at its wall-time limit) with "
                        f"{MAX_SUBSTEPS}")
        return settings.replace(substeps=MAX_SUBSTEPS, solver="ipopt"), info
    if need > settings.substeps:
        info["note"] = (f"RK4 sub-steps raised from {settings.substeps} to {need}: the prediction's stiffest rate "
                        f"{rate:.3g} 1/s (the smoothed friction over the inertia at rest)")
    return settings.replace(substeps=need), info


def _segment(step: ca.Function, n: int) -> ca.Function:
    """``seg(x, c, U[nu x n]) -> (x_n, Y[ny x n])``: ``n`` steps of ``step``."""
    xs, cs, us = (ca.SX.sym(name, step.size1_in(i)) for i, name in enumerate(("x", "c", "u")))
    x_next, _, y = step(xs, cs, us)
    name = f"{step.name()}_body" if n > 1 else f"{step.name()}_seg1"
    body = ca.Function(name, [xs, cs, us], [x_next, y], ["x", "c", "u"], ["x_next", "y"])
    if n == 1:
        return body
    acc = body.mapaccum(f"{step.name()}_seg{n}", n)
    x = ca.MX.sym("x", xs.shape[0])
    c = ca.MX.sym("c", cs.shape[0])
    U = ca.MX.sym("U", us.shape[0], n)
    X, Y = acc(x, ca.repmat(c, 1, n), U)
    return ca.Function(f"{step.name()}_seg{n}", [x, c, U], [X[:, -1], Y], ["x", "c", "U"], ["x_next", "Y"])


_SEGMENT_MEMO: dict[tuple[str, str, str], ca.Function] = {}
_SOURCE = Path(__file__).resolve()


def segment_function(pplan: StepPlan, n: int, cache=None, stats: dict | None = None) -> ca.Function:
    """``n`` plant steps of the plan ``pplan`` as one compiled function, through the verified
    content-keyed cache with the step's own compile flags (the same generated C of the step as
    every other controller's run; CasADi's VM without a compiler).  Key: the step key, ``n`` and
    this module's source.  Memoised per process."""
    from toolbox.codegen import keys  # noqa: PLC0415
    from toolbox.codegen.cache import FunctionCache, content_hash  # noqa: PLC0415
    from toolbox.sim.steps import STEP_CFLAGS, _directory, step_key, symbolic_step  # noqa: PLC0415

    directory = _directory(cache)
    key = content_hash(step_key(pplan, cache), f"nmpc-segment/{n}", keys.module_digest(_SOURCE))
    memo = (str(directory), pplan.name, f"{key}/{n}")
    if memo not in _SEGMENT_MEMO:
        fc = FunctionCache(directory, cflags=STEP_CFLAGS)
        _SEGMENT_MEMO[memo] = fc.get(f"{pplan.name}_seg{n}", key,
                                     lambda: _segment(symbolic_step(pplan, get_controller("kinematic"), cache), n),
                                     inputs={"plan": pplan.to_dict(), "steps": n})
        if stats is not None:
            for k, v in fc.stats.items():
                stats[k] = stats.get(k, 0) + v
    return _SEGMENT_MEMO[memo]


def _coords(q: np.ndarray, n_to: int) -> np.ndarray:
    return q[:n_to] if n_to <= q.size else np.concatenate([q, np.zeros(n_to - q.size)])


def run_nmpc(prep, cache=None) -> SimulationResult:
    """One prepared run (:func:`toolbox.sim.simulate._bind` of an ``engine = 'solver'``
    controller) in the NMPC loop of the module docstring."""
    from toolbox.sim import simulate as S  # noqa: PLC0415 - the same layer; simulate imports this lazily
    scn, st, ctrl, opts = prep.scenario, prep.settings, prep.controller, prep.options
    sim = opts.sim
    cinfo, pinfo = opts.cinfo, opts.pinfo
    settings = nmpc_settings(scn)
    H = prep.hold_every
    Tc = H * scn.dt
    if abs(Tc - settings.control_period) > 1e-12 * max(1.0, Tc):
        settings = settings.replace(control_period=Tc)  # the control_period option overrides the table's
    method = method_of(ctrl)
    p_nom = np.array([st.controller_params[n] for n in cinfo.parameters])
    limit = math.inf if st.torque_limit is None else float(st.torque_limit)
    bound = settings.torque_bound if st.torque_limit is None else float(st.torque_limit)
    pplan = plant_plan(prep.plan)
    lay = layout(pplan, cinfo, pinfo)
    n_total = scn.n_steps + 1
    lim_bytes, source = sim.memory_limit_bytes()
    check_memory(n_steps=scn.n_steps, dt=scn.dt, T=scn.T, nu=lay.size("u"), ny=lay.size("y"), runs=1, threads=1,
                 engine="casadi", record_every=sim.record_every, limit=lim_bytes, limit_source=source)

    t0 = time.perf_counter()
    stats: dict = {}
    seg_full = segment_function(pplan, H, cache, stats)
    probe = segment_function(pplan, 1, cache, stats)
    x, c = S._constants(dataclasses.replace(prep, plan=pplan), lay)
    p_before = c[lay.sl("c", "params_before")]
    p_after = c[lay.sl("c", "params_after")]
    fr = c[lay.sl("c", "friction")]

    def predicted(p_true):  # the controller model's parameters the oracle predicts with
        return np.array([p_true[pinfo.parameters.index(name)] if name in pinfo.parameters else p_nom[k]
                         for k, name in enumerate(cinfo.parameters)])

    if ctrl.true_model:
        p_sets, l_sets = [predicted(p_before), predicted(p_after)], [fr[:2], fr[:2] + fr[2]]
    else:
        p_sets, l_sets = [p_nom], [np.zeros(2)]
    settings, stiff = _stable_settings(settings, opts.controller_model, p_sets, l_sets)
    solver = solver_for(opts.controller_model, settings, bound, method)
    first = solver if method == "nlp" else solver_for(opts.controller_model, settings, bound, method,
                                                      settings.max_iter)
    ocp = solver.ocp
    t_build = time.perf_counter() - t0

    t0 = time.perf_counter()
    U = S._stream(scn, 1)
    U[:, S._u("sample")] = 0.0  # the step's own law is never sampled: the torque is the held input
    noisy = scn.noise is not None and (scn.noise.std_pose > 0 or scn.noise.std_velocity > 0)
    t_grid = scn.time_grid()
    n_ctrl = -(-n_total // H)
    t_inputs = time.perf_counter() - t0

    Y = np.full((n_total, lay.size("y")), np.nan)
    solve_time = np.full(n_ctrl, np.nan)
    iterations = np.zeros(n_ctrl, dtype=np.int64)
    success = np.zeros(n_ctrl, dtype=bool)
    time_hit = np.zeros(n_ctrl, dtype=bool)
    switched = ""  # why the run continues with IPOPT (a fatrop solve past the wall-time limit)
    status: list[str] = []
    fallback: list[str] = []
    w_prev: np.ndarray | None = None
    lam_g: np.ndarray | None = None
    lam_x: np.ndarray | None = None
    plan_u = None  # the last successful plan's torques, and how many periods ago it was made
    age = 0
    sl_uh, sl_vh = lay.sl("x", "u_hold"), lay.sl("x", "vc_hold")
    nq_c = cinfo.nq
    t0 = time.perf_counter()
    for j in range(n_ctrl):
        i = j * H
        n = min(H, n_total - i)
        if not np.all(np.isfinite(x)):
            break  # diverged: the rows from here on stay NaN (marked below)
        u_i = U[i]
        _, y0 = call_buffered(probe, [x, c, u_i])
        y0 = y0.ravel()
        q_true, nu_true = y0[lay.sl("y", "q")], y0[lay.sl("y", "nu")]
        q_m = _coords(q_true, nq_c)
        nu_m = nu_true.copy()
        if noisy:
            noise = u_i[S._u("noise")]
            q_m[:3] += noise[:3]
            nu_m += noise[3:5]
        s_pay = u_i[S._u("s_payload")][0]
        if ctrl.true_model:
            params = predicted(p_before + s_pay * (p_after - p_before))
            levels = fr[:2] + u_i[S._u("s_friction")][0] * fr[2]
        else:
            params, levels = p_nom, np.zeros(2)
        refs = np.asarray(scn.reference.sample(t_grid[i] + Tc * np.arange(ocp.N + 1)), dtype=float)
        x_meas = np.concatenate([q_m, nu_m])
        p = ocp.pack_parameters(x_meas, refs, params, levels)
        if w_prev is None:
            out = first.solve(p, ocp.initial_guess(x_meas))
        else:
            w0 = ocp.shift(w_prev)
            w0[ocp.x_index(0)] = x_meas
            if method == "rti" and lam_g is not None and lam_x is not None:
                out = solver.solve(p, w0, ocp.shift_constraints(lam_g), ocp.shift(lam_x))
            else:
                out = solver.solve(p, w0)
        solve_time[j], iterations[j], success[j], time_hit[j] = (out.solve_time, out.iterations, out.success,
                                                                  out.time_limit_hit)
        status.append(out.status)
        if out.time_limit_hit and solver.solver == "fatrop":  # fatrop cannot stop itself: IPOPT from here on
            switched = (f"fatrop took {out.solve_time:.3g} s at t = {t_grid[i]:g} s (wall-time limit "
                        f"{solver.time_limit:g} s): IPOPT for the remaining steps")
            solver = first = solver_for(opts.controller_model, settings.replace(solver="ipopt"), bound, method)
        if out.success:
            w_prev, lam_g, lam_x = out.w, out.lam_g, out.lam_x
            plan_u, age = ocp.inputs(out.w), 0
            tau = plan_u[0]
            vc = ocp.states(out.w)[1, nq_c:]
            fallback.append("none")
        else:
            age += 1
            if plan_u is not None and w_prev is not None:
                tau = plan_u[min(age, ocp.N - 1)]
                vc = ocp.states(w_prev)[min(age + 1, ocp.N), nq_c:]
                w_prev = ocp.shift(w_prev)  # the next warm start continues the last good plan
                if lam_g is not None and lam_x is not None:
                    lam_g, lam_x = ocp.shift_constraints(lam_g), ocp.shift(lam_x)
                fallback.append("previous-plan")
            elif np.all(np.isfinite(out.w)):
                tau = np.clip(ocp.inputs(out.w)[0], -bound, bound)
                vc = ocp.states(out.w)[1, nq_c:]
                fallback.append("iterate")
            else:
                tau, vc = np.zeros(2), nu_m
                fallback.append("zero")
        x = x.copy()
        tau = np.clip(tau, -bound, bound)  # an interior-point solution may pass the bound by its tolerance
        x[sl_uh] = np.fmin(np.fmax(tau, -limit), limit)  # the saturation every controller gets
        x[sl_vh] = vc
        seg = seg_full if n == H else segment_function(pplan, n, cache, stats)
        x_next, Yseg = call_buffered(seg, [x, c, U[i:i + n]])
        Y[i:i + n] = Yseg.reshape(n, -1)
        x = x_next.ravel()
    t_run = time.perf_counter() - t0
    n_done = len(status)

    diverged = S._mark_divergence(lay, Y, False)
    kept = S._kept_rows(n_total, sim.record_every)
    Yk = Y if kept is None else Y[kept]
    t_k = t_grid if kept is None else t_grid[kept]
    ref = U[:, S._u("ref0")] if kept is None else U[kept, S._u("ref0")]
    meta = {"key": "", "n_instructions": None, "engine": "casadi"}
    timing = {"step_function_s": round(t_build, 6), "inputs_s": round(t_inputs, 6), "run_s": round(t_run, 6),
              "solve_s": round(float(np.nansum(solve_time)), 6), "runs_in_call": 1, "steps_per_run": n_total,
              "threads": 1, "engine": "nmpc", "cache": dict(stats)}
    settings_run = dataclasses.replace(st, control_period=Tc, step_function=pplan.name)
    res = S._result(dataclasses.replace(prep, settings=settings_run, plan=pplan), lay, np.ascontiguousarray(Yk),
                    np.ascontiguousarray(ref), meta, timing, diverged, t_k, t_grid)
    ok = success[:n_done]
    n_failed = int(n_done - ok.sum())
    note = "; ".join(n for n in (solver.note, stiff.get("note", ""), switched) if n)
    solver_info: dict[str, Any] = {
        "t": t_grid[np.arange(n_done) * H].copy(), "solve_time": solve_time[:n_done].copy(),
        "iterations": iterations[:n_done].copy(), "success": ok.copy(), "status": status, "fallback": fallback,
        "solver": solver.solver, "method": method, "note": note, "n_solves": n_done, "n_failed": n_failed,
        "time_limit_hit": time_hit[:n_done].copy(),
    }
    times = solve_time[:n_done]
    summary = {"solver": solver.solver, "method": method, "note": note, "n_solves": n_done,
               "n_failed": n_failed, "fallbacks": {f: fallback.count(f) for f in FALLBACKS[1:] if f in fallback},
               "solve_time_median_s": float(np.median(times)) if n_done else None,
               "solve_time_p99_s": float(np.percentile(times, 99)) if n_done else None,
               "solve_time_max_s": float(np.max(times)) if n_done else None,
               "iterations_median": float(np.median(iterations[:n_done])) if n_done else None,
               "torque_bound": bound, "control_period": Tc, "max_iter": solver.max_iter,
               "iterations_max": int(np.max(iterations[:n_done])) if n_done else None,
               "time_limit_s": solver.time_limit, "time_limit_hits": int(time_hit[:n_done].sum()),
               "substeps": settings.substeps, "stiffness_per_s": stiff["stiffness_per_s"]}
    new_settings = dict(res.settings)
    new_settings["nmpc"] = settings.to_table()
    new_settings["nmpc_solver"] = summary
    succ, msg = res.success, res.message
    if n_done and n_failed == n_done:
        succ = False
        msg = (f"every NMPC solve failed ({n_failed} of {n_done}; statuses: "
               f"{', '.join(sorted(set(status)))[:200]}); torques from fallbacks only"
               + ("" if res.success else f"; {res.message}"))
    return dataclasses.replace(res, settings=new_settings, success=succ, message=msg, solver=solver_info)
