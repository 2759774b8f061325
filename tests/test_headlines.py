"""Headlines of the study and verification reports (toolbox.report.headlines).

Every number of a headline is recomputed here from the report's JSON (metrics.json /
verify.json: parsed and computed in the test, not with the package's rules) and parsed out
of the rendered Markdown sentence; the two must agree to the printed precision.  Bounds
(the issue names them: ``ideal-kinematic``, ``computed-torque-oracle``) are never ranked.
"""
from __future__ import annotations

import json
import re
from pathlib import Path

import pytest

from toolbox.report.headlines import MAX_HEADLINES, Headline, headline_items, render_headlines, slug
from toolbox.report.study import ReportData, build_document, render_html, render_markdown

ROOT = Path(__file__).resolve().parent.parent
COMMITTED = ROOT / "reports" / "paper-study"
COMMITTED_VERIFY = ROOT / "reports" / "lyapunov" / "verify.json"
BOUNDS = {"ideal-kinematic", "computed-torque-oracle", "nmpc-oracle"}
NUM = r"[-+]?\d+(?:\.\d+)?(?:e[-+]?\d+)?"
REL = 2e-3  # 4 significant digits (3 for percentages and ratios): relative agreement of printed numbers


# --------------------------------------------------------------------------- independent computations


def _runs(metrics: dict) -> dict[tuple[str, str, str], dict]:
    return {(r["scenario"], r["controller"], r["variant"]): r for r in metrics["runs"]}


def _iae(run, key="iae_position"):
    if run is None or run["status"] != "ok":
        return None
    v = run["metrics"].get(key)
    return None if v is None else float(v)


def _scenarios(metrics):
    return list(dict.fromkeys(r["scenario"] for r in metrics["runs"]))


def expected_learning(metrics, variant):
    runs = _runs(metrics)
    out = {}
    for sc in _scenarios(metrics):
        b, v = _iae(runs.get((sc, "nn", "baseline"))), _iae(runs.get((sc, "nn", variant)))
        if b is not None and v is not None:
            out[sc] = (v - b, 100 * (v - b) / b)
    return out


def expected_rank(metrics):
    out = {}
    for sc in _scenarios(metrics):
        main = [r for r in metrics["runs"] if r["scenario"] == sc and ["main", r["controller"]] in r["tables"]
                and _iae(r) is not None]
        for r in main:  # the JSON's kind, when recorded, says the same as the issue
            if "kind" in r:
                assert (r["kind"] == "bound") == (r["controller"] in BOUNDS), r["id"]
        ctrl = sorted((r for r in main if r["controller"] not in BOUNDS), key=_iae)
        names = [r["controller"] for r in ctrl]
        if "nn" in names:
            out[sc] = (names.index("nn") + 1, len(names))
    return out


def expected_winner(metrics):
    """Per scenario: (winner, IAE(nn) / IAE(winner), RMS torque(winner) / RMS torque(nn)) among the
    implementable controllers' main runs (the issue's bounds excluded)."""
    runs = _runs(metrics)
    out = {}
    for sc in _scenarios(metrics):
        main = [r for r in metrics["runs"] if r["scenario"] == sc and ["main", r["controller"]] in r["tables"]
                and _iae(r) is not None and r["controller"] not in BOUNDS]
        nn = runs.get((sc, "nn", "baseline"))
        if not main or _iae(nn) is None:
            continue
        best = min(main, key=_iae)
        tq_b, tq_n = _iae(best, "rms_wheel_torque"), _iae(nn, "rms_wheel_torque")
        out[sc] = (best["controller"], _iae(nn) / _iae(best), None if tq_b is None or not tq_n else tq_b / tq_n)
    return out


def expected_bounds(metrics):
    runs = _runs(metrics)
    out = {}
    for sc in _scenarios(metrics):
        b = [(_iae(runs.get((sc, c, "baseline"))), c) for c in BOUNDS if _iae(runs.get((sc, c, "baseline"))) is not None]
        nn = _iae(runs.get((sc, "nn", "baseline")))
        if b and nn is not None:
            best, name = min(b)
            out[sc] = (nn / best, name, best)
    return out


