"""The study report (toolbox.report.study): tables traceable to metrics.json, generated findings,
failed runs shown as failed, atomic writing, a self-contained HTML file."""
from __future__ import annotations

import copy
import csv
import json
import re

import pytest

from tests.test_study import fake
from toolbox.report.study import (
    DASH,
    build_document,
    findings,
    render_markdown,
    scenario_choices,
    write_report,
)
from toolbox.studies.study import run_study, study_plan

ERRATA = [
    {"model": "paper", "equation": "(38)", "quantity": "Wdot", "verdict": "differs", "printed": "-Gamma Y^T e_c",
     "derived": "Gamma Y^T e_c", "difference": "2 Gamma Y^T e_c", "explanation": "sign of the learning law"},
    {"model": "com", "equation": "(38)", "quantity": "Wdot", "verdict": "differs", "printed": "", "derived": "",
     "difference": "", "explanation": "same"},
    {"model": "paper", "equation": "(15)", "quantity": "Mbar", "verdict": "matches", "printed": "", "derived": "",
     "difference": "0", "explanation": "as printed | with a pipe"},
    {"model": "com", "equation": "(15)", "quantity": "Mbar", "verdict": "holds-only-if", "printed": "",
     "derived": "", "difference": "-2 d^2 m", "explanation": "only if d = 0"},
    {"model": "paper", "equation": "(7)", "quantity": "reduced dynamics", "verdict": "differs", "printed": "",
     "derived": "", "difference": "x", "explanation": "something not simulated"},
    {"model": "paper", "equation": "(36)", "quantity": "L_dot bound", "verdict": "differs", "printed": "",
     "derived": "", "difference": "x", "explanation": "bound fails"},
]


def small_study(**fake_kw):
    plan = study_plan(["line", "ellipse"], ["nn", "nn-printed", "kinematic"], quick=True)
    return run_study(plan, simulate=fake(**fake_kw), progress=False, quick=True)


LINEARIZATION = {"format": "nhbot-linearization/1", "scenarios": [
    {"scenario": "line", "loops": {"kinematic": {"samples": [
        {"max_real": -0.5, "min_zeta": 0.577, "wn_range": [0.866, 1.0], "stable": True}]}}},
    {"scenario": "ellipse", "loops": {"closed/none": {"samples": [
        {"max_real": -0.4, "min_zeta": 0.5, "wn_range": [0.8, 3.0], "stable": True},
        {"max_real": -0.2, "min_zeta": 0.3, "wn_range": [0.7, 3.5], "stable": True}]}}},
]}


@pytest.fixture(scope="module")
def report(tmp_path_factory):
    """A report with one failed and one diverged run (written once for the module), next to
    the other commands' outputs (verify.md, errata.md, linearization.json)."""
    tmp = tmp_path_factory.mktemp("study")
    errata = tmp / "errata.json"
    errata.write_text(json.dumps(ERRATA))
    for rel, text in (("lyapunov/verify.md", "# verify"), ("derivation/errata.md", "# errata"),
                      ("control/linearization.json", json.dumps(LINEARIZATION))):
        (tmp / rel).parent.mkdir(parents=True, exist_ok=True)
        (tmp / rel).write_text(text)
    study = small_study(fail_on=[("ellipse", "kinematic")], diverge_on=[("line", "nn-printed")])
    out = tmp / "paper-study"
    data = write_report(study, out, command="python -m toolbox study --quick", errata=errata, progress=False,
                        figure_cache=tmp / "cache", workers=1, linearization=tmp / "control/linearization.json",
                        links={"lyapunov": tmp / "lyapunov/verify.md", "errata": tmp / "derivation/errata.md",
                               "linearize": tmp / "control/linearization.md"})  # the last one does not exist
    return out, data, study


# --------------------------------------------------------------------------- parsing helpers

_TABLE_META = re.compile(r"^<!-- table (\{.*\}) -->$")


def _cells(line: str) -> list[str]:
    inner = line.strip()[1:-1]
    parts = re.split(r"(?<!\\)\|", inner)
    return [p.strip().replace("\\|", "|") for p in parts]


