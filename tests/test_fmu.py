"""``python -m toolbox fmu``: the plant and the closed loop as FMI 3.0 Model Exchange FMUs, loaded and
simulated with FMPy and compared with ``toolbox.simulate``.

Tolerances, from the integrators.  ``simulate`` integrates the closed loop with classical RK4 at
``dt = 1 ms`` (local error O(dt^5), global O(T dt^4): ~1e-11 for these smooth loops, whose
fastest time constant is ~0.1 s); FMPy integrates the FMU with CVode (variable-order BDF, error
control at ``rtol = 1e-10``; its global error is a few times rtol times the solution's scale, a few
1e-9 here) and reads the outputs at the same grid.  The reference inside the FMU is a cubic
B-spline through the scenario's samples at ``t_k`` (exact at the knots, ~1e-14 between them).
Measured differences: pose <= 5e-9, speeds <= 2e-8, weights <= 1e-8 (line without friction,
circle; nn with the tanh robust term).  The bound :data:`CLOSED_LOOP_ATOL` = 1e-6 leaves a margin
of ~100 over that and is still ~800 times smaller than what a 1 % change of the gain k1 does to
the circle's pose (7.8e-4; checked: :func:`test_a_parameter_of_the_fmu_changes_the_trajectory`).

The plant FMU driven by the torques a ``simulate`` run records reproduces that run's pose within
:data:`PLANT_ATOL` = 1e-5 (measured 1.8e-6 on the circle): the recorded torque of a step is the RK4
weighted mean ``(tau1 + 2 tau2 + 2 tau3 + tau4) / 6``, held constant over the step in the input
table (a step input at every ``t_k``), while RK4 applied the four stage torques inside the step;
the velocity increment of a step is the same to high order, the position sees the torque's
variation within the step (O(dt^2) per unit time), largest in the initial transient.
"""
from __future__ import annotations

import hashlib
import json

import fmpy
import numpy as np
import pytest
from fmpy.validation import validate_fmu

from toolbox.codegen.fmu import INCLUDE_ENV
from toolbox.sim.simulate import simulate

CLOSED_LOOP_ATOL = 1e-6
PLANT_ATOL = 1e-5
RTOL = 1e-10
#: scenario -> overrides that make it exportable (the line's Coulomb friction is refused)
CASES = {"line": {"friction": None}, "circle": {}}


def _sets(overrides: dict) -> list[str]:
    out = []
    for key, value in overrides.items():
        out += ["--set", f"{key}={json.dumps(value)}"]
    return out


@pytest.fixture(scope="module")
def exported(tmp_path_factory):
    """scenario -> the --out folder of ``fmu --controller nn`` (the robust term defaults to tanh); a
    user's file is put there first."""
    from tests.conftest import run_cli

    out = {}
    for scenario, overrides in CASES.items():
        d = tmp_path_factory.mktemp(f"fmu-{scenario}")
        (d / "notes.txt").write_text("mine\n")
        run = run_cli(["fmu", "--scenario", scenario, "--controller", "nn", *_sets(overrides), "--out", d])
        assert run.code == 0, run.stderr
        (d / "run.log").write_text(f"STDOUT\n{run.stdout}STDERR\n{run.stderr}")  # for the NOTE test below
        out[scenario] = d
    return out


@pytest.fixture(scope="module")
def reference_runs():
    return {s: simulate(scenario=s, controller="nn", robust="tanh", overrides=o or None) for s, o in CASES.items()}


# ------------------------------------------------------------------------------------ the files

@pytest.mark.slow
def test_the_command_writes_its_three_files_and_keeps_the_users(exported):
    for scenario, d in exported.items():
        assert sorted(p.name for p in d.iterdir()) == ["closed_loop.fmu", "fmu.json", "notes.txt", "plant.fmu",
                                                       "run.log"]
        assert (d / "notes.txt").read_text() == "mine\n"
        doc = json.loads((d / "fmu.json").read_text())
        assert doc["scenario"] == scenario and doc["controller"] == "nn"
        assert doc["settings"]["robust"] == "tanh"
        for kind, name in (("plant", "plant.fmu"), ("closed_loop", "closed_loop.fmu")):
            entry = doc["fmus"][kind]
            assert entry["file"] == name
            assert entry["sha256"] == hashlib.sha256((d / name).read_bytes()).hexdigest()


