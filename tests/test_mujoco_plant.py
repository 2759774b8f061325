"""The MuJoCo contact plant (toolbox.sim.mujoco_plant): the real ``mujoco`` package stepping the
generated MJCF, checked against the model's own numbers and against the no-slip plants."""
from __future__ import annotations

import subprocess
import sys
from pathlib import Path

import mujoco
import numpy as np
import pytest

import toolbox
from toolbox.analysis.metrics import compute_metrics
from toolbox.errors import UsageError
from toolbox.model.contact_settings import ContactSettings
from toolbox.model.scenario import load_scenario
from toolbox.sim.mujoco_plant import MujocoPlant, mjcf_from_model, simulate_mujoco



def _totals(xml: str):
    """Mass, mass centre (x, y) and yaw inertia about it, summed from MuJoCo's own compiled bodies."""
    m = mujoco.MjModel.from_xml_string(xml)
    d = mujoco.MjData(m)
    mujoco.mj_forward(m, d)
    masses = m.body_mass[1:]
    pos = d.xipos[1:, :2]
    M = masses.sum()
    G = (masses[:, None] * pos).sum(axis=0) / M
    Izz = []
    for b in range(1, m.nbody):  # principal inertia rotated to the world: R diag R'
        R = d.ximat[b].reshape(3, 3)
        Izz.append((R @ np.diag(m.body_inertia[b]) @ R.T)[2, 2])
    IG = float(np.sum(Izz) + np.sum(masses * ((pos - G) ** 2).sum(axis=1)))
    return float(M), G, IG


@pytest.mark.parametrize("model, d", [("paper", 0.1), ("com", 0.1), ("paper-wheels", 0.0)])
def test_mjcf_totals_are_the_models(model, d):
    # paper: mass centre on the axle, a distance d behind the pose point; I about the pose point,
    # so about the mass centre I - m d^2.  com: the mass centre at the pose point, I about it.
    m, I = 10.0, 5.0
    xml = mjcf_from_model(model, {"m": m, "I": I, "R": 0.5, "r": 0.05, "d": d, "I_w": 1.25e-3})
    M, G, IG = _totals(xml)
    gx, IGm = (-d, I - m * d**2) if model != "com" else (0.0, I)
    assert M == pytest.approx(m, rel=1e-12)
    assert G == pytest.approx([gx, 0.0], abs=1e-12)
    assert IG == pytest.approx(IGm, rel=1e-9)
    mm = mujoco.MjModel.from_xml_string(xml)
    assert mm.nu == 2 and mm.npair == 4  # two motors; two wheel and two caster contact pairs


def test_open_loop_10s_against_paper_wheels():
    # the same piecewise-constant torques (recorded from a no-slip closed-loop run) replayed open loop
    # into MuJoCo at mu = 1.  Measured max position difference over 10 s: 8.4 mm at the default
    # contact time constant 4 h (h = dt / 2 = 5e-4 s), 4.2 mm at substeps = 4 (h = 2.5e-4 s): MuJoCo's
    # soft-friction creep, linear in the contact time constant (19 mm at 4 ms, 2.9 mm at 1 ms with
    # h = 5e-4 s), so linear in the MuJoCo step at the default solref = 4 h.
    scn = load_scenario("circle").with_overrides({"T": 10.0})
    ref = toolbox.simulate(scenario=scn, controller="nn", plant_model="paper-wheels",
                           controller_model="paper-wheels", control_period=0.01)
    values = {"m": 10.0, "I": 5.0, "R": 0.5, "r": 0.05, "d": 0.0, "I_w": 1.25e-3}
    plant = MujocoPlant("paper-wheels", values, ContactSettings(mu=1.0), dt=scn.dt)
    plant.reset(ref.q[0], ref.nu[0])
    Q = [plant.measure()[0]]
    for k in range(scn.n_steps):
        plant.step(ref.tau[k], scn.dt)
        Q.append(plant.measure()[0])
    Q = np.array(Q)
    err = np.hypot(*(Q[:, :2] - ref.q[:, :2]).T)
    assert err.max() < 0.012
    assert np.abs(Q[:, 2] - ref.q[:, 2]).max() < 1e-3
    assert err.max() > 1e-4  # and not the no-slip plant itself


