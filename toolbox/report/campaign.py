"""The campaign report: tables, statistics, figures and files of a :class:`~toolbox.studies.campaign.CampaignResult`.

``write_campaign(result, out, worst=..., command=...)`` writes, as one set
(:class:`toolbox.core.outputs.OutputSet`: only these names are created or replaced)::

    campaign.parquet  campaign.csv    the table: one row per (scenario, sample, controller)
    campaign.json     spec, seed, engine, versions, source hash, summary statistics (deterministic)
    provenance.json   wall times, platform, date (changes between identical runs; not tracked)
    report.md  report.html            the document (HTML self-contained)
    figures/          ECDF and box plots per scenario, the worst samples' position errors
    worst/            each worst sample as a scenario TOML (python -m toolbox simulate --scenario FILE)

Statistics (all computed here from the table, the numbers in the text are formatted from them):

* per (scenario, controller): divergence rate, median / 95th percentile / mean of each metric
  over the complete runs;
* paired differences ``nn - baseline`` on the samples where both runs are complete: mean
  difference with a percentile bootstrap 95 % confidence interval (:data:`BOOTSTRAP`
  resamples, seeded with the campaign's seed), and the share of samples where ``nn`` is lower;
* drivers: Spearman's rank correlation (``scipy.stats.spearmanr``) of each sampled input with
  the IAE, per controller, over the complete runs.

Complete, diverged, implausible: a run is *diverged* when the simulator says so or its IAE is
not finite; *implausible* when it did not diverge but its RMS wheel torque exceeds the
scenario's ``torque_limit`` or, without one, :data:`PLAUSIBLE_TORQUE` (the RMS is at most the
peak, so no motor of the robot delivered it), or its peak wheel speed exceeds the scenario's
``[contact] motor_speed_limit`` or, without one, :data:`PLAUSIBLE_WHEEL_SPEED` (the rule of
:mod:`toolbox.analysis.plausible`).  The streaming engine does not measure the wheel speed (the
campaign table has no ``peak_wheel_speed`` column), so the wheel-speed rule applies only to a table
that has the column; the report says so.  Only the
*complete* runs (neither) enter the statistics, the ECDFs and the box plots; the implausible
ones are counted in their own column and named in the headlines.

Headlines (:func:`_headlines`): per scenario first the answer -- the controller with the lowest
median IAE, by how much against ``nn``, at what RMS torque --, then ``nn`` against each baseline
by the paired statistics: a side ("lower" / "higher") is stated only when the mean difference's
bootstrap CI excludes 0, the median of the paired differences has the same sign and the share
of pairs where ``nn`` is lower is on the same side of 1/2 (:func:`paired_verdict`); otherwise
the headline says that they disagree and gives all three.
"""
from __future__ import annotations

import io
import math
import os
import platform
import time
from typing import Any, Mapping, Sequence

import numpy as np

from toolbox.analysis import plausible
from toolbox.core.names import file_stem
from toolbox.report.study import (Bullets, Code, Heading, Image, Para, Table, format_value, render_html,
                                  render_markdown, source_hash, versions)

__all__ = ["CAMPAIGN_FILES", "CAMPAIGN_DIRS", "campaign_outputs", "write_campaign", "scenario_toml", "summary",
           "paired_differences", "drivers", "findings", "BOOTSTRAP", "ECDF_POINTS", "TABLE_CHUNK", "ecdf_steps",
           "write_table", "PLAUSIBLE_TORQUE", "PLAUSIBLE_WHEEL_SPEED", "torque_bound", "speed_bound", "bounds",
           "paired_verdict"]

CAMPAIGN_FILES = ("campaign.parquet", "campaign.csv", "report.md", "report.html", "campaign.json",
                  "provenance.json")
CAMPAIGN_DIRS = ("figures", "worst")
BOOTSTRAP = 2000
#: an ECDF curve of more complete runs than this is drawn through this many of its steps, evenly
#: spaced in rank, the first and the last included (at the figure's 1170 px width: the same picture;
#: a 10^6-sample curve would otherwise hold 2 x 10^6 vertices per metric and controller)
ECDF_POINTS = 20_000
LABELS = {"final_position_error": "final position error [m]", "iae_position": "IAE position [m s]",
          "max_position_error_after_event": "max error after the event [m]",
          "rms_wheel_torque": "RMS wheel torque [N m]", "torque_variation_rate": "torque variation [N m/s]"}


def campaign_outputs(out, *, flag: str = "--out"):
    """The :class:`~toolbox.core.outputs.OutputSet` of a campaign in ``out`` (check it before running)."""
    from toolbox.core.outputs import OutputSet  # noqa: PLC0415

    return OutputSet(out, files=CAMPAIGN_FILES, subdirs=CAMPAIGN_DIRS, flag=flag)


# =========================================================================== statistics

#: the bounds of :mod:`toolbox.analysis.plausible` (100 N m RMS torque, 1000 rad/s wheel speed)
PLAUSIBLE_TORQUE, PLAUSIBLE_WHEEL_SPEED = plausible.PLAUSIBLE_TORQUE, plausible.PLAUSIBLE_WHEEL_SPEED

#: the columns :func:`_complete` reads
_STAT_COLUMNS = ("diverged", "iae_position", "rms_wheel_torque")


def torque_bound(plan) -> float:
    """The RMS torque bound of a scenario plan: its ``torque_limit``, else :data:`PLAUSIBLE_TORQUE`."""
    limit = (plan.data or {}).get("torque_limit") if plan is not None else None
    return plausible.bound(limit, PLAUSIBLE_TORQUE)


def speed_bound(plan) -> float:
    """The wheel-speed bound of a scenario plan: its ``[contact] motor_speed_limit`` (> 0), else
    :data:`PLAUSIBLE_WHEEL_SPEED`."""
    contact = (plan.data or {}).get("contact") if plan is not None else None
    limit = contact.get("motor_speed_limit") if isinstance(contact, Mapping) else None
    return plausible.bound(limit, PLAUSIBLE_WHEEL_SPEED)


