"""The learning-law remedies (toolbox.sim.antiwindup): freeze while saturated, projection of W."""
from __future__ import annotations

import dataclasses

import numpy as np
import pytest

from toolbox.errors import UsageError
from toolbox.sim import simulate as S
from toolbox.sim.integrator import layout
from toolbox.sim.options import SimOptions

#: line with a friction step (+5 N m at 2 s) that 0.1 N m per wheel cannot beat: nn winds up
WINDUP = dict(scenario="line", controller="nn", torque_limit=0.1,
              overrides={"friction.step.value": 5.0, "friction.step.time": 2.0, "T": 12.0})
#: circle with a limit it hits part of the time, control held for 10 ms (the command, hence the
#: recorded torque and the weight rate, is constant over each step)
HELD = dict(scenario="circle", controller="nn", torque_limit=0.3, control_period=0.01, overrides={"T": 1.5})


def _excursion(res) -> np.ndarray:
    W = np.asarray(res.W)
    return np.linalg.norm(W - W[0], axis=1)


def test_default_plan_name_key_and_settings_are_those_of_before():
    prep = S._prepare("circle", "nn", **S._defaults(), overrides={"T": 0.5})
    plan = prep.plan
    assert not plan.antiwindup and "antiwindup" not in plan.to_dict() and not plan.name.endswith("_aw")
    assert "antiwindup" not in layout(plan, prep.options.cinfo, prep.options.pinfo).c
    assert "learning" not in prep.settings.to_dict()
    aw = S._prepare("circle", "nn", **{**S._defaults(), "projection_bound": 2.0}, overrides={"T": 0.5})
    assert aw.plan.antiwindup and aw.plan.name == plan.name + "_aw" and aw.plan.to_dict()["antiwindup"] is True
    assert aw.settings.to_dict()["learning"] == {"projection_bound": 2.0}
    # the remedies' plan differs from the default one only in that switch
    assert dataclasses.replace(aw.plan, antiwindup=False) == plan


def test_remedies_that_never_act_give_the_default_trajectory_bit_for_bit():
    kw = dict(scenario="circle", controller="nn", torque_limit=1e9, overrides={"T": 0.5})
    base = S.simulate(**kw)
    idle = S.simulate(**kw, freeze_when_saturated=True, projection_bound=1e9)
    assert idle.settings["step_function"].endswith("_aw") and not base.settings["step_function"].endswith("_aw")
    for name in ("q", "nu", "W", "tau", "vc"):
        assert np.array_equal(getattr(base, name), getattr(idle, name)), name


def test_freeze_zero_weight_rate_exactly_on_saturated_steps():
    res = S.simulate(**HELD, freeze_when_saturated=True)
    plain = S.simulate(**HELD)
    lim = HELD["torque_limit"]
    for r, frozen in ((res, True), (plain, False)):
        tau, W = np.asarray(r.tau), np.asarray(r.W)
        sat = np.any(np.abs(tau) == lim, axis=1)  # the held command clipped to the limit
        dW = np.abs(np.diff(W, axis=0)).max(axis=1)
        assert 0.1 < sat.mean() < 0.9  # saturated part of the time, not always
        assert np.all(dW[~sat] > 0)  # learning while unsaturated
        if frozen:
            assert np.all(dW[sat] == 0)
        else:  # the plain law keeps learning while saturated: the check above can fail
            assert np.mean(dW[sat] > 0) > 0.9


def test_projection_keeps_the_weights_in_the_ball_that_the_plain_law_leaves():
    gamma = [5.0, 0.5, 2.0]  # a non-uniform metric for the operator
    plain = S.simulate(scenario="circle", controller="nn", overrides={"T": 2.0}, gamma=gamma)
    bound = 0.25 * float(_excursion(plain).max())
    proj = S.simulate(scenario="circle", controller="nn", overrides={"T": 2.0}, gamma=gamma, projection_bound=bound)
    exc = _excursion(proj)
    assert _excursion(plain).max() > 3 * bound
    assert np.all(exc <= bound * (1 + 1e-12))
    assert np.mean(exc >= bound * (1 - 1e-6)) > 0.2  # it reaches the boundary and is held there


