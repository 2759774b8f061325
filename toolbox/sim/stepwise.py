"""Step-wise controllers: every registered controller as an object with one ``step``, for any plant.

::

    import toolbox

    ctl = toolbox.make_controller("nn", scenario="circle", model="paper", control_period=0.01)
    ctl.reset()
    for k in range(n):                       # your plant: MuJoCo, hardware, another simulator
        tau = ctl.step(t, q, nu)             # measured pose (+ further coordinates) and [v, omega] in,
        ...                                  # wheel torques [tau_r, tau_l] out (saturated)
    ctl.state.W, ctl.control_period          # the weights (or the NMPC warm start), the period

The split is the one of MuJoCo's ``MjModel``/``MjData`` or Drake's system/context: a
:class:`StepwiseController` holds a *constant part* (the compiled law, the constants vector
``c`` of the simulator's step -- gains, switches, parameters, torque limit, settings --, the
reference sampled on the scenario's grid, the control period) and a *state* (the weights and
the weight rate they are integrated with, the last command, its time; for NMPC the warm start).
:attr:`StepwiseController.state` is a read-only snapshot (:class:`ControllerState`), and
``reset(state)`` restores one.

What one ``step(t, q, nu)`` does (``engine = 'step'`` controllers, i.e. all but NMPC)
---------------------------------------------------------------------------------------
1. *advance the weights* from the previous step's time ``t_prev`` to ``t`` with the weight rate
   held since then: ``n`` sub-steps ``W <- W + h Wdot_held`` with ``h = dt`` (the scenario's
   step) when ``t - t_prev`` is a whole number ``n`` of steps, else ``n = ceil((t - t_prev) /
   dt)`` sub-steps of ``h = (t - t_prev) / n``.  This is the simulator's rule for a zero-order
   hold (:func:`toolbox.sim.integrator.build_step`: every plant step adds ``dt Wdot_hold``),
   addition by addition, so the weights are the simulator's bit for bit;
2. *sample the reference* at ``t``: the row of the scenario's grid when ``t`` is a grid time
   ``k dt`` (within ``1e-9 dt``; the very samples the simulator uses, taken in one vectorised
   call as it does), else ``reference.sample(t)``;
3. *evaluate the law* -- the same SX expression the simulator inlines in its step (the
   controller's :meth:`~toolbox.model.controllers.Controller.law` on the measured ``q``,
   ``nu``, the weights, the reference, the gains, the switches with the robust variant fixed,
   the nominal parameters, or for an oracle the true ones of the scenario at ``t``), with the
   torque saturation ``clip(tau, -torque_limit, torque_limit)`` -- compiled once with the
   simulator's flags into the verified cache (``law_<plan>_<key>.so``) and called through
   CasADi's zero-copy buffers;
4. keep ``Wdot`` (held until the next step), the command and ``v_c``; return the command
   (torques; the velocity ``[v, omega]`` for ``ideal-kinematic``).

Hence ``step`` every ``control_period`` around the simulator's own plant reproduces
``simulate(..., control_period=control_period)`` bit for bit (``tests/test_stepwise.py``: every
registered controller, NMPC included, on line / circle / ellipse, and a user model); around an
independent NumPy plant of the same equations it agrees to round-off (< 1e-12; measured 0 to
2e-15 over 1-2 s, ``examples/own_plant.py``).  ``control_period`` defaults to the scenario's
``dt``.  Continuous control (``simulate`` without ``control_period``) evaluates the law at every
RK4 stage on the plant's intermediate states, which no sampled controller can: a step-wise
controller at period ``dt`` is then the zero-order-hold approximation, first order in ``dt``
(measured on the circle over 1 s: 2.4e-4 m from the continuous run at dt = 1e-3, 1.2e-4 at
5e-4, 5.0e-5 at 2.5e-4).

NMPC (``nmpc``, ``nmpc-rti``, ``nmpc-oracle``)
---------------------------------------------
``step`` is one period of :mod:`toolbox.sim.nmpc`'s loop: the OCP of :mod:`toolbox.design.nmpc`
(the same memoised solver objects, :func:`toolbox.sim.nmpc.solver_for`) with the reference nodes
``r(t + j Tc)``, warm started from the shifted previous solution (RTI: also its multipliers; its
first step iterates to convergence), the failure fallbacks of the loop, the clip to the OCP's
bound and to the torque limit; where the loop adapts the prediction's RK4 sub-steps to its
stiffness before the first solve, or continues with IPOPT after a fatrop solve past its wall-time
limit, so does the controller (the loop's own functions).  The warm start is
:attr:`ControllerState.warm_start`; each step's solve statistics are
:attr:`NMPCController.last_solve` and, since ``reset``, :attr:`NMPCController.solves`.
``control_period`` is the ``[nmpc]`` table's (or the option's): the OCP is discretised with it.

Many robots in one call per step: :func:`toolbox.sim.stepwise_batch.make_controller_batch`.

Cost per call (``make bench``: :mod:`toolbox.studies.stepwise_bench`).  Measured on this project's
2-core machine: 6-12 us per ``step`` of the compiled laws (nn 9 us, kinematic 6 us, fierro-lewis
10-12 us with its 90 weights), up to ~30 us while other jobs load both cores.  The compiled law is
0.15-0.8 us of it (CasADi's buffer call into the generated C); the rest is Python and NumPy on
arrays of 2-90 numbers, each operation ~0.3-1.5 us: the argument checks, copying ``q``, ``nu``
and the reference row into the law's input (memoryview copies), the weight sub-step
``W += dt Wdot``, one finiteness pass over the input, the output check and the returned copy.
A step of the simulator's C engine, plant included, is 0.2-5 us.
"""
from __future__ import annotations