@pytest.mark.slow
def test_the_tanh_default_is_said_loudly_and_recorded(exported, tmp_path):
    """Without --set robust the export is robust = 'tanh', not simulate()'s default 'sign': the command
    says so on stdout and stderr and fmu.json records it; with --set robust=tanh nothing was changed."""
    from toolbox.sim.options import DEFAULTS

    assert DEFAULTS["robust"] == "sign"  # what simulate() does without the option
    for d in exported.values():
        log = (d / "run.log").read_text()
        out, err = log.split("STDERR\n")
        for stream in (out, err):
            assert "NOTE:" in stream and "'tanh'" in stream and "'sign'" in stream
        doc = json.loads((d / "fmu.json").read_text())
        assert [(c["setting"], c["simulate_default"], c["exported"]) for c in doc["changed_settings"]] == [
            ("robust", "sign", "tanh")]
        assert doc["settings"]["robust"] == "tanh"
    from tests.conftest import run_cli

    run = run_cli(["fmu", "--scenario", "circle", "--controller", "nn", "--set", "robust=tanh", "--set", "T=0.1",
                   "--out", tmp_path])
    assert run.code == 0, run.stderr
    assert "NOTE:" not in run.stdout + run.stderr
    assert json.loads((tmp_path / "fmu.json").read_text())["changed_settings"] == []


@pytest.mark.slow
@pytest.mark.parametrize("scenario", list(CASES))
def test_model_descriptions_are_fmi3_model_exchange_with_the_scenarios_values(exported, scenario):
    from toolbox.model.scenario import load_scenario

    scn = load_scenario(scenario)
    init = scn.initial
    for name in ("plant.fmu", "closed_loop.fmu"):
        path = str(exported[scenario] / name)
        assert validate_fmu(path) == [], name  # the full validation (XML schema, names, structure)
        md = fmpy.read_model_description(path)
        assert md.fmiVersion == "3.0"
        assert md.modelExchange is not None and md.coSimulation is None
        var = {v.name: v for v in md.modelVariables}
        states = {v.derivative.name for v in md.modelVariables if v.derivative is not None}
        expected = {"x": init.x, "y": init.y, "theta": init.theta, "v": init.v, "omega": init.omega}
        if name == "closed_loop.fmu":
            expected.update({"W1": 0.0, "W2": 0.0, "W3": 0.0})
        assert set(states) == set(expected), name
        for s, value in expected.items():
            assert var[s].initial == "exact" and float(var[s].start) == value, (name, s)
        params = {v.name: float(v.start) for v in md.modelVariables if v.causality == "parameter"}
        p = scn.params
        assert {k: params[k] for k in ("m", "I", "d", "R", "r")} == {"m": p.m, "I": p.I, "d": p.d, "R": p.R,
                                                                     "r": p.r}
        outputs = [v.name for v in md.modelVariables if v.causality == "output"]
        assert outputs[:5] == ["pose.x", "pose.y", "pose.theta", "speed.v", "speed.omega"]
        inputs = [v.name for v in md.modelVariables if v.causality == "input"]
        if name == "plant.fmu":
            assert inputs == ["tau_r", "tau_l"]
        else:
            assert inputs == []
            g = scn.gains
            assert {k: params[k] for k in ("k1", "k2", "k3", "k4_1", "k4_2", "kd_1", "kd_2", "epsilon")} == {
                "k1": g.k1, "k2": g.k2, "k3": g.k3, "k4_1": g.K4[0], "k4_2": g.K4[1], "kd_1": g.kd[0],
                "kd_2": g.kd[1], "epsilon": 0.05}
            assert [params[f"gamma_{i}"] for i in (1, 2, 3)] == list(g.Gamma)
            # the nn law uses only d, R, r of its nominal model (the network learns the mass terms)
            assert sorted(k for k in params if k.startswith("nominal.")) == ["nominal.R", "nominal.d", "nominal.r"]
            assert "torque.tau_r" in outputs and "reference.x_r" in outputs


# ------------------------------------------------------------------------------------ numbers

def _pose(r) -> np.ndarray:
    return np.column_stack([r["pose.x"], r["pose.y"], r["pose.theta"]])


