"""Regressions for the defects of issue 10 that the first wave left (each test failed before its fix).

1. ``verify --scenario FILE`` on a run of <= 20 steps: ValueError (broadcast (21,) (20,)) in the
   finite-difference guard of :func:`toolbox.analysis.verify._smooth_intervals`.
2. ``lqr-kinematic`` at an extreme ``reference.speed``: numpy's LinAlgError (exit 1) from the
   Riccati solve; now a :class:`~toolbox.design.gains.DesignError` (a UsageError) naming the inputs.
3. ``bench`` on a diverging run: exit 1 "routes disagree" on NaN states; now refused (exit 2).
4. Ad-hoc JSON converters (``default=str``, ``_jsonable``, NaN tokens in result.npz): one
   convention, :mod:`toolbox.core.jsonio`.
5. The study plan's simulator defaults: a second copy; now :data:`toolbox.sim.options.DEFAULTS`.
6. ``study --errata`` / ``--linearization``: ``[{}]`` accepted, Python internals in messages.
7. L / L_dot generated twice in the state coordinates; the trajectory check's L now is the
   simulator's, bit for bit.
"""
from __future__ import annotations

import ast
import copy
import json
import math
import tomllib
from pathlib import Path
from types import SimpleNamespace

import numpy as np
import pytest

from tests.conftest import run_cli
from toolbox.errors import UsageError

ROOT = Path(__file__).resolve().parent.parent
LINE = tomllib.loads((ROOT / "toolbox" / "scenarios" / "line.toml").read_text())


def _toml(doc: dict) -> str:
    """A small TOML writer for line.toml-shaped documents (tables of scalars, one level of subtables)."""
    def val(v):
        if isinstance(v, bool):
            return "true" if v else "false"
        if isinstance(v, str):
            return json.dumps(v)
        if isinstance(v, list):
            return "[" + ", ".join(val(x) for x in v) + "]"
        return repr(v)

    def table(prefix, d):
        scalars = [f"{k} = {val(v)}" for k, v in d.items() if not isinstance(v, dict)]
        out = ([f"[{prefix}]"] if prefix else []) + scalars + [""]
        for k, v in d.items():
            if isinstance(v, dict):
                out += table(f"{prefix}.{k}" if prefix else k, v)
        return out

    return "\n".join(table("", doc))


def _scenario_file(tmp_path: Path, **changes) -> Path:
    doc = copy.deepcopy(LINE)
    for dotted, value in changes.items():
        *parents, last = dotted.split("__")
        node = doc
        for p in parents:
            node = node[p]
        if value is None:
            del node[last]
        else:
            node[last] = value
    path = tmp_path / "scenario.toml"
    path.write_text(_toml(doc))
    return path


# ----------------------------------------------------------------------------- 1. short verify runs


def _fake_run(n_intervals: int, flip_at: int):
    t = np.arange(n_intervals + 1) * 1e-3
    nu = np.ones((n_intervals + 1, 2))
    nu[flip_at:, 0] = -1.0  # v changes sign between samples flip_at - 1 and flip_at
    return SimpleNamespace(t=t, nu=nu), np.ones((n_intervals + 1, 2))


