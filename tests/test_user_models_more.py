"""User models (issue 14) in the commands that came last: ``bench``, ``fmu``, the LQR / pole-placement
gain design (``lqr-kinematic``'s design, ``linearize --gains-study``) and the wording of ``verify``.

The gain designs are checked against an independent computation: the posture error of the
Kanayama law, ``e = R(theta)^T (p_r - p)``, ``e3 = theta_r - theta``, differentiated numerically
along the robot's and the reference's own kinematics (the pose point of ``tool_point.py`` is a
distance ``p`` ahead of the axle, so its lateral speed is ``p omega``; the pioneer's pose point is
the axle midpoint), Jacobians by central differences, and ``scipy.linalg.solve_continuous_are``
for the LQR gain; nothing of :mod:`toolbox.design` or the derivation is used for the reference
values.
"""
from __future__ import annotations

import json
import re
from pathlib import Path

import fmpy
import numpy as np
import pytest
import scipy.linalg

from tests.conftest import run_cli
from toolbox.model.loader import resolve_model
from toolbox.model.scenario import load_scenario

ROOT = Path(__file__).resolve().parents[1]
PIONEER = f"{ROOT}/examples/robots/pioneer.py:robot"
TOOL = f"{ROOT}/examples/robots/tool_point.py:robot"
ROUTE = f"{ROOT}/examples/robots/tool_point_route.toml"


# --------------------------------------------------------------------------- independent error dynamics


def _error_rate(e, nu, v_r, w_r, offset, h=1e-6):
    """d e / dt of the posture error at ``e`` with the robot's speeds ``nu = (v, omega)`` and the
    reference moving at ``(v_r, w_r)``: the robot is put at a pose, the reference at the pose
    that gives ``e``, both moved by their kinematics for +-h, the error recomputed (central
    difference).  Robot pose point: ``xdot = v cos th - offset w sin th``, ``ydot = v sin th +
    offset w cos th`` (lateral speed ``offset * w``); the reference is a unicycle."""
    th0 = 0.3  # any heading: the error dynamics do not depend on it

    def poses(t):
        v, w = nu
        # the robot over a short time t: the integral of the pose point's velocity, the forward
        # part to O(t^3) (enough for a central difference), the lateral part offset * w exactly
        th = th0 + w * t
        x = v * t * np.cos(th0 + w * t / 2) + offset * (np.cos(th) - np.cos(th0))
        y = v * t * np.sin(th0 + w * t / 2) + offset * (np.sin(th) - np.sin(th0))
        c, s = np.cos(th0), np.sin(th0)
        xr0, yr0 = c * e[0] - s * e[1], s * e[0] + c * e[1]
        thr0 = th0 + e[2]
        thr = thr0 + w_r * t
        xr = xr0 + v_r * t * np.cos(thr0 + w_r * t / 2)
        yr = yr0 + v_r * t * np.sin(thr0 + w_r * t / 2)
        return (x, y, th), (xr, yr, thr)

    def err(t):
        (x, y, th), (xr, yr, thr) = poses(t)
        c, s = np.cos(th), np.sin(th)
        return np.array([c * (xr - x) + s * (yr - y), -s * (xr - x) + c * (yr - y), thr - th])

    return (err(h) - err(-h)) / (2 * h)


def _independent_linearisation(v_r, w_r, offset, h=1e-5):
    """(A0, B0) by central differences of :func:`_error_rate` at e = 0, nu = (v_r, w_r)."""
    nu_r = np.array([v_r, w_r])
    A = np.column_stack([(_error_rate(np.eye(3)[j] * h, nu_r, v_r, w_r, offset)
                          - _error_rate(-np.eye(3)[j] * h, nu_r, v_r, w_r, offset)) / (2 * h) for j in range(3)])
    B = np.column_stack([(_error_rate(np.zeros(3), nu_r + np.eye(2)[j] * h, v_r, w_r, offset)
                          - _error_rate(np.zeros(3), nu_r - np.eye(2)[j] * h, v_r, w_r, offset)) / (2 * h)
                         for j in range(2)])
    return A, B


