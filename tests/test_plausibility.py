"""Plausibility checks (docs/scenario-format.md, "Plausibility checks"; toolbox.model.plausibility):
legal numbers that are almost certainly wrong are errors naming every problem at once, a merely
coarse step is a warning recorded in the scenario, the run's settings and metrics.json; the fast
binding of campaign samples applies the same rules; the committed scenarios and campaign specs
raise none of them."""
import json
import math
from pathlib import Path

import numpy as np
import pytest

from toolbox.design.gains import kinematic_closed_loop
from toolbox.model import plausibility as P
from toolbox.model.scenario import ScenarioError, load_scenario
from toolbox.model.scenario_fast import fast_overrides

ROOT = Path(__file__).resolve().parents[1]


def _problems(scn, overrides) -> list[str]:
    with pytest.raises(ScenarioError) as exc:
        scn.with_overrides(overrides)
    return exc.value.problems


# ----------------------------------------------------------------------------- angles


@pytest.mark.parametrize("key, value, scenario", [
    ("initial.theta", 90, "line"),
    ("initial.theta", -7.0, "circle"),
])
def test_degrees_in_the_initial_heading_are_refused(key, value, scenario):
    probs = _problems(load_scenario(scenario), {key: value})
    assert len(probs) == 1 and probs[0].startswith(f"{key} = {float(value)!r}") and "2 pi" in probs[0]


@pytest.mark.parametrize("scenario, spec", [
    ("line", {"reference.heading_deg": None, "reference.heading": 25.56}),
    ("circle", {"reference.start": None, "reference.start_angle": -90.0}),
    ("ellipse", {"reference.start": None, "reference.start_angle": 270.0}),
])
def test_degrees_in_a_radian_reference_key_are_refused_with_the_degree_key_named(scenario, spec):
    probs = _problems(load_scenario(scenario), spec)
    key = [k for k, v in spec.items() if v is not None][0].split(".")[1]
    assert any(f"{key} = " in p and f"{key}_deg" in p for p in probs), probs


def test_a_full_turn_is_still_an_angle():
    scn = load_scenario("line")
    for theta in (P.TWO_PI, -P.TWO_PI, 6.0):
        assert scn.with_overrides({"initial.theta": theta}).initial.theta == theta
    assert not math.isclose(np.nextafter(P.TWO_PI, 7.0), P.TWO_PI, rel_tol=0, abs_tol=0)
    _problems(scn, {"initial.theta": float(np.nextafter(P.TWO_PI, 7.0))})


# ----------------------------------------------------------------------------- the step


def test_a_step_longer_than_the_kinematic_time_constant_is_an_error_named_with_the_others():
    """circle with k1 = 10: lam = k1 = 10 1/s, dt = 0.2 s gives dt lam = 2 (checked with the scenario)."""
    probs = _problems(load_scenario("circle"), {"gains.k1": 10.0, "dt": 0.2, "initial.theta": 90})
    assert len(probs) == 2
    step = [p for p in probs if p.startswith("dt = 0.2")]
    assert step and "dt * lam = 2 > 1" in step[0] and "the kinematic pole k1 = 10" in step[0]


def test_dt_one_second_is_warned_about_by_the_velocity_loop():
    """dt = 1 s ran silently (exit 0). line: lam = K4[1] / I = 18 / 5 = 3.6 1/s for the velocity loop
    (checked when the run is bound to the built-in plant; a warning: an estimate at the plant's
    parameters, which a campaign samples), dt lam = 3.6 beyond RK4's limit; and the kinematic
    loop's lam = k1 = 1 1/s, dt lam = 1 (a warning: not above 1)."""
    from toolbox.sim.simulate import simulate

    over = {"dt": 1.0, "T": 2.0, "friction": None}
    warnings = simulate(scenario="line", controller="nn", overrides=over).settings["warnings"]
    assert len(warnings) == 2
    assert "the kinematic pole k1 = 1" in warnings[0] and "dt * lam = 1 > 0.5" in warnings[0]
    assert "K4[1] / I = 18 / 5" in warnings[1] and "dt * lam = 3.6 > 1" in warnings[1]
    assert "the run may diverge" in warnings[1]
    # the kinematic robot has no velocity loop
    res = simulate(scenario="line", controller="ideal-kinematic", overrides=over)
    assert res.settings["warnings"] == warnings[:1]


def test_a_coarse_step_is_a_warning_not_an_error():
    scn = load_scenario("circle").with_overrides({"gains.k1": 3.0, "dt": 0.2, "T": 2.0})  # dt k1 = 0.6
    assert len(scn.warnings) == 1 and "dt * lam = 0.6 > 0.5" in scn.warnings[0]
    assert scn.to_dict(derived=True)["derived"]["warnings"] == list(scn.warnings)
    fine = load_scenario("circle").with_overrides({"dt": 0.05, "T": 2.0})  # dt lam = 0.05
    assert fine.warnings == ()


