"""Gain tuning (issue 22, sections 1-2): spec validation, the proof's conditions as constraints,
resume, determinism, held-out disjointness, the statistics, the command."""
from __future__ import annotations

import copy
import json
import math
from pathlib import Path

import numpy as np
import pytest

from toolbox.errors import UsageError
from toolbox.studies import tuning as T

ROOT = Path(__file__).resolve().parents[1]

# a 1 s line with the friction step inside it; the plant's mass and the initial heading sampled
CAMPAIGN = {
    "scenario": "line",
    "sample": {"method": "sobol", "seed": 11},
    "vary": {
        "T": {"dist": "fixed", "value": 1.0},
        "friction.step.time": {"dist": "fixed", "value": 0.5},
        "mass": {"keys": ["params.m"], "dist": "uniform", "low": 0.8, "high": 1.2, "mode": "scale"},
        "initial.theta": {"dist": "uniform", "low": -0.2, "high": 0.2, "mode": "offset"},
    },
}
SMALL = {
    "name": "small",
    "controller": "nn",
    "campaign": CAMPAIGN,
    "samples": {"tune": 4, "heldout": 6},
    "free": {"k1": {"low": 0.3, "high": 5.0}, "K4": {"low": 3.0, "high": 60.0}},
    "optimizer": {"seed": 3, "generations": 3, "population": 3, "sigma0": 0.3},
    "guarantees": {"verify_samples": 200},
    "compare": {"designs": ["paper"], "bootstrap": 100},
}


def _spec(**changes):
    raw = copy.deepcopy(SMALL)
    raw.update(copy.deepcopy(changes))
    return raw


def _ok_verifier(spec, scn, *, samples, threads=2, options=None):
    return {"verdict": "decrease-verified-on-region", "max_L_dot": -1.0, "violations": 0, "samples": samples,
            "region": {}, "backed_by": None}


# --------------------------------------------------------------------------- statistics


def test_statistics_against_hand_values():
    v = np.arange(1.0, 11.0)  # 1..10
    assert T.statistic(v, "mean") == 5.5
    assert T.statistic(v, "max") == 10.0
    assert T.statistic(v, "p90") == 9.0      # inverted CDF: the smallest x with F(x) >= 0.9
    assert T.statistic(v, "p95") == 10.0
    assert T.statistic(v, "median") == 5.0
    assert T.statistic(v, "cvar90") == 10.0  # the worst ceil(0.1 * 10) = 1 value
    assert T.statistic(np.arange(1.0, 21.0), "cvar90") == 19.5  # mean of 19, 20
    w = v.copy()
    w[3] = np.nan  # a diverged run: +inf
    assert T.statistic(w, "mean") == math.inf and T.statistic(w, "max") == math.inf
    assert T.statistic(w, "median") == 6.0


def test_pareto_front_by_hand():
    pts = [(1.0, 5.0), (2.0, 2.0), (3.0, 3.0), (0.5, 9.0), (4.0, 1.0), (2.0, 2.5)]
    assert T.pareto_front(pts) == [3, 0, 1, 4]


def test_paired_improvement_interval_contains_the_shift():
    rng = np.random.default_rng(0)
    base = 2.0 + rng.random(400)
    tuned = base - 0.3 + 0.01 * rng.standard_normal(400)
    p = T.paired_improvement(base, tuned, "mean", n_boot=500, seed=1)
    assert abs(p["improvement"] - (base.mean() - tuned.mean())) < 1e-12
    assert p["ci95"][0] < 0.3 < p["ci95"][1] + 0.01 and p["better"]
    assert p["ci95"][1] - p["ci95"][0] < 0.01  # paired: the spread of base cancels


# --------------------------------------------------------------------------- spec validation


def test_spec_problems_are_named_at_once():
    bad = _spec(controller="nn", colour="red", objective={"metric": "speed", "statistic": "p42"},
                free={"k1": {"low": 2.0, "high": 1.0}, "kd": {"low": 0.5, "high": 3.0}, "zeta": {"low": 1, "high": 2},
                      "F": {"low": 1.0, "high": 2.0}},
                optimizer={"generations": 0, "population": 3, "sigma0": 3.0})
    with pytest.raises(UsageError) as exc:
        T.load_tune_spec(bad)
    text = str(exc.value)
    for needle in ("unknown key 'colour'", "objective.metric", "objective.statistic", "free.k1: low = 2.0",
                   "free.kd: the range [0.5, 3.0] breaks the proof's conditions", "free.zeta: unknown gain",
                   "settings of fierro-lewis only", "optimizer.generations", "optimizer.sigma0"):
        assert needle in text, needle


