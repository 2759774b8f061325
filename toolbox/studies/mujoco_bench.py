"""What a closed loop around the MuJoCo contact plant costs (part of ``bench``).

:func:`mujoco_cost` runs ``simulate(..., plant="mujoco")`` (:mod:`toolbox.sim.mujoco_plant`) of the
bench scenario over :data:`HORIZON` s with a compiled law (``nn`` by default, its step-wise
controller at the scenario's ``dt``), ``repeats`` times, and splits the median wall time into

``controller_seconds``   the ``ctl.step`` calls (Python around the compiled law, the law)
``plant_seconds``        the plant's ``step``: MuJoCo's ``mj_step`` (``contact.substeps`` per ``dt``) and the
                         Python around it (the torque hold, the friction of eq. (39) as an applied force)
``other_seconds``        the rest: the measurement and the signals (slip speeds, normal forces) every ``dt``,
                         the events, the result

beside the anchor ``mujoco_step_seconds``: MuJoCo's own ``mj_step`` on the same model in a bare loop
(no Python but the loop), so ``mujoco_steps * mujoco_step_seconds`` is what the run could cost at
best, and ``engine_seconds``: the project's own engine (``simulate`` with the same controller and
control period, the no-slip plant in C) on the same run.
"""
from __future__ import annotations

import statistics
import time

__all__ = ["mujoco_cost", "HORIZON"]

#: the run's length (s): the issue's 20 s
HORIZON = 20.0


def mujoco_cost(scenario, *, controller: str = "nn", repeats: int = 3, horizon: float = HORIZON) -> dict:
    """The document of the module docstring (times in seconds, medians over ``repeats``)."""
    import mujoco

    from toolbox.model.scenario import load_scenario
    from toolbox.sim.mujoco_plant import MujocoPlant, _values
    from toolbox.sim.simulate import simulate

    over = {"T": horizon}
    runs = []
    res = None
    for _ in range(max(1, repeats)):
        t0 = time.perf_counter()
        res = simulate(scenario=scenario, controller=controller, plant="mujoco", overrides=over)
        runs.append((time.perf_counter() - t0, res.settings["contact"]))
    wall = statistics.median(r[0] for r in runs)
    mid = sorted(runs, key=lambda r: r[0])[len(runs) // 2][1]
    steps = int(mid["mujoco_steps"])
    # MuJoCo's own rate on the same model: a bare mj_step loop from the run's initial state
    scn = load_scenario(scenario) if isinstance(scenario, str) else scenario
    scn = scn.with_overrides(over)
    plant = MujocoPlant("paper", _values("paper", scn), scn.contact, dt=scn.dt)
    plant.reset((scn.initial.x, scn.initial.y, scn.initial.theta), (scn.initial.v, scn.initial.omega))
    plant.d.ctrl[:] = 0.1
    m, d = plant.m, plant.d
    n_bare = min(steps, 20000)
    bare = []
    for _ in range(max(1, repeats)):
        t0 = time.perf_counter()
        for _ in range(n_bare):
            mujoco.mj_step(m, d)
        bare.append((time.perf_counter() - t0) / n_bare)
    eng = []
    for _ in range(max(1, repeats)):
        t0 = time.perf_counter()
        simulate(scenario=scenario, controller=controller, overrides=over, control_period=scn.dt)
        eng.append(time.perf_counter() - t0)
    mj_step = statistics.median(bare)
    ctl_s, plant_s = float(mid["controller_time"]), float(mid["plant_time"])
    return {
        "scenario": scn.name, "controller": controller, "horizon": horizon, "dt": scn.dt,
        "mujoco_timestep": mid["mujoco_timestep"], "mujoco_steps": steps, "mujoco_version": mujoco.__version__,
        "success": bool(res.success), "message": res.message,
        "wall_seconds": wall, "controller_seconds": ctl_s, "plant_seconds": plant_s,
        "other_seconds": max(0.0, float(mid["wall_time"]) - ctl_s - plant_s),
        "setup_seconds": max(0.0, wall - float(mid["wall_time"])),
        "mujoco_step_seconds": mj_step, "mujoco_bare_seconds": mj_step * steps,
        "controller_step_seconds": ctl_s / max(1, round(horizon / scn.dt)),
        "engine_seconds": statistics.median(eng),
        "realtime_factor": horizon / wall,
    }