def _independent_lqr_gains(v_r, w_r, offset):
    """k1, k2, k3 of the LQR gain (Q = I3, R = I2, scipy's CARE) projected on Kanayama's
    structure dnu = [[k1, 0, 0], [0, k2 v_r, k3 v_r]] e."""
    A, B = _independent_linearisation(v_r, w_r, offset)
    P = scipy.linalg.solve_continuous_are(A, B, np.eye(3), np.eye(2))
    K = -(B.T @ P)  # dnu = K e
    return K[0, 0], K[1, 1] / v_r, K[1, 2] / v_r


def _mean_operating_point(scn, n=721):
    """The reference's mean (v_r, omega_r) over the first lap, from its samples (as documented)."""
    lap = getattr(scn.reference, "lap_time", None)
    lap = lap() if callable(lap) else lap
    t = np.linspace(0.0, float(lap or scn.t_final), n)
    s = scn.reference.sample(t)
    return float(np.mean(s[:, 3])), float(np.mean(s[:, 4]))


def test_the_independent_error_dynamics_are_kanayamas():
    """The finite-difference route itself: at offset 0 it gives Kanayama's (20); an offset adds
    -offset to B0[1, 1] (the pose point's lateral speed)."""
    A, B = _independent_linearisation(0.7, 0.3, 0.0)
    np.testing.assert_allclose(A, [[0, 0.3, 0], [-0.3, 0, 0.7], [0, 0, 0]], atol=1e-6)
    np.testing.assert_allclose(B, [[-1, 0], [0, 0], [0, -1]], atol=1e-6)
    _, B = _independent_linearisation(0.7, 0.3, 0.2)
    assert B[1, 1] == pytest.approx(-0.2, abs=1e-6)


@pytest.mark.parametrize("p", [None, 0.3])
def test_lqr_gains_of_the_tool_point_robot_match_scipy(p):
    """lqr-kinematic's design for the tool-point robot (pose point p ahead of the axle): the
    model's own offset, not the paper's d (the route scenario has none), at p = 0.15 (the
    route's) and 0.3 (--set params.p=0.3)."""
    from toolbox.design.gains import kinematic_offset, lqr_kinematic_overrides, model_parameter_values

    handle = resolve_model(TOOL)
    scn = load_scenario(ROUTE)
    if p is not None:
        scn = scn.with_overrides({"params.p": p})
    offset = 0.15 if p is None else p
    assert kinematic_offset(handle, model_parameter_values(handle, scn)) == pytest.approx(offset, abs=1e-12)
    v_r, w_r = _mean_operating_point(scn)
    assert abs(w_r) > 0.1  # a turning design point: the offset enters the Riccati solution
    expected = _independent_lqr_gains(v_r, w_r, offset)
    got = lqr_kinematic_overrides(scn, model=handle)
    np.testing.assert_allclose([got["gains.k1"], got["gains.k2"], got["gains.k3"]], expected, rtol=1e-6)
    # the paper's d (0 in this scenario) would give other gains: the comparison can fail
    paper_d = _independent_lqr_gains(v_r, w_r, 0.0)
    assert abs(paper_d[2] - expected[2]) > 1e-2 * abs(expected[2])


@pytest.mark.slow
def test_lqr_gains_of_the_pioneer_match_scipy():
    """The pioneer's pose point is the axle midpoint (offset 0) whatever its mass centre: the
    kinematic design does not depend on a, m_b (on a circle, where omega_r != 0)."""
    from toolbox.design.gains import kinematic_offset, lqr_kinematic_overrides, model_parameter_values

    handle = resolve_model(PIONEER)
    scn = load_scenario("circle")
    assert kinematic_offset(handle, model_parameter_values(handle, scn)) == pytest.approx(0.0, abs=1e-12)
    v_r, w_r = _mean_operating_point(scn)
    got = lqr_kinematic_overrides(scn, model=handle)
    np.testing.assert_allclose([got["gains.k1"], got["gains.k2"], got["gains.k3"]],
                               _independent_lqr_gains(v_r, w_r, 0.0), rtol=1e-6)


