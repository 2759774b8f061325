"""Symbolic identities of the derivation, checked by simplifying differences to zero,
and numeric cross-checks by an independent (state-space) route."""
from __future__ import annotations

import functools
import subprocess
import sys
from dataclasses import replace

import numpy as np
import pytest
import sympy as sp

from derivation import models
from derivation import symbols as S
from derivation.calculus import is_zero
from derivation.derive import derive
from derivation.model import RigidBody

MODELS = list(models.registry())


def _tiered(names):
    """The paper's model in the fast tier, the others (one symbolic derivation each, ~3 s) slow."""
    return [pytest.param(n, marks=() if n == "paper" else pytest.mark.slow) for n in names]


@functools.lru_cache(maxsize=None)
def derived(name):
    return derive(models.registry()[name]())


@pytest.mark.parametrize("name", _tiered(MODELS))
def test_constraint_basis_and_skew_symmetry(name):
    d = derived(name)
    assert is_zero(d["A"] * d["S"])
    assert d["S"].rank() == d["S"].cols  # full column rank (generic point)
    skew = d["skew"]
    assert is_zero(skew + skew.T)
    # the velocity basis has no singularity: det [A; V] does not depend on the configuration
    det = d.dynamics.frame_det
    assert not (det.free_symbols & set(d.model.q)) and det != 0


@pytest.mark.parametrize("name", _tiered(MODELS))
def test_regressor_reproduces_reduced_dynamics(name):
    d = derived(name)
    lhs = d["Mbar"] * S.nudot + d["Cbar"] * S.nu
    assert is_zero(d["Y"] * d["phi"] - lhs)
    assert is_zero(d["Y_base"] * d["phi_base"] - lhs)
    params = set(d.model.parameters)
    assert not (d["Y"].free_symbols & params), "Y must be free of parameters (linear in phi)"
    assert d["phi_base"].rows < d["phi"].rows  # something is merged for every model here


def test_paper_model_hand_results():
    """Independent reasoning: the paper's robot has its mass centre on the axle, so
    Mbar = diag(m, I_C) with I_C = I - m d^2, Cbar = 0 and lambda = -m v omega
    (the lateral force that turns the mass centre: m * v * omega)."""
    d = derived("paper")
    assert is_zero(d["Mbar"] - sp.diag(S.m, S.I - S.m * S.d**2))
    assert is_zero(d["Cbar"])
    assert is_zero(d["lambda"] - sp.Matrix([-S.m * S.v * S.omega]))
    assert is_zero(d["Bbar"] - sp.Matrix([[1, 1], [S.R, -S.R]]) / S.r)
    assert d["phi_base"].rows == 2


@pytest.mark.slow
def test_com_model_hand_results():
    """Fierro & Lewis' model: Mbar = diag(m, I + m d^2), Cbar = m d omega [[0, -1], [1, 0]]."""
    d = derived("com")
    assert is_zero(d["Mbar"] - sp.diag(S.m, S.I + S.m * S.d**2))
    assert is_zero(d["Cbar"] - S.m * S.d * S.omega * sp.Matrix([[0, -1], [1, 0]]))


def test_error_dynamics_for_general_d():
    """d/dt of e_M along the kinematics, by direct differentiation in time."""
    d = derived("paper")
    t = S.t
    x, y, th, xr, yr, thr = (sp.Function(n)(t) for n in ("x", "y", "th", "xr", "yr", "thr"))
    e = sp.Matrix([[sp.cos(th), sp.sin(th), 0], [-sp.sin(th), sp.cos(th), 0], [0, 0, 1]]) * sp.Matrix(
        [xr - x, yr - y, thr - th]
    )
    rates = {
        x.diff(t): S.v * sp.cos(th) - S.d * S.omega * sp.sin(th),
        y.diff(t): S.v * sp.sin(th) + S.d * S.omega * sp.cos(th),
        th.diff(t): S.omega,
        xr.diff(t): S.v_r * sp.cos(thr), yr.diff(t): S.v_r * sp.sin(thr), thr.diff(t): S.omega_r,
    }
    edot_time = e.diff(t).subs(rates)
    point = {x: 0.3, y: -1.2, th: 0.7, xr: 1.1, yr: 0.4, thr: -0.2, S.v: 0.8, S.omega: -0.3, S.v_r: 0.6,
             S.omega_r: 0.25, S.d: 0.15}
    e_num = e.subs(point)
    derived_edot = d["error_dynamics"].subs({S.e1: e_num[0], S.e2: e_num[1], S.e3: e_num[2]}).subs(point)
    np.testing.assert_allclose(np.array(edot_time.subs(point), float), np.array(derived_edot, float), atol=1e-12)


