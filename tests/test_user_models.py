"""Robots from outside the package through the whole pipeline (issue 14).

The two example robots of ``examples/robots/`` are derived, simulated (reduced and full
plant), verified, linearised, exported as C and run through a quick study, from the
command line and from Python.  Their derived ``Mbar`` and ``Cbar nu`` are checked against
closed forms derived by hand here (Newton-Euler / Kane with the quasi-velocities
``nu = (v, omega)``), independent of :func:`derivation.derive.derive`.

Parameter values of a user model: the model's nominal values, overridden by the
scenario's ``[params]``, overridden by ``params.NAME`` overrides (``--set params.NAME=``);
an unknown name, a missing value and a non-physical value are errors naming them.
"""
from __future__ import annotations

import dataclasses
import json
from pathlib import Path

import numpy as np
import pytest
import sympy as sp

from derivation import symbols as S
from derivation.dynamics import derive_dynamics
from derivation.model import RigidBody
from derivation.models import check_model
from derivation.zero import is_identically_zero
from tests.conftest import run_cli
from toolbox.errors import UsageError
from toolbox.model.loader import load_model, resolve_model

ROOT = Path(__file__).resolve().parents[1]
PIONEER = f"{ROOT}/examples/robots/pioneer.py:robot"
TOOL = f"{ROOT}/examples/robots/tool_point.py:robot"
ROUTE = f"{ROOT}/examples/robots/tool_point_route.toml"

v, w, vd, wd = S.v, S.omega, S.vdot, S.omegadot


def _p(model, name):
    return next(p for p in model.parameters if str(p) == name)


# --------------------------------------------------------------------------- closed forms by hand


def tool_point_closed_form(model):
    """Newton-Euler for the tool-point robot.  The body's mass centre A is on the axle, a
    distance p behind the pose point P; no side slip at A, so v_A = v e_x (v is also the
    forward speed of P: v_P = v_A + p omega e_y).  a_A = vdot e_x + v omega e_y.
    Newton along e_x: m_t vdot = (tau_r + tau_l)/r (the lateral part m_t v omega is carried
    by the constraint force); Euler about A: J omegadot = R (tau_r - tau_l)/r.  So
    Mbar = diag(m_t, J), Cbar nu = 0, Bbar = [[1, 1], [R, -R]] / r."""
    m_t, J, R, r = (_p(model, n) for n in ("m_t", "J", "R", "r"))
    return sp.diag(m_t, J), sp.zeros(2, 1), sp.Matrix([[1, 1], [R, -R]]) / r


def pioneer_closed_form(model):
    """Kane's method for the pioneer robot (pose point = axle midpoint A, no side slip at A:
    v_A = v e_x).  Points and their partial velocities (d/dv, d/domega):

    chassis G = A + a e_x:     v_G = v e_x + a omega e_y,   (e_x, a e_y)
                               a_G = (vdot - a omega^2) e_x + (v omega + a omegadot) e_y
    wheel r/l at A -+ R e_y:   v = (v +- R omega) e_x,      (e_x, +-R e_x)
                               a . e_x = vdot +- R omegadot
    caster C = A - l_c e_x:    v_C = v e_x - l_c omega e_y, (e_x, -l_c e_y)
                               a_C = (vdot + l_c omega^2) e_x + (v omega - l_c omegadot) e_y
    yaw: I_b + 2 I_d;  wheel spin rates (v +- R omega)/r with spin inertia I_s.

    Generalized inertia forces (sum of m a . partial velocity + I alpha . partial rate):
    K_v = (m_b + 2 m_w + m_c + 2 I_s/r^2) vdot + (l_c m_c - a m_b) omega^2
    K_w = (I_b + 2 I_d + a^2 m_b + 2 R^2 m_w + l_c^2 m_c + 2 I_s R^2/r^2) omegadot + (a m_b - l_c m_c) v omega
    """
    m_b, I_b, a, m_w, I_s, I_d, m_c, l_c, R, r = (
        _p(model, n) for n in ("m_b", "I_b", "a", "m_w", "I_s", "I_d", "m_c", "l_c", "R", "r"))
    Mbar = sp.diag(m_b + 2 * m_w + m_c + 2 * I_s / r**2,
                   I_b + 2 * I_d + a**2 * m_b + 2 * R**2 * m_w + l_c**2 * m_c + 2 * I_s * R**2 / r**2)
    Cnu = sp.Matrix([(l_c * m_c - a * m_b) * w**2, (a * m_b - l_c * m_c) * v * w])
    Bbar = sp.Matrix([[1, 1], [R, -R]]) / r
    return Mbar, Cnu, Bbar