def parse_tables(md: str) -> list[tuple[dict, list[str], list[list[str]]]]:
    lines = md.splitlines()
    out = []
    for i, line in enumerate(lines):
        m = _TABLE_META.match(line.strip())
        if not m:
            continue
        meta = json.loads(m.group(1))
        header = _cells(lines[i + 1])
        assert set(lines[i + 2].replace("|", "")) <= {"-"}, lines[i + 2]
        rows = []
        for row_line in lines[i + 3:]:
            if not row_line.startswith("|"):
                break
            rows.append(_cells(row_line))
        out.append((meta, header, rows))
    return out


def _get(row, path):
    node = row
    for part in path.split("."):
        if isinstance(node, dict):
            node = node.get(part)
        elif isinstance(node, list):
            node = node[int(part)]
        else:
            return None
    return node


def _lin_rows():
    out = []
    for sc in LINEARIZATION["scenarios"]:
        for name, loop in sc["loops"].items():
            smp = loop["samples"]
            out.append({"id": f"{sc['scenario']}/{name}", "samples": len(smp),
                        "max_real": max(x["max_real"] for x in smp), "min_zeta": min(x["min_zeta"] for x in smp),
                        "wn_min": min(x["wn_range"][0] for x in smp), "wn_max": max(x["wn_range"][1] for x in smp),
                        "stable": all(x["stable"] for x in smp)})
    return out


def _check_cell(cell: str, value, row, path):
    cell = cell.replace("**", "")
    if path == "status":
        assert (cell == "ok") == (row["status"] == "ok") and cell.startswith(row["status"]), (cell, row["status"])
        return
    if path.startswith("metrics.") and row["status"] != "ok":
        assert cell == row["status"], (row["id"], path, cell)
        return
    if value is None:
        assert cell == DASH, (row["id"], path, cell)
    elif isinstance(value, bool):
        assert cell == ("yes" if value else "no"), (row["id"], path, cell)
    elif isinstance(value, (int, float)):
        got = float(cell)
        assert got == pytest.approx(value, rel=1e-3, abs=1e-12), (row["id"], path, cell, value)
    else:
        assert cell == str(value), (row["id"], path, cell, value)


# --------------------------------------------------------------------------- tests


@pytest.mark.slow  # writes a whole report (figures)
def test_every_table_value_is_traceable_to_metrics_json(report):
    out, _, _ = report
    md = (out / "report.md").read_text()
    metrics = json.loads((out / "metrics.json").read_text())
    runs = {r["id"]: r for r in metrics["runs"]}
    tables = parse_tables(md)
    assert len(tables) >= 10
    checked = 0
    for meta, header, rows in tables:
        cols = meta["columns"]
        assert len(cols) == len(header)
        for cells in rows:
            assert len(cells) == len(header), cells
            if meta["source"] == "runs":
                row = runs[cells[0].strip("`")]
            elif meta["source"] == "linearization":
                row = next(r for r in _lin_rows() if r["id"] == cells[0].strip("`"))
                for cell, path in zip(cells[1:], cols[1:]):
                    _check_cell(cell, row[path], {"id": row["id"], "status": "ok"}, path)
                    checked += 1
                continue
            else:
                assert meta["source"] == "errata"
                entries = {e["model"]: e for e in ERRATA if (e["equation"], e["quantity"]) == (cells[0], cells[1])}
                assert entries, cells
                for cell, path in zip(cells[2:], cols[2:]):
                    if path.startswith("verdict@"):
                        e = entries.get(path.split("@", 1)[1])
                        assert cell == (e["verdict"] if e else DASH), (cells, path)
                        checked += 1
                continue
            for cell, path in zip(cells[1:], cols[1:]):
                if not path:
                    continue
                _check_cell(cell, _get(row, path), row, path)
                checked += 1
    assert checked > 100
    # every run of the study appears in some table; the main tables list every controller
    in_tables = {cells[0].strip("`") for meta, _, rows in tables if meta["source"] == "runs" for cells in rows}
    assert set(runs) <= in_tables | {r for r in runs if "main" not in [t[0] for t in runs[r]["tables"]]}