def expected_chattering(metrics):
    runs = _runs(metrics)
    out = {}
    for sc in _scenarios(metrics):
        sign = _iae(runs.get((sc, "nn", "baseline")), "torque_variation_rate")
        tanh = [_iae(r, "torque_variation_rate") for (s, c, v), r in runs.items()
                if s == sc and c == "nn" and v.startswith("tanh")]
        tanh = [t for t in tanh if t is not None]
        if sign is not None and tanh:
            out[sc] = (sign / max(tanh), sign, max(tanh))
    return out


def expected_weights(metrics):
    runs = _runs(metrics)
    out = {}
    for sc in _scenarios(metrics):
        r = runs.get((sc, "nn", "baseline"))
        if r is None or r["status"] != "ok" or not r.get("learning"):
            continue
        ln = r["learning"]  # recomputed from the estimates and the true values, not read
        out[sc] = 100 * max(abs(e - t) / abs(t) for e, t in zip(ln["estimate"], ln["true"]))
    return out


def expected_printed(metrics):
    runs = _runs(metrics)
    out = {}
    for sc in _scenarios(metrics):
        a, b = _iae(runs.get((sc, "nn", "baseline"))), _iae(runs.get((sc, "nn-printed", "baseline")))
        if a is not None and b is not None:
            out[sc] = 100 * (b - a) / a
    diverged = sum(r["controller"] == "nn-printed" and r["status"] == "diverged" for r in metrics["runs"])
    return out, diverged


# --------------------------------------------------------------------------- parsing the report


def headline_section(md: str) -> list[str]:
    """The bullets of the report's first H2 section, which must be the headlines."""
    m = re.search(r"^## (.+)$", md, re.M)
    assert m and m.group(1) == "Headlines", "the first section of the report is not the headlines"
    body = md[m.end():].split("\n## ", 1)[0].split("\n\n", 2)
    items = [ln[2:] for ln in md[m.end():].split("\n## ", 1)[0].splitlines() if ln.startswith("- ")]
    assert body and items
    return items


def _one(items, start):
    found = [it for it in items if it.startswith(start)]
    assert len(found) <= 1, found
    return found[0] if found else None


def _approx(text_value: str, value: float, rel=REL):
    assert float(text_value) == pytest.approx(value, rel=rel, abs=1e-12), (text_value, value)


