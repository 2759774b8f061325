"""``python -m toolbox fmu --controller-only``: the sampled controller as an FMI 3.0 Co-Simulation FMU,
loaded with FMPy and compared with ``toolbox.simulate(control_period=Tc)`` and the step-wise controller.

The FMU runs the C controller of ``codegen --controller NAME --scenario S`` (the simulator's law,
constants and reference samples), so its commands are the simulator's to round-off.  Closed here
around an independent NumPy plant (the paper's robot at d = 0, RK4 over dt with the torque held,
written by hand as in ``examples/own_plant.py``) the trajectory agrees with ``simulate`` to
round-off of the plant's other order of operations (measured <= 2e-15 over 0.5 s): bound
:data:`LOOP_ATOL` = 1e-11.  FMPy's own co-simulation master (``simulate_fmu``) driving it with
constant inputs gives the step-wise controller's commands for those inputs (measured: equal):
bound :data:`STEP_ATOL` = 1e-12.  The case is the line with its Coulomb friction, a friction step
and ``robust = 'sign'``: what the Model Exchange export refuses.
"""
from __future__ import annotations

import json
import shutil
import zipfile

import fmpy
import numpy as np
import pytest
from fmpy.fmi3 import FMU3Slave
from fmpy.validation import validate_fmu

from tests.conftest import run_cli
from toolbox.sim.simulate import simulate
from toolbox.sim.stepwise import make_controller

pytestmark = pytest.mark.skipif(shutil.which("gcc") is None, reason="needs gcc")

LOOP_ATOL = 1e-11
STEP_ATOL = 1e-12
SCENARIO, PERIOD = "line", 0.01
OVER = {"T": 0.5, "friction.step.time": 0.25}


@pytest.fixture(scope="module")
def exported(tmp_path_factory):
    d = tmp_path_factory.mktemp("fmu-ctl")
    (d / "notes.txt").write_text("mine\n")
    sets = [a for k, v in OVER.items() for a in ("--set", f"{k}={v!r}")]
    run = run_cli(["fmu", "--controller-only", "--scenario", SCENARIO, "--controller", "nn", *sets,
                   "--set", f"control_period={PERIOD!r}", "--out", d])
    assert run.code == 0, run.stderr
    assert "NOTE:" not in run.stdout + run.stderr  # nothing changed: simulate's settings
    return d


@pytest.mark.slow
def test_the_fmu_is_a_valid_fmi3_co_simulation_fmu_with_its_index(exported):
    assert sorted(p.name for p in exported.iterdir()) == ["controller.fmu", "fmu.json", "notes.txt"]
    path = exported / "controller.fmu"
    assert validate_fmu(str(path)) == []
    md = fmpy.read_model_description(str(path))
    assert md.fmiVersion == "3.0" and md.coSimulation is not None and md.modelExchange is None
    assert md.defaultExperiment.stepSize == str(PERIOD) or float(md.defaultExperiment.stepSize) == PERIOD
    causal = {v.name: v.causality for v in md.modelVariables}
    assert [n for n, c in causal.items() if c == "input"] == ["x", "y", "theta", "v", "omega"]
    assert [n for n, c in causal.items() if c == "output"] == ["tau_r", "tau_l"]
    assert [n for n, c in causal.items() if c == "local"] == ["W_1", "W_2", "W_3"]
    doc = json.loads((exported / "fmu.json").read_text())
    assert doc["fmi"] == "3.0 Co-Simulation" and doc["settings"]["robust"] == "sign"
    assert doc["changed_settings"] == [] and doc["control_period"] == PERIOD
    with zipfile.ZipFile(path) as z:
        assert any(n.startswith("sources/") and n.endswith("_fmi3.c") for n in z.namelist())


def _rhs(x, tau, p, friction):
    """The paper's robot at d = 0 (p: m, I, R, r), by hand."""
    _, _, th, v, w = x
    m, inertia, R, r = p
    return np.array([v * np.cos(th), v * np.sin(th), w,
                     ((tau[0] + tau[1]) / r - friction[0] * np.sign(v)) / m,
                     (R * (tau[0] - tau[1]) / r - friction[1] * np.sign(w)) / inertia])


