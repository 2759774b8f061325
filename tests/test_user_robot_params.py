"""A user's robot is the user's robot everywhere (issue 19, point 2).

The user's robot here is a temporary copy of ``examples/robots/pioneer.py`` with another wheel
radius (``r = 0.08`` instead of 0.0975) and chassis mass (``m_b = 12`` instead of 9).  Parameters
come from one place with one rule (:mod:`toolbox.model.params`): the model's nominal values <
the scenario's ``[params]`` < ``--set params.NAME=``; a built-in scenario's own ``[params]`` (the
paper's robot's ``m, I, R, r, d``) never reach a user model.  The expected values below are the
numbers written into the copy, not the code's output.
"""
from __future__ import annotations

import argparse
import dataclasses
import json
import re
import tomllib
from pathlib import Path

import numpy as np
import pytest

from tests.conftest import run_cli
from toolbox.errors import UsageError

ROOT = Path(__file__).resolve().parents[1]
R_WHEEL, M_CHASSIS = 0.08, 12.0  # the user's changes
R_HALF_TRACK = 0.165  # the example's nominal half-track (unchanged)
SHORT = {"T": 0.5, "friction": None}  # a short run: the line's friction step is at 8 s


@pytest.fixture(scope="module")
def robot_file(tmp_path_factory) -> str:
    text = (ROOT / "examples" / "robots" / "pioneer.py").read_text()
    text, n1 = re.subn(r'"r": 0\.0975', f'"r": {R_WHEEL}', text)
    text, n2 = re.subn(r'"m_b": 9\.0', f'"m_b": {M_CHASSIS}', text)
    assert n1 == n2 == 1  # the copy really differs from the example
    path = tmp_path_factory.mktemp("robot") / "myrobot.py"
    path.write_text(text)
    return f"{path}:robot"


@pytest.fixture(scope="module")
def handle(robot_file) -> str:
    from toolbox.model.loader import resolve_model

    return resolve_model(robot_file)


def _sim(handle, **kw):
    from toolbox.sim.simulate import simulate

    kw.setdefault("scenario", "line")
    kw["overrides"] = {**SHORT, **kw.get("overrides", {})}
    return simulate(controller=kw.pop("controller", "nn"), plant_model=handle, controller_model=handle, **kw)


def _template(robot_file, tmp_path) -> Path:
    r = run_cli(["scenarios", "--template", "line", "--model", robot_file])
    assert r.code == 0, r.stderr
    path = tmp_path / "my.toml"
    path.write_text(r.stdout)
    return path


# --------------------------------------------------------------------------- the rule


def test_a_builtin_scenario_keeps_the_models_wheel_radius_and_half_track(handle):
    res = _sim(handle)
    for which in ("plant_params", "controller_params"):
        p = res.settings[which]
        assert p["r"] == R_WHEEL and p["R"] == R_HALF_TRACK and p["m_b"] == M_CHASSIS, (which, p)
    # --set params.NAME= still reaches it
    res = _sim(handle, overrides={"params.r": 0.07})
    assert res.settings["plant_params"]["r"] == 0.07 and res.settings["controller_params"]["r"] == 0.07


@pytest.mark.slow
def test_a_user_plant_beside_the_paper_controller_keeps_its_own_values(handle):
    """The paper's controller takes the scenario's m, I, R, r, d; the user's plant its own."""
    from toolbox.sim.simulate import simulate

    res = simulate(scenario="line", controller="nn", plant_model=handle, controller_model="paper", overrides=SHORT)
    assert res.settings["controller_params"] == {"m": 10.0, "I": 5.0, "d": 0.0, "R": 0.5, "r": 0.05}
    pp = res.settings["plant_params"]
    assert pp["r"] == R_WHEEL and pp["R"] == R_HALF_TRACK and pp["m_b"] == M_CHASSIS


@pytest.mark.parametrize("key", ["params.m", "params.d", "params.I"])
def test_the_papers_parameters_are_an_error_naming_the_models_keys(handle, robot_file, key, tmp_path):
    with pytest.raises(UsageError) as exc:
        _sim(handle, overrides={key: 0.3})
    msg = str(exc.value)
    assert f"{key} is not a parameter of the models run" in msg
    assert "m_b, I_b, a, m_w, I_s, I_d, m_c, l_c, R, r" in msg
    r = run_cli(["simulate", "--scenario", "line", "--controller", "nn", "--model", robot_file,
                 "--set", f"{key}=0.3", "--set", "T=0.5", "--set", "friction.step.time=0.2", "--out", tmp_path / "o"])
    assert r.code == 2 and f"{key} is not a parameter of the models run" in r.stderr, r.stderr
    assert not (tmp_path / "o" / "metrics.json").exists()