import dataclasses
import math
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import casadi as ca
import numpy as np

from toolbox.codegen import functions as F
from toolbox.core import checks
from toolbox.errors import UsageError
from toolbox.model.controllers import ROBUST_CHOICES, Controller, Signals
from toolbox.sim.integrator import StepPlan, _coords, _param_map, layout

__all__ = ["OPTIONS", "ControllerState", "NMPCWarmStart", "SolveStats", "StepwiseController", "LawController",
           "NMPCController", "make_controller", "law_function"]

#: the :class:`~toolbox.sim.options.SimOptions` fields a step-wise controller takes (the others --
#: engine, record_every, memory_limit, lyapunov, plant -- concern only a simulation)
OPTIONS = ("plant_model", "robust", "epsilon", "gamma", "W0", "control_period", "overrides", "plant_params",
           "controller_params", "torque_limit")
#: the parts of the law's measured input ``m``, in order (``q`` in the controller model's coordinates)
M_PARTS = ("q", "nu", "W", "ref", "s_payload")
#: a time within this fraction of ``dt`` of a grid time ``k dt`` is that grid time
GRID_TOLERANCE = 1e-9
_SOURCE = Path(__file__).resolve()
#: a sum is non-finite when an entry is (or when it overflows: then every entry is checked)
_add_reduce = np.add.reduce


# --------------------------------------------------------------------------- state


def _frozen(a) -> np.ndarray:
    a = np.array(a, dtype=float)
    a.setflags(write=False)
    return a


@dataclass(frozen=True)
class NMPCWarmStart:
    """The NMPC's memory between steps: the last solution ``w`` (None before the first
    success), its multipliers, the last successful plan's torques and how many periods ago
    it was made (``age``)."""

    w: np.ndarray | None
    lam_g: np.ndarray | None
    lam_x: np.ndarray | None
    plan_u: np.ndarray | None
    age: int = 0


@dataclass(frozen=True)
class ControllerState:
    """A snapshot of what a step-wise controller remembers (read-only arrays).

    ``t``           time of the last step (None: no step since ``reset``)
    ``W``           the weights at ``t`` (those the last command used); empty without learning
    ``Wdot``        the weight rate, held from ``t`` to the next step
    ``u``           the last command (wheel torques, or the velocity for ``ideal-kinematic``)
    ``vc``          the last velocity command ``v_c``
    ``warm_start``  NMPC only: :class:`NMPCWarmStart`
    """

    t: float | None
    W: np.ndarray
    Wdot: np.ndarray
    u: np.ndarray
    vc: np.ndarray
    warm_start: NMPCWarmStart | None = None


@dataclass(frozen=True)
class SolveStats:
    """One NMPC step's solve: wall time (s), iterations, success, the solver's status, the
    fallback applied (:data:`toolbox.sim.nmpc.FALLBACKS`) and whether the solve passed the
    solver's wall-time limit (where the solver has one)."""

    t: float
    solve_time: float
    iterations: int
    success: bool
    status: str
    fallback: str
    time_limit_hit: bool = False


