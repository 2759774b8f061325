"""Holes a hostile test found (issue 19, point 6): model validation before any SymPy solve,
type checks at the front door.  Each test failed on the code before its fix."""
from __future__ import annotations

import dataclasses
import time

import pytest
import sympy as sp

from derivation import symbols as S
from derivation.dynamics import derive_dynamics
from derivation.model import ModelError
from derivation.models import check_model, com, paper
from toolbox.errors import UsageError
from toolbox.model.loader import ModelReferenceError, resolve_model


def _with_chassis(name: str, **changes):
    base = com()
    return dataclasses.replace(base, name=name, bodies=(dataclasses.replace(base.bodies[0], **changes),))


# --------------------------------------------------------------------------- 1. before any SymPy solve


def test_singular_mass_matrix_is_named_before_the_solve():
    """A chassis without mass or inertia: Mbar = 0.  Before: derive_dynamics raised SymPy's
    NonInvertibleMatrixError from Mbar.LUsolve; check_model accepted the model."""
    model = _with_chassis("massless", mass=0, inertia=0)
    with pytest.raises(ModelError, match=r"Mbar = S\^T M S is not positive definite") as exc:
        check_model(model)
    assert "carries no kinetic energy" in str(exc.value)
    with pytest.raises(ModelError, match="not positive definite"):
        derive_dynamics(model)
    with pytest.raises(ModelReferenceError, match="not positive definite"):
        resolve_model(model)


def test_mass_matrix_without_yaw_inertia_is_singular():
    """All the mass on the wheel axle, no inertia (the paper's robot with I = m d^2): turning
    on the spot (v = 0, omega != 0) moves no mass, so Mbar = diag(m, 0) is singular although
    the mass is positive."""
    base = paper()
    model = dataclasses.replace(base, name="no-yaw", bodies=(dataclasses.replace(base.bodies[0], inertia=0),))
    with pytest.raises(ModelError, match="not positive definite"):
        check_model(model)
    # the same body on the pose point, a distance d ahead of the axle, turns with m d^2
    check_model(_with_chassis("ahead", inertia=0))


def test_singular_frame_is_named_before_the_solve():
    """The constraint is the forward speed itself: [A; V] is singular, S does not exist."""
    base = com()
    forward = sp.cos(S.theta) * S.xdot + sp.sin(S.theta) * S.ydot
    model = dataclasses.replace(base, name="no-frame", constraints=(2 * forward,))
    with pytest.raises(ModelError, match=r"the frame \[A; V\] .* is singular"):
        check_model(model)


def test_huge_expression_is_refused_at_once():
    """An inertia of ~300 nodes took 90 s of derivation (the hostile one: a traceback after 160 s)."""
    huge = S.I * sum(S.d**k / sp.factorial(k) for k in range(60))
    model = _with_chassis("huge", inertia=huge)
    t0 = time.perf_counter()
    with pytest.raises(ModelError, match="body chassis: inertia: expression too large"):
        check_model(model)
    with pytest.raises(ModelError, match="expression too large"):
        derive_dynamics(model)
    assert time.perf_counter() - t0 < 5


def test_too_many_coordinates_are_refused():
    from derivation.model import coordinate

    extra = tuple(coordinate(f"z{i}") for i in range(20))
    model = dataclasses.replace(com(), name="many", coordinates=com().coordinates + extra)
    with pytest.raises(ModelError, match="23 generalized coordinates"):
        check_model(model)


# --------------------------------------------------------------------------- 2. accepted though wrong


@pytest.mark.parametrize("changes, text", [
    ({"mass": -3}, "body chassis: mass -3 must be a real number >= 0"),
    ({"mass": -S.m}, "body chassis: mass -m is negative"),
    ({"mass": S.m * (2 + sp.sin(S.theta))}, "depends on theta (a coordinate or a rate)"),
    ({"mass": S.m * (1 + S.x**2)}, "depends on x (a coordinate or a rate)"),
    ({"mass": 3}, "the term 3 carries no physical parameter"),
    ({"inertia": S.I + 1}, "the term 1 carries no physical parameter"),
])
def test_wrong_masses_are_refused(changes, text):
    with pytest.raises(ModelError) as exc:
        check_model(_with_chassis("wrong", **changes))
    assert text in str(exc.value)