@pytest.mark.slow
def test_the_fmu_in_a_loop_around_a_numpy_plant_reproduces_simulate(exported, tmp_path):
    res = simulate(scenario=SCENARIO, controller="nn", overrides=OVER, control_period=PERIOD)
    scn = make_controller("nn", scenario=SCENARIO, overrides=OVER, control_period=PERIOD).scenario
    prm, fr = scn.params, scn.friction
    assert prm.d == 0 and fr is not None and fr.step is not None
    path = exported / "controller.fmu"
    md = fmpy.read_model_description(str(path))
    vr = {v.name: v.valueReference for v in md.modelVariables}
    unzip = fmpy.extract(str(path), str(tmp_path / "unzipped"))
    fmu = FMU3Slave(guid=md.guid, unzipDirectory=unzip, modelIdentifier=md.coSimulation.modelIdentifier,
                    instanceName="ctl")
    fmu.instantiate()
    fmu.enterInitializationMode(startTime=0.0)
    fmu.exitInitializationMode()
    dt, n, H = scn.dt, scn.n_steps, round(PERIOD / scn.dt)
    x = np.array([scn.initial.x, scn.initial.y, scn.initial.theta, scn.initial.v, scn.initial.omega])
    X, W_at = [x], {}
    ins = [vr[k] for k in ("x", "y", "theta", "v", "omega")]
    outs = [vr["tau_r"], vr["tau_l"]]
    Wvr = [vr["W_1"], vr["W_2"], vr["W_3"]]
    tau = np.zeros(2)
    k_fr = scn.step_index(fr.step.time)
    for k in range(n):
        if k % H == 0:
            fmu.setFloat64(ins, list(x))
            tau = np.array(fmu.getFloat64(outs))
            W_at[k] = np.array(fmu.getFloat64(Wvr))
            fmu.doStep(currentCommunicationPoint=k * dt, communicationStepSize=PERIOD)
        f = np.array([fr.f1, fr.f2]) + (fr.step.value if k >= k_fr else 0.0)
        p = (prm.m, prm.I, prm.R, prm.r)
        k1 = _rhs(x, tau, p, f)
        k2 = _rhs(x + dt / 2 * k1, tau, p, f)
        k3 = _rhs(x + dt / 2 * k2, tau, p, f)
        k4 = _rhs(x + dt * k3, tau, p, f)
        x = x + dt / 6 * (k1 + 2 * k2 + 2 * k3 + k4)
        X.append(x)
    fmu.terminate()
    fmu.freeInstance()
    X = np.array(X)
    np.testing.assert_allclose(X, np.column_stack([res.q, res.nu]), rtol=0, atol=LOOP_ATOL)
    for k, W in W_at.items():  # the weights the command at t_k used: the simulator's at step k
        np.testing.assert_allclose(W, res.W[k], rtol=0, atol=LOOP_ATOL)
    assert np.max(np.abs(res.W[-1])) > 1e-3  # the weights did learn
    assert np.hypot(*(X[-1, :2] - X[0, :2])) > 0.05  # the robot moved (0.066 m)


@pytest.mark.slow
def test_fmpys_own_master_gives_the_stepwise_controllers_commands(exported):
    """FMPy's co-simulation loop with the inputs at their start values (the initial state)."""
    rows = fmpy.simulate_fmu(str(exported / "controller.fmu"), stop_time=0.05, output_interval=PERIOD,
                             output=["tau_r", "tau_l", "W_1"])
    ctl = make_controller("nn", scenario=SCENARIO, overrides=OVER, control_period=PERIOD)
    i = ctl.scenario.initial
    q0, nu0 = [i.x, i.y, i.theta], [i.v, i.omega]
    assert len(rows) == 6
    for row in rows:
        tau = ctl.step(float(row["time"]), q0, nu0)
        np.testing.assert_allclose([row["tau_r"], row["tau_l"]], tau, rtol=0, atol=STEP_ATOL)
        assert abs(row["W_1"] - ctl.state.W[0]) <= STEP_ATOL
    assert abs(rows[-1]["W_1"]) > 1e-3


@pytest.mark.slow
def test_bad_calls_are_errors_and_nmpc_is_refused(exported, tmp_path):
    path = exported / "controller.fmu"
    md = fmpy.read_model_description(str(path))
    vr = {v.name: v.valueReference for v in md.modelVariables}
    fmu = FMU3Slave(guid=md.guid, unzipDirectory=fmpy.extract(str(path), str(tmp_path / "u")),
                    modelIdentifier=md.coSimulation.modelIdentifier, instanceName="ctl")
    fmu.instantiate()
    fmu.enterInitializationMode(startTime=0.0005)  # half a dt: not a grid time
    fmu.exitInitializationMode()
    with pytest.raises(Exception, match="fmi3GetFloat64"):
        fmu.getFloat64([vr["tau_r"]])
    fmu.freeInstance()
    run = run_cli(["fmu", "--controller-only", "--scenario", "circle", "--controller", "nmpc-rti",
                   "--out", tmp_path / "n"])
    assert run.code == 2 and "optimal control problem" in run.stderr
    assert not (tmp_path / "n").exists()
