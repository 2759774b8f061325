"""Campaign headlines that cannot mislead (issue 19, point 7), on synthetic campaign tables built
here: a side is stated only when the paired statistics agree (mean difference's bootstrap CI,
median of the paired differences, share of pairs where ``nn`` is lower), else the headline says
they disagree; the answer (who wins, by how much, at what torque) comes first; runs with an
implausible torque are flagged, counted apart from the divergences and left out of the
statistics; the first figure follows the headline bullets.  Every expected value is computed
here from the synthetic table, never copied from the report code's output."""
from __future__ import annotations

import re
from dataclasses import dataclass, field
from typing import Any

import numpy as np
import pytest

from toolbox.report import campaign as RC
from toolbox.report.study import render_markdown
from toolbox.studies.campaign import FLOAT_METRICS

N = 40


@dataclass
class _Plan:
    label: str
    data: dict = field(default_factory=dict)
    vary: tuple = ()


@dataclass
class _Spec:
    scenarios: tuple
    controllers: tuple
    seed: int = 7
    runs: int = N
    method: str = "sobol"
    name: str = "synthetic"
    description: str = ""


class _Result:
    """The part of :class:`toolbox.studies.campaign.CampaignResult` the report reads."""

    def __init__(self, table: dict[tuple[str, str], dict[str, np.ndarray]], plans, controllers):
        self.table = table
        self.spec = _Spec(tuple(plans), tuple(controllers))
        self.info: dict[str, Any] = {"rows": sum(v["iae_position"].size for v in table.values()),
                                     "engine": "synthetic", "spec_sha256": "0" * 64}

    def select(self, label, controller, columns):
        t = self.table[(label, controller)]
        return {c: t[c] for c in columns}


def _runs(iae, torque=None, diverged=None):
    iae = np.asarray(iae, float)
    out = {m: np.full(iae.size, 0.1) for m in FLOAT_METRICS}
    out["iae_position"] = iae
    out["rms_wheel_torque"] = np.full(iae.size, 1.0) if torque is None else np.asarray(torque, float)
    out["diverged"] = np.zeros(iae.size, bool) if diverged is None else np.asarray(diverged, bool)
    out["sample"] = np.arange(iae.size)
    return out


def _report(result, figures=()) -> str:
    summ, pairs, drv = RC.summary(result), RC.paired_differences(result), RC.drivers(result)
    return render_markdown(RC.build_document(result, summ, pairs, drv, {}, list(figures)))


def _headlines(md: str) -> list[str]:
    sec = md.split("## Headlines\n", 1)[1].split("\n## ", 1)[0]
    return [ln[2:] for ln in sec.splitlines() if ln.startswith("- ")]


def test_mean_and_median_that_disagree_give_a_disagree_headline():
    # nn - b: 30 pairs at -0.1 and 10 pairs at +1.0: mean +0.175 (> 0, CI above 0), median -0.1 (< 0),
    # nn lower on 75 % of the pairs: the mean says "higher", the median and the share say "lower"
    b = np.linspace(1.0, 2.0, N)
    d = np.r_[np.full(30, -0.1), np.full(10, 1.0)]
    # nn - c: every pair -0.5: all three agree on "lower"
    table = {("line", "nn"): _runs(b + d), ("line", "b"): _runs(b), ("line", "c"): _runs(b + d + 0.5)}
    table[("line", "c")]["iae_position"] = b + d + 0.5
    res = _Result(table, [_Plan("line")], ["nn", "b", "c"])
    pairs = {p["baseline"]: p for p in RC.paired_differences(res) if p["metric"] == "iae_position"}
    assert pairs["b"]["mean"] == pytest.approx(d.mean()) and pairs["b"]["median"] == pytest.approx(np.median(d))
    assert pairs["b"]["ci_low"] > 0 and pairs["b"]["nn_lower"] == pytest.approx(0.75)
    md = _report(res)
    [paired] = [h for h in _headlines(md) if h.startswith("line: by the paired IAE")]
    assert "`nn` is lower than `c`" in paired
    assert "higher than `b`" not in paired and "lower than `b`" not in paired
    m = re.search(r"the statistics disagree against `b` \(mean ([-\d.e+]+) m s, 95 % CI \[([-\d.e+]+), "
                  r"([-\d.e+]+)\], median ([-\d.e+]+) m s, `nn` lower on ([\d.]+) % of (\d+) pairs\)", paired)
    assert m, paired
    assert float(m.group(1)) == pytest.approx(d.mean(), rel=1e-3)
    assert float(m.group(4)) == pytest.approx(-0.1, rel=1e-3) and float(m.group(5)) == pytest.approx(75.0)
    assert int(m.group(6)) == N
    # the paired table says so too
    row = next(ln for ln in md.splitlines() if ln.startswith("| line | `b` | iae_position"))
    assert row.rstrip().endswith("| disagree |")


@pytest.mark.parametrize("mean,median,share,expected", [
    ((-0.3, -0.1), -0.2, 0.8, "lower"), ((0.1, 0.3), 0.2, 0.2, "higher"),
    ((-0.3, -0.1), 0.1, 0.8, "disagree"), ((-0.3, -0.1), -0.1, 0.4, "disagree"),
    ((-0.1, 0.1), -0.2, 0.8, "disagree"), ((-0.1, 0.1), 0.0, 0.5, "not different")])