# --------------------------------------------------------------------------- the compiled law


def law_plan(plan: StepPlan) -> StepPlan:
    """The plan whose law the step-wise controller compiles: the simulation plan's controller,
    models, plant and robust variant (what shapes the law's expression), without what only
    a simulation step has (Lyapunov outputs, noise, the hold)."""
    return dataclasses.replace(plan, hold=True, lyapunov=(), noise=False)


def build_law(plan: StepPlan, controller: Controller, cache=None) -> ca.Function:
    """``law(m, c) -> (u, Wdot, vc)``: the controller of ``plan`` on a measured state.

    ``m = [q (controller model's nq), nu (2), W (p), ref (7), s_payload]``, ``c``: the constants
    of the simulator's step for ``plan`` (:func:`toolbox.sim.integrator.layout`).  The expression
    is the one :func:`~toolbox.sim.integrator.build_step` evaluates at a control instant
    (``command``): the same law, parameter map, fixed robust variant and saturation, so the same
    arithmetic."""
    cinfo = F.model_info(plan.controller_model, cache)
    pinfo = F.model_info(plan.plant_model, cache)
    lay = layout(plan, cinfo, pinfo)
    p = lay.p
    sizes = (cinfo.nq, 2, p, 7, 1)
    m = ca.SX.sym("m", sum(sizes))
    c = ca.SX.sym("c", lay.size("c"))
    parts, i = {}, 0
    for name, size in zip(M_PARTS, sizes):
        parts[name] = m[i:i + size]
        i += size
    Cc = lambda name: c[lay.sl("c", name)]  # noqa: E731
    gains, switches = Cc("gains"), Cc("switches")
    settings = Cc("settings") if plan.n_settings else None
    if plan.robust is not None:
        rho_sign, rho_tanh = ROBUST_CHOICES[plan.robust]
        switches = ca.vertcat(switches[0], rho_sign, rho_tanh, switches[3], switches[4])
    p_before, p_after = Cc("params_before"), Cc("params_after")
    p_true = p_before + parts["s_payload"] * (p_after - p_before)
    p_true_ctrl = _param_map(pinfo.parameters, p_true, cinfo.parameters, Cc("params_nominal"))
    p_ctrl = p_true_ctrl if plan.true_model else Cc("params_nominal")
    lim = Cc("torque_limit")
    q_m = _coords(parts["q"], cinfo.nq)
    cmd = controller.law(plan.controller_model,
                         Signals(q_m, parts["nu"], parts["W"], parts["ref"], gains, switches, p_ctrl, settings), cache)
    uc = cmd.u
    if plan.output == "torque":
        uc = ca.fmin(ca.fmax(uc, -lim), lim)
    Wdot = cmd.Wdot if plan.learns else ca.SX(0, 1)
    return ca.Function(f"law_{plan.name}", [m, c], ca.cse([uc, Wdot, cmd.vc]), ["m", "c"], ["u", "Wdot", "vc"])


_LAW_MEMO: dict[tuple[str, str], ca.Function] = {}


def law_function(plan: StepPlan, controller: Controller, cache=None) -> ca.Function:
    """The compiled :func:`build_law` of ``law_plan(plan)``, through the verified content-keyed
    cache with the simulator's compile flags (CasADi's VM without a compiler).  Key: the step
    key of the plan and this module's source.  Memoised per process."""
    from toolbox.codegen import keys  # noqa: PLC0415
    from toolbox.codegen.cache import FunctionCache, content_hash  # noqa: PLC0415
    from toolbox.sim.steps import STEP_CFLAGS, _directory, step_key  # noqa: PLC0415

    lplan = law_plan(plan)
    directory = _directory(cache)
    key = content_hash(step_key(lplan, cache), "stepwise-law", keys.module_digest(_SOURCE))
    memo = (str(directory), f"{lplan.name}/{key}")
    if memo not in _LAW_MEMO:
        fx_cache = cache if cache is not None else F.default_cache()
        fc = FunctionCache(directory, cflags=STEP_CFLAGS)
        _LAW_MEMO[memo] = fc.get(f"law_{lplan.name}", key, lambda: build_law(lplan, controller, fx_cache),
                                 inputs={"plan": lplan.to_dict()})
    return _LAW_MEMO[memo]


# --------------------------------------------------------------------------- construction