@pytest.mark.slow
def test_gains_study_of_a_user_model(tmp_path):
    """linearize --gains-study --model: designs at the model's offset, K4 from the model's Mbar
    (diag(m_t, J) for the tool-point robot, by Newton-Euler: see tests/test_user_models.py), the
    simulations on the model, every run completes."""
    handle = resolve_model(TOOL)
    r = run_cli(["linearize", "--model", TOOL, "--scenario", ROUTE, "--samples", "2", "--lap-samples", "4",
                 "--gains-study", "--out", tmp_path])
    assert r.code == 0, r.stderr
    study = json.loads((tmp_path / "gains.json").read_text())
    assert study["model"] == handle
    scn = load_scenario(ROUTE)
    designs = study["designs"][scn.name]
    v_r, w_r = _mean_operating_point(scn)
    lqr = designs["lqr"]["gains"]
    np.testing.assert_allclose([lqr["k1"], lqr["k2"], lqr["k3"]], _independent_lqr_gains(v_r, w_r, 0.15), rtol=1e-6)
    assert designs["lqr"]["design_point"]["d"] == pytest.approx(0.15, abs=1e-12)
    m_t, J = scn.extra_params["m_t"], scn.extra_params["J"]  # the route's values (J = 0.1, nominal 0.08)
    np.testing.assert_allclose(designs["place+K4"]["velocity"]["Mbar"], [[m_t, 0], [0, J]], rtol=1e-9, atol=1e-12)
    assert {row["status"] for row in study["rows"]} == {"ok"}
    md = (tmp_path / "linearization.md").read_text()
    assert "m_t = 4" in md and "J = 0.1" in md and "p = 0.15" in md  # the model's own parameters


# --------------------------------------------------------------------------- bench and fmu


@pytest.mark.slow
def test_bench_runs_a_user_model(tmp_path):
    """bench --model: every route runs the tool-point robot on its route, and they agree."""
    handle = resolve_model(TOOL)
    r = run_cli(["bench", "--model", TOOL, "--scenario", ROUTE, "--repeats", "1", "--slow-repeats", "1",
                 "--batch-runs", "2", "--numpy-horizon", "0.2", "--pc-horizon", "0.2", "--no-profile", "--quiet",
                 "--out", tmp_path])
    assert r.code == 0, r.stderr
    doc = json.loads((tmp_path / "bench.json").read_text())
    assert doc["models"] == {"controller": handle, "plant": handle}
    assert doc["scenario"] == "tool-point-route" and doc["steps"] == 4000
    for route in ("compiled_batch", "numpy", "python_control"):
        assert doc["agreement"][route]["ok"], (route, doc["agreement"][route])
    assert doc["agreement"]["numpy"]["max_state_difference"] <= 1e-9


@pytest.mark.slow
def test_bench_routes_follow_the_model():
    """The numpy route of the bench with the tool-point robot is not the paper robot's: the
    comparison would fail if a route ignored --model (p = 0.15 m moves the pose point)."""
    from toolbox.studies.bench import NumpyLoop, compiled_states
    from toolbox.sim.simulate import simulate

    handle = resolve_model(TOOL)
    scn = load_scenario(ROUTE)
    n = 200
    user = NumpyLoop(scn, model=handle).run(n)
    ref = compiled_states(simulate(scenario=scn, controller="nn", robust="tanh", plant_model=handle,
                                   controller_model=handle, lyapunov=False))[: n + 1]
    np.testing.assert_allclose(user, ref, rtol=0, atol=1e-9)
    # the loop takes the model's own parameters: another offset p gives another trajectory
    other = NumpyLoop(scn.with_overrides({"params.p": 0.3}), model=handle).run(n)
    assert np.abs(other[:, :5] - ref[:, :5]).max() > 1e-4


