"""The Fig. 2 interconnection (python-control) against the toolbox's own simulator."""
from __future__ import annotations

import warnings

import numpy as np
import pytest
from numpy.testing import assert_allclose

from toolbox.analysis import iosys
from toolbox.errors import UsageError
from toolbox.model.scenario import load_scenario
from toolbox.sim.simulate import simulate

# Tolerances.  The simulator is fixed-step RK4 with dt = 1e-3 (local error ~ dt^5); the I/O
# model runs solve_ivp RK45 at rtol = 1e-8, atol = 1e-10.  On the smooth (tanh) variant the two
# agree to ~1e-8 over these horizons; we allow 1e-6 on states.  The simulator's torque is the
# RK4-weighted mean over each step, compared with the trapezoid mean of the I/O torque at the
# step ends (agreement O(dt^2 |tau''|), ~3e-6 here): 1e-4.
STATE_ATOL = 1e-6
TORQUE_ATOL = 1e-4


def _columns(resp, names):
    labels = resp.output_labels
    return np.column_stack([resp.outputs[labels.index(n)] for n in names])


@pytest.fixture(scope="module")
def circle_runs():
    sc = load_scenario("circle").with_overrides({"T": 3.0})  # the first 3 s of the circle
    with warnings.catch_warnings():
        warnings.simplefilter("error")  # no unused-signal warnings from interconnect
        resp = iosys.simulate_iosys(sc, "nn", robust="tanh", epsilon=0.05, rtol=1e-8, atol=1e-10)
    res = simulate(scenario=sc, controller="nn", robust="tanh", epsilon=0.05)
    return resp, res


def test_interconnection_signals():
    sys_ = iosys.closed_loop("circle", "nn", robust="tanh")
    assert sys_.ninputs == 0
    assert sys_.output_labels == ["x", "y", "theta", "v", "omega", "tau_r", "tau_l", "e1", "e2", "e3",
                                  "v_c", "omega_c"]
    assert sorted(sys_.state_labels) == sorted(["robot_x", "robot_y", "robot_theta", "robot_v", "robot_omega",
                                                "torque_W1", "torque_W2", "torque_W3"])
    names = [s.name for s in sys_.syslist]
    assert names == ["reference", "kinematic", "torque", "robot", "friction"]
    kin = sys_.syslist[1]
    assert kin.output_labels == ["e1", "e2", "e3", "v_c", "omega_c", "vdot_c", "omegadot_c"]


def test_circle_matches_the_simulator(circle_runs):
    resp, res = circle_runs
    assert_allclose(resp.time, res.t, rtol=0, atol=1e-12)
    assert_allclose(_columns(resp, ["x", "y", "theta"]), res.q, atol=STATE_ATOL, rtol=0)
    assert_allclose(_columns(resp, ["v", "omega"]), res.nu, atol=STATE_ATOL, rtol=0)
    assert_allclose(_columns(resp, ["v_c", "omega_c"]), res.vc, atol=STATE_ATOL, rtol=0)
    W = np.column_stack([resp.states[resp.state_labels.index(f"torque_W{i}")] for i in (1, 2, 3)])
    assert np.abs(res.W).max() > 1e-2  # the weights did learn something
    assert_allclose(W, res.W, atol=STATE_ATOL, rtol=0)
    tau = _columns(resp, ["tau_r", "tau_l"])
    assert_allclose(0.5 * (tau[:-1] + tau[1:]), res.tau, atol=TORQUE_ATOL, rtol=0)
    assert_allclose(_columns(resp, ["e1", "e2", "e3"]), res.tracking_error_frame, atol=STATE_ATOL, rtol=0)


def test_kinematic_robot_matches_the_simulator():
    sc = load_scenario("ellipse").with_overrides({"T": 1.0, "payload": None})
    resp = iosys.simulate_iosys(sc, "ideal-kinematic", rtol=1e-9, atol=1e-11)
    res = simulate(scenario=sc, controller="ideal-kinematic")
    assert_allclose(_columns(resp, ["x", "y", "theta"]), res.q, atol=STATE_ATOL, rtol=0)


def test_bad_input():
    with pytest.raises(UsageError) as exc:
        iosys.closed_loop("circle", "pid", robust="smooth", epsilon=-1.0, plant="rigid")
    text = str(exc.value)
    for word in ("unknown controller", "unknown robust", "epsilon", "unknown plant"):
        assert word in text
    noisy = load_scenario("circle").with_overrides({"noise": {"std_pose": 0.01}})
    with pytest.raises(UsageError, match="noise"):
        iosys.closed_loop(noisy, "nn")


def test_fierro_lewis_matches_the_simulator():
    """fierro-lewis (n_h = 3, a seeded V(0)): the torque block's 9 n_h weight states and the law's
    settings input are sized as the simulator lays them out; same tolerances as nn (measured on
    the first second of the circle: pose 8e-10, weights 1.5e-8, while the weights move by ~0.8)."""
    n_h = 3
    sc = load_scenario("circle").with_overrides({"T": 1.0, "fierro_lewis.n_h": n_h, "fierro_lewis.V0_seed": 3,
                                                 "fierro_lewis.F": 15.0})
    sys_ = iosys.closed_loop("line", "fierro-lewis")  # the defaults (n_h = 10): 90 weight states
    assert sum(label.startswith("torque_W") for label in sys_.state_labels) == 90
    with warnings.catch_warnings():
        warnings.simplefilter("error")
        resp = iosys.simulate_iosys(sc, "fierro-lewis", rtol=1e-8, atol=1e-10)
    res = simulate(scenario=sc, controller="fierro-lewis")
    names = [f"torque_W{i + 1}" for i in range(9 * n_h)]
    W = np.column_stack([resp.states[resp.state_labels.index(n)] for n in names])
    # W(0) = 0 (2 n_h entries), V(0) = NumPy's seeded uniform draw, row-major (7 x n_h)
    V0 = np.random.default_rng(3).uniform(-1.0, 1.0, size=(7, n_h))
    assert_allclose(W[0], np.concatenate([np.zeros(2 * n_h), V0.reshape(-1)]), rtol=0, atol=0)
    assert np.abs(res.W - res.W[0]).max() > 0.1  # the weights do move
    assert_allclose(W, res.W, atol=STATE_ATOL, rtol=0)
    assert_allclose(_columns(resp, ["x", "y", "theta"]), res.q, atol=STATE_ATOL, rtol=0)
    assert_allclose(_columns(resp, ["v", "omega"]), res.nu, atol=STATE_ATOL, rtol=0)
    tau = _columns(resp, ["tau_r", "tau_l"])
    assert_allclose(0.5 * (tau[:-1] + tau[1:]), res.tau, atol=TORQUE_ATOL, rtol=0)


@pytest.mark.parametrize("controller", ["nmpc", "nmpc-rti", "nmpc-oracle"])
def test_solver_engine_controllers_are_refused_with_the_reason(controller):
    for build in (lambda: iosys.closed_loop("circle", controller),
                  lambda: iosys.initial_state("circle", controller),
                  lambda: iosys.torque_block(controller, gains=load_scenario("circle").gains,
                                             params=load_scenario("circle").params)):
        with pytest.raises(UsageError) as exc:
            build()
        text = str(exc.value)
        assert f"controller {controller!r}" in text and "optimal control problem" in text
        assert "no closed-form law" in text and "toolbox.simulate" in text
