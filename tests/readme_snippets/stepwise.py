import numpy as np
import toolbox

ctl = toolbox.make_controller("nn", scenario="circle", overrides={"T": 5.0}, control_period=0.01)
p, x0 = ctl.scenario.params, ctl.scenario.initial
q, nu = np.array([x0.x, x0.y, x0.theta]), np.array([x0.v, x0.omega])
ctl.reset()
for k in range(500):                                # your plant here: MuJoCo, a robot, another simulator
    tau = ctl.step(k * 0.01, q, nu)                 # measured pose, [v, omega] in; wheel torques out
    for _ in range(10):                             # 1 ms Euler steps of the paper's robot (d = 0)
        q = q + 1e-3 * np.array([nu[0] * np.cos(q[2]), nu[0] * np.sin(q[2]), nu[1]])
        nu = nu + 1e-3 * np.array([(tau[0] + tau[1]) / (p.r * p.m), p.R * (tau[0] - tau[1]) / (p.r * p.I)])
print("position error", np.hypot(*(q[:2] - ctl.reference(5.0)[:2])), "weights", ctl.state.W)