@pytest.mark.parametrize("name", _tiered(["paper", "com"]))
def test_lyapunov_decomposition_identity(name):
    c = derived(name).control
    recomposed = sum(c.L_dot_terms, sp.Integer(0)) + c.robust_group + c.L_dot_leftover
    assert is_zero(sp.expand(c.L_dot - recomposed))
    for term in c.L_dot_terms:
        assert (-term.subs(S.v_r, sp.Symbol("vp", positive=True))).is_nonnegative


def test_proof_holds_exactly_for_paper_model_at_d0_only():
    c = derived("paper").control
    assert not is_zero(c.leftover_derived)  # general d: a left-over remains
    assert is_zero(c.leftover_derived.subs(S.d, 0))
    assert not is_zero(c.leftover_cases["printed learning sign (sigma_W = -1)"].subs(S.d, 0))


def test_learning_law_is_gamma_Y_transpose_ec():
    d = derived("paper")
    c = d.control
    expected = S.sigma_W * c.Gamma * c.Y_c.T * S.e_c
    # the derived law is expressed in error coordinates: nu = v_c - e_c
    vc = d["vc"]
    expected = expected.subs({S.v: vc[0] - S.e4, S.omega: vc[1] - S.e5}, simultaneous=True)
    assert is_zero(d["learning_law"] - expected)


def _numeric(expr, subs):
    return np.array(sp.Matrix(expr).subs(subs).evalf(), dtype=float)


@pytest.mark.slow
@pytest.mark.parametrize("name", ["paper", "com"])
def test_L_dot_matches_finite_difference_of_L_along_state_space_closed_loop(name):
    """Independent route: integrate nothing, but build the closed-loop vector field
    in the *measured state* (plant nudot = Mbar^-1(Bbar tau - Cbar nu - tau_d) with
    the wheel torques of the law, qdot = S nu, Wdot, reference unicycle) and take a
    central difference of L(state) along it; compare with the derived L_dot."""
    d = derived(name)
    c = d.control
    rng = np.random.default_rng(3)
    phi = d["phi"]
    values = {S.m: 10.0, S.I: 5.0, S.d: 0.1, S.R: 0.5, S.r: 0.05, S.k1: 1.0, S.k2: 3.0, S.k3: 2.0,
              S.k4_1: 18.0, S.k4_2: 18.0, S.kd_1: 1.0, S.kd_2: 1.0, S.sigma_W: 1, S.kappa: 1,
              S.rho_sign: 0, S.rho_tanh: 1, S.eps: 0.05, S.taud_1: 0.2, S.taud_2: -0.1,
              **{g: 1.0 + i for i, g in enumerate(c.Gamma.diagonal())}}
    state_syms = [S.x, S.y, S.theta, S.v, S.omega, *c.W, S.x_r, S.y_r, S.theta_r, S.v_r, S.omega_r]
    state = dict(zip(state_syms, rng.uniform(-1, 1, len(state_syms))))
    state[S.v_r] = 0.7
    extra = {S.vdot_r: 0.3, S.omegadot_r: -0.2}
    dyn = d.dynamics
    tau = d["tau_wheels"]
    nudot = dyn.Mbar.LUsolve(dyn.Bbar * tau - dyn.Cbar * d.model.nu - S.tau_d_bar)
    pose_rates = (dyn.S * d.model.nu)[:3, :]
    field = sp.Matrix([*pose_rates, *nudot, *d["learning_law_state"],
                       S.v_r * sp.cos(S.theta_r), S.v_r * sp.sin(S.theta_r), S.omega_r, S.vdot_r, S.omegadot_r])
    errors = {**d.tracking.errors_from_state}
    vc_state = d["vc"].subs(errors)
    L_state = c.L[0].subs({S.e4: vc_state[0] - S.v, S.e5: vc_state[1] - S.omega}).subs(errors)
    L_state = L_state.subs({pt: ph - w for pt, ph, w in zip(c.phi_tilde, phi, c.W)})
    f_L = sp.lambdify(state_syms, L_state.subs(values).subs(extra))
    field = field.subs(d.tracking.errors_from_state).subs(values).subs(extra)
    assert field.free_symbols <= set(state), field.free_symbols - set(state)
    F = _numeric(field, state).ravel()
    x0 = np.array([state[s] for s in state_syms], float)
    h = 1e-6
    fd = (f_L(*(x0 + h * F)) - f_L(*(x0 - h * F))) / (2 * h)
    e_num = _numeric(d["e_M"], state).ravel()
    vc_num = _numeric(vc_state.subs(values), state).ravel()
    point = {S.e1: e_num[0], S.e2: e_num[1], S.e3: e_num[2], S.e4: vc_num[0] - state[S.v],
             S.e5: vc_num[1] - state[S.omega], S.v_r: state[S.v_r], S.omega_r: state[S.omega_r], **extra}
    point.update({pt: float(ph.subs(values)) - state[w] for pt, ph, w in zip(c.phi_tilde, phi, c.W)})
    remaining = c.L_dot.subs(values).subs(point)
    assert not remaining.free_symbols, remaining.free_symbols
    exact = float(remaining)
    np.testing.assert_allclose(fd, exact, rtol=1e-6, atol=1e-8)


