"""Compute cost per control step (issue 12): the harness, the law alone, the bench's and the study's
use of compute-cost.json.  Speed is measured, never asserted: the tests check that the harness
measures something real (its output parses, is positive and finite, its outputs equal CasADi's),
that the operation counts equal hand counts, that the law alone equals the simulator's own step,
and that the reports state the JSON's numbers."""
from __future__ import annotations

import json
import math
import os
import re
import statistics
from pathlib import Path
from types import SimpleNamespace

import casadi as ca
import numpy as np
import pytest

from toolbox.__main__ import main
from toolbox.codegen import harness as H
from toolbox.codegen.verified import Store
from toolbox.studies import compute_cost as CC

ROOT = Path(__file__).resolve().parents[1]
COMMITTED = ROOT / "reports" / "paper-study" / "metrics.json"
CFLAGS = ("-O2", "-fPIC", "-shared")


# --------------------------------------------------------------------------- counts and the harness


def _chain(k: int) -> ca.Function:
    """y = x0 * x1^k (k chained multiplications), then a few ops counted by hand below."""
    x = ca.SX.sym("x", 2)
    y = x[0]
    for _ in range(k):
        y = y * x[1]
    z = (y + x[0]) - x[1]  # ADD, SUB
    w = ca.sin(z) + ca.cos(x[0]) + ca.tanh(x[1]) * ca.exp(x[0])  # SIN, COS, TANH, EXP, 2 ADD, 1 MUL
    return ca.Function(f"chain{k}", [x], [w, y / x[0]], ["x"], ["w", "r"])  # DIV


def _by_hand(k: int) -> dict:
    return {"OP_INPUT": 2, "OP_MUL": k + 1, "OP_ADD": 3, "OP_SUB": 1, "OP_DIV": 1, "OP_SIN": 1, "OP_COS": 1,
            "OP_TANH": 1, "OP_EXP": 1, "OP_OUTPUT": 2}


@pytest.mark.parametrize("k", [10, 100])
def test_operation_counts_equal_the_hand_count(k):
    fn = _chain(k)
    counts = H.op_counts(fn)
    assert counts == _by_hand(k)
    assert fn.n_instructions() == sum(_by_hand(k).values()) == 14 + k
    assert H.flop_count(counts) == (k + 1) + 3 + 1 + 1  # mul, add, sub, div
    assert H.library_calls(counts) == {"sin": 1, "cos": 1, "tanh": 1, "exp": 1}
    assert H.other_ops(counts) == 0
    # 10k vs k: exactly 9k more instructions, all multiplications
    assert _chain(10 * k).n_instructions() - fn.n_instructions() == 9 * k


def test_other_ops_and_weights():
    x = ca.SX.sym("x", 2)
    fn = ca.Function("f", [x], [ca.fmax(x[0], x[1]) + ca.sqrt(x[0]) * ca.sign(x[1]) + x[0] ** 2 - 2 * x[1]])
    counts = H.op_counts(fn)
    flops_by_hand = sum(n for op, n in counts.items() if op in ("OP_ADD", "OP_SUB", "OP_MUL", "OP_SQRT", "OP_SQ",
                                                                   "OP_TWICE", "OP_NEG", "OP_DIV", "OP_INV"))
    assert H.flop_count(counts) == flops_by_hand >= 5
    assert H.other_ops(counts) == counts.get("OP_FMAX", 0) + counts.get("OP_SIGN", 0) == 2