def bounds(plan) -> tuple[float, float]:
    """(:func:`torque_bound`, :func:`speed_bound`) of a scenario plan."""
    return torque_bound(plan), speed_bound(plan)


def _diverged(rows: Mapping[str, np.ndarray]) -> np.ndarray:
    return rows["diverged"].astype(bool) | ~np.isfinite(rows["iae_position"])


def _beyond(rows: Mapping[str, np.ndarray], bound: tuple[float, float]) -> tuple[np.ndarray, np.ndarray]:
    """(RMS torque above ``bound[0]``, peak wheel speed above ``bound[1]``) of the runs that did not
    diverge; the wheel-speed mask is all False without a ``peak_wheel_speed`` column (not measured)."""
    ok = ~_diverged(rows)
    tq = np.asarray(rows["rms_wheel_torque"], dtype=float)
    torque = ok & np.isfinite(tq) & (tq > bound[0])
    if "peak_wheel_speed" not in rows:
        return torque, np.zeros_like(torque)
    ws = np.asarray(rows["peak_wheel_speed"], dtype=float)
    return torque, ok & np.isfinite(ws) & (ws > bound[1])


def _implausible(rows: Mapping[str, np.ndarray], bound: tuple[float, float]) -> np.ndarray:
    torque, speed = _beyond(rows, bound)
    return torque | speed


def _complete(rows: Mapping[str, np.ndarray], bound: tuple[float, float] = (math.inf, math.inf)) -> np.ndarray:
    return ~_diverged(rows) & ~_implausible(rows, bound)


def _plan(result, label: str):
    return next((p for p in result.spec.scenarios if p.label == label), None)


def summary(result) -> list[dict]:
    """Per (scenario, controller): runs, divergence rate, implausible runs (and the bound), and per
    float metric the median, 95th percentile and mean over the complete runs (None when no run is
    complete)."""
    from toolbox.studies.campaign import FLOAT_METRICS  # noqa: PLC0415

    out = []
    for plan in result.spec.scenarios:
        for c in result.spec.controllers:
            rows = result.select(plan.label, c, tuple(dict.fromkeys(_STAT_COLUMNS + tuple(FLOAT_METRICS))))
            bound = bounds(plan)
            ok, div, bad = _complete(rows, bound), _diverged(rows), _implausible(rows, bound)
            by_torque, by_speed = _beyond(rows, bound)
            row: dict[str, Any] = {"scenario": plan.label, "controller": c, "runs": int(ok.size),
                                   "diverged": int(div.sum()), "divergence_rate": float(div.mean()) if div.size else 0.0,
                                   "implausible": int(bad.sum()),
                                   "implausible_rate": float(bad.mean()) if bad.size else 0.0,
                                   "implausible_torque": int(by_torque.sum()),
                                   "implausible_wheel_speed": int(by_speed.sum()),
                                   "wheel_speed_measured": "peak_wheel_speed" in rows,
                                   "torque_bound": bound[0], "speed_bound": bound[1],
                                   "max_rms_wheel_torque": float(np.nanmax(rows["rms_wheel_torque"][~div]))
                                   if (~div).any() and np.isfinite(rows["rms_wheel_torque"][~div]).any() else None}
            for m in FLOAT_METRICS:
                v = rows[m][ok & np.isfinite(rows[m])]
                row[m] = None if v.size == 0 else {"median": float(np.median(v)),
                                                   "p95": float(np.percentile(v, 95)), "mean": float(v.mean())}
            out.append(row)
    return out


