"""NMPC (issue 12): the OCP's optimality conditions checked by an independent route, the RTI's
convergence to the NLP solution, the closed loop (tracking, zero-order hold, the plant under the
recorded torques), reported solver failures, the CLI and the [nmpc] settings.

The independent route: the OCP of the paper model with d = 0 written again in NumPy (``S(q)``,
``Mbar = diag(m, I)``, ``Cbar = 0``, ``Bbar = [[1, 1], [R, -R]] / r``, RK4 over the control period,
the cost of the docstring of :mod:`toolbox.design.nmpc`) and differentiated by central finite
differences; the solver's multipliers must make that Lagrangian stationary.
"""
from __future__ import annotations

import json
import os
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

from toolbox import simulate
from toolbox.design.nmpc import FRICTION_EPS, NMPCSettings, NMPCSolver, build_ocp
from toolbox.errors import UsageError
from toolbox.model.scenario import load_scenario

REPO = Path(__file__).resolve().parents[1]
PARAMS = {"m": 10.0, "I": 5.0, "d": 0.0, "R": 0.5, "r": 0.05}  # the line scenario's (paper model order below)
P_VEC = np.array([PARAMS[n] for n in ("m", "I", "d", "R", "r")])
SHORT = {"T": 3.0, "friction.step.time": 1.0}  # the line scenario, 3 s, friction step inside the run


# --------------------------------------------------------------------------- the OCP in NumPy


def _rhs(x, u, levels):
    m, I, _, R, r = P_VEC
    th, v, w = x[2], x[3], x[4]
    f = np.array([(u[0] + u[1]) / r, R * (u[0] - u[1]) / r]) - levels * np.tanh(x[3:] / FRICTION_EPS)
    return np.array([v * np.cos(th), v * np.sin(th), w, f[0] / m, f[1] / I])


def _F(x, u, levels, s: NMPCSettings):
    h = s.control_period / s.substeps
    for _ in range(s.substeps):
        k1 = _rhs(x, u, levels)
        k2 = _rhs(x + h / 2 * k1, u, levels)
        k3 = _rhs(x + h / 2 * k2, u, levels)
        k4 = _rhs(x + h * k3, u, levels)
        x = x + h / 6 * (k1 + 2 * k2 + 2 * k3 + k4)
    return x


def _split(w, N):
    X = [w[k * 7:k * 7 + 5] for k in range(N + 1)]
    U = [w[k * 7 + 5:k * 7 + 7] for k in range(N)]
    return X, U


def _state_cost(x, r, s: NMPCSettings, scale=1.0):
    return scale * (s.q_position * ((x[0] - r[0]) ** 2 + (x[1] - r[1]) ** 2)
                    + s.q_heading * ((np.cos(x[2]) - np.cos(r[2])) ** 2 + (np.sin(x[2]) - np.sin(r[2])) ** 2)
                    + s.q_speed[0] * (x[3] - r[3]) ** 2 + s.q_speed[1] * (x[4] - r[4]) ** 2)


def _cost(w, refs, s):
    X, U = _split(w, s.N)
    J = sum(_state_cost(X[k], refs[k], s) + s.r_torque * U[k] @ U[k] for k in range(s.N))
    return J + _state_cost(X[s.N], refs[s.N], s, s.terminal_weight)


def _constraints(w, x_meas, levels, s):
    X, U = _split(w, s.N)
    return np.concatenate([X[0] - x_meas] + [X[k + 1] - _F(X[k], U[k], levels, s) for k in range(s.N)])


def _gradient(fun, w, h=1e-6):
    w = np.asarray(w, float)
    cols = []
    for i in range(w.size):
        e = np.zeros_like(w)
        e[i] = h
        cols.append((np.atleast_1d(fun(w + e)) - np.atleast_1d(fun(w - e))) / (2 * h))
    return np.array(cols)  # (n_w, n_out): the transposed Jacobian


def _problem(t0, x_meas, levels, s):
    scn = load_scenario("line")
    refs = np.asarray(scn.reference.sample(t0 + s.control_period * np.arange(s.N + 1)))
    return refs, levels