def test_json_round_trip():
    from derivation.export import quantities_json

    d = derived("paper")
    for key, entry in quantities_json(d).items():
        back = sp.sympify(entry["srepr"])
        original = d[key]
        assert back == original, key
        assert entry["shape"] == ([original.rows, original.cols] if isinstance(original, sp.MatrixBase) else [1, 1])


# ----------------------------------------------------------------------------- bad models
def test_ill_posed_model_lists_every_problem():
    good = models.paper()
    nonsense = sp.Symbol("zeta")
    bad = replace(
        good,
        constraints=(S.xdot**2 + S.ydot * sp.cos(S.theta), nonsense * S.thetadot),
        velocities=good.velocities,  # 3 coordinates - 2 constraints leave 1, not 2
        bodies=good.bodies + (RigidBody("ghost", nonsense, 0),),
    )
    with pytest.raises(ValueError) as info:
        bad.validate()
    msg = str(info.value)
    for fragment in ("not linear in the rates", "unknown symbols ['zeta']", "velocities:", "body ghost"):
        assert fragment in msg, fragment


def test_velocities_that_do_not_complete_the_constraints_are_rejected():
    from derivation.dynamics import derive_dynamics

    good = models.paper()
    # 'lateral' velocity is the constraint itself: [A; V] is singular, S cannot span
    lateral = -S.xdot * sp.sin(S.theta) + S.ydot * sp.cos(S.theta) - S.d * S.thetadot
    bad = replace(good, velocities=((S.v, lateral), (S.omega, S.thetadot)))
    with pytest.raises(ValueError, match="does not span"):
        derive_dynamics(bad)


def test_cli_unknown_model_exit_2(tmp_path):
    proc = subprocess.run([sys.executable, "-m", "derivation", "--model", "nope", "--out", str(tmp_path)],
                          capture_output=True, text=True)
    assert proc.returncode == 2
    assert "paper" in proc.stderr and "com" in proc.stderr and "Traceback" not in proc.stderr


# --------------------------------------------------------------------------- the derivation's cancel


def test_derivation_cancel_is_sympys_cancel():
    """derivation.calculus.cancel (the common factor in the denominator's symbols divided out
    first) gives sympy.cancel's result, structurally equal, on fractions with and without such a
    factor, with several denominator factors, and on non-polynomial numerators."""
    import sympy as sp

    from derivation.calculus import cancel

    m, I, r, R, a = sp.symbols("m I r R a", positive=True)
    v, w, tr, tl, th = sp.symbols("v omega tau_r tau_l theta", real=True)
    num = (tr + tl) * (m * r**2 + 2 * I) - r * R * w * v * a * m + 3 * v**2 * I
    cases = [
        sp.expand(num * r * (m + a)) / sp.expand(r**3 * (m + a) * (m * r**2 + I)),  # common factor r (m + a)
        sp.expand(num) / (r * (m * r**2 + 2 * I)) + tr / r - v * w * a / (I * r**2 + m * R**2),  # two denominators
        num / (m * r**2 + I),  # nothing in common
        (tr - tl) / r + sp.Integer(3) / 7,  # one parameter
        sp.sin(th) * num / (r * m),  # sin: falls back to sympy.cancel
        tr * tl / (v + 1),  # the denominator has a non-parameter symbol
    ]
    for e in cases:
        assert cancel(sp.expand(e)) == sp.cancel(sp.expand(e)), e
    assert cancel(sp.expand(cases[0])) == sp.cancel(num / (r**2 * (m * r**2 + I)))