@pytest.mark.slow  # writes a whole report (figures)
def test_best_value_per_column_is_marked(report):
    out, _, _ = report
    md = (out / "report.md").read_text()
    meta, header, rows = next(t for t in parse_tables(md)
                              if t[2] and t[2][0][0] == "`line/nn/baseline`" and "status" in t[1])
    col = header.index("IAE [m s]")
    vals = [(float(r[col].strip("*")), r[col].startswith("**")) for r in rows if r[col] not in ("diverged", "failed")]
    best = min(v for v, _ in vals)
    assert [b for v, b in vals] == [v == best for v, _ in vals]


@pytest.mark.slow  # writes a whole report (figures)
def test_failed_and_diverged_runs_are_shown_not_dropped(report):
    out, data, _ = report
    md = (out / "report.md").read_text()
    assert re.search(r"\| `ellipse/kinematic/baseline` \| kinematic \| failed \(RuntimeError: synthetic failure", md)
    assert re.search(r"\| `line/nn-printed/baseline` \| nn-printed \| diverged at t = ", md)
    runs = {r["id"]: r for r in json.loads((out / "metrics.json").read_text())["runs"]}
    assert runs["ellipse/kinematic/baseline"]["status"] == "failed"
    assert runs["line/nn-printed/baseline"]["status"] == "diverged"
    assert "figures/ellipse-kinematic.png" not in md  # no figure for a run without a result
    assert "figures/line-nn-printed.png" in md  # a diverged run is drawn up to the blow-up
    text = " ".join(findings(data.rows, data.scenarios))
    assert "`kinematic` failed" in text and "`nn-printed` diverged at t =" in text


@pytest.mark.slow  # writes a whole report (figures)
def test_metrics_files(report):
    out, _, study = report
    metrics = json.loads((out / "metrics.json").read_text())
    assert {"runs", "versions", "source_hash"} <= set(metrics)
    assert {"python", "numpy", "casadi", "matplotlib"} <= set(metrics["versions"])
    assert re.fullmatch(r"[0-9a-f]{64}", metrics["source_hash"])
    assert len(metrics["runs"]) == len(study.records)
    for r in metrics["runs"]:
        assert {"scenario", "controller", "variant", "settings", "metrics"} <= set(r)
    with (out / "metrics.csv").open() as fh:
        rows = list(csv.DictReader(fh))
    assert [r["id"] for r in rows] == [r["id"] for r in metrics["runs"]]
    for c, j in zip(rows, metrics["runs"]):
        v = j["metrics"]["iae_position"]
        assert (c["metrics.iae_position"] == "") if v is None else float(c["metrics.iae_position"]) == v
    for f in (out / "figures").glob("*.png"):
        assert (out / "figures" / (f.stem + ".svg")).is_file()


@pytest.mark.slow  # writes a whole report (figures)
def test_report_contents(report):
    out, _, _ = report
    md = (out / "report.md").read_text()
    for needle in ("## Stability checks", "[../lyapunov/verify.md](../lyapunov/verify.md)",
                   "[../derivation/errata.md](../derivation/errata.md)", "Poles and damping", "## Findings", "## Scenario line", "## Scenario ellipse", "line: learning", "Lyapunov function L(t)",
                   "(a) Robust term", "(b) Learning rate", "(c) Robust term", "(e) Model readings", "## Errata",
                   "## Reproducibility", "python -m toolbox study --quick", "```toml", "[gains] `kd = [1.0, 1.0]`",
                   "figures/line-error-overlay.png", "figures/ellipse-learning.png", "figures/ablation-robust.png"):
        assert needle in md, needle
    # errata: one line per differing entry, with the study's numbers where it measures them
    assert re.search(r"- \(38\) Wdot \(paper: differs, com: differs\): the printed learning law \(38\) "
                     r"\(sign of Wdot\)\. Measured: IAE `nn` -> `nn-printed`: line: `line/nn-printed/baseline` "
                     r"diverged at t = [0-9.]+ s; ellipse [0-9.e+-]+ -> [0-9.e+-]+ m s", md)
    assert "- (7) reduced dynamics (paper: differs): no plant or controller of the study uses the printed form" in md
    assert re.search(r"- \(15\) Mbar \(paper: matches, com: holds-only-if\): the `com` reading .*"
                     r"IAE `nn` \(d=0.1\) -> `nn` \(plant=com,d=0.1\): line [0-9.e+-]+ -> ", md)
    assert re.search(r"- \(36\) L_dot bound \(paper: differs\): a step of the stability argument.*"
                     r"ellipse `nn` [0-9.]+ %", md)
    # every relative figure path exists
    for path in re.findall(r"\]\((figures/[^)]+)\)", md):
        assert (out / path).is_file(), path