def _check_against(dyn, closed):
    Mbar, Cnu, Bbar = closed
    nu = sp.Matrix([v, w])
    assert is_identically_zero(dyn.Mbar - Mbar)
    assert is_identically_zero(dyn.Cbar * nu - Cnu)
    assert is_identically_zero(dyn.Bbar - Bbar)


def test_tool_point_dynamics_match_newton_euler():
    model = check_model(load_model(TOOL))
    _check_against(derive_dynamics(model), tool_point_closed_form(model))


def test_closed_form_check_can_fail():
    """The comparison is not vacuous: a robot with its mass centre moved ahead of the axle
    no longer has Cbar nu = 0."""
    model = load_model(TOOL)
    m_t, J, p = (_p(model, n) for n in ("m_t", "J", "p"))
    moved = dataclasses.replace(model, bodies=(RigidBody("body", m_t, J, com=(0, 0)),))
    with pytest.raises(AssertionError):
        _check_against(derive_dynamics(check_model(moved)), tool_point_closed_form(model))


# --------------------------------------------------------------------------- parameters


@pytest.mark.slow
def test_parameter_values_nominal_then_scenario_then_set():
    from toolbox.sim.simulate import simulate

    h = resolve_model(TOOL)
    common = dict(controller="nn", plant_model=h, controller_model=h)
    # a built-in scenario: every value from the model file (the paper's R, r never reach it: issue 19)
    res = simulate(scenario="line", overrides={"T": 0.05, "friction": None}, **common)
    pp = res.settings["plant_params"]
    assert pp == {"m_t": 4.0, "J": 0.08, "p": 0.15, "R": 0.12, "r": 0.04}
    # its own scenario: J = 0.1 from its [params]; then --set params.J=0.2
    res = simulate(scenario=ROUTE, overrides={"T": 0.05}, **common)
    assert res.settings["plant_params"]["J"] == 0.1
    res = simulate(scenario=ROUTE, overrides={"T": 0.05, "params.J": 0.2}, **common)
    assert res.settings["plant_params"]["J"] == 0.2
    assert res.settings["controller_params"]["J"] == 0.2
    # an unknown name, a non-physical value: each named, with the model's parameters
    with pytest.raises(UsageError) as exc:
        simulate(scenario=ROUTE, overrides={"params.zeta": 1.0, "params.m_t": -1.0}, **common)
    msg = str(exc.value)
    assert "params.zeta is not a parameter of the models run" in msg
    assert "m_t, J, p, R, r" in msg
    assert "m_t = -1.0: m_t is a mass of model 'tool-point'" in msg
    # a missing value: a model without nominal values, on a scenario that does not give p
    bare = resolve_model(dataclasses.replace(load_model(TOOL), nominal=()))
    with pytest.raises(UsageError, match=r"no value for parameter m_t .*--set params.m_t=VALUE"):
        simulate(scenario="line", controller="nn", plant_model=bare, controller_model=bare, overrides={"T": 0.05, "friction": None})


def test_scenario_file_cannot_name_a_model(tmp_path):
    """A scenario file has no model key: a shared scenario never runs code."""
    from toolbox.model.scenario import ScenarioError, load_scenario

    text = Path(ROUTE).read_text().replace('name = "tool-point-route"',
                                           'name = "x"\nmodel = "examples/robots/tool_point.py:robot"')
    path = tmp_path / "s.toml"
    path.write_text(text)
    with pytest.raises(ScenarioError, match="unknown key model"):
        load_scenario(path)


# --------------------------------------------------------------------------- the pipeline


