"""Implausible runs (issue 19, point 7): the ``peak_wheel_speed`` metric and the plausibility
bounds (RMS torque, wheel speed) in the study report, its headlines and the campaign report.
Every expected value is computed here (a plain-Python loop, or the synthetic input), never
copied from the code's output."""
from __future__ import annotations

import math

import numpy as np
import pytest

from toolbox.analysis import plausible
from toolbox.analysis.metrics import compute_metrics, peak_wheel_speed, undefined_metrics
from toolbox.report import campaign as RC
from toolbox.report import headlines as H
from toolbox.report import study as RS
from toolbox.sim.result import SimulationResult

N, DT = 50, 0.01


def _result(nu, params, *, extras=None, success=True, diverged_at=None):
    t = np.arange(N + 1) * DT
    ref = np.zeros((N + 1, 7))
    ref[:, 0] = t
    return SimulationResult(scenario="synthetic", controller="none", t=t, q=np.column_stack([t, 0 * t, 0 * t]),
                            nu=nu, W=np.zeros((N + 1, 0)), tau=np.zeros((N, 2)), reference=ref, vc=nu.copy(),
                            extras=extras or {}, settings={"plant_params": params}, success=success,
                            diverged_at=diverged_at, message="ok" if success else "diverged")


def _loop(nu, R, r):
    """The two wheels' spin rates (v + R w) / r and (v - R w) / r, largest magnitude, by hand."""
    best = 0.0
    for v, w in nu.tolist():
        best = max(best, abs((v + R * w) / r), abs((v - R * w) / r))
    return best


@pytest.mark.parametrize("seed", [0, 1, 2])
def test_peak_wheel_speed_against_a_plain_loop(seed):
    rng = np.random.default_rng(seed)
    nu = rng.normal(size=(N + 1, 2)) * [1.5, 4.0]
    R, r = 0.3 + rng.random(), 0.02 + 0.1 * rng.random()
    res = _result(nu, {"m": 10.0, "I": 5.0, "d": 0.0, "R": R, "r": r})
    want = _loop(nu, R, r)
    assert peak_wheel_speed(res) == pytest.approx(want, rel=1e-14)
    for backend in ("numpy", "auto"):
        assert compute_metrics(res, backend=backend)["peak_wheel_speed"] == pytest.approx(want, rel=1e-14)
    assert "peak_wheel_speed" not in undefined_metrics(res)


def test_peak_wheel_speed_of_the_simulator_uses_the_plant_parameters():
    from toolbox.sim.simulate import simulate

    res = simulate(scenario="circle", controller="nn", overrides={"T": 0.5, "params.r": 0.08})
    p = res.settings["plant_params"]
    assert p["r"] == 0.08
    assert compute_metrics(res)["peak_wheel_speed"] == pytest.approx(_loop(res.nu, p["R"], p["r"]), rel=1e-14)


def test_no_wheel_parameters_gives_none_with_a_reason():
    nu = np.tile([1.0, 0.5], (N + 1, 1))
    res = _result(nu, {"m": 10.0, "I": 5.0})  # a user model without R, r
    m = compute_metrics(res)
    assert m["peak_wheel_speed"] is None
    assert "no wheel parameters" in undefined_metrics(res, m)["peak_wheel_speed"]


def test_diverged_run_has_no_wheel_speed():
    nu = np.tile([1.0, 0.5], (N + 1, 1))
    nu[10:] = np.nan
    m = compute_metrics(_result(nu, {"R": 0.5, "r": 0.05}, success=False, diverged_at=0.1))
    assert m["diverged"] is True and m["peak_wheel_speed"] is None


def test_a_mujoco_run_keeps_the_measured_wheel_speed():
    nu = np.tile([1.0, 0.0], (N + 1, 1))  # no-slip: 1 / 0.05 = 20 rad/s
    measured = np.full((N + 1, 2), 3.0)
    measured[7, 1] = -42.0
    ex = {"slip_speed": np.zeros((N + 1, 2)), "slipping": np.zeros((N + 1, 2)), "wheel_speed": measured,
          "normal_force": np.full((N + 1, 2), 50.0)}
    m = compute_metrics(_result(nu, {"R": 0.5, "r": 0.05}, extras=ex))
    assert m["peak_wheel_speed"] == 42.0
    assert list(m).count("peak_wheel_speed") == 1