@pytest.mark.slow
@pytest.mark.parametrize("scenario", list(CASES))
def test_closed_loop_fmu_reproduces_simulate(exported, reference_runs, scenario):
    """CVode (rtol 1e-10) on the closed-loop FMU vs simulate()'s RK4 at dt: see the module docstring."""
    ref = reference_runs[scenario]
    dt = ref.settings["dt"]
    r = fmpy.simulate_fmu(str(exported[scenario] / "closed_loop.fmu"), output_interval=dt, relative_tolerance=RTOL,
                          output=["pose.x", "pose.y", "pose.theta", "speed.v", "speed.omega", "W1", "W2", "W3",
                                  "torque.tau_r", "torque.tau_l"])
    assert len(r) == len(ref.t)
    np.testing.assert_allclose(r["time"], ref.t, rtol=0, atol=1e-12)
    np.testing.assert_allclose(_pose(r), ref.q, rtol=0, atol=CLOSED_LOOP_ATOL)
    np.testing.assert_allclose(np.column_stack([r["speed.v"], r["speed.omega"]]), ref.nu, rtol=0,
                               atol=CLOSED_LOOP_ATOL)
    np.testing.assert_allclose(np.column_stack([r["W1"], r["W2"], r["W3"]]), ref.W, rtol=0, atol=CLOSED_LOOP_ATOL)
    # torques: the FMU's at t_k against the run's step means, which differ by O(dt |dtau/dt|): a loose check
    tau = np.column_stack([r["torque.tau_r"], r["torque.tau_l"]])[:-1]
    scale = np.abs(ref.tau).max()
    assert np.abs(tau - ref.tau)[100:].max() < 1e-2 * scale


@pytest.mark.slow
def test_a_parameter_of_the_fmu_changes_the_trajectory(exported, reference_runs):
    """The comparison above can fail: k1 + 1 % moves the pose by 7.8e-4, far beyond CLOSED_LOOP_ATOL."""
    ref = reference_runs["circle"]
    r = fmpy.simulate_fmu(str(exported["circle"] / "closed_loop.fmu"), output_interval=ref.settings["dt"],
                          relative_tolerance=RTOL, start_values={"k1": 1.01}, output=["pose.x", "pose.y", "pose.theta"])
    assert np.abs(_pose(r) - ref.q).max() > 100 * CLOSED_LOOP_ATOL


@pytest.mark.slow
def test_plant_fmu_driven_by_recorded_torques_reproduces_the_run(exported, reference_runs):
    """The torques of a simulate() run as a piecewise-constant input table (a step at every t_k):
    the plant FMU's pose matches the run's within PLANT_ATOL (see the module docstring)."""
    ref = reference_runs["circle"]
    t, tau = ref.t, ref.tau
    times = np.repeat(t, 2)[1:-1]  # [t0, t1, t1, t2, t2, ...]: tau[k] on [t_k, t_k+1)
    values = np.repeat(tau, 2, axis=0)
    signals = np.zeros(times.size, dtype=[("time", float), ("tau_r", float), ("tau_l", float)])
    signals["time"], signals["tau_r"], signals["tau_l"] = times, values[:, 0], values[:, 1]
    r = fmpy.simulate_fmu(str(exported["circle"] / "plant.fmu"), input=signals, output_interval=ref.settings["dt"],
                          relative_tolerance=RTOL, record_events=False)
    assert len(r) == len(t)
    np.testing.assert_allclose(_pose(r), ref.q, rtol=0, atol=PLANT_ATOL)
    np.testing.assert_allclose(np.column_stack([r["speed.v"], r["speed.omega"]]), ref.nu, rtol=0, atol=PLANT_ATOL)


@pytest.mark.slow
def test_a_fixed_step_solver_runs_the_fmu(exported, reference_runs):
    """Without an event indicator CasADi's fmi3GetEventIndicators returns fatal and FMPy's fixed-step
    Euler fails; the never-crossing indicator lets it run (explicit Euler at h = 1e-4 over 1 s:
    error O(h) ~ 1e-4, checked against 1e-2)."""
    ref = reference_runs["circle"]
    r = fmpy.simulate_fmu(str(exported["circle"] / "closed_loop.fmu"), solver="Euler", step_size=1e-4,
                          output_interval=1e-3, stop_time=1.0, output=["pose.x", "pose.y", "pose.theta"])
    n = len(r)
    assert n == 1001
    assert np.abs(_pose(r) - ref.q[:n]).max() < 1e-2