def check_study_headlines(md: str, metrics: dict, *, expect_all: bool) -> int:
    """Compare every number of the headline section of ``md`` with ``metrics``; returns how
    many numbers were compared.  ``expect_all``: every rule must have produced its headline."""
    items = headline_section(md)
    assert 1 <= len(items) <= MAX_HEADLINES
    n = 0
    anchors = {slug(h) for h in re.findall(r"^#+ (.+)$", md, re.M)}
    for it in items:  # every headline ends with its link, to a heading of this document
        m = re.search(r"\(\[[^\]]+\]\(#([\w-]+)\)\)$", it)
        assert m, it
        assert m.group(1) in anchors, (m.group(1), it)
        for a in re.findall(r"\]\(#([\w-]+)\)", it):
            assert a in anchors, (a, it)
    exp = expected_winner(metrics)
    it = _one(items, "Lowest IAE among the implementable controllers")
    if it is not None:
        assert it == items[0], "the answer is not the first headline"
        got = re.findall(rf"`(\w+)` `([\w-]+)`, ({NUM}) times lower than `nn` \(({NUM}) against ({NUM}) m s\)"
                         rf"(?: at ({NUM}) times its RMS wheel torque)?", it)
        itself = set(re.findall(r"`(\w+)` `nn` itself", it))
        assert {g[0] for g in got} | itself == set(exp), (got, exp)
        for sc in itself:
            assert exp[sc][0] == "nn"
        for sc, name, ratio, _, _, tq in got:
            assert name == exp[sc][0]
            _approx(ratio, exp[sc][1], rel=5e-3)
            if exp[sc][2] is not None:
                _approx(tq, exp[sc][2], rel=5e-3)
            n += 2
    else:
        assert not (expect_all and exp), "missing headline: the answer"
    for start, variant in (("The learning's contribution", "Gamma=0"), ("The robust term's contribution", "no-robust")):
        exp = expected_learning(metrics, variant)
        it = _one(items, start)
        if it is None:
            assert not (expect_all and exp), f"missing headline: {start}"
            continue
        got = {sc: (a, p) for sc, a, p in re.findall(rf"`(\w+)` ({NUM}) m s \(({NUM}) %\)", it)}
        assert set(got) == set(exp), (got, exp)
        for sc, (a, p) in got.items():
            _approx(a, exp[sc][0])
            _approx(p, exp[sc][1], rel=5e-3)
            n += 2
        small = {sc for sc, (_, p) in exp.items() if abs(p) < 1}
        assert ("hardly matters" in it) == bool(small), it
    exp = expected_rank(metrics)
    it = _one(items, "Rank of `nn`")
    if it is not None:
        got = {sc: (int(k), int(of)) for sc, k, of in re.findall(r"`(\w+)` (\d+) of (\d+)", it)}
        assert got == exp, (got, exp)
        assert not any(f"best: `{b}`" in it for b in BOUNDS), it
        n += len(got)
    else:
        assert not (expect_all and exp)
    exp = expected_bounds(metrics)
    it = _one(items, "The IAE of `nn` over that of the best bound")
    if it is not None:
        got = re.findall(rf"`(\w+)` ({NUM}) times \(`([\w-]+)` ({NUM}) m s\)", it)
        assert {g[0] for g in got} == set(exp)
        for sc, ratio, name, best in got:
            _approx(ratio, exp[sc][0], rel=5e-3)
            assert name == exp[sc][1]
            _approx(best, exp[sc][2])
            n += 2
    else:
        assert not (expect_all and exp)
    exp = expected_chattering(metrics)
    it = _one(items, "Chattering")
    if it is not None:
        got = re.findall(rf"`(\w+)` ({NUM}) times \(({NUM}) against at most ({NUM}) N m/s\)", it)
        assert {g[0] for g in got} == set(exp)
        for sc, ratio, sign, tanh in got:
            _approx(ratio, exp[sc][0], rel=5e-3)
            _approx(sign, exp[sc][1])
            _approx(tanh, exp[sc][2])
            n += 3
    else:
        assert not (expect_all and exp)
    exp = expected_weights(metrics)
    it = _one(items, "The weights of `nn`")
    if it is not None:
        got = dict(re.findall(rf"\[`(\w+)`\]\(#[\w-]+\) ({NUM}) %", it))
        assert set(got) == set(exp)
        for sc, v in got.items():
            _approx(v, exp[sc], rel=5e-3)
            n += 1
        assert ("do not converge" in it) == all(v > 5 for v in exp.values()), it
    else:
        assert not (expect_all and exp)
    exp, diverged = expected_printed(metrics)
    it = _one(items, "The printed learning law (38)")
    if it is not None:
        change = it.split("IAE change: ", 1)[1].split(" (it ", 1)[0] if "IAE change: " in it else ""
        got = dict(re.findall(rf"`(\w+)` ({NUM}) %", change))
        assert set(got) == set(exp)
        for sc, v in got.items():
            _approx(v, exp[sc], rel=5e-3)
            n += 1
        m = re.search(r"(\d+) of its runs diverge", it)
        assert (int(m.group(1)) if m else 0) == diverged
        lose = [sc for sc, v in exp.items() if v > 0]
        assert (f"loses on `{lose[0]}`" in it) if lose else ("never loses" in it or not exp)
    else:
        assert not (expect_all and (exp or diverged))
    return n


def _committed_metrics() -> dict:
    return json.loads((COMMITTED / "metrics.json").read_text())


def _document(metrics: dict) -> list:
    return build_document(ReportData(rows=metrics["runs"], scenarios=metrics["scenarios"],
                                     versions=metrics.get("versions", {}), source_hash=metrics.get("source_hash", "")))


