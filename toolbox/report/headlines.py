"""Headlines: the few statements a reader should take from a report, chosen by rules in code.

A report opens with at most :data:`MAX_HEADLINES` statements.  Each is a :class:`Headline`:
a generated sentence (Markdown: code spans and ``[text](#anchor)`` links), the number(s) it
states as computed (``value``: a float, or ``{scenario: float}`` when it states one number
per scenario) and ``link``, the ``#anchor`` of the table or figure the number comes from.
Nothing in a sentence is typed in: every number is formatted from ``value`` by
:func:`number` / :func:`percent`, so a test can recompute it from the report's JSON and
parse it back out of the sentence.

Reusable API (the study, the verification and the campaign reports use it)::

    from toolbox.report.headlines import Headline, render_headlines, headline_items, slug

    hs = [Headline("`nn` ranks 2 of 6 ...", {"line": 2}, "#ranking", source="ranking")]
    headline_items(hs)          # -> ["`nn` ranks 2 of 6 ... ([ranking](#ranking))", ...]  (Markdown bullet texts)
    render_headlines(hs)        # -> "## Headlines\\n\\n- ...\\n" (a Markdown section, for hand-built documents)

* ``link`` must be the anchor of a heading of the same document: :func:`slug` gives the
  anchor of a heading text (the study report's HTML ids use it; for headings without
  runs of punctuation between words it equals GitHub's Markdown anchor).
* Rules return ``None`` when their data are missing (a quick run, a subset of controllers),
  so a report shows only the statements it can support; :func:`select` keeps the first
  :data:`MAX_HEADLINES` in rule order.
* Bounds (``Controller.kind == "bound"``: ``ideal-kinematic``, ``computed-torque-oracle``)
  are never ranked with the controllers; a row's kind is its ``"kind"`` field, else the
  controller registry's.

Study rules (:func:`study_headlines`, input: ``metrics.json``'s ``runs``): first the answer --
the implementable controller with the lowest IAE per scenario, how many times lower than
``nn`` and at how many times its RMS wheel torque (:func:`winner`) --, the implausible runs (RMS
torque or peak wheel speed beyond the bounds of :mod:`toolbox.analysis.plausible`, which are never
ranked, so never the winner: :func:`implausible_runs`), then the learning's
contribution IAE(Gamma = 0) - IAE(baseline); the robust term's contribution
IAE(no robust term) - IAE(baseline); the rank of ``nn`` among the implementable
controllers; ``nn`` against the best bound; the chattering ratio (torque variation of the
sign robust term over the largest of the tanh variants); whether the weights converge
to the base parameters (largest relative error at the end); where the printed learning
law (38) loses to the derived one.  Verification rules (:func:`verify_headlines`, input:
``verify.json``): checks verified / with a counterexample, the margin of the verified
checks, the worst violation, the trajectory checks.
"""
from __future__ import annotations

import math
import re
from dataclasses import dataclass, field
from typing import Any, Callable, Iterable, Mapping, Sequence

from toolbox.analysis import plausible

__all__ = ["MAX_HEADLINES", "Headline", "headline_items", "number", "percent", "render_headlines", "select",
           "slug", "study_headlines", "verify_headlines", "controller_kind", "ANCHORS", "implausible",
           "implausible_runs", "implausible_text", "row_bounds"]

MAX_HEADLINES = 8
#: a relative contribution below this counts as "hardly matters"
NEGLIGIBLE = 0.01
#: a weight estimate within this relative error of its base parameter counts as converged
CONVERGED = 0.05


@dataclass(frozen=True)
class Headline:
    """One statement: ``text`` (Markdown), ``value`` (the number(s) in it), ``link`` (``#anchor``).

    ``source`` names the linked table or figure in the rendered item; ``rule`` the rule
    that made it."""

    text: str
    value: Any
    link: str
    source: str = "table"
    rule: str = ""
    extra: Mapping[str, Any] = field(default_factory=dict)


def slug(text: str) -> str:
    """The anchor of a heading: lower case, punctuation dropped, spaces to ``-``, runs of ``-`` collapsed."""
    s = re.sub(r"[^\w\- ]", "", text.lower()).strip().replace(" ", "-")
    return re.sub(r"-+", "-", s)