# ------------------------------------------------------------------------------------ refusals

def test_discontinuous_and_sampled_features_are_refused_with_reasons(run_cli, tmp_path):
    out = tmp_path / "out"
    run = run_cli(["fmu", "--scenario", "line", "--controller", "nn", "--set", "robust=sign", "--out", out])
    assert run.code == 2, run.stderr
    assert "robust = 'sign'" in run.stderr and "chatters" in run.stderr
    assert "Coulomb friction" in run.stderr and "friction=null" in run.stderr
    assert "fmu --controller-only" in run.stderr  # where these settings do export
    assert "Traceback" not in run.stderr
    run = run_cli(["fmu", "--scenario", "ellipse", "--controller", "kinematic", "--set", "control_period=0.01",
                   "--set", 'noise={"std_pose": 0.01}', "--out", out])
    assert run.code == 2, run.stderr
    for words in ("zero-order hold", "measurement noise", "drops a payload", "time event"):
        assert words in run.stderr, words
    assert not out.exists()  # nothing built, nothing written


def test_out_and_controller_are_checked_before_building(run_cli, tmp_path):
    target = tmp_path / "a-file"
    target.write_text("keep")
    run = run_cli(["fmu", "--scenario", "circle", "--controller", "nosuch", "--out", target])
    assert run.code == 2
    assert "is an existing file" in run.stderr and "unknown controller 'nosuch'" in run.stderr
    assert target.read_text() == "keep"
    run = run_cli(["fmu", "--scenario", "circle", "--controller", "nn", "--set", "oops", "--set", "gains.k1=-1",
                   "--out", target])
    assert run.code == 2
    for part in ("'oops'", "gains.k1", "is an existing file"):  # every problem at once
        assert part in run.stderr, part


def test_missing_fmi3_headers_are_a_usage_error_saying_how_to_get_them(run_cli, tmp_path, monkeypatch):
    empty = tmp_path / "no-headers"
    empty.mkdir()
    monkeypatch.setenv(INCLUDE_ENV, str(empty))
    out = tmp_path / "out"
    run = run_cli(["fmu", "--scenario", "circle", "--controller", "nn", "--out", out])
    assert run.code == 2, run.stderr
    assert "fmi3Functions.h" in run.stderr and "nhbot[fmu]" in run.stderr
    assert not out.exists()


def test_the_fmu_models_share_the_simulators_bound_constants():
    """The closed-loop model's starts are simulate()'s constants (same binding), also for overrides."""
    from toolbox.sim.fmu import closed_loop_model

    model = closed_loop_model(scenario="circle", controller="computed-torque", overrides={"gains.k2": 4.0},
                              plant_params={"m": 12.0})
    params = {v.name: v.start for v in model.parameters}
    assert params["k2"] == 4.0 and params["m"] == 12.0 and params["nominal.m"] == 10.0
    assert "epsilon" not in params and "gamma_1" not in params  # not used by computed torque
    assert [v.name for v in model.states] == ["x", "y", "theta", "v", "omega"]


@pytest.mark.slow
def test_a_saturated_loop_exports_its_torque_limit(tmp_path):
    """With an active torque limit (0.5 N m on the circle; the run's torques reach 0.88) the limit is an
    FMU parameter and the clipped loop (a kink, no jump) still agrees with simulate() within
    CLOSED_LOOP_ATOL (measured 9e-9)."""
    from toolbox.codegen.fmu import build_fmu
    from toolbox.sim.fmu import closed_loop_model

    over = {"torque_limit": 0.5}
    model = closed_loop_model(scenario="circle", controller="nn", robust="tanh", overrides=over)
    assert {v.name: v.start for v in model.parameters}["torque_limit"] == 0.5
    path = tmp_path / "cl.fmu"
    path.write_bytes(build_fmu(model))
    ref = simulate(scenario="circle", controller="nn", robust="tanh", overrides=over)
    assert np.abs(ref.tau).max() == pytest.approx(0.5)
    r = fmpy.simulate_fmu(str(path), output_interval=ref.settings["dt"], relative_tolerance=RTOL,
                          output=["pose.x", "pose.y", "pose.theta"])
    np.testing.assert_allclose(_pose(r), ref.q, rtol=0, atol=CLOSED_LOOP_ATOL)