_TORQUE_CONTROLLERS = ["nn", "nn-printed", "nn-literal", "fierro-lewis", "computed-torque", "computed-torque-oracle",
                       "kinematic", "lqr-kinematic"]


@pytest.mark.parametrize("controller", _TORQUE_CONTROLLERS
                         + [pytest.param(c, marks=pytest.mark.slow) for c in ("nmpc", "nmpc-rti", "nmpc-oracle")])
def test_closed_loop_high_mu_matches_no_slip(controller):
    # mu = 1, the circle over 1 s, paper-wheels, the same control period: measured 0.6-0.7 mm apart
    # for the laws at 0.01 s (nn, computed-torque), 2.2 mm for nmpc-rti at its 0.05 s period (its
    # torques reach the 5 N m bound, more creep); tolerance 2 mm (NMPC: 5 mm) on the position, 5 % on the IAE
    kw = dict(scenario="circle", controller=controller, plant_model="paper-wheels", controller_model="paper-wheels",
              overrides={"T": 1.0})
    if not controller.startswith("nmpc"):
        kw["control_period"] = 0.01
    mj = toolbox.simulate(plant="mujoco", **kw)
    ns = toolbox.simulate(**kw)
    assert mj.success, mj.message
    assert np.abs(mj.q[:, :2] - ns.q[:, :2]).max() < (5e-3 if controller.startswith("nmpc") else 2e-3)
    m_mj, m_ns = compute_metrics(mj), compute_metrics(ns)
    assert m_mj["iae_position"] == pytest.approx(m_ns["iae_position"], rel=0.05)
    assert m_mj["divergence_reason"] is None
    if controller.startswith("nmpc"):  # its first plans ask for the 5 N m bound: 100 N > mu N = 49 N per wheel;
        assert 0 < m_mj["slip_time"] < 0.15  # measured 0.08 s, at the start (a wheel also loses the floor briefly)
    else:
        assert m_mj["slip_time"] == 0.0
        assert m_mj["min_normal_force"] > 40.0  # both wheels carry their load all along (49 N each at rest)


def test_low_mu_slips_and_very_low_mu_runs_away():
    slip = simulate_mujoco(scenario="circle", controller="nn", overrides={"T": 1.0, "contact.mu": 0.3})
    m = compute_metrics(slip)
    assert slip.success and m["slip_time"] > 0.01 and m["peak_slip_speed"] > 0.05
    high = compute_metrics(simulate_mujoco(scenario="circle", controller="nn", overrides={"T": 1.0}))
    assert high["slip_time"] == 0.0
    away = simulate_mujoco(scenario="circle", controller="nn", overrides={"T": 1.0, "contact.mu": 0.05})
    ma = compute_metrics(away)
    assert not away.success and ma["diverged"] and ma["divergence_reason"] == "wheel runaway"
    assert "wheel runaway" in away.message and ma["peak_wheel_speed"] > 400


def test_events_reach_mujoco():
    # the payload change (m 10 -> 20 at 0.25 s) and the Coulomb friction (39): a heavier robot under
    # the same torques accelerates less, and friction slows it (both against MuJoCo without them)
    base = {"T": 0.5, "contact.mu": 1.0}
    kw = dict(scenario="circle", controller="kinematic", control_period=0.01)
    plain = simulate_mujoco(overrides=base, **kw)
    heavy = simulate_mujoco(overrides={**base, "payload.time": 0.25, "payload.m": 20.0, "payload.I": 10.0}, **kw)
    fric = simulate_mujoco(overrides={**base, "friction.f1": 2.0, "friction.f2": 0.0}, **kw)
    assert np.array_equal(plain.q[:250], heavy.q[:250])
    assert not np.allclose(plain.q[-1], heavy.q[-1])
    assert fric.nu[100, 0] < plain.nu[100, 0] - 1e-3