def number(x: float, digits: int = 4) -> str:
    """``x`` with ``digits`` significant digits (the reports' convention)."""
    if x == 0:
        return "0"
    if not math.isfinite(x):
        return str(x)
    return f"{x:.{digits}g}"


def percent(fraction: float, digits: int = 3, *, sign: bool = False) -> str:
    """``fraction`` (0.0123) as ``"1.23 %"`` (``"+1.23 %"`` with ``sign``)."""
    s = number(100.0 * fraction, digits)
    if sign and not s.startswith("-") and 100.0 * fraction != 0:
        s = "+" + s
    return s + " %"


def headline_items(headlines: Iterable[Headline]) -> list[str]:
    """The Markdown text of each headline, ending with its link: ``"... ([source](#anchor))"``."""
    return [f"{h.text} ([{h.source}]({h.link}))" for h in headlines]


def render_headlines(headlines: Iterable[Headline], *, title: str = "Headlines", level: int = 2,
                     empty: str = "No headline: the data the rules need are missing.") -> str:
    """A Markdown section (heading and bullets) for documents built as text."""
    items = headline_items(headlines)
    body = "\n".join(f"- {it}" for it in items) if items else empty
    return f"{'#' * level} {title}\n\n{body}\n"


def select(candidates: Iterable[Headline | None], limit: int = MAX_HEADLINES) -> list[Headline]:
    """The first ``limit`` headlines that a rule produced (``None``: the rule had no data)."""
    return [h for h in candidates if h is not None][:limit]


# =========================================================================== study rules

#: heading texts of the study report the rules link to (the report builds these headings)
HEADINGS = {
    "ranking": "Ranking: implementable controllers, bounds apart",
    "learning": "(a) Robust term and learning switched off",
    "gamma": "(b) Learning rate sweep, derived and printed learning law",
    "robust": "(c) Robust term: sign against tanh",
}
ANCHORS = {k: "#" + slug(v) for k, v in HEADINGS.items()}


def learning_anchor(scenario: str) -> str:
    """The anchor of the study report's ``<scenario>: learning`` heading."""
    return "#" + slug(f"{scenario}: learning")


def controller_kind(row: Mapping) -> str:
    """``"controller"`` or ``"bound"``: the row's ``kind``, else the registry's (unknown: controller)."""
    kind = row.get("kind")
    if kind:
        return str(kind)
    from toolbox.model.controllers import CONTROLLERS  # noqa: PLC0415

    c = CONTROLLERS.get(row.get("controller", ""))
    return c.kind if c is not None else "controller"


def _tables(row: Mapping) -> list[str]:
    return [t[0] for t in row.get("tables", [])]


def _iae(row: Mapping | None, key: str = "iae_position") -> float | None:
    if row is None or row.get("status") != "ok":
        return None
    v = (row.get("metrics") or {}).get(key)
    return float(v) if isinstance(v, (int, float)) and not isinstance(v, bool) and math.isfinite(v) else None


def _val(row: Mapping | None, key: str = "iae_position") -> float:
    """:func:`_iae` of a row known to have the value (NaN otherwise)."""
    v = _iae(row, key)
    return math.nan if v is None else v


def _scenarios(rows: Sequence[Mapping]) -> list[str]:
    return list(dict.fromkeys(r["scenario"] for r in rows))


def _index(rows: Sequence[Mapping]) -> dict[tuple[str, str, str], Mapping]:
    return {(r["scenario"], r["controller"], r["variant"]): r for r in rows}


def _names(items: Sequence[str]) -> str:
    items = [f"`{s}`" for s in items]
    return items[0] if len(items) == 1 else ", ".join(items[:-1]) + " and " + items[-1]


def row_bounds(row: Mapping) -> tuple[float, float]:
    """(RMS torque bound [N m], wheel-speed bound [rad/s]) of a study row
    (:mod:`toolbox.analysis.plausible`): the run's effective ``torque_limit`` and
    ``motor_speed_limit`` (the row's ``limits``; for an older row without them, the simulator
    option or the scenario override) when set, else the defaults."""
    limits = row.get("limits") or {}
    settings = row.get("settings") or {}
    over = settings.get("overrides") or {}
    tl, ms = limits.get("torque_limit"), limits.get("motor_speed_limit")
    tl = settings.get("torque_limit") if tl is None else tl
    tl = over.get("torque_limit") if tl is None else tl
    ms = over.get("contact.motor_speed_limit") if ms is None else ms
    return (plausible.bound(tl, plausible.PLAUSIBLE_TORQUE), plausible.bound(ms, plausible.PLAUSIBLE_WHEEL_SPEED))