@pytest.mark.slow  # writes a whole report (figures)
def test_html_is_self_contained(report):
    out, _, _ = report
    page = (out / "report.html").read_text()
    md = (out / "report.md").read_text()
    assert page.count("<img ") == md.count("![")
    for attr, value in re.findall(r"""\b(src|href|srcset|action|poster|data)\s*=\s*["']([^"']*)["']""", page):
        if attr == "src":
            assert value.startswith("data:image/"), value[:60]
        elif attr == "href":
            assert value.startswith("#"), value
    assert "url(" not in page and "@import" not in page and "<link" not in page and "<script" not in page
    assert not re.search(r"https?://", page)
    ids = set(re.findall(r'id="([^"]+)"', page))
    for target in re.findall(r'href="#([^"]+)"', page):
        assert target in ids, target


@pytest.mark.slow  # writes a whole report (figures)
def test_findings_follow_the_numbers(report):
    _, data, _ = report
    rows = copy.deepcopy(data.rows)
    scen = data.scenarios

    def set_iae(controller, scenario, value):
        r = next(r for r in rows if r["id"] == f"{scenario}/{controller}/baseline")
        r["status"] = "ok"
        r["metrics"]["iae_position"] = value

    set_iae("nn", "line", 1.0)
    set_iae("kinematic", "line", 2.0)
    set_iae("nn-printed", "line", 4.0)
    a = findings(rows, scen)
    line_a = next(s for s in a if s.startswith("On `line`, `"))
    assert line_a.startswith("On `line`, `nn` has the lowest IAE") and "50.0 % below the next best, `kinematic`" in line_a
    set_iae("kinematic", "line", 0.5)
    b = findings(rows, scen)
    line_b = next(s for s in b if s.startswith("On `line`, `"))
    assert line_b.startswith("On `line`, `kinematic` has the lowest IAE") and "derived laws) ranks 2 of 3" in line_b
    assert a != b
    law = next(s for s in b if "derived learning law" in s and "`line`" in s)
    assert "lower than the printed" in law and "4 times" in law


@pytest.mark.slow  # writes a whole report (figures)
def test_findings_on_learning_convergence(report):
    _, data, _ = report
    rows = copy.deepcopy(data.rows)
    nn = next(r for r in rows if r["id"] == "ellipse/nn/baseline")
    nn["learning"] = dict(nn["learning"], estimate=[7.4, 3.7], true=[7.5, 3.75], relative_error=[0.0133, 0.0133],
                          settled=True)
    text = " ".join(findings(rows, data.scenarios))
    assert "the weights of `nn` converge to the true base parameters within 1.3 %" in text
    nn["learning"]["relative_error"] = [0.5, 0.01]
    text = " ".join(findings(rows, data.scenarios))
    assert "do not converge to the true base parameters (largest error 50 %)" in text


@pytest.mark.slow  # writes a whole report (figures)
def test_a_crash_half_way_leaves_the_previous_report(tmp_path):
    study = run_study(study_plan(["circle"], ["kinematic"], quick=True), simulate=fake(), progress=False, quick=True)
    parent = tmp_path / "reports"
    out = parent / "paper-study"
    kw = dict(progress=False, workers=1, figure_cache=tmp_path / "cache")
    write_report(study, out, command="first", **kw)
    before = {p.relative_to(out): p.read_bytes() for p in out.rglob("*") if p.is_file()}
    for stage in ("figures", "report"):
        with pytest.raises(RuntimeError, match="injected failure"):
            write_report(study, out, command="second", _fail_after=stage, **kw)
        after = {p.relative_to(out): p.read_bytes() for p in out.rglob("*") if p.is_file()}
        assert after == before
    assert [p.name for p in parent.iterdir()] == ["paper-study"]  # no temporary directory left
    write_report(study, out, command="third", **kw)
    assert "third" in (out / "report.md").read_text()


