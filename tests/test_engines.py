"""The two engines of the closed-loop simulation (``simulate(..., engine='c' | 'casadi')``).

Both evaluate the same generated C code of the step with the same flags, so every
test here compares engine against engine (bit for bit), batch against single runs,
or against facts known independently (the layout of the output rows, the time of a
divergence, what a cache directory holds).  Short horizons keep the file fast; the
plans used are those of tests/test_simulate.py plus a few more (warm in the shared
cache after the first run of the suite)."""
from __future__ import annotations

import ctypes
import hashlib
import json
import os
import subprocess
import sys
import textwrap
from pathlib import Path

import numpy as np
import pytest
from numpy.testing import assert_array_equal

import toolbox.sim.cloop as cloop
import toolbox.sim.steps as steps
from toolbox.sim import simulate as S
from toolbox.sim.cloop import LoopError, LoopLibrary
from toolbox.codegen.cache import FunctionCache, compiler_available
from toolbox.errors import UsageError
from toolbox.sim.integrator import N_STREAM
from toolbox.sim.steps import loop_function

REPO = Path(__file__).resolve().parents[1]
DT = 1e-3
ARRAYS = ("t", "q", "nu", "W", "tau", "reference", "vc")

needs_gcc = pytest.mark.skipif(not compiler_available(), reason="the C engine needs gcc")
pytestmark = needs_gcc

# horizons of 0.5 s; the events of the line (friction step at 8 s) and of the ellipse
# (payload drop at 5 pi s) are moved inside the horizon
SHORT = {"T": 0.5}
LINE = {"T": 0.5, "friction.step.time": 0.25}
ELLIPSE = {"T": 0.5, "payload.time": 0.25}
NOISE = {"noise": {"std_pose": 1e-3, "std_velocity": 1e-3, "seed": 3}}


def _assert_same(a, b, *, settings=True):
    """Every array, extra, outcome (and the settings but the engine and timing) equal, NaN == NaN."""
    for name in ARRAYS:
        x, y = getattr(a, name), getattr(b, name)
        assert x.shape == y.shape, name
        assert_array_equal(x, y, err_msg=name, strict=True)
    assert sorted(a.extras) == sorted(b.extras)
    for name in a.extras:
        assert_array_equal(a.extras[name], b.extras[name], err_msg=f"extras[{name!r}]", strict=True)
    assert (a.success, a.message, a.diverged_at) == (b.success, b.message, b.diverged_at)
    assert a.events == b.events
    if settings:
        strip = lambda s: {k: v for k, v in s.items() if k not in ("engine", "timing")}  # noqa: E731
        assert strip(a.settings) == strip(b.settings)


def _both(**kw):
    c = S.simulate(engine="c", **kw)
    v = S.simulate(engine="casadi", **kw)
    assert c.settings["engine"] == "c" and c.settings["timing"]["engine"] == "c"
    assert v.settings["engine"] == "casadi" and v.settings["timing"]["engine"] == "casadi"
    return c, v


# --------------------------------------------------------------------------- sanity checks of the cases
# (so that a case really exercises what its name says; the engine comparison is the test)


def _ok(res):
    assert res.success, res.message
    for name in ARRAYS:
        assert np.all(np.isfinite(getattr(res, name))), name


def _has_event(label, time):
    def check(res):
        _ok(res)
        assert [t for t, lab in res.events if lab.startswith(label)] == [pytest.approx(time)]
    return check


def _extras(*names):
    def check(res):
        _ok(res)
        assert set(names) <= set(res.extras), sorted(res.extras)
    return check


def _step_has(part):
    def check(res):
        _ok(res)
        assert part in res.settings["step_function"], res.settings["step_function"]
    return check