def make_controller(controller: str, *, scenario, model: Any = "paper", cache=None, **options: Any
                    ) -> "StepwiseController":
    """A step-wise controller (see the module docstring) for ``controller`` (a registry name),
    bound to ``scenario`` (a name, a TOML path or a :class:`~toolbox.model.scenario.Scenario`:
    gains, reference, physical parameters, torque limit, initial weights) on the controller
    model ``model`` (a built-in name or any model reference of :mod:`toolbox.model.loader`).

    ``options`` are the :class:`~toolbox.sim.options.SimOptions` fields that concern a
    controller (:data:`OPTIONS`), with the meaning they have in :func:`~toolbox.sim.simulate.simulate`:
    ``control_period`` (default: the scenario's dt; NMPC: its ``[nmpc]`` table's), ``robust``,
    ``epsilon``, ``gamma``, ``W0``, ``overrides``, ``controller_params``, ``torque_limit``, and for
    the oracles, which see the truth, ``plant_model`` (default ``model``) and ``plant_params``.
    Every problem is named in one :class:`~toolbox.errors.UsageError`."""
    from toolbox.sim import simulate as S  # noqa: PLC0415 - same layer; keeps importing this module cheap

    problems: list[str] = []
    unknown = sorted(set(options) - set(OPTIONS))
    if unknown:
        problems.append(f"make_controller: option(s) {', '.join(unknown)} do not apply to a step-wise controller "
                        f"(valid: {', '.join(OPTIONS)})")
    kwargs = {k: v for k, v in options.items() if k in OPTIONS}
    kwargs.setdefault("plant_model", model)
    prep = None
    try:
        prep = S._prepare(scenario, controller, cache=cache, controller_model=model, **kwargs)
    except UsageError as exc:
        problems.extend(exc.problems)
    if problems or prep is None:
        raise UsageError(list(dict.fromkeys(problems)))
    if prep.controller.engine == "solver":
        return NMPCController(prep, cache)
    return LawController(prep, cache)