# --------------------------------------------------------------------------- the bounds

def test_implausible_reasons_name_each_bound_exceeded():
    assert plausible.implausible_reasons({"rms_wheel_torque": 1200.0, "peak_wheel_speed": 5.0}) == {
        "torque": (1200.0, 100.0)}
    assert plausible.implausible_reasons({"rms_wheel_torque": 2.0, "peak_wheel_speed": 1500.0}) == {
        "wheel speed": (1500.0, 1000.0)}
    both = plausible.implausible_reasons({"rms_wheel_torque": 20.0, "peak_wheel_speed": 60.0}, 10.0, 50.0)
    assert both == {"torque": (20.0, 10.0), "wheel speed": (60.0, 50.0)}
    assert plausible.implausible_reasons({"rms_wheel_torque": None, "peak_wheel_speed": None}) == {}
    assert plausible.implausible_reasons({"rms_wheel_torque": 1e9, "diverged": True}) == {}
    assert plausible.bound(0, 1000.0) == 1000.0 and plausible.bound(30.0, 1000.0) == 30.0
    assert plausible.bound(None, 7.0) == 7.0 and plausible.bound(math.inf, 7.0) == 7.0


# --------------------------------------------------------------------------- the study report

def _row(controller, iae, torque=1.0, speed=10.0, variant="baseline", overrides=None, status="ok"):
    return {"id": f"line/{controller}/{variant}", "scenario": "line", "controller": controller, "variant": variant,
            "kind": "controller", "tables": [["main", controller]], "status": status, "message": status,
            "settings": {"overrides": overrides or {}},
            "metrics": {"final_position_error": 0.01, "iae_position": iae, "max_position_error_after_event": None,
                        "rms_wheel_torque": torque, "torque_variation_rate": 1.0, "peak_wheel_speed": speed,
                        "diverged": False, "diverged_at": None, "weights_final": []}}


def _rows():
    return [_row("nn", 2.0), _row("pid", 3.0),
            _row("nn-printed", 0.5, torque=1200.0),          # the lowest IAE, at 1,200 N m
            _row("computed-torque", 0.8, speed=2500.0)]      # the next, at 2,500 rad/s


def test_an_implausible_run_is_never_the_winner():
    rows = _rows()
    h = H.winner(rows)
    assert h is not None
    # the plausible best is nn itself (2.0 against pid's 3.0); the two lower IAEs are implausible
    assert h.value == {"line": 1.0}
    assert "nn-printed" not in h.text and "computed-torque" not in h.text
    ctrl, _ = H.ranking(rows, "line")
    assert [r["controller"] for r in ctrl] == ["nn", "pid"]


def test_implausible_runs_headline_names_runs_numbers_and_bounds():
    h = H.implausible_runs(_rows())
    assert h is not None and h.value == {"line": 2}
    assert "`line/nn-printed/baseline` on line (RMS torque 1200 N m > 100)" in h.text
    assert "`line/computed-torque/baseline` on line (peak wheel speed 2500 rad/s > 1000)" in h.text
    assert "implausible" in [x.rule for x in H.study_headlines(_rows())]
    assert H.implausible_runs([_row("nn", 2.0), _row("pid", 3.0)]) is None


def test_scenario_limits_are_the_bounds():
    # with a torque_limit of 0.5 N m and a motor speed limit of 5 rad/s, the "normal" rows are implausible
    r = _row("pid", 3.0, torque=1.0, speed=10.0, overrides={"torque_limit": 0.5, "contact.motor_speed_limit": 5.0})
    assert H.row_bounds(r) == (0.5, 5.0)
    assert H.implausible(r) == {"torque": (1.0, 0.5), "wheel speed": (10.0, 5.0)}
    assert H.implausible(_row("pid", 3.0, torque=1.0, status="diverged")) == {}