def test_a_scenario_for_a_user_model_needs_no_paper_parameters(handle, robot_file, tmp_path):
    from toolbox.model.scenario import load_scenario

    path = _template(robot_file, tmp_path)
    params = tomllib.loads(path.read_text())["params"]
    assert set(params) == {"m_b", "I_b", "a", "m_w", "I_s", "I_d", "m_c", "l_c", "R", "r"}
    assert params["r"] == R_WHEEL and params["m_b"] == M_CHASSIS and params["R"] == R_HALF_TRACK
    assert not re.search(r"^d = ", path.read_text(), re.M)  # no d (and no choice about it): the robot has none
    sc = load_scenario(path)
    assert sc.params is None and sc.param_values["r"] == R_WHEEL
    res = _sim(handle, scenario=path, overrides={"params.m_b": 11.0})
    assert res.settings["plant_params"]["m_b"] == 11.0 and res.settings["plant_params"]["r"] == R_WHEEL
    # the template for a built-in model is the shipped scenario
    r = run_cli(["scenarios", "--template", "line", "--model", "paper"])
    assert r.code == 0 and "m = 10.0" in r.stdout


def test_a_payload_the_robot_cannot_take_is_an_error(handle, robot_file, tmp_path):
    path = _template(robot_file, tmp_path)
    path.write_text(path.read_text() + "\n[payload]\ntime = 0.2\nm = 7.5\nI = 4.0\n")
    with pytest.raises(UsageError, match=r"payload sets m and I, which plant model 'pioneer' .* does not have"):
        _sim(handle, scenario=path)


def test_a_builtin_model_still_requires_the_papers_parameters(tmp_path):
    from toolbox.model.scenario import scenario_toml_text
    from toolbox.sim.simulate import simulate

    text = scenario_toml_text("line").replace("m = 10.0\n", "")
    path = tmp_path / "no-m.toml"
    path.write_text(text)
    with pytest.raises(UsageError, match=r"missing key params\.m \(controller model 'paper'"):
        simulate(scenario=path, controller="nn", overrides=SHORT)


def test_the_builtin_models_on_the_builtin_scenarios_are_unchanged():
    from toolbox.sim.simulate import simulate

    for name, m, I in (("line", 10.0, 5.0), ("circle", 10.0, 5.0)):
        res = simulate(scenario=name, controller="nn", overrides={"T": 0.02, "friction": None, "payload": None})
        assert res.settings["plant_params"] == {"m": m, "I": I, "d": 0.0, "R": 0.5, "r": 0.05}
    res = simulate(scenario="line", controller="nn", overrides={"T": 0.02, "friction": None, "params.m": 50.0})
    assert res.settings["plant_params"]["m"] == 50.0


def test_controller_params_follow_the_same_rule(handle):
    """A model without nominal values: the plant's values given, the controller's nominal values
    only for what its law uses; a value the law would ignore is refused (one rule, one message)."""
    from toolbox.model.loader import load_model, resolve_model
    from toolbox.sim.simulate import controller_parameters, get_controller

    bare = resolve_model(dataclasses.replace(load_model(handle), nominal=(), name="bare"))
    values = {"m_b": 9.0, "I_b": 0.15, "a": 0.05, "m_w": 0.5, "I_s": 2.4e-3, "I_d": 1.3e-3, "m_c": 0.3,
              "l_c": 0.2, "R": 0.165, "r": 0.09}
    used = controller_parameters(get_controller("nn"), bare)
    assert set(used) < set(values) and "m_b" not in used
    res = _sim(bare, plant_params=values, controller_params={n: values[n] * 1.1 for n in used})
    cp = res.settings["controller_params"]
    assert all(cp[n] == pytest.approx(values[n] * 1.1, rel=1e-15) for n in used)
    assert all(cp[n] == values[n] for n in values if n not in used)  # recorded, never used
    with pytest.raises(UsageError) as exc:
        _sim(bare, plant_params=values, controller_params=values)
    msg = str(exc.value)
    assert "controller_params.m_b is not used by controller 'nn'" in msg and "no value" not in msg


# --------------------------------------------------------------------------- every command


def test_verify_takes_the_gains_of_the_users_scenario(robot_file, tmp_path):
    from toolbox.cli import verify

    path = _template(robot_file, tmp_path)
    path.write_text(path.read_text().replace("kd = [1.0, 1.0]", "kd = [2.5, 2.5]"))
    parser = argparse.ArgumentParser()
    verify.configure(parser)
    args = parser.parse_args(["--model", robot_file, "--scenario", str(path), "--out", str(tmp_path / "v")])
    _, settings = verify._settings(args)
    assert settings.gains_scenario == str(path)
    assert tuple(settings.region.kd) == (2.5, 2.5)
    args = parser.parse_args(["--out", str(tmp_path / "v")])
    assert verify._settings(args)[1].gains_scenario == "line"  # the paper's defaults are unchanged