def implausible(row: Mapping | None) -> dict[str, tuple[float, float]]:
    """``{"torque" | "wheel speed": (value, bound)}`` of a completed row beyond its bounds (empty:
    plausible, or not completed)."""
    if row is None or row.get("status") != "ok":
        return {}
    return plausible.implausible_reasons(row.get("metrics") or {}, *row_bounds(row))


def implausible_text(reasons: Mapping[str, tuple[float, float]]) -> str:
    """``"RMS torque 1,200 N m > 100"`` (and/or the wheel speed) of :func:`implausible`'s reasons."""
    parts = []
    if "torque" in reasons:
        v, b = reasons["torque"]
        parts.append(f"RMS torque {number(v)} N m > {number(b)}")
    if "wheel speed" in reasons:
        v, b = reasons["wheel speed"]
        parts.append(f"peak wheel speed {number(v)} rad/s > {number(b)}")
    return ", ".join(parts)


def ranking(rows: Sequence[Mapping], scenario: str) -> tuple[list[Mapping], list[Mapping]]:
    """(implementable controllers' main runs that completed, sorted by IAE; bounds' main runs that
    completed, sorted by IAE) on ``scenario``.  Implausible runs (:func:`implausible`) are not ranked."""
    main = [r for r in rows if r["scenario"] == scenario and "main" in _tables(r) and _iae(r) is not None
            and not implausible(r)]
    ctrl = sorted((r for r in main if controller_kind(r) != "bound"), key=_val)
    bounds = sorted((r for r in main if controller_kind(r) == "bound"), key=_val)
    return ctrl, bounds


def _contribution(rows, variant: str, what: str, rule: str, link: str, source: str) -> Headline | None:
    idx = _index(rows)
    vals, rel = {}, {}
    for sc in _scenarios(rows):
        base, off = _iae(idx.get((sc, "nn", "baseline"))), _iae(idx.get((sc, "nn", variant)))
        if base is None or off is None:
            continue
        vals[sc] = off - base
        rel[sc] = (off - base) / base
    if not vals:
        return None
    parts = [f"`{sc}` {number(v)} m s ({percent(rel[sc], sign=True)})" for sc, v in vals.items()]
    small = [sc for sc in vals if abs(rel[sc]) < NEGLIGIBLE]
    text = f"{what}: " + ", ".join(parts)
    if small:
        text += f"; below {percent(NEGLIGIBLE, 2)} of the IAE (it hardly matters) on {_names(small)}"
    return Headline(text + ".", vals, link, source, rule, {"relative": rel})


def winner(rows: Sequence[Mapping]) -> Headline | None:
    """The answer: per scenario the implementable controller with the lowest IAE, IAE(``nn``) over
    its IAE, and its RMS wheel torque over that of ``nn`` (the cost of the win)."""
    idx = _index(rows)
    vals, parts, torque = {}, [], {}
    for sc in _scenarios(rows):
        ctrl, _ = ranking(rows, sc)
        nn_row = idx.get((sc, "nn", "baseline"))
        nn = None if implausible(nn_row) else _iae(nn_row)
        if not ctrl or nn is None:
            continue
        best = ctrl[0]
        if best["controller"] == "nn":
            nxt = ctrl[1] if len(ctrl) > 1 else None
            vals[sc] = 1.0
            parts.append(f"`{sc}` `nn` itself" + (f" (next `{nxt['controller']}`, {number(_val(nxt) / nn, 3)} times "
                                                    "its IAE)" if nxt is not None and nn > 0 else ""))
            continue
        b_iae = _val(best)
        if b_iae <= 0:
            continue
        vals[sc] = nn / b_iae
        part = (f"`{sc}` `{best['controller']}`, {number(vals[sc], 3)} times lower than `nn` ({number(b_iae)} "
                f"against {number(nn)} m s)")
        tb, tn = _iae(best, "rms_wheel_torque"), _iae(idx.get((sc, "nn", "baseline")), "rms_wheel_torque")
        if tb is not None and tn:
            torque[sc] = tb / tn
            part += f" at {number(torque[sc], 3)} times its RMS wheel torque ({number(tb)} against {number(tn)} N m)"
        parts.append(part)
    if not vals:
        return None
    return Headline("Lowest IAE among the implementable controllers (bounds excluded): " + "; ".join(parts) + ".",
                    vals, ANCHORS["ranking"], "ranking", "winner", {"torque_ratio": torque})