def test_spec_campaign_problems_are_prefixed():
    bad = _spec(campaign={**CAMPAIGN, "vary": {"mass": {"keys": ["params.m"], "dist": "uniform", "low": -1.0,
                                                        "high": 1.0, "mode": "scale"}}})
    with pytest.raises(UsageError) as exc:
        T.load_tune_spec(bad)
    assert "campaign: " in str(exc.value) and "params.m" in str(exc.value)


def test_kd_range_must_keep_kd_above_b_d():
    """k_d > b_d (eq. (30)) is a constraint of the search: a range reaching b_d is refused; one
    above it is accepted, and a larger b_d refuses it again."""
    ok = _spec(free={"kd": {"low": 1.0, "high": 5.0}})
    T.load_tune_spec(ok)
    with pytest.raises(UsageError, match=r"kd = \[1.0\] must exceed b_d = 1.2"):
        T.load_tune_spec({**ok, "guarantees": {"b_d": 1.2, "verify_samples": 200}})


def test_proof_problems_by_controller():
    assert T.proof_problems("nn", {"k1": 1.0, "kd": [1.0, 0.5], "Gamma": [1.0, 0.0]}, b_d=0.8) == [
        "Gamma = [1.0, 0.0] must be positive definite (every diagonal entry > 0)",
        "kd = [1.0, 0.5] must exceed b_d = 0.8 in every entry (eq. (30): |taud_i| <= b_d < k_d,i)"]
    # computed-torque has no robust term: kd is not one of its conditions
    assert T.proof_problems("computed-torque", {"kd": [0.1, 0.1], "K4": [1.0, -1.0]}, b_d=0.8) == [
        "K4 = [1.0, -1.0] must be > 0 (the proof's positive gains)"]
    assert T.proof_problems("fierro-lewis", {"F": 0.0, "kappa": 0.0}, b_d=0.8, v_r=0.0) == [
        "F = [0.0] must be positive definite (> 0)",
        "the reference speed v_r = 0.0 must be > 0 (the kinematic law's proof)"]


# --------------------------------------------------------------------------- held-out, constraints, resume


def test_heldout_rows_are_disjoint_draws():
    spec = T.load_tune_spec(_spec())
    assert set(spec.rows_tune).isdisjoint(spec.rows_heldout)
    assert spec.rows_tune.stop == spec.rows_heldout.start == 4 and spec.rows_heldout.stop == 10
    ev = T.Evaluator(spec)
    tune_rows = {tuple(sorted(v.items())) for v in ev.variations(0, spec.rows_tune)}
    held_rows = {tuple(sorted(v.items())) for v in ev.variations(0, spec.rows_heldout)}
    assert len(tune_rows) == 4 and len(held_rows) == 6 and not tune_rows & held_rows
    # the campaign draws tune + heldout samples once (one Sobol sequence, split by rows)
    assert spec.campaign.runs == 10


def test_a_candidate_failing_the_checks_is_never_reported(tmp_path):
    """The verifier refuses every gain set with K4 above 20: the reported set is the best
    feasible one with K4 <= 20, each better one is listed as refused, with the reason."""
    calls = []

    def verifier(spec, scn, *, samples, threads=2, options=None):
        calls.append(float(scn.gains.K4[0]))
        bad = scn.gains.K4[0] > 20.0
        return {**_ok_verifier(spec, scn, samples=samples),
                "verdict": "counterexample-found" if bad else "decrease-verified-on-region"}

    r = T.tune(_spec(), verifier=verifier, max_checks=20)
    assert r.chosen is not None and r.chosen["gains"]["K4"] <= 20.0
    better = [t for t in r.trace if t["feasible"] and t["fitness"] < r.chosen["fitness"]]
    assert better, "the test needs a better candidate with K4 > 20"
    assert all(t["gains"]["K4"] > 20.0 for t in better)
    assert {x["trace_index"] for x in r.rejected} == {r.trace.index(t) for t in better}
    assert all("verify's region check gives counterexample-found" in " ".join(x["checks"]["problems"])
               for x in r.rejected)
    assert r.tuned_scenarios["line"]["gains"]["K4"] == [r.chosen["gains"]["K4"]] * 2