def test_payload_drop_against_the_no_slip_plant():
    # the ellipse's payload drop (10 -> 7.5 kg) moved to 0.5 s: MuJoCo at mu = 1 stays with the no-slip
    # plant across it (measured 0.3 mm over 1 s; the drop must not move the robot)
    kw = dict(scenario="ellipse", controller="nn", plant_model="paper-wheels", controller_model="paper-wheels",
              control_period=0.01, overrides={"T": 1.0, "payload.time": 0.5})
    mj, ns = toolbox.simulate(plant="mujoco", **kw), toolbox.simulate(**kw)
    assert mj.success and np.abs(mj.q[:, :2] - ns.q[:, :2]).max() < 2e-3
    assert compute_metrics(mj)["slip_time"] == 0.0


def test_mu_step_changes_the_floor():
    r = simulate_mujoco(scenario="circle", controller="nn",
                        overrides={"T": 0.6, "contact.mu_step": {"time": 0.3, "value": 0.02}})
    slipping = r.extras["slipping"].max(axis=1)
    assert slipping[:300].max() == 0.0 and slipping[301:].mean() > 0.5


def test_bad_contact_keys_name_each():
    with pytest.raises(UsageError) as exc:
        toolbox.simulate(scenario="circle", controller="nn", plant="mujoco",
                         overrides={"T": 0.1, "contact.mu": -1, "contact.solref": [1], "contact.cone": "square",
                                    "contact.substeps": 0, "contact.what": 1})
    text = "\n".join(exc.value.problems)
    for key in ("contact.mu", "contact.solref", "contact.cone", "contact.substeps", "contact.what"):
        assert key in text


def test_velocity_controller_is_refused():
    with pytest.raises(UsageError, match="wheel torques"):
        toolbox.simulate(scenario="circle", controller="ideal-kinematic", plant="mujoco", overrides={"T": 0.1})


def test_cli_plant_mujoco():
    out = subprocess.run([sys.executable, "-m", "toolbox", "simulate", "--scenario", "circle", "--controller", "nn",
                          "--set", "plant=mujoco", "--set", "T=0.2", "--set", "contact.mu=0.5"],
                         capture_output=True, text=True, timeout=120)
    assert out.returncode == 0, out.stderr
    assert '"slip_time"' in out.stdout and '"peak_wheel_speed"' in out.stdout


def test_bench_entry_splits_the_run():
    from toolbox.report.bench import mujoco_lines
    from toolbox.studies.mujoco_bench import mujoco_cost

    doc = mujoco_cost("circle", repeats=1, horizon=0.2)
    assert doc["success"] and doc["mujoco_steps"] == 400 and doc["mujoco_timestep"] == pytest.approx(5e-4)
    parts = doc["controller_seconds"] + doc["plant_seconds"] + doc["other_seconds"]
    assert 0 < parts <= doc["wall_seconds"] and doc["mujoco_step_seconds"] > 0 and doc["engine_seconds"] > 0
    assert "MuJoCo" in mujoco_lines(doc)[0] and "not measured" in mujoco_lines({"error": "x"})[0]


def test_no_slip_study_predicts_where_slipping_starts(tmp_path):
    # the no-slip run's traction demand (largest |tau| / r over the weight share m g / 2) is the mu it
    # needs: above it MuJoCo does not slip, well below it it does (and the margin exceeds 1)
    from toolbox.studies.no_slip import no_slip_study

    doc = no_slip_study(["circle"], ["nn"], [1.0, 0.2], T=1.0)
    (row,) = doc["rows"]
    demand = row["no_slip"]["traction_demand"]
    assert 0.2 < demand < 1.0  # independent: 0.36 from the torques of the no-slip run on this circle
    high, low = row["contact"]["1"], row["contact"]["0.2"]
    assert high["slip_time"] == 0.0 and high["no_slip_holds"] and high["traction_margin"] < 1.0
    assert low["slip_time"] > 0.0 and low["traction_margin"] > 1.0
    assert "circle" in doc["headlines"] and "`nn`" in doc["headlines"]["circle"]


