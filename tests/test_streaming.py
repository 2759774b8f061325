"""Streaming metrics (toolbox.analysis.streaming.simulate_metrics): the metrics accumulated inside the
compiled loop equal compute_metrics on the full trajectory of the same run."""
from __future__ import annotations

import numpy as np
import pytest

from toolbox.analysis.metrics import compute_metrics
from toolbox.codegen.cache import compiler_available
from toolbox.errors import UsageError
from toolbox.sim.simulate import simulate, simulate_batch
from toolbox.analysis.streaming import FLOAT_METRICS, STATUS_DIVERGED, STATUS_OK, STREAMING_METRICS, simulate_metrics

needs_gcc = pytest.mark.skipif(not compiler_available(), reason="the campaign engine needs gcc")

#: streaming (scalar lanes: the C engine's trajectory bit for bit) vs compute_metrics
RTOL = 1e-12
#: the AVX2 lanes (libmvec sin/cos/tanh differ by a few ulp): relative, and absolute for
#: metrics that are small differences of O(1) positions (the final error, ~1e-4 m)
LANE_RTOL, LANE_ATOL = 1e-12, 1e-13

# (scenario, controller, overrides shared by the runs, variations); short horizons keep it fast
CASES = {
    "line-nn-friction-step": ("line", "nn", {"T": 4.0, "friction.step.time": 2.0}, [
        {}, {"params.m": 12.5, "params.I": 4.0}, {"friction.step.time": 1.5}, {"friction.step.time": 3.2,
                                                                              "friction.step.value": 0.5},
        {"initial.x": 2.4, "initial.theta": 0.3}, {"params.m": 1e-4, "params.I": 1e-4},  # the last one diverges at once (K4/m)
    ]),
    "ellipse-nn-payload-drop": ("ellipse", "nn", {"T": 3.0, "payload.time": 1.0}, [
        {}, {"payload.time": 2.0}, {"payload.time": 0.5, "payload.m": 6.0, "payload.I": 3.0},
        {"params.m": 8.0}, {"initial.y": 0.2},
    ]),
    "ellipse-computed-torque": ("ellipse", "computed-torque", {"T": 2.5, "payload.time": 1.2}, [
        {}, {"params.I": 6.5}, {"payload.time": 2.0}, {"params.m": 1e-4, "params.I": 1e-4},
    ]),
    "circle-kinematic": ("circle", "kinematic", {"T": 3.0}, [{}, {"initial.x": 0.3}, {"gains.k2": 5.0}]),
    "ellipse-nn-hold": ("ellipse", "nn", {"T": 1.5, "payload.time": 0.5}, [
        {}, {"payload.time": 0.8}, {"params.m": 9.0}]),  # with control_period (CASE_OPTIONS)
    "line-nn-noise-seeds": ("line", "nn", {"T": 1.0, "friction.step.time": 0.5, "noise.std_pose": 1e-3,
                                           "noise.std_velocity": 1e-3}, [
        {"noise.seed": 1}, {"noise.seed": 2}, {"noise.seed": 1, "params.m": 11.0}]),  # two streams
    # a step controller with other weights than nn's (issue 12): the engine follows the layout
    "line-fierro-lewis": ("line", "fierro-lewis", {"T": 2.0, "friction.step.time": 1.0}, [
        {}, {"params.m": 12.0}, {"initial.x": 0.3}, {"friction.step.time": 1.5}]),
}
#: simulation options of a case besides the overrides
CASE_OPTIONS = {"ellipse-nn-hold": {"control_period": 0.01}}


def _trajectory_metrics(scenario, controller, overrides, variations, **options) -> dict[str, np.ndarray]:
    """compute_metrics of full trajectories, one simulate() per run (runs with different event
    times cannot share a simulate_batch)."""
    rows = [compute_metrics(simulate(scenario=scenario, controller=controller, overrides={**overrides, **v},
                                     **options))
            for v in variations]
    out = {name: np.array([np.nan if r[name] is None else r[name] for r in rows], dtype=float)
           for name in FLOAT_METRICS}
    out["diverged"] = np.array([r["diverged"] for r in rows])
    out["diverged_at"] = np.array([np.nan if r["diverged_at"] is None else r["diverged_at"] for r in rows])
    return out


def _assert_metrics(got, want, rtol, atol=0.0):
    for name in FLOAT_METRICS:
        np.testing.assert_allclose(got[name], want[name], rtol=rtol, atol=atol, equal_nan=True, err_msg=name)
    np.testing.assert_array_equal(got["diverged"], want["diverged"])
    np.testing.assert_array_equal(got["diverged_at"], want["diverged_at"])  # t[k] exactly, NaN where none
    np.testing.assert_array_equal(got["status"], np.where(want["diverged"], STATUS_DIVERGED, STATUS_OK))