def implausible_runs(rows: Sequence[Mapping]) -> Headline | None:
    """The completed runs beyond a plausibility bound (:func:`implausible`): named with the numbers
    and bounds, per scenario (``value``: their count per scenario).  They are not ranked."""
    vals: dict[str, int] = {}
    parts = []
    for sc in _scenarios(rows):
        bad = [(r, implausible(r)) for r in rows if r["scenario"] == sc]
        bad = [(r, why) for r, why in bad if why]
        if not bad:
            continue
        vals[sc] = len(bad)
        parts += [f"`{r.get('id', r['controller'])}` on {sc} ({implausible_text(why)})" for r, why in bad]
    if not vals:
        return None
    return Headline("Implausible runs (not diverged, but beyond what a wheel motor delivers; not ranked): "
                    + "; ".join(parts) + ".", vals, ANCHORS["ranking"], "ranking", "implausible")


def learning_contribution(rows: Sequence[Mapping]) -> Headline | None:
    """IAE(Gamma = 0) - IAE(baseline Gamma) of ``nn`` per scenario (positive: learning helps)."""
    return _contribution(rows, "Gamma=0", "The learning's contribution to the IAE of `nn`, "
                         "IAE(Gamma = 0) - IAE(Gamma of the scenario)", "learning", ANCHORS["learning"],
                         "ablation (a)")


def robust_contribution(rows: Sequence[Mapping]) -> Headline | None:
    """IAE(no robust term) - IAE(baseline) of ``nn`` per scenario (positive: the term helps)."""
    return _contribution(rows, "no-robust", "The robust term's contribution to the IAE of `nn`, "
                         "IAE(without it) - IAE(with sgn)", "robust", ANCHORS["learning"], "ablation (a)")


def nn_rank(rows: Sequence[Mapping]) -> Headline | None:
    """Rank of ``nn`` by IAE among the implementable controllers that completed, per scenario."""
    vals, parts, n_of = {}, [], {}
    for sc in _scenarios(rows):
        ctrl, _ = ranking(rows, sc)
        names = [r["controller"] for r in ctrl]
        if "nn" not in names:
            continue
        k = names.index("nn") + 1
        vals[sc], n_of[sc] = k, len(names)
        part = f"`{sc}` {k} of {len(names)}"
        if k > 1:
            part += f" (best: `{names[0]}`, {number(_val(ctrl[0]))} against {number(_val(ctrl[k - 1]))} m s)"
        parts.append(part)
    if not vals:
        return None
    beaten = sorted({r["controller"] for sc in vals for r in ranking(rows, sc)[0][: vals[sc] - 1]})
    text = ("Rank of `nn` (the paper's controller) by IAE among the implementable controllers, bounds "
            "excluded: " + "; ".join(parts))
    if beaten:
        text += f"; beaten by {_names(beaten)}"
    return Headline(text + ".", vals, ANCHORS["ranking"], "ranking", "rank", {"of": n_of})


def nn_against_bounds(rows: Sequence[Mapping]) -> Headline | None:
    """IAE of ``nn`` over the lowest IAE of a bound, per scenario."""
    vals, parts = {}, []
    for sc in _scenarios(rows):
        _, bounds = ranking(rows, sc)
        nn = _iae(_index(rows).get((sc, "nn", "baseline")))
        if not bounds or nn is None or _val(bounds[0]) == 0:
            continue
        vals[sc] = nn / _val(bounds[0])
        parts.append(f"`{sc}` {number(vals[sc], 3)} times (`{bounds[0]['controller']}` {number(_val(bounds[0]))} m s)")
    if not vals:
        return None
    return Headline("The IAE of `nn` over that of the best bound (a bound uses what no real controller has): "
                    + ", ".join(parts) + ".", vals, ANCHORS["ranking"], "ranking", "bounds")