def test_an_infeasible_constraint_reports_nothing():
    r = T.tune(_spec(constraints={"rms_wheel_torque": {"statistic": "max", "max": 1e-6}}), verifier=_ok_verifier)
    assert r.chosen is None and not any(t["feasible"] for t in r.trace)
    assert all(t["fitness"] >= T.PENALTY for t in r.trace)
    assert r.comparisons == [] and "tuned" not in r.heldout


def test_resume_is_bit_identical_and_runs_determinism(tmp_path):
    spec = T.load_tune_spec(_spec())
    full = T.tune(spec, verifier=_ok_verifier)
    again = T.tune(spec, verifier=_ok_verifier)
    assert json.dumps(full.trace) == json.dumps(again.trace)  # the same seed: the same search
    work = tmp_path / "w"
    with pytest.raises(RuntimeError, match="injected failure after 2 generations"):
        T.tune(spec, work_dir=work, verifier=_ok_verifier, _fail_after_generations=2)
    state = json.loads((work / T.STATE_FILE).read_text())
    assert len(state["generations"]) == 2
    resumed = T.tune(spec, work_dir=work, resume=True, verifier=_ok_verifier)
    assert resumed.timings["evaluations_reused"] == 6 and resumed.timings["evaluations_run"] == 3
    assert json.dumps(resumed.trace) == json.dumps(full.trace)
    assert resumed.chosen["gains"] == full.chosen["gains"]
    for k in full.heldout["tuned"]:
        np.testing.assert_array_equal(resumed.heldout["tuned"][k], full.heldout["tuned"][k])
    # a damaged state is refused, not read
    good = (work / T.STATE_FILE).read_text()
    damaged = json.loads(good)
    damaged["generations"][0]["records"][0]["fitness"] = "low"
    (work / T.STATE_FILE).write_text(json.dumps(damaged))
    with pytest.raises(UsageError, match="not a complete tuning state"):
        T.tune(spec, work_dir=work, resume=True, verifier=_ok_verifier)
    (work / T.STATE_FILE).write_text(good)
    # another spec refuses the state
    other = T.load_tune_spec(_spec(optimizer={**SMALL["optimizer"], "seed": 4}))
    with pytest.raises(UsageError, match="belongs to another tuning spec"):
        T.tune(other, work_dir=work, resume=True, verifier=_ok_verifier)


def test_tuned_beats_its_start_on_tuning_samples_and_heldout_is_paired():
    """The chosen set is the best feasible of the trace; the held-out comparison against the
    paper's gains equals an independent evaluation of both sets on the held-out rows."""
    from toolbox.analysis.streaming import simulate_metrics
    from toolbox.model.scenario import load_scenario

    r = T.tune(_spec(), verifier=_ok_verifier)
    feas = [t for t in r.trace if t["feasible"]]
    assert r.chosen["fitness"] == min(t["fitness"] for t in feas)
    spec = r.spec
    ev = T.Evaluator(spec)
    var = ev.variations(0, spec.rows_heldout)
    scn = load_scenario("line")
    g = r.chosen["gains"]
    tuned = simulate_metrics(scenario=scn.with_overrides({"gains.k1": g["k1"], "gains.K4": [g["K4"]] * 2}),
                             controller="nn", variations=var, threads=1,
                             **spec.campaign.controller_options(0, "nn"))
    paper = simulate_metrics(scenario=scn, controller="nn", variations=var, threads=1,
                             **spec.campaign.controller_options(0, "nn"))
    comp = r.comparisons[0]
    assert comp["baseline"] == "paper gains"
    want = paper["iae_position"].mean() - tuned["iae_position"].mean()
    assert abs(comp["objective"]["improvement"] - want) <= 1e-12 * abs(paper["iae_position"].mean())


# --------------------------------------------------------------------------- the command and other controllers


def _write_spec(tmp_path, raw: dict) -> Path:
    from toolbox.report.campaign import _toml_value

    lines = []

    def emit(prefix, table):
        scalars = {k: v for k, v in table.items() if not isinstance(v, dict)}
        subs = {k: v for k, v in table.items() if isinstance(v, dict)}
        if prefix:
            lines.append(f"[{prefix}]")
        for k, v in scalars.items():
            lines.append(f'"{k}" = {_toml_value(v)}')
        for k, v in subs.items():
            emit(f'{prefix}."{k}"' if prefix else f'"{k}"', v)

    emit("", raw)
    p = tmp_path / "tune.toml"
    p.write_text("\n".join(lines) + "\n")
    return p


