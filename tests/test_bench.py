"""toolbox.studies.bench: the routes agree, bench.json has the documented keys, the CLI refuses bad input.

No timing is asserted anywhere (machines are noisy): only that the figures exist and are
positive.  Tolerances are the module's :data:`toolbox.studies.bench.TOLERANCES` (see there for why):
the NumPy loop and the batch repeat the compiled run up to round-off (1e-9, 1e-12);
python-control's RK45 differs from the fixed-step RK4 by the RK4 error at the Coulomb-friction
switches (1e-4 on states over a few seconds; ~2e-5 measured on 0.5 s).
"""
from __future__ import annotations

import json
import math
from pathlib import Path

import numpy as np
import pytest

from toolbox.studies import bench as B
from toolbox.report import bench as RB
from toolbox.__main__ import main

REPO = Path(__file__).resolve().parents[1]
HORIZON = 0.5  # seconds compared between the routes


@pytest.fixture(scope="module")
def agreement():
    return B.compare_routes("line", horizon=HORIZON, batch_runs=4)


@pytest.mark.slow
def test_routes_agree_on_a_short_horizon(agreement):
    assert set(agreement) == {"compiled_batch", "numpy", "python_control"}
    for name, a in agreement.items():
        assert a["horizon_s"] == pytest.approx(HORIZON)
        assert a["tolerance"] == B.TOLERANCES[name]
        assert a["ok"] and a["max_state_difference"] <= B.TOLERANCES[name], (name, a)
        assert len(a["per_state"]) == 8  # x, y, theta, v, omega, W1..W3
    # the stated tolerances, not looser
    assert B.TOLERANCES["numpy"] <= 1e-9
    assert B.TOLERANCES["compiled_batch"] <= 1e-12
    assert B.TOLERANCES["python_control"] <= 1e-4
    # the comparison is not vacuous: python-control does differ (a different integrator)
    assert agreement["python_control"]["max_state_difference"] > 0


@pytest.mark.slow
def test_numpy_loop_follows_the_robust_term_and_the_friction_step():
    """The NumPy loop reads the robust switch and the friction step as the simulator does:
    ``none`` differs from ``tanh``, and it still matches the compiled run of that variant,
    across the friction step (moved to t = 0.3 s here)."""
    from toolbox.model.scenario import load_scenario
    from toolbox.sim.simulate import simulate

    sc = load_scenario("line").with_overrides({"T": 0.5, "friction.step": {"time": 0.3, "value": 0.2}})
    states = {}
    for robust in ("tanh", "none"):
        loop = B.NumpyLoop(sc, robust=robust)
        X = loop.run()
        res = simulate(scenario=sc, controller="nn", robust=robust, lyapunov=False)
        np.testing.assert_allclose(X, B.compiled_states(res), rtol=0, atol=B.TOLERANCES["numpy"])
        states[robust] = X
    assert np.abs(states["tanh"] - states["none"]).max() > 1e-6


def test_batch_variations_keep_the_scenario_first():
    from toolbox.model.scenario import load_scenario

    sc = load_scenario("line")
    var = B.batch_variations(sc, 64)
    assert len(var) == 64 and var[0] == {}
    assert len({json.dumps(v, sort_keys=True) for v in var}) == 64


def _check_document(data: dict, runs: int) -> None:
    for key in B.REQUIRED_KEYS:
        assert key in data, key
    assert data["scenario"] == "line" and data["steps"] == 20000
    assert isinstance(data["instructions_per_step"], int) and data["instructions_per_step"] > 0
    assert set(data["routes"]) >= set(B.ROUTES)
    for route in B.ROUTES:
        for key in B.ROUTE_KEYS:
            value = data["routes"][route][key]
            assert isinstance(value, float) and math.isfinite(value) and value > 0, (route, key, value)
    assert data["routes"]["compiled_batch"]["runs"] == runs
    assert set(data["max_state_difference"]) >= {"compiled_batch", "numpy", "python_control"}
    for route, diff in data["max_state_difference"].items():
        assert diff <= B.TOLERANCES[route], (route, diff)
    assert data["agreement_ok"] is True
    for key in ("speedup_vs_numpy", "speedup_vs_python_control"):
        assert data[key] > 0
    for key in ("cpu_count", "python", "numpy", "casadi"):
        assert data["machine"][key]
    assert isinstance(data["notes"], list) and data["notes"]
    assert set(data["targets"]) == {"speedup_vs_numpy", "speedup_vs_python_control", "batch_seconds_per_step",
                                    "batch_python_fraction", "metrics_fraction"}
    # the metrics' cost beside the engine: both routes timed on the same fresh results, and they agree
    m = data["metrics"]
    assert m["backend"] in ("c", "numpy")
    for key in ("single", "batched"):
        e = m[key]
        assert e["agree_with_numpy"] is True
        assert e["fraction_of_engine"] == pytest.approx(e["metrics_seconds_per_run"] / e["engine_seconds_per_run"])
    assert m["batched"]["runs"] == runs and m["single"]["runs"] == 1
    assert data["targets"]["metrics_fraction"]["measured"] == max(m["single"]["fraction_of_engine"],
                                                                  m["batched"]["fraction_of_engine"])