def chattering_ratio(rows: Sequence[Mapping]) -> Headline | None:
    """Torque variation of ``nn`` with sgn over the largest torque variation of its tanh variants."""
    idx = _index(rows)
    vals, parts = {}, []
    for sc in _scenarios(rows):
        sign = _iae(idx.get((sc, "nn", "baseline")), "torque_variation_rate")
        tanh = [_val(r, "torque_variation_rate") for r in rows
                if r["scenario"] == sc and r["controller"] == "nn" and "robust" in _tables(r)
                and r["variant"].startswith("tanh") and _iae(r, "torque_variation_rate") is not None]
        if sign is None or not tanh or max(tanh) <= 0:
            continue
        vals[sc] = sign / max(tanh)
        parts.append(f"`{sc}` {number(vals[sc], 3)} times ({number(sign)} against at most {number(max(tanh))} N m/s)")
    if not vals:
        return None
    return Headline("Chattering: the torque variation of `nn` with the sgn robust term over that with tanh(e/eps): "
                    + ", ".join(parts) + ".", vals, ANCHORS["robust"], "ablation (c)", "chattering")


def weight_convergence(rows: Sequence[Mapping]) -> Headline | None:
    """Largest relative error of ``nn``'s identifiable weight combinations at the end, per scenario."""
    idx = _index(rows)
    vals, parts = {}, []
    for sc in _scenarios(rows):
        r = idx.get((sc, "nn", "baseline"))
        ln = (r or {}).get("learning") if r is not None and r.get("status") == "ok" else None
        rel = [float(x) for x in (ln or {}).get("relative_error") or [] if x is not None]
        if not rel:
            continue
        vals[sc] = max(rel)
        parts.append(f"[`{sc}`]({learning_anchor(sc)}) {percent(vals[sc])}")
    if not vals:
        return None
    conv = [sc for sc, v in vals.items() if v <= CONVERGED]
    if len(conv) == len(vals):
        verdict = "converge to"
    elif not conv:
        verdict = "do not converge to"
    else:
        verdict = f"converge (on {_names(conv)} only) to"
    first = next(iter(vals))
    return Headline(f"The weights of `nn` {verdict} the base parameters (within {percent(CONVERGED, 2)}): largest "
                    "relative error at the end " + ", ".join(parts) + ".", vals, learning_anchor(first),
                    "learning tables", "weights")


def printed_law(rows: Sequence[Mapping]) -> Headline | None:
    """IAE of ``nn-printed`` relative to ``nn`` per scenario, and where the printed law diverges."""
    idx = _index(rows)
    vals, parts, lose = {}, [], []
    for sc in _scenarios(rows):
        a, b = _iae(idx.get((sc, "nn", "baseline"))), _iae(idx.get((sc, "nn-printed", "baseline")))
        if a is None or b is None or a == 0:
            continue
        vals[sc] = (b - a) / a
        parts.append(f"`{sc}` {percent(vals[sc], sign=True)}")
        if b > a:
            lose.append(sc)
    diverged = [r for r in rows if r["controller"] == "nn-printed" and r.get("status") == "diverged"]
    if not vals and not diverged:
        return None
    text = "The printed learning law (38) (`nn-printed`) against the derived one (`nn`)"
    if vals:
        text += ", IAE change: " + ", ".join(parts)
        text += f" (it loses on {_names(lose)})" if lose else " (it never loses)"
    if diverged:
        text += (f"; {len(diverged)} of its runs diverge ("
                 + ", ".join(f"`{r['id']}`" for r in diverged) + ") while `nn` with the same Gamma does not"
                 if all(_iae(idx.get((r["scenario"], "nn", r["variant"]))) is not None for r in diverged)
                 else f"; {len(diverged)} of its runs diverge (" + ", ".join(f"`{r['id']}`" for r in diverged) + ")")
    return Headline(text + ".", vals, ANCHORS["gamma"], "ablation (b)", "printed", {"diverged": len(diverged)})


#: the study's rules, in the order of the headline section
STUDY_RULES: tuple[Callable[[Sequence[Mapping]], Headline | None], ...] = (
    winner, implausible_runs, nn_rank, nn_against_bounds, learning_contribution, robust_contribution, chattering_ratio,
    weight_convergence, printed_law,
)


def study_headlines(rows: Sequence[Mapping]) -> list[Headline]:
    """The study report's headlines from ``metrics.json``'s runs (at most :data:`MAX_HEADLINES`)."""
    return select(rule(rows) for rule in STUDY_RULES)


# =========================================================================== verification rules