def test_negative_inertia_at_the_nominal_values_is_refused():
    I_c = sp.Symbol("I_c", positive=True)
    base = com()
    model = dataclasses.replace(
        base, name="neg-nominal", parameters=(*base.parameters, I_c), nominal={"m": 10.0, "d": 1.0, "I_c": 1.0},
        bodies=(dataclasses.replace(base.bodies[0], inertia=I_c - S.m * S.d**2),))
    with pytest.raises(ModelError, match="inertia I_c - d\\*\\*2\\*m is negative at the nominal values"):
        check_model(model)
    ok = dataclasses.replace(model, nominal={"m": 10.0, "d": 0.1, "I_c": 1.0})
    assert check_model(ok).name == "neg-nominal"


EXITING = '''
import sys
from derivation.models import com

def quits():
    sys.exit(0)

def robot():
    return com()
'''


def test_factory_calling_sys_exit_is_an_error_naming_it(tmp_path):
    from tests.conftest import run_cli

    path = tmp_path / "robots.py"
    path.write_text(EXITING)
    with pytest.raises(ModelReferenceError, match=r"robots.py:quits' called sys.exit\(0\) instead of returning"):
        resolve_model(f"{path}:quits")
    res = run_cli(["simulate", "--scenario", "line", "--controller", "nn", "--model", f"{path}:quits",
                   "--set", "T=0.5", "--out", str(tmp_path / "out")])
    assert res.code == 2, (res.code, res.stderr)
    assert "called sys.exit(0)" in res.stderr and "Traceback" not in res.stderr
    assert not (tmp_path / "out").exists()


def test_model_file_exiting_at_import_is_an_error(tmp_path):
    path = tmp_path / "exits.py"
    path.write_text("import sys\nsys.exit(3)\n")
    with pytest.raises(ModelReferenceError, match=r"called sys.exit\(3\) while being imported"):
        resolve_model(f"{path}:robot")


def test_cli_singular_model_exits_2_without_traceback(tmp_path):
    from tests.conftest import run_cli

    path = tmp_path / "robots.py"
    path.write_text("import dataclasses\nfrom derivation.models import com\n"
                    "def robot():\n    b = com().bodies[0]\n"
                    "    return dataclasses.replace(com(), name='flat', bodies=(dataclasses.replace(b, mass=0, "
                    "inertia=0),))\n")
    for argv in (["simulate", "--scenario", "line", "--controller", "nn", "--set", "T=0.5"], ["linearize"]):
        res = run_cli([*argv, "--model", f"{path}:robot", "--out", str(tmp_path / "out")])
        assert res.code == 2, (argv, res.code, res.stderr[-2000:])
        assert "not positive definite" in res.stderr and "Traceback" not in res.stderr


# --------------------------------------------------------------------------- 3. type checks at the front door


@pytest.mark.parametrize("bad", [None, 1, "x", {}])
def test_compute_metrics_names_a_wrong_argument(bad):
    import toolbox

    with pytest.raises(UsageError, match=r"compute_metrics: result must be a toolbox.SimulationResult .*got "
                                         + type(bad).__name__):
        toolbox.compute_metrics(bad)


def test_compute_metrics_batch_names_each_wrong_entry():
    import toolbox

    with pytest.raises(UsageError) as exc:
        toolbox.compute_metrics_batch([None, 1], threads=0)
    text = str(exc.value)
    assert "results[0] must be a toolbox.SimulationResult, got NoneType" in text
    assert "results[1] must be a toolbox.SimulationResult, got int" in text and "threads" in text


def test_simulate_cache_must_be_a_function_cache():
    import toolbox

    with pytest.raises(UsageError, match=r"cache must be a toolbox.codegen.cache.FunctionCache or None.*got str "
                                         r"'/tmp/x'"):
        toolbox.simulate(scenario="circle", controller="nn", cache="/tmp/x", overrides={"T": 0.01})


@pytest.mark.parametrize("option, value, n", [("gamma", [1.0] * 1000, 1000), ("W0", [0.0] * 4, 4),
                                              ("gamma", [1.0, 1.0], 2)])