@pytest.mark.slow  # a subprocess that loads the toolbox and runs the command (~7-12 s)
def test_study_cli_plant_mujoco(tmp_path):
    out = tmp_path / "ns"
    run = subprocess.run([sys.executable, "-m", "toolbox", "study", "--plant", "mujoco", "--mu", "1", "--quick",
                          "--scenario", "circle", "--controller", "kinematic", "--out", str(out), "--quiet"],
                         capture_output=True, text=True, timeout=300)
    assert run.returncode == 0, run.stderr
    assert sorted(p.name for p in out.iterdir()) == ["no-slip.json", "no-slip.md"]
    assert "| circle | kinematic | no-slip |" in (out / "no-slip.md").read_text()
    bad = subprocess.run([sys.executable, "-m", "toolbox", "study", "--plant", "mujoco", "--mu", "1,x",
                          "--controller", "ideal-kinematic", "--out", str(tmp_path / "b")],
                         capture_output=True, text=True, timeout=120)
    assert bad.returncode == 2 and "'x' is not a number" in bad.stderr and "wheel torques" in bad.stderr


def test_learning_guards():
    # mu = 0.1 on the circle: nn's torques need more than the floor gives (it leaves the floor at 1.1 s
    # without a torque limit); with the limit 0.2 N m the run stays bounded and
    # anti_windup: every command saturated -> the weights never move from W0 = 0
    # weight_bound: |W| stays on the ball (without it |W| reaches ~5 over 6.28 s)
    kw = dict(scenario="circle", controller="nn", plant_model="paper-wheels", controller_model="paper-wheels",
              control_period=0.01, overrides={"T": 2.0, "contact.mu": 0.1}, torque_limit=0.2)
    free = simulate_mujoco(**kw)
    aw = simulate_mujoco(anti_windup=True, **kw)
    wb = simulate_mujoco(weight_bound=0.5, **kw)
    assert free.success and aw.success and wb.success
    assert np.abs(free.W).max() > 0.5
    assert np.all(aw.W == 0.0) and aw.settings["contact"]["frozen_steps"] == 200
    # the projection acts at the control instants; between them the held rate may carry |W| past the
    # bound by one period's change before the next step scales it back (measured 2.6 %)
    assert np.linalg.norm(wb.W, axis=1).max() <= 0.5 * 1.05 and wb.settings["contact"]["projected_steps"] > 0
    assert np.linalg.norm(free.W, axis=1).max() > 1.0
    with pytest.raises(UsageError) as exc:
        simulate_mujoco(scenario="circle", controller="kinematic", anti_windup=True, weight_bound=-1.0,
                        overrides={"T": 0.1})
    text = "\n".join(exc.value.problems)
    assert "weight_bound" in text and "no weights" in text and "needs a torque limit" in text


PIONEER = "examples/robots/pioneer.py:robot"
TOOL_POINT = "examples/robots/tool_point.py:robot"


def test_user_model_totals_pioneer():
    # the Pioneer-like example: chassis m_b at (a, 0), two wheel bodies m_w at (0, -+R) with the
    # diametral inertia I_d and spin inertia I_s, a caster point mass m_c at (-l_c, 0)
    from toolbox.model.loader import resolve_model

    v = {"m_b": 9.0, "I_b": 0.15, "a": 0.05, "m_w": 0.5, "I_s": 2.4e-3, "I_d": 1.3e-3, "m_c": 0.3, "l_c": 0.2,
         "R": 0.165, "r": 0.0975}
    handle = resolve_model(PIONEER)
    xml = mjcf_from_model(handle, v, ContactSettings(wheel_mass=0.5))
    M, G, IG = _totals(xml)
    m_tot = v["m_b"] + 2 * v["m_w"] + v["m_c"]
    gx = (v["m_b"] * v["a"] - v["m_c"] * v["l_c"]) / m_tot
    I_exp = (v["I_b"] + v["m_b"] * (v["a"] - gx) ** 2 + 2 * (v["I_d"] + v["m_w"] * (v["R"] ** 2 + gx**2))
             + v["m_c"] * (v["l_c"] + gx) ** 2)
    assert M == pytest.approx(m_tot, rel=1e-12) and G == pytest.approx([gx, 0.0], abs=1e-12)
    assert IG == pytest.approx(I_exp, rel=1e-9)
    m = mujoco.MjModel.from_xml_string(xml)
    wheel = mujoco.mj_name2id(m, mujoco.mjtObj.mjOBJ_BODY, "wheel_right")
    assert m.body_inertia[wheel][1] == pytest.approx(v["I_s"], rel=1e-12)  # the spin axis is the hinge (y)