VERIFY_HEADINGS = {"checks": "Region checks", "trajectories": "Along the paper's trajectories"}
VERIFY_ANCHORS = {k: "#" + slug(v) for k, v in VERIFY_HEADINGS.items()}
#: the trajectory section's heading when the runs are not the paper's three on the paper's robot
VERIFY_OTHER_TRAJECTORIES = "Along the trajectories"
_PAPER_SCENARIOS = ("line", "circle", "ellipse")


def _paper_runs(data: Mapping) -> bool:
    settings = data.get("settings") or {}
    return not data.get("leftover") and set(settings.get("scenarios") or _PAPER_SCENARIOS) == set(_PAPER_SCENARIOS)


def verify_trajectory_heading(data: Mapping) -> str:
    """``verify.md``'s trajectory heading: the paper's trajectories, or (a user model, other
    scenarios) just the trajectories."""
    return VERIFY_HEADINGS["trajectories"] if _paper_runs(data) else VERIFY_OTHER_TRAJECTORIES
VERDICT_OK = "decrease-verified-on-region"


def _check_name(c: Mapping) -> str:
    return f"`{c['controller']}`: {c['condition']['label']}"


def verify_headlines(data: Mapping) -> list[Headline]:
    """The verification report's headlines from ``verify.json`` (``checks``, ``trajectories``)."""
    checks = list(data.get("checks") or [])
    out: list[Headline | None] = []
    if checks:
        ok = [c for c in checks if c.get("verdict") == VERDICT_OK]
        bad = [c for c in checks if c.get("verdict") != VERDICT_OK]
        outside = [c for c in bad if (c.get("region") or {}).get("outside_assumptions")]
        text = (f"{len(ok)} of {len(checks)} region checks verified a decrease of L"
                + (f" ({'; '.join(_check_name(c) for c in ok)})" if ok else "")
                + f"; {len(bad)} found a counterexample"
                + (f", {len(outside)} of them outside the proof's assumptions (requested explicitly)" if outside else "")
                + ".")
        out.append(Headline(text, len(ok), VERIFY_ANCHORS["checks"], "region checks", "verified",
                            {"violated": len(bad), "outside": len(outside)}))
        margins = [c for c in ok if c.get("max_L_dot") is not None]
        if margins:
            worst = max(margins, key=lambda c: c["max_L_dot"])
            out.append(Headline(f"Worst margin of a verified check: the largest L_dot found is "
                                f"{number(worst['max_L_dot'])} ({_check_name(worst)}, {worst['samples']} samples "
                                "and the local search), at or below 0.", worst["max_L_dot"],
                                VERIFY_ANCHORS["checks"], "region checks", "margin"))
        viol = [c for c in bad if c.get("max_L_dot") is not None]
        if viol:
            worst = max(viol, key=lambda c: c["max_L_dot"])
            out.append(Headline(f"Largest violation: L_dot = {number(worst['max_L_dot'])} ({_check_name(worst)}; "
                                f"{worst['violations']} of {worst['samples']} samples violate).", worst["max_L_dot"],
                                VERIFY_ANCHORS["checks"], "region checks", "violation"))
    trs = [t for t in data.get("trajectories") or [] if t.get("fraction_L_dot_positive") is not None]
    if trs:
        worst = max(trs, key=lambda t: t["fraction_L_dot_positive"])
        runs = f"the paper's {len(trs)}" if _paper_runs(data) else f"{len(trs)}"
        out.append(Headline(f"Along {runs} trajectory runs, L_dot exceeds the tolerance on at most "
                            f"{percent(worst['fraction_L_dot_positive'])} of the samples (`{worst['scenario']}` / "
                            f"`{worst['controller']}`).", worst["fraction_L_dot_positive"],
                            "#" + slug(verify_trajectory_heading(data)), "trajectory table", "trajectories"))
    lo = data.get("leftover") or {}
    if lo and not lo.get("zero"):
        params = ", ".join(f"`{p}`" for p in lo.get("parameters") or []) or "none of its parameters"
        out.insert(0, Headline(f"For model `{lo.get('model_name')}`, L_dot of the derived law keeps a left-over term "
                            f"in {params}: `{lo.get('factored')}` (not covered by the proof).", len(lo.get("parameters") or []),
                            "#" + slug(f"Left-over of L_dot for model {lo.get('model_name')}"), "left-over",
                            "leftover"))
    return select(out)