def test_cli_tune_writes_report_and_a_tuned_scenario(run_cli, tmp_path):
    """``tune SPEC --out DIR`` for nn with the real region check; the tuned scenario runs with simulate
    as is; a bad spec exits 2."""
    spec = _write_spec(tmp_path, _spec())
    out = tmp_path / "out"
    r = run_cli(["tune", spec, "--out", out, "--quiet"])
    assert r.code == 0, r.stderr
    doc = json.loads((out / "tuning.json").read_text())
    assert doc["chosen"]["checks"]["verify"][0]["verdict"] == "decrease-verified-on-region"
    assert (out / "figures" / "pareto.png").stat().st_size > 1000
    assert "Headline (held-out samples)" in (out / "report.md").read_text()
    trace = (out / "trace.csv").read_text().splitlines()
    assert len(trace) == 1 + 9 and trace[0].startswith("generation,index,k1,K4,objective")
    tuned = out / "tuned" / "line.toml"
    from toolbox.model.scenario import load_scenario

    s = load_scenario(str(tuned))
    assert s.gains.k1 == doc["chosen"]["gains"]["k1"] and s.gains.K4 == (doc["chosen"]["gains"]["K4"],) * 2
    r2 = run_cli(["simulate", "--scenario", tuned, "--controller", "nn", "--set", "T=0.2", "--set", "friction.step.time=0.1", "--out", tmp_path / "s"])
    assert r2.code == 0, r2.stderr
    bad = _write_spec(tmp_path, _spec(controller="nope"))
    r3 = run_cli(["tune", bad, "--out", tmp_path / "o2", "--quiet"])
    assert r3.code == 2 and "controller: unknown controller 'nope'" in r3.stderr


@pytest.mark.parametrize("controller, free", [
    ("computed-torque", {"k2": {"low": 0.5, "high": 10.0}, "K4": {"low": 3.0, "high": 60.0}}),
    pytest.param("fierro-lewis", {"F": {"low": 1.0, "high": 50.0}, "kappa": {"low": 0.0, "high": 1.0,
                                                                        "scale": "linear"}},
                 marks=pytest.mark.slow),  # its step's first build: ~15 s
])
def test_other_controllers(controller, free):
    r = T.tune(_spec(controller=controller, free=free, compare={"designs": ["paper", "lqr"], "bootstrap": 100}),
               verifier=_ok_verifier)
    assert r.chosen is not None and r.chosen["checks"]["verify"] == []  # no decomposition: sign conditions only
    assert [c["baseline"] for c in r.comparisons] == ["paper gains", "lqr gains"]
    for f in r.spec.free:
        assert f.low <= r.chosen["gains"][f.name] <= f.high


@pytest.mark.slow
@pytest.mark.parametrize("controller, free", [
    ("computed-torque", {"k1": {"low": 0.3, "high": 5.0}}),
    ("fierro-lewis", {"F": {"low": 1.0, "high": 50.0}}),
    ("nn", {"k1": {"low": 0.3, "high": 5.0}, "kd": {"low": 1.0, "high": 5.0}}),
])
def test_user_robot(controller, free):
    """A user robot from examples/robots (models given as the command's --model gives them). For nn
    the real region check runs on the robot's own Lyapunov functions: the tool point's left-over
    term fails the decrease at the scenario's own gains too, so the tuned set is reported with that
    verdict (not as verified)."""
    route = ROOT / "examples" / "robots" / "tool_point_route.toml"
    ref = str(ROOT / "examples" / "robots" / "tool_point.py") + ":robot"
    raw = _spec(campaign={"scenario": str(route), "sample": {"method": "sobol", "seed": 2},
                          "vary": {"T": {"dist": "fixed", "value": 1.0},
                                   "params.J": {"dist": "uniform", "low": 0.08, "high": 0.12}}},
                controller=controller, free=free)
    r = T.tune(raw, models={"plant_model": ref, "controller_model": ref})
    assert r.chosen is not None and r.comparisons[0]["objective"]["pairs"] == 6
    for f in r.spec.free:
        assert f.low <= r.chosen["gains"][f.name] <= f.high
    if controller == "nn":
        (v,) = r.chosen["checks"]["verify"]
        assert v["verdict"] == v["paper_gains_verdict"] == "counterexample-found"
    else:
        assert r.chosen["checks"]["verify"] == []


