"""Metrics against hand computation on small synthetic results; the result object
(derived signals, table, npz round trip, validation)."""
import json
import math

import numpy as np
import pytest
from numpy.testing import assert_allclose

from toolbox.analysis.metrics import (
    METRIC_NAMES,
    compute_metrics,
    diverged,
    diverged_at,
    final_position_error,
    iae_position,
    is_complete,
    max_position_error_after_event,
    peak_wheel_speed,
    rms_wheel_torque,
    torque_variation_rate,
    weights_final,
)
from toolbox.sim.result import ResultError, SimulationResult, wrap_angle

N, DT = 10, 0.1
T_GRID = np.arange(N + 1) * DT  # 0.0 .. 1.0


def make_result(*, error=None, tau=None, W=None, events=(), q=None, **kw):
    """The reference runs along the x axis at 1 m/s; the robot is beside it, offset by
    ``error(t)`` in y, so the position error is exactly |error(t)|."""
    t = T_GRID
    ref = np.zeros((N + 1, 7))
    ref[:, 0] = t
    ref[:, 3] = 1.0
    e = np.zeros_like(t) if error is None else error(t)
    if q is None:
        q = np.column_stack([t, e, np.zeros_like(t)])
    nu = np.tile([1.0, 0.0], (N + 1, 1))
    return SimulationResult(
        scenario="synthetic", controller="none", t=t, q=q, nu=nu,
        W=np.tile([1.0, 2.0, 3.0], (N + 1, 1)) if W is None else W,
        tau=np.zeros((N, 2)) if tau is None else tau,
        reference=ref, vc=nu.copy(), events=events, **kw)


# --------------------------------------------------------------------------- metrics


def test_position_error_metrics_for_a_linear_error():
    res = make_result(error=lambda t: 2.0 - t, events=((0.6, "friction step"),))
    assert_allclose(res.position_error, 2.0 - T_GRID, atol=1e-15)
    assert_allclose(final_position_error(res), 1.0, atol=1e-15)
    # trapezoid rule is exact for a linear function: int_0^1 (2 - t) dt = 1.5
    assert_allclose(iae_position(res), 1.5, rtol=1e-14)
    # max over t >= 0.6 (0.6 is a grid point, 6 * 0.1 in floating point)
    assert_allclose(max_position_error_after_event(res), 1.4, rtol=1e-14)


def test_iae_uses_trapezoid_on_the_grid():
    # |t - 0.55| has its kink between grid points: the trapezoid value, not the exact integral
    res = make_result(error=lambda t: t - 0.55)
    e = np.abs(T_GRID - 0.55)
    expected = sum(0.5 * (e[k] + e[k + 1]) * DT for k in range(N))
    assert_allclose(iae_position(res), expected, rtol=1e-14)
    assert abs(expected - (0.55**2 + 0.45**2) / 2) > 1e-4


def test_no_event_gives_none():
    res = make_result(error=lambda t: t)
    assert max_position_error_after_event(res) is None
    assert res.event_time is None


def test_rms_wheel_torque():
    res = make_result(tau=np.tile([3.0, 4.0], (N, 1)))
    assert_allclose(rms_wheel_torque(res), math.sqrt((9 + 16) / 2), rtol=1e-15)
    k = np.arange(N, dtype=float)
    res = make_result(tau=np.column_stack([k, -k]))
    assert_allclose(rms_wheel_torque(res), math.sqrt(np.mean(k**2)), rtol=1e-15)


def test_torque_variation_rate_over_second_half():
    k = np.arange(N, dtype=float)
    tau = np.column_stack([k, -2 * k])
    tau[:5] = [[100.0, -50.0], [0, 7], [3, 3], [9, 1], [-4, 2]]  # first half: ignored
    res = make_result(tau=tau)
    # steps 5..9 start at t >= 0.5; 4 differences of |1| + |-2|; they cover t = 0.5 .. 1.0
    assert_allclose(torque_variation_rate(res), 4 * 3 / 0.5, rtol=1e-14)
    assert torque_variation_rate(make_result(tau=np.tile([1.0, -1.0], (N, 1)))) == 0.0
    # alternating torques (chattering)
    alt = np.where(np.arange(N) % 2 == 0, 1.0, -1.0)
    res = make_result(tau=np.column_stack([alt, np.zeros(N)]))
    assert_allclose(torque_variation_rate(res), 4 * 2 / 0.5, rtol=1e-14)