# --------------------------------------------------------------------------- tests


def test_headlines_of_the_committed_study_numbers_agree_with_metrics_json():
    """The headline section rendered from the committed metrics.json (all seven rules apply
    to the full study) states the numbers recomputed here from the JSON."""
    metrics = _committed_metrics()
    md = render_markdown(_document(metrics))
    assert check_study_headlines(md, metrics, expect_all=True) >= 30
    items = headline_section(md)
    assert len(items) == 8
    # the results a reader came for (issue 13), stated as the numbers are today
    rank = expected_rank(metrics)
    main = {r["controller"] for r in metrics["runs"] if r["variant"] == "baseline"
            and any(t[0] == "main" for t in r["tables"])}
    assert main >= BOUNDS
    assert all(of == len(main) - len(BOUNDS) for _, of in rank.values())  # every entry minus the bounds
    text = " ".join(items)
    assert "hardly matters) on `line` and `circle`" in text
    assert "do not converge" in text and "beaten by `computed-torque`" in text


def test_committed_report_md_headlines_agree_with_its_metrics_json():
    """reports/paper-study/report.md itself (once regenerated with headlines by the lead)."""
    md = (COMMITTED / "report.md").read_text()
    if "\n## Headlines\n" not in md:
        pytest.skip("reports/paper-study/report.md predates the headline section: regenerate it (make study)")
    assert check_study_headlines(md, _committed_metrics(), expect_all=True) >= 30


def test_bounds_have_their_own_rows_and_are_never_ranked():
    metrics = _committed_metrics()
    md = render_markdown(_document(metrics))
    section = md.split("### Ranking: implementable controllers, bounds apart", 1)[1].split("\n### ", 1)[0]
    rows = [ln.split(" | ") for ln in section.splitlines() if ln.startswith("| `")]
    assert rows
    for cells in rows:
        controller = cells[0].strip("|` ").split("/")[1]
        if controller in BOUNDS:
            assert cells[1] == "bound" and cells[2] == "–", cells
        else:
            assert cells[1] == "controller" and cells[2].isdigit(), cells
    # in each scenario's metrics table the bounds come last, labelled, never in bold
    for sc in _scenarios(metrics):
        table = md.split(f"### {sc}: metrics", 1)[1].split("\n### ", 1)[0].split("\n![", 1)[0]
        lines = [ln for ln in table.splitlines() if ln.startswith("| `")]
        kinds = ["(bound)" in ln for ln in lines]
        assert kinds == sorted(kinds) and sum(kinds) == len(BOUNDS), lines
        assert not any("**" in ln for ln in lines if "(bound)" in ln)
    # the findings never call a bound the best
    assert not re.search(r"`(ideal-kinematic|computed-torque-oracle)` has the lowest IAE", md)


def _github_anchor(heading: str) -> str:
    """GitHub's Markdown heading anchor (lower case, punctuation dropped, each space a '-')."""
    return re.sub(r"[^\w\- ]", "", heading.lower()).replace(" ", "-")


def test_headline_link_targets_are_github_anchors_too():
    """The Markdown links work on GitHub as well: the linked headings' anchors are the same
    under GitHub's rule (which does not collapse runs of '-')."""
    metrics = _committed_metrics()
    md = render_markdown(_document(metrics))
    headings = {slug(h): h for h in re.findall(r"^#+ (.+)$", md, re.M)}
    targets = {a for it in headline_section(md) for a in re.findall(r"\]\(#([\w-]+)\)", it)}
    assert targets
    for a in targets:
        assert _github_anchor(headings[a]) == a, headings[a]
    for h in ("Region checks", "Along the paper's trajectories"):  # verify.md's link targets
        assert _github_anchor(h) == slug(h)


def test_headline_links_are_ids_of_the_html_page():
    metrics = _committed_metrics()
    blocks = _document(metrics)
    page = render_html(blocks, title="t", image_loader=lambda rel: b"")
    ids = set(re.findall(r' id="([^"]+)"', page))
    items = headline_section(render_markdown(blocks))
    for it in items:
        for a in re.findall(r"\]\(#([\w-]+)\)", it):
            assert a in ids, a
            assert f'href="#{a}"' in page