def test_harness_output_parses_is_positive_and_equals_casadi(tmp_path):
    fn = _chain(50)
    exe, key = H.build_harness(fn, tmp_path, cflags=CFLAGS)
    assert os.access(exe, os.X_OK) and key in exe.name
    x = np.array([0.7, 1.01])
    run = H.run_harness(exe, [x], calls=2000, repeats=7)
    assert len(run.samples) == 7 and run.calls == 2000
    assert all(math.isfinite(s) and s > 0 for s in run.samples)
    assert math.isfinite(run.overhead_ns) and run.overhead_ns >= 0
    assert run.minimum <= run.median <= max(run.samples)
    w, r = (float(v) for v in fn(x))
    assert run.outputs[0][0] == pytest.approx(w, rel=1e-14, abs=1e-300)
    assert run.outputs[1][0] == pytest.approx(r, rel=1e-14)
    # cached: the same verified executable; a tampered one is rebuilt, never run
    again, _ = H.build_harness(fn, tmp_path, cflags=CFLAGS)
    assert again == exe
    data = bytearray(exe.read_bytes())
    data[len(data) // 2] ^= 0xFF
    exe.write_bytes(bytes(data))
    stem = exe.name[: -len(".exe")]
    assert Store(tmp_path).lookup(stem, ".exe") is None
    rebuilt, _ = H.build_harness(fn, tmp_path, cflags=CFLAGS)
    assert Store(tmp_path).lookup(stem, ".exe") == rebuilt
    assert H.run_harness(rebuilt, [x], calls=100, repeats=2).outputs[0][0] == run.outputs[0][0]


def test_harness_output_parser_refuses_garbage():
    good = "out 0 1.5\noverhead_ns 1.2\nrep 10\nrep 11\nsink 3\n"
    assert H.parse_output(good, calls=5, repeats=2).samples == (10.0, 11.0)
    for bad in (good.replace("rep 11\n", ""), good.replace("sink 3\n", ""), good + "what 1\n",
                good.replace("rep 10", "rep -1"), good.replace("rep 10", "rep nan")):
        with pytest.raises(H.HarnessError):
            H.parse_output(bad, calls=5, repeats=2)


# --------------------------------------------------------------------------- the law alone vs the simulator


@pytest.mark.parametrize("name", ["nn", "kinematic", "computed-torque-oracle", "fierro-lewis"])
def test_law_alone_equals_the_simulators_step(name):
    """With a zero-order hold of one step the simulator records tau[k] = the law at the start of step k
    (its own compiled step): the law alone, evaluated on the recorded state, gives the same torque."""
    from toolbox.model.scenario import load_scenario
    from toolbox.sim.simulate import simulate

    scn = load_scenario("line")
    res = simulate(scenario="line", controller=name, control_period=scn.dt, lyapunov=False)
    assert res.success
    inputs = CC.law_inputs(name, "line", t_state=1.0, result=res, control_period=scn.dt)
    fn = CC.law_function(name, "paper", n_weights=inputs.n_weights, n_settings=inputs.n_settings)
    u = np.asarray(fn(*inputs.arrays())[0]).ravel()
    k = inputs.k
    assert k == 1000
    np.testing.assert_allclose(u, res.tau[k], rtol=1e-12, atol=1e-12)
    # the inputs are the scenario's (independent of the simulator's packing)
    g = inputs.values["gains"]
    assert list(g[:7]) == [scn.gains.k1, scn.gains.k2, scn.gains.k3, *scn.gains.K4, *scn.gains.kd]
    p = scn.params
    assert list(inputs.values["params"][:5]) == [p.m, p.I, p.d, p.R, p.r]
    np.testing.assert_array_equal(inputs.values["ref"], scn.reference.sample(np.array([1.0]))[0])


def test_nn_law_alone_equals_the_generated_nn_function():
    """Independent route: the project's compiled ``<model>_nn`` function at the same inputs."""
    from toolbox.codegen import functions as F

    inputs = CC.law_inputs("nn", "line", t_state=1.0)
    fn = CC.law_function("nn", "paper", robust="sign", n_weights=inputs.n_weights)
    v = inputs.values
    u = np.asarray(fn(*inputs.arrays())[0]).ravel()
    Wdot = np.asarray(fn(*inputs.arrays())[1]).ravel()
    out = F.compiled("paper", "nn")(q=v["q"], nu=v["nu"], W=v["W"], ref=v["ref"], gains=v["gains"],
                                     switches=v["switches"], params=v["params"])
    np.testing.assert_allclose(u, np.asarray(out["tau"]).ravel(), rtol=1e-12, atol=1e-12)
    np.testing.assert_allclose(Wdot, np.asarray(out["Wdot"]).ravel(), rtol=1e-12, atol=1e-12)
    assert list(v["switches"][1:3]) == [1.0, 0.0]  # sign robust term, as fixed in the law


def test_measure_compute_cost_of_step_laws(tmp_path):
    res = CC.measure_compute_cost(["nn", "ideal-kinematic"], calls=500, repeats=4, cache_dir=tmp_path)
    assert [r.controller for r in res.rows] == ["nn", "ideal-kinematic"]
    for r in res.rows:
        assert len(r.samples_ns) == 4 and all(s > 0 and math.isfinite(s) for s in r.samples_ns)
        assert r.ns_min <= r.ns_p10 <= r.ns_median <= r.ns_p90 <= r.ns_max
        assert r.ns_median == pytest.approx(statistics.median(r.samples_ns))
        assert r.n_instructions == sum(r.op_counts.values())
        assert r.library_calls["sin"] >= 1 and r.library_calls["cos"] >= 1  # sin/cos of theta and e3
    nn = res.row("nn")
    assert nn.kind == "controller" and nn.robust == "sign" and nn.t_state == 1.0
    assert res.row("ideal-kinematic").kind == "bound"
    doc = res.to_dict()
    assert CC.document_problems(json.loads(json.dumps(doc))) == []
    m = doc["machine"]
    assert m["cpu"] and m["gcc"].startswith("gcc") and len(m["loadavg"]["before"]) == 3
    assert {"controller", "ns_median", "lib_sin"} <= set(res.records()[0])


def test_solver_cost_follows_the_result_contract():
    """NMPC's cost: the solve time per control step of a closed-loop run (a fake result honouring
    result.solver = {solve_time, iterations, success})."""
    rng = np.random.default_rng(3)
    st = rng.uniform(1e-4, 3e-3, 200)
    it = rng.integers(2, 15, 200)
    ok = np.ones(200, bool)
    ok[[5, 77]] = False
    seen = {}

    def fake(**kw):
        seen.update(kw)
        return SimpleNamespace(solver={"solve_time": st, "iterations": it, "success": ok},
                               settings={"control_period": 0.05})

    from toolbox.model.controllers import CONTROLLERS

    name = next((n for n, c in CONTROLLERS.items() if c.engine == "solver"), "nn")
    row = CC.measure_solver(name, "line", simulate=fake)
    assert seen["controller"] == name
    assert row.ns_median == pytest.approx(np.median(st) * 1e9, rel=1e-12)
    assert row.ns_p99 == pytest.approx(np.quantile(st, 0.99) * 1e9, rel=1e-12)
    assert row.ns_max == pytest.approx(st.max() * 1e9, rel=1e-12)
    assert row.iterations_median == np.median(it) and row.iterations_max == it.max()
    assert row.failures == 2 and row.control_steps == 200 and row.control_period == 0.05
    with pytest.raises(RuntimeError, match="solve_time"):
        CC.measure_solver(name, "line", simulate=lambda **kw: SimpleNamespace(settings={}))


# --------------------------------------------------------------------------- the study's --cost section


def _cost_doc() -> dict:
    rows = []
    for name, kind, engine, ns in (("nn", "controller", "step", 63.4), ("kinematic", "controller", "step", 23.3),
                                   ("ideal-kinematic", "bound", "step", 22.9),
                                   ("computed-torque-oracle", "bound", "step", 74.25),
                                   ("nmpc", "controller", "solver", 1.234e6)):
        rows.append({"controller": name, "kind": kind, "engine": engine, "family": name, "scenario": "line",
                     "ns_median": ns, "ns_p10": ns * 0.9, "ns_p90": ns * 1.2, "ns_min": ns * 0.8, "ns_max": ns * 2,
                     "repeats": 50, "n_instructions": None if engine == "solver" else int(ns * 2),
                     "flops": None if engine == "solver" else int(ns)})
    return {"format": CC.FORMAT, "measured": "2026-12-15T08:00:00Z",
            "machine": {"cpu": "Test CPU 9000", "cpu_count": 2, "gcc": "gcc (Test) 12.2.0", "casadi": "3.8.2",
                        "loadavg": {"before": [0.5, 0.5, 0.5], "after": [0.6, 0.5, 0.5]}},
            "settings": {"scenario": "line", "t_state": 1.0, "calls": 20000, "repeats": 50, "cflags": ["-O2", "-fPIC"]},
            "rows": rows, "errors": [], "notes": []}


def _cost_table(md: str) -> list[list[str]]:
    lines = md.splitlines()
    i = next(j for j, ln in enumerate(lines) if ln.startswith('<!-- table {"source": "compute-cost"'))
    body = []
    for ln in lines[i + 3:]:
        if not ln.startswith("|"):
            break
        body.append([c.strip() for c in ln.strip("|").split("|")])
    return body


def _median_iae(runs, controller):
    vals = [r["metrics"]["iae_position"] for r in runs
            if r["controller"] == controller and r["variant"] == "baseline" and r["status"] == "ok"
            and any(t[0] == "main" for t in r["tables"])]
    return float(np.median(vals)) if vals else None


def test_study_cost_section_states_the_jsons_numbers():
    from toolbox.report.study import ReportData, _cost_figure_job, build_document, render_markdown

    metrics = json.loads(COMMITTED.read_text())
    # the committed study without its nmpc runs: nmpc then has a cost but no tracking error
    metrics["runs"] = [r for r in metrics["runs"] if not r["controller"].startswith("nmpc")]
    cost = _cost_doc()
    data = ReportData(rows=metrics["runs"], scenarios=metrics["scenarios"], compute_cost=cost)
    md = render_markdown(build_document(data))
    section = md.split("## Compute cost per control step", 1)[1].split("\n## ", 1)[0]
    assert "2026-12-15T08:00:00Z" in section and "Test CPU 9000" in section and "gcc (Test) 12.2.0" in section
    body = _cost_table(md)
    assert [b[0].strip("`") for b in body] == [r["controller"] for r in cost["rows"]]
    for cells, r in zip(body, cost["rows"]):
        assert cells[1] == r["kind"] and cells[2] == r["engine"]
        for j, key in enumerate(("ns_median", "ns_p10", "ns_p90", "ns_min"), start=3):
            assert float(cells[j]) == pytest.approx(r[key], rel=5e-4)
        expect = _median_iae(metrics["runs"], r["controller"])
        if expect is None:
            assert cells[9] == "–"
        else:
            assert float(cells[9]) == pytest.approx(expect, rel=5e-4)
    # the figure: one point per controller with both numbers, bounds apart; the costs with a point
    # (22.9 to 74.25 ns: nmpc was not in the study) are within a decade: linear axis
    job = _cost_figure_job(data)
    fig = job.fn(*job.args, **job.kwargs)
    ax = fig.axes[0]
    assert ax.get_xscale() == "linear" and "[ns]" in ax.get_xlabel() and "[m s]" in ax.get_ylabel()
    texts = [t.get_text() for t in ax.texts]
    assert "ideal-kinematic (bound)" in texts and "nn" in texts
    hollow = [ln for ln in ax.lines if ln.get_marker() == "s"]
    assert len(hollow) == 2 and all(ln.get_markerfacecolor() == "none" for ln in hollow)
    assert any("nmpc" in t for t in texts)  # not in the committed study: listed as without a point
    assert any("Test CPU 9000" in t.get_text() and "2026-12-15" in t.get_text() for t in fig.texts)
    from toolbox.report.figures import compute_cost_figure

    wide = compute_cost_figure([("nn", 63.4, 0.5, False), ("nmpc", 1.2e6, 0.4, False), ("oracle", 70.0, 0.3, True)],
                               measured="m")
    assert wide.axes[0].get_xscale() == "log" and wide.axes[0].get_yscale() == "linear"


def test_study_without_cost_says_how_to_get_it():
    from toolbox.report.study import ReportData, build_document, render_markdown

    metrics = json.loads(COMMITTED.read_text())
    md = render_markdown(build_document(ReportData(rows=metrics["runs"], scenarios=metrics["scenarios"])))
    section = md.split("## Compute cost per control step", 1)[1].split("\n## ", 1)[0]
    assert "make bench" in section and "--cost" in section
    assert '"source": "compute-cost"' not in md


@pytest.mark.parametrize("content", [None, "{not json", json.dumps({"format": "other", "rows": []}),
                                     json.dumps({**_cost_doc(), "rows": [{"controller": "nn", "kind": "controller",
                                                                          "ns_median": -1}]})])
def test_study_refuses_a_missing_or_corrupt_cost_file(tmp_path, capsys, content):
    path = tmp_path / "compute-cost.json"
    if content is not None:
        path.write_text(content)
    code = main(["study", "--cost", str(path), "--out", str(tmp_path / "out"), "--quick", "--scenario", "line",
                 "--controller", "nn", "--quiet"])
    err = capsys.readouterr().err
    assert code == 2, err
    assert str(path) in err and "--cost" in err
    assert not (tmp_path / "out").exists()


def test_study_with_cost_renders_section_and_figure(tmp_path, capsys):
    cost = tmp_path / "compute-cost.json"
    cost.write_text(json.dumps(_cost_doc()))
    out = tmp_path / "out"
    code = main(["study", "--cost", str(cost), "--out", str(out), "--quick", "--scenario", "line", "--controller",
                 "nn", "--controller", "ideal-kinematic", "--workers", "1", "--quiet", "--no-figure-cache"])
    assert code == 0, capsys.readouterr().err
    md = (out / "report.md").read_text()
    body = _cost_table(md)
    assert [b[0].strip("`") for b in body][:2] == ["nn", "kinematic"]
    assert "figures/compute-cost-tradeoff.png" in md and (out / "figures" / "compute-cost-tradeoff.png").is_file()
    runs = json.loads((out / "metrics.json").read_text())["runs"]
    assert float(body[0][9]) == pytest.approx(_median_iae(runs, "nn"), rel=5e-4)
    assert body[1][9] == "–"  # kinematic was not run


# --------------------------------------------------------------------------- the bench's compute-cost.json


def test_bench_writes_compute_cost_json_and_its_table(tmp_path):
    from toolbox.report import bench as RB

    doc = _cost_doc()
    doc["errors"] = [{"controller": "fierro-lewis", "error": "RuntimeError: boom"}]
    path = RB.write_cost(doc, tmp_path)
    assert path == tmp_path / "compute-cost.json" and json.loads(path.read_text()) == doc
    assert sorted(p.name for p in tmp_path.iterdir()) == ["compute-cost.json"]
    md = "\n".join(RB.cost_markdown(doc))
    rows = [ln for ln in md.splitlines() if ln.startswith("| ") and not ln.startswith("| controller")]
    assert [r.split("|")[1].strip() for r in rows] == [r["controller"] for r in doc["rows"]]
    assert "1.23 ms" in rows[-1] and "63.4 ns" in rows[0]
    assert "fierro-lewis`: not measured (RuntimeError: boom)" in md and "Test CPU 9000" in md


def test_bench_only_cost_and_no_profile_exclude_each_other(tmp_path, capsys):
    code = main(["bench", "--only-cost", "--no-profile", "--out", str(tmp_path / "b")])
    assert code == 2
    assert "--only-cost" in capsys.readouterr().err
    assert not (tmp_path / "b").exists()


def test_bench_json_numbers_are_the_table_numbers():
    """The markdown of the bench shows the JSON's medians (parsed back, 3 significant digits)."""
    from toolbox.report import bench as RB

    doc = _cost_doc()
    for cells, r in zip(RB.cost_rows(doc), doc["rows"]):
        value, unit = cells[3].split()
        scale = {"ns": 1.0, "us": 1e3, "ms": 1e6, "s": 1e9}[unit]
        assert float(value) * scale == pytest.approx(r["ns_median"], rel=5e-3)
        assert re.fullmatch(r"\S+ \w+ - \S+ \w+", cells[4])


def test_solver_cost_of_a_real_nmpc_run():
    """The registry's real-time-iteration NMPC (helper H2's): the row's statistics are those of the
    run's own result.solver arrays (recomputed here with NumPy)."""
    from toolbox.model.controllers import CONTROLLERS
    from toolbox.sim.simulate import simulate

    if "nmpc-rti" not in CONTROLLERS or CONTROLLERS["nmpc-rti"].engine != "solver":
        pytest.fail("the registry has no solver controller nmpc-rti (issue 12)")
    kept = []

    def recording(**kw):
        kept.append(simulate(**kw))
        return kept[-1]

    row = CC.measure_solver("nmpc-rti", "line", simulate=recording)
    solver = kept[0].solver
    st = np.asarray(solver["solve_time"], dtype=float)
    st = st[np.isfinite(st)]
    assert row.control_steps == st.size > 10
    assert row.ns_median == pytest.approx(np.median(st) * 1e9, rel=1e-12)
    assert row.ns_max == pytest.approx(st.max() * 1e9, rel=1e-12)
    assert row.failures == int((~np.asarray(solver["success"], dtype=bool)).sum())
    assert row.iterations_max == int(np.max(solver["iterations"]))
    assert row.kind == "controller" and row.engine == "solver" and row.ns_min > 0


def test_bench_writes_the_cost_beside_bench_json_as_one_set(tmp_path):
    from toolbox.report import bench as RB

    doc = json.loads((ROOT / "reports" / "bench" / "bench.json").read_text())  # a real bench document
    cost = _cost_doc()
    js, md = RB.write_outputs(doc, tmp_path, cost)
    assert sorted(p.name for p in tmp_path.iterdir()) == ["bench.json", "bench.md", "compute-cost.json"]
    assert json.loads((tmp_path / "compute-cost.json").read_text()) == cost
    text = md.read_text()
    assert "## Compute cost per control step" in text and "| nmpc | controller | solver | 1.23 ms |" in text
    RB.write_outputs(doc, tmp_path / "plain")
    assert "Compute cost" not in (tmp_path / "plain" / "bench.md").read_text()