@pytest.mark.parametrize("n", [1, 5, 20, 21, 200])
def test_smooth_intervals_keep_their_length_on_short_runs(n):
    from toolbox.analysis.verify import SMOOTH_GUARD, _smooth_intervals

    flip = max(1, n // 2)
    result, e_c = _fake_run(n, flip)
    smooth = _smooth_intervals(result, e_c, [])
    assert smooth.shape == (n,)
    k = np.arange(n)
    expected = np.abs(k - (flip - 1)) > SMOOTH_GUARD  # interval flip - 1 straddles the sign change
    np.testing.assert_array_equal(smooth, expected)


def test_verify_twenty_steps_compares_what_it_can(tmp_path):
    scen = _scenario_file(tmp_path, T=0.02, friction__step__time=0.01)
    code, _, err = run_cli(["verify", "--scenario", scen, "--controller", "nn", "--no-region", "--no-figures",
                            "--quiet", "--out", tmp_path / "out"])
    assert code == 0, err
    doc = json.loads((tmp_path / "out" / "verify.json").read_text())
    (traj,) = doc["trajectories"]
    assert traj["samples"] == 21
    assert traj["finite_difference_check"]["intervals_total"] == 20


# ----------------------------------------------------------------------------- 2. LQR design point


@pytest.mark.parametrize("v_r", [1e300, 1e-38, 1e100])
def test_lqr_without_a_finite_riccati_solution_is_a_design_error(v_r):
    from toolbox.design.gains import DesignError, design_kinematic_gains

    with pytest.raises(DesignError, match=r"no finite Riccati solution at v_r = [0-9.e+-]+, omega_r = 0") as info:
        design_kinematic_gains(v_r=v_r, method="lqr")
    assert isinstance(info.value, UsageError)


def test_lqr_kinematic_names_the_reference_inputs():
    from toolbox.design.gains import lqr_kinematic_overrides
    from toolbox.model.scenario import load_scenario

    # 1e300 m/s is now refused by the scenario itself (not a physical speed); 1e-7 m/s is a legal scenario
    # outside the LQR design's range (1e-6 <= v_r <= 1e6): the design names the reference's input
    sc = load_scenario("line").with_overrides({"reference.speed": 1e-7})
    with pytest.raises(UsageError, match=r"lqr-kinematic.*reference\.speed = 1e-07"):
        lqr_kinematic_overrides(sc)


@pytest.mark.parametrize("speed", ["1e300", "1e-38", "1e308"])
def test_simulate_lqr_kinematic_at_an_extreme_speed_exits_2(tmp_path, speed):
    code, _, err = run_cli(["simulate", "--scenario", "line", "--controller", "lqr-kinematic",
                            "--set", f"reference.speed={speed}", "--out", tmp_path / "out"])
    assert code == 2, err
    assert "reference.speed" in err and "Traceback" not in err


def test_lqr_design_at_a_normal_point_is_unchanged():
    """The committed gains study's LQR design (line: v_r = 0.5) keeps its numbers."""
    from toolbox.core import jsonio
    from toolbox.studies.gain_study import study_gain_sets

    from toolbox.core.equivalence import json_equivalent

    committed = jsonio.loads((ROOT / "reports" / "control" / "gains.json").read_text())["designs"]["line"]["lqr"]
    fresh = jsonio.loads(jsonio.dumps(study_gain_sets("line")["lqr"]["design"]))
    assert json_equivalent(fresh, committed)  # the output writer's rule: committed on another CPU


# ----------------------------------------------------------------------------- 3. bench on a diverging run


def test_bench_refuses_a_run_that_diverges():
    from toolbox.studies.bench import require_complete

    require_complete(SimpleNamespace(success=True, message="ok"), "line")
    with pytest.raises(UsageError, match=r"scenario 'my.toml' diverges \(state diverged at t = 0.026 s\)"):
        require_complete(SimpleNamespace(success=False, message="state diverged at t = 0.026 s"), "my.toml")


def test_bench_cli_far_from_the_path_exits_2_and_writes_nothing(tmp_path):
    scen = _scenario_file(tmp_path, T=0.05, friction__step__time=0.02, initial__y=79.0)
    out = tmp_path / "out"
    code, _, err = run_cli(["bench", "--scenario", scen, "--repeats", "1", "--slow-repeats", "1", "--batch-runs", "1",
                            "--threads", "1", "--numpy-horizon", "0.01", "--pc-horizon", "0.01", "--no-profile",
                            "--quiet", "--out", out])
    assert code == 2, err
    assert "diverges" in err and str(scen) in err
    assert not (out / "bench.json").exists()


# ----------------------------------------------------------------------------- 4. one JSON convention

#: the files whose ad-hoc converters issue 10 named: they write JSON only through toolbox.core.jsonio
CONVERTED = ("toolbox/sim/result.py", "toolbox/sim/simulate.py", "toolbox/studies/study.py", "toolbox/design/gains.py",
             "toolbox/model/scenario.py", "toolbox/report/figures.py", "toolbox/report/study.py")


def test_no_ad_hoc_json_converters():
    """No ``json.dump(s)(default=...)`` anywhere in the package, no private ``_jsonable`` /
    ``_json_default`` converters, and no ``json.dump(s)`` at all in the converted files."""
    bad = []
    for path in sorted((ROOT / "toolbox").rglob("*.py")):
        rel = path.relative_to(ROOT).as_posix()
        for node in ast.walk(ast.parse(path.read_text(encoding="utf-8"))):
            if isinstance(node, ast.FunctionDef) and node.name in ("_jsonable", "_json_default"):
                bad.append(f"{rel}:{node.lineno} defines {node.name}")
            if (isinstance(node, ast.Call) and isinstance(node.func, ast.Attribute) and node.func.attr in ("dump", "dumps")
                    and isinstance(node.func.value, ast.Name) and node.func.value.id == "json"):
                if any(k.arg == "default" for k in node.keywords):
                    bad.append(f"{rel}:{node.lineno} json.{node.func.attr}(default=...)")
                elif rel in CONVERTED:
                    bad.append(f"{rel}:{node.lineno} json.{node.func.attr} (use toolbox.core.jsonio)")
    assert not bad, "\n".join(bad)


def test_result_npz_metadata_is_strict_json_with_null(tmp_path):
    import zipfile

    from toolbox.core import jsonio
    from toolbox.sim.result import SimulationResult

    n = 3
    res = SimulationResult(scenario="s", controller="c", t=np.arange(n) * 0.1, q=np.zeros((n, 3)), nu=np.zeros((n, 2)),
                           W=np.zeros((n, 0)), tau=np.zeros((n - 1, 2)), reference=np.zeros((n, 7)),
                           vc=np.zeros((n, 2)), settings={"limit": math.inf, "x": np.float64(0.5), "v": (1, 2)})
    path = res.to_npz(tmp_path / "r.npz")
    with zipfile.ZipFile(path) as z, np.load(path, allow_pickle=False) as data:
        assert "meta.npy" in z.namelist()
        meta = jsonio.loads(str(data["meta"]))  # strict: NaN/Infinity tokens are refused
    assert meta["settings"] == {"limit": None, "x": 0.5, "v": [1, 2]}
    assert SimulationResult.from_npz(path).settings["limit"] is None


def test_scenario_to_dict_is_plain_json():
    from toolbox.core import jsonio
    from toolbox.model.scenario import list_scenarios, load_scenario

    for name in list_scenarios():
        d = load_scenario(name).to_dict(derived=True)
        assert jsonio.to_jsonable(d) == d
        assert json.loads(json.dumps(d)) == d


# ----------------------------------------------------------------------------- 5. one place for defaults


def test_study_defaults_are_the_options_defaults_themselves():
    from toolbox.sim.options import DEFAULTS
    from toolbox.studies.study import SIMULATE_DEFAULTS, SPEC_OPTIONS

    assert tuple(SIMULATE_DEFAULTS) == SPEC_OPTIONS
    for k in SPEC_OPTIONS:
        assert SIMULATE_DEFAULTS[k] is DEFAULTS[k], k  # the same objects, not a copy typed in again
    with pytest.raises(TypeError):
        SIMULATE_DEFAULTS["robust"] = "tanh"  # read-only


def test_study_source_types_no_simulator_default():
    text = (ROOT / "toolbox" / "studies" / "study.py").read_text()
    assert '"plant_model": "paper"' not in text and '"robust": "sign"' not in text


# ----------------------------------------------------------------------------- 6. report inputs


def _study(tmp_path, *extra):
    return run_cli(["study", *map(str, extra), "--scenario", "line", "--controller", "nn", "--quick",
                    "--out", tmp_path / "out"])


@pytest.mark.parametrize("content, expected", [
    ("[{}]", "entry 1: missing 'model', 'equation', 'quantity', 'verdict', 'explanation'"),
    ("[]", "holds no errata entries"),
    ('[{"model": "paper", "equation": "(1)", "quantity": "q", "verdict": "maybe", "explanation": 3}]',
     "entry 1: 'explanation' must be a string, got the number 3"),
    ("5", "not a list of errata entries (got the number 5"),
    ("[" * 5000 + "]" * 5000, "cannot be read"),
])
def test_bad_errata_files_are_named(tmp_path, content, expected):
    from toolbox.report.study import load_errata

    path = tmp_path / "errata.json"
    path.write_text(content)
    with pytest.raises(UsageError) as info:
        load_errata(path)
    text = str(info.value)
    assert str(path) in text and expected in text, text


@pytest.mark.parametrize("doc, expected", [
    ({"scenarios": [5]}, "scenarios[0]: must be an object, got the number 5"),
    ({"scenarios": [{"scenario": "line", "loops": {"k": {"samples": [{"max_real": -1.0}]}}}]},
     "scenarios[0].loops.k.samples[0].min_zeta: must be a number, got nothing (missing)"),
    ({"scenarios": [{"scenario": "line", "loops": {"k": {"samples": [
        {"max_real": -1.0, "min_zeta": 0.5, "wn_range": 5, "stable": True}]}}}]},
     "scenarios[0].loops.k.samples[0].wn_range: must be a pair of numbers, got the number 5"),
    ([1, 2], "must be an object with a list 'scenarios'"),
])
def test_bad_linearization_files_are_named(tmp_path, doc, expected):
    from toolbox.report.study import load_linearization

    path = tmp_path / "linearization.json"
    path.write_text(json.dumps(doc))
    with pytest.raises(UsageError) as info:
        load_linearization(path)
    text = str(info.value)
    assert str(path) in text and expected in text, text
    assert "subscriptable" not in text and "KeyError" not in text


def test_committed_inputs_still_load():
    from toolbox.report.study import load_errata, load_linearization

    assert len(load_errata(ROOT / "reports" / "derivation" / "errata.json")) > 100
    assert load_linearization(ROOT / "reports" / "control" / "linearization.json")


def test_study_cli_names_both_bad_inputs_before_running(tmp_path):
    (tmp_path / "e.json").write_text("[{}]")
    (tmp_path / "l.json").write_text('{"scenarios": [5]}')
    code, _, err = _study(tmp_path, "--errata", tmp_path / "e.json", "--linearization", tmp_path / "l.json")
    assert code == 2, err
    assert "--errata" in err and "e.json" in err and "--linearization" in err and "l.json" in err
    assert not (tmp_path / "out").exists() or not any((tmp_path / "out").iterdir())


# ----------------------------------------------------------------------------- 7. one L / L_dot in the state


def test_trajectory_check_evaluates_the_simulators_L_bit_for_bit():
    from toolbox.analysis.lyapunov import lyapunov_functions
    from toolbox.analysis.verify import run_trajectory_check
    from toolbox.model.scenario import load_scenario
    from toolbox.sim.simulate import simulate

    sc = load_scenario("circle").with_overrides({"T": 0.5})
    for ctrl in ("nn", "nn-printed"):
        res = simulate(scenario=sc, controller=ctrl, lyapunov=True)
        summary, arrays = run_trajectory_check(lyapunov_functions("paper"), res, sc, ctrl)
        np.testing.assert_array_equal(arrays["L"], res.extras["L"])
        np.testing.assert_array_equal(arrays["L_dot"], res.extras["L_dot"])
        assert summary["max_abs_diff_to_simulator_L"] == 0.0
        assert summary["max_abs_diff_to_simulator_L_dot"] == 0.0