def _held(every):
    def check(res):
        _ok(res)
        tau = res.tau[: (res.tau.shape[0] // every) * every].reshape(-1, every, 2)
        assert np.all(tau == tau[:, :1, :]) and not np.all(tau == tau[:1, :1, :])
    return check


def _saturated(limit):
    def check(res):
        _ok(res)
        assert np.abs(res.tau).max() == limit  # the clip is active (and exact)
    return check


def _diverged(lo, hi):
    def check(res):
        assert not res.success and "diverged" in res.message
        assert lo < res.diverged_at < hi
        k = int(round(res.diverged_at / DT))
        assert np.all(np.isfinite(res.q[:k])) and np.all(np.isnan(res.q[k:]))
    return check


CASES = {
    "nn-sign-line-friction-step": (dict(scenario="line", controller="nn", overrides=LINE),
                                   _has_event("friction step", 0.25)),
    "nn-tanh": (dict(scenario="circle", controller="nn", robust="tanh", overrides=SHORT), _step_has("_tanh_")),
    "nn-none": (dict(scenario="circle", controller="nn", robust="none", overrides=SHORT), _step_has("_none_")),
    "nn-printed": (dict(scenario="circle", controller="nn-printed", overrides=SHORT), _ok),
    "nn-literal": (dict(scenario="line", controller="nn-literal", overrides=LINE), _step_has("nn_literal")),
    "computed-torque-payload-drop": (dict(scenario="ellipse", controller="computed-torque", overrides=ELLIPSE),
                                     _has_event("payload change", 0.25)),
    "computed-torque-oracle-payload-drop": (dict(scenario="ellipse", controller="computed-torque-oracle",
                                                 overrides=ELLIPSE), _has_event("payload change", 0.25)),
    "kinematic": (dict(scenario="circle", controller="kinematic", overrides=SHORT), _ok),
    "lqr-kinematic": (dict(scenario="circle", controller="lqr-kinematic", overrides=SHORT), _ok),
    "ideal-kinematic": (dict(scenario="circle", controller="ideal-kinematic", overrides=SHORT),
                        _step_has("_kinematic_paper_cont")),
    "full-plant": (dict(scenario="line", controller="nn", plant="full", overrides=LINE),
                   _extras("L", "constraint_drift")),
    "paper-wheels": (dict(scenario="circle", controller="nn", controller_model="paper-wheels",
                          plant_model="paper-wheels", overrides=SHORT), _extras("L", "wheel_angles")),
    "com-model": (dict(scenario="circle", controller="nn", controller_model="com", plant_model="com",
                       overrides=SHORT), _ok),
    "zero-order-hold": (dict(scenario="circle", controller="computed-torque", control_period=0.01, overrides=SHORT),
                        _held(10)),
    "sensor-noise": (dict(scenario="circle", controller="kinematic", overrides={**SHORT, **NOISE}),
                     _step_has("_noise")),
    "torque-limit": (dict(scenario="line", controller="nn", torque_limit=0.5, overrides=LINE), _saturated(0.5)),
    "lyapunov-L-and-L_dot": (dict(scenario="circle", controller="nn", lyapunov=True, overrides=SHORT),
                             _extras("L", "L_dot")),
    "nn-hold-noise-limit": (dict(scenario="circle", controller="nn", control_period=0.005, torque_limit=2.0,
                                 overrides={**SHORT, **NOISE}),
                            lambda res: (_held(5)(res), _step_has("_zoh_noise")(res))),
    # 1501 steps: two of CasADi's 1000-step blocks, the second one padded
    "two-casadi-blocks": (dict(scenario="circle", controller="nn", overrides={"T": 1.5}), _ok),
    # the true mass drops to 1e-4 at 1.2 s: divergence inside the second block
    "diverges-in-second-block": (dict(scenario="ellipse", controller="computed-torque",
                                      overrides={"T": 1.5, "payload.time": 1.2, "payload.m": 1e-4,
                                                 "payload.I": 1e-4}), _diverged(1.2, 1.3)),
    # tests/test_simulate.py::test_divergence_is_reported_not_raised on a short horizon
    "diverges-plant-params": (dict(scenario="line", controller="computed-torque",
                                   plant_params={"m": 1e-4, "I": 1e-4}, overrides=LINE), _diverged(0.0, 0.5)),
}


# --------------------------------------------------------------------------- 1. engines agree


@pytest.mark.parametrize("case", list(CASES))
def test_engines_agree_bit_for_bit(case):
    kw, check = CASES[case]
    c, v = _both(**kw)
    _assert_same(c, v)
    check(c)
    assert c.settings["timing"]["steps_per_run"] == c.t.size == round(kw["overrides"]["T"] / DT) + 1


def test_the_payload_drop_is_inside_the_short_ellipse():
    """The ellipse cases above do see their event: the oracle and the nominal computed
    torque agree exactly up to the drop and differ after it, on both engines."""
    k = round(0.25 / DT)
    for eng in S.ENGINES:
        ct = S.simulate(scenario="ellipse", controller="computed-torque", overrides=ELLIPSE, engine=eng)
        oracle = S.simulate(scenario="ellipse", controller="computed-torque-oracle", overrides=ELLIPSE, engine=eng)
        assert_array_equal(ct.q[: k + 1], oracle.q[: k + 1])
        assert np.abs(ct.tau[k:] - oracle.tau[k:]).max() > 1e-3


def test_default_engine_is_c_with_a_compiler():
    assert S.default_engine() == "c"
    res = S.simulate(scenario="circle", controller="kinematic", overrides=SHORT)
    assert res.settings["engine"] == "c"
    _assert_same(res, S.simulate(scenario="circle", controller="kinematic", overrides=SHORT, engine="casadi"))


# --------------------------------------------------------------------------- 2. batches

BATCH = dict(scenario="circle", controller="nn", overrides=SHORT)
VARIATIONS = [{}, {"initial.x": 0.3}, {"initial.y": -0.2, "params.m": 12.0}, {"gains.k1": 1.5},
              {"initial.theta": 0.4}]


def _single(kw, var, engine):
    return S.simulate(engine=engine, **{**kw, "overrides": {**kw.get("overrides", {}), **var}})


@pytest.fixture(scope="module")
def batch_singles():
    return {eng: [_single(BATCH, var, eng) for var in VARIATIONS] for eng in S.ENGINES}


@pytest.mark.parametrize("threads", [1, 2, 3])
@pytest.mark.parametrize("n", [1, 3, 5])
@pytest.mark.parametrize("engine", S.ENGINES)
def test_batch_runs_equal_single_runs(engine, n, threads, batch_singles):
    batch = S.simulate_batch(variations=VARIATIONS[:n], threads=threads, engine=engine, **BATCH)
    assert len(batch) == n
    for i, res in enumerate(batch):
        assert res.settings["engine"] == engine and res.settings["timing"]["runs_in_call"] == n
        _assert_same(res, batch_singles[engine][i])
        _assert_same(res, batch_singles["c" if engine == "casadi" else "casadi"][i])
    # the variations were applied, in order, and the runs are distinct
    first = batch_singles[engine][0]
    for i, res in enumerate(batch[1:], 1):
        assert not np.array_equal(res.q, first.q)
    if n >= 3:
        assert batch[1].q[0, 0] == 0.3 and batch[2].q[0, 1] == -0.2


@pytest.mark.parametrize("engine", S.ENGINES)
def test_batch_with_hold_and_noise_equals_single_runs(engine):
    """The runs share the noise stream and the hold's sampling instants."""
    kw = dict(scenario="circle", controller="kinematic", control_period=0.005, overrides={**SHORT, **NOISE})
    variations = [{}, {"initial.x": 0.3}, {"gains.K4": [10.0, 10.0]}]
    batch = S.simulate_batch(variations=variations, threads=2, engine=engine, **kw)
    for var, res in zip(variations, batch):
        single = _single(kw, var, "casadi" if engine == "c" else "c")
        _assert_same(res, single)
        _held(5)(res)


# --------------------------------------------------------------------------- 3. divergence

DIVERGE = dict(scenario="circle", controller="computed-torque", overrides=SHORT)
# run 1: K4 dt ~ 16 in the velocity loop, beyond RK4's stability (diverges at ~24 ms);
# run 3: an initial state beyond the divergence limit 1e6 (diverged at t = 0)
DIVERGE_VARIATIONS = [{}, {"gains.K4": [1.6e4, 1.6e4]}, {"initial.x": 0.3}, {"initial.x": 2e6}, {"initial.y": -0.1}]


@pytest.mark.parametrize("engine", S.ENGINES)
def test_divergence_inside_a_batch(engine):
    other = "casadi" if engine == "c" else "c"
    singles = [_single(DIVERGE, var, other) for var in DIVERGE_VARIATIONS]
    for threads in (1, 2, 3):
        batch = S.simulate_batch(variations=DIVERGE_VARIATIONS, threads=threads, engine=engine, **DIVERGE)
        for res, single in zip(batch, singles):
            _assert_same(res, single)
        assert [r.success for r in batch] == [True, False, True, False, True]
        for i in (0, 2, 4):
            _ok(batch[i])
        res = batch[1]
        assert "diverged" in res.message and 0 < res.diverged_at < 0.5
        k = int(round(res.diverged_at / DT))
        assert res.message.endswith(f"(step {k})")
        for name in ("q", "nu", "vc"):
            a = getattr(res, name)
            assert np.all(np.isfinite(a[:k])) and np.all(np.isnan(a[k:])), name
        # the torque of the step into the divergence is NaN too
        assert np.all(np.isfinite(res.tau[: k - 1])) and np.all(np.isnan(res.tau[k - 1:]))
        assert np.all(np.isfinite(res.reference))  # the stream is not the run's
        res = batch[3]
        assert res.diverged_at == 0.0 and np.all(np.isnan(res.q)) and np.all(np.isnan(res.tau))


# --------------------------------------------------------------------------- 4. read-only views


def _root(a):
    while a.base is not None:
        a = a.base
    return a


def _all_arrays(res):
    return {**{name: getattr(res, name) for name in ARRAYS}, **{f"extras.{k}": v for k, v in res.extras.items()}}


@pytest.mark.parametrize("engine", S.ENGINES)
@pytest.mark.parametrize("runs", [1, 3])
def test_result_arrays_are_read_only(engine, runs):
    kw = dict(scenario="circle", controller="nn", plant_model="paper-wheels", controller_model="paper-wheels",
              overrides=SHORT)
    batch = S.simulate_batch(variations=VARIATIONS[:runs], threads=2, engine=engine, **kw)
    for res in batch:
        assert {"L", "wheel_angles"} <= set(res.extras)
        for name, a in _all_arrays(res).items():
            assert not a.flags.writeable, name
            with pytest.raises(ValueError):
                a[...] = 0.0
            if name == "t":
                continue  # see test_time_grid_cannot_be_made_writeable
            with pytest.raises(ValueError):
                a.setflags(write=True)
            assert not a.flags.writeable, name


@pytest.mark.parametrize("engine", S.ENGINES)
def test_batch_results_are_views_of_one_output_array(engine):
    batch = S.simulate_batch(variations=VARIATIONS[:3], threads=2, engine=engine, **BATCH)
    root = _root(batch[0].q)
    for res in batch:
        arrays = {n: a for n, a in _all_arrays(res).items() if n not in ("t", "reference")}
        for name, a in arrays.items():
            assert a.base is not None and _root(a) is root, name  # a view, not a copy
        # q, nu, W, tau, vc are consecutive columns of the step's output row y
        q, nu, W = res.q, res.nu, res.W
        assert q.strides[0] == nu.strides[0] == W.strides[0] == res.tau.strides[0]
        assert nu.ctypes.data - q.ctypes.data == 3 * 8
        assert W.ctypes.data - nu.ctypes.data == 2 * 8
        assert res.tau.ctypes.data - W.ctypes.data == W.shape[1] * 8
        assert np.may_share_memory(q, nu)
        # reference: a view of the shared reference rows at t_k (contiguous, not copied per run); t: the shared grid
        assert res.reference.base is not None and res.reference.flags.c_contiguous
        assert res.reference.strides[0] == res.reference.shape[1] * 8 < N_STREAM * 8
        assert res.t is batch[0].t and _root(res.reference) is _root(batch[0].reference)
    if engine == "c":  # one (runs, steps, ny) array: run i + 1 follows run i
        ny = batch[0].q.strides[0] // 8
        n1 = batch[0].t.size
        for a, b in zip(batch, batch[1:]):
            assert b.q.ctypes.data - a.q.ctypes.data == n1 * ny * 8
            assert np.shares_memory(root, b.nu)


@pytest.mark.parametrize("engine", S.ENGINES)
def test_time_grid_cannot_be_made_writeable(engine):
    batch = S.simulate_batch(variations=VARIATIONS[:2], threads=2, engine=engine, **BATCH)
    with pytest.raises(ValueError):
        batch[0].t.setflags(write=True)


# --------------------------------------------------------------------------- 5. the C loop's checks


@pytest.fixture(scope="module")
def kinematic_loop():
    prep = S._prepare("circle", "kinematic", **S._defaults(), overrides=SHORT)
    lib, meta = loop_function(prep.plan, prep.controller)
    return lib, meta


def test_loop_library_sizes_match_the_results(kinematic_loop):
    lib, meta = kinematic_loop
    nx, nc, nu, ny = lib.sizes
    res = S.simulate(scenario="circle", controller="kinematic", overrides=SHORT, engine="c")
    assert nu == N_STREAM
    assert ny * 8 == res.q.strides[0]  # one output row per step
    assert nx == 5  # x, y, theta, v, omega: no weights, no hold
    assert meta["engine"] == "c" and meta["key"] == res.settings["step_key"]
    Y, first_nan = lib.run(np.zeros((3, nx)), np.zeros((3, nc)), np.zeros((4, nu)), threads=2)
    assert Y.shape == (3, 4, ny) and first_nan.shape == (3,)


def _first_nonfinite_rows(Y: np.ndarray) -> list[int]:
    """Per run, the first row of ``Y`` (runs, rows, ny) holding a NaN or an infinity, -1 if none."""
    bad = ~np.isfinite(Y).all(axis=2)
    return [int(np.argmax(b)) if b.any() else -1 for b in bad]


def test_loop_reports_the_first_non_finite_row_of_each_run(kinematic_loop):
    lib, _ = kinematic_loop
    prep = S._prepare("circle", "kinematic", **S._defaults(), overrides=SHORT)
    lay = S.layout(prep.plan, prep.options.cinfo, prep.options.pinfo)
    U = S._stream(prep.scenario, prep.hold_every)
    x0, c = S._constants(prep, lay)
    X0, C = np.tile(x0, (4, 1)), np.tile(c, (4, 1))
    X0[1, 0] = np.inf  # run 1: a non-finite initial state
    X0[2, 3] = 1e300  # run 2: a state beyond the divergence limit (NaN from the first step)
    for stream in (U, np.where(np.arange(U.shape[0])[:, None] == 7, np.nan, U)):  # all runs: a NaN input row
        for threads in (1, 2, 3):
            Y, first_nan, first_bad = lib.run(X0, C, stream, threads, first_bad=True)
            assert first_bad.tolist() == _first_nonfinite_rows(Y)
            Y2, first_nan2 = lib.run(X0, C, stream, threads)  # the same run without asking
            np.testing.assert_array_equal(Y2, Y)
            np.testing.assert_array_equal(first_nan2, first_nan)
    assert first_bad[0] >= 0 and first_bad[1] == 0  # the NaN stream reaches every run
    Y, _, first_bad = lib.run(X0[[0, 3]], C[[0, 3]], U, 2, first_bad=True)
    assert first_bad.tolist() == [-1, -1] and np.isfinite(Y).all()


def test_loop_run_reports_every_bad_argument(kinematic_loop):
    lib, _ = kinematic_loop
    nx, nc, nu, ny = lib.sizes
    with pytest.raises(ValueError) as info:
        lib.run(np.zeros((2, nx + 1)), np.zeros((3, nc)), np.zeros((5, nu - 1)), threads=0)
    text = str(info.value)
    assert f"X0 must have shape (runs >= 1, {nx}), got (2, {nx + 1})" in text
    assert f"C must have shape (2, {nc}), got (3, {nc})" in text
    assert f"U must have shape (steps >= 1, {nu}), got (5, {nu - 1})" in text
    assert "threads must be an integer >= 1, got 0" in text
    with pytest.raises(ValueError, match="threads") as info:
        lib.run(np.zeros((1, nx)), np.zeros((1, nc)), np.zeros((5, nu)), threads=0)
    assert "X0" not in str(info.value) and "U must" not in str(info.value)
    with pytest.raises(ValueError, match=r"U must have shape \(steps >= 1"):
        lib.run(np.zeros((1, nx)), np.zeros((1, nc)), np.zeros((0, nu)), threads=1)
    # zero runs is a Python-side error (not a C status); a 1-D X0 does not invent a run count for C
    with pytest.raises(ValueError, match=r"X0 must have shape \(runs >= 1"):
        lib.run(np.zeros((0, nx)), np.zeros((0, nc)), np.zeros((5, nu)), threads=1)
    with pytest.raises(ValueError) as info:
        lib.run(np.zeros(nx), np.zeros((1, nc + 1)), np.zeros((5, nu)), threads=True)
    assert f"C must have shape (runs, {nc})" in str(info.value) and "threads" in str(info.value)
    # a numpy integer is an integer
    Y, first_nan = lib.run(np.zeros((2, nx)), np.zeros((2, nc)), np.zeros((3, nu)), threads=np.int64(2))
    assert Y.shape == (2, 3, ny) and first_nan.shape == (2,)


def test_loop_library_with_wrong_sizes(kinematic_loop):
    lib, _ = kinematic_loop
    wrong = (lib.sizes[0] + 1, lib.sizes[1], lib.sizes[2], lib.sizes[3] + 2)
    with pytest.raises(LoopError) as info:
        LoopLibrary(lib.path, wrong)
    assert str(lib.sizes) in str(info.value) and str(wrong) in str(info.value)
    assert lib.path.name in str(info.value)
    assert LoopLibrary(lib.path, lib.sizes).sizes == lib.sizes


# --------------------------------------------------------------------------- 6. engine validation


def test_bad_engine_is_reported_with_the_other_problems():
    with pytest.raises(UsageError) as info:
        S.simulate(scenario="circle", controller="nope", overrides=SHORT, engine="gpu")
    problems = info.value.problems
    assert any("'gpu'" in p and "c, casadi" in p for p in problems), problems
    assert any("'nope'" in p for p in problems), problems
    with pytest.raises(UsageError) as info:
        S.simulate(scenario="circle", controller="nn", overrides=SHORT, engine="gpu", epsilon=-1)
    assert len(info.value.problems) == 2 and "epsilon" in str(info.value)
    with pytest.raises(UsageError) as info:
        S.simulate(scenario="circle", controller="nn", overrides=SHORT, engine="gpu")
    assert info.value.problems == ["unknown engine 'gpu'; valid: c, casadi"]
    with pytest.raises(UsageError) as info:
        S.simulate_batch(scenario="circle", controller="nope", variations=[{}], engine="gpu")
    assert len(info.value.problems) == 2 and "'gpu'" in str(info.value) and "'nope'" in str(info.value)


def test_without_a_compiler(monkeypatch):
    kw = dict(scenario="circle", controller="nn", overrides=SHORT)
    c, v = _both(**kw)  # warm both engines' libraries in this process before compiling is forbidden
    monkeypatch.setenv("NHBOT_NO_COMPILE", "1")
    assert S.default_engine() == "casadi"
    for call in (lambda: S.simulate(engine="c", **kw),
                 lambda: S.simulate_batch(variations=[{}], engine="c", **kw)):
        with pytest.raises(UsageError, match="needs a C compiler") as info:
            call()
        assert len(info.value.problems) == 1
    res = S.simulate(**kw)
    assert res.settings["engine"] == "casadi"
    _assert_same(res, c)
    (b,) = S.simulate_batch(variations=[{}], **kw)
    assert b.settings["engine"] == "casadi"
    _assert_same(b, v)


# --------------------------------------------------------------------------- 7. the loop library cache


def _python(code: str, **env) -> subprocess.CompletedProcess:
    full = {k: v for k, v in os.environ.items() if k != "NHBOT_NO_COMPILE"}
    full.update(PYTHONPATH=str(REPO), **env)
    return subprocess.run([sys.executable, "-c", textwrap.dedent(code)], cwd=REPO, env=full,
                          capture_output=True, text=True, timeout=300)


def _digest(res) -> str:
    return hashlib.sha256(b"".join(np.ascontiguousarray(getattr(res, n)).tobytes() for n in ARRAYS)).hexdigest()


def test_loop_library_is_compiled_once_then_loaded(tmp_path, monkeypatch):
    """A fresh cache compiles the loop library; another process loads it (no SymPy);
    a changed driver source gives another library, rebuilt from the cached step."""
    cache = FunctionCache(tmp_path)
    kw = dict(scenario="circle", controller="ideal-kinematic", overrides=SHORT)
    first = S.simulate(**kw, cache=cache, engine="c")
    stats = first.settings["timing"]["cache"]
    assert (stats["built"], stats["compiled"], stats["loaded"]) == (1, 1, 0), stats
    libs = sorted(tmp_path.glob("*_loop_*.so"))
    assert [p.name for p in libs] == [f"{first.settings['step_function']}_loop_"
                                      f"{steps.content_hash(first.settings['step_key'], cloop.DRIVER_SOURCE)}.so"]
    assert not list(tmp_path.glob("*_k1000_*"))  # the C engine does not build CasADi's block
    _assert_same(first, S.simulate(**kw, engine="casadi"))  # (the default cache's step: the same)

    proc = _python("""
        import hashlib, json, sys
        import numpy as np
        from toolbox.sim.simulate import simulate
        res = simulate(scenario="circle", controller="ideal-kinematic", overrides={"T": 0.5}, engine="c")
        digest = hashlib.sha256(b"".join(np.ascontiguousarray(getattr(res, n)).tobytes()
                                         for n in ("t", "q", "nu", "W", "tau", "reference", "vc"))).hexdigest()
        print(json.dumps({"cache": res.settings["timing"]["cache"], "sympy": "sympy" in sys.modules,
                          "digest": digest, "engine": res.settings["engine"]}))
    """, NHBOT_CACHE=str(tmp_path))
    assert proc.returncode == 0, proc.stderr
    child = json.loads(proc.stdout.strip().splitlines()[-1])
    assert child["engine"] == "c" and child["sympy"] is False
    assert (child["cache"]["built"], child["cache"]["compiled"], child["cache"]["loaded"]) == (0, 0, 1), child
    assert child["digest"] == _digest(first)
    assert sorted(tmp_path.glob("*_loop_*.so")) == libs  # nothing new written

    # a changed driver: another file name, compiled from the cached step (not rebuilt)
    tag = "nhbot test driver tag"
    changed = cloop.DRIVER_SOURCE + f'\nconst char *nhbot_test_tag = "{tag}";\n'
    monkeypatch.setattr(cloop, "DRIVER_SOURCE", changed)
    monkeypatch.setattr(steps, "DRIVER_SOURCE", changed)
    prep = S._prepare(kw["scenario"], kw["controller"], **S._defaults(), overrides=SHORT, cache=cache)
    lib, meta = loop_function(prep.plan, prep.controller, cache)
    assert lib.path not in libs and lib.path.parent == tmp_path
    assert meta["stats"]["compiled"] == 1 and meta["stats"]["built"] == 0 and meta["stats"]["deserialized"] == 1
    assert ctypes.c_char_p.in_dll(ctypes.CDLL(str(lib.path)), "nhbot_test_tag").value == tag.encode()
    with pytest.raises(ValueError):  # the first library was built from the original driver
        ctypes.c_char_p.in_dll(ctypes.CDLL(str(libs[0])), "nhbot_test_tag")
    assert len(list(tmp_path.glob("*_loop_*.so"))) == 2
    _assert_same(S.simulate(**kw, cache=cache, engine="c"), first)


def test_results_do_not_share_their_cache_statistics():
    kw = dict(scenario="circle", controller="kinematic", overrides=SHORT, engine="c")
    a = S.simulate(**kw)
    stats = a.settings["timing"]["cache"]
    stats["probe_from_test_engines"] = 1
    try:
        b = S.simulate(**kw)
        assert "probe_from_test_engines" not in b.settings["timing"]["cache"]
    finally:
        stats.pop("probe_from_test_engines", None)


# --------------------------------------------------------------------------- 8. simulate_batch input errors


def test_batch_reports_every_problem_at_once():
    with pytest.raises(UsageError) as info:
        S.simulate_batch(scenario="circle", controller="nn", variations=[], threads=0, engine="gpu", colour="red")
    problems = info.value.problems
    assert len(problems) == 4, problems
    for part in ("unknown engine 'gpu'", "variations must be a non-empty list", "threads must be an integer >= 1",
                 "unknown option(s) colour"):
        assert sum(part in p for p in problems) == 1, (part, problems)

    with pytest.raises(UsageError) as info:
        S.simulate_batch(scenario="circle", controller="nn", overrides=SHORT,
                         variations=[{}, 3, {"gains.k1": -2}, {"initial.x": "a"}], threads=0)
    problems = info.value.problems
    assert len(problems) == 4, problems
    assert "threads must be an integer >= 1, got 0" in problems
    assert any(p.startswith("variation 1:") and "mapping" in p for p in problems)
    assert any(p.startswith("variation 2:") and "gains.k1" in p for p in problems)
    assert any(p.startswith("variation 3:") and "initial.x" in p for p in problems)

    for bad in ({"initial.x": 1.0}, "initial.x", None):  # not a list of mappings
        with pytest.raises(UsageError, match="variations must be a non-empty list"):
            S.simulate_batch(scenario="circle", controller="nn", variations=bad)
    for threads in (True, 2.0, -1):
        with pytest.raises(UsageError, match="threads must be an integer"):
            S.simulate_batch(scenario="circle", controller="nn", overrides=SHORT, variations=[{}], threads=threads)


def test_batch_reports_an_unknown_option_with_the_variations_problems():
    with pytest.raises(UsageError) as info:
        S.simulate_batch(scenario="circle", controller="nn", overrides=SHORT,
                         variations=[{}, 3, {"gains.k1": -2}], threads=0, colour="red")
    text = str(info.value)
    for part in ("colour", "threads", "variation 1", "variation 2"):
        assert part in text, part