def test_weights_final_and_no_weights():
    W = np.column_stack([T_GRID, 2 * T_GRID, -T_GRID])
    assert weights_final(make_result(W=W)) == [1.0, 2.0, -1.0]
    none = make_result(W=np.zeros((N + 1, 0)))
    assert none.n_weights == 0
    assert weights_final(none) == []


def test_compute_metrics_keys_and_json():
    res = make_result(error=lambda t: 2.0 - t, tau=np.tile([3.0, 4.0], (N, 1)), events=((0.6, "x"),))
    m = compute_metrics(res)
    assert tuple(m) == METRIC_NAMES
    assert json.loads(json.dumps(m)) == m
    assert m["diverged"] is False and m["diverged_at"] is None
    assert m["weights_final"] == [1.0, 2.0, 3.0]
    assert all(isinstance(m[k], float) for k in
               ("final_position_error", "iae_position", "max_position_error_after_event",
                "rms_wheel_torque", "torque_variation_rate"))


def test_diverged_run_has_undefined_metrics():
    q = np.column_stack([T_GRID, np.zeros(N + 1), np.zeros(N + 1)])
    q[7:] = np.nan
    res = make_result(q=q, success=False, message="state not finite")
    assert diverged(res) is True
    assert_allclose(diverged_at(res), 0.7)
    assert not is_complete(res)
    m = compute_metrics(res)
    assert m["diverged"] is True and m["diverged_at"] == pytest.approx(0.7)
    for key in METRIC_NAMES:
        if key not in ("diverged", "diverged_at"):
            assert m[key] is None, key
    json.dumps(m)
    # a non-finite torque of step 3 (from t_3 to t_4) diverges at t_4, the first sample it
    # acts on (the simulator's rule: toolbox.sim.result); the simulator's own flag wins when earlier
    tau = np.zeros((N, 2))
    tau[3, 1] = np.inf
    assert_allclose(diverged_at(make_result(tau=tau)), 0.4)
    assert_allclose(diverged_at(make_result(tau=tau, diverged_at=0.15)), 0.15)
    # finite data but flagged by the simulator (e.g. error beyond a bound)
    flagged = make_result(diverged_at=0.5)
    assert diverged(flagged) and compute_metrics(flagged)["iae_position"] is None


def test_failed_run_without_divergence():
    res = make_result(success=False, message="integrator gave up")
    assert not diverged(res)
    m = compute_metrics(res)
    assert m["diverged"] is False and m["final_position_error"] is None


# --------------------------------------------------------------------------- result object


def test_tracking_error_frame():
    t = T_GRID
    q = np.column_stack([np.zeros(N + 1), np.zeros(N + 1), np.full(N + 1, math.pi / 2)])
    res = make_result(q=q)
    ref = res.reference  # x_r = t, y_r = 0, theta_r = 0
    e = res.tracking_error_frame
    # robot facing +y: a reference ahead in x is to its right (e2 < 0)
    assert_allclose(e[:, 0], 0.0, atol=1e-15)
    assert_allclose(e[:, 1], -t, atol=1e-15)
    assert_allclose(e[:, 2], -math.pi / 2)
    assert_allclose(res.position_error, np.hypot(ref[:, 0], ref[:, 1]))


def test_e3_is_wrapped():
    assert_allclose(wrap_angle([2 * math.pi + 0.1, -math.pi, math.pi, -3 * math.pi / 2, 7.0]),
                    [0.1, math.pi, math.pi, math.pi / 2, 7.0 - 2 * math.pi], atol=1e-14)
    q = np.column_stack([T_GRID, np.zeros(N + 1), np.full(N + 1, -4 * math.pi + 0.2)])
    e3 = make_result(q=q).tracking_error_frame[:, 2]
    assert_allclose(e3, -0.2, atol=1e-12)
    assert np.all((e3 > -math.pi) & (e3 <= math.pi))


