"""The bench's campaign section (toolbox.studies.campaign_bench) and the Numba peer: structure,
agreement and rendering; no speed is asserted."""
from __future__ import annotations

import numpy as np
import pytest

from toolbox.codegen.cache import compiler_available
from toolbox.model.scenario import load_scenario
from toolbox.report import bench as RB
from toolbox.studies import bench as B
from toolbox.studies import campaign_bench as CB
from toolbox.studies import numba_loop as NL

needs_gcc = pytest.mark.skipif(not compiler_available(), reason="the campaign engine needs gcc")

SHORT = {"T": 0.3, "friction.step.time": 0.1}


def _doc(section: dict) -> dict:
    return {"campaign": section}


@needs_gcc
def test_section_without_numba_says_so_and_renders(monkeypatch):
    monkeypatch.setattr(NL, "numba_available", lambda: False)
    settings = B.BenchSettings(repeats=1, batch_runs=5)
    c = CB.campaign_routes(settings, load_scenario("line").with_overrides(SHORT), repeats=1, memory_runs=())
    assert c["routes"]["numba"] == {"available": False, "message": "numba not installed (pip install 'nhbot[bench]')"}
    assert "numba_over_lanes" not in c["ratios"] and set(c["targets"]) == {"lanes_seconds_per_step"}
    assert c["runs"] == 5 and c["rows_per_run"] == 301 and c["memory"] == []
    for name in ("c_batch", "lanes", "scalar_lanes", "simulate_metrics"):
        assert c["routes"][name]["seconds_per_step"] > 0
    assert c["agreement"]["lanes_iae_max_rel"] <= 1e-12
    table = "\n".join(RB.campaign_table(_doc(c)))
    assert "numba not installed" in table and "campaign engine" in table
    md = "\n".join(RB.campaign_markdown(_doc(c)))
    assert "## Campaign engines" in md and "numba not installed" in md
    # the floor section (issue 22) rides along: the engine against its floor, and the hand peer
    f = c["floor"]
    assert "error" not in f and f["ratio"] > 0 and f["agreement"]["peer_iae_max_rel"] <= 1e-12
    assert "engine / floor" in table and "hand-vectorised" in table and "## Engine floor" in md
    assert RB.campaign_table({}) == [] and RB.campaign_markdown({"campaign": {}}) == []
    assert "boom" in "\n".join(RB.campaign_markdown(_doc({"error": "RuntimeError: boom"})))


@needs_gcc
@pytest.mark.slow
@pytest.mark.skipif(not NL.numba_available(), reason="numba (the bench extra) is not installed")
def test_numba_loop_agrees_with_the_campaign_driver_and_memory_is_probed():
    settings = B.BenchSettings(repeats=1, batch_runs=4)
    c = CB.campaign_routes(settings, load_scenario("line").with_overrides(SHORT), repeats=1, memory_runs=(8,),
                           memory_T=0.02)
    assert c["routes"]["numba"]["seconds_per_step"] > 0 and c["ratios"]["numba_over_lanes"] > 0
    # the same step: only the order of a few libm calls' last bits may differ
    assert c["agreement"]["numba_iae_max_rel"] <= 1e-12
    (small, longer) = c["memory"]
    assert small["runs"] == 8 and longer["T"] == pytest.approx(0.2) and small["diverged"] == 0
    assert small["tracemalloc_peak_bytes"] > 0 and small["peak_rss_growth_bytes"] >= 0
    md = "\n".join(RB.campaign_markdown(_doc(c)))
    assert "Peak memory" in md and "Numba" in md


def test_numba_step_source_is_the_instruction_list():
    import casadi as ca

    x = ca.SX.sym("x", 2)
    fn = ca.Function("f", [x], [ca.vertcat(ca.sin(x[0]) * x[1], ca.fmin(x[0], x[1]), ca.if_else(x[0] > 0, x[1], 0))])
    src = NL.step_source(fn)
    ns: dict = {"math": __import__("math")}
    exec(NL._HELPERS, ns)  # noqa: S102 - the module's own helpers
    exec(src, ns)  # noqa: S102
    out = np.empty(3)
    ns["step"](np.array([0.5, -2.0]), out)
    np.testing.assert_array_equal(out, np.asarray(fn([0.5, -2.0])).ravel())
    with pytest.raises(ValueError, match="does not know"):
        NL.step_source(ca.Function("g", [x], [ca.erfinv(x[0])]))


@needs_gcc
@pytest.mark.slow
def test_campaign_memory_probe_runs_the_campaign_in_its_own_process():
    got = CB.campaign_memory((8,), 0.02)
    small, large = got["probes"]
    assert (small["runs"], small["rows"], large["runs"], large["rows"]) == (8, 8, 80, 80)
    for p in (small, large):
        assert p["peak_rss_bytes"] >= p["baseline_bytes"] > 0 and p["diverged"] == 0
        assert p["peak_MiB"] == pytest.approx(p["peak_rss_bytes"] / 2 ** 20)
    assert got["largest"] is large and isinstance(got["MiB_per_1e5_rows"], float)


def test_bench_md_shows_the_campaign_memory_probes_and_the_target():
    """The run_campaign peak-memory probes reach bench.md: each number parses back, and the
    300 MiB target reads 'met' or 'missed' by comparison with the largest probe."""
    from toolbox.report.bench import _campaign_memory_markdown

    probes = [{"runs": 100_000, "rows": 100_000, "T": 0.05, "peak_MiB": 92.9, "baseline_MiB": 70.5, "seconds": 3.2},
              {"runs": 1_000_000, "rows": 1_000_000, "T": 0.05, "peak_MiB": 301.5, "baseline_MiB": 70.5,
               "seconds": 30.0}]
    lines = _campaign_memory_markdown({"probes": probes, "largest": probes[-1], "MiB_per_1e5_rows": 23.18})
    rows = [ln for ln in lines if ln.startswith("| 1")]
    assert len(rows) == 2
    for row, p in zip(rows, probes):
        cells = [c.strip() for c in row.strip("|").split("|")]
        assert int(cells[0].replace(",", "")) == p["runs"]
        assert float(cells[3].split()[0]) == p["peak_MiB"]
    assert any("measured 301.5 MiB (missed)" in ln for ln in lines)
    assert any("23.2 MiB per 10^5 rows" in ln for ln in lines)
    ok = _campaign_memory_markdown({"probes": probes[:1], "largest": probes[0]})
    assert any("(met)" in ln for ln in ok)
    assert _campaign_memory_markdown(None) == [] and _campaign_memory_markdown({"probes": []}) == []


@pytest.mark.slow
def test_dask_versus_local_runs_both_routes_on_the_same_samples():
    """The bench's Dask comparison: both routes ran, their tables are bit-identical, the ratios are
    the seconds' ratios, and bench.md states them (parsed back)."""
    from toolbox.report.bench import _dask_markdown
    from toolbox.studies.campaign_bench import dask_versus_local

    d = dask_versus_local(48, pairs=1)
    assert d["bit_identical"] is True and d["runs"] == 48
    loc, dsk = d["routes"]["local"]["seconds"], d["routes"]["dask"]["seconds"]
    assert len(loc) == len(dsk) == 1 and min(loc + dsk) > 0
    assert d["ratios_dask_over_local"] == pytest.approx([dsk[0] / loc[0]], rel=1e-12)
    text = "\n".join(_dask_markdown(d))
    assert f"{d['ratio_median']:.3f}" in text and "bit-identical: yes" in text
    assert "not measured (dask.distributed not installed" in "\n".join(
        _dask_markdown({"error": "dask.distributed not installed (the cluster extra)"}))