@pytest.mark.slow  # writes a whole report (figures)
def test_unchanged_figures_come_from_the_cache(tmp_path):
    study = run_study(study_plan(["circle"], ["kinematic"], quick=True), simulate=fake(), progress=False, quick=True)
    cache = tmp_path / "cache"
    a = write_report(study, tmp_path / "a", progress=False, workers=1, figure_cache=cache)
    b = write_report(study, tmp_path / "b", progress=False, workers=1, figure_cache=cache)
    assert a.figure_stats["drawn"] > 0 and a.figure_stats["cached"] == 0
    assert b.figure_stats == {"drawn": 0, "cached": a.figure_stats["drawn"]}
    for f in (tmp_path / "a" / "figures").iterdir():
        assert f.read_bytes() == (tmp_path / "b" / "figures" / f.name).read_bytes()
    other = run_study(study_plan(["circle"], ["kinematic"], quick=True), simulate=fake(coarse=0.04),
                      progress=False, quick=True)
    c = write_report(other, tmp_path / "c", progress=False, workers=1, figure_cache=cache)
    assert c.figure_stats["cached"] == 0  # other numbers, other figures


def test_scenario_choices_from_comments():
    text = """T = 20.0  # choice: the paper does not state the horizon
dt = 1e-3
[gains]
kd = [1.0, 1.0]   # choice: no value for k_d
# choice: the start is not on the path;
# we start at the bottom point.
[friction]
# no friction (choice: the paper mentions none)
"""
    got = scenario_choices(text)
    assert got == ["`T = 20.0`: the paper does not state the horizon", "[gains] `kd = [1.0, 1.0]`: no value for k_d",
                   "the start is not on the path; we start at the bottom point.",
                   "no friction (choice: the paper mentions none)"]


@pytest.mark.slow  # writes a whole report (figures)
def test_markdown_escapes_pipes_in_cells(report):
    _, data, _ = report
    md = render_markdown(build_document(data))
    assert "as printed \\| with a pipe" in md


@pytest.mark.slow  # writes a whole report (figures)
def test_animation_gif_has_every_controller_and_the_requested_frames(tmp_path):
    from PIL import Image

    from toolbox.report.animate import animate_scenario, has_pillow, render_animations

    assert has_pillow()
    study = run_study(study_plan(["circle"], ["nn", "kinematic"], quick=True), simulate=fake(), progress=False)
    items = [(r.spec.controller, r.result) for _, r in study.table("main", "circle")] + [("failed-one", None)]
    path, note = animate_scenario(items, tmp_path / "circle.gif", frames=6)
    assert note is None and path.suffix == ".gif"
    with Image.open(path) as im:
        assert im.n_frames == 6 and im.size[0] > 3 * im.size[1] / 2  # three panels side by side
    anims, notes = render_animations(study, tmp_path / "animations", frames=4)
    assert anims == {"circle": "animations/circle.gif"} and notes == []


# --------------------------------------------------------------------------- figure conventions (issue 13)

_UNIT = re.compile(r"\[[^\]]+\]|\([^)]+\)")


def _data_values(ax, which: str) -> list[float]:
    """The data values drawn on axis ``which`` ("x" or "y") of ``ax``: lines and bars in data
    coordinates (event lines, spans and 'failed' marks in axes coordinates are not data)."""
    import numpy as np

    vals: list[float] = []
    for ln in ax.get_lines():
        if ln.get_transform() != ax.transData:
            continue
        d = np.asarray(ln.get_xdata() if which == "x" else ln.get_ydata(), dtype=float)
        vals += [float(v) for v in d[np.isfinite(d)]]
    for p in ax.patches:
        if not hasattr(p, "get_height") or p.get_data_transform() != ax.transData:
            continue
        if which == "y":
            vals += [p.get_y(), p.get_y() + p.get_height()]
        else:
            vals += [p.get_x(), p.get_x() + p.get_width()]
    return vals


def _span(vals) -> float:
    mags = [abs(v) for v in vals if v != 0]
    return max(mags) / min(mags) if len(mags) >= 2 else 1.0


