"""``toolbox`` as the public front door: lazy, complete, and the README's example runs through it."""
from __future__ import annotations

import importlib
import json
import re
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

import toolbox

ROOT = Path(__file__).resolve().parent.parent

#: public name -> (defining module, attribute)
PUBLIC = {
    "simulate": "toolbox.sim.simulate",
    "simulate_batch": "toolbox.sim.simulate",
    "SimulationResult": "toolbox.sim.result",
    "load_scenario": "toolbox.model.scenario",
    "list_scenarios": "toolbox.model.scenario",
    "compute_metrics": "toolbox.analysis.metrics",
    "compute_metrics_batch": "toolbox.analysis.metrics",
    "CONTROLLERS": "toolbox.model.controllers",
    "get_controller": "toolbox.model.controllers",
    "Controller": "toolbox.model.controllers",
    "UsageError": "toolbox.errors",
    "resolve_model": "toolbox.model.loader",
    "run_campaign": "toolbox.studies.campaign",
    "examples_dir": "toolbox.model.examples",
    "tune": "toolbox.studies.tuning",
    "make_controller": "toolbox.sim.stepwise",
    "make_controller_batch": "toolbox.sim.stepwise_batch",
}


def _fresh(code: str) -> dict:
    out = subprocess.run([sys.executable, "-c", code], cwd=ROOT, capture_output=True, text=True, check=True)
    return json.loads(out.stdout)


def test_public_names_are_the_defining_modules_objects():
    assert sorted(toolbox.__all__) == sorted(PUBLIC)
    for name, module in PUBLIC.items():
        assert getattr(toolbox, name) is getattr(importlib.import_module(module), name), name
    assert callable(toolbox.simulate) and toolbox.simulate.__name__ == "simulate"  # the function, not a module
    assert issubclass(toolbox.UsageError, ValueError)


def test_dir_and_star_import_list_the_public_names():
    assert set(PUBLIC) <= set(dir(toolbox))
    ns: dict = {}
    exec("from toolbox import *", ns)  # noqa: S102
    assert set(PUBLIC) <= set(ns)


def test_unknown_attribute_is_an_attribute_error():
    with pytest.raises(AttributeError, match="no attribute 'simulat'"):
        toolbox.simulat  # noqa: B018
    assert not hasattr(toolbox, "definitely_not_public")


def test_import_is_lazy_and_cheap():
    """``import toolbox`` loads no toolbox module, no numpy and no CasADi; the first use of a
    name loads only what that name needs (``UsageError``: toolbox.errors alone)."""
    got = _fresh("import sys, json, time; t = time.perf_counter(); import toolbox; dt = time.perf_counter() - t; "
                 "before = sorted(sys.modules); toolbox.UsageError; "
                 "print(json.dumps({'dt': dt, 'before': before, 'after': sorted(sys.modules)}))")
    before = set(got["before"])
    assert [m for m in before if m.startswith("toolbox.")] == []
    assert not before & {"numpy", "casadi", "sympy", "matplotlib", "control", "scipy"}
    assert sorted(set(got["after"]) - before) == ["toolbox.errors"]
    assert got["dt"] < 0.5  # measured ~2 ms; generous for a loaded machine


def test_first_use_of_simulate_imports_nothing_heavy():
    got = _fresh("import sys, json, toolbox; toolbox.simulate; toolbox.compute_metrics; toolbox.CONTROLLERS; "
                 "print(json.dumps(sorted(sys.modules)))")
    heavy = sorted(m for m in got if m.split(".")[0] in ("sympy", "matplotlib", "control"))
    assert heavy == []


def _readme_python_blocks() -> list[str]:
    text = (ROOT / "README.md").read_text(encoding="utf-8")
    return re.findall(r"```python\n(.*?)```", text, flags=re.S)


def test_readme_example_runs_through_the_front_door(capsys):
    blocks = [b for b in _readme_python_blocks() if "simulate(" in b]
    assert blocks, "the README has no Python example that simulates"
    for code in blocks:
        imports = re.findall(r"^\s*(?:from\s+(\S+)\s+import|import\s+(\S+))", code, flags=re.M)
        assert {a or b for a, b in imports} == {"toolbox"}, f"the README example should import from the front door: {imports}"
        exec(compile(code, "README.md", "exec"), {})  # noqa: S102
        printed = capsys.readouterr().out.split()
        assert printed[0] == "True"  # res.success
        assert np.isfinite(float(printed[1])) and float(printed[1]) > 0  # the IAE of the run


def test_front_door_simulate_matches_the_module_function():
    """The same call through the front door and through the module gives the same numbers."""
    from toolbox.sim.simulate import simulate

    kw = dict(scenario="circle", controller="kinematic", overrides={"T": 0.2})
    a, b = toolbox.simulate(**kw), simulate(**kw)
    assert isinstance(a, toolbox.SimulationResult)
    np.testing.assert_array_equal(a.q, b.q)
    assert toolbox.compute_metrics(a) == toolbox.compute_metrics(b)
    with pytest.raises(toolbox.UsageError, match="controller"):
        toolbox.simulate(scenario="line", controller="no-such-controller")
    assert "line" in toolbox.list_scenarios() and toolbox.load_scenario("line").name == "line"
