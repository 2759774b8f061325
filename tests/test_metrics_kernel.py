"""The compiled metrics kernel (:mod:`toolbox.analysis.metrics_kernel`) against the NumPy
definition (:mod:`toolbox.analysis.metrics`, ``backend="numpy"``) and against a plain-Python
reference; its cache behaviour; the batch-local finiteness check.

The two backends must take the same decisions (``diverged``, ``diverged_at``, which values are
None: compared exactly) and agree on the numbers to rounding (C sums are Kahan-compensated,
NumPy's pairwise: 1e-13 relative)."""
from __future__ import annotations

import dataclasses
import hashlib
import json
import math
import os
import struct
import subprocess
import sys
import textwrap
from pathlib import Path

import numpy as np
import pytest
from hypothesis import event, given, settings
from hypothesis import strategies as st
from hypothesis.extra import numpy as hnp

from tests.conftest import ROOT, examples
from toolbox.analysis import metrics, metrics_kernel
from toolbox.analysis.metrics import (
    METRIC_NAMES,
    compute_metrics,
    diverged,
    diverged_at,
    final_position_error,
    iae_position,
    max_position_error_after_event,
    peak_wheel_speed,
    rms_wheel_torque,
    torque_variation_rate,
    weights_final,
)
from toolbox.sim.result import SimulationResult

RTOL = 1e-13
FLOATS = ("final_position_error", "iae_position", "max_position_error_after_event", "rms_wheel_torque",
          "torque_variation_rate", "peak_wheel_speed")
SINGLE = {"final_position_error": final_position_error, "iae_position": iae_position,
          "max_position_error_after_event": max_position_error_after_event, "rms_wheel_torque": rms_wheel_torque,
          "torque_variation_rate": torque_variation_rate, "peak_wheel_speed": peak_wheel_speed,
          "diverged": diverged, "diverged_at": diverged_at, "weights_final": weights_final}


def _kernel():
    k = metrics_kernel.kernel()
    assert k is not None, "the metrics kernel must be available here (gcc, or its cached library)"
    return k


def assert_agree(mc: dict, mn: dict, rtol: float = RTOL, what: str = "") -> None:
    """``mc`` (kernel) and ``mn`` (NumPy): same keys, same decisions, floats to ``rtol``."""
    assert tuple(mc) == tuple(mn) == METRIC_NAMES, what
    assert mc["diverged"] is mn["diverged"], (what, mc, mn)
    assert mc["diverged_at"] == mn["diverged_at"], (what, mc, mn)  # a decision: exact
    assert mc["weights_final"] == mn["weights_final"], (what, mc, mn)
    for key in FLOATS:
        a, b = mc[key], mn[key]
        assert (a is None) == (b is None), (what, key, a, b)
        if b is not None:
            assert type(a) is float and type(b) is float, (what, key, a, b)
            assert math.isfinite(a) and math.isfinite(b), (what, key, a, b)
            assert math.isclose(a, b, rel_tol=rtol, abs_tol=0.0), (what, key, a, b, abs(a - b) / abs(b))


def both(res: SimulationResult) -> tuple[dict, dict]:
    return compute_metrics(res, backend="c"), compute_metrics(res, backend="numpy")


# ============================================================== 1. simulator results


SIM_CASES = {
    "line": {"T": 2.0, "friction.step.time": 1.0},          # the friction step as an event
    "circle": {"T": 2.0},                                   # no event
    "ellipse": {"T": 2.0, "payload.time": 1.0},             # the payload drop as an event
    "ellipse-diverges": {"T": 2.0, "payload.time": 1.0, "params.m": 1e-4, "params.I": 1e-4},
}


@pytest.mark.parametrize("case", sorted(SIM_CASES))
def test_simulator_results_agree(case):
    from toolbox.sim.simulate import simulate

    res = simulate(scenario=case.split("-")[0], controller="nn", overrides=SIM_CASES[case])
    mc, mn = both(res)
    assert_agree(mc, mn, what=case)
    if case == "ellipse-diverges":
        assert mc["diverged"] is True and mc["iae_position"] is None
    else:
        assert mc["diverged"] is False and all(mc[k] is not None for k in FLOATS if k != "max_position_error_after_event")
        assert (mc["max_position_error_after_event"] is None) == (res.event_time is None)
    # the single-metric functions use the kernel too (auto): the same numbers, the same decisions
    assert_agree({k: f(res) for k, f in SINGLE.items()}, mn, what=f"{case} single functions")


def test_simulate_batch_results_agree():
    from toolbox.sim.simulate import simulate_batch

    runs = simulate_batch(scenario="ellipse", controller="nn", variations=[{"params.m": 10.0}, {"params.m": 12.0}],
                          overrides={"T": 2.0, "payload.time": 1.0})
    assert len(runs) == 2
    assert metrics._root(runs[0].q) is metrics._root(runs[1].q)  # one shared output block
    ms = [both(r) for r in runs]
    for i, (mc, mn) in enumerate(ms):
        assert_agree(mc, mn, what=f"batch run {i}")
        assert mc["diverged"] is False
    assert ms[0][0]["iae_position"] != ms[1][0]["iae_position"]  # two different runs, not one read twice