def check_figure_axes(fig, where: str) -> int:
    """Every visible axes: both axes labelled, a numeric axis with its unit in brackets or
    parentheses (a categorical one names its categories), log scale only when the data
    span more than a decade, linear when they span less."""
    from matplotlib.ticker import FixedLocator

    def is_categorical(axis) -> bool:  # ticks placed at fixed positions with names as labels
        texts = [t.get_text() for t in axis.get_ticklabels()]
        return isinstance(axis.get_major_locator(), FixedLocator) and any(
            tx and not re.fullmatch(r"[-+−]?[\d.]+(e[-+]?\d+)?", tx) for tx in texts)

    n = 0
    for ax in fig.axes:
        if not ax.get_visible():
            continue
        for which, axis, label, scale in (("x", ax.xaxis, ax.get_xlabel(), ax.get_xscale()),
                                          ("y", ax.yaxis, ax.get_ylabel(), ax.get_yscale())):
            assert label.strip(), f"{where}: {ax.get_title()!r} has no {which} label"
            categorical = is_categorical(axis)
            if not categorical:
                assert _UNIT.search(label), f"{where}: {which} label {label!r} names no unit"
            vals = _data_values(ax, which)
            if scale in ("log", "symlog"):
                assert _span(vals) > 10, f"{where}: {ax.get_title()!r} {which} log axis for a span of {_span(vals)}"
            elif vals and not categorical and min(vals) > 0:
                assert scale == "linear"
            n += 1
    return n


@pytest.mark.slow  # draws every figure of a (synthetic) study
def test_every_study_figure_labels_its_axes_with_units_and_uses_log_only_over_decades():
    from toolbox.report import figures as F

    plan = study_plan(["line", "ellipse"], ["nn", "nn-printed", "computed-torque", "ideal-kinematic"], quick=True)
    study = run_study(plan, simulate=fake(diverge_on=[("line", "nn-printed")]), progress=False, quick=True)
    jobs = F.study_figure_jobs(study)
    assert {j.key for j in jobs} >= {"line/overlay", "line/learning", "line/lyapunov", "ablation/gamma",
                                     "ablation/robust", "ablation/model", "line/nn"}
    checked = 0
    for job in jobs:
        fig = job.fn(*job.args, **job.kwargs)
        checked += check_figure_axes(fig, job.key)
        if job.fn is F.paper_figure:  # the paper's Figs 3-5 layout: A B / C D
            axs = [ax for ax in fig.axes if ax.get_visible()]
            assert len(axs) == 4
            layout = {(ax.get_subplotspec().rowspan.start, ax.get_subplotspec().colspan.start): ax.get_title()[:2]
                      for ax in axs}
            assert layout == {(0, 0): "A:", (0, 1): "B:", (1, 0): "C:", (1, 1): "D:"}
        if job.key == "line/overlay":  # the bound is its own, labelled line
            labels = [ln.get_label() for ln in fig.axes[0].get_lines() if not ln.get_label().startswith("_")]
            assert "ideal-kinematic (bound)" in labels and labels[-1] == "ideal-kinematic (bound)"
    assert checked >= 2 * len(jobs)
    # a metric within a decade gets a linear axis (the IAE of the Gamma sweep: log bars before)
    fig = F.metric_bars({"line": [("nn", {"a": 2.77, "b": 2.86})]}, ylabel="IAE [m s]")
    assert fig.axes[0].get_yscale() == "linear"
    fig = F.metric_bars({"line": [("nn", {"a": 0.01, "b": 3.0})]}, ylabel="IAE [m s]")
    assert fig.axes[0].get_yscale() == "log"