def test_weight_options_are_a_scalar_or_one_value_per_weight(option, value, n):
    import toolbox

    with pytest.raises(UsageError) as exc:
        toolbox.simulate(scenario="circle", controller="nn", overrides={"T": 0.01}, **{option: value})
    assert (f"{option} has {n} entries but the controller model 'paper' has 3 weights: give one number (the same "
            "for every weight) or exactly 3 values") in str(exc.value)


def test_weight_options_keep_their_meaning():
    """A scalar is every weight's value; three values are one per weight (unchanged)."""
    import toolbox

    res = toolbox.simulate(scenario="circle", controller="nn", overrides={"T": 0.01}, gamma=2.0, W0=[0.1, 0.2, 0.3])
    assert res.settings["gamma"] == [2.0, 2.0, 2.0] and res.settings["W0"] == [0.1, 0.2, 0.3]
    assert res.W[0].tolist() == [0.1, 0.2, 0.3]


def test_run_campaign_names_its_arguments():
    import toolbox

    with pytest.raises(UsageError) as exc:
        toolbox.run_campaign(None, work_dir=3, workers=0)
    text = str(exc.value)
    assert "the campaign spec must be a CampaignSpec, a mapping (the TOML's tables) or the path of a TOML file, " \
           "got NoneType None" in text
    assert "work_dir must be the path of a directory" in text and "got int 3" in text
    assert "workers must be an integer >= 1, got 0" in text


def test_run_campaign_work_dir_that_is_a_file_is_refused_before_any_run(tmp_path):
    import toolbox

    spec = {"controllers": ["nn"], "sample": {"runs": 2, "chunk": 2}, "scenario": [{"base": "circle"}]}
    for bad in ("/dev/null", tmp_path / "file" / "below"):
        (tmp_path / "file").write_text("mine")
        with pytest.raises(UsageError, match="is not a directory"):
            toolbox.run_campaign(spec, work_dir=bad)
    assert (tmp_path / "file").read_text() == "mine"


# --------------------------------------------------------------------------- 4. study --verify-report


def _verify_pair(folder, *, md="# Lyapunov decrease\n", doc=None):
    import json

    folder.mkdir(parents=True, exist_ok=True)
    (folder / "verify.md").write_text(md)
    doc = {"format": "nhbot-lyapunov-verify/1", "checks": [{"controller": "nn", "verdict": "ok"}],
           "trajectories": [], "notes": []} if doc is None else doc
    (folder / "verify.json").write_text(doc if isinstance(doc, str) else json.dumps(doc))
    return folder / "verify.md"


@pytest.mark.parametrize("md, doc, text", [
    ("", None, "verify.md: empty"),
    ("# ok\n", "[1, 2]", "must be an object with format 'nhbot-lyapunov-verify/1'"),
    ("# ok\n", "NaN", "not a JSON document (NaN is not JSON"),
    ("# ok\n", "garbage{", "not a JSON document"),
    ("# ok\n", {"format": "x", "checks": [3]}, "'format' must be 'nhbot-lyapunov-verify/1', got the string 'x'"),
    ("# ok\n", {"format": "nhbot-lyapunov-verify/1", "checks": [3], "trajectories": [], "notes": []},
     "checks[0]: must be an object, got the number 3"),
])
def test_verify_report_is_checked_before_the_study(tmp_path, md, doc, text):
    from tests.conftest import run_cli

    path = _verify_pair(tmp_path / "lyapunov", md=md, doc=doc)
    res = run_cli(["study", "--quick", "--scenario", "line", "--controller", "nn", "--out", tmp_path / "study",
                   "--verify-report", path, "--errata", "none", "--linearization", "none", "--quiet"])
    assert res.code == 2, (res.code, res.stderr[-1500:])
    assert "--verify-report:" in res.stderr and text in res.stderr, res.stderr
    assert not (tmp_path / "study").exists()


def test_verify_report_garbage_and_a_lone_file_are_named(tmp_path):
    from toolbox.report.inputs import verify_report_problems

    (tmp_path / "garbage.md").write_bytes(b"\xff\xfe\x00 not text")
    problems, link = verify_report_problems(tmp_path / "garbage.md")
    assert link is None
    assert any("garbage.json: missing" in p for p in problems)
    assert any("garbage.md: not UTF-8 text" in p for p in problems)
    good = _verify_pair(tmp_path / "ok")
    assert verify_report_problems(good) == ([], good)
    assert verify_report_problems(good.with_suffix(".json")) == ([], good)