def test_a_payload_drop_counts_with_the_lighter_robot():
    """ellipse: I = 5 before, 3.75 after its payload drop: lam = 18 / 3.75 = 4.8 1/s."""
    from toolbox.sim.simulate import simulate

    res = simulate(scenario="ellipse", controller="kinematic", overrides={"T": 0.42, "payload.time": 0.21, "dt": 0.21})
    # 0.21 * 4.8 = 1.008 (without the drop: 0.21 * 3.6 = 0.76)
    assert any("dt * lam = 1.01 > 1" in p and "K4[1] / I = 18 / 3.75" in p for p in res.settings["warnings"])
    res = simulate(scenario="ellipse", controller="kinematic", overrides={"T": 0.4, "payload.time": 0.2, "dt": 0.2})
    assert len(res.settings["warnings"]) == 1 and "dt * lam = 0.96 > 0.5" in res.settings["warnings"][0]


def test_rk4_error_is_the_amplification_against_the_exponential():
    """An independent route: RK4's four stages applied to x' = -x for one step of dt = rho."""
    for rho in (0.1, 0.5, 1.0, 2.0):
        f = lambda x: -x  # noqa: E731
        k1 = f(1.0)
        k2 = f(1.0 + rho / 2 * k1)
        k3 = f(1.0 + rho / 2 * k2)
        k4 = f(1.0 + rho * k3)
        x1 = 1.0 + rho / 6 * (k1 + 2 * k2 + 2 * k3 + k4)
        assert P.rk4_error(rho) == pytest.approx(abs(x1 / math.exp(-rho) - 1.0), rel=1e-9)
    assert P.rk4_error(P.RK4_LIMIT) > 0 and abs(1 - P.RK4_LIMIT + P.RK4_LIMIT**2 / 2 - P.RK4_LIMIT**3 / 6
                                                + P.RK4_LIMIT**4 / 24) == pytest.approx(1.0, abs=1e-3)


def test_the_kinematic_rate_is_the_fastest_linearised_pole():
    """At omega_r = 0 the kinematic estimate is exact: the largest |eigenvalue| of the linearised
    loop A0 + B0 K(k) (toolbox.design.gains, an independent matrix route)."""
    rng = np.random.default_rng(19)
    for _ in range(50):
        k1, k2, k3 = rng.uniform(0.1, 20.0, 3)
        v_r, d = rng.uniform(0.05, 3.0), rng.uniform(-0.3, 0.3)
        lam, _what = P.fastest_rate(k1=k1, k2=k2, k3=k3, K4=(1e-9, 1e-9), m=1.0, I=1.0, d=d, v_r=v_r)
        exact = np.abs(np.linalg.eigvals(kinematic_closed_loop(k1, k2, k3, v_r, 0.0, d))).max()
        assert lam == pytest.approx(exact, rel=1e-9)


@pytest.mark.slow
def test_the_estimate_is_within_a_factor_two_of_the_exact_closed_loop():
    """Against the exact linearisation of the whole closed loop (kinematic + velocity loop, SymPy
    Jacobians; toolbox.design.linearize), paper model at d = 0: the documented estimate
    diag(m, I) for Mbar, no coupling, is within a factor 2 of the fastest |pole|."""
    from toolbox.design.linearize import linearize
    from toolbox.model.scenario import RobotParams

    rng = np.random.default_rng(5)
    for _ in range(6):
        k1, k2, k3 = rng.uniform(0.5, 5.0, 3)
        K4 = tuple(rng.uniform(1.0, 50.0, 2))
        m, I, v_r = rng.uniform(1.0, 20.0), rng.uniform(0.1, 10.0), rng.uniform(0.1, 2.0)  # noqa: E741
        lin = linearize("closed", v_r=v_r, gains={"k1": k1, "k2": k2, "k3": k3, "K4": list(K4)},
                        params=RobotParams(m, I, 0.5, 0.05, 0.0), model="paper")
        exact = np.abs(np.linalg.eigvals(lin.A)).max()
        lam, _ = P.fastest_rate(k1=k1, k2=k2, k3=k3, K4=K4, m=m, I=I, d=0.0, v_r=v_r)
        assert 0.5 <= lam / exact <= 2.0, (lam, exact)


def test_control_period_and_dt_longer_than_the_run_are_errors():
    from toolbox.errors import UsageError
    from toolbox.sim.simulate import simulate

    with pytest.raises(ScenarioError, match="must not exceed T"):
        load_scenario("circle").with_overrides({"T": 0.01, "dt": 0.02})
    with pytest.raises(UsageError, match="control_period = 0.05 must not exceed the run's length"):
        simulate(scenario="circle", controller="nn", overrides={"T": 0.01}, control_period=0.05)