def test_verify_figures_label_axes_and_show_the_verified_case():
    import numpy as np

    from toolbox.analysis.verify import VERDICT_OK
    from toolbox.report.verify import layer_figure, lyapunov_run_figure, region_checks_figure
    from tests.test_headlines import COMMITTED_VERIFY

    checks = json.loads(COMMITTED_VERIFY.read_text())["checks"]
    fig = region_checks_figure(checks)
    check_figure_axes(fig, "region_checks")
    ax = fig.axes[0]
    rows = {}
    for ln in ax.get_lines():
        if ln.get_transform() == ax.transData and ln.get_marker() not in ("None", "", None):
            rows.setdefault(int(round(ln.get_ydata()[0])), []).append(float(ln.get_xdata()[0]))
    verified = [k for k, c in enumerate(checks) if c["verdict"] == VERDICT_OK]
    assert verified == [0]
    for k in range(len(checks)):  # every check, the verified one too, has its markers
        assert len(rows.get(k, [])) == 2, (k, rows)
    # the verified row's sample maximum is drawn visibly apart from 0 (it is -1.2e-4), and the row says so
    lo, hi = ax.get_xlim()
    assert lo < min(rows[0]) < 0 < hi
    assert "decrease verified" in ax.get_yticklabels()[0].get_text()
    # L along a run: L within a decade gets a linear axis; every axis labelled
    t = np.linspace(0, 1, 101)
    L = 75 - 20 * t
    arrays = {"nn": {"t": t, "L": L, "L_dot": -20 + 0 * t, "fd_t": t[:-1], "fd": -20 + 1e-9 * np.sin(t[:-1] * 50),
                     "smooth": np.ones(100, bool), "jumps": [], "events": [(0.5, "step")]}}
    fig = lyapunov_run_figure("line", arrays)
    check_figure_axes(fig, "L_line")
    assert fig.axes[0].get_yscale() == "linear"
    c = {"condition": {"label": "tanh layer"}, "analysis": {"layer_half_width": [0.05, 0.05]}}
    Z = np.zeros((4, 5))
    Z[:, 3:] = [[0.01, 0.02], [-0.01, 0.0], [0.02, -0.02], [0.0, 0.01]]
    check_figure_axes(layer_figure(c, {"Z": Z, "violating": np.ones(4, bool)}), "region_layer")


@pytest.mark.slow  # builds an animation figure
def test_animation_axes_are_labelled(tmp_path):
    from toolbox.report import animate as A

    study = run_study(study_plan(["circle"], ["nn"], quick=True), simulate=fake(), progress=False)
    seen = []
    orig = A.Figure

    class Spy(orig):  # the Figure the animation builds, kept to inspect its axes
        def __init__(self, *a, **k):
            super().__init__(*a, **k)
            seen.append(self)

    import unittest.mock as mock

    with mock.patch.object(A, "Figure", Spy):
        A.animate_scenario([(r.spec.controller, r.result) for _, r in study.table("main", "circle")],
                           tmp_path / "c.gif", frames=2)
    ax = seen[0].axes[0]
    assert _UNIT.search(ax.get_xlabel()) and _UNIT.search(ax.get_ylabel())


# --------------------------------------------------------------------------- reruns leave the tree clean (issue 13)


def _tree_bytes(folder, names=None) -> dict[str, bytes]:
    """{relative path: bytes} of the files under ``folder`` (only ``names`` and folders' files when given)."""
    from pathlib import Path

    folder = Path(folder)
    out = {}
    for p in sorted(folder.rglob("*")):
        rel = p.relative_to(folder).as_posix()
        if p.is_file() and (names is None or rel.split("/", 1)[0] in names):
            out[rel] = p.read_bytes()
    return out


def _inputs_beside(root):
    """The other commands' committed outputs the study reads, copied next to its --out (as in make study)."""
    import shutil
    from pathlib import Path

    repo = Path(__file__).resolve().parent.parent / "reports"
    for rel in ("derivation/errata.json", "derivation/errata.md", "control/linearization.json",
                "control/linearization.md", "control/gains.md", "lyapunov/verify.md", "lyapunov/verify.json"):
        (root / rel).parent.mkdir(parents=True, exist_ok=True)
        shutil.copy(repo / rel, root / rel)