@needs_gcc
@pytest.mark.slow
@pytest.mark.parametrize("case", sorted(CASES))
def test_streaming_metrics_equal_compute_metrics_on_the_trajectory(case):
    scenario, controller, over, variations = CASES[case]
    opts = CASE_OPTIONS.get(case, {})
    want = _trajectory_metrics(scenario, controller, over, variations, **opts)
    scalar = simulate_metrics(scenario=scenario, controller=controller, variations=variations, overrides=over,
                              metrics_engine="scalar", **opts)
    _assert_metrics(scalar, want, RTOL)
    lanes = simulate_metrics(scenario=scenario, controller=controller, variations=variations, overrides=over,
                             **opts)
    _assert_metrics(lanes, want, LANE_RTOL, LANE_ATOL)
    reference = simulate_metrics(scenario=scenario, controller=controller, variations=variations,
                                 overrides=over, metrics_engine="reference", **opts)
    _assert_metrics(reference, want, 0.0)  # the first implementation: compute_metrics itself


@needs_gcc
def test_line_with_a_diverging_run_and_per_run_event_times():
    """Fast tier: event times differ between runs of one call (simulate_batch rejects that) and
    one run diverges; the metrics still equal compute_metrics of each run."""
    over = {"T": 1.0, "friction.step.time": 0.5}
    # the diverging run: a robot 1e5 times lighter (K4 / m makes RK4 unstable at dt = 1 ms; a warning, not
    # refused: gains.k1 = 1e5 is refused by the kinematic plausibility rule, docs/scenario-format.md)
    variations = [{"friction.step.time": 0.3}, {"friction.step.time": 0.7}, {"params.m": 1e-4, "params.I": 1e-4},
                  {}, {}]
    with pytest.raises(UsageError, match="changes what the runs share"):
        simulate_batch(scenario="line", controller="nn", variations=variations[:2], overrides=over)
    want = _trajectory_metrics("line", "nn", over, variations)
    assert want["diverged"].tolist() == [False, False, True, False, False]
    got = simulate_metrics(scenario="line", controller="nn", variations=variations, overrides=over,
                           metrics_engine="scalar")
    _assert_metrics(got, want, RTOL)
    assert np.isnan(got["iae_position"][2]) and got["diverged_at"][2] == want["diverged_at"][2]
    lanes = simulate_metrics(scenario="line", controller="nn", variations=variations, overrides=over)
    _assert_metrics(lanes, want, LANE_RTOL, LANE_ATOL)


@needs_gcc
def test_lanes_pad_and_threads_do_not_change_results():
    """5 runs = one full lane group plus a padded one; 1 or 2 threads give the same numbers."""
    variations = [{"params.m": 9.0 + 0.5 * i} for i in range(5)]
    a = simulate_metrics(scenario="circle", controller="kinematic", variations=variations, overrides={"T": 1.0},
                         threads=1)
    b = simulate_metrics(scenario="circle", controller="kinematic", variations=variations, overrides={"T": 1.0},
                         threads=2)
    c = simulate_metrics(scenario="circle", controller="kinematic", variations=variations[4:] + variations[:4],
                         overrides={"T": 1.0})
    for name in STREAMING_METRICS:
        np.testing.assert_array_equal(a[name], b[name])
        np.testing.assert_array_equal(np.roll(a[name], 1), c[name])


def test_result_layout():
    got = simulate_metrics(scenario="circle", controller="kinematic", variations=[{}, {"initial.x": 0.2}],
                           overrides={"T": 0.5})
    assert tuple(got) == STREAMING_METRICS
    assert "weights_final" not in got
    for name in STREAMING_METRICS:
        assert got[name].shape == (2,)
    assert got["diverged"].dtype == bool and got["status"].dtype == np.int8
    assert np.isnan(got["max_position_error_after_event"]).all()  # no event in this scenario


def test_bad_input_names_every_problem():
    with pytest.raises(UsageError) as exc:
        simulate_metrics(scenario="line", controller="nn", variations=[])
    assert "non-empty" in str(exc.value)
    with pytest.raises(UsageError) as exc:
        simulate_metrics(scenario="line", controller="nn", variations=[{"params.zz": 1.0}, 3, {"params.m": -1.0}],
                         threads=0)
    text = str(exc.value)
    assert "variation 1" in text and "threads" in text
    with pytest.raises(UsageError) as exc:
        simulate_metrics(scenario="line", controller="nn", variations=[{"params.zz": 1.0}, {"params.m": -1.0}])
    text = str(exc.value)
    assert "variation 0" in text and "variation 1" in text
    with pytest.raises(UsageError, match="metrics_engine"):
        simulate_metrics(scenario="line", controller="nn", variations=[{}], metrics_engine="fast")


