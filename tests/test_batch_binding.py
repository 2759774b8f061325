"""The batch hot path's shortcuts give what the slow routes give.

* ``Scenario.with_overrides`` assembles the result from one parse (no second parse in the public
  constructor's ``__post_init__``): every field, the notes, the reference and the recorded input
  equal those of the public constructor on the same values.
* ``simulate``'s divergence marking decides the usual all-finite case by block sums: a non-finite
  entry in any checked column is still found at its row, and finite values whose sum overflows
  are not mistaken for a divergence.
"""
from __future__ import annotations

from dataclasses import fields

import numpy as np
import pytest

from toolbox.model.scenario import Scenario, list_scenarios, load_scenario

#: overrides every shipped scenario accepts
OVERRIDES = [
    {},
    {"params.m": 7.5, "gains.k1": 3.0},
    {"initial.theta": 0.2, "initial.v": 0.1},
    {"payload": None, "noise": None, "torque_limit": 4.0},
    {"T": 30.0, "dt": 0.002},
]
#: line only (its friction step): an event time off the grid gives a rounding note
LINE_OVERRIDES = [{"friction.step.time": 3.1234567}, {"friction": None}]


def _public(scn: Scenario) -> Scenario:
    """The same scenario through the public constructor (its __post_init__ parses again)."""
    init = {f.name: getattr(scn, f.name) for f in fields(Scenario) if f.init}
    return Scenario(**init)


CASES = [(n, o) for n in list_scenarios() for o in OVERRIDES] + [("line", o) for o in LINE_OVERRIDES]


@pytest.mark.parametrize(("name", "overrides"), CASES, ids=[f"{n}-{','.join(o) or 'none'}" for n, o in CASES])
def test_with_overrides_equals_the_public_constructor(name, overrides):
    base = load_scenario(name)
    fast = base.with_overrides(overrides)
    slow = _public(fast)
    for f in fields(Scenario):
        a, b = getattr(fast, f.name), getattr(slow, f.name)
        if f.name == "reference":
            assert a.to_spec() == b.to_spec()
            t = np.linspace(0.0, fast.T, 7)
            np.testing.assert_array_equal(a.sample(t), b.sample(t))
        elif f.name == "notes":  # the public route adds the notes of its second parse (none new)
            assert a == b, (a, b)
        else:
            assert a == b, f.name
    assert fast == slow and fast.to_dict() == slow.to_dict()
    # the recorded input is private to each result: emptying one leaves the base and the next copy whole
    fast._input.clear()
    again = base.with_overrides(overrides)
    assert again == slow and again._input and base._input


def test_divergence_fast_path_finds_every_column_and_ignores_overflowing_sums():
    from toolbox.sim.simulate import _mark_divergence, _prepare, _run

    prep = _prepare("circle", "nn", options=None, overrides={"T": 0.05})
    [res] = _run([prep], None)
    from toolbox.sim.integrator import layout
    from toolbox.codegen import functions as F

    lay = layout(prep.plan, F.model_info(prep.plan.controller_model), F.model_info(prep.plan.plant_model))
    n1 = res.t.shape[0]
    base = np.column_stack([np.zeros(n1)] * lay.size("y"))
    # (1) all finite, huge: the block sum overflows to inf; the exact rule says: no divergence
    Y = base.copy()
    Y[:, lay.sl("y", "tau")] = 1.5e308
    assert _mark_divergence(lay, Y) == (None, "ok")
    # (2) a NaN in each checked column in turn is found at its row
    for name in lay.y:
        if name == "size":
            continue
        for col in range(*lay.y[name]):
            Y = base.copy()
            Y[17, col] = np.nan
            k, msg = _mark_divergence(lay, Y)
            expected = 18 if name == "tau" else 17  # tau acts over the step into the next sample
            assert k == expected, (name, k, msg)