@pytest.mark.slow
def test_fmu_of_a_user_model_reproduces_simulate(tmp_path):
    """fmu --model: the closed loop of the tool-point robot as an FMU, with the model's own
    parameters (the route's values), reproduces simulate's RK4 run (CVode, as tests/test_fmu.py)."""
    from fmpy.validation import validate_fmu

    from toolbox.sim.simulate import simulate

    handle = resolve_model(TOOL)
    r = run_cli(["fmu", "--scenario", ROUTE, "--controller", "nn", "--model", TOOL, "--set", "T=2",
                 "--out", tmp_path])
    assert r.code == 0, r.stderr
    doc = json.loads((tmp_path / "fmu.json").read_text())
    assert doc["settings"]["plant_model"] == doc["settings"]["controller_model"] == handle
    scn = load_scenario(ROUTE)
    for name in ("plant.fmu", "closed_loop.fmu"):
        assert validate_fmu(str(tmp_path / name)) == [], name
        md = fmpy.read_model_description(str(tmp_path / name))
        params = {v.name: float(v.start) for v in md.modelVariables if v.causality == "parameter"}
        for key in ("m_t", "J", "p"):  # the model's own parameters, with the scenario's values
            assert params[key] == scn.extra_params[key], (name, key)
    ref = simulate(scenario=scn, controller="nn", robust="tanh", plant_model=handle, controller_model=handle,
                   overrides={"T": 2.0})
    dt = ref.settings["dt"]
    res = fmpy.simulate_fmu(str(tmp_path / "closed_loop.fmu"), output_interval=dt, relative_tolerance=1e-10,
                            output=["pose.x", "pose.y", "pose.theta", "speed.v", "speed.omega"])
    assert len(res) == len(ref.t)
    pose = np.column_stack([res["pose.x"], res["pose.y"], res["pose.theta"]])
    np.testing.assert_allclose(pose, ref.q, rtol=0, atol=1e-6)
    # speeds: the route's dt = 2 ms (twice the paper scenarios') and its fast initial turn: RK4's own
    # error in omega is ~1.2e-5 there (measured), so the speeds are compared at 5e-5
    np.testing.assert_allclose(np.column_stack([res["speed.v"], res["speed.omega"]]), ref.nu, rtol=0, atol=5e-5)
    # the comparison can fail: the model's own parameter J + 1 % moves the pose far beyond 1e-6
    moved = fmpy.simulate_fmu(str(tmp_path / "closed_loop.fmu"), output_interval=dt, relative_tolerance=1e-10,
                              start_values={"J": 1.01 * scn.extra_params["J"]},
                              output=["pose.x", "pose.y", "pose.theta"])
    assert np.abs(np.column_stack([moved["pose.x"], moved["pose.y"], moved["pose.theta"]]) - ref.q).max() > 1e-5


@pytest.mark.parametrize("argv", [
    ["bench", "--scenario", "line", "--no-profile"],
    ["fmu", "--scenario", "circle", "--controller", "nn"],
    ["linearize", "--scenario", "line"],
])
def test_bad_model_references_exit_2_naming_the_problem(tmp_path, argv):
    missing = f"{ROOT}/examples/robots/no_such_robot.py:robot"
    r = run_cli([*argv, "--model", missing, "--out", tmp_path / "out"])
    assert r.code == 2, r.stderr
    assert "--model" in r.stderr and "no_such_robot.py" in r.stderr and "not found" in r.stderr
    r = run_cli([*argv, "--model", f"{ROOT}/examples/robots/pioneer.py:no_factory", "--out", tmp_path / "out"])
    assert r.code == 2, r.stderr
    assert "no function 'no_factory'" in r.stderr and "robot" in r.stderr
    r = run_cli([*argv, "--model", "no-such-model", "--out", tmp_path / "out"])
    assert r.code == 2, r.stderr
    assert "unknown model 'no-such-model'" in r.stderr
    assert not (tmp_path / "out").exists() or not any((tmp_path / "out").iterdir())