def test_one_broadcasting_rule_for_gamma(handle):
    from toolbox.design.linearize import gains_vector

    gains = {"k1": 1.0, "k2": 3.0, "k3": 2.0, "K4": [18.0, 18.0], "kd": [1.0, 1.0]}
    g = gains_vector({**gains, "Gamma": [1.0, 1.0, 1.0]}, model=handle)  # the template's Gamma
    np.testing.assert_array_equal(g[7:], np.ones(12))
    np.testing.assert_array_equal(gains_vector({**gains, "Gamma": [0.5]}, model=handle)[7:], np.full(12, 0.5))
    # the same refusal, in the same words, from the simulator and the linearisation
    with pytest.raises(UsageError) as lin:
        gains_vector({**gains, "Gamma": [1.0, 2.0, 3.0]}, model=handle)
    with pytest.raises(UsageError) as sim:
        _sim(handle, overrides={"gains.Gamma": [1.0, 2.0, 3.0], "gains.W0": [0.0, 0.0, 0.0]})
    assert "has 3 entries but the controller model has 12 weights" in str(lin.value)
    assert "has 3 entries but the controller model has 12 weights" in str(sim.value)
    from toolbox.core.broadcast import per_weight

    problems: list[str] = []
    assert per_weight("x", [2.0, 2.0], 4, problems) == (2.0,) * 4 and not problems


@pytest.mark.slow
def test_linearize_cli_accepts_the_templates_gamma(robot_file, tmp_path):
    path = _template(robot_file, tmp_path)
    r = run_cli(["linearize", "--model", robot_file, "--scenario", path, "--loop", "closed", "--robust", "tanh",
                 "--json"])
    assert r.code == 0, r.stderr
    entry = json.loads(r.stdout)["scenarios"][0]
    assert entry["params"]["r"] == R_WHEEL and entry["params"]["m_b"] == M_CHASSIS


def test_campaign_scales_a_robot_parameter_the_scenario_does_not_restate(robot_file):
    from toolbox.studies import campaign as C

    spec = {"name": "mine", "scenario": "line", "controllers": ["nn"],
            "sample": {"method": "sobol", "seed": 1, "runs": 4, "chunk": 4},
            "vary": {"T": {"dist": "fixed", "value": 0.5},
                     "friction.step.time": {"dist": "fixed", "value": 0.2},
                     "chassis": {"keys": ["params.m_b"], "dist": "uniform", "low": 0.9, "high": 1.1, "mode": "scale"},
                     "wheel": {"keys": ["params.r"], "dist": "uniform", "low": 0.9, "high": 1.1, "mode": "scale"}}}
    loaded = C.load_spec(spec, models={"plant_model": robot_file, "controller_model": robot_file})
    base = loaded.scenarios[0].base_values
    assert base["params.m_b"] == M_CHASSIS and base["params.r"] == R_WHEEL  # the robot's, not the paper's r = 0.05


# --------------------------------------------------------------------------- reports


def test_the_study_report_names_the_users_robot_and_its_choices(handle):
    from toolbox.model.scenario import load_scenario
    from toolbox.report.study import build_document, render_markdown, report_data
    from toolbox.studies.study import RunRecord, RunSpec, Study

    spec = RunSpec("line", "nn", options=(("controller_model", handle), ("plant_model", handle)),
                   tables=(("main", "nn"),))
    study = Study([RunRecord(spec, "failed", "not run", {}, 0.0)], {"line": load_scenario("line")})
    data = report_data(study)
    text = render_markdown(build_document(data))
    assert "Robot `pioneer`" in text.splitlines()[0] and "Hu & Yang (2001): comparative study" not in text
    assert "mass centre on the wheel axle" not in text  # the paper's choice about d does not apply
    assert data.scenarios["line"]["params"]["r"] == R_WHEEL and "m" not in data.scenarios["line"]["params"]
    # the paper's report is unchanged
    paper = Study([RunRecord(RunSpec("line", "nn", tables=(("main", "nn"),)), "failed", "not run", {}, 0.0)],
                  {"line": load_scenario("line")})
    text = render_markdown(build_document(report_data(paper)))
    assert text.startswith("# Hu & Yang (2001): comparative study") and "mass centre on the wheel axle" in text


def test_the_papers_errata_only_for_the_papers_models():
    from derivation.export import errata_markdown

    md = errata_markdown({"pioneer": []})
    assert "## Model `pioneer`" not in md and "Not compared" in md and "`pioneer`" in md


@pytest.mark.slow
def test_the_derivation_of_a_user_model_has_no_errata(robot_file):
    from derivation.__main__ import _one_model

    name, _, out = _one_model(robot_file)
    assert name == "pioneer" and out["errata"] == []
    _, _, paper = _one_model("paper")
    assert paper["errata"]  # the paper's model is still compared