def test_settings_to_dict_equals_dataclasses_asdict_route():
    """SimulationSettings.to_dict (shallow) gives what the asdict route gave: same keys, same values,
    and no container shared with the settings object."""
    from dataclasses import asdict

    from toolbox.core.jsonio import to_jsonable
    from toolbox.sim.simulate import simulate

    for ctrl in ("nn", "fierro-lewis"):
        st = simulate(scenario="circle", controller=ctrl, overrides={"T": 0.02, "params.m": 9.0})
        settings = st.settings
        from toolbox.sim.simulate import _prepare

        prep = _prepare("circle", ctrl, options=None, overrides={"T": 0.02, "params.m": 9.0})
        s = prep.settings
        d = s.to_dict()
        ref = asdict(s)
        for k in ("gamma", "W0", "lyapunov"):
            ref[k] = list(ref[k])
        ref["overrides"] = to_jsonable(dict(s.overrides))
        if s.controller_settings:
            ref["controller_settings"] = to_jsonable(dict(s.controller_settings))
        else:
            ref.pop("controller_settings")
        if getattr(s, "learning", None):  # the learning-law remedies: recorded only when used (toolbox.sim.antiwindup)
            ref["learning"] = to_jsonable(dict(s.learning))
        else:
            ref.pop("learning", None)
        assert d == ref
        assert d["controller_params"] is not s.controller_params and d["overrides"] is not s.overrides
        assert settings["controller"] == ctrl


def test_copy_plain_equals_deepcopy_on_scenario_inputs():
    import copy

    from toolbox.model.scenario import _copy_plain

    for name in list_scenarios():
        raw = load_scenario(name)._input
        c = _copy_plain(raw)
        assert c == copy.deepcopy(raw)
        stack = [(c, raw)]
        while stack:  # no container shared
            a, b = stack.pop()
            if isinstance(a, (dict, list)):
                assert a is not b
                items = zip(a.values(), b.values()) if isinstance(a, dict) else zip(a, b)
                stack += list(items)


FAST_VARIATIONS = [
    {"params.m": 9.25, "initial.theta": 0.1},
    {"friction.step.time": 0.0123456, "friction.f1": 0.05},  # off the grid: rounded, with its note
    {"gains.k1": 4.0, "params.d": 0.05, "initial.v": 0.2},
]


@pytest.mark.parametrize("var", FAST_VARIATIONS, ids=lambda v: ",".join(v))
def test_fast_overrides_equal_the_full_route(var):
    """fast_overrides (scalar keys set into a copy) gives with_overrides' scenario: every field,
    the notes and the recorded input; and simulate_batch (which uses it) gives bit for bit the
    run of the scenario built the full way."""
    from toolbox.model.scenario_fast import fast_overrides
    from toolbox.sim.simulate import simulate, simulate_batch

    base = load_scenario("line").with_overrides({"T": 0.05, "friction.step.time": 0.02})
    fast, full = fast_overrides(base, var), base.with_overrides(var)
    assert fast is not None
    for f in fields(Scenario):
        if f.name == "reference":
            assert fast.reference.to_spec() == full.reference.to_spec()
        else:
            assert getattr(fast, f.name) == getattr(full, f.name), f.name
    assert fast._input == full._input and fast.to_dict() == full.to_dict()
    [batched] = simulate_batch(scenario=base, controller="nn", variations=[var])
    alone = simulate(scenario=full, controller="nn")
    for name in ("q", "nu", "W", "tau", "vc", "reference"):
        np.testing.assert_array_equal(getattr(batched, name), getattr(alone, name), err_msg=name)


def test_fast_overrides_refuse_what_the_full_route_must_name():
    from toolbox.model.scenario_fast import fast_overrides

    base = load_scenario("circle")  # no friction table, no payload
    assert fast_overrides(base, {"params.m": -1.0}) is None  # breaks > 0
    assert fast_overrides(base, {"params.m": float("nan")}) is None
    assert fast_overrides(base, {"friction.f1": 0.1}) is None  # absent table
    assert fast_overrides(base, {"payload.time": 1e9}) is None
    with pytest.raises(ValueError, match="params.m"):
        from toolbox.sim.simulate import simulate_batch

        simulate_batch(scenario="circle", controller="nn", variations=[{"params.m": -1.0}])