def test_paired_verdict_states_a_side_only_when_all_three_agree(mean, median, share, expected):
    p = {"ci_low": mean[0], "ci_high": mean[1], "median": median, "nn_lower": share}
    assert RC.paired_verdict(p) == expected


def test_runs_at_1200_N_m_are_flagged_counted_apart_and_left_out():
    rng = np.random.default_rng(3)
    iae = 1.0 + rng.random(N)
    torque = np.full(N, 2.0)
    torque[:4] = 1200.0  # four runs at 1,200 N m RMS: no motor delivers that
    iae_bad = iae.copy()
    iae_bad[:4] = 50.0  # and far off in IAE: they must not move the statistics
    div = np.zeros(N, bool)
    div[4] = True  # one real divergence, counted as such
    table = {("line", "nn"): _runs(iae), ("line", "x"): _runs(iae_bad + 0.2, torque, div)}
    res = _Result(table, [_Plan("line")], ["nn", "x"])
    summ = {r["controller"]: r for r in RC.summary(res)}
    assert summ["x"]["implausible"] == 4 and summ["x"]["diverged"] == 1
    assert summ["x"]["torque_bound"] == RC.PLAUSIBLE_TORQUE
    kept = np.ones(N, bool)
    kept[:5] = False
    assert summ["x"]["iae_position"]["median"] == pytest.approx(np.median(iae_bad[kept] + 0.2))
    assert summ["x"]["iae_position"]["mean"] == pytest.approx(np.mean(iae[kept] + 0.2))  # the 50s left out
    pair = next(p for p in RC.paired_differences(res) if p["metric"] == "iae_position")
    assert pair["pairs"] == N - 5 and pair["mean"] == pytest.approx(-0.2)
    md = _report(res)
    heads = _headlines(md)
    [flag] = [h for h in heads if h.startswith("Implausible runs")]
    assert "`x` 4 of 40" in flag and "above 100 N m" in flag and "up to 1200 N m" in flag
    [answer] = [h for h in heads if h.startswith("line: `nn` has the lowest median IAE")]
    assert "(1 of its 40 runs diverged or implausible" not in answer  # nn itself lost no run
    row = next(ln for ln in md.splitlines() if ln.startswith("| line | `x` | 40 |"))
    cells = [c.strip() for c in row.strip("|").split("|")]
    assert cells[3] == "1" and cells[5] == "4"  # diverged 1, implausible 4: apart
    # a scenario torque_limit is the bound when given: 1200 N m under a 2000 N m limit is plausible
    res2 = _Result(table, [_Plan("line", {"torque_limit": 2000.0})], ["nn", "x"])
    assert {r["controller"]: r for r in RC.summary(res2)}["x"]["implausible"] == 0


def test_the_answer_comes_first_with_its_torque_cost():
    # w tracks 2.5x better than nn at 3x the torque; nn beats z
    base = np.linspace(1.0, 2.0, N)
    table = {("line", "nn"): _runs(base, np.full(N, 1.0)), ("line", "w"): _runs(base / 2.5, np.full(N, 3.0)),
             ("line", "z"): _runs(base * 1.5, np.full(N, 0.5))}
    res = _Result(table, [_Plan("line")], ["nn", "w", "z"])
    md = _report(res, ["figures/ecdf_line.png", "figures/box_line.png"])
    heads = _headlines(md)
    m = re.match(r"line: `w` has the lowest median IAE, ([\d.]+) times lower than `nn` \(([\d.]+) against ([\d.]+) "
                 r"m s\), at ([\d.]+) times the median RMS wheel torque of `nn`", heads[0])
    assert m, heads[0]
    assert float(m.group(1)) == pytest.approx(2.5, rel=1e-3)
    assert float(m.group(2)) == pytest.approx(np.median(base) / 2.5, rel=1e-3)
    assert float(m.group(4)) == pytest.approx(3.0, rel=1e-3)
    # the first figure right after the headline bullets (the box plot), and only once
    after = md.split("## Headlines\n", 1)[1]
    body = [ln for ln in after.split("\n## ", 1)[0].splitlines() if ln.strip()]
    first_non_bullet = next(ln for ln in body if not ln.startswith("- "))
    assert first_non_bullet.startswith("![") and "figures/box_line.png" in first_non_bullet
    assert md.count("figures/box_line.png") == 1 and md.count("figures/ecdf_line.png") == 1


def test_a_bound_is_never_the_answer():
    base = np.linspace(1.0, 2.0, N)
    table = {("line", "nn"): _runs(base), ("line", "computed-torque-oracle"): _runs(base / 10),
             ("line", "kinematic"): _runs(base * 2)}
    res = _Result(table, [_Plan("line")], ["nn", "computed-torque-oracle", "kinematic"])
    heads = _headlines(_report(res))
    assert heads[0].startswith("line: `nn` has the lowest median IAE") and "next `kinematic` at 2 times" in heads[0]