def test_velocity_error():
    res = make_result()
    assert_allclose(res.velocity_error, 0.0)


def test_table_columns():
    L = np.linspace(1, 0, N + 1)
    res = make_result(tau=np.tile([3.0, 4.0], (N, 1)),
                      extras={"L": L, "L_dot": np.diff(L) / DT, "e_c": np.ones((N + 1, 2))})
    tab = res.table()
    assert all(col.shape == (N + 1,) for col in tab.values())
    for name in ("t", "x", "y", "theta", "v", "omega", "x_r", "omegadot_r", "vc_v", "vc_omega",
                 "tau_r", "tau_l", "e1", "e2", "e3", "position_error", "W1", "W2", "W3",
                 "L", "L_dot", "e_c_1", "e_c_2"):
        assert name in tab, name
    assert tab["tau_r"][0] == 3.0 and np.isnan(tab["tau_r"][-1])
    assert np.isnan(tab["L_dot"][-1])


def test_npz_round_trip(tmp_path):
    res = make_result(error=lambda t: 2.0 - t, tau=np.tile([3.0, 4.0], (N, 1)),
                      events=((0.6, "friction step"),), extras={"L": np.ones(N + 1), "L_dot": np.zeros(N)},
                      settings={"dt": 0.1, "gains": {"k1": np.float64(1.0), "K4": np.array([18.0, 18.0])}},
                      message="ok", diverged_at=None)
    path = res.to_npz(tmp_path / "run.npz")
    back = SimulationResult.from_npz(path)
    for name in ("t", "q", "nu", "W", "tau", "reference", "vc"):
        assert np.array_equal(getattr(back, name), getattr(res, name)), name
    assert set(back.extras) == {"L", "L_dot"}
    assert np.array_equal(back.extras["L_dot"], res.extras["L_dot"])
    assert back.events == ((0.6, "friction step"),)
    assert back.settings == {"dt": 0.1, "gains": {"k1": 1.0, "K4": [18.0, 18.0]}}
    assert (back.scenario, back.controller, back.success, back.message, back.diverged_at) == \
        ("synthetic", "none", True, "ok", None)
    assert compute_metrics(back) == compute_metrics(res)
    # a diverged run with NaNs survives too
    q = res.q.copy()
    q[5:] = np.nan
    bad = make_result(q=q, success=False, diverged_at=0.5)
    back = SimulationResult.from_npz(bad.to_npz(tmp_path / "bad.npz"))
    assert back.diverged_at == 0.5 and np.isnan(back.q[-1, 0]) and not back.success


def test_arrays_are_read_only():
    res = make_result()
    with pytest.raises(ValueError):
        res.q[0, 0] = 1.0


def test_result_validation_lists_every_problem():
    good = make_result()
    with pytest.raises(ResultError) as exc:
        SimulationResult(scenario="s", controller="c", t=good.t, q=good.q[:, :2], nu=good.nu,
                         W=good.W[:-1], tau=good.tau[:-1], reference=good.reference, vc=good.vc,
                         diverged_at=float("nan"))
    msg = str(exc.value)
    assert "q must have shape (11, 3)" in msg
    assert "tau must have shape (10, 2)" in msg
    assert "W must have shape (11, p)" in msg
    assert "diverged_at" in msg
    assert len(exc.value.problems) == 4
    with pytest.raises(ResultError, match="strictly increasing"):
        SimulationResult(scenario="s", controller="c", t=good.t[::-1], q=good.q, nu=good.nu, W=good.W,
                         tau=good.tau, reference=good.reference, vc=good.vc)


# --------------------------------------------------------------------------- the quick finiteness check


