"""nhbot's numeric toolbox: the public front door.

Everything a user needs for a simulation is one attribute away::

    import toolbox

    res = toolbox.simulate(scenario="circle", controller="nn", robust="tanh")
    print(res.success, toolbox.compute_metrics(res)["iae_position"])

* ``simulate(*, scenario, controller, ...)``: one closed-loop run -> ``SimulationResult``
  (:mod:`toolbox.sim.simulate`); ``simulate_batch(*, scenario, controller, variations, ...)``:
  many variations of one scenario in one call;
* ``SimulationResult``: the read-only arrays of a run (:mod:`toolbox.sim.result`);
* ``load_scenario(name_or_path)``, ``list_scenarios()`` (:mod:`toolbox.model.scenario`);
* ``compute_metrics(result)``: the metrics of a result, a pure function (:mod:`toolbox.analysis.metrics`);
  ``compute_metrics_batch(results, threads=2)``: the same for many results (e.g. a batch's) on threads;
* ``CONTROLLERS`` (name -> ``Controller``), ``get_controller(name)``, ``Controller``: the controller
  registry (:mod:`toolbox.model.controllers`);
* ``resolve_model(ref)``: a model reference (registry name, ``RobotModel``, ``module:function``,
  ``path/to/robot.py:function``) checked and made usable as ``plant_model=``/``controller_model=``
  (:mod:`toolbox.model.loader`); ``run_campaign(spec, ...)``: a robustness campaign
  (:mod:`toolbox.studies.campaign`); ``examples_dir()``: the checkout's ``examples/`` folder, for
  referring to the shipped example robots and scenarios from any directory (:mod:`toolbox.model.examples`); ``tune(spec, ...)``: robust gain tuning over a campaign's samples
  (CMA-ES, the proof's conditions kept, a held-out check; :mod:`toolbox.studies.tuning`);
* ``make_controller(name, scenario=..., model=..., **options)``: any registered controller as a
  step-wise object for a plant of your own (``ctl.reset()``, ``tau = ctl.step(t, q, nu)``,
  ``ctl.state``, ``ctl.control_period``; :mod:`toolbox.sim.stepwise`), and
  ``make_controller_batch(name, scenario=..., variations=[...])``: many of them in one call per step
  (:mod:`toolbox.sim.stepwise_batch`);
* ``UsageError``: bad user input, a ``ValueError`` naming every problem (:mod:`toolbox.errors`).

Importing :mod:`toolbox` is cheap: nothing of the toolbox is imported until a name is first
used (PEP 562 module ``__getattr__``), and neither that nor ``import toolbox.sim.simulate``
imports SymPy, matplotlib or python-control (tests/test_layers.py checks both).  The names
resolve to the very objects of their defining modules (``toolbox.simulate is
toolbox.sim.simulate.simulate``).
"""
from __future__ import annotations

import importlib

#: public name -> module that defines it
_EXPORTS: dict[str, str] = {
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

__all__ = list(_EXPORTS)


def __getattr__(name: str) -> object:
    """Import the defining module of a public name on first use (and keep the object)."""
    try:
        module = _EXPORTS[name]
    except KeyError:
        raise AttributeError(f"module 'toolbox' has no attribute {name!r}") from None
    value = getattr(importlib.import_module(module), name)
    globals()[name] = value
    return value


def __dir__() -> list[str]:
    return sorted(set(globals()) | set(__all__))
