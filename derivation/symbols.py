"""The symbols of the project, with the paper's names.

Every module of :mod:`derivation` (and the transcription of the paper in
:mod:`derivation.printed`) takes its symbols from here, so that a printed
formula and a derived one are built from the *same* SymPy objects and can be
compared by subtraction.

Naming: a time derivative of a coordinate ``x`` is the plain symbol ``xdot``
(the derivation differentiates along trajectories with the chain rule, see
:func:`derivation.calculus.time_derivative`), a reference quantity carries the
suffix ``_r``.  ``LATEX_NAMES`` gives the typeset form used in the documents.
"""
from __future__ import annotations

import sympy as sp

# --- physical parameters (paper names) --------------------------------------
m = sp.Symbol("m", positive=True)  # robot mass
I = sp.Symbol("I", positive=True)  # yaw moment of inertia (about which point: see models)
d = sp.Symbol("d", real=True)  # offset of the reference point from the wheel axle
R = sp.Symbol("R", positive=True)  # half track (axle half-length)
r = sp.Symbol("r", positive=True)  # wheel radius
PHYSICAL = (m, I, d, R, r)

# --- generalized coordinates and their rates ----------------------------------
t = sp.Symbol("t", real=True)
x, y, theta = sp.symbols("x y theta", real=True)
xdot, ydot, thetadot = sp.symbols("xdot ydot thetadot", real=True)
xddot, yddot, thetaddot = sp.symbols("xddot yddot thetaddot", real=True)
q = sp.Matrix([x, y, theta])
qdot = sp.Matrix([xdot, ydot, thetadot])
qddot = sp.Matrix([xddot, yddot, thetaddot])

# --- independent (quasi-)velocities: v = [v1, omega] ---------------------------
v, omega = sp.symbols("v omega", real=True)
vdot, omegadot = sp.symbols("vdot omegadot", real=True)
nu = sp.Matrix([v, omega])
nudot = sp.Matrix([vdot, omegadot])

# --- inputs, disturbance, multiplier ---------------------------------------------
tau_r, tau_l = sp.symbols("tau_r tau_l", real=True)
tau = sp.Matrix([tau_r, tau_l])
# reduced-space disturbance (tau_bar_d = S^T tau_d), one per independent velocity
taud_1, taud_2 = sp.symbols("taud_1 taud_2", real=True)
tau_d_bar = sp.Matrix([taud_1, taud_2])
lam = sp.Symbol("lambda", real=True)

# --- reference robot ------------------------------------------------------------
x_r, y_r, theta_r = sp.symbols("x_r y_r theta_r", real=True)
v_r, omega_r = sp.symbols("v_r omega_r", real=True)
vdot_r, omegadot_r = sp.symbols("vdot_r omegadot_r", real=True)
REFERENCE = (x_r, y_r, theta_r, v_r, omega_r, vdot_r, omegadot_r)

# --- tracking errors --------------------------------------------------------------
e1, e2, e3 = sp.symbols("e1 e2 e3", real=True)  # posture error in the robot frame (19)
e4, e5 = sp.symbols("e4 e5", real=True)  # velocity error e_c = v_c - v (22)
e_M = sp.Matrix([e1, e2, e3])
e_c = sp.Matrix([e4, e5])

# --- gains and design parameters ---------------------------------------------------
k1, k2, k3 = sp.symbols("k1 k2 k3", positive=True)
k4_1, k4_2 = sp.symbols("k4_1 k4_2", positive=True)  # K4 = diag(k4_1, k4_2)
kd_1, kd_2 = sp.symbols("kd_1 kd_2", positive=True)  # k_d = diag(kd_1, kd_2)
K4 = sp.diag(k4_1, k4_2)
Kd = sp.diag(kd_1, kd_2)
eps = sp.Symbol("epsilon", positive=True)  # boundary-layer width of the tanh variant
b_d = sp.Symbol("b_d", positive=True)  # disturbance bound |tau_bar_d| <= b_d

# Switches that make the variants of the control law runtime parameters of one
# derived expression (see derivation.control):
sigma_W = sp.Symbol("sigma_W", real=True)  # learning-law sign: +1 derived, -1 as printed
rho_sign = sp.Symbol("rho_sign", real=True)  # weight of sgn(e_c) in the robust term
rho_tanh = sp.Symbol("rho_tanh", real=True)  # weight of tanh(e_c/eps) in the robust term
kappa = sp.Symbol("kappa", real=True)  # weight of the kinematic cross-term cancellation

LATEX_NAMES = {
    xdot: r"\dot{x}", ydot: r"\dot{y}", thetadot: r"\dot{\theta}",
    xddot: r"\ddot{x}", yddot: r"\ddot{y}", thetaddot: r"\ddot{\theta}",
    vdot: r"\dot{v}", omegadot: r"\dot{\omega}",
    x_r: "x_r", y_r: "y_r", theta_r: r"\theta_r", v_r: "v_r", omega_r: r"\omega_r",
    vdot_r: r"\dot{v}_r", omegadot_r: r"\dot{\omega}_r",
    tau_r: r"\tau_r", tau_l: r"\tau_l", taud_1: r"\bar{\tau}_{d,1}", taud_2: r"\bar{\tau}_{d,2}",
    k1: "k_1", k2: "k_2", k3: "k_3", k4_1: "k_{4,1}", k4_2: "k_{4,2}",
    kd_1: "k_{d,1}", kd_2: "k_{d,2}", eps: r"\varepsilon", b_d: "b_d",
    sigma_W: r"\sigma_W", rho_sign: r"\rho_{\mathrm{sgn}}", rho_tanh: r"\rho_{\tanh}",
    kappa: r"\kappa", e1: "e_1", e2: "e_2", e3: "e_3", e4: "e_4", e5: "e_5",
}


def weights(n: int) -> sp.Matrix:
    """Neural-network weights W (n x 1), the estimate of phi."""
    return sp.Matrix(sp.symbols(f"W1:{n + 1}", real=True))


def weight_rates(n: int) -> sp.Matrix:
    return sp.Matrix(sp.symbols(f"Wdot1:{n + 1}", real=True))


def gamma_gains(n: int) -> sp.Matrix:
    """Learning gain Gamma = diag(gamma_1..gamma_n) (positive)."""
    return sp.diag(*sp.symbols(f"gamma_1:{n + 1}", positive=True))


def parameter_errors(n: int) -> sp.Matrix:
    """phi_tilde = phi - W, used as independent coordinates in the Lyapunov proof."""
    return sp.Matrix(sp.symbols(f"phitilde_1:{n + 1}", real=True))


def latex_names(extra: dict | None = None) -> dict:
    names = dict(LATEX_NAMES)
    if extra:
        names.update(extra)
    return names