@pytest.mark.slow  # two quick studies with every figure drawn (about 30 s)
def test_quick_study_twice_gives_byte_identical_deterministic_files(tmp_path, run_cli_subprocess):
    """`make study` on an unchanged checkout leaves `git status` clean: everything the study
    report commits is byte-identical between two runs (same command line; each draws every
    figure, into its own empty figure cache); only provenance.json (untracked) differs."""
    from toolbox.report.study import DETERMINISTIC_FILES, REPORT_FILES, source_hash

    before = source_hash()
    outs = []
    for k in range(2):
        root = tmp_path / f"run{k}"
        _inputs_beside(root)
        res = run_cli_subprocess(["study", "--quick", "--out", "paper-study", "--quiet"], cwd=root,
                                 env={"NHBOT_FIGURE_CACHE": str(tmp_path / f"figure-cache-{k}")}, timeout=600)
        assert res.code == 0, res.stderr
        outs.append(root / "paper-study")
    a, b = (_tree_bytes(o, (*DETERMINISTIC_FILES, "figures")) for o in outs)
    if source_hash() != before:  # someone edited the sources between the runs (a shared working tree):
        # the recorded hash differs as it must; compare everything else
        def unhash(tree, out):
            h = json.loads((out / "metrics.json").read_text())["source_hash"].encode()
            return {k: v.replace(h, b"<source hash>").replace(h[:16], b"<source hash>") for k, v in tree.items()}

        a, b = unhash(a, outs[0]), unhash(b, outs[1])
    assert set(DETERMINISTIC_FILES) <= set(a) and any(k.startswith("figures/") for k in a)
    assert a.keys() == b.keys()
    differ = [k for k in a if a[k] != b[k]]
    assert not differ, differ
    # the volatile facts are in provenance.json, and only there
    assert "provenance.json" in REPORT_FILES and "provenance.json" not in DETERMINISTIC_FILES
    prov = [json.loads((o / "provenance.json").read_text()) for o in outs]
    assert prov[0]["figures"]["drawn"] > 0 and prov[1]["figures"]["cached"] == 0
    assert prov[0]["created"] and prov[0]["timings_s"]["simulation"] > 0
    assert set(prov[0]["wall_time_s"]) == {r["id"] for r in json.loads((outs[0] / "metrics.json").read_text())["runs"]}
    metrics = json.loads((outs[0] / "metrics.json").read_text())
    assert not {"timings", "git_commit"} & set(metrics) and "platform" not in metrics["versions"]
    assert not any("wall_time" in r for r in metrics["runs"])
    md = (outs[0] / "report.md").read_text()
    assert prov[0]["git_commit"] is None or prov[0]["git_commit"][:12] not in md
    assert "wall time" not in md.lower() or "provenance.json" in md
    # .gitignore keeps it out of the tree
    from pathlib import Path

    ignore = (Path(__file__).resolve().parent.parent / ".gitignore").read_text()
    assert "reports/**/provenance.json" in ignore.splitlines()


@pytest.mark.slow  # two small verifications and two linearisations with the gain study
def test_verify_and_linearize_twice_give_byte_identical_files(tmp_path, run_cli_subprocess):
    """The other writers of `make study` are deterministic too: verify (timings, commit and
    platform go to provenance.json) and linearize --gains-study."""
    trees = []
    for k in range(2):
        root = tmp_path / f"run{k}"
        root.mkdir()
        res = run_cli_subprocess(["verify", "--samples", "3000", "--starts", "1", "--out", "lyapunov", "--quiet"],
                                 cwd=root, timeout=600)
        assert res.code == 0, res.stderr
        res = run_cli_subprocess(["linearize", "--out", "control", "--gains-study"], cwd=root, timeout=600)
        assert res.code == 0, res.stderr
        trees.append({**{f"lyapunov/{n}": v for n, v in _tree_bytes(root / "lyapunov").items()
                         if n != "provenance.json"},
                      **{f"control/{n}": v for n, v in _tree_bytes(root / "control").items()}})
    a, b = trees
    assert {"lyapunov/verify.json", "lyapunov/verify.md", "lyapunov/region_checks.png",
            "control/linearization.json", "control/gains.json"} <= set(a)
    assert a.keys() == b.keys()
    assert not [k for k in a if a[k] != b[k]]
    data = json.loads(a["lyapunov/verify.json"])
    assert "environment" not in data and "timings_s" not in data
    assert not any("timings_s" in c or "wall_time_s" in c["search"] for c in data["checks"])
    prov = json.loads((tmp_path / "run0" / "lyapunov" / "provenance.json").read_text())
    assert prov["timings_s"] and "platform" in prov["environment"]