def _views_of_one_base(bad_row=None, bad_col=None, value=np.nan, big=False):
    """A result whose arrays are views of one (N+1, 13) block, as the simulator's are:
    q 0:3, nu 3:5, W 5:8, vc 8:10, tau 10:12 (rows 0..N-1), column 12 unused."""
    base = np.zeros((N + 1, 13))
    base[:, 0] = T_GRID
    base[:, 3] = base[:, 8] = 1.0
    if big:
        base[:, 5] = 1e308  # finite entries whose sum overflows
    if bad_row is not None:
        base[bad_row, bad_col] = value
    base.setflags(write=False)  # read-only views are kept as they are (not copied)
    ref = np.zeros((N + 1, 7))
    ref[:, 0] = T_GRID
    ref[:, 3] = 1.0
    res = SimulationResult(scenario="synthetic", controller="none", t=T_GRID, q=base[:, 0:3], nu=base[:, 3:5],
                           W=base[:, 5:8], tau=base[:N, 10:12], reference=ref, vc=base[:, 8:10])
    from toolbox.analysis.metrics import _root

    assert {id(_root(a)) for a in (res.q, res.nu, res.W, res.vc, res.tau)} == {id(base)}  # the one-block case
    return res


@pytest.mark.parametrize("row,col,expected", [
    (None, None, None),   # all finite
    (6, 1, 0.6),          # q
    (4, 6, 0.4),          # W
    (2, 11, 0.3),         # tau of step 2 acts from t_2 to t_3: diverges at t_3
    (N, 10, None),        # tau's row N is not a step (outside the result's tau)
    (5, 12, None),        # a column of the block that no signal uses
])
def test_divergence_of_views_of_one_block(row, col, expected):
    res = _views_of_one_base(row, col)
    m = compute_metrics(res)
    if expected is None:
        assert m["diverged"] is False and m["diverged_at"] is None and m["iae_position"] == 0.0
    else:
        assert m["diverged"] is True and m["diverged_at"] == pytest.approx(expected)
        assert m["iae_position"] is None


def test_huge_finite_values_are_not_divergence():
    m = compute_metrics(_views_of_one_base(big=True))
    assert m["diverged"] is False and m["weights_final"] == [1e308, 0.0, 0.0]


def test_compute_metrics_equals_the_metric_functions_on_simulator_results():
    from toolbox.sim.simulate import simulate

    fns = {"final_position_error": final_position_error, "iae_position": iae_position,
           "max_position_error_after_event": max_position_error_after_event, "rms_wheel_torque": rms_wheel_torque,
           "torque_variation_rate": torque_variation_rate, "peak_wheel_speed": peak_wheel_speed,
           "diverged": diverged, "diverged_at": diverged_at, "weights_final": weights_final}
    for over in ({}, {"params.m": 1e-4, "params.I": 1e-4}):  # a complete run, and one that diverges (K4/m: RK4 unstable)
        res = simulate(scenario="ellipse", controller="nn", overrides={"T": 2.0, "payload.time": 1.0, **over})
        m = compute_metrics(res)
        assert m == {k: f(res) for k, f in fns.items()}
    assert m["diverged"] is True


def test_compute_metrics_batch_equals_one_by_one():
    from toolbox.analysis.metrics import compute_metrics_batch
    from toolbox.sim.simulate import simulate_batch

    results = simulate_batch(scenario="ellipse", controller="nn", overrides={"T": 1.5, "payload.time": 1.0},
                             variations=[{}, {"params.m": 12.0}, {"params.m": 1e-4, "params.I": 1e-4}], threads=2)
    one_by_one = [compute_metrics(r) for r in results]
    assert compute_metrics_batch(results, threads=2) == one_by_one
    assert compute_metrics_batch(results, threads=1) == one_by_one
    assert compute_metrics_batch(results, threads=2, backend="numpy") == [compute_metrics(r, backend="numpy")
                                                                          for r in results]
    assert one_by_one[2]["diverged"] is True and one_by_one[0]["diverged"] is False
    assert compute_metrics_batch([], threads=2) == []
    for bad in (0, -1, 1.5, True):
        with pytest.raises(ValueError, match="threads"):
            compute_metrics_batch(results, threads=bad)
    with pytest.raises(ValueError, match="backend"):
        compute_metrics_batch(results, backend="fortran")