def test_render_headlines_api_for_other_reports():
    hs = [Headline("`nn` ranks 2 of 6.", 2, "#ranking", source="ranking"),
          Headline("L falls.", 1.0, "#l")]
    assert headline_items(hs) == ["`nn` ranks 2 of 6. ([ranking](#ranking))", "L falls. ([table](#l))"]
    md = render_headlines(hs, title="Headlines", level=2)
    assert md.startswith("## Headlines\n\n- `nn` ranks 2 of 6.") and md.endswith("\n")
    assert "No headline" in render_headlines([])
    assert slug("(a) Robust term and learning switched off") == "a-robust-term-and-learning-switched-off"


# --------------------------------------------------------------------------- verification


def expected_verify(data: dict) -> dict:
    checks = data["checks"]
    ok = [c for c in checks if c["verdict"] == "decrease-verified-on-region"]
    bad = [c for c in checks if c["verdict"] != "decrease-verified-on-region"]
    out = {"verified": len(ok), "total": len(checks), "violated": len(bad),
           "outside": sum(bool(c["region"]["outside_assumptions"]) for c in bad)}
    if ok:
        out["margin"] = max(c["max_L_dot"] for c in ok)
    if bad:
        out["violation"] = max(c["max_L_dot"] for c in bad)
    trs = [t for t in data.get("trajectories") or [] if t.get("fraction_L_dot_positive") is not None]
    if trs:
        out["trajectories"] = 100 * max(t["fraction_L_dot_positive"] for t in trs)
    return out


def check_verify_headlines(md: str, data: dict) -> None:
    items = headline_section(md)
    assert 1 <= len(items) <= MAX_HEADLINES
    anchors = {slug(h) for h in re.findall(r"^#+ (.+)$", md, re.M)}
    for it in items:
        for a in re.findall(r"\]\(#([\w-]+)\)", it):
            assert a in anchors, (a, it)
    exp = expected_verify(data)
    text = "\n".join(items)
    m = re.search(r"(\d+) of (\d+) region checks verified a decrease", text)
    assert (int(m.group(1)), int(m.group(2))) == (exp["verified"], exp["total"])
    m = re.search(r"; (\d+) found a counterexample", text)
    assert int(m.group(1)) == exp["violated"]
    m = re.search(r"(\d+) of them outside the proof's assumptions", text)
    assert (int(m.group(1)) if m else 0) == exp["outside"]
    if "margin" in exp:
        m = re.search(rf"largest L_dot found is ({NUM})", text)
        _approx(m.group(1), exp["margin"])
    if "violation" in exp:
        m = re.search(rf"Largest violation: L_dot = ({NUM})", text)
        _approx(m.group(1), exp["violation"])
    if "trajectories" in exp:
        m = re.search(rf"on at most ({NUM}) % of the samples", text)
        _approx(m.group(1), exp["trajectories"], rel=5e-3)


def test_verify_headlines_of_the_committed_verify_json():
    from toolbox.report.headlines import verify_headlines

    data = json.loads(COMMITTED_VERIFY.read_text())
    md = "# t\n\n" + render_headlines(verify_headlines(data)) + "\n## Region checks\n\n## Along the paper's trajectories\n"
    check_verify_headlines(md, data)
    exp = expected_verify(data)
    assert exp["verified"] == 1 and exp["total"] == 6  # the one verified Lyapunov case of the issue


@pytest.mark.slow  # a small verification run (CasADi functions, IPOPT)
def test_verify_md_headlines_agree_with_verify_json(tmp_path):
    from toolbox.__main__ import main

    out = tmp_path / "lyapunov"
    assert main(["verify", "--samples", "3000", "--starts", "1", "--no-trajectories", "--out", str(out),
                 "--quiet"]) == 0
    md = (out / "verify.md").read_text()
    data = json.loads((out / "verify.json").read_text())
    check_verify_headlines(md, data)
    assert md.index("## Headlines") < md.index("## Region")