def _kkt(out, ocp, x_meas, refs, levels, s):
    """Stationarity, primal feasibility and complementarity of a solve, by the NumPy route."""
    w = out.w
    grad_f = _gradient(lambda v: _cost(v, refs, s), w)[:, 0]
    jac_g_T = _gradient(lambda v: _constraints(v, x_meas, levels, s), w)
    # CasADi's sign convention: grad f + J_g' lam_g + lam_x = 0 (lam_x > 0 at an upper bound)
    stationarity = grad_f + jac_g_T @ out.lam_g + out.lam_x
    defects = _constraints(w, x_meas, levels, s)
    U = np.array(_split(w, s.N)[1])
    lam_u = np.array([out.lam_x[k * 7 + 5:k * 7 + 7] for k in range(s.N)])
    lam_states = np.array([out.lam_x[k * 7:k * 7 + 5] for k in range(s.N + 1)])
    return stationarity, grad_f, defects, U, lam_u, lam_states


def _check_kkt(out, ocp, x_meas, refs, levels, s, *, tol_stat=1e-5, tol_feas=1e-7):
    st, grad_f, defects, U, lam_u, lam_states = _kkt(out, ocp, x_meas, refs, levels, s)
    scale = max(1.0, np.abs(grad_f).max())
    assert np.abs(st).max() <= tol_stat * scale, f"stationarity {np.abs(st).max():.3g} (scale {scale:.3g})"
    assert np.abs(defects).max() <= tol_feas, f"dynamics defects {np.abs(defects).max():.3g}"
    b = ocp.bound
    assert np.all(np.abs(U) <= b * (1 + 1e-8)), "torque bound violated"
    assert np.abs(lam_states).max() <= 1e-6 * scale, "the states have no bounds: their multipliers must be 0"
    # complementarity: a bound multiplier only where the torque is at that bound, with its sign
    active = np.abs(lam_u) > 1e-6 * scale
    assert np.all(np.abs(np.abs(U[active]) - b) <= 1e-5 * b), "bound multiplier off the bound"
    assert np.all(np.sign(lam_u[active]) == np.sign(U[active])), "bound multiplier of the wrong sign"
    return active.sum()


def test_numpy_model_matches_the_generated_plant():
    # the NumPy route's dynamics against the generated function, before it is used as a judge
    from toolbox.codegen import functions as F

    f = F.compiled("paper", "plant")
    rng = np.random.default_rng(1)
    for _ in range(5):
        x, u, lev = rng.normal(size=5), rng.normal(size=2), np.abs(rng.normal(size=2))
        out = f(q=x[:3], nu=x[3:], tau=u, params=P_VEC, taud=lev * np.tanh(x[3:] / FRICTION_EPS))
        want = np.concatenate([np.asarray(out["qdot"]).ravel(), np.asarray(out["nudot"]).ravel()])
        np.testing.assert_allclose(_rhs(x, u, lev), want, rtol=1e-12, atol=1e-12)


@pytest.mark.slow  # >= 1 s: finite differences / subprocesses / compiling C
@pytest.mark.parametrize("solver,levels,substeps", [("fatrop", (0.0, 0.0), 1), ("ipopt", (0.0, 0.0), 1),
                                                    ("fatrop", (0.5, 0.7), 2)])
def test_optimality_conditions_at_sampled_steps(solver, levels, substeps):
    """At states sampled from a closed-loop run (t = 0: bounds active in the initial transient),
    the solver's solution satisfies the KKT conditions of the OCP rebuilt in NumPy."""
    s = NMPCSettings(solver=solver, substeps=substeps, tol=1e-9)
    res = simulate(scenario="line", controller="nmpc", overrides=SHORT)
    ocp = build_ocp("paper", s)
    sv = NMPCSolver(ocp, "nlp")
    assert sv.solver == solver, sv.note
    n_active = 0
    lev = np.array(levels)
    for t0 in (0.0, 0.5, 2.0):
        k = int(round(t0 / 1e-3))
        x_meas = np.concatenate([res.q[k], res.nu[k]])
        refs, _ = _problem(t0, x_meas, lev, s)
        p = ocp.pack_parameters(x_meas, refs, P_VEC, lev)
        out = sv.solve(p, ocp.initial_guess(x_meas))
        assert out.success, out.status
        n_active += _check_kkt(out, ocp, x_meas, refs, lev, s)
    assert n_active > 0  # the sample at t = 0 exercises the bounds' complementarity