# ------------------------------------------------------------------------------------ fierro-lewis

@pytest.mark.slow
def test_fierro_lewis_closed_loop_fmu_reproduces_simulate(tmp_path):
    """fierro-lewis (n_h = 3 to keep the build small): its weights W, V are states started at the
    [fierro_lewis] table's initial weights (checked against NumPy's seeded draw), its settings are
    parameters, and CVode on the FMU reproduces simulate()'s RK4 within CLOSED_LOOP_ATOL (measured on
    the default n_h = 10 line: pose 6e-10, weights 1.5e-8); a 10 % change of the tuning gain F_1 moves
    the weights far beyond it (so the comparison can fail)."""
    from tests.conftest import run_cli

    over = {"friction": None, "fierro_lewis.n_h": 3, "fierro_lewis.V0_seed": 7, "fierro_lewis.F": 20.0,
            "T": 5.0}
    n_h = 3
    run = run_cli(["fmu", "--scenario", "line", "--controller", "fierro-lewis", *_sets(over), "--out", tmp_path])
    assert run.code == 0, run.stderr
    path = str(tmp_path / "closed_loop.fmu")
    assert validate_fmu(path) == []
    md = fmpy.read_model_description(path)
    var = {v.name: v for v in md.modelVariables}
    w_names = [f"W_{i}_{j}" for i in range(1, n_h + 1) for j in (1, 2)]
    v_names = [f"V_{i}_{j}" for i in range(1, 8) for j in range(1, n_h + 1)]
    states = [v.derivative.name for v in md.modelVariables if v.derivative is not None]
    assert states == ["x", "y", "theta", "v", "omega", *w_names, *v_names]
    V0 = np.random.default_rng(7).uniform(-1.0, 1.0, size=(7, n_h))  # V(0) of the table: seeded, row-major
    assert [float(var[n].start) for n in w_names] == [0.0] * (2 * n_h)
    np.testing.assert_array_equal([float(var[n].start) for n in v_names], V0.reshape(-1))
    params = {v.name: float(v.start) for v in md.modelVariables if v.causality == "parameter"}
    fl = {k: v for k, v in params.items() if k.startswith("fierro_lewis.")}
    expected = {"fierro_lewis.K_Z": 0.1, "fierro_lewis.Z_B": 10.0, "fierro_lewis.kappa_e": 0.1,
                "fierro_lewis.kappa": 0.0, **{f"fierro_lewis.F_{j}": 20.0 for j in range(1, n_h + 1)},
                **{f"fierro_lewis.G_{j}": 10.0 for j in range(1, 8)}}
    assert fl == expected  # the [fierro_lewis] table's defaults, F overridden
    assert "gamma_1" not in params  # the nn learning rates do not apply
    ref = simulate(scenario="line", controller="fierro-lewis", overrides=over)
    assert ref.W.shape[1] == 9 * n_h
    out = ["pose.x", "pose.y", "pose.theta", "speed.v", "speed.omega", *w_names, *v_names]
    r = fmpy.simulate_fmu(path, output_interval=ref.settings["dt"], relative_tolerance=RTOL, output=out)
    assert len(r) == len(ref.t)
    np.testing.assert_allclose(_pose(r), ref.q, rtol=0, atol=CLOSED_LOOP_ATOL)
    np.testing.assert_allclose(np.column_stack([r["speed.v"], r["speed.omega"]]), ref.nu, rtol=0,
                               atol=CLOSED_LOOP_ATOL)
    W = np.column_stack([r[n] for n in w_names + v_names])
    assert np.abs(ref.W - ref.W[0]).max() > 1e3 * CLOSED_LOOP_ATOL  # the weights do move
    np.testing.assert_allclose(W, ref.W, rtol=0, atol=CLOSED_LOOP_ATOL)
    r2 = fmpy.simulate_fmu(path, output_interval=ref.settings["dt"], relative_tolerance=RTOL,
                           start_values={"fierro_lewis.F_1": 22.0}, output=w_names)
    assert np.abs(np.column_stack([r2[n] for n in w_names]) - ref.W[:, :2 * n_h]).max() > 100 * CLOSED_LOOP_ATOL