# --------------------------------------------------------------------------- 5. absurd values, metrics of 1 step


@pytest.mark.parametrize("setting, text", [
    ("params.r=1e-320", "params.r = 1e-320 is a subnormal number"),
    ("params.r=1e-12", "params.r = 1e-12 is below 1e-09"),
    ("params.m=1e300", "params.m = 1e+300 is beyond 1e+09 in magnitude"),
    ("initial.v=1e308", "initial.v = 1e+308 is beyond 1e+09 in magnitude"),
    ("gains.k1=5e-324", "gains.k1 = 5e-324 is a subnormal number"),
])
def test_absurd_values_are_errors(setting, text):
    from tests.conftest import run_cli

    res = run_cli(["simulate", "--scenario", "circle", "--controller", "nn", "--set", "T=0.01", "--set", setting])
    assert res.code == 2, (res.code, res.stderr)
    assert text in res.stderr and "Traceback" not in res.stderr


def test_absurd_plant_parameters_are_errors():
    import toolbox

    with pytest.raises(UsageError) as exc:
        toolbox.simulate(scenario="circle", controller="nn", overrides={"T": 0.01},
                         plant_params={"r": 1e-320, "m": 1e12})
    text = str(exc.value)
    assert "plant_params.r = 1e-320 is a subnormal number" in text
    assert "plant_params.m = 1000000000000.0 is beyond 1e+09" in text


def test_ordinary_small_values_stay_valid():
    from toolbox.core import checks

    problems: list[str] = []
    assert checks.finite_number("x", 1e-300, problems) == 1e-300 and checks.finite_number("x", 0.0, problems) == 0.0
    assert checks.finite_vector("v", [0.0, 1e-12], problems) == (0.0, 1e-12)
    assert checks.physical_magnitude("params.d", 1e-12, problems) and not problems


def _one_step(n_steps: int, tau):
    import numpy as np

    from toolbox.sim.result import SimulationResult

    t = np.arange(n_steps + 1) * 0.001
    ref = np.zeros((n_steps + 1, 7))
    ref[:, 0] = t
    ref[:, 3] = 1.0
    q = np.column_stack([t, np.full_like(t, 0.5), np.zeros_like(t)])
    nu = np.tile([1.0, 0.0], (n_steps + 1, 1))
    return SimulationResult(scenario="s", controller="c", t=t, q=q, nu=nu, W=np.zeros((n_steps + 1, 0)),
                            tau=np.asarray(tau, dtype=float), reference=ref, vc=nu.copy())


@pytest.mark.parametrize("backend", ["numpy", "auto"])
def test_torque_variation_needs_two_counted_steps(backend):
    """T = 2 dt: the second half holds one step, there is no consecutive pair: None (it was 0.0,
    a variation measured over no pair).  T = 4 dt: steps 2 and 3 are counted, |dtau| = 3 + 4
    over t_N - t_2 = 0.002 s = 3500 N m/s."""
    from toolbox.analysis.metrics import compute_metrics, undefined_metrics

    for res in (_one_step(1, [[1.0, 2.0]]), _one_step(2, [[1.0, 2.0], [5.0, 9.0]])):
        m = compute_metrics(res, backend=backend)
        assert m["torque_variation_rate"] is None
        why = undefined_metrics(res, m)["torque_variation_rate"]
        assert why.startswith("needs at least two steps in the second half of the run"), why
    res = _one_step(4, [[0.0, 0.0], [0.0, 0.0], [1.0, 2.0], [4.0, 6.0]])
    assert compute_metrics(res, backend=backend)["torque_variation_rate"] == pytest.approx(3500.0, rel=1e-12)


def test_cli_says_why_a_metric_is_null(tmp_path):
    from tests.conftest import run_cli

    res = run_cli(["simulate", "--scenario", "circle", "--controller", "nn", "--set", "T=0.001", "--set", "dt=0.001"])
    assert res.code == 0, res.stderr
    assert '"torque_variation_rate": null' in res.stdout
    assert "note: torque_variation_rate is null: needs at least two steps in the second half" in res.stderr
    assert "NaN" not in res.stdout