def test_rti_iterated_converges_to_the_nlp_solution():
    s = NMPCSettings(tol=1e-10)
    ocp = build_ocp("paper", s)
    x_meas = np.array([1.3, 1.9, 0.3, 0.2, 0.0])  # near the line's start: a problem without active bounds
    refs, lev = _problem(0.0, x_meas, np.zeros(2), s)
    p = ocp.pack_parameters(x_meas, refs, P_VEC, lev)
    ref_sol = NMPCSolver(ocp, "nlp", "ipopt").solve(p, ocp.initial_guess(x_meas))
    assert ref_sol.success
    _check_kkt(ref_sol, ocp, x_meas, refs, lev, s)
    rti = NMPCSolver(ocp, "rti")
    assert rti.max_iter == 1
    w, lam_g, lam_x = ocp.initial_guess(x_meas), None, None
    errors = []
    for _ in range(25):
        out = rti.solve(p, w, lam_g, lam_x)
        assert out.success and out.iterations <= 1, out.status  # 0: the point already meets tol
        w, lam_g, lam_x = out.w, out.lam_g, out.lam_x
        errors.append(np.abs(w - ref_sol.w).max())
    scale = np.abs(ref_sol.w).max()
    assert errors[-1] <= 1e-6 * scale, errors[-5:]
    assert errors[-1] < errors[0] * 1e-4
    # each RTI iterate is one QP step: never the NLP solution right away from a cold start
    assert errors[0] > 1e-3 * scale


def _plant_numpy(res, dt, scn):
    """The reduced plant of the line scenario (d = 0) with Coulomb friction sgn, integrated with
    RK4 at dt under the recorded torques (held over each step)."""
    m, I, _, R, r = P_VEC
    fr = scn.friction
    x = np.concatenate([res.q[0], res.nu[0]])
    out = [x]
    for k in range(res.tau.shape[0]):
        lev = np.array([fr.f1, fr.f2]) + (fr.step.value if k >= scn.step_index(fr.step.time) else 0.0)
        u = res.tau[k]

        def f(x, u=u, lev=lev):
            F = np.array([(u[0] + u[1]) / r, R * (u[0] - u[1]) / r]) - lev * np.sign(x[3:])
            return np.array([x[3] * np.cos(x[2]), x[3] * np.sin(x[2]), x[4], F[0] / m, F[1] / I])

        k1 = f(x)
        k2 = f(x + dt / 2 * k1)
        k3 = f(x + dt / 2 * k2)
        k4 = f(x + dt * k3)
        x = x + dt / 6 * (k1 + 2 * k2 + 2 * k3 + k4)
        out.append(x)
    return np.array(out)