# ============================================================== 2. plain-Python reference


def reference_metrics(t, q, ref, tau, t_event):
    """The module doc of :mod:`toolbox.analysis.metrics`, with loops, fsum and hypot."""
    n1 = len(t)
    n = n1 - 1
    e = [math.hypot(ref[k][0] - q[k][0], ref[k][1] - q[k][1]) for k in range(n1)]
    out: dict[str, float | None] = {"final_position_error": e[-1],
                                    "iae_position": math.fsum(0.5 * (e[k] + e[k + 1]) * (t[k + 1] - t[k])
                                                              for k in range(n))}
    after = [e[k] for k in range(n1) if t[k] >= t_event] if t_event is not None else []
    out["max_position_error_after_event"] = max(after) if after else None
    scale = max(max(abs(a), abs(b)) for a, b in tau)  # scaled: no overflow for huge torques
    out["rms_wheel_torque"] = scale * math.sqrt(
        math.fsum((a / scale) ** 2 + (b / scale) ** 2 for a, b in tau) / (2 * n)) if scale > 0 else 0.0
    half = t[0] + (t[-1] - t[0]) / 2
    counted = [k for k in range(n) if t[k] >= half]
    jumps = math.fsum(abs(tau[k][0] - tau[k - 1][0]) + abs(tau[k][1] - tau[k - 1][1]) for k in counted[1:])
    out["torque_variation_rate"] = jumps / (t[-1] - t[counted[0]]) if counted else None  # one step: none counted
    return out