def test_hostile_spec_values_are_named_not_raised():
    bad = _spec(free={"k1": 3, "K4": {"low": "a", "high": float("inf"), "scale": "cubic", "step": 1}},
                samples=[1], constraints={"rms_wheel_torque": 5, "divergence_rate": 2.0,
                                          "iae_position": {"statistic": "mode", "max": 1.0}},
                compare={"designs": "paper", "controller": "nmpc"}, campaign=42)
    with pytest.raises(UsageError) as exc:
        T.load_tune_spec(bad)
    text = str(exc.value)
    for needle in ("free.k1 must be a table", "free.K4.low", "free.K4.high", "free.K4.scale",
                   "unknown key free.K4.step", "[samples] must be a table", "constraints.rms_wheel_torque must be",
                   "constraints.divergence_rate = 2.0", "constraints.iae_position.statistic",
                   "compare.designs", "compare.controller", "campaign must be the path"):
        assert needle in text, needle
    with pytest.raises(UsageError, match="cannot read"):
        T.load_tune_spec(str(ROOT / "no-such-spec.toml"))


def test_cli_resume_of_a_finished_run_gives_the_same_files(run_cli, tmp_path):
    spec = _write_spec(tmp_path, _spec(optimizer={**SMALL["optimizer"], "generations": 2}))
    out = tmp_path / "out"
    assert run_cli(["tune", spec, "--out", out, "--quiet"]).code == 0
    first = {p: (out / p).read_bytes() for p in ("tuning.json", "trace.csv", "report.md", "tuned/line.toml")}
    r = run_cli(["tune", spec, "--out", out, "--quiet", "--resume"])
    assert r.code == 0, r.stderr
    for p, data in first.items():
        assert (out / p).read_bytes() == data, p
    prov = json.loads((out / "provenance.json").read_text())
    assert prov["timings_s"]["evaluations_run"] == 0 and prov["timings_s"]["evaluations_reused"] == 6


def test_region_check_uses_the_scenarios_offset_d(tmp_path):
    """The paper's robot with its pose point d = 0.1 m ahead of the axle: verify's region check of
    the tuned gains runs at that d (left-over -2 k1 d e2: a counterexample, at the scenario's own
    gains too), not at d = 0."""
    text = (ROOT / "toolbox" / "scenarios" / "line.toml").read_text()
    assert "d = 0.0" in text
    (tmp_path / "line_d.toml").write_text(text.replace("d = 0.0", "d = 0.1", 1).replace('name = "line"',
                                                                                     'name = "line-d"'))
    raw = _spec(campaign={**CAMPAIGN, "scenario": str(tmp_path / "line_d.toml")},
                optimizer={**SMALL["optimizer"], "generations": 1})
    r = T.tune(raw)
    (v,) = r.chosen["checks"]["verify"]
    assert v["verdict"] == v["paper_gains_verdict"] == "counterexample-found"
    assert v["max_L_dot"] > 0


def test_region_check_follows_the_runs_robust_term():
    """With ``[options] robust = "tanh"`` the runs use the boundary layer: the region check of the
    gains is the tanh one (a counterexample inside the layer, at the scenario's own gains too),
    with a tuned epsilon; with ``robust = "none"`` nothing is claimed."""
    free = {"k1": {"low": 0.3, "high": 5.0}, "epsilon": {"low": 0.01, "high": 0.2}}
    raw = _spec(campaign={**CAMPAIGN, "options": {"robust": "tanh"}}, free=free,
                optimizer={**SMALL["optimizer"], "generations": 1})
    r = T.tune(raw)
    (v,) = r.chosen["checks"]["verify"]
    assert v["verdict"] == v["paper_gains_verdict"] == "counterexample-found"
    assert v["max_L_dot"] > 0 and r.chosen["gains"]["epsilon"] <= 0.2
    raw = _spec(campaign={**CAMPAIGN, "options": {"robust": "none"}}, optimizer={**SMALL["optimizer"],
                                                                                   "generations": 1})
    r = T.tune(raw)
    (v,) = r.chosen["checks"]["verify"]
    assert v["verdict"] == v["paper_gains_verdict"] == T.NOT_CHECKED