# ----------------------------------------------------------------------------- the fast binding


def test_the_fast_binding_applies_the_same_rules():
    scn = load_scenario("line")
    for var in ({"initial.theta": 90.0}, {"gains.k1": 3000.0}, {"gains.k3": 3000.0}):
        assert fast_overrides(scn, var) is None, var  # the full route then names the problem
        _problems(scn, var)
    coarse = load_scenario("line").with_overrides({"dt": 0.01})  # lam = k1 = 1: dt lam = 0.01
    var = {"gains.k1": 60.0}  # dt lam = 0.6, a warning
    fast = fast_overrides(coarse, var)
    assert fast is not None and fast.warnings == coarse.with_overrides(var).warnings != ()
    back = fast_overrides(fast, {"gains.k1": 1.0})
    assert back is not None and back.warnings == ()


def test_fast_and_full_routes_agree_on_random_variations():
    base = load_scenario("circle").with_overrides({"dt": 0.05, "T": 1.0})
    rng = np.random.default_rng(7)
    for _ in range(200):
        var = {"gains.k1": float(rng.uniform(0.1, 40.0)), "gains.k3": float(rng.uniform(0.1, 60.0)),
               "params.d": float(rng.uniform(-0.5, 0.5)), "params.m": float(rng.uniform(1.0, 20.0)),
               "initial.theta": float(rng.uniform(-8.0, 8.0))}
        fast = fast_overrides(base, var)
        try:
            full = base.with_overrides(var)
        except ScenarioError:
            assert fast is None, var
            continue
        assert fast is not None and fast.warnings == full.warnings, var


def test_a_batch_sample_gets_its_own_velocity_warning():
    """simulate_batch (and the campaign's binding) binds every variation through the simulator's _bind:
    the velocity-loop rule is judged per sample, at its parameters."""
    from toolbox.sim.simulate import simulate_batch

    results = simulate_batch(scenario="circle", controller="kinematic", overrides={"T": 0.05, "dt": 0.01},
                             variations=[{"params.I": 5.0}, {"params.I": 0.1}])  # 18 / 0.1 * 0.01 = 1.8
    assert "warnings" not in results[0].settings
    assert len(results[1].settings["warnings"]) == 1 and "dt * lam = 1.8 > 1" in results[1].settings["warnings"][0]


# ----------------------------------------------------------------------------- what is committed


@pytest.mark.parametrize("source", ["line", "circle", "ellipse", pytest.param(
    str(ROOT / "examples/robots/tool_point_route.toml"), marks=pytest.mark.slow)])  # slow: derives the model
def test_committed_scenarios_raise_no_warning(source):
    from toolbox.sim.simulate import _prepare

    assert load_scenario(source).warnings == ()
    for dt in (None, 0.01):  # as given, and as `study --quick` runs it
        over = {} if dt is None else {"dt": dt}
        models = {} if source in ("line", "circle", "ellipse") else \
            dict.fromkeys(("plant_model", "controller_model"), str(ROOT / "examples/robots/tool_point.py"))
        assert _prepare(source, "nn", overrides=over, **models).warnings == ()


@pytest.mark.slow
@pytest.mark.parametrize("spec", sorted(p.name for p in (ROOT / "campaigns").glob("*.toml")
                                         if not p.name.startswith("tune-")))  # tune-*.toml: tuning specs
def test_committed_campaigns_and_their_samples_raise_no_warning(spec):
    from toolbox.studies.campaign import draws, load_spec, variations

    campaign = load_spec(ROOT / "campaigns" / spec, runs=64)
    for index, plan in enumerate(campaign.scenarios):
        base = plan.scenario()
        assert base.warnings == ()
        _, values = draws(campaign, index)
        for var in variations(values, range(64)):
            scn = fast_overrides(base, var) or base.with_overrides(var)
            assert scn.warnings == ()
            assert P.velocity_step_findings(dt=scn.dt, K4=scn.gains.K4, m=scn.params.m, I=scn.params.I,
                                            payload=scn.payload) == ([], [])


def test_simulate_prints_and_records_a_warning(tmp_path, run_cli):
    run = run_cli(["simulate", "--scenario", "circle", "--controller", "kinematic", "--dt", "0.2", "--set", "T=0.4",
                   "--out", tmp_path])
    assert run.code == 0, run.stderr
    assert "warning: dt = 0.2 s against the closed loop's fastest time constant" in run.stderr
    doc = json.loads((tmp_path / "metrics.json").read_text())
    assert len(doc["settings"]["warnings"]) == 1 and "dt * lam = 0.72" in doc["settings"]["warnings"][0]
    quiet = run_cli(["simulate", "--scenario", "circle", "--controller", "kinematic", "--set", "T=0.05"])
    assert quiet.code == 0 and "warning" not in quiet.stderr