def test_windup_plain_weights_grow_remedies_keep_them_bounded():
    plain = S.simulate(**WINDUP)
    frozen = S.simulate(**WINDUP, freeze_when_saturated=True)
    proj = S.simulate(**WINDUP, projection_bound=3.0)
    e = _excursion(plain)
    n = e.size
    assert plain.success and e[-1] > 3.0 and e[-1] > 2.5 * e[n // 2] > 0  # grows, faster than linearly
    # saturated from the start: with the freeze the weights never move (every RK4 stage saturated)
    assert np.array_equal(np.asarray(frozen.W), np.repeat(np.asarray(frozen.W)[:1], n, axis=0))
    ep = _excursion(proj)
    assert np.all(ep <= 3.0 * (1 + 1e-12)) and ep[-1] >= 3.0 * (1 - 1e-9)


def test_bad_option_values_name_each_problem():
    with pytest.raises(UsageError) as exc:
        SimOptions(freeze_when_saturated="yes", projection_bound=-1.0)
    text = str(exc.value)
    assert "freeze_when_saturated" in text and "projection_bound" in text
    for bad in (0.0, float("nan"), float("inf"), "3"):
        with pytest.raises(UsageError, match="projection_bound"):
            SimOptions(projection_bound=bad)
    with pytest.raises(UsageError, match="freeze_when_saturated"):
        SimOptions(freeze_when_saturated=1)


def test_remedies_refused_where_they_do_not_apply():
    with pytest.raises(UsageError) as exc:
        S.simulate(scenario="circle", controller="kinematic", torque_limit=1.0, freeze_when_saturated=True,
                   projection_bound=1.0, overrides={"T": 0.5})
    problems = exc.value.problems
    assert any("freeze_when_saturated" in p and "'kinematic'" in p for p in problems)
    assert any("projection_bound" in p and "'kinematic'" in p for p in problems)
    with pytest.raises(UsageError, match="freeze_when_saturated needs a torque limit"):
        S.simulate(scenario="circle", controller="nn", freeze_when_saturated=True, overrides={"T": 0.5})


def test_projection_check_holds_and_detects_a_broken_assumption():
    from toolbox.analysis.antiwindup import projection_check

    r = projection_check(samples=2000, seed=1)
    assert r["ok"] and r["violations"] == 0 and r["active_samples"] > 200
    assert r["phi_outside_ball"]["positive_cross_terms"] > 0


def test_projection_operator_independently():
    """The operator against the textbook formula written out here (not the module's)."""
    from toolbox.sim.antiwindup import projection

    rng = np.random.default_rng(3)
    for _ in range(200):
        Wc, G = rng.normal(size=3), np.exp(rng.normal(size=3))
        d = rng.normal(size=3)
        W = Wc + 2.0 * (1 + 1e-9) * d / np.linalg.norm(d)  # on the boundary of the ball of radius 2 (a hair out)
        u = rng.normal(size=3)
        grad = 2 * (W - Wc)
        Gm = np.diag(G)
        expected = u - Gm @ np.outer(grad, grad) @ u / (grad @ Gm @ grad) if grad @ u > 0 else u
        got = projection(W, u, G, Wc, 2.0)
        assert np.allclose(got, expected, rtol=1e-12, atol=1e-12)
        assert grad @ got <= 1e-12 * np.linalg.norm(grad) * np.linalg.norm(u)  # never outward
    inside = projection(np.zeros(3), np.ones(3), np.ones(3), np.zeros(3), 2.0)
    assert np.array_equal(inside, np.ones(3))


@pytest.mark.slow
def test_freeze_leftover_from_the_derivation():
    from toolbox.analysis.antiwindup import freeze_check

    r = freeze_check("paper")
    assert r["ok"] and r["leftover_is_phi_tilde_Y_c_T_e_c"] and r["leftover_free_of_W"]


def test_windup_study_comparison():
    from toolbox.report.antiwindup import windup_section
    from toolbox.studies.antiwindup import windup_comparison

    cmp = windup_comparison(overrides=WINDUP["overrides"], projection_bound=3.0)
    rows = {r["variant"]: r for r in cmp["rows"]}
    assert cmp["plain_winds_up"] and cmp["remedies_bounded"]
    assert rows["nn"]["W_excursion_end"] > 3.0 >= rows["nn + projection"]["W_excursion_max"] / (1 + 1e-12)
    assert rows["nn + freeze"]["W_excursion_max"] == 0.0
    text = "\n".join(windup_section(cmp))
    assert "| nn + freeze |" in text and "winds up: yes" in text


def test_verify_settings_remedies_flag():
    from toolbox.analysis.verify import VerifySettings

    with pytest.raises(UsageError, match="remedies"):
        VerifySettings(remedies="yes")
    assert VerifySettings(remedies=False).to_dict()["remedies"] is False


def test_fmu_export_refuses_the_remedies():
    from toolbox.sim.fmu import unsupported

    prep = S._prepare("circle", "nn", **{**S._defaults(), "robust": "tanh", "torque_limit": 1.0,
                                         "freeze_when_saturated": True}, overrides={"T": 0.5})
    assert any("freeze_when_saturated" in p for p in unsupported(prep))
    plain = S._prepare("circle", "nn", **{**S._defaults(), "robust": "tanh"}, overrides={"T": 0.5})
    assert unsupported(plain) == []


def test_batch_runs_the_remedies():
    res = S.simulate_batch(**{k: v for k, v in WINDUP.items()}, projection_bound=3.0,
                           variations=[{}, {"gains.K4": [10.0, 10.0]}])
    for r in res:
        assert r.settings["learning"] == {"projection_bound": 3.0}
        assert np.all(_excursion(r) <= 3.0 * (1 + 1e-12)) and _excursion(r)[-1] >= 3.0 * (1 - 1e-9)


@pytest.mark.slow
def test_engines_agree_bit_for_bit_with_the_remedies():
    kw = dict(HELD, freeze_when_saturated=True, projection_bound=0.05)
    c = S.simulate(**kw, engine="c")
    v = S.simulate(**kw, engine="casadi")
    for name in ("q", "nu", "W", "tau"):
        assert np.array_equal(getattr(c, name), getattr(v, name)), name
    assert np.all(_excursion(c) <= 0.05 * (1 + 1e-12))


def test_L_dot_of_the_unmodified_law_is_not_recorded_with_the_remedies():
    with pytest.raises(UsageError, match="lyapunov L_dot"):
        S.simulate(scenario="circle", controller="nn", projection_bound=1.0, lyapunov=True, overrides={"T": 0.5})
    res = S.simulate(scenario="circle", controller="nn", projection_bound=1.0, lyapunov=["L"], overrides={"T": 0.5})
    assert np.all(np.isfinite(res.extras["L"]))


@pytest.mark.parametrize("controller", ["nn-printed", "nn-literal"])
def test_remedies_on_the_other_nn_laws(controller):
    kw = dict(scenario="circle", controller=controller, torque_limit=0.3, overrides={"T": 1.0})
    plain = S.simulate(**kw)
    bound = 0.3 * float(_excursion(plain).max())
    res = S.simulate(**kw, projection_bound=bound, freeze_when_saturated=True)
    assert np.all(_excursion(res) <= bound * (1 + 1e-12)) and _excursion(plain).max() > 2 * bound