@pytest.mark.parametrize("model, scenario, over", [
    (PIONEER, "line", {"T": 1.0, "friction.step.time": 0.5}),
    (TOOL_POINT, "examples/robots/tool_point_route.toml", {"T": 1.0})])
def test_user_models_closed_loop_high_mu(model, scenario, over):
    # measured 3.2 mm (pioneer with its own nominal R, r since a built-in scenario's [params] no longer
    # leak into a user model, issue 19.2; 0.4 mm with the paper's: Torque inputs on the wheels' spin
    # angles, its I_s) and 0.5 mm (tool point: Force inputs, the default wheel inertia 1 % of the mass)
    # from the no-slip plant
    kw = dict(scenario=scenario, controller="nn", plant_model=model, controller_model=model, control_period=0.01,
              overrides=over)
    mj, ns = toolbox.simulate(plant="mujoco", **kw), toolbox.simulate(**kw)
    assert mj.success and np.abs(mj.q[:, :2] - ns.q[:, :2]).max() < (5e-3 if model == PIONEER else 2e-3)


@pytest.mark.slow  # a subprocess that loads the toolbox and runs the command (~7-12 s)
def test_campaign_on_the_mujoco_plant(tmp_path):
    base = (Path(toolbox.__file__).parent / "scenarios" / "circle.toml").read_text()
    (tmp_path / "c.toml").write_text(base.replace("T = 6.28", "T = 0.5", 1))
    (tmp_path / "spec.toml").write_text(
        'name = "mu"\ndescription = "mu varied"\ncontrollers = ["nn"]\nscenario = "c.toml"\n'
        '[sample]\nmethod = "sobol"\nseed = 1\nruns = 2\nchunk = 2\n'
        '[options]\nplant = "mujoco"\ncontrol_period = 0.01\n'
        '[vary."contact.mu"]\ndist = "uniform"\nlow = 0.5\nhigh = 1.0\n')
    run = subprocess.run([sys.executable, "-m", "toolbox", "campaign", str(tmp_path / "spec.toml"), "--out",
                          str(tmp_path / "out"), "--keep-worst", "0", "--quiet"], capture_output=True, text=True,
                         timeout=300)
    assert run.returncode == 0, run.stderr
    rows = (tmp_path / "out" / "campaign.csv").read_text().splitlines()
    assert len(rows) == 3 and all(",ok" in r for r in rows[1:])


def test_measurement_noise_reaches_the_controller():
    kw = dict(scenario="circle", controller="kinematic", control_period=0.01)
    plain = simulate_mujoco(overrides={"T": 0.2}, **kw)
    noisy = simulate_mujoco(overrides={"T": 0.2, "noise.std_pose": 0.01, "noise.seed": 3}, **kw)
    again = simulate_mujoco(overrides={"T": 0.2, "noise.std_pose": 0.01, "noise.seed": 3}, **kw)
    assert not np.allclose(plain.tau, noisy.tau) and np.array_equal(noisy.tau, again.tau)


def test_mujoco_is_imported_only_by_the_mujoco_route():
    code = ("import sys, toolbox, toolbox.sim.simulate, toolbox.sim.mujoco_plant, toolbox.analysis.metrics; "
            "print('mujoco' in sys.modules)")
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=120)
    assert out.returncode == 0 and out.stdout.strip() == "False", out.stderr
