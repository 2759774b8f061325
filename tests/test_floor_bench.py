"""The floor section of the bench (toolbox.studies.floor_bench): the micro-kernel does the counts it
is given, the counts are the emitted step's, and the section runs end to end on a tiny case."""
from __future__ import annotations

import re

import casadi as ca
import pytest

from toolbox.codegen.cache import compiler_available
from toolbox.studies.floor_bench import floor_source, step_counts

needs_gcc = pytest.mark.skipif(not compiler_available(), reason="the floor kernels need gcc")


def test_floor_kernel_does_the_counts_it_is_given():
    src = floor_source(101, 7, 2, {"sin": 3, "tanh": 5})
    body = src[src.index("for (long it"):src.index("__asm__")]
    assert len(re.findall(r"= a\d \* m0;", body)) + len(re.findall(r"= a\d \+ b0;", body)) == 101
    assert len(re.findall(r"/ m1;", body)) == 7
    assert len(re.findall(r"nh_sqrt\(", body)) == 2
    assert len(re.findall(r"_ZGVdN4v_sin\(", body)) == 3 and len(re.findall(r"_ZGVdN4v_tanh\(", body)) == 5
    assert "_ZGVdN4v_cos" not in body


def test_step_counts_are_the_emitted_steps():
    x, c, u = ca.SX.sym("x", 2), ca.SX.sym("c", 2), ca.SX.sym("u", 1)
    m = c[0] + u[0]
    out = ca.vertcat(x[0] / m + ca.sin(x[1]), x[1] / m, ca.tanh(x[0] * c[1]) / c[0], ca.cos(2 * c[1]) * x[0])
    fn = ca.Function("toy", [x, c, u], [out, c])
    got = step_counts(fn)
    # before: 3 divisions (2 by m, 1 by c0), 3 calls; after: the two by m share one reciprocal, the
    # one by c0 is a multiplication by a hoisted reciprocal, cos(2 c1) moved to the prologue
    assert got["before"]["divisions"] == 3 and got["before"]["calls"] == {"sin": 1, "tanh": 1, "cos": 1}
    assert got["after"]["divisions"] == 1 and got["after"]["calls"] == {"sin": 1, "tanh": 1}
    assert got["reciprocals"] == 3
    # flops after: m (add), 3 multiplications by reciprocals, x0 c1, the add, cos * x0 = 7
    assert got["after"]["flops"] == 7


@needs_gcc
@pytest.mark.slow
def test_floor_section_runs_on_a_tiny_case():
    from toolbox.model.scenario import load_scenario
    from toolbox.report.bench_floor import floor_lines, floor_markdown
    from toolbox.studies.bench import BenchSettings
    from toolbox.studies.floor_bench import floor_routes

    scn = load_scenario("line").with_overrides({"T": 0.2, "friction.step.time": 0.1})
    out = floor_routes(BenchSettings(batch_runs=8), scn, repeats=1)
    if "error" in out:  # no AVX2 here: the section says so
        assert "lanes" in out["error"]
        return
    assert out["counts"]["after"]["divisions"] < out["counts"]["before"]["divisions"]
    assert out["agreement"]["engine_equals_w8"]  # 8 runs per value: the same numbers
    assert out["agreement"]["engine_vs_exact_iae_max_rel"] <= 1e-12
    assert out["ratio"] > 0 and set(out["seconds_per_step"]) >= {"floor", "engine", "engine_exact", "engine_w8"}
    assert any("engine / floor" in line for line in floor_lines(out))
    assert any("Engine floor" in line for line in floor_markdown(out))


@needs_gcc
def test_hand_peer_agrees_with_the_campaign_engine(tmp_path):
    """The hand-written AVX2 loop against the engine on the bench's configuration (the paper's nn loop
    with the tanh term), cut to 0.5 s with the friction step inside and one run carrying the payload
    drop: an independent formulation, so agreement to rounding, not bit for bit."""
    import numpy as np

    from toolbox.model.scenario import load_scenario
    from toolbox.sim.steps import metrics_function
    from toolbox.studies.bench import BenchSettings
    from toolbox.studies.campaign_bench import _inputs
    from toolbox.studies.hand_peer import HandPeer

    scn = load_scenario("line").with_overrides({"T": 0.5, "friction.step.time": 0.2})
    prep, X0, C, U, EV, cols, k_half, _ = _inputs(BenchSettings(batch_runs=6), scn)
    assert prep.plan.name.startswith("step_nn_tanh_paper_reduced_paper")
    C = C.copy()
    C[2, 25:30] = C[2, 20:25] * [1.4, 1.2, 1.0, 1.0, 1.0]  # run 2: heavier after its payload drop at row 300
    EV = EV.copy()
    EV[2, 0] = 300
    lib, _ = metrics_function(prep.plan, prep.controller)
    want = lib.run(X0, C, U, EV, cols, scn.dt, k_half, 1)
    peer = HandPeer(tmp_path)
    got = peer.run(X0, C, U, EV, scn.dt)
    assert np.all(want[:, 6] < 0) and np.all(got[:, 2] < 0)  # no divergence
    np.testing.assert_allclose(got[:, 1], want[:, 1], rtol=1e-12)  # IAE
    np.testing.assert_allclose(got[:, 0], want[:, 0], rtol=0, atol=1e-12)  # final error, m
    EV[2, 0] = U.shape[0] + 1  # never: the payload drop did move run 2 (the comparison sees it)
    assert abs(peer.run(X0, C, U, EV, scn.dt)[2, 1] - got[2, 1]) > 1e-9