@pytest.mark.slow  # writes a whole report (figures) from the synthetic simulator
def test_written_report_md_headlines_agree_with_its_metrics_json(tmp_path):
    from tests.test_study import fake
    from toolbox.report.study import write_report
    from toolbox.studies.study import run_study, study_plan

    plan = study_plan(["line", "ellipse"], ["nn", "nn-printed", "computed-torque", "ideal-kinematic"], quick=True)
    study = run_study(plan, simulate=fake(), progress=False, quick=True)
    out = tmp_path / "paper-study"
    write_report(study, out, progress=False, figure_cache=tmp_path / "cache", workers=1)
    md = (out / "report.md").read_text()
    metrics = json.loads((out / "metrics.json").read_text())
    assert check_study_headlines(md, metrics, expect_all=True) >= 10
    assert {r["kind"] for r in metrics["runs"] if r["controller"] == "ideal-kinematic"} == {"bound"}


# --------------------------------------------------------------------------- issue 19: the answer first


def _synthetic_rows(values):
    """Main runs of one scenario: ``values`` = {controller: (IAE, RMS torque)}; ``nmpc-oracle`` is a bound."""
    return [{"id": f"line/{c}/baseline", "scenario": "line", "controller": c, "variant": "baseline",
             "kind": "bound" if c in BOUNDS else "controller", "tables": [["main", c]], "status": "ok",
             "message": "ok", "settings": {},
             "metrics": {"iae_position": iae, "rms_wheel_torque": tq, "final_position_error": 0.01,
                         "max_position_error_after_event": None, "torque_variation_rate": 1.0, "diverged": False,
                         "diverged_at": None, "weights_final": []}} for c, (iae, tq) in values.items()]


def test_the_answer_is_the_first_headline_with_its_torque_cost():
    # nmpc 2.5x lower IAE than nn at 3x its torque; the bound nmpc-oracle is lower still but never the answer
    rows = _synthetic_rows({"nn": (2.5, 0.2), "nmpc": (1.0, 0.6), "kinematic": (4.0, 0.1),
                            "nmpc-oracle": (0.5, 0.6)})
    metrics = {"runs": rows}
    md = render_markdown(build_document(ReportData(rows=rows, scenarios={"line": {}},
                                                   figures={"line/overlay": "figures/line/overlay.png"})))
    items = headline_section(md)
    assert items[0].startswith("Lowest IAE among the implementable controllers")
    assert "`line` `nmpc`, 2.5 times lower than `nn` (1 against 2.5 m s) at 3 times its RMS wheel torque" in items[0]
    assert "nmpc-oracle" not in items[0]
    assert check_study_headlines(md, metrics, expect_all=False) >= 2
    # nn the best: said so, with the runner-up's ratio
    rows2 = _synthetic_rows({"nn": (1.0, 0.2), "nmpc": (1.5, 0.6)})
    items2 = headline_section(render_markdown(build_document(ReportData(rows=rows2, scenarios={"line": {}}))))
    assert items2[0].startswith("Lowest IAE") and "`line` `nn` itself (next `nmpc`, 1.5 times its IAE)" in items2[0]


def test_the_first_figure_follows_the_headline_bullets():
    rows = _synthetic_rows({"nn": (2.5, 0.2), "nmpc": (1.0, 0.6)})
    md = render_markdown(build_document(ReportData(rows=rows, scenarios={"line": {}},
                                                   figures={"line/overlay": "figures/line/overlay.png"})))
    after = md.split("## Headlines\n", 1)[1]
    lines = [ln for ln in after.splitlines() if ln.strip()]
    first = next(ln for ln in lines if not ln.startswith("- "))
    assert first.startswith("![") and "figures/line/overlay.png" in first
    assert md.count("figures/line/overlay.png") == 1  # moved, not repeated
    # on the first screen: only the title and the headlines before it
    assert len(md.split("![", 1)[0]) < 3000