@needs_gcc
def test_blocks_give_the_same_results_and_every_problem_is_named(monkeypatch):
    import toolbox.analysis.streaming as streaming

    variations = [{"initial.x": 0.1 * i} for i in range(7)]
    whole = simulate_metrics(scenario="circle", controller="kinematic", variations=variations,
                             overrides={"T": 0.5})
    monkeypatch.setattr(streaming, "BLOCK_RUNS", 3)
    blocks = simulate_metrics(scenario="circle", controller="kinematic", variations=variations,
                              overrides={"T": 0.5})
    for name in STREAMING_METRICS:
        np.testing.assert_array_equal(whole[name], blocks[name])
    bad = variations[:2] + [{"params.m": -1.0}] + variations[3:6] + [{"params.zz": 2.0}]
    with pytest.raises(UsageError) as exc:
        simulate_metrics(scenario="circle", controller="kinematic", variations=bad, overrides={"T": 0.5})
    text = str(exc.value)
    assert "variation 2" in text and "variation 6" in text  # the second is in a later block


@needs_gcc
def test_an_engine_failure_is_raised_not_swallowed(monkeypatch):
    """The engine call runs in a helper thread: its exception reaches the caller as it is
    (an internal error, not a UsageError)."""
    import toolbox.analysis.streaming as streaming
    from toolbox.sim.cloop import LoopError

    def broken(*args, **kwargs):
        raise LoopError("status 1")

    monkeypatch.setattr(streaming, "_run_group", broken)
    monkeypatch.setattr(streaming, "BLOCK_RUNS", 2)
    with pytest.raises(LoopError, match="status 1"):
        simulate_metrics(scenario="circle", controller="kinematic", variations=[{}] * 5, overrides={"T": 0.2})


# ------------------------------------------------------------------ fast binding of samples

FAST_CASES = {
    "line": ["params.m", "params.I", "params.d", "friction.f1", "friction.f2", "friction.step.value",
             "friction.step.time", "initial.x", "initial.theta", "gains.k1"],
    "ellipse": ["params.m", "payload.m", "payload.I", "payload.time", "initial.y", "initial.v"],
}


def _bound(scenario, controller, variations, fast):
    from toolbox.analysis import streaming as ST
    from toolbox.sim import simulate as S
    from toolbox.sim.integrator import layout

    ctx = ST._Context(scenario, controller, {})
    groups, problems = ctx.bind(variations, 0, len(variations), ST._shared_signature, fast=fast)
    rows = {}
    for idx, preps in groups:
        lay = layout(preps[0].plan, preps[0].options.cinfo, preps[0].options.pinfo)
        t = preps[0].scenario.time_grid()
        for i, p in zip(idx, preps):
            x0, c = S._constants(p, lay)
            rows[i] = (x0, c, ST._event_rows(p.scenario, t, 1e-9 * p.scenario.dt), p.scenario)
    return [sorted(idx) for idx, _ in groups], problems, rows


@pytest.mark.parametrize("scenario", sorted(FAST_CASES))
@pytest.mark.parametrize("controller", ["nn", "computed-torque", "kinematic"])
def test_fast_binding_equals_the_validated_scenario_copy(scenario, controller):
    """A sample bound into a copy of the template scenario gives, bit for bit, the constants and
    event rows of the full route (Scenario.with_overrides + _bind), and every value that breaks
    a rule (a mass <= 0, an event after T or before 0, a negative friction, NaN) gets the same
    problem, in the validator's words, for the same variation."""
    rng = np.random.default_rng(5)
    keys = FAST_CASES[scenario]
    variations = []
    for i in range(120):
        var = {k: float(rng.uniform(0.5, 9.0)) for k in keys}
        var["T"] = 12.0 if i % 5 else 11.0  # a key beyond FAST_KEYS: fast only with the template's value
        if i % 7 == 3:  # one value out of its rule
            k = keys[int(rng.integers(len(keys)))]
            var[k] = float(rng.choice([-1.0, 0.0, 1e3, -0.3, np.nan]))
        variations.append(var)
    g_full, p_full, full = _bound(scenario, controller, variations, fast=False)
    g_fast, p_fast, fast = _bound(scenario, controller, variations, fast=True)
    assert p_full and p_fast == p_full  # the invalid samples are reported, the same way
    assert any("must be > 0" in p for p in p_full) or any("after the final time" in p for p in p_full)
    assert g_fast == g_full and fast.keys() == full.keys()
    for i in full:
        np.testing.assert_array_equal(fast[i][0], full[i][0])
        np.testing.assert_array_equal(fast[i][1], full[i][1])
        assert fast[i][2] == full[i][2]
        # the fast copy is the same scenario (values as normalised; a later with_overrides starts from it)
        assert fast[i][3] == full[i][3]
        assert fast[i][3].with_overrides({}) == full[i][3]


def test_fast_binding_a_non_physical_sample_is_an_error_not_a_run():
    variations = [{"params.m": 10.0}, {"params.m": 11.0}, {"params.m": -2.0}, {"params.m": 12.0}]
    with pytest.raises(UsageError) as exc:
        simulate_metrics(scenario="line", controller="nn", variations=variations,
                         overrides={"T": 0.05, "friction.step.time": 0.02})
    assert [p for p in exc.value.problems if p.startswith("variation 2:")] and \
        all(p.startswith("variation 2:") for p in exc.value.problems)
    assert "params.m" in str(exc.value) and "> 0" in str(exc.value)
