"""Close a toolbox controller around a plant of your own (here: 25 lines of NumPy; MuJoCo, a robot or
another simulator go in the same place).

    python examples/own_plant.py [CONTROLLER] [SCENARIO]

The plant below is written by hand from the paper's robot at d = 0 (the mass centre on the axle,
as in the scenarios): ``m vdot = (tau_r + tau_l) / r - f_v sgn v``, ``I omegadot = R (tau_r -
tau_l) / r - f_w sgn omega``, the pose moved by ``v`` and ``omega``, RK4 over ``dt`` with the torque
held.  The controller comes from the toolbox's front door and is stepped every control period;
the script then runs the same loop as ``toolbox.simulate(..., control_period=...)`` and prints
how far the two trajectories are apart (round-off: the plants are the same equations in another
order of operations).
"""
from __future__ import annotations

import sys

import numpy as np

import toolbox


def robot_rhs(x, tau, p, friction):
    """``[x, y, theta, v, omega]'`` of the paper's robot at d = 0 (``p``: m, I, R, r)."""
    _, _, th, v, w = x
    m, inertia, R, r = p
    return np.array([v * np.cos(th), v * np.sin(th), w,
                     ((tau[0] + tau[1]) / r - friction[0] * np.sign(v)) / m,
                     (R * (tau[0] - tau[1]) / r - friction[1] * np.sign(w)) / inertia])


def main(controller: str = "nn", scenario: str = "circle", T: float = 2.0, period: float = 0.01) -> float:
    over = {"T": T}
    if scenario == "line":
        over["friction.step.time"] = T / 2  # inside the run (the scenario has it at 8 s)
    if scenario == "ellipse":
        over["payload.time"] = T / 2
    ctl = toolbox.make_controller(controller, scenario=scenario, overrides=over, control_period=period)
    scn = ctl.scenario  # the scenario with the overrides: initial state, parameters, events
    prm, fr, pay = scn.params, scn.friction, scn.payload
    if prm.d != 0:
        raise SystemExit(f"this hand-written plant is the paper's robot at d = 0; {scenario} has d = {prm.d}")
    dt, n, H = scn.dt, scn.n_steps, round(period / scn.dt)
    x = np.array([scn.initial.x, scn.initial.y, scn.initial.theta, scn.initial.v, scn.initial.omega])
    X = [x]
    ctl.reset()
    for k in range(n):
        t = k * dt
        if k % H == 0:
            tau = ctl.step(t, x[:3], x[3:])  # measured pose and speeds in, wheel torques out
        after = pay is not None and k >= scn.step_index(pay.time)
        p = (pay.m if after else prm.m, pay.I if after else prm.I, prm.R, prm.r)
        f = np.zeros(2) if fr is None else np.array([fr.f1, fr.f2]) + (
            fr.step.value if fr.step is not None and k >= scn.step_index(fr.step.time) else 0.0)
        k1 = robot_rhs(x, tau, p, f)
        k2 = robot_rhs(x + dt / 2 * k1, tau, p, f)
        k3 = robot_rhs(x + dt / 2 * k2, tau, p, f)
        k4 = robot_rhs(x + dt * k3, tau, p, f)
        x = x + dt / 6 * (k1 + 2 * k2 + 2 * k3 + k4)
        X.append(x)
    res = toolbox.simulate(scenario=scenario, controller=controller, overrides=over, control_period=period)
    diff = float(np.max(np.abs(np.array(X) - np.column_stack([res.q, res.nu]))))
    err = float(np.hypot(*(np.array(X)[-1, :2] - res.reference[-1, :2])))
    print(f"{controller} on {scenario}, {T:g} s, control period {ctl.control_period:g} s: position error at the end "
          f"{err:.3g} m; own plant vs toolbox.simulate: max |difference| {diff:.2g}")
    return diff


if __name__ == "__main__":
    main(*sys.argv[1:3])