@pytest.mark.parametrize("controller", ["nmpc", "nmpc-rti", "nmpc-oracle"])
def test_closed_loop_tracks_with_a_held_torque(controller):
    res = simulate(scenario="line", controller=controller, overrides=SHORT)
    scn = load_scenario("line").with_overrides(SHORT)
    assert res.success, res.message
    assert res.position_error[0] > 1.0 and res.position_error[-1] < 0.1
    assert res.solver["n_failed"] == 0 and np.all(res.solver["success"])
    H = int(round(0.05 / scn.dt))
    assert res.settings["control_period"] == pytest.approx(0.05)
    tau = res.tau
    for j in range(0, tau.shape[0], H):  # constant over each control period
        block = tau[j:j + H]
        assert np.all(block == block[0]), f"torque not held over period starting at step {j}"
    changes = np.flatnonzero(np.any(np.diff(tau, axis=0) != 0, axis=1)) + 1
    assert changes.size > 10 and np.all(changes % H == 0)  # changes only at control instants
    assert np.abs(tau).max() <= NMPCSettings().torque_bound * (1 + 1e-9)
    # the plant is the same RK4 plant: the recorded torques reproduce the recorded trajectory
    X = _plant_numpy(res, scn.dt, scn)
    np.testing.assert_allclose(X[:, :3], res.q, atol=1e-9)
    np.testing.assert_allclose(X[:, 3:], res.nu, atol=1e-9)
    assert len(res.solver["status"]) == res.solver["solve_time"].size == -(-res.t.size // H)


def _prediction_error(res, H, k0):
    """``vc`` of period j is the speed the plan predicts for the next control instant: its mean
    distance to the speed the plant then has, over the periods from step ``k0`` on."""
    j = np.arange(k0 // H, (res.t.size - 1) // H)
    return np.abs(res.vc[j * H] - res.nu[(j + 1) * H]).mean()


def test_oracle_predicts_with_the_true_payload_and_friction():
    # after a heavy payload is picked up at 0.5 s, the oracle's one-period prediction matches the
    # plant (same model, friction smoothed, one RK4 step per period), the nominal's does not
    over = {**SHORT, "payload": {"time": 0.5, "m": 30.0, "I": 15.0}}
    nom = simulate(scenario="line", controller="nmpc", overrides=over)
    orc = simulate(scenario="line", controller="nmpc-oracle", overrides=over)
    e_nom, e_orc = _prediction_error(nom, 50, 500), _prediction_error(orc, 50, 500)
    assert e_orc < 2e-3 and e_orc < 0.1 * e_nom, (e_orc, e_nom)
    assert orc.settings["nmpc_solver"]["n_failed"] == 0


def test_solver_failures_are_reported_not_hidden(tmp_path):
    res = simulate(scenario="line", controller="nmpc", overrides={**SHORT, "nmpc.max_iter": 2})
    sv = res.solver
    assert not res.success and "every NMPC solve failed" in res.message
    assert sv["n_failed"] == sv["n_solves"] == sv["success"].size and not sv["success"].any()
    assert set(sv["fallback"]) <= {"iterate", "zero"} and all(st != "ok" for st in sv["status"])
    assert np.abs(res.tau).max() > 0  # the fallback is the failed iterate's torque, not a silent zero
    # partial failures: some solves hit the cap, the previous plan is used and counted
    res = simulate(scenario="line", controller="nmpc", overrides={**SHORT, "nmpc.max_iter": 5})
    sv = res.solver
    fb = np.array(sv["fallback"])
    assert 0 < sv["n_failed"] < sv["n_solves"], sv["n_failed"]
    assert np.array_equal(fb == "none", sv["success"])
    assert res.settings["nmpc_solver"]["n_failed"] == sv["n_failed"]
    # the record survives save/load (npz without pickle)
    back = type(res).from_npz(res.to_npz(tmp_path / "r.npz"))
    for key in ("solve_time", "iterations", "success"):
        np.testing.assert_array_equal(back.solver[key], sv[key])
    assert back.solver["status"] == sv["status"] and back.solver["success"].dtype == bool


def test_settings_validation_names_every_problem():
    with pytest.raises(UsageError) as exc:
        NMPCSettings(N=0, control_period=-1.0, solver="snopt", q_speed=(1.0,), r_torque=float("nan"))
    text = str(exc.value)
    for key in ("N", "control_period", "solver", "q_speed", "r_torque"):
        assert f"nmpc.{key}" in text
    with pytest.raises(UsageError) as exc:
        load_scenario("line").with_overrides({"nmpc.N": 2.5, "nmpc.max_iter": 0, "nmpc.colour": 1})
    text = str(exc.value)
    assert "nmpc.N" in text and "nmpc.max_iter" in text and "nmpc.colour" in text
    with pytest.raises(UsageError, match="nmpc.control_period = 0.0015 must be a multiple of dt"):
        simulate(scenario="line", controller="nmpc", overrides={**SHORT, "nmpc.control_period": 0.0015})


def _cli(*args, cwd=REPO):
    env = {**os.environ, "PYTHONPATH": str(REPO)}
    return subprocess.run([sys.executable, "-m", "toolbox", *args], capture_output=True, text=True, cwd=cwd,
                          env=env, timeout=300)


@pytest.mark.slow  # >= 1 s: finite differences / subprocesses / compiling C
def test_cli_simulate_writes_the_solver_record(tmp_path):
    out = tmp_path / "run"
    p = _cli("simulate", "--scenario", "line", "--controller", "nmpc-rti", "--set", "T=2",
             "--set", "friction.step.time=1", "--out", str(out))
    assert p.returncode == 0, p.stderr
    assert "solver: sqpmethod+qrqp (rti)" in p.stderr and "0 failed" in p.stderr
    doc = json.loads((out / "metrics.json").read_text())
    assert doc["solver"]["n_failed"] == 0 and doc["solver"]["n_solves"] == 41
    assert doc["settings"]["nmpc"]["N"] == 20
    bad = _cli("simulate", "--scenario", "line", "--controller", "nmpc", "--set", "nmpc.N=0",
               "--set", "nmpc.solver=snopt", "--set", "nmpc.tol=-1")
    assert bad.returncode == 2, bad.stderr
    for key in ("nmpc.N", "nmpc.solver", "nmpc.tol"):
        assert key in bad.stderr
    # the [nmpc] table of a scenario file: used when valid, every problem named when not
    base = (REPO / "toolbox" / "scenarios" / "line.toml").read_text()
    good = tmp_path / "good.toml"
    good.write_text(base + "\n[nmpc]\nN = 10\ncontrol_period = 0.1\n")
    out2 = tmp_path / "run2"
    p = _cli("simulate", "--scenario", str(good), "--controller", "nmpc", "--set", "T=2", "--set",
             "friction.step.time=1", "--out", str(out2))
    assert p.returncode == 0, p.stderr
    doc = json.loads((out2 / "metrics.json").read_text())
    assert doc["settings"]["nmpc"]["N"] == 10 and doc["solver"]["n_solves"] == 21
    assert doc["settings"]["control_period"] == 0.1
    broken = tmp_path / "broken.toml"
    broken.write_text(base + '\n[nmpc]\nN = -3\nsolver = "x"\nhorizon = 5\nq_speed = [1]\n')
    bad = _cli("simulate", "--scenario", str(broken), "--controller", "nmpc")
    assert bad.returncode == 2, bad.stderr
    for key in ("nmpc.N", "nmpc.solver", "nmpc.horizon", "nmpc.q_speed"):
        assert key in bad.stderr, key


@pytest.mark.slow  # >= 1 s: finite differences / subprocesses / compiling C
def test_codegen_exports_the_rti_solver_and_the_nlp_functions(tmp_path):
    import casadi as ca

    s = NMPCSettings()
    ocp = build_ocp("paper", s)
    x_meas = np.array([2.0, 1.0, 0.0, 0.0, 0.0])
    refs, lev = _problem(0.0, x_meas, np.zeros(2), s)
    p = ocp.pack_parameters(x_meas, refs, P_VEC, lev)
    args = dict(x0=ocp.initial_guess(x_meas), p=p, lbx=ocp.lbx, ubx=ocp.ubx, lbg=ocp.lbg, ubg=ocp.ubg)
    # nmpc-rti: the whole SQP step as C; compiled and called, it takes the in-process solver's step
    out = tmp_path / "rti"
    r = _cli("codegen", "--controller", "nmpc-rti", "--out", str(out))
    assert r.returncode == 0, r.stderr
    c_file = out / "paper_nmpc_rti_law.c"
    so = tmp_path / "rti.so"
    subprocess.run(["gcc", "-O0", "-fPIC", "-shared", str(c_file), "-o", str(so), "-lm"], check=True)
    ext = ca.external("nmpc_rti", str(so))
    mine = NMPCSolver(ocp, "rti").function(**args)
    theirs = ext(**args)
    np.testing.assert_allclose(np.asarray(theirs["x"]).ravel(), np.asarray(mine["x"]).ravel(), rtol=0, atol=1e-10)
    # nmpc: the solver does not export (said so); the NLP functions do, and they are the NumPy route's
    out = tmp_path / "nlp"
    r = _cli("codegen", "--controller", "nmpc", "--out", str(out))
    assert r.returncode == 0 and "not exported" in r.stderr, r.stderr
    readme = (out / "README.txt").read_text()
    assert "NOT exported" in readme and "fatrop" in readme
    from toolbox.design.nmpc import export_functions

    fns = {f.name(): f for f in export_functions("nmpc", "paper")[0]}
    w = np.random.default_rng(2).normal(size=ocp.n_w)
    np.testing.assert_allclose(np.asarray(fns["paper_nmpc_nlp_g"](w, p)).ravel(),
                               _constraints(w, x_meas, lev, s), atol=1e-10)
    np.testing.assert_allclose(float(fns["paper_nmpc_nlp_f"](w, p)), _cost(w, refs, s), rtol=1e-12)
    header = (out / "paper_nmpc_law.h").read_text()
    for name in fns:
        assert f"int {name}(" in header


def test_fatrop_falls_back_to_ipopt(monkeypatch):
    import casadi as ca

    ocp = build_ocp("paper", NMPCSettings())
    monkeypatch.setattr(ca, "has_nlpsol", lambda name: name != "fatrop")
    sv = NMPCSolver(ocp, "nlp")
    assert sv.solver == "ipopt" and "not available" in sv.note
    monkeypatch.undo()
    real = ca.nlpsol

    def broken(name, plugin, *args):
        if plugin == "fatrop":
            raise RuntimeError("Error in Function::Function for 'x'\nHPIPM: specified structure of A does not ...")
        return real(name, plugin, *args)

    monkeypatch.setattr(ca, "nlpsol", broken)
    sv = NMPCSolver(ocp, "nlp")
    assert sv.solver == "ipopt" and "did not build" in sv.note and "HPIPM" in sv.note
    x_meas = np.array([1.3, 1.9, 0.3, 0.2, 0.0])
    refs, lev = _problem(0.0, x_meas, np.zeros(2), NMPCSettings())
    out = sv.solve(ocp.pack_parameters(x_meas, refs, P_VEC, lev), ocp.initial_guess(x_meas))
    assert out.success and out.status == "Solve_Succeeded"


# --------------------------------------------------------------------------- issue 19: bounded solves


def _light_robot(tmp_path) -> str:
    """A user robot: examples/robots/pioneer.py with a light chassis and light wheels (nominal
    values changed in the file); the wheel radius and half track are set on the command line."""
    text = (REPO / "examples" / "robots" / "pioneer.py").read_text()
    new = text.replace('"I_b": 0.15', '"I_b": 0.01').replace('"m_w": 0.5', '"m_w": 0.1')
    assert new != text and new.count('"I_b": 0.01') == 1 and new.count('"m_w": 0.1') == 1
    path = tmp_path / "light_robot.py"
    path.write_text(new)
    return f"{path}:robot"


def test_prediction_substeps_follow_the_stiffness():
    # the paper model at rest: d(nudot)/d(nu) = -diag(f_v / m, f_w / I) / FRICTION_EPS scaled by its Mbar, Bbar;
    # the rate is the largest of f / (eps * inertia) for the levels given (here by hand for the paper's Mbar,
    # Mbar = diag(m, I), taud entering nudot as -Mbar^-1 taud)
    from toolbox.design.nmpc import MAX_SUBSTEPS, RK4_STEP_LIMIT, prediction_stiffness, stable_substeps
    rate = prediction_stiffness("paper", [P_VEC], [[0.3, 0.5]])
    assert rate == pytest.approx(max(0.3 / PARAMS["m"], 0.5 / PARAMS["I"]) / FRICTION_EPS, rel=1e-9)
    assert prediction_stiffness("paper", [P_VEC], [[0.0, 0.0]]) == pytest.approx(0.0, abs=1e-12)
    s = NMPCSettings()
    assert stable_substeps(s, 10.0) == 1  # h |lambda| = 0.5
    k = stable_substeps(s, 600.0)  # h |lambda| = 30: 15 sub-steps of 2.0
    assert k == 15 and s.control_period / k * 600.0 <= RK4_STEP_LIMIT
    assert stable_substeps(s.replace(substeps=20), 600.0) == 20  # never fewer than asked
    assert stable_substeps(s, float("inf")) == stable_substeps(s, 1e9) == MAX_SUBSTEPS + 1


@pytest.mark.slow  # a subprocess that builds a user robot's functions (~10-30 s)
def test_oracle_on_a_light_user_robot_is_bounded(tmp_path):
    # issue 19: a pioneer copy with a light chassis and light wheels on the line: the smoothed friction's slope
    # over the inertia at rest is ~630 1/s, one RK4 step of 0.05 s amplifies that mode by ~3e4 per period, and
    # fatrop's search direction never returned (> 400 s for 2 s).  Now the prediction takes the sub-steps its
    # stiffness needs and every solve is bounded.
    out = tmp_path / "run"
    args = ["simulate", "--scenario", "line", "--controller", "nmpc-oracle", "--model", _light_robot(tmp_path),
            "--dt", "0.05", "--set", "T=1", "--set", "friction.step.time=0.5", "--set", "params.r=0.3",
            "--set", "params.R=0.5", "--set", "nmpc.max_iter=30", "--out", str(out)]
    env = {**os.environ, "PYTHONPATH": str(REPO)}
    p = subprocess.run([sys.executable, "-m", "toolbox", *args], capture_output=True, text=True, cwd=REPO, env=env,
                       timeout=90)
    assert p.returncode == 0, p.stderr
    from toolbox.design.nmpc import RK4_STEP_LIMIT
    doc = json.loads((out / "metrics.json").read_text())
    summary = doc["settings"]["nmpc_solver"]
    assert summary["solver"] == "fatrop" and summary["max_iter"] == 30
    assert summary["n_solves"] == 21 and summary["time_limit_hits"] == 0
    k = doc["settings"]["nmpc"]["substeps"]
    assert summary["substeps"] == k > 1 and 0.05 / k * summary["stiffness_per_s"] <= RK4_STEP_LIMIT
    assert "sub-steps raised from 1" in summary["note"]
    from toolbox.sim.result import SimulationResult
    res = SimulationResult.from_npz(out / "result.npz")
    sv = res.solver
    # fatrop counts its initial point as iteration 0: a capped solve reports max_iter + 1
    assert sv["iterations"].size == 21 and sv["iterations"].max() <= 30 + 1
    assert sv["time_limit_hit"].size == 21 and not sv["time_limit_hit"].any()
    fb = np.array(sv["fallback"])
    assert np.array_equal(fb == "none", sv["success"])  # every failed step names its fallback
    assert set(fb) <= {"none", "previous-plan", "iterate", "zero"}
    assert np.all(np.isfinite(res.q)) and res.position_error[-1] < res.position_error[0]


def test_a_solve_past_the_wall_time_limit_is_recorded():
    # the wall-time limit is a safety net: a 1 ns limit is passed by every solve; IPOPT stops itself
    # (Maximum_WallTime_Exceeded: a failure, the fallback applies), and the hit is recorded
    s = NMPCSettings(N=5, solver="ipopt")
    ocp = build_ocp("paper", s)
    solver = NMPCSolver(ocp, "nlp", time_limit=1e-9)
    x = np.array([2.0, 1.0, 0.0, 0.0, 0.0])
    refs = np.array(load_scenario("line").reference.sample(0.05 * np.arange(s.N + 1)), float)
    out = solver.solve(ocp.pack_parameters(x, refs, P_VEC, [0.0, 0.0]), ocp.initial_guess(x))
    assert out.time_limit_hit and not out.success and out.status == "Maximum_WallTime_Exceeded"
    ok = NMPCSolver(ocp, "nlp").solve(ocp.pack_parameters(x, refs, P_VEC, [0.0, 0.0]), ocp.initial_guess(x))
    assert ok.success and not ok.time_limit_hit


def test_fatrop_past_the_wall_time_limit_continues_with_ipopt_and_records_it(monkeypatch):
    # a 1 ns limit: the first fatrop solve passes it (fatrop cannot stop itself): recorded, and the run
    # continues with IPOPT, which stops itself at the limit (a failure: the fallback is applied and named)
    import toolbox.sim.nmpc as SN
    monkeypatch.setattr(SN, "SOLVE_TIME_LIMIT", 1e-9)
    res = simulate(scenario="line", controller="nmpc", overrides={"T": 0.3, "dt": 0.01, "friction.step.time": 0.1})
    sv = res.solver
    assert sv["time_limit_hit"].all() and sv["status"][0].startswith("fatrop")
    assert sv["solver"] == "ipopt" and "IPOPT for the remaining steps" in sv["note"]
    assert set(sv["status"][1:]) == {"Maximum_WallTime_Exceeded"} and not sv["success"][1:].any()
    assert all(f != "none" for f in sv["fallback"][1:])
    assert res.settings["nmpc_solver"]["time_limit_hits"] == sv["success"].size
