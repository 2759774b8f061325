"""Torque law, learning law and the Lyapunov argument, derived.

The torque law has the paper's structure ``tau_bar = Y(v_c, vdot_c) W + K4 e_c - gamma``
(``tau_bar = Bbar tau`` is the generalized force in the reduced space).  The
robust term is

    gamma = -k_d rho(e_c) - kappa * c_kin,
    rho(e) = rho_sign * sgn(e) + rho_tanh * tanh(e / epsilon),

where ``c_kin`` is *derived*: it is the coefficient of ``e_c`` in the time
derivative of the kinematic part of L (the cross term that couples the
posture and velocity errors).  ``kappa = 1`` cancels it exactly.

The learning law is *derived*: L is differentiated along the closed loop with
``Wdot`` left as unknowns, and ``Wdot`` is solved from the requirement that the
coefficient of ``phi_tilde`` in ``L_dot`` vanishes.  The result is multiplied by
the switch ``sigma_W`` (+1 as derived, -1 as printed in the paper's (38)).

``L_dot`` is then split, term by term, into manifestly non-positive terms
(negative coefficient times positive symbols times even powers, under the
stated conditions), the robust group ``e_c^T (tau_d - k_d rho(e_c))`` and a
left-over; the left-over is what the proof cannot absorb (zero for the
``paper`` model at d = 0 with the derived switches).
"""
from __future__ import annotations

from dataclasses import dataclass

import sympy as sp

from . import symbols as S
from .calculus import canonical, is_zero, subs_matrix, tidy
from .dynamics import Dynamics
from .regressor import Regressor
from .tracking import Tracking

DERIVED_SWITCHES = {S.sigma_W: 1, S.kappa: 1}
PRINTED_LEARNING_SIGN = {S.sigma_W: -1}
CONDITIONS = (
    "k1, k2, k3 > 0 (gains), v_r > 0 (reference speed)",
    "K4 = diag(k4_1, k4_2) > 0, Gamma = diag(gamma_i) > 0",
    "|tau_bar_d,i| <= b_d < k_d,i for each i (bounded disturbance, eq. (30) read component-wise)",
    "phi constant (no parameter jump: between events)",
)


@dataclass(frozen=True)
class Control:
    n_weights: int
    W: sp.Matrix
    Gamma: sp.Matrix
    phi_tilde: sp.Matrix
    Y_c: sp.Matrix  # Y(v_c, vdot_c), in (e, nu, reference, gains)
    rho: sp.Matrix
    c_kin: sp.Matrix
    gamma: sp.Matrix  # in (e, e_c)
    tau_bar: sp.Matrix  # in (e, e_c, nu, W, reference, gains)
    tau_bar_state: sp.Matrix  # e_c eliminated: in (e, nu, W, ...)
    tau_wheels_state: sp.Matrix  # Bbar^{-1} tau_bar_state
    ec_dynamics: sp.Matrix  # rhs of Mbar e_c_dot = ... (open loop, in e, nu, tau_bar)
    learning_law: sp.Matrix  # Wdot in (e, e_c, ...) with sigma_W
    learning_law_state: sp.Matrix
    L: sp.Matrix  # 1x1, in (e, e_c, phi_tilde)
    L_dot: sp.Expr  # along the closed loop, switches symbolic
    L_dot_terms: tuple  # manifestly non-positive terms (derived switches)
    robust_group: sp.Expr  # e_c^T (tau_d - k_d rho(e_c))
    L_dot_leftover: sp.Expr  # L_dot - sum(terms) - robust_group, switches symbolic
    leftover_derived: sp.Expr  # left-over with the derived switches
    leftover_cases: dict  # {label: left-over expression}


def robust_shape(e_c=S.e_c) -> sp.Matrix:
    return sp.Matrix([S.rho_sign * sp.sign(e) + S.rho_tanh * sp.tanh(e / S.eps) for e in e_c])