def _simulate_both_plants(handle, scenario, T, **overrides):
    from toolbox.sim.simulate import simulate

    red = simulate(scenario=scenario, controller="nn", plant_model=handle, controller_model=handle,
                   overrides={"T": T, **overrides})
    full = simulate(scenario=scenario, controller="nn", plant_model=handle, controller_model=handle,
                    plant="full", overrides={"T": T, **overrides})
    assert red.success and full.success
    # the full constrained plant follows the reduced one (same physics; the sign robust term
    # amplifies round-off and constraint drift to ~1e-6 m per second: 1e-3 m is far below the
    # effect of any modelling difference, e.g. the 2x mass of the test below, ~1e-2 m)
    np.testing.assert_allclose(full.q, red.q, rtol=0, atol=1e-3)
    return red, full


@pytest.mark.slow
def test_changing_a_model_under_the_same_name_changes_results():
    from toolbox.codegen import functions as F

    base = load_model(TOOL)
    m_t, J = _p(base, "m_t"), _p(base, "J")
    heavier = dataclasses.replace(base, bodies=(RigidBody("body", 2 * m_t, J, com=base.bodies[0].com),))
    a, b = resolve_model(base), resolve_model(heavier)
    assert a != b and a.split("@")[0] == b.split("@")[0] == "tool-point"
    assert F.function_key(a, "plant") != F.function_key(b, "plant")
    ra, _ = _simulate_both_plants(a, ROUTE, 1.0)
    rb, _ = _simulate_both_plants(b, ROUTE, 1.0)
    assert np.max(np.abs(ra.q - rb.q)) > 1e-4


@pytest.mark.slow
def test_tool_point_through_every_stage(tmp_path):
    from toolbox.analysis.verify import VerifySettings, run_verify

    handle = resolve_model(TOOL)
    # derivation report from the command line, with the errata-style comparison
    import subprocess
    import sys

    out = tmp_path / "derivation"
    import os

    env = {**os.environ, "PYTHONPATH": os.pathsep.join(filter(None, [str(ROOT), os.environ.get("PYTHONPATH")]))}
    res = subprocess.run([sys.executable, "-m", "derivation", "--model", TOOL, "--out", str(out), "--jobs", "1",
                          "--quiet"], capture_output=True, text=True, timeout=600, cwd=tmp_path, env=env)
    assert res.returncode == 0, res.stderr
    errata_md = (out / "errata.md").read_text()  # the paper's errata are its robot's: not compared (issue 19)
    assert "## Model `tool-point`" not in errata_md and "Not compared" in errata_md and "`tool-point`" in errata_md
    derived = json.loads((out / "derived.json").read_text())
    assert "tool-point" in json.dumps(derived)[:100000]
    # simulation, reduced and full plant
    red, _ = _simulate_both_plants(handle, ROUTE, 8.0)
    err = np.hypot(*(red.q[-1, :2] - red.reference[-1, :2]))
    assert err < 0.1  # it tracks the route
    # verification: region + trajectory; the derived law's left-over term for this robot (in p)
    run = run_verify(VerifySettings(controllers=("nn",), scenarios=(ROUTE,), samples=500, starts=1,
                                    gains_scenario=ROUTE, model=handle, threads=1))
    assert run.trajectories and run.trajectories[0]["fraction_L_dot_positive"] == 0.0
    # linearisation and standalone C from the command line
    r = run_cli(["linearize", "--model", TOOL, "--scenario", ROUTE, "--loop", "closed", "--robust", "tanh",
                 "--samples", "2", "--lap-samples", "4", "--json"])
    assert r.code == 0, r.stderr
    lin = json.loads(r.stdout)
    assert lin["model"] == handle and lin["scenarios"]
    r = run_cli(["codegen", "--controller", "nn", "--model", TOOL, "--out", tmp_path / "c"])
    assert r.code == 0, r.stderr
    assert (tmp_path / "c" / "tool_point_nn_law.c").is_file()
    # a quick study report on the user scenario file with the user model
    r = run_cli(["study", "--scenario", ROUTE, "--model", TOOL, "--controller", "nn", "--quick",
                 "--out", tmp_path / "study", "--quiet", "--errata", "none", "--linearization", "none",
                 "--verify-report", "none"])
    assert r.code == 0, r.stderr
    assert (tmp_path / "study" / "report.md").is_file()
    # figures of a scenario given as a file are named by its stem, inside the report (a stem
    # holding the file's absolute path once wrote them next to the scenario file)
    assert not list(Path(ROUTE).parent.glob("*.png")) and not list(Path(ROUTE).parent.glob("*.svg"))
    assert (tmp_path / "study" / "figures" / "tool_point_route-nn.png").is_file()
    metrics = json.loads((tmp_path / "study" / "metrics.json").read_text())
    assert handle in json.dumps(metrics)