class StepwiseController:
    """The common part of the step-wise controllers (use :func:`make_controller`).

    Constant attributes: ``name``, ``controller`` (the registry entry), ``output``
    (``'torque'`` | ``'velocity'``), ``control_period``, ``dt`` (the scenario's step),
    ``scenario`` (with the overrides applied), ``settings`` (the
    :class:`~toolbox.sim.simulate.SimulationSettings` of the run it would be in ``simulate``),
    ``model`` (the controller model's handle), ``nq`` (coordinates ``step`` takes: the
    controller model's, or only the pose ``x, y, theta``), ``n_weights``."""

    def __init__(self, prep, cache=None):
        from toolbox.sim import simulate as S  # noqa: PLC0415

        self._prep = prep
        self._cache = cache
        scn, st = prep.scenario, prep.settings
        self.controller: Controller = prep.controller
        self.name: str = prep.controller.name
        self.output: str = prep.controller.output
        self.scenario = scn
        self.settings = st
        self.model: str = st.controller_model
        self.dt: float = float(scn.dt)
        self.cinfo = prep.options.cinfo
        self.pinfo = prep.options.pinfo
        self.nq: int = self.cinfo.nq
        self.n_weights: int = len(st.W0)
        # the period asked for (a multiple of dt, checked by the simulator's binding), else dt
        self.control_period: float = float(st.control_period) if st.control_period is not None else self.dt
        self._lay = layout(prep.plan, self.cinfo, self.pinfo)
        _, c = S._constants(prep, self._lay)
        c.setflags(write=False)
        self.constants: np.ndarray = c
        # the simulator's stream: the reference on the grid (one vectorised call), the event flags
        U, _ = S._stream_and_reference(scn, 1)
        self._ref = np.ascontiguousarray(U[:, S._u("ref0")])
        self._s_payload = U[:, S._u("s_payload")][:, 0].copy()
        self._s_friction = U[:, S._u("s_friction")][:, 0].copy()
        self._grid = scn.time_grid()
        self._n_grid = self._grid.size
        self._grid_list = self._grid.tolist()  # Python floats: indexing a list is ~10x cheaper
        self._s_payload_list = self._s_payload.tolist()
        self._payload_t = None if scn.payload is None else scn.step_index(scn.payload.time) * self.dt
        fs = scn.friction.step if scn.friction is not None else None
        self._friction_t = None if fs is None else scn.step_index(fs.time) * self.dt

    # -- sampling on the scenario's grid
    def _row(self, t: float) -> int:
        """The grid row of ``t``, or -1 when ``t`` is not a grid time."""
        k = round(t / self.dt)
        if 0 <= k < self._n_grid and abs(t - self._grid_list[k]) <= GRID_TOLERANCE * self.dt:
            return k
        return -1

    def reference(self, t: float) -> np.ndarray:
        """The reference ``[x_r, y_r, theta_r, v_r, omega_r, vdot_r, omegadot_r]`` at ``t`` as
        ``step`` samples it."""
        k = self._row(float(t))
        if k >= 0:
            return self._ref[k].copy()
        return np.asarray(self.scenario.reference.sample(np.array([float(t)])), dtype=float)[0]

    def _flags(self, t: float, k: int) -> tuple[float, float]:
        if k >= 0:
            return float(self._s_payload[k]), float(self._s_friction[k])
        pay = 1.0 if self._payload_t is not None and t >= self._payload_t else 0.0
        fr = 1.0 if self._friction_t is not None and t >= self._friction_t else 0.0
        return pay, fr

    # -- argument checks (one error naming every problem)
    def _check(self, t, q, nu, t_prev) -> tuple[float, np.ndarray, np.ndarray]:
        problems: list[str] = []
        tf = checks.finite_number("t", t, problems) if not isinstance(t, float) or not math.isfinite(t) else t
        if tf is not None and t_prev is not None and not tf > t_prev:
            problems.append(f"t = {tf!r} must be after the previous step's t = {t_prev!r} (reset() to start over)")
        qa = _vector("q", q, (self.nq, 3) if self.nq > 3 else (3,), problems,
                     "the pose x, y, theta" + (f" or all {self.nq} coordinates of the model" if self.nq > 3 else ""))
        nua = _vector("nu", nu, (2,), problems, "[v, omega]")
        if problems or tf is None or qa is None or nua is None:
            raise UsageError([f"{self.name}.step: {p}" for p in problems])
        return tf, qa, nua

    # -- public interface (see the subclasses)
    def reset(self, state: ControllerState | None = None) -> None:  # pragma: no cover - abstract
        raise NotImplementedError

    def step(self, t: float, q, nu) -> np.ndarray:  # pragma: no cover - abstract
        raise NotImplementedError

    @property
    def state(self) -> ControllerState:  # pragma: no cover - abstract
        raise NotImplementedError

    def __repr__(self) -> str:
        return (f"{type(self).__name__}({self.name!r}, scenario={self.scenario.name!r}, model={self.model!r}, "
                f"control_period={self.control_period!r})")


def _vector(name: str, value, sizes: tuple[int, ...], problems: list[str], what: str) -> np.ndarray | None:
    try:
        a = np.asarray(value, dtype=float)
    except (TypeError, ValueError):
        problems.append(f"{name} must be a vector of numbers ({what}), got {checks.show(value)}")
        return None
    if a.ndim != 1 or a.size not in sizes:
        problems.append(f"{name} must have {' or '.join(map(str, sizes))} entries ({what}), got shape {a.shape}")
        return None
    if not np.all(np.isfinite(a)):
        problems.append(f"{name} must be finite, got {a.tolist()}")
        return None
    return a