def test_study_metrics_table_flags_and_does_not_mark_implausible_runs_best():
    rows = _rows()
    table = RS._metrics_table(rows, label_col="controller", labels=[r["controller"] for r in rows])
    md = RS.render_markdown([table])
    line = next(x for x in md.splitlines() if "nn-printed" in x)
    assert "implausible (RMS torque 1200 N m > 100)" in line
    assert "**" not in line  # its IAE 0.5 is the lowest, but not the best
    cs = next(x for x in md.splitlines() if "computed-torque" in x)
    assert "implausible (peak wheel speed 2500 rad/s > 1000)" in cs
    nn = next(x for x in md.splitlines() if "line/nn/baseline" in x)
    assert "**2**" in nn  # the plausible best IAE
    assert any("implausible runs" in f for f in RS.findings(rows))


# --------------------------------------------------------------------------- the campaign report

def test_campaign_counts_torque_and_wheel_speed_apart():
    from tests.test_campaign_headlines import _Plan, _Result, _runs

    n = 20
    iae = 1.0 + np.arange(n) / n
    x = _runs(iae)
    x["peak_wheel_speed"] = np.full(n, 10.0)
    x["rms_wheel_torque"][:3] = 500.0          # 3 by torque
    x["peak_wheel_speed"][2:7] = 40.0          # 5 by wheel speed (run 2 both): bound 30 rad/s from the scenario
    nn = _runs(iae)
    nn["peak_wheel_speed"] = np.full(n, 10.0)
    plan = _Plan("line", {"contact": {"motor_speed_limit": 30.0}})
    res = _Result({("line", "nn"): nn, ("line", "x"): x}, [plan], ["nn", "x"])
    torque, speed = RC._beyond(x, RC.bounds(plan))
    assert RC.bounds(plan) == (RC.PLAUSIBLE_TORQUE, 30.0)
    assert torque.sum() == 3 and speed.sum() == 5 and (torque | speed).sum() == 7
    import toolbox.studies.campaign as SC

    orig = SC.FLOAT_METRICS
    SC.FLOAT_METRICS = (*orig, "peak_wheel_speed")  # a table with the column
    try:
        summ = {r["controller"]: r for r in RC.summary(res)}
    finally:
        SC.FLOAT_METRICS = orig
    s = summ["x"]
    assert (s["implausible"], s["implausible_torque"], s["implausible_wheel_speed"]) == (7, 3, 5)
    assert s["speed_bound"] == 30.0 and s["wheel_speed_measured"] is True
    assert s["iae_position"]["median"] == pytest.approx(np.median(iae[7:]))
    assert "3 torque, 5 wheel speed" in " ".join(RC.findings(list(summ.values()), [], []))


def test_campaign_without_the_column_says_the_wheel_speed_is_not_measured():
    from tests.test_campaign_headlines import _Plan, _Result, _runs

    res = _Result({("line", "nn"): _runs(np.ones(10)), ("line", "x"): _runs(np.ones(10) * 2)}, [_Plan("line")],
                  ["nn", "x"])
    summ = RC.summary(res)
    assert all(r["wheel_speed_measured"] is False and r["implausible_wheel_speed"] == 0 for r in summ)
    from tests.test_campaign_headlines import _report

    md = _report(res)
    assert "The streaming engine does not measure the wheel speed" in md
    assert f"else {RC._fmt(RC.PLAUSIBLE_WHEEL_SPEED)} rad/s" in md


def test_study_row_carries_the_effective_limits():
    from toolbox.studies.study import RunRecord, RunSpec

    spec = RunSpec("line", "nn")
    rec = RunRecord(spec, "ok", "ok", {}, 0.0, simulator_settings={"torque_limit": 3.0,
                                                                   "contact": {"motor_speed_limit": 40.0}})
    row = rec.as_row()
    assert row["limits"] == {"torque_limit": 3.0, "motor_speed_limit": 40.0}
    assert H.row_bounds({**row, "settings": {"overrides": {}}}) == (3.0, 40.0)
    assert H.row_bounds({"limits": {"torque_limit": None, "motor_speed_limit": 0.0}}) == (
        plausible.PLAUSIBLE_TORQUE, plausible.PLAUSIBLE_WHEEL_SPEED)