# --------------------------------------------------------------------------- 6. campaign distributions


def test_campaign_distribution_fields_are_type_and_range_checked_at_once():
    from toolbox.studies.campaign import load_spec

    spec = {"controllers": ["nn"], "sample": {"runs": 4, "chunk": 4}, "scenario": [{"base": "circle"}],
            "vary": {"inertia": {"keys": ["params.I"], "dist": "uniform", "low": 0.7, "high": -5, "mode": "scale"},
                     "x": {"keys": ["initial.x"], "dist": "uniform", "low": "0.7", "high": 1.3},
                     "mass": {"keys": ["params.m"], "dist": "uniform", "low": 1e-320, "high": 1.3,
                              "mode": "scale"}}}
    with pytest.raises(UsageError) as exc:
        load_spec(spec)
    text = str(exc.value)
    assert "vary.inertia: low = 0.7 must be < high = -5.0" in text
    assert "vary.x.low must be a finite number, got '0.7'" in text
    assert "vary.mass.low = 1e-320 is a subnormal number" in text


def test_campaign_support_beyond_physical_values_is_refused():
    from toolbox.studies.campaign import load_spec

    spec = {"controllers": ["nn"], "sample": {"runs": 4, "chunk": 4}, "scenario": [{"base": "circle"}],
            "vary": {"mass": {"keys": ["params.m"], "dist": "uniform", "low": 0.5, "high": 1e300, "mode": "scale"}}}
    with pytest.raises(UsageError, match=r"params.m = .* is beyond 1e\+09 in magnitude"):
        load_spec(spec)


def test_streaming_metrics_agree_on_a_run_too_short_for_the_torque_variation():
    """The campaign's engine (streaming metrics) follows the same rule: NaN (its None) for T = 2 dt."""
    import math

    import toolbox
    from toolbox.analysis.streaming import simulate_metrics

    over = {"T": 0.002, "dt": 0.001}
    got = simulate_metrics(scenario="circle", controller="nn", variations=[{}], overrides=over, metrics_engine="scalar")
    assert math.isnan(got["torque_variation_rate"][0])
    want = toolbox.compute_metrics(toolbox.simulate(scenario="circle", controller="nn", overrides=over))
    assert want["torque_variation_rate"] is None
    assert got["rms_wheel_torque"][0] == pytest.approx(want["rms_wheel_torque"], rel=1e-12)


@pytest.mark.parametrize("key, value, text", [("params.m", 1e300, "beyond 1e+09"),
                                              ("params.r", 1e-320, "subnormal"),
                                              ("initial.v", 1e308, "beyond 1e+09")])
def test_fast_binding_refuses_absurd_values_like_the_validator(key, value, text):
    """The campaign's sample binding (toolbox.model.scenario_fast) checks a sample by the
    validator's rules, the magnitudes too; before, a sample after the first one ran."""
    from toolbox.analysis.streaming import simulate_metrics
    from toolbox.model.scenario import load_scenario
    from toolbox.model.scenario_fast import fast_overrides

    ok = 1.0 if key != "initial.v" else 0.0
    scn = load_scenario("circle")
    assert fast_overrides(scn, {key: ok}) is not None and fast_overrides(scn, {key: value}) is None
    with pytest.raises(UsageError) as exc:
        simulate_metrics(scenario="circle", controller="nn", overrides={"T": 0.01},
                         variations=[{key: ok}, {key: ok}, {key: value}, {key: ok}])
    assert all(p.startswith("variation 2:") for p in exc.value.problems), exc.value.problems
    assert text in str(exc.value)


def test_high_power_of_a_compound_base_is_refused_at_once():
    """``(I + m d^2)**1000`` has 7 nodes but expands to 1001 terms."""
    model = _with_chassis("power", inertia=(S.I + S.m * S.d**2) ** 1000)
    t0 = time.perf_counter()
    with pytest.raises(ModelError, match=r"body chassis: inertia: the power \(I \+ d\*\*2\*m\)\*\*1000 is too high"):
        check_model(model)
    assert time.perf_counter() - t0 < 5
    check_model(_with_chassis("square", inertia=(S.I + S.m * S.d**2) ** 2 / S.I))  # a modest power is fine