def _bootstrap_ci(d: np.ndarray, rng: np.random.Generator, n_boot: int = BOOTSTRAP, *,
                  budget: int = 2_000_000) -> tuple[float, float]:
    """Percentile bootstrap 95 % CI of the mean of ``d``.  The resamples are drawn in blocks of at
    most ``budget`` indices (16 MB, and as much for their values: a 10^6-pair bootstrap stays
    small); the generator's numbers do not depend on the blocking, so neither does the CI (tested)."""
    means = np.empty(n_boot)
    block = max(1, min(n_boot, budget // max(d.size, 1)))
    for b0 in range(0, n_boot, block):
        b = min(block, n_boot - b0)
        idx = rng.integers(0, d.size, size=(b, d.size))
        means[b0:b0 + b] = d[idx].mean(axis=1)
    lo, hi = np.percentile(means, [2.5, 97.5])
    return float(lo), float(hi)


def paired_differences(result, *, metrics: Sequence[str] | None = None) -> list[dict]:
    """``nn - baseline`` per scenario, baseline and metric over the samples where both runs are
    complete: pairs, mean difference, bootstrap 95 % CI, median difference, share of samples with
    ``nn`` lower."""
    from toolbox.studies.campaign import FLOAT_METRICS  # noqa: PLC0415

    spec = result.spec
    if "nn" not in spec.controllers:
        return []
    metrics = metrics or FLOAT_METRICS
    rng = np.random.default_rng(spec.seed)
    out = []
    for plan in spec.scenarios:
        cols = tuple(dict.fromkeys(_STAT_COLUMNS + tuple(metrics)))
        bound = bounds(plan)
        a = result.select(plan.label, "nn", cols)
        for base in spec.controllers:
            if base == "nn":
                continue
            b = result.select(plan.label, base, cols)
            for m in metrics:
                both = _complete(a, bound) & _complete(b, bound) & np.isfinite(a[m]) & np.isfinite(b[m])
                d = a[m][both] - b[m][both]
                row = {"scenario": plan.label, "baseline": base, "metric": m, "pairs": int(d.size)}
                if d.size:
                    lo, hi = _bootstrap_ci(d, rng)
                    row.update(mean=float(d.mean()), ci_low=lo, ci_high=hi, nn_lower=float((d < 0).mean()),
                               median=float(np.median(d)), baseline_mean=float(b[m][both].mean()))
                out.append(row)
    return out


def drivers(result, *, metric: str = "iae_position") -> list[dict]:
    """Spearman's rank correlation of each sampled input (non-constant) with ``metric`` per
    (scenario, controller), complete runs only; sorted by scenario, controller, |rho| descending."""
    from scipy.stats import spearmanr  # noqa: PLC0415

    out = []
    for plan in result.spec.scenarios:
        for c in result.spec.controllers:
            rows = result.select(plan.label, c, tuple(dict.fromkeys(
                _STAT_COLUMNS + (metric, *(f"draw.{v.name}" for v in plan.vary)))))
            ok = _complete(rows, bounds(plan)) & np.isfinite(rows[metric])
            found = []
            for v in plan.vary:
                x = rows[f"draw.{v.name}"][ok]
                y = rows[metric][ok]
                if x.size < 3 or np.ptp(x) == 0 or np.ptp(y) == 0:
                    continue
                rho = float(spearmanr(x, y).statistic)
                found.append({"scenario": plan.label, "controller": c, "input": v.name, "rho": rho,
                              "n": int(x.size)})
            out += sorted(found, key=lambda r: (-abs(r["rho"]), r["input"]))
    return out


# =========================================================================== findings and headlines


def _fmt(x: float | None) -> str:
    return "n/a" if x is None or (isinstance(x, float) and not math.isfinite(x)) else format_value(x)


def findings(summ: Sequence[Mapping], pairs: Sequence[Mapping], drv: Sequence[Mapping]) -> list[str]:
    """Sentences generated from the numbers (each states what was compared and how)."""
    out = []
    scenarios = list(dict.fromkeys(r["scenario"] for r in summ))
    for sc in scenarios:
        rows = [r for r in summ if r["scenario"] == sc and r["iae_position"] is not None]
        if rows:
            best = min(rows, key=lambda r: r["iae_position"]["median"])
            worst = max(rows, key=lambda r: r["iae_position"]["median"])
            out.append(f"{sc}: the lowest median IAE is `{best['controller']}`'s "
                       f"({_fmt(best['iae_position']['median'])} m s), the highest `{worst['controller']}`'s "
                       f"({_fmt(worst['iae_position']['median'])} m s).")
        bad = [r for r in summ if r["scenario"] == sc and r.get("implausible")]
        if bad:
            out.append(f"{sc}: implausible runs ({_why(bad[0])}; not diverged, but no motor delivers that): "
                       + ", ".join(f"`{r['controller']}` ({r['implausible']} of {r['runs']}{_which(r)})"
                                   for r in bad) + ".")
        div = [r for r in summ if r["scenario"] == sc and r["diverged"]]
        if div:
            out.append(f"{sc}: runs diverged under " + ", ".join(
                f"`{r['controller']}` ({r['diverged']} of {r['runs']}, {100 * r['divergence_rate']:.3g} %)"
                for r in div) + ".")
        else:
            out.append(f"{sc}: no run diverged under any controller.")
        for p in pairs:
            if p["scenario"] != sc or p["metric"] != "iae_position" or not p["pairs"]:
                continue
            verdict = paired_verdict(p)
            verdict = {"disagree": "neither lower nor higher: the mean, the median and the share disagree",
                       "not different": "not different (the CI contains 0)"}.get(verdict, verdict)
            out.append(f"{sc}: paired IAE `nn` - `{p['baseline']}`: mean {_fmt(p['mean'])} m s, 95 % CI "
                       f"[{_fmt(p['ci_low'])}, {_fmt(p['ci_high'])}], median {_fmt(p.get('median'))} m s over "
                       f"{p['pairs']} samples; `nn` is lower on {100 * p['nn_lower']:.3g} % of the samples: "
                       f"`nn` is {verdict}.")
        for c in dict.fromkeys(d["controller"] for d in drv if d["scenario"] == sc):
            top = [d for d in drv if d["scenario"] == sc and d["controller"] == c]
            if top:
                t = top[0]
                out.append(f"{sc}: the IAE of `{c}` depends most on `{t['input']}` (Spearman rho = "
                           f"{t['rho']:.3g}).")
    return out


#: the paired statistics a headline must find agreeing before it states a side
PAIRED_STATISTICS = ("mean difference's 95 % bootstrap CI", "median of the paired differences",
                     "share of pairs where `nn` is lower")


def paired_verdict(p: Mapping) -> str:
    """``"lower"`` / ``"higher"`` (``nn`` against the baseline) when the three paired statistics
    agree: the mean difference's CI excludes 0 on that side, the median difference has that sign
    and the share of pairs where ``nn`` is lower is above (below) 1/2; ``"not different"`` when
    none of them points anywhere (CI contains 0, median 0, share 1/2); else ``"disagree"``."""
    mean = "lower" if p["ci_high"] < 0 else "higher" if p["ci_low"] > 0 else ""
    med = p.get("median")
    median = "" if med is None or med == 0 else "lower" if med < 0 else "higher"
    share = p.get("nn_lower")
    share_side = "" if share is None or share == 0.5 else "lower" if share > 0.5 else "higher"
    sides = {mean, median, share_side}
    if len(sides) == 1:
        return sides.pop() or "not different"
    return "disagree"


def _paired_numbers(p: Mapping) -> str:
    from toolbox.report.headlines import number, percent  # noqa: PLC0415

    return (f"mean {number(p['mean'])} m s, 95 % CI [{number(p['ci_low'])}, {number(p['ci_high'])}], median "
            f"{number(p['median'])} m s, `nn` lower on {percent(p['nn_lower'])} of {p['pairs']} pairs")


def _why(r: Mapping) -> str:
    """The bounds of a summary row, as the implausible-run notes state them."""
    text = f"RMS wheel torque above {_fmt(r.get('torque_bound'))} N m"
    if r.get("wheel_speed_measured"):
        text += f" or peak wheel speed above {_fmt(r.get('speed_bound'))} rad/s"
    return text


def _which(r: Mapping) -> str:
    """``": 3 torque, 1 wheel speed"`` (which bound the implausible runs of a summary row exceed),
    or "" when only the torque is measured."""
    if not r.get("wheel_speed_measured"):
        return ""
    return f": {r.get('implausible_torque', 0)} torque, {r.get('implausible_wheel_speed', 0)} wheel speed"


def _headlines(summ, pairs, anchors: Mapping[str, str]) -> list:
    """Headline statements (toolbox.report.headlines): at most eight, from the numbers.  Per
    scenario the answer first (:func:`_answer`), then the implausible runs, the divergence of
    ``nn``, and ``nn`` against each baseline by :func:`paired_verdict`."""
    from toolbox.report.headlines import Headline, percent, select  # noqa: PLC0415

    cands: list = []
    scen = list(dict.fromkeys(r["scenario"] for r in summ))
    cands += [_answer(summ, sc, anchors) for sc in scen]
    bad = [r for r in summ if r.get("implausible")]
    if bad:
        by_sc = {sc: [r for r in bad if r["scenario"] == sc] for sc in scen}
        parts = []
        for sc, rs in by_sc.items():
            if rs:
                top = max((r["max_rms_wheel_torque"] for r in rs if r.get("max_rms_wheel_torque") is not None),
                          default=None)
                parts.append(f"{sc}: " + ", ".join(f"`{r['controller']}` {r['implausible']} of {r['runs']}{_which(r)}"
                                                   for r in rs)
                             + f" ({_why(rs[0])}"
                             + (f"; RMS torque up to {_fmt(top)} N m" if top is not None else "") + ")")
        cands.append(Headline("Implausible runs, counted apart from the divergences and left out of the statistics "
                              "and the plots: " + "; ".join(parts) + ".",
                              {sc: sum(r["implausible"] for r in rs) for sc, rs in by_sc.items()},
                              anchors["divergence"], source="divergence", rule="implausible"))
    rate = {sc: max((r["divergence_rate"] for r in summ if r["scenario"] == sc and r["controller"] == "nn"),
                    default=None) for sc in scen}
    if all(v is not None for v in rate.values()) and rate:
        cands.append(Headline("`nn` diverges on " + ", ".join(f"{percent(v)} of the {sc} samples"
                                                              for sc, v in rate.items()) + ".",
                              rate, anchors["divergence"], source="divergence", rule="nn_divergence"))
    for sc in scen:
        ps = [p for p in pairs if p["scenario"] == sc and p["metric"] == "iae_position" and p["pairs"]]
        if not ps:
            continue
        verdict = {p["baseline"]: paired_verdict(p) for p in ps}
        parts = []
        for side, words in (("lower", "lower than"), ("higher", "higher than"), ("not different", "not different from")):
            names = [b for b, v in verdict.items() if v == side]
            if names:
                parts.append(f"{words} " + ", ".join(f"`{b}`" for b in names))
        text = (f"{sc}: by the paired IAE differences (a side only where the {PAIRED_STATISTICS[0]}, the "
                f"{PAIRED_STATISTICS[1]} and the {PAIRED_STATISTICS[2]} agree), `nn` is "
                + ("; ".join(parts) if parts else "not ranked"))
        split = [p for p in ps if verdict[p["baseline"]] == "disagree"]
        if split:
            text += "; the statistics disagree against " + "; ".join(
                f"`{p['baseline']}` ({_paired_numbers(p)})" for p in split)
        agreed = [p for p in ps if verdict[p["baseline"]] in ("lower", "higher")]
        if agreed:
            best = max(agreed, key=lambda p: abs(p["median"]))
            text += (f"; the largest agreed difference is against `{best['baseline']}`: median "
                     f"{_fmt(abs(best['median']))} m s {verdict[best['baseline']]}")
        cands.append(Headline(text + ".", {sc: verdict}, anchors["paired"], source="paired differences",
                              rule="paired_iae"))
    return select(cands)


def _answer(summ, sc: str, anchors: Mapping[str, str]):
    """Who has the lowest median IAE on ``sc`` among the implementable controllers (bounds
    excluded), by how much against ``nn``, at what median RMS wheel torque (complete runs only;
    the runs left out named)."""
    from toolbox.report.headlines import Headline, controller_kind, number  # noqa: PLC0415

    rows = [r for r in summ if r["scenario"] == sc and r.get("iae_position") is not None
            and controller_kind({"controller": r["controller"]}) != "bound"]  # a bound never wins
    if not rows:
        return None
    win = min(rows, key=lambda r: r["iae_position"]["median"])
    nn = next((r for r in rows if r["controller"] == "nn"), None)

    def tq(r):
        return (r.get("rms_wheel_torque") or {}).get("median")

    def left_out(r):
        k = r.get("diverged", 0) + r.get("implausible", 0)
        return f" ({k} of its {r['runs']} runs diverged or implausible, left out)" if k else ""

    w_iae = win["iae_position"]["median"]
    if nn is None or win is nn:
        others = sorted((r for r in rows if r is not win), key=lambda r: r["iae_position"]["median"])
        text = f"{sc}: `{win['controller']}` has the lowest median IAE, {number(w_iae)} m s{left_out(win)}"
        value = None
        if others and w_iae > 0:
            value = others[0]["iae_position"]["median"] / w_iae
            text += (f"; next `{others[0]['controller']}` at {number(value, 3)} times that "
                     f"({number(others[0]['iae_position']['median'])} m s)")
        return Headline(text + ".", {sc: value}, anchors["summary"], source="metrics per controller", rule="answer")
    n_iae = nn["iae_position"]["median"]
    ratio = n_iae / w_iae if w_iae > 0 else math.inf
    text = (f"{sc}: `{win['controller']}` has the lowest median IAE, {number(ratio, 3)} times lower than `nn` "
            f"({number(w_iae)} against {number(n_iae)} m s){left_out(win)}")
    if tq(win) is not None and tq(nn):
        text += (f", at {number(tq(win) / tq(nn), 3)} times the median RMS wheel torque of `nn` "
                 f"({number(tq(win))} against {number(tq(nn))} N m)")
    return Headline(text + ".", {sc: ratio}, anchors["summary"], source="metrics per controller", rule="answer",
                    extra={"winner": win["controller"]})


# =========================================================================== scenario TOML


def _toml_string(text: str) -> str:
    """A TOML basic string of ``text``: every character as itself (UTF-8, outside the BMP
    too: no surrogate-pair escapes, which TOML refuses), but ``"``, ``\\`` and the control
    characters escaped."""
    out = []
    for ch in text:
        o = ord(ch)
        if ch in '"\\':
            out.append("\\" + ch)
        elif o < 0x20 or o == 0x7F:
            out.append({"\n": "\\n", "\t": "\\t", "\r": "\\r", "\b": "\\b", "\f": "\\f"}.get(ch, f"\\u{o:04X}"))
        elif 0xD800 <= o <= 0xDFFF:  # a lone surrogate (not text; not encodable)
            raise ValueError(f"not a TOML string: {text!r} holds a lone surrogate")
        else:
            out.append(ch)
    return '"' + "".join(out) + '"'


def _toml_key(key: str) -> str:
    return key if key and all(ch.isascii() and (ch.isalnum() or ch in "_-") for ch in key) else _toml_string(key)


def _toml_comment(line: str) -> str:
    """A comment line: control characters (not allowed in a TOML comment) shown as ``?``."""
    return "# " + "".join("?" if (ord(ch) < 0x20 and ch != "\t") or ord(ch) == 0x7F
                          or 0xD800 <= ord(ch) <= 0xDFFF else ch for ch in line)


def _toml_value(v: Any) -> str:
    if isinstance(v, bool):
        return "true" if v else "false"
    if isinstance(v, int):
        return str(v)
    if isinstance(v, float):
        if math.isnan(v):
            return "nan"
        if math.isinf(v):
            return "inf" if v > 0 else "-inf"
        return repr(v)
    if isinstance(v, str):
        return _toml_string(v)
    if isinstance(v, (list, tuple)):
        return "[" + ", ".join(_toml_value(x) for x in v) + "]"
    if isinstance(v, Mapping):
        return "{ " + ", ".join(f"{_toml_key(k)} = {_toml_value(x)}" for k, x in v.items() if x is not None) + " }"
    raise TypeError(f"not a TOML value: {type(v).__name__}")


def scenario_toml(data: Mapping[str, Any], *, header: str = "") -> str:
    """A scenario file for ``data`` (:meth:`Scenario.to_dict` layout): ``load_scenario`` of it
    gives a scenario equal to the one ``data`` came from (floats written with ``repr``)."""
    lines = [_toml_comment(line) for line in header.splitlines()]
    tables = []
    for k, v in data.items():
        if v is None:
            continue
        if isinstance(v, Mapping):
            tables.append((k, v))
        else:
            lines.append(f"{_toml_key(k)} = {_toml_value(v)}")
    for k, v in tables:
        lines.append("")
        lines.append(f"[{_toml_key(k)}]")
        for kk, vv in v.items():
            if vv is not None:
                lines.append(f"{_toml_key(kk)} = {_toml_value(vv)}")
    return "\n".join(lines) + "\n"


# =========================================================================== figures


def _figure(w: float, h: float):
    from matplotlib.backends.backend_agg import FigureCanvasAgg  # noqa: PLC0415
    from matplotlib.figure import Figure  # noqa: PLC0415

    fig = Figure(figsize=(w, h))
    FigureCanvasAgg(fig)
    return fig


def _png(fig) -> bytes:
    from toolbox.report.figures import png_metadata  # noqa: PLC0415

    buf = io.BytesIO()
    fig.savefig(buf, format="png", dpi=90, metadata=png_metadata(fig))
    return buf.getvalue()


def ecdf_steps(v: np.ndarray, n: int, points: int = ECDF_POINTS) -> tuple[np.ndarray, np.ndarray]:
    """``(x, y)`` of the ECDF of the sorted values ``v`` over ``n`` samples (``y = rank / n``: the
    curve stays below 1 when some samples have no value); more than ``points`` values: the steps
    at ``points`` ranks evenly spaced, the first and the last included."""
    k = np.arange(v.size)
    if v.size > points:
        k = np.unique(np.linspace(0, v.size - 1, points).round().astype(np.int64))
    return v[k], (k + 1) / n


def _ecdf_figure(result, label: str) -> bytes:
    from toolbox.studies.campaign import FLOAT_METRICS  # noqa: PLC0415

    fig = _figure(13, 6.5)
    axes = fig.subplots(2, 3).ravel()
    for ax, m in zip(axes, FLOAT_METRICS):
        lo, hi = math.inf, -math.inf
        for c in result.spec.controllers:
            rows = result.select(label, c, tuple(dict.fromkeys(_STAT_COLUMNS + (m,))))
            v = np.sort(rows[m][_complete(rows, bounds(_plan(result, label))) & np.isfinite(rows[m])])
            if v.size:
                ax.step(*ecdf_steps(v, rows[m].size), where="post", label=c)
                lo, hi = min(lo, v[0]), max(hi, v[-1])
        ax.set_xlabel(LABELS[m])
        ax.set_ylabel("fraction of samples")
        ax.grid(alpha=0.3)
        if lo > 0 and hi / lo > 50:  # a wide positive range: log axis
            ax.set_xscale("log")
    axes[0].legend(fontsize=8)
    axes[-1].axis("off")
    fig.suptitle(f"{label}: ECDF of each metric over the complete runs (divergences and implausible runs keep the "
                 "curve below 1)")
    fig.subplots_adjust(left=0.06, right=0.98, top=0.92, bottom=0.09, hspace=0.35, wspace=0.25)
    return _png(fig)


def _box_figure(result, label: str) -> bytes:
    from toolbox.studies.campaign import FLOAT_METRICS  # noqa: PLC0415

    fig = _figure(13, 6.5)
    axes = fig.subplots(2, 3).ravel()
    ctrls = list(result.spec.controllers)
    bound = bounds(_plan(result, label))
    n_bad = 0
    for ax, m in zip(axes, FLOAT_METRICS):
        data = []
        for c in ctrls:
            rows = result.select(label, c, tuple(dict.fromkeys(_STAT_COLUMNS + (m,))))
            if m == FLOAT_METRICS[0]:
                n_bad += int(_implausible(rows, bound).sum())
            v = rows[m][_complete(rows, bound) & np.isfinite(rows[m])]  # implausible runs: not in the scale
            data.append(v if v.size else np.array([np.nan]))
        ax.boxplot(data, showfliers=True, flierprops={"markersize": 2})
        ax.set_xticks(range(1, len(ctrls) + 1), ctrls, rotation=20, fontsize=8)
        ax.set_ylabel(LABELS[m])
        ax.grid(alpha=0.3, axis="y")
    axes[-1].axis("off")
    fig.suptitle(f"{label}: distribution of each metric per controller (box: quartiles; whiskers: 1.5 IQR)"
                 + (f"; {n_bad} implausible run(s) (RMS torque > {format_value(bound[0])} N m) left out" if n_bad else ""))
    fig.subplots_adjust(left=0.06, right=0.98, top=0.92, bottom=0.12, hspace=0.4, wspace=0.25)
    return _png(fig)


def _worst_figure(label: str, items: Sequence[Mapping]) -> bytes:
    n = len(items)
    fig = _figure(12, 2.6 * n + 0.6)
    axes = np.atleast_1d(fig.subplots(n, 1, squeeze=False).ravel())
    for ax, it in zip(axes, items):
        for c, res in it["runs"].items():
            ax.plot(res.t, res.position_error, label=c, lw=1)
        ax.set_ylabel("position error [m]")
        ax.set_title(f"sample {it['sample']}", fontsize=9)
        ax.grid(alpha=0.3)
    axes[0].legend(fontsize=8)
    axes[-1].set_xlabel("t [s]")
    fig.suptitle(f"{label}: the worst samples re-run with full trajectories")
    fig.subplots_adjust(left=0.07, right=0.98, top=1 - 0.5 / (2.6 * n + 0.6), bottom=0.6 / (2.6 * n + 0.6),
                        hspace=0.5)
    return _png(fig)


# =========================================================================== document


HEADINGS = {"divergence": "Divergence rate", "paired": "Paired differences nn minus baseline",
            "drivers": "What drives the error", "worst": "Worst samples", "summary": "Metrics per controller"}


def _anchors() -> dict[str, str]:
    from toolbox.report.headlines import slug  # noqa: PLC0415

    return {k: "#" + slug(v) for k, v in HEADINGS.items()}


def build_document(result, summ, pairs, drv, worst: Mapping[str, Sequence[Mapping]], figures: Sequence[str],
                   command: str = "", info: Mapping[str, Any] | None = None) -> list:
    from toolbox.report.headlines import headline_items  # noqa: PLC0415
    from toolbox.studies.campaign import FLOAT_METRICS  # noqa: PLC0415

    spec, info = result.spec, {**result.info, **(info or {})}
    b: list = [Heading(1, f"Robustness campaign: {spec.name}")]
    if spec.description:
        b.append(Para(spec.description))
    b.append(Heading(2, "Headlines"))
    hs = _headlines(summ, pairs, _anchors())
    b.append(Bullets(headline_items(hs)) if hs else Para("No headline: the data the rules need are missing."))
    first = next((f for f in figures if "/box_" in f), figures[0] if figures else None)
    if first is not None:  # the first figure on the first screen
        b.append(Image(first, first.rsplit("/", 1)[-1].replace(".png", "").replace("_", " ")))
    b.append(Para(
        f"{spec.runs} samples per scenario ({spec.method}, seed {spec.seed}) of {len(spec.scenarios)} scenario(s) "
        f"({', '.join(p.label for p in spec.scenarios)}) under {len(spec.controllers)} controllers "
        f"({', '.join(f'`{c}`' for c in spec.controllers)}): {info['rows']} runs. Every controller sees the same "
        f"samples (paired). Metrics engine: `{info['engine']}`"
        + (f"; command: `{command}`." if command else ".")))
    b.append(Heading(2, "Sampled inputs"))
    vrows = []
    for p in spec.scenarios:
        for v in p.vary:
            d = {k: getattr(v.dist, k) for k in v.dist.__dataclass_fields__}
            vrows.append([p.label, f"`{v.name}`", ", ".join(f"`{k}`" for k in v.keys), type(v.dist).__name__,
                          ", ".join(f"{k}={format_value(x) if isinstance(x, float) else x}" for k, x in d.items()),
                          v.mode])
    b.append(Table(["scenario", "input", "keys", "distribution", "parameters", "mode"], vrows, source="spec"))
    b.append(Para("Modes: `absolute` sets the key to the draw, `offset` adds the draw to the scenario's value, "
                  "`scale` multiplies it."))
    b.append(Heading(2, "Findings"))
    b.append(Bullets(findings(summ, pairs, drv)))
    b.append(Heading(2, HEADINGS["divergence"]))
    measured = any(r.get("wheel_speed_measured") for r in summ)
    b.append(Para("Diverged: the simulator stopped the run or its IAE is not finite. Implausible: not diverged, but "
                  f"the RMS wheel torque is above the scenario's `torque_limit` (else {_fmt(PLAUSIBLE_TORQUE)} N m), "
                  "or the peak wheel speed above its `[contact] motor_speed_limit` (else "
                  f"{_fmt(PLAUSIBLE_WHEEL_SPEED)} rad/s): no motor of the robot delivers it. Neither enters the "
                  "statistics or the plots."
                  + ("" if measured else " The streaming engine does not measure the wheel speed: here only the "
                     "torque is checked (the study report checks both).")))
    b.append(Table(["scenario", "controller", "runs", "diverged", "rate", "implausible", "torque bound [N m]"]
                   + (["by torque", "by wheel speed", "speed bound [rad/s]"] if measured else []),
                   [[r["scenario"], f"`{r['controller']}`", str(r["runs"]), str(r["diverged"]),
                     f"{100 * r['divergence_rate']:.3g} %", str(r.get("implausible", 0)),
                     _fmt(r.get("torque_bound"))]
                    + ([str(r.get("implausible_torque", 0)), str(r.get("implausible_wheel_speed", 0)),
                        _fmt(r.get("speed_bound"))] if measured else []) for r in summ], source="summary"))
    b.append(Heading(2, HEADINGS["summary"]))
    b.append(Para("Median (95th percentile) over the complete runs."))
    b.append(Table(["scenario", "controller", *[LABELS[m] for m in FLOAT_METRICS]],
                   [[r["scenario"], f"`{r['controller']}`",
                     *[("n/a" if r[m] is None else f"{format_value(r[m]['median'])} ({format_value(r[m]['p95'])})")
                       for m in FLOAT_METRICS]] for r in summ], source="summary"))
    for fig in figures:
        if fig != first:
            b.append(Image(fig, fig.rsplit("/", 1)[-1].replace(".png", "").replace("_", " ")))
    b.append(Heading(2, HEADINGS["paired"]))
    b.append(Para(f"On each sample where both runs are complete, d = metric(`nn`) - metric(baseline). Mean of d "
                  f"with a percentile bootstrap 95 % confidence interval ({BOOTSTRAP} resamples of the pairs, "
                  f"seeded with the campaign seed {spec.seed}); the median of d; 'nn lower': the share of samples "
                  "with d < 0; verdict: a side only when the three agree (else 'disagree')."))
    b.append(Table(["scenario", "baseline", "metric", "pairs", "mean d", "95 % CI", "median d", "nn lower", "verdict"],
                   [[p["scenario"], f"`{p['baseline']}`", p["metric"], str(p["pairs"]),
                     _fmt(p.get("mean")), f"[{_fmt(p.get('ci_low'))}, {_fmt(p.get('ci_high'))}]",
                     _fmt(p.get("median")),
                     "n/a" if "nn_lower" not in p else f"{100 * p['nn_lower']:.3g} %",
                     paired_verdict(p) if "nn_lower" in p else "n/a"] for p in pairs],
                   source="paired"))
    b.append(Heading(2, HEADINGS["drivers"]))
    b.append(Para("Spearman's rank correlation rho (`scipy.stats.spearmanr`) between each sampled input and the "
                  "IAE, per controller, over the complete runs (monotone dependence; |rho| near 1: the input "
                  "orders the error)."))
    b.append(Table(["scenario", "controller", "input", "rho", "runs"],
                   [[d["scenario"], f"`{d['controller']}`", f"`{d['input']}`", f"{d['rho']:.3g}", str(d["n"])]
                    for d in drv], source="drivers"))
    b.append(Heading(2, HEADINGS["worst"]))
    from toolbox.studies.campaign import primary_controller  # noqa: PLC0415

    b.append(Para(f"The samples where `{primary_controller(spec)}` does worst (diverged first, then the largest "
                  "IAE), re-run with full trajectories. Each is written as a scenario file in `worst/`; "
                  "`python -m toolbox simulate --scenario worst/FILE --controller NAME` reproduces its row."))
    for label, items in worst.items():
        rows = []
        for it in items:
            sel = {c: result.select(label, c, ("sample", *_STAT_COLUMNS)) for c in spec.controllers}
            cells = []
            for c in spec.controllers:
                r = sel[c]
                i = int(np.flatnonzero(r["sample"] == it["sample"])[0])
                if _diverged(r)[i]:
                    cells.append("diverged")
                elif _implausible(r, bounds(_plan(result, label)))[i]:
                    cells.append(f"{format_value(float(r['iae_position'][i]))} (implausible: RMS torque "
                                 f"{format_value(float(r['rms_wheel_torque'][i]))} N m)")
                else:
                    cells.append(format_value(float(r["iae_position"][i])))
            rows.append([str(it["sample"]), f"`worst/{it['file']}`",
                         ", ".join(f"{k}={format_value(v)}" for k, v in it["overrides"].items()), *cells])
        b.append(Table(["sample", "file", "overrides", *[f"IAE `{c}`" for c in spec.controllers]], rows,
                       source="worst", caption=f"{label}:"))
    b.append(Heading(2, "Reproduce"))
    b.append(Code(command or "python -m toolbox campaign SPEC.toml", "sh"))
    b.append(Para(f"Source hash `{info.get('source_hash', '')[:16]}`; spec sha256 `{info['spec_sha256'][:16]}`. "
                  "Wall times, the platform and the date are in `provenance.json` beside this report (not "
                  "tracked)."))
    return b


def reproduce_command(file: str, controller: str, options: Mapping[str, Any]) -> str:
    """``python -m toolbox simulate --scenario FILE --controller NAME [--set KEY=VALUE ...]``
    for a run with simulator ``options`` (nested mappings as dotted keys, values as JSON)."""
    import json  # noqa: PLC0415
    import shlex  # noqa: PLC0415

    sets = []
    flags = []
    options = dict(options)
    for key in ("plant_model", "controller_model"):  # a model reference: simulate's own flags
        if key in options:
            flags += ["--" + key.replace("_", "-"), shlex.quote(str(options.pop(key)))]

    def walk(prefix: str, value: Any) -> None:
        if isinstance(value, Mapping):
            for k, v in value.items():
                walk(f"{prefix}.{k}", v)
        else:
            sets.append(f"{prefix}={json.dumps(value)}")

    for k, v in options.items():
        walk(k, v)
    return " ".join(["python -m toolbox simulate --scenario", shlex.quote(file), "--controller", controller,
                     *flags, *[f"--set {shlex.quote(s)}" for s in sets]])


#: rows per piece of the table files: each piece is one Parquet row group and one stretch of the CSV
TABLE_CHUNK = 65_536


def write_table(result, parquet_path, csv_path, *, chunk: int = TABLE_CHUNK) -> None:
    """The campaign table as Parquet (pyarrow, zstd) and CSV (``%.17g``: every float round-trips),
    written ``chunk`` rows at a time: memory grows with the chunk, not with the table (a
    10^6-row table would take ~0.2 GB as one DataFrame and ~0.4 GB more as one CSV string)."""
    import pyarrow as pa  # noqa: PLC0415
    import pyarrow.parquet as pq  # noqa: PLC0415

    writer = None
    try:
        with open(csv_path, "w", encoding="utf-8", newline="") as fh:
            for start in range(0, max(result.n_rows, 1), chunk):
                df = result.to_pandas(start, start + chunk)
                df.to_csv(fh, index=False, header=start == 0, lineterminator="\n", float_format="%.17g")
                table = pa.Table.from_pandas(df, preserve_index=False)
                if writer is None:
                    # an absolute path: pyarrow expands a leading "~" (--out "~" is a folder named ~ here)
                    writer = pq.ParquetWriter(os.path.abspath(parquet_path), table.schema, compression="zstd")
                writer.write_table(table)
    finally:
        if writer is not None:
            writer.close()


def write_campaign(result, out, *, worst: Mapping[str, Sequence[Mapping]] | None = None, command: str = "",
                   figures: bool = True) -> dict:
    """Write the campaign's files into ``out`` (a folder path or a checked :func:`campaign_outputs`);
    ``worst``: :func:`toolbox.studies.campaign.worst_trajectories`.  Returns the summary statistics."""
    from toolbox.core.outputs import OutputSet  # noqa: PLC0415

    outputs = out if isinstance(out, OutputSet) else campaign_outputs(out)
    outputs.check()
    t0 = time.perf_counter()
    worst = dict(worst or {})
    summ, pairs, drv = summary(result), paired_differences(result), drivers(result)
    t_stats = time.perf_counter() - t0
    vers = versions()
    for pkg in ("pandas", "pyarrow", "dask", "distributed"):
        try:
            from importlib import metadata  # noqa: PLC0415

            vers[pkg] = metadata.version(pkg)
        except Exception:  # noqa: BLE001 - not installed
            pass
    info = {**result.info, "source_hash": source_hash(),
            "versions": {k: v for k, v in vers.items() if k != "platform"}}
    with outputs.staging() as stage:
        figs: list[str] = []
        if figures:
            stage.mkdir("figures")
            for p in result.spec.scenarios:
                for kind, fn in (("ecdf", _ecdf_figure), ("box", _box_figure)):
                    name = f"figures/{kind}_{file_stem(p.label)}.png"
                    stage.write_bytes(name, fn(result, p.label))
                    figs.append(name)
                if worst.get(p.label):
                    name = f"figures/worst_{file_stem(p.label)}.png"
                    stage.write_bytes(name, _worst_figure(p.label, worst[p.label]))
                    figs.append(name)
        stage.mkdir("worst")
        j_of = {p.label: j for j, p in enumerate(result.spec.scenarios)}
        for label, items in worst.items():
            for rank, it in enumerate(items, 1):
                fname = f"{file_stem(label)}-{rank}-sample{it['sample']}.toml"  # a name is data, not a path
                it["file"] = fname
                data = it["scenario"].to_dict()
                data["description"] = (f"campaign {result.spec.name}: sample {it['sample']} of {label} "
                                       f"(rank {rank} of the worst)")
                it["commands"] = {c: reproduce_command(f"worst/{fname}", c,
                                                        result.spec.portable_options(j_of[label], c))
                                  for c in result.spec.controllers}
                header = (f"Campaign {result.spec.name!r}, scenario {label}, sample {it['sample']} "
                          f"(worst rank {rank}).\nOverrides of the base scenario: "
                          + ", ".join(f"{k} = {v!r}" for k, v in it["overrides"].items())
                          + "\nReproduce each row (from the report's folder):\n"
                          + "\n".join(f"  {cmd}" for cmd in it["commands"].values()))
                stage.write_text(f"worst/{fname}", scenario_toml(data, header=header))
        write_table(result, stage.path("campaign.parquet"), stage.path("campaign.csv"))
        blocks = build_document(result, summ, pairs, drv, worst, figs, command, info)
        stage.write_text("report.md", render_markdown(blocks))
        root = stage.root
        stage.write_text("report.html", render_html(blocks, title=f"Campaign {result.spec.name}",
                                                    image_loader=lambda rel: (root / rel).read_bytes()))
        doc = {**info, "summary": summ, "paired_differences": pairs, "drivers": drv,
               "worst": {k: [{"sample": it["sample"], "file": f"worst/{it['file']}", "overrides": it["overrides"],
                              "commands": it["commands"]} for it in v] for k, v in worst.items()}}
        stage.write_json("campaign.json", doc)
        from datetime import datetime, timezone  # noqa: PLC0415

        stage.write_json("provenance.json", {
            "format": "nhbot-provenance/1", "command": command,
            "created": datetime.now(timezone.utc).isoformat(timespec="seconds"),
            "platform": platform.platform(), "cpus": os.cpu_count(),
            "load_average": list(os.getloadavg()) if hasattr(os, "getloadavg") else None,
            "timings_s": {**{k: v for k, v in result.timings.items()}, "statistics_s": t_stats,
                          "report_s": time.perf_counter() - t0}})
    return {"summary": summ, "paired": pairs, "drivers": drv}
