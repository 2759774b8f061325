"""What one call of a step-wise controller costs from Python (part of ``bench``).

:func:`stepwise_cost` replays a run through ``ctl.step`` (:func:`toolbox.make_controller`,
:mod:`toolbox.sim.stepwise`): first ``simulate(control_period=dt)`` of the bench scenario, then
the controller is called at every step time with that run's measured pose and speeds (the loop
a user writes around a plant, minus the plant), :data:`REPLAY_STEPS` steps per sample,
``3 repeats`` samples.  Per controller, medians:

``step_seconds``          one ``ctl.step(t, q, nu)`` call (the argument checks, the weight
                          sub-step, the reference row, the compiled law, the output checks and copy)
``law_seconds``           the compiled law alone (``ctl._trigger()``: CasADi's buffer call into the
                          generated C, the same arithmetic as the simulator's law)
``python_seconds``        the difference: the Python around the law
``engine_step_seconds``   one step of the simulator's C engine on the same run (its engine call over
                          its steps), for scale: the whole closed loop, plant included, in C

For ``nmpc-rti`` the call is dominated by the solver: ``solve_seconds`` is its own median solve
time per step and ``python_seconds`` the rest (building the OCP's parameters, the warm start, the
fallback logic).  :data:`TARGET_SECONDS` is the issue's bound for the compiled laws.
"""
from __future__ import annotations

import statistics
import time
from typing import Any

__all__ = ["stepwise_cost", "TARGET_SECONDS", "CONTROLLERS"]

#: the issue's bound: <= 20 us per ``ctl.step`` call from Python for the compiled laws
TARGET_SECONDS = 20e-6
#: the controllers timed (the compiled laws, and the RTI NMPC for the solver-based ones)
CONTROLLERS = ("nn", "computed-torque", "kinematic", "fierro-lewis", "nmpc-rti")
#: steps of the NMPC replay (one solve each)
NMPC_STEPS = 40
#: steps of one timed replay of a compiled law (the run's first ones), and replays per repeat: many short
#: samples, whose median a busy shared machine disturbs less than a few long ones
REPLAY_STEPS = 2000
SAMPLES_PER_REPEAT = 3


def _replay(ctl, t, q, nu, n: int) -> float:
    ctl.reset()
    step = ctl.step
    t0 = time.perf_counter()
    for k in range(n):
        step(t[k], q[k], nu[k])
    return (time.perf_counter() - t0) / n


def _law_only(ctl, n: int) -> float:
    trigger = ctl._trigger
    t0 = time.perf_counter()
    for _ in range(n):
        trigger()
    return (time.perf_counter() - t0) / n


def stepwise_cost(scenario, *, repeats: int = 5, controllers: tuple[str, ...] = CONTROLLERS,
                  steps: int | None = None, model: str = "paper", plant_model: str | None = None) -> dict:
    """``{"scenario", "controllers": {name: entry}, "target", "measured", "met"}`` (module doc) on the
    controller model ``model`` (the plant of the replayed run: ``plant_model``, default ``model``);
    ``measured``: the slowest compiled law's ``step_seconds``."""
    import numpy as np

    from toolbox.model.controllers import get_controller
    from toolbox.sim.simulate import simulate
    from toolbox.sim.stepwise import make_controller

    plant_model = model if plant_model is None else plant_model
    out: dict[str, Any] = {}
    for name in controllers:
        solver = get_controller(name).engine == "solver"
        asked = {} if solver else {"control_period": scenario.dt}
        ctl: Any = make_controller(name, scenario=scenario, model=model, plant_model=plant_model, **asked)
        period = ctl.control_period
        res = simulate(scenario=scenario, controller=name, control_period=period, lyapunov=False,
                               controller_model=model, plant_model=plant_model)
        H = round(period / scenario.dt)
        rows = np.arange(0, res.t.size, H)
        n = min(rows.size, NMPC_STEPS if solver else (steps or REPLAY_STEPS))
        rows = rows[:n]
        t = res.t[rows].tolist()
        q, nu = np.ascontiguousarray(res.q[rows]), np.ascontiguousarray(res.nu[rows])
        _replay(ctl, t, q, nu, min(n, 200))  # warm-up
        samples = [_replay(ctl, t, q, nu, n) for _ in range(SAMPLES_PER_REPEAT * repeats)]
        step_s = statistics.median(samples)
        timing = res.settings["timing"]
        engine = timing["run_s"] / timing["steps_per_run"] if not solver else None
        entry: dict[str, Any] = {"steps": n, "control_period": period, "step_seconds": step_s,
                                 "step_min_seconds": min(samples)}
        if solver:
            solve = statistics.median(s.solve_time for s in ctl.solves)
            entry.update(solve_seconds=solve, python_seconds=step_s - solve)
        else:
            law = statistics.median(_law_only(ctl, n) for _ in range(repeats))
            entry.update(law_seconds=law, python_seconds=step_s - law, engine_step_seconds=engine,
                         step_over_engine_step=step_s / engine if engine else None, n_weights=ctl.n_weights)
        out[name] = entry
    laws = [e["step_seconds"] for name, e in out.items() if "law_seconds" in e]
    worst = max(laws) if laws else float("nan")
    return {"scenario": scenario.name, "controllers": out, "target": TARGET_SECONDS, "measured": worst,
            "met": bool(laws) and worst <= TARGET_SECONDS}