class LawController(StepwiseController):
    """A step-wise controller of an ``engine = 'step'`` law (module docstring, steps 1-4)."""

    def __init__(self, prep, cache=None):
        super().__init__(prep, cache)
        self.law: ca.Function = law_function(prep.plan, prep.controller, cache)
        nq, p = self.nq, self.n_weights
        self._sl_q = slice(0, nq)
        self._sl_nu = slice(nq, nq + 2)
        self._sl_W = slice(nq + 2, nq + 2 + p)
        self._sl_ref = slice(nq + 2 + p, nq + 9 + p)
        self._sl_qnu = slice(0, nq + 2)
        self._i_pay = nq + 9 + p
        self._m = np.zeros(nq + 10 + p)
        self._mv = memoryview(self._m)  # slice assignment between float64 buffers: ~4x cheaper than numpy's
        self._W = self._m[self._sl_W]  # the weights live in the law's input (a view): no copy per step
        self._ref_mv = memoryview(self._ref.reshape(-1))
        self._c = np.array(self.constants)
        self._u = np.zeros(2)
        self._Wdot = np.zeros(p)
        self._vc = np.zeros(2)
        self._buf, self._trigger = self.law.buffer()
        self._buf.set_arg(0, self._m)
        self._buf.set_arg(1, self._c)
        self._buf.set_res(0, self._u)
        if p:
            self._buf.set_res(1, self._Wdot)
        self._buf.set_res(2, self._vc)
        self._W0 = np.array(self.settings.W0, dtype=float)
        self.reset()

    def reset(self, state: ControllerState | None = None) -> None:
        """Back to the start (weights ``W0``, no step yet), or to a snapshot ``state``."""
        if state is None:
            self._t: float | None = None
            self._W[:] = self._W0
            self._u[:] = 0.0
            self._Wdot[:] = 0.0
            self._vc[:] = 0.0
            return
        problems: list[str] = []
        if not isinstance(state, ControllerState):
            raise UsageError(f"reset: state must be a ControllerState (ctl.state), got {checks.show(state)}")
        for name, size in (("W", self.n_weights), ("Wdot", self.n_weights), ("u", 2), ("vc", 2)):
            if np.shape(getattr(state, name)) != (size,):
                problems.append(f"reset: state.{name} must have {size} entries, "
                                f"got shape {np.shape(getattr(state, name))}")
        if problems:
            raise UsageError(problems)
        self._t = state.t
        self._W[:] = state.W
        self._Wdot[:] = state.Wdot
        self._u[:] = state.u
        self._vc[:] = state.vc

    @property
    def state(self) -> ControllerState:
        return ControllerState(self._t, _frozen(self._W), _frozen(self._Wdot), _frozen(self._u), _frozen(self._vc))

    @property
    def W(self) -> np.ndarray:
        """The weights at the last step's time (a copy)."""
        return self._W.copy()

    def _advance(self, elapsed: float) -> None:
        """The weights from the previous step to now: the simulator's hold rule (module doc)."""
        dt = self.dt
        n = round(elapsed / dt)
        if n >= 1 and abs(elapsed - n * dt) <= GRID_TOLERANCE * dt:
            h = dt
        else:
            n = max(1, math.ceil(elapsed / dt))
            h = elapsed / n
        hw = h * self._Wdot
        if n <= 8:
            W = self._W
            for _ in range(n):
                W += hw
        else:  # the same n additions in order (accumulate is sequential, unlike a sum)
            acc = np.empty((n + 1, self._W.size))
            acc[0] = self._W
            acc[1:] = hw
            self._W[:] = np.add.accumulate(acc, axis=0)[-1]

    def step(self, t: float, q, nu) -> np.ndarray:
        """The command at time ``t`` (s) for the measured coordinates ``q`` (the pose ``x, y,
        theta``, or all of the controller model's coordinates) and speeds ``nu = [v, omega]``:
        wheel torques ``[tau_r, tau_l]`` (N m, saturated), or the velocity ``[v, omega]`` for
        ``ideal-kinematic``.  ``t`` must increase from step to step."""
        m = self._m
        try:  # the fast path: the usual arguments, checked without building anything
            t = float(t)
            fast = (len(q) == self.nq and len(nu) == 2 and math.isfinite(t)
                    and (self._t is None or t > self._t))
            if fast:
                try:
                    mv = self._mv
                    mv[self._sl_q] = q  # a float64 1-D array: a buffer copy
                    mv[self._sl_nu] = nu
                except (TypeError, ValueError, NotImplementedError):  # a list, another dtype, a strided view
                    m[self._sl_q] = q
                    m[self._sl_nu] = nu
        except (TypeError, ValueError):
            fast = False
        if not fast:  # the full check: raises naming every problem, or accepts a pose-only q
            t, qa, nua = self._check(t, q, nu, self._t)
            m[self._sl_q] = 0.0
            m[0:qa.size] = qa
            m[self._sl_nu] = nua
        if self._t is not None and self.n_weights:
            elapsed = t - self._t
            if abs(elapsed - self.dt) <= GRID_TOLERANCE * self.dt:  # one sub-step: W + dt Wdot
                self._W += self.dt * self._Wdot
            else:
                self._advance(elapsed)
        k = self._row(t)
        if k >= 0:
            self._mv[self._sl_ref] = self._ref_mv[7 * k:7 * k + 7]
            m[self._i_pay] = self._s_payload_list[k]
        else:
            m[self._sl_ref] = self.reference(t)
            m[self._i_pay] = self._flags(t, k)[0]
        if not math.isfinite(_add_reduce(m)):  # one pass over every input: q, nu, W, ref
            self._check(t, q, nu, self._t)  # a bad measurement: named
            if not np.all(np.isfinite(self._W)):
                raise UsageError(f"{self.name}.step: the weights are not finite at t = {t!r} ({self._W.tolist()}; "
                                 f"weight rate held since t = {self._t!r}: {self._Wdot.tolist()}): the loop has "
                                 "diverged (reset() to start over)")
            if not np.all(np.isfinite(m)):  # pragma: no cover - a reference is finite by construction
                raise RuntimeError(f"{self.name}.step: the reference at t = {t!r} is not finite")
        self._trigger()
        u = self._u
        if not (math.isfinite(u[0]) and math.isfinite(u[1])):
            raise UsageError(f"{self.name}.step: the command at t = {t!r} is not finite (u = {u.tolist()}; "
                             f"weights {self._W.tolist()}): the loop has diverged (reset() to start over)")
        self._t = t
        return u.copy()