def _synthetic(seed: int, n1: int, *, event: str, pos_scale: float = 1.0, tau_scale: float = 1.0,
               half_on_grid: bool = False):
    rng = np.random.default_rng(seed)
    if half_on_grid:  # a grid point exactly at t0 + (tN - t0) / 2 (dyadic steps: exact sums): its step is counted
        assert n1 % 2 == 1
        dt = rng.integers(1, 20, (n1 - 1) // 2) / 64
        dt = np.concatenate([dt, dt[::-1]])
    else:
        dt = rng.uniform(0.01, 0.3, n1 - 1)
    t = 0.25 + np.concatenate([[0.0], np.cumsum(dt)])
    if half_on_grid:
        assert t[0] + (t[-1] - t[0]) / 2 == t[n1 // 2]
    q = np.column_stack([rng.normal(size=n1), rng.normal(size=n1), rng.normal(size=n1)]) * pos_scale
    ref = np.zeros((n1, 7))
    ref[:, :3] = rng.normal(size=(n1, 3)) * pos_scale
    ref[:, 3] = 1.0
    tau = rng.normal(size=(n1 - 1, 2)) * tau_scale
    if event == "on-grid":
        t_ev = float(t[n1 // 3])
    elif event == "between":
        t_ev = float(0.5 * (t[n1 // 3] + t[n1 // 3 + 1]))
    else:
        t_ev = None
    nu = np.tile([0.5, 0.1], (n1, 1))
    res = SimulationResult(scenario="synthetic", controller="none", t=t, q=q, nu=nu, W=np.ones((n1, 2)), tau=tau,
                           reference=ref, vc=nu.copy(), events=() if t_ev is None else ((t_ev, "event"),))
    return res, reference_metrics(t.tolist(), q.tolist(), ref.tolist(), tau.tolist(), t_ev)


@pytest.mark.parametrize("seed,n1,event,pos_scale,tau_scale,half_on_grid", [
    (1, 13, "on-grid", 1.0, 1.0, False),
    (2, 41, "between", 1.0, 10.0, True),
    (3, 7, "none", 1.0, 1.0, True),
    (4, 21, "between", 1e200, 1.0, False),   # the squares of the differences overflow: hypot
    (5, 17, "on-grid", 1.0, 1e160, False),   # the squares of the torques overflow: the scaled RMS
    (6, 2, "on-grid", 1.0, 1.0, False),      # one step
])
def test_against_a_plain_python_reference(seed, n1, event, pos_scale, tau_scale, half_on_grid):
    res, want = _synthetic(seed, n1, event=event, pos_scale=pos_scale, tau_scale=tau_scale, half_on_grid=half_on_grid)
    for backend in ("c", "numpy"):
        got = compute_metrics(res, backend=backend)
        assert got["diverged"] is False and got["diverged_at"] is None
        assert got["weights_final"] == [1.0, 1.0]
        for key, value in want.items():
            if value is None:
                assert got[key] is None, (backend, key)
            else:
                assert math.isclose(got[key], value, rel_tol=RTOL, abs_tol=0.0), (backend, key, got[key], value)
    # the kernel directly: the same numbers from its raw outputs
    k = _kernel()
    e_fin, iae, e_max, sumsq, var, finite = k.track(res.t, res.q, res.reference, res.tau, 0, 0)
    assert finite is True
    assert math.isclose(e_fin, want["final_position_error"], rel_tol=RTOL)
    assert math.isclose(iae, want["iae_position"], rel_tol=RTOL)


@pytest.mark.parametrize("pos_scale,tau_scale", [(1e-160, 1.0), (1.0, 1e-160)])
def test_tiny_values_against_the_reference(pos_scale, tau_scale):
    res, want = _synthetic(7, 5, event="between", pos_scale=pos_scale, tau_scale=tau_scale, half_on_grid=True)
    mc, mn = both(res)
    assert_agree(mc, mn)
    for key, value in want.items():
        assert math.isclose(mc[key], value, rel_tol=RTOL, abs_tol=0.0), (key, mc[key], value)


@pytest.mark.parametrize("n1", [1, 2, 5, 9, 135])
@pytest.mark.parametrize("shift", [0.0, -0.5])
def test_the_first_sample_counts_for_an_event_at_or_before_the_start(n1, shift):
    """The error decreases: its maximum after an event at t_0 (or before) is the first sample's."""
    t = np.linspace(0.0, 1.0, n1) if n1 > 1 else np.zeros(1)
    e = 3.0 - t
    q = np.column_stack([np.zeros(n1), np.zeros(n1), np.zeros(n1)])
    ref = np.zeros((n1, 7))
    ref[:, 1] = e
    res = SimulationResult(scenario="s", controller="c", t=t, q=q, nu=np.zeros((n1, 2)), W=np.zeros((n1, 0)),
                           tau=np.zeros((n1 - 1, 2)), reference=ref, vc=np.zeros((n1, 2)),
                           events=((shift, "event"),))
    for backend in ("c", "numpy"):
        assert compute_metrics(res, backend=backend)["max_position_error_after_event"] == 3.0, backend


def test_reference_with_an_event_after_the_last_sample():
    res, want = _synthetic(8, 9, event="none")
    late = dataclasses.replace(res, events=((float(res.t[-1]) + 1.0, "too late"),))
    for backend in ("c", "numpy"):
        got = compute_metrics(late, backend=backend)
        assert got["max_position_error_after_event"] is None
        assert math.isclose(got["iae_position"], want["iae_position"], rel_tol=RTOL)
    early = dataclasses.replace(res, events=((float(res.t[0]) - 5.0, "before the start"),))
    e_all = max(math.hypot(r[0] - p[0], r[1] - p[1]) for r, p in zip(res.reference.tolist(), res.q.tolist()))
    for backend in ("c", "numpy"):
        assert math.isclose(compute_metrics(early, backend=backend)["max_position_error_after_event"], e_all,
                            rel_tol=RTOL)


# ============================================================== 3. fuzz: kernel vs NumPy

HUGE = (1e200, -1e200, 1e300, -1e300, 1.5e308, -1.5e308, 1.5e154, -3e154, 1e160, 1e-300, 5e-324)
BAD = (math.nan, math.inf, -math.inf, -math.nan)
LAYOUTS = ("block", "c", "block-reversed", "f", "block-ref", "reversed", "block-f")  # the simplest first
WIDTHS = {"q": 3, "nu": 2, "W": None, "vc": 2, "tau": 2, "reference": 7}


@st.composite
def fuzzed_results(draw):
    # short runs (every value drawn), and runs longer than the kernel's 4 lanes x 32 rows between two
    # flushes of its partial sums (values from a drawn seed)
    long = draw(st.sampled_from((False, False, True)))
    n1 = draw(st.integers(4 * 32 + 2, 300) if long else st.integers(1, 40))
    rng = np.random.default_rng(draw(st.integers(0, 2**32 - 1))) if n1 > 40 else None

    def values(shape, lo, hi):
        if rng is not None:
            return rng.uniform(lo, hi, shape)
        return draw(hnp.arrays(np.float64, shape, elements=st.floats(lo, hi)))

    t0 = draw(st.floats(-100, 100))
    steps = values(n1 - 1, 1e-3, 2.0)
    t = t0 + np.concatenate([[0.0], np.cumsum(steps)])
    if n1 > 1 and not np.all(np.diff(t) > 0):  # pragma: no cover - cumulative sums of >= 1e-3 from |t0| <= 100
        t = t0 + np.arange(n1, dtype=float)
    p = draw(st.integers(0, 3))
    extras_kind = draw(st.sampled_from(("none", "L", "L+L_dot", "all")))
    shapes: dict[str, tuple[int, ...]] = {"q": (n1, 3), "nu": (n1, 2), "W": (n1, p), "vc": (n1, 2), "tau": (n1 - 1, 2), "reference": (n1, 7)}
    if extras_kind != "none":
        shapes["L"] = (n1,)
    if extras_kind in ("L+L_dot", "all"):
        shapes["L_dot"] = (n1 - 1,)
    if extras_kind == "all":  # a 2-D extra per sample, and one whose length is neither n1 nor n1 - 1 (not judged)
        shapes["wheel_angles"] = (n1, 2)
        shapes["misc"] = (draw(st.sampled_from((0, 3, 41))),)
    vals = {name: values(shape, -10.0, 10.0) for name, shape in shapes.items()}
    # whole arrays scaled up (squares and sums overflow: hypot, the scaled RMS, None for an overflowing integral)
    for name in ("tau", "reference", "q"):
        vals[name] *= draw(st.sampled_from((1.0, 1.0, 1.0, 1e150, 1e200, 1e306)))
    # huge finite values and non-finite ones at random positions (non-finite ones: not in the reference)
    for _ in range(draw(st.integers(0, 5))):
        name = draw(st.sampled_from(sorted(shapes)))
        if vals[name].size == 0:
            continue
        idx = draw(st.integers(0, vals[name].size - 1))
        pool = HUGE if name == "reference" else HUGE + BAD
        vals[name].reshape(-1)[idx] = draw(st.sampled_from(pool))
    layout = draw(st.sampled_from(LAYOUTS + ("block", "block-reversed", "block-ref")))  # the one-block ones twice
    vals["t"] = t  # laid out too (a column of the block, a reversed copy...), never injected
    arrays = _lay_out(draw, layout, vals)
    t = arrays.pop("t")
    event = draw(st.one_of(st.none(), st.integers(0, n1 - 1).map(lambda j: float(t[j])),
                           st.floats(t0 - 1.0, float(t[-1]) + 1.0)))
    div_at = draw(st.one_of(st.none(), st.none(), st.none(), st.integers(0, n1 - 1).map(lambda j: float(t[j])),
                            st.floats(t0 - 1.0, float(t[-1]) + 1.0)))
    success = draw(st.sampled_from((True, True, True, False)))
    gamma = draw(st.sampled_from((None, [1.0, 1.0, 1.0], [0.0, 1.0, 1.0])))
    extras = {k: arrays[k] for k in ("L", "L_dot", "wheel_angles", "misc") if k in arrays}
    res = SimulationResult(scenario="fuzz", controller="none", t=t, q=arrays["q"], nu=arrays["nu"], W=arrays["W"],
                           tau=arrays["tau"], reference=arrays["reference"], vc=arrays["vc"], extras=extras,
                           events=() if event is None else ((event, "event"),), success=success,
                           diverged_at=div_at, settings={} if gamma is None else {"gamma": gamma})
    if layout.startswith("block") and layout != "block-f":  # the arrays really are views (not copies)
        roots = {id(metrics._root(a)) for a in (res.q, res.nu, res.vc, res.tau, res.t,
                                                *(v for k, v in res.extras.items() if k != "misc"))}
        assert len(roots) == 1
    return res, layout


def _lay_out(draw, layout: str, vals: dict) -> dict:
    """``vals`` (name -> C array) in ``layout``: separate C / Fortran arrays, reversed views (negative
    strides), or column views of one read-only 2-D block (simulator style, in a random column order
    with unused columns, optionally row-reversed, Fortran-ordered, or with the reference inside)."""
    if layout == "c":
        return {k: np.ascontiguousarray(v) for k, v in vals.items()}
    if layout == "f":
        return {k: np.asfortranarray(v) for k, v in vals.items()}
    if layout == "reversed":
        out = {}
        for k, v in vals.items():
            flip = (slice(None, None, -1),) * v.ndim
            out[k] = v[flip].copy()[flip]
            assert v.size == 0 or out[k].strides[0] <= 0
        return out
    n1 = vals["q"].shape[0]
    names = [k for k in vals if (k != "reference" or layout == "block-ref") and k != "misc"]
    order = draw(st.permutations(names))
    cols, width = {}, 0
    for name in order:
        width += draw(st.integers(0, 1))  # an unused column before it
        w = vals[name].shape[1] if vals[name].ndim == 2 else 1
        cols[name] = (width, w)
        width += w
    width += draw(st.integers(0, 1))
    filler = draw(st.sampled_from((0.0, 0.0, 1e300, math.nan, math.inf)))  # unused entries: not recorded
    base = np.full((n1, width), filler)
    for name in order:
        c, w = cols[name]
        v = vals[name]
        base[:v.shape[0], c:c + w] = v.reshape(v.shape[0], w)
    if layout == "block-reversed":
        store = base[::-1].copy()
        store.setflags(write=False)
        base = store[::-1]
    elif layout == "block-f":
        base = np.asfortranarray(base)
        base.setflags(write=False)
    else:
        base.setflags(write=False)
    out = {k: v for k, v in vals.items() if k not in cols}
    for name in order:
        c, w = cols[name]
        rows = vals[name].shape[0]
        out[name] = base[:rows, c] if vals[name].ndim == 1 else base[:rows, c:c + w]
    return out


@settings(deadline=None, max_examples=examples(300))
@given(fuzzed_results())
def test_fuzzed_results_agree(case):
    res, layout = case
    mc, mn = both(res)
    assert_agree(mc, mn, what=layout)
    event(f"layout {layout}")  # --hypothesis-show-statistics: which paths the examples reach
    event("complete" if mn["weights_final"] is not None else "diverged" if mn["diverged"] else "failed")
    event("long" if res.t.size > 4 * 32 + 1 else "short")
    if mn["weights_final"] is not None and metrics._block(res) is not None:
        event("complete, one block (the kernel's one-pass path)")
    if any(v is None for k, v in mn.items() if k in FLOATS[:2]) and mn["weights_final"] is not None:
        event("complete with an undefined error metric (overflow)")
    with np.errstate(over="ignore"):
        squares_overflow = res.n_steps > 0 and not math.isfinite(float(np.sum(res.tau ** 2)))
    if mn["weights_final"] is not None and squares_overflow:
        event("complete, the torques' squares overflow (scaled RMS)")
    # and the definition's decisions are the simulator's rule (an independent check of the fixture)
    from toolbox.sim.result import divergence_index

    k = divergence_index(res)
    times = [x for x in (res.diverged_at, None if k is None else float(res.t[k])) if x is not None]
    assert mn["diverged_at"] == (min(times) if times else None)


@pytest.mark.parametrize("n1,col", [(n1, col) for n1 in (1, 2, 3, 4, 5, 6, 7, 8, 9, 133, 134, 135)
                                    for col in (0, 1, 4, 6, 7, 8, 10)  # q x, q y, nu, W, tau r, tau l, vc
                                    if n1 > 1 or col not in (7, 8)])  # one sample: no step
def test_a_nan_in_the_last_rows_of_a_block_is_seen(n1, col):
    """The one-pass check covers the whole block, up to its last entries (the kernel checks it in
    chunks per group of rows, and the rest after the loop): a NaN in the last sample (the last step
    for tau) diverges there."""
    base = np.zeros((n1, 11))
    base[:, 0] = np.arange(n1, dtype=float)
    is_tau = col in (7, 8)
    row = n1 - 2 if is_tau else n1 - 1
    base[row, col] = math.nan
    base.setflags(write=False)
    ref = np.zeros((n1, 7))
    res = SimulationResult(scenario="s", controller="c", t=np.arange(n1, dtype=float), q=base[:, 0:3],
                           nu=base[:, 3:5], W=base[:, 5:7], tau=base[:n1 - 1, 7:9], reference=ref, vc=base[:, 9:11])
    assert metrics._block(res) is not None
    mc, mn = both(res)
    assert_agree(mc, mn)
    assert mc["diverged"] is True and mc["diverged_at"] == float(n1 - 1)


def test_fuzz_covers_the_fast_path_and_the_fallbacks():
    """The one-block layout of the fuzz reaches the kernel's one-pass path: a block is found
    (so a NaN in an unused column is seen by the pass and then judged by the exact rule)."""
    base = np.zeros((5, 12))
    base[:, 0] = np.arange(5.0)
    base[2, 11] = math.nan  # an unused column
    base.setflags(write=False)
    ref = np.zeros((5, 7))
    res = SimulationResult(scenario="s", controller="c", t=np.arange(5.0), q=base[:, 0:3], nu=base[:, 3:5],
                           W=base[:, 5:7], tau=base[:4, 7:9], reference=ref, vc=base[:, 9:11])
    blk = metrics._block(res)
    assert blk is not None and blk.size == 4 * 12 + 11  # q[0, 0] .. vc[4, 1]
    assert not _kernel().all_finite(blk)  # the NaN at row 2 lies inside the span
    mc, mn = both(res)
    assert_agree(mc, mn)
    assert mc["diverged"] is False and math.isclose(mc["iae_position"], 8.0, rel_tol=RTOL)  # int_0^4 t dt


# ---------------------------------------------------------------- the reference with NaN


@pytest.mark.parametrize("row", [-2, -1])
def test_nan_in_the_reference_gives_the_same_decisions(row):
    res, _ = _synthetic(9, 11, event="on-grid")
    ref = res.reference.copy()
    ref[row, 0] = math.nan  # after the event (t[3])
    mc, mn = both(dataclasses.replace(res, reference=ref))
    assert_agree(mc, mn)


@pytest.mark.parametrize("row", [0, 5, -1])
def test_nan_in_the_reference_makes_the_error_integral_undefined(row):
    res, _ = _synthetic(9, 11, event="none")
    ref = res.reference.copy()
    ref[row, 1] = math.nan
    mc, mn = both(dataclasses.replace(res, reference=ref))
    for m in (mc, mn):  # the run itself did not diverge (the reference is not a recorded signal)
        assert m["diverged"] is False and m["iae_position"] is None and m["max_position_error_after_event"] is None
        assert (m["final_position_error"] is None) == (row == -1)
    assert_agree(mc, mn)


# ============================================================== 4. all_finite


@st.composite
def float_layouts(draw):
    kind = draw(st.sampled_from(("0d", "1d", "1d-strided", "1d-reversed", "2d-c", "2d-f", "2d-sliced",
                                 "2d-transposed", "empty", "unaligned")))
    elements = st.one_of(st.floats(-1e3, 1e3), st.sampled_from(HUGE + (1.7976931348623157e308, -0.0)))
    n = draw(st.integers(1, 30))
    m = draw(st.integers(1, 6))
    base = draw(hnp.arrays(np.float64, (n, m), elements=elements))
    for _ in range(draw(st.integers(0, 2))):
        base.reshape(-1)[draw(st.integers(0, base.size - 1))] = draw(st.sampled_from(BAD))
    step = draw(st.integers(1, 3))
    if kind == "0d":
        return np.array(base[0, 0])
    if kind == "1d":
        return base.reshape(-1)
    if kind == "1d-strided":
        return base.reshape(-1)[::step]
    if kind == "1d-reversed":
        return base.reshape(-1)[::-step]
    if kind == "2d-c":
        return base
    if kind == "2d-f":
        return np.asfortranarray(base)
    if kind == "2d-sliced":
        return base[::step, ::-1][:, : max(1, m - 1)]
    if kind == "2d-transposed":
        return base.T
    if kind == "empty":
        return base[:0] if draw(st.booleans()) else base[:, :0]
    raw = np.zeros(base.size * 8 + 1, dtype=np.uint8)  # float64 entries at an odd address
    a = raw[1:].view(np.float64).reshape(base.shape)
    a[...] = base
    return a


@settings(deadline=None, max_examples=examples(300))
@given(float_layouts())
def test_all_finite_equals_isfinite(a):
    assert _kernel().all_finite(a) is bool(np.isfinite(a).all())


def test_all_finite_edge_values():
    k = _kernel()
    for v, want in [(1.7976931348623157e308, True), (5e-324, True), (-0.0, True), (math.inf, False),
                    (-math.inf, False), (math.nan, False)]:
        a = np.zeros(37)  # longer than a vector register: the vectorised loop and its tail
        for pos in (0, 17, 36):
            a[:] = 0.0
            a[pos] = v
            assert k.all_finite(a) is want, (v, pos)
            assert k.all_finite(a[::-1]) is want, (v, pos)
    # NaN payloads: a signalling NaN and a negative quiet NaN are NaN too
    for bits in (0x7FF0000000000001, 0xFFF8000000000000, 0x7FFFFFFFFFFFFFFF):
        a = np.zeros(9)
        a.view(np.uint64)[4] = bits
        assert k.all_finite(a) is False, hex(bits)
    assert k.all_finite(np.zeros((0, 3))) is True and k.all_finite(np.array(2.0)) is True


# ============================================================== 5. cache behaviour


def _python(code: str, cache: Path, *args: str, **env: str) -> subprocess.CompletedProcess:
    """``python -c code *args`` in a fresh interpreter with ``NHBOT_CACHE=cache`` and ``env``."""
    full = {**os.environ, "NHBOT_CACHE": str(cache), **env}
    if "NHBOT_NO_COMPILE" not in env:
        full.pop("NHBOT_NO_COMPILE", None)
    full["PYTHONPATH"] = os.pathsep.join(filter(None, [str(ROOT), full.get("PYTHONPATH")]))
    proc = subprocess.run([sys.executable, "-c", textwrap.dedent(code), *args], capture_output=True, text=True,
                          env=full, cwd=ROOT, timeout=120)
    assert proc.returncode == 0, proc.stderr
    return proc


_PROBE = """
    import json, sys
    import numpy as np
    from toolbox.analysis import metrics_kernel
    k = metrics_kernel.kernel(sys.argv[1] if len(sys.argv) > 1 else None)
    out = {"none": k is None}
    if k is not None:
        a = np.zeros(50); a[31] = np.nan
        t = np.array([0.0, 1.0, 3.0]); q = np.zeros((3, 3)); ref = np.zeros((3, 7)); ref[:, 1] = [3.0, 4.0, 5.0]
        out.update(path=str(k.path), finite=[k.all_finite(np.zeros(50)), k.all_finite(a)],
                   track=list(k.track(t, q, ref, np.array([[1.0, 2.0], [3.0, -4.0]]), 1, 0)))
    print(json.dumps(out))
"""


def _probe(cache: Path, directory: Path | None = None, **env: str) -> dict:
    """Load (or build) the kernel of ``directory`` in a fresh interpreter and use it."""
    proc = _python(_PROBE, cache, *([str(directory)] if directory else []), **env)
    return json.loads(proc.stdout.strip().splitlines()[-1])


def _check_probe(out: dict) -> None:
    assert out["none"] is False
    assert out["finite"] == [True, False]
    e_fin, iae, e_max, sumsq, var, finite = out["track"]
    # e = 3, 4, 5 on t = 0, 1, 3: iae = 3.5 + 9; max from k=1: 5; squares 1+4+9+16; steps 0, 1 counted: |2| + |6|
    assert (e_fin, iae, e_max, sumsq, var, finite) == (5.0, 12.5, 5.0, 30.0, 8.0, True)


def _entry(directory: Path) -> tuple[Path, Path]:
    stem = f"metrics_kernel_{metrics_kernel.kernel_key()}"
    return directory / f"{stem}.so", directory / f"{stem}.manifest.json"


def _manifest_ok(manifest: Path) -> Path:
    data = json.loads(manifest.read_text())
    entry = data["files"][".so"]
    so = manifest.parent / entry["name"]
    blob = so.read_bytes()
    assert entry["sha256"] == hashlib.sha256(blob).hexdigest() and entry["size"] == len(blob)
    return so


@pytest.mark.slow  # compiles the kernel into a fresh cache (~1-2 s)
def test_kernel_is_built_into_the_directory_then_loaded_from_a_fresh_interpreter(tmp_cache):
    directory = tmp_cache / "kernel-a"
    k = metrics_kernel.kernel(directory)
    assert k is not None
    so, manifest = _entry(directory)
    assert k.path == so and so.is_file() and manifest.is_file()
    assert _manifest_ok(manifest) == so
    assert metrics_kernel.kernel(directory) is k  # memoised in this process
    before = so.stat()
    # a fresh interpreter loads it without compiling: allowed to compile nothing, same file untouched
    out = _probe(tmp_cache, directory, NHBOT_NO_COMPILE="1")
    _check_probe(out)
    assert out["path"] == str(so)
    after = so.stat()
    assert (after.st_ino, after.st_mtime_ns, after.st_size) == (before.st_ino, before.st_mtime_ns, before.st_size)
    assert sorted(p.name for p in directory.iterdir() if not p.name.startswith(".")) == sorted([so.name, manifest.name])


@pytest.mark.slow  # compiles the kernel into a fresh cache (~1-2 s)
def test_a_corrupted_library_is_rejected_and_rebuilt(tmp_cache):
    # only subprocesses load this directory's library (this process must not map a file that is overwritten)
    directory = tmp_cache / "kernel-b"
    _check_probe(_probe(tmp_cache, directory))
    so, manifest = _entry(directory)
    good = _manifest_ok(manifest).read_bytes()
    with so.open("r+b") as fh:  # overwrite bytes in place: same size, other content
        fh.seek(len(good) // 2)
        fh.write(b"\xde\xad\xbe\xef" * 16)
    assert so.read_bytes() != good and so.stat().st_size == len(good)
    # not loadable without compiling any more: the digest does not match
    assert _probe(tmp_cache, directory, NHBOT_NO_COMPILE="1")["none"] is True
    out = _probe(tmp_cache, directory)  # rebuilt
    _check_probe(out)
    rebuilt = _manifest_ok(manifest)  # the manifest's digest is valid again, for the file it names
    assert out["path"] == str(rebuilt)
    _check_probe(_probe(tmp_cache, directory, NHBOT_NO_COMPILE="1"))  # and is loaded from now on


def test_no_compiler_and_no_cache_falls_back_to_numpy(tmp_cache):
    res, want = _synthetic(11, 12, event="between")
    path = res.to_npz(tmp_cache.parent / "run.npz")
    code = f"""
        import json
        from toolbox.analysis import metrics_kernel
        from toolbox.analysis.metrics import compute_metrics
        from toolbox.sim.result import SimulationResult
        r = SimulationResult.from_npz({str(path)!r})
        out = {{"kernel_none": metrics_kernel.kernel() is None, "auto": compute_metrics(r)}}
        try:
            compute_metrics(r, backend="c")
            out["c"] = "no error"
        except RuntimeError as exc:
            out["c"] = "RuntimeError: " + str(exc)
        print(json.dumps(out))
    """
    empty = tmp_cache / "empty"
    empty.mkdir()
    out = json.loads(_python(code, empty, NHBOT_NO_COMPILE="1").stdout.strip().splitlines()[-1])
    assert out["kernel_none"] is True
    assert out["c"].startswith("RuntimeError: ") and "not available" in out["c"]
    assert out["auto"] == compute_metrics(res, backend="numpy")  # JSON round trip of floats is exact
    for key, value in want.items():
        assert math.isclose(out["auto"][key], value, rel_tol=RTOL)
    assert [p.name for p in empty.iterdir() if not p.name.startswith(".")] == []  # nothing built or published


def test_an_unwritable_cache_falls_back_to_numpy_with_one_notice(tmp_cache):
    res, _ = _synthetic(13, 10, event="on-grid")
    path = res.to_npz(tmp_cache.parent / "run.npz")
    not_a_dir = tmp_cache / "a-file"
    not_a_dir.write_text("not a directory\n")
    code = f"""
        import json
        from toolbox.analysis import metrics_kernel
        from toolbox.analysis.metrics import compute_metrics
        from toolbox.sim.result import SimulationResult
        r = SimulationResult.from_npz({str(path)!r})
        print(json.dumps({{"kernel_none": metrics_kernel.kernel() is None,
                          "again_none": metrics_kernel.kernel({str(not_a_dir / "sub")!r}) is None,
                          "auto": compute_metrics(r), "auto2": compute_metrics(r)}}))
    """
    proc = _python(code, not_a_dir)
    out = json.loads(proc.stdout.strip().splitlines()[-1])
    assert out["kernel_none"] is True and out["again_none"] is True
    assert out["auto"] == out["auto2"] == compute_metrics(res, backend="numpy")
    assert proc.stderr.count("metrics kernel not cached") == 1, proc.stderr  # said once
    assert not_a_dir.read_text() == "not a directory\n"


def test_unknown_backend_is_an_error():
    res, _ = _synthetic(12, 4, event="none")
    for bad in ("C", "python", "", None):
        with pytest.raises(ValueError, match="backend"):
            compute_metrics(res, backend=bad)  # type: ignore[arg-type]


# ============================================================== 6. a batch run's own memory


def _moved(res: SimulationResult, old_root: np.ndarray, new_root: np.ndarray) -> SimulationResult:
    """``res`` with every array that is a view of ``old_root`` rebuilt as the same view of ``new_root``."""
    lo = old_root.__array_interface__["data"][0]

    def move(a):
        if metrics._root(a) is not old_root:
            return a
        view = np.ndarray(a.shape, np.float64, buffer=new_root, offset=a.__array_interface__["data"][0] - lo,
                          strides=a.strides)
        assert metrics._root(view) is new_root and view.shape == a.shape
        return view

    return dataclasses.replace(res, q=move(res.q), nu=move(res.nu), W=move(res.W), tau=move(res.tau), vc=move(res.vc),
                               extras={k: move(v) for k, v in res.extras.items()})


def test_a_batch_runs_finiteness_check_covers_only_its_own_memory():
    from toolbox.sim.simulate import simulate_batch

    runs = simulate_batch(scenario="ellipse", controller="nn", variations=[{"params.m": 10.0}, {"params.m": 12.0}],
                          overrides={"T": 1.0, "payload.time": 0.5})
    root = metrics._root(runs[0].q)
    assert root.ndim == 3 and root.shape[0] == 2 and root.flags.c_contiguous and root.dtype == np.float64
    n1, width = runs[0].t.size, root.shape[-1]
    lo = root.__array_interface__["data"][0]
    for i, r in enumerate(runs):
        blk = metrics._block(r)
        assert blk is not None and blk.size == n1 * width
        start = blk.__array_interface__["data"][0] - lo
        assert i * root.strides[0] <= start and start + blk.nbytes <= (i + 1) * root.strides[0]  # inside run i
    plain = [both(r) for r in runs]
    for i, r in enumerate(runs):
        other = 1 - i
        poisoned = root.copy()
        poisoned[other, n1 // 2, :] = math.nan  # a whole row of the other run
        poisoned[other, -1, :] = math.inf
        poisoned.setflags(write=False)
        moved = _moved(r, root, poisoned)
        assert metrics._block(moved) is not None
        for name in ("q", "nu", "W", "tau", "vc"):  # this run's values are untouched
            assert metrics._root(getattr(moved, name)) is poisoned
            assert np.array_equal(getattr(moved, name), getattr(r, name)), name
        mc, mn = both(moved)
        assert mc["diverged"] is False and mn["diverged"] is False
        assert mc == plain[i][0] and mn == plain[i][1]  # the same memory contents: the same numbers
        # the check can fail: the same NaN in this run's own q diverges at that sample
        own = root.copy()
        own[i, n1 // 2, :] = math.nan
        own.setflags(write=False)
        mc, mn = both(_moved(r, root, own))
        assert mc["diverged"] is True and mc["diverged_at"] == mn["diverged_at"] == float(r.t[n1 // 2])


# ============================================================== 7. non-float64 root buffers


@pytest.mark.parametrize("offset", [0, 1, 4])
@pytest.mark.parametrize("bits", [None, 0x7FF8000000000000, 0xFFF8000000000001, 0x7FF0000000000001,
                                  0x7FF0000000000000])
def test_float64_views_of_a_byte_buffer_with_nan_bit_patterns(offset, bits):
    """Arrays that are float64 views of a (read-only) uint8 buffer, at an aligned or odd address,
    with a NaN/infinity bit pattern in q at one sample: both backends see the divergence."""
    n1, width = 9, 12
    t = np.linspace(0.0, 0.8, n1)
    raw = np.zeros(offset + n1 * width * 8, dtype=np.uint8)
    block = np.zeros((n1, width))
    block[:, 0] = t  # q = (t, 0, 0)
    block[:, 3] = block[:, 9] = 1.0  # v = v_c = 1
    block[:, 5:7] = [0.5, -0.5]  # W
    block[:-1, 7:9] = [[0.25, 0.75]] * (n1 - 1)  # tau
    row = 5
    raw[offset:] = block.view(np.uint8).reshape(-1)
    if bits is not None:
        pos = offset + (row * width + 1) * 8  # q[row, 1] (y)
        raw[pos:pos + 8] = np.frombuffer(struct.pack("<Q", bits), dtype=np.uint8)
    raw.setflags(write=False)  # before the views: they are read-only, so the result keeps them
    f = raw[offset:].view(np.float64).reshape(n1, width)
    assert metrics._root(f) is raw and raw.dtype == np.uint8
    ref = np.zeros((n1, 7))
    ref[:, 0] = t
    ref[:, 3] = 1.0
    res = SimulationResult(scenario="bytes", controller="none", t=t, q=f[:, 0:3], nu=f[:, 3:5], W=f[:, 5:7],
                           tau=f[:-1, 7:9], reference=ref, vc=f[:, 9:11])
    assert metrics._root(res.q) is raw  # not copied
    assert metrics._block(res) is None  # not a float64 block: each array on its own
    mc, mn = both(res)
    assert_agree(mc, mn)
    if bits is None:
        assert mc["diverged"] is False and mc["iae_position"] == 0.0
        assert math.isclose(mc["rms_wheel_torque"], math.sqrt((0.25**2 + 0.75**2) / 2), rel_tol=RTOL)
    else:
        assert mc["diverged"] is True and mc["diverged_at"] == float(t[row])
        assert diverged_at(res) == float(t[row])  # the single function (kernel) too