@pytest.mark.slow
def test_bench_json_has_the_documented_keys(tmp_path):
    settings = B.BenchSettings(repeats=1, slow_repeats=1, batch_runs=2, numpy_horizon=0.05, pc_horizon=0.05,
                               profile=False, campaign=False)  # the campaign section: tests/test_campaign_bench.py
    doc = B.run_bench(settings)
    js, md = RB.write_outputs(doc, tmp_path)
    data = json.loads(js.read_text())
    _check_document(data, runs=2)
    assert data["routes"]["numpy"]["scaled"] and data["routes"]["python_control"]["scaled"]
    assert data["routes"]["numpy"]["steps_timed"] == 50
    text = md.read_text()
    assert "| route |" in text and "python_control" in text and "Targets" in text
    assert sorted(p.name for p in tmp_path.iterdir()) == ["bench.json", "bench.md"]  # no temporary files left
    table = RB.render_table(doc)
    assert "compiled_batch" in table and "speed-up vs numpy" in table


@pytest.mark.slow
def test_profile_of_the_compiled_route():
    from toolbox.codegen.cache import compiler_available
    from toolbox.model.scenario import load_scenario

    settings = B.BenchSettings(repeats=1, batch_runs=2)
    sc = load_scenario("line")
    ref = B.compiled_states(B._simulate(settings, sc))
    prof = B.profile_compiled(settings, sc, ref=ref, repeats=1)
    assert prof["run_call"]["seconds_per_step"] > 0 and prof["block_call"]["seconds_per_step"] > 0
    assert set(prof["batch_core_seconds_per_step"]) == {"threads_1", "threads_2"}
    assert prof["compiled_robust_sign"]["instructions_per_step"] > 0
    engines = prof["engines"]
    for e in engines.values():
        assert e["single"]["seconds_per_run"] > 0 and e["batch"]["runs"] == 2
        assert e["batch"]["call_seconds_per_step"] <= e["batch"]["seconds_per_step"]
    if compiler_available():
        assert set(engines) == {"c", "casadi"} and set(prof["c_threads"]) == {"threads_1", "threads_2"}
        for name in ("casadi_engine", "casadi_engine_batch"):
            assert prof["agreement"][name]["max_state_difference"] <= B.TOLERANCES[name]
    text = "\n".join(RB._profile_lines({"routes": {"compiled_batch": {"runs": 2}}}, prof))
    assert "engines side by side" in text and "run_batch" in text


def test_committed_report_has_the_documented_keys():
    path = REPO / "reports" / "bench" / "bench.json"
    data = json.loads(path.read_text())
    _check_document(data, runs=64)
    assert data["routes"]["numpy"]["steps_timed"] == 20000  # the NumPy loop ran the whole horizon
    assert (REPO / "reports" / "bench" / "bench.md").is_file()


@pytest.mark.parametrize("argv", [
    ["--repeats", "0"],
    ["--slow-repeats", "0"],
    ["--batch-runs", "0"],
    ["--threads", "0"],
    ["--pc-horizon", "-1"],
    ["--numpy-horizon", "0"],
    ["--robust", "smooth"],
    ["--scenario", "no-such-scenario"],
])
def test_cli_bad_input_exits_with_2(tmp_path, capsys, argv):
    out = tmp_path / "out"
    assert main(["bench", "--out", str(out), *argv]) == 2
    err = capsys.readouterr().err
    assert "error" in err and "Traceback" not in err
    assert not out.exists()  # nothing measured, nothing written


def test_cli_unparsable_number_exits_with_2(tmp_path):
    with pytest.raises(SystemExit) as exc:
        main(["bench", "--out", str(tmp_path), "--repeats", "many"])
    assert exc.value.code == 2


def test_settings_report_every_problem():
    with pytest.raises(B.UsageError) as exc:
        B.BenchSettings(repeats=0, batch_runs=-1, robust="smooth", controller="pid").validate()
    text = str(exc.value)
    for word in ("repeats", "batch_runs", "robust", "controller"):
        assert word in text