def test_bench_and_fmu_name_both_bad_model_flags_at_once(tmp_path):
    r = run_cli(["bench", "--plant-model", "nope-a", "--controller-model", "nope-b", "--out", tmp_path])
    assert r.code == 2
    assert "--plant-model: unknown model 'nope-a'" in r.stderr
    assert "--controller-model: unknown model 'nope-b'" in r.stderr
    r = run_cli(["fmu", "--scenario", "circle", "--controller", "nn", "--plant-model", "nope-a",
                 "--set", "plant_model=paper", "--out", tmp_path])
    assert r.code == 2
    assert "--plant-model: unknown model 'nope-a'" in r.stderr


# --------------------------------------------------------------------------- verify's wording


@pytest.mark.slow
def test_verify_report_speaks_of_the_pioneers_parameters(tmp_path):
    """verify --model pioneer: the report names the pioneer's own left-over term of L_dot (in
    a m_b - l_c m_c: the first mass moment off the axle) and its parameters; no check is
    labelled with the paper's d, whose value would not enter this model."""
    import sympy as sp

    handle = resolve_model(PIONEER)
    r = run_cli(["verify", "--model", PIONEER, "--scenario", "line", "--samples", "200", "--starts", "1",
                 "--controller", "nn", "--no-figures", "--quiet", "--out", tmp_path])
    assert r.code == 0, r.stderr
    md = (tmp_path / "verify.md").read_text()
    data = json.loads((tmp_path / "verify.json").read_text())
    lo = data["leftover"]
    assert lo["model"] == handle and lo["model_name"] == "pioneer" and not lo["zero"]
    assert set(lo["parameters"]) == {"a", "m_b", "l_c", "m_c"}
    # the factored form shown is the derived expression, and it has the factor (a m_b - l_c m_c)
    a, m_b, l_c, m_c = sp.symbols("a m_b l_c m_c")
    factored, expanded = sp.sympify(lo["factored"]), sp.sympify(lo["expression"])
    assert sp.expand(factored - expanded) == 0
    assert sp.simplify(sp.cancel(expanded / (a * m_b - l_c * m_c))).is_polynomial(a, m_b, l_c, m_c)
    assert sp.expand(expanded.subs(a, l_c * m_c / m_b)) == 0
    assert "## Left-over of L_dot for model pioneer" in md
    assert lo["factored"] in md
    assert "in `m_b`, `a`, `m_c`, `l_c`" in md
    head = md.split("## Region", 1)[0]
    assert "For model `pioneer`, L_dot of the derived law keeps a left-over term" in head
    # the paper's symbols are not used for this robot
    assert not re.search(r"(?<!\w)d = 0", md)  # (b_d = 0.8 is the disturbance bound)
    assert "m, I, R, r" not in md
    assert "gains and m_b, I_b, a, m_w, I_s, I_d, m_c, l_c, R, r from scenario `line`" in md
    assert "the paper's" not in md.lower().replace("the paper's robot", "")
    assert "derived law, pioneer's parameters" in md
    assert "## Along the trajectories" in md and "(#along-the-trajectories)" in md
    checks = {c["condition"]["label"]: c for c in data["checks"]}
    nn = checks["derived law, pioneer's parameters"]
    assert "not zero" in nn["condition"]["expected"]
    if nn["backed_by"] is not None:  # a verified verdict: never backed by the paper's proof here
        assert nn["backed_by"]["symbolic"] is False
        assert any("left-over of L_dot for model" in reason for reason in nn["backed_by"]["reasons"])
def test_lqr_kinematic_simulates_with_the_models_own_design():
    from toolbox.sim.simulate import simulate

    handle = resolve_model(TOOL)
    scn = load_scenario(ROUTE).with_overrides({"T": 2.0})
    v_r, w_r = _mean_operating_point(scn)
    res = simulate(scenario=scn, controller="lqr-kinematic", plant_model=handle, controller_model=handle)
    g = res.settings["gains"]
    np.testing.assert_allclose([g["k1"], g["k2"], g["k3"]], _independent_lqr_gains(v_r, w_r, 0.15), rtol=1e-6)