def lyapunov_candidate(Mbar: sp.Matrix, Gamma: sp.Matrix, phi_tilde: sp.Matrix) -> tuple[sp.Expr, sp.Matrix]:
    """L of eq. (31): the kinematic part (Kanayama's, scaled by 2 k1) plus kinetic and estimation terms."""
    e1, e2, e3 = S.e_M
    L_kin = S.k1 * (e1**2 + e2**2) + 2 * S.k1 / S.k2 * (1 - sp.cos(e3))
    L = L_kin + sp.Rational(1, 2) * (S.e_c.T * Mbar * S.e_c)[0, 0] + sp.Rational(1, 2) * (
        phi_tilde.T * Gamma.inv() * phi_tilde
    )[0, 0]
    return L_kin, sp.Matrix([L])


def _nonpositive(term: sp.Expr) -> bool:
    vr_pos = sp.Symbol("v_r_pos", positive=True)
    return bool((-term.subs(S.v_r, vr_pos)).is_nonnegative)


def derive_control(dyn: Dynamics, trk: Tracking, reg: Regressor) -> Control:
    model = dyn.model
    nu = model.nu
    p = reg.phi.rows
    W, Wdot, Gamma, phit = S.weights(p), S.weight_rates(p), S.gamma_gains(p), S.parameter_errors(p)
    vc, vc_dot, edot = trk.vc, trk.vc_dot, trk.error_dynamics

    # regressor at the commanded velocity and its closed-form rate
    at_command = {S.v: vc[0], S.omega: vc[1], S.vdot: vc_dot[0], S.omegadot: vc_dot[1]}
    Y_c = subs_matrix(reg.Y, at_command)

    # velocity error coordinates: nu = v_c - e_c
    nu_of_ec = {S.v: vc[0] - S.e4, S.omega: vc[1] - S.e5}
    ec_of_state = {S.e4: vc[0] - S.v, S.e5: vc[1] - S.omega}

    L_kin, L = lyapunov_candidate(dyn.Mbar, Gamma, phit)
    grad_kin = sp.Matrix([L_kin]).jacobian(S.e_M)
    Ldot_kin = sp.expand((grad_kin * subs_matrix(edot, nu_of_ec))[0, 0])
    c_kin = sp.Matrix([sp.expand(sp.diff(Ldot_kin, e)) for e in S.e_c])
    if c_kin.free_symbols & set(S.e_c):
        raise ValueError("kinematic part of L_dot is not affine in e_c: no cancelling robust term")

    rho = robust_shape()
    gamma = -S.Kd * rho - S.kappa * c_kin
    tau_bar = Y_c * W + S.K4 * S.e_c - gamma
    tau_bar_state = subs_matrix(tau_bar, ec_of_state)
    tau_wheels_state = dyn.Bbar.inv() * tau_bar_state

    # open-loop velocity-error dynamics: Mbar edot_c = Mbar vdot_c + Cbar nu + tau_d - tau_bar
    tau_bar_sym = sp.Matrix(sp.symbols("taubar_1 taubar_2", real=True))
    ec_dynamics = dyn.Mbar * vc_dot + dyn.Cbar * nu + S.tau_d_bar - tau_bar_sym

    # closed loop in (e, e_c, phi_tilde): W = phi - phi_tilde
    closed = {**{w: ph - pt for w, ph, pt in zip(W, reg.phi, phit)}}
    Mbar_ecdot = subs_matrix(subs_matrix(ec_dynamics, {tau_bar_sym[0]: tau_bar[0], tau_bar_sym[1]: tau_bar[1]}), closed)
    Mbar_ecdot = subs_matrix(Mbar_ecdot, nu_of_ec)
    Mbar_dot = subs_matrix(dyn.Mbar_dot, nu_of_ec)
    phit_dot = -Wdot
    Ldot_free = (
        Ldot_kin
        + (S.e_c.T * Mbar_ecdot)[0, 0]
        + sp.Rational(1, 2) * (S.e_c.T * Mbar_dot * S.e_c)[0, 0]
        + (phit.T * Gamma.inv() * phit_dot)[0, 0]
    )
    Ldot_free = sp.expand(Ldot_free)
    # learning law: the coefficient of every phi_tilde_i must vanish
    cross = [sp.expand(sp.diff(Ldot_free, pt)) for pt in phit]
    if any(c.has(*phit) for c in cross):
        raise ValueError("L_dot is not affine in phi_tilde: no learning law cancels the cross term")
    coeffs, rhs = sp.linear_eq_to_matrix(cross, list(Wdot))
    if coeffs.det() == 0:
        raise ValueError("the phi_tilde cross term does not determine Wdot uniquely")
    Wdot_derived = (coeffs.LUsolve(rhs)).applyfunc(sp.factor_terms)
    learning_law = S.sigma_W * Wdot_derived
    learning_law_state = subs_matrix(learning_law, ec_of_state)
    # learning law in terms of phi_tilde-free symbols: no phi, W inside (sanity)
    L_dot = sp.expand(Ldot_free.subs(dict(zip(Wdot, learning_law)), simultaneous=True))

    # decomposition with the derived switches
    derived = sp.expand(L_dot.subs(DERIVED_SWITCHES))
    robust_group = sp.expand((S.e_c.T * (S.tau_d_bar - S.Kd * rho))[0, 0])
    rest = sp.expand(derived - robust_group)
    rest = canonical(rest, eliminate=sp.cos)  # keep sin^2 (signs are then visible)
    terms, leftover = [], sp.Integer(0)
    for term in sp.Add.make_args(rest):
        if term == 0:
            continue
        if _nonpositive(term):
            terms.append(term)
        else:
            leftover += term
    leftover_derived = tidy(leftover)
    terms = tuple(sorted(terms, key=sp.default_sort_key))
    L_dot_leftover = sp.expand(L_dot - sum(terms, sp.Integer(0)) - robust_group)
    # the variants' left-overs, in structured form, each checked against L_dot
    cross_W = sp.sympify((phit.T * Y_c.T * S.e_c)[0, 0]).subs(nu_of_ec, simultaneous=True)
    cross_kin = (S.e_c.T * c_kin)[0, 0]
    variants = {
        "printed learning sign (sigma_W = -1)": ({S.sigma_W: -1, S.kappa: 1}, 2 * cross_W),
        "no kinematic cancellation (kappa = 0)": ({S.sigma_W: 1, S.kappa: 0}, cross_kin),
    }
    cases = {"derived laws": leftover_derived}
    for label, (switches, extra) in variants.items():
        if not is_zero(L_dot_leftover.subs(switches) - leftover_derived - extra):
            raise ValueError(f"left-over of the variant {label!r} is not the expected cross term: {sp.factor_terms(canonical(L_dot_leftover.subs(switches) - leftover_derived - extra))}")
        cases[label] = sp.Add(leftover_derived, extra, evaluate=False) if leftover_derived != 0 else extra
    if S.d in leftover_derived.free_symbols:
        cases["derived laws, d = 0"] = tidy(leftover_derived.subs(S.d, 0))
    return Control(
        p, W, Gamma, phit, Y_c, rho, c_kin, gamma, tau_bar, tau_bar_state, tau_wheels_state, ec_dynamics,
        learning_law, learning_law_state, L, L_dot, terms, robust_group, L_dot_leftover, leftover_derived, cases,
    )


def proof_holds(ctrl: Control, extra: dict | None = None) -> bool:
    """True when L_dot = sum(non-positive terms) + e_c^T (tau_d - k_d rho(e_c)) exactly."""
    left = ctrl.leftover_derived if not extra else tidy(ctrl.leftover_derived.subs(extra))
    return is_zero(left)