class NMPCController(StepwiseController):
    """A step-wise NMPC controller: one period of :mod:`toolbox.sim.nmpc`'s loop per ``step``."""

    def __init__(self, prep, cache=None):
        from toolbox.sim import nmpc as NM  # noqa: PLC0415

        super().__init__(prep, cache)
        scn, st = prep.scenario, prep.settings
        settings = NM.nmpc_settings(scn)
        H = prep.hold_every
        Tc = H * self.dt
        if abs(Tc - settings.control_period) > 1e-12 * max(1.0, Tc):
            settings = settings.replace(control_period=Tc)
        self.control_period = Tc
        self.method = NM.method_of(prep.controller)
        self._limit = math.inf if st.torque_limit is None else float(st.torque_limit)
        self.bound = settings.torque_bound if st.torque_limit is None else float(st.torque_limit)
        lay, c = self._lay, self.constants
        self._p_nom = np.array([st.controller_params[n] for n in self.cinfo.parameters])
        self._p_before = c[lay.sl("c", "params_before")].copy()
        self._p_after = c[lay.sl("c", "params_after")].copy()
        self._fr = c[lay.sl("c", "friction")].copy()
        # where the loop of toolbox.sim.nmpc adapts the prediction's RK4 sub-steps to its stiffness
        # before the first solve, do the same (the same function, on the same parameter sets)
        stable = getattr(NM, "_stable_settings", None)
        self.prediction: dict = {}
        if stable is not None:
            if self.controller.true_model:
                p_sets = [self._predicted(self._p_before), self._predicted(self._p_after)]
                l_sets = [self._fr[:2], self._fr[:2] + self._fr[2]]
            else:
                p_sets, l_sets = [self._p_nom], [np.zeros(2)]
            settings, self.prediction = stable(settings, self.model, p_sets, l_sets)
        self.nmpc_settings = settings
        self._solver_for = NM.solver_for
        self._solver0 = NM.solver_for(self.model, settings, self.bound, self.method)
        self._first0 = self._solver0 if self.method == "nlp" else NM.solver_for(
            self.model, settings, self.bound, self.method, settings.max_iter)
        self.ocp = self._solver0.ocp
        self.reset()

    def _predicted(self, p_true: np.ndarray) -> np.ndarray:
        """The controller model's parameters an oracle predicts with (nominal where the plant has none)."""
        return np.array([p_true[self.pinfo.parameters.index(name)] if name in self.pinfo.parameters
                         else self._p_nom[j] for j, name in enumerate(self.cinfo.parameters)])

    def reset(self, state: ControllerState | None = None) -> None:
        """Back to the start (no warm start: the first step solves from a cold guess), or to a
        snapshot ``state``."""
        self.solves: list[SolveStats] = []
        self.last_solve: SolveStats | None = None
        self.solver, self._first = self._solver0, self._first0  # a run that switched to IPOPT starts over
        if state is None:
            self._t = None
            self._w = self._lam_g = self._lam_x = self._plan_u = None
            self._age = 0
            self._u, self._vc = np.zeros(2), np.zeros(2)
            return
        if not isinstance(state, ControllerState) or not isinstance(state.warm_start, NMPCWarmStart):
            raise UsageError("reset: state must be an NMPC controller's ControllerState (ctl.state)")
        ws = state.warm_start
        self._t = state.t
        cp = lambda a: None if a is None else np.array(a, dtype=float)  # noqa: E731
        self._w, self._lam_g, self._lam_x, self._plan_u = cp(ws.w), cp(ws.lam_g), cp(ws.lam_x), cp(ws.plan_u)
        self._age = int(ws.age)
        self._u, self._vc = np.array(state.u, dtype=float), np.array(state.vc, dtype=float)

    @property
    def state(self) -> ControllerState:
        fz = lambda a: None if a is None else _frozen(a)  # noqa: E731
        ws = NMPCWarmStart(fz(self._w), fz(self._lam_g), fz(self._lam_x), fz(self._plan_u), self._age)
        empty = _frozen(np.zeros(0))
        return ControllerState(self._t, empty, empty, _frozen(self._u), _frozen(self._vc), ws)

    def step(self, t: float, q, nu) -> np.ndarray:
        """As :meth:`LawController.step`: solve the OCP at ``t`` from the measured state and
        return the first planned torque (see the module docstring); the solve's statistics are
        :attr:`last_solve`."""
        from toolbox.sim.nmpc import _coords as coords  # noqa: PLC0415

        t, q, nu = self._check(t, q, nu, self._t)
        ocp, nq_c = self.ocp, self.nq
        k = self._row(t)
        t_r = float(self._grid[k]) if k >= 0 else t
        q_m = coords(q, nq_c) if q.size == nq_c else np.concatenate([q, np.zeros(nq_c - q.size)])
        if self.controller.true_model:
            s_pay, s_fr = self._flags(t, k)
            params = self._predicted(self._p_before + s_pay * (self._p_after - self._p_before))
            levels = self._fr[:2] + s_fr * self._fr[2]
        else:
            params, levels = self._p_nom, np.zeros(2)
        refs = np.asarray(self.scenario.reference.sample(t_r + self.control_period * np.arange(ocp.N + 1)),
                          dtype=float)
        x_meas = np.concatenate([q_m, nu])
        p = ocp.pack_parameters(x_meas, refs, params, levels)
        if self._w is None:
            out = self._first.solve(p, ocp.initial_guess(x_meas))
        else:
            w0 = ocp.shift(self._w)
            w0[ocp.x_index(0)] = x_meas
            if self.method == "rti" and self._lam_g is not None and self._lam_x is not None:
                out = self.solver.solve(p, w0, ocp.shift_constraints(self._lam_g), ocp.shift(self._lam_x))
            else:
                out = self.solver.solve(p, w0)
        hit = bool(getattr(out, "time_limit_hit", False))
        if hit and self.solver.solver == "fatrop":  # as the loop does: fatrop cannot stop itself, IPOPT from here on
            self.solver = self._first = self._solver_for(self.model, self.nmpc_settings.replace(solver="ipopt"),
                                                         self.bound, self.method)
        if out.success:
            self._w, self._lam_g, self._lam_x = out.w, out.lam_g, out.lam_x
            self._plan_u, self._age = ocp.inputs(out.w), 0
            tau = self._plan_u[0]
            vc = ocp.states(out.w)[1, nq_c:]
            fallback = "none"
        else:
            self._age += 1
            if self._plan_u is not None and self._w is not None:
                tau = self._plan_u[min(self._age, ocp.N - 1)]
                vc = ocp.states(self._w)[min(self._age + 1, ocp.N), nq_c:]
                self._w = ocp.shift(self._w)
                if self._lam_g is not None and self._lam_x is not None:
                    self._lam_g, self._lam_x = ocp.shift_constraints(self._lam_g), ocp.shift(self._lam_x)
                fallback = "previous-plan"
            elif np.all(np.isfinite(out.w)):
                tau = np.clip(ocp.inputs(out.w)[0], -self.bound, self.bound)
                vc = ocp.states(out.w)[1, nq_c:]
                fallback = "iterate"
            else:
                tau, vc = np.zeros(2), nu.copy()
                fallback = "zero"
        tau = np.clip(tau, -self.bound, self.bound)
        self._u = np.fmin(np.fmax(tau, -self._limit), self._limit)
        self._vc = np.array(vc, dtype=float)
        self.last_solve = SolveStats(t, float(out.solve_time), int(out.iterations), bool(out.success), str(out.status),
                                     fallback, hit)
        self.solves.append(self.last_solve)
        self._t = t
        return self._u.copy()