@pytest.mark.slow
def test_pioneer_through_every_stage(tmp_path):
    """The differential-drive robot (mass centre ahead of the axle, wheel bodies, caster):
    derived Mbar, Cbar nu against Kane's closed form; simulation with both plants; the
    Lyapunov derivative keeps a term in m_b a (and m_c l_c); a short verification."""
    from toolbox.analysis.lyapunov import lyapunov_functions
    from toolbox.codegen import functions as F

    handle = resolve_model(PIONEER)
    D = F._derivation(handle)  # the derivation the generated functions use (one per process)
    _check_against(D.dynamics, pioneer_closed_form(D.model))
    leftover = D.quantities["L_dot_leftover_derived"][0]
    a, m_b = _p(D.model, "a"), _p(D.model, "m_b")
    assert not is_identically_zero(leftover)
    assert not is_identically_zero(sp.diff(leftover, a, m_b))  # a term in m_b a
    # it comes from the first moment m_b a - m_c l_c of the masses off the axle: it vanishes
    # when the combined mass centre is on the axle
    m_c, l_c = _p(D.model, "m_c"), _p(D.model, "l_c")
    assert is_identically_zero(leftover.subs(a, l_c * m_c / m_b))
    shown = lyapunov_functions(handle).meta.get("leftover_derived", "")  # what verify reports
    assert "m_b" in shown and "l_c*m_c" in shown
    _simulate_both_plants(handle, "line", 2.0, friction=None)
    r = run_cli(["verify", "--model", PIONEER, "--scenario", "line", "--samples", "300", "--starts", "1",
                 "--controller", "nn", "--no-figures", "--quiet", "--out", tmp_path / "v"])
    assert r.code == 0, r.stderr
    r = run_cli(["study", "--scenario", "line", "--model", PIONEER, "--controller", "nn", "--quick",
                 "--out", tmp_path / "study", "--quiet", "--errata", "none", "--linearization", "none",
                 "--verify-report", "none"])
    assert r.code == 0, r.stderr


# --------------------------------------------------------------------------- the scenario format


def test_committed_scenario_reference_is_the_generated_one():
    from toolbox.model.scenario_keys import reference_markdown

    assert (ROOT / "docs" / "scenario-format.md").read_text() == reference_markdown(), \
        "regenerate: python -m toolbox scenarios --reference > docs/scenario-format.md"


def test_key_table_covers_exactly_the_validator(monkeypatch):
    from toolbox.model import scenario as sc
    from toolbox.model import scenario_keys

    rows = {r.key for r in scenario_keys.table_rows()}
    assert {"params.m", "friction.step.time", "reference[waypoints].points", "noise.seed"} <= rows
    # a key the validator gains without a description is caught
    monkeypatch.setitem(sc._TABLES, "noise", ((), ("std_pose", "std_velocity", "seed", "colour")))
    with pytest.raises(RuntimeError, match="undocumented \\['noise.colour'\\]"):
        scenario_keys.table_rows()


def test_template_is_a_valid_scenario(tmp_path):
    from toolbox.model.scenario import load_scenario

    r = run_cli(["scenarios", "--template", "line"])
    assert r.code == 0, r.stderr
    path = tmp_path / "my.toml"
    path.write_text(r.stdout)
    sc = load_scenario(path)
    assert sc.name == "my-scenario" and sc.T == 20.0
    assert run_cli(["scenarios", "--template", "nope"]).code == 2
