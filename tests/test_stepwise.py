"""The step-wise controllers (:mod:`toolbox.sim.stepwise`): ``ctl.step`` in a plain loop around a plant
reproduces ``simulate()`` with the same control period.

Two plants close the loop here, outside the simulator's engines:

* :class:`SimulatorPlant`: the simulator's own plant arithmetic, one ``dt`` per call (the compiled
  zero-order-hold step whose held torque the loop sets, as :mod:`toolbox.sim.nmpc` drives it):
  the loop must then give ``simulate(control_period=Tc)``'s trajectory *bit for bit*;
* :class:`NumpyPlant`: an independent plant, RK4 in NumPy over the derivation's reduced dynamics
  through ``sympy.lambdify`` (no CasADi), friction (39) and the payload drop on step boundaries:
  equal to the simulator to round-off (1e-12).
"""
from __future__ import annotations

import dataclasses
import math

import numpy as np
import pytest

import toolbox
from toolbox.errors import UsageError
from toolbox.model.controllers import CONTROLLERS
from toolbox.sim import simulate as S
from toolbox.sim.integrator import call_buffered, layout
from toolbox.sim.nmpc import plant_plan, segment_function

#: the three scenarios shortened to 1 s, their events moved inside the run
SCENARIOS = {"line": {"T": 1.0, "friction.step.time": 0.5}, "circle": {"T": 1.0},
             "ellipse": {"T": 1.0, "payload.time": 0.5}}
STEP_CONTROLLERS = [n for n, c in CONTROLLERS.items() if c.engine == "step"]
SOLVER_CONTROLLERS = [n for n, c in CONTROLLERS.items() if c.engine == "solver"]
PIONEER = "examples/robots/pioneer.py:robot"


class SimulatorPlant:
    """The simulator's plant of a run: ``measure()`` -> (q, nu) at the current step, ``advance(u)``
    integrates one ``dt`` with ``u`` held and records the step's output row."""

    def __init__(self, scenario, controller, *, overrides, **options):
        prep = S._prepare(scenario, controller, overrides=overrides, **options)
        self.pplan = plant_plan(prep.plan)
        self.lay = layout(self.pplan, prep.options.cinfo, prep.options.pinfo)
        bare = dataclasses.replace(prep, plan=self.pplan, fierro_lewis=None, controller=CONTROLLERS["kinematic"],
                                   settings=dataclasses.replace(prep.settings, W0=()))
        self.x, self.c = S._constants(bare, self.lay)
        self.U = S._stream(prep.scenario, 1)
        self.noise = self.U[:, S._u("noise")].copy()
        self.U[:, S._u("sample")] = 0.0  # the plant step's own law is never sampled
        self.seg = segment_function(self.pplan, 1)
        self.t = prep.scenario.time_grid()
        self.n = prep.scenario.n_steps + 1
        self.Y = np.full((self.n, self.lay.size("y")), np.nan)
        self.k = 0

    def measure(self) -> tuple[np.ndarray, np.ndarray]:
        _, y = call_buffered(self.seg, [self.x, self.c, self.U[self.k]])
        y = y.ravel()
        return y[self.lay.sl("y", "q")], y[self.lay.sl("y", "nu")]

    def advance(self, u, vc) -> None:
        x = self.x.copy()
        x[self.lay.sl("x", "u_hold")] = u
        x[self.lay.sl("x", "vc_hold")] = vc
        x_next, y = call_buffered(self.seg, [x, self.c, self.U[self.k]])
        self.Y[self.k] = y.ravel()
        self.x = x_next.ravel()
        self.k += 1

    def col(self, name):
        return self.Y[:, self.lay.sl("y", name)]


def closed_loop(ctl, plant, *, noisy: bool = False) -> dict:
    """``ctl.step`` every ``ctl.control_period`` around ``plant``: the plant's rows, and the
    controller's state at each control instant."""
    H = round(ctl.control_period / ctl.dt)
    assert abs(H * ctl.dt - ctl.control_period) < 1e-15
    ctl.reset()
    W, vc, rows = [], [], []
    u = v = None
    for k in range(plant.n):
        if k % H == 0:
            q, nu = plant.measure()
            if noisy:  # the measurement noise of the scenario, as the simulator adds it
                q = q.copy()
                q[:3] += plant.noise[k, :3]
                nu = nu + plant.noise[k, 3:]
            u = ctl.step(plant.t[k], q, nu)
            st = ctl.state
            W.append(st.W)
            v = st.vc
            vc.append(v)
            rows.append(k)
        plant.advance(u, v)
    return {"rows": np.array(rows), "W": np.array(W), "vc": np.array(vc)}


def _assert_same_run(res, plant, loop, *, W: bool = True):
    """The plant's trajectory and the controller's states against ``simulate()``'s result, exactly."""
    np.testing.assert_array_equal(plant.col("q")[:, :3], res.q)
    np.testing.assert_array_equal(plant.col("nu"), res.nu)
    np.testing.assert_array_equal(plant.col("tau")[:-1], res.tau)
    rows = loop["rows"]
    np.testing.assert_array_equal(loop["vc"], res.vc[rows])
    if W:
        np.testing.assert_array_equal(loop["W"], res.W[rows])
    assert res.success


def _run_both(controller, scenario, period, model=None, **options):
    over = SCENARIOS[scenario]
    models = {} if model is None else {"controller_model": model, "plant_model": model}
    ctl = toolbox.make_controller(controller, scenario=scenario, overrides=over, control_period=period,
                                  **({} if model is None else {"model": model}), **options)
    res = toolbox.simulate(scenario=scenario, controller=controller, overrides=over, control_period=period,
                           **models, **options)
    plant = SimulatorPlant(scenario, controller, overrides=over, control_period=period, **models, **options)
    return ctl, res, plant


# --------------------------------------------------------------------------- bit for bit


@pytest.mark.parametrize("scenario", list(SCENARIOS))
@pytest.mark.parametrize("controller", STEP_CONTROLLERS)
def test_step_around_the_simulators_plant_is_simulate_bit_for_bit(controller, scenario):
    ctl, res, plant = _run_both(controller, scenario, 0.01)
    assert ctl.control_period == 0.01 and res.settings["control_period"] == 0.01
    loop = closed_loop(ctl, plant)
    _assert_same_run(res, plant, loop)
    if ctl.n_weights:  # the weights moved (a test of a frozen W would pass trivially)
        assert np.max(np.abs(loop["W"][-1] - loop["W"][0])) > 1e-3


def test_the_run_of_a_period_of_one_step_is_simulate_with_that_hold():
    ctl, res, plant = _run_both("nn", "ellipse", 1e-3)
    _assert_same_run(res, plant, closed_loop(ctl, plant))


def test_saturation_and_measurement_noise_are_the_simulators():
    over = {**SCENARIOS["circle"], "noise.std_pose": 0.01, "noise.std_velocity": 0.02, "noise.seed": 7}
    kw = dict(overrides=over, control_period=0.01, torque_limit=0.4)
    ctl = toolbox.make_controller("nn", scenario="circle", **kw)
    res = toolbox.simulate(scenario="circle", controller="nn", **kw)
    plant = SimulatorPlant("circle", "nn", **kw)
    loop = closed_loop(ctl, plant, noisy=True)
    _assert_same_run(res, plant, loop)
    assert np.max(np.abs(res.tau)) == 0.4  # the limit was reached


@pytest.mark.parametrize("controller", ["nn", "computed-torque", "kinematic", "fierro-lewis"])
def test_a_user_model_bit_for_bit(controller):
    ctl, res, plant = _run_both(controller, "circle", 0.01, model=PIONEER)
    assert ctl.nq == 5  # the pioneer's pose and its two wheel angles
    _assert_same_run(res, plant, closed_loop(ctl, plant))


@pytest.mark.parametrize("scenario", list(SCENARIOS))
@pytest.mark.parametrize("controller", SOLVER_CONTROLLERS)
def test_nmpc_step_is_the_nmpc_loop_bit_for_bit(controller, scenario):
    over = {**SCENARIOS[scenario], "T": 0.5}
    if scenario == "line":
        over["friction.step.time"] = 0.25
    if scenario == "ellipse":
        over["payload.time"] = 0.25
    ctl = toolbox.make_controller(controller, scenario=scenario, overrides=over)
    res = toolbox.simulate(scenario=scenario, controller=controller, overrides=over)
    assert ctl.control_period == res.settings["control_period"] == 0.05  # the [nmpc] table's default
    plant = SimulatorPlant(scenario, controller, overrides=over)
    loop = closed_loop(ctl, plant)
    _assert_same_run(res, plant, loop, W=False)
    stats = ctl.solves
    assert len(stats) == res.solver["n_solves"] == len(loop["rows"])
    np.testing.assert_array_equal([s.iterations for s in stats], res.solver["iterations"])
    np.testing.assert_array_equal([s.success for s in stats], res.solver["success"])
    assert [s.fallback for s in stats] == res.solver["fallback"]
    assert ctl.last_solve is stats[-1] and ctl.last_solve.solve_time > 0
    assert ctl.state.warm_start.w.shape == (ctl.ocp.n_w,)


# --------------------------------------------------------------------------- an independent plant


class NumpyPlant:
    """The paper model's reduced dynamics from the derivation through ``sympy.lambdify`` (NumPy),
    RK4 with the torque held over each ``dt``, Coulomb friction (39) ``levels sign(nu)`` at every
    stage, the friction step and the payload drop at step boundaries."""

    def __init__(self, scenario, overrides):
        import sympy as sp

        from toolbox.codegen import functions as F

        scn = toolbox.load_scenario(scenario).with_overrides(overrides)
        ins, outs = F.expressions("paper", "plant")
        assert [n for n, _ in ins] == ["q", "nu", "tau", "params", "taud"]
        outs = dict(outs)
        self.f = sp.lambdify([list(s) for _, s in ins], [outs["qdot"], outs["nudot"]], modules="numpy", cse=True)
        names = F.model_info("paper").parameters
        p = scn.params
        self.p0 = np.array([{"m": p.m, "I": p.I, "d": p.d, "R": p.R, "r": p.r}[n] for n in names])
        self.p1 = self.p0.copy()
        self.k_pay = math.inf
        if scn.payload is not None:
            self.p1[names.index("m")], self.p1[names.index("I")] = scn.payload.m, scn.payload.I
            self.k_pay = scn.step_index(scn.payload.time)
        fr = scn.friction
        self.f0 = np.array([fr.f1, fr.f2]) if fr is not None else np.zeros(2)
        self.f_step = fr.step.value if fr is not None and fr.step is not None else 0.0
        self.k_fr = scn.step_index(fr.step.time) if fr is not None and fr.step is not None else math.inf
        init = scn.initial
        self.x = np.array([init.x, init.y, init.theta, init.v, init.omega])
        self.dt, self.n, self.t = scn.dt, scn.n_steps + 1, scn.time_grid()

    def rhs(self, x, tau, p, levels):
        qdot, nudot = self.f(x[:3], x[3:], tau, p, levels * np.sign(x[3:]))
        return np.concatenate([np.ravel(qdot), np.ravel(nudot)])

    def run(self, ctl) -> np.ndarray:
        H = round(ctl.control_period / self.dt)
        ctl.reset()
        X = np.empty((self.n, 5))
        h = self.dt
        x = self.x
        for k in range(self.n):
            X[k] = x
            if k % H == 0:
                tau = ctl.step(self.t[k], x[:3], x[3:])
            p = self.p1 if k >= self.k_pay else self.p0
            lev = self.f0 + (self.f_step if k >= self.k_fr else 0.0)
            k1 = self.rhs(x, tau, p, lev)
            k2 = self.rhs(x + h / 2 * k1, tau, p, lev)
            k3 = self.rhs(x + h / 2 * k2, tau, p, lev)
            k4 = self.rhs(x + h * k3, tau, p, lev)
            x = x + h / 6 * (k1 + 2 * k2 + 2 * k3 + k4)
        return X


@pytest.mark.parametrize("scenario", list(SCENARIOS))
@pytest.mark.parametrize("controller", ["nn", "computed-torque", "kinematic", "fierro-lewis"])
def test_step_around_an_independent_numpy_plant_is_simulate_to_round_off(controller, scenario):
    over = SCENARIOS[scenario]
    ctl = toolbox.make_controller(controller, scenario=scenario, overrides=over, control_period=0.01)
    res = toolbox.simulate(scenario=scenario, controller=controller, overrides=over, control_period=0.01)
    X = NumpyPlant(scenario, over).run(ctl)
    ours = np.column_stack([res.q, res.nu])
    assert np.max(np.abs(X - ours)) < 1e-12
    assert np.max(np.abs(X[-1] - X[0])) > 0.1  # the robot moved
    np.testing.assert_allclose(ctl.state.W, res.W[-1], rtol=0, atol=1e-12)


# --------------------------------------------------------------------------- continuous control


def test_continuous_simulate_is_the_limit_of_the_sampled_controller():
    """``simulate()`` without a hold evaluates the law at every RK4 stage; a step-wise controller at
    the finest period dt is its zero-order-hold approximation: first order in dt."""
    errors = []
    for dt in (1e-3, 5e-4, 2.5e-4):
        over = {**SCENARIOS["circle"], "dt": dt}
        ctl = toolbox.make_controller("nn", scenario="circle", overrides=over)
        assert ctl.control_period == dt  # the default period: the scenario's dt
        cont = toolbox.simulate(scenario="circle", controller="nn", overrides=over)
        held = toolbox.simulate(scenario="circle", controller="nn", overrides=over, control_period=dt)
        plant = SimulatorPlant("circle", "nn", overrides=over, control_period=dt)
        _assert_same_run(held, plant, closed_loop(ctl, plant))  # the sampled loop is the held simulation
        errors.append(np.max(np.abs(plant.col("q")[:, :3] - cont.q)))
    assert 0 < errors[-1] < errors[1] < errors[0] < 1e-3
    ratios = [errors[0] / errors[1], errors[1] / errors[2]]
    assert all(1.6 < r < 2.6 for r in ratios), (errors, ratios)  # measured 2.00, 2.39


# --------------------------------------------------------------------------- the interface


def test_step_samples_off_grid_times_and_integrates_the_weights_over_any_interval():
    ctl = toolbox.make_controller("nn", scenario="circle")
    q, nu = np.array([0.9, 0.1, 1.5]), np.array([0.2, 0.1])
    ctl.step(0.0, q, nu)
    W0, Wdot = ctl.state.W, ctl.state.Wdot
    assert np.any(Wdot != 0)
    t1 = 0.0123456  # not a grid time: the reference is sampled at t, the weights move by t Wdot
    ctl.step(t1, q, nu)
    np.testing.assert_allclose(ctl.state.W, W0 + t1 * Wdot, rtol=1e-14, atol=1e-16)
    ref = toolbox.load_scenario("circle").reference.sample(np.array([t1]))[0]
    np.testing.assert_array_equal(ctl.reference(t1), ref)
    tau_a = ctl.step(0.02, q, nu)
    # the same from a restored snapshot
    snap = ctl.state
    tau_b = ctl.step(0.03, q, nu)
    ctl.reset(snap)
    np.testing.assert_array_equal(ctl.step(0.03, q, nu), tau_b)
    ctl.reset()
    np.testing.assert_array_equal(ctl.state.W, W0)
    assert ctl.state.t is None and tau_a.shape == (2,)
    with pytest.raises(ValueError):  # the snapshot is read-only
        snap.W[0] = 1.0


def test_a_pose_only_measurement_pads_further_coordinates_with_zeros():
    ctl = toolbox.make_controller("nn", scenario="circle", model=PIONEER)
    q5 = np.array([0.9, 0.1, 1.5, 0.0, 0.0])
    a = ctl.step(0.0, q5, [0.2, 0.1])
    ctl.reset()
    np.testing.assert_array_equal(ctl.step(0.0, q5[:3], [0.2, 0.1]), a)


def test_bad_arguments_name_every_problem_at_once():
    ctl = toolbox.make_controller("kinematic", scenario="line")
    ctl.step(0.1, [1.0, 2.0, 0.0], [0.0, 0.0])
    with pytest.raises(UsageError) as exc:
        ctl.step(0.05, [1.0, 2.0], [0.0, math.nan])
    text = str(exc.value)
    assert "must be after the previous step's t = 0.1" in text
    assert "q must have 3 entries" in text and "nu must be finite" in text
    with pytest.raises(UsageError, match="t must be a finite number"):
        ctl.step(math.inf, [1.0, 2.0, 0.0], [0.0, 0.0])
    with pytest.raises(UsageError, match="q must be a vector of numbers"):
        ctl.step(0.2, "abc", [0.0, 0.0])
    ctl.step(0.2, [1.0, 2.0, 0.0], [0.0, 0.0])  # a failed call changes nothing


def test_make_controller_refuses_bad_options_naming_each():
    with pytest.raises(UsageError) as exc:
        toolbox.make_controller("nn", scenario="line", engine="c", record_every=2, epsilon=-1.0)
    text = str(exc.value)
    assert "engine, record_every do not apply to a step-wise controller" in text
    assert "epsilon" in text
    with pytest.raises(UsageError, match="unknown controller 'nope'"):
        toolbox.make_controller("nope", scenario="line")
    with pytest.raises(UsageError, match="must be a multiple of dt"):
        toolbox.make_controller("nn", scenario="line", control_period=0.0015)


def test_a_diverged_loop_raises_instead_of_returning_nan():
    ctl = toolbox.make_controller("nn", scenario="circle")
    ctl.step(0.0, [0.9, 0.1, 1.5], [0.2, 0.1])
    ctl._W[:] = math.inf  # what a blown-up loop leaves
    with pytest.raises(UsageError, match="weights are not finite"):
        ctl.step(0.001, [0.9, 0.1, 1.5], [0.2, 0.1])


def test_ideal_kinematic_returns_the_velocity_command():
    ctl = toolbox.make_controller("ideal-kinematic", scenario="circle")
    assert ctl.output == "velocity" and ctl.n_weights == 0
    u = ctl.step(0.0, [0.9, 0.1, 1.5], [0.0, 0.0])
    np.testing.assert_array_equal(u, ctl.state.vc)


# --------------------------------------------------------------------------- the batch form


@pytest.mark.parametrize("controller", ["nn", "fierro-lewis", "computed-torque"])
def test_a_batch_is_its_runs_bit_for_bit_and_simulate_batch(controller):
    over = SCENARIOS["circle"]
    variations = [{}, {"gains.k1": 2.0, "initial.x": 1.1}, {"params.m": 12.0, "gains.W0": [0.1, 0.2, 0.3]}]
    if controller == "fierro-lewis":
        variations[2] = {"params.m": 12.0, "fierro_lewis.F": 20.0}
    batch = toolbox.make_controller_batch(controller, scenario="circle", variations=variations, overrides=over,
                                          control_period=0.01, threads=2)
    results = toolbox.simulate_batch(scenario="circle", controller=controller, variations=variations,
                                     overrides=over, control_period=0.01)
    plants = [SimulatorPlant("circle", controller, overrides={**over, **v}, control_period=0.01)
              for v in variations]
    singles = [toolbox.make_controller(controller, scenario="circle", overrides={**over, **v}, control_period=0.01)
               for v in variations]
    H = 10
    batch.reset()
    u = vc = None
    for k in range(plants[0].n):
        if k % H == 0:
            meas = [p.measure() for p in plants]
            Q, NU = np.array([m[0] for m in meas]), np.array([m[1] for m in meas])
            u = batch.step(plants[0].t[k], Q, NU)
            vc = batch.state["vc"]
            for i, single in enumerate(singles):  # each run is the single controller of its variation
                np.testing.assert_array_equal(single.step(plants[0].t[k], Q[i], NU[i]), u[i])
                np.testing.assert_array_equal(single.state.W, batch.W[i])
        for i, p in enumerate(plants):
            p.advance(u[i], vc[i])
    for res, p in zip(results, plants):
        np.testing.assert_array_equal(p.col("q")[:, :3], res.q)
        np.testing.assert_array_equal(p.col("tau")[:-1], res.tau)
    assert not np.array_equal(results[0].q, results[1].q)  # the variations differ
    assert np.all(np.isnan(batch.diverged_at))


def test_a_batch_marks_a_diverged_run_and_keeps_the_others():
    batch = toolbox.make_controller_batch("nn", scenario="circle", variations=[{}, {}])
    Q, NU = np.array([[0.9, 0.1, 1.5], [0.9, 0.1, 1.5]]), np.array([[0.2, 0.1], [0.2, 0.1]])
    a = batch.step(0.0, Q, NU)
    Q[1, 0] = math.nan  # robot 1's plant blew up
    b = batch.step(0.001, Q, NU)
    assert np.all(np.isfinite(b[0])) and np.all(np.isnan(b[1])) and np.all(np.isfinite(a))
    np.testing.assert_array_equal(batch.diverged_at, [math.nan, 0.001])
    Q[1, 0] = 0.9  # it stays diverged
    assert np.all(np.isnan(batch.step(0.002, Q, NU)[1]))


def test_a_batch_refuses_what_its_runs_cannot_share():
    with pytest.raises(UsageError) as exc:
        toolbox.make_controller_batch("nn", scenario="circle", variations=[{}, {"dt": 0.002}, 3], engine="c")
    text = str(exc.value)
    assert "variation 2: must be a mapping" in text and "engine do not apply" in text
    with pytest.raises(UsageError, match="variation 1 changes what the runs share"):
        toolbox.make_controller_batch("nn", scenario="circle", variations=[{}, {"dt": 0.002}])
    with pytest.raises(UsageError, match="one make_controller per robot"):
        toolbox.make_controller_batch("nmpc", scenario="circle", variations=[{}])
    batch = toolbox.make_controller_batch("kinematic", scenario="circle", variations=[{}, {}])
    with pytest.raises(UsageError, match=r"Q must have shape \(2, 3\)"):
        batch.step(0.0, np.zeros((3, 3)), np.zeros((2, 2)))


# --------------------------------------------------------------------------- the example


@pytest.mark.parametrize("controller, scenario", [("nn", "line"), ("fierro-lewis", "circle"),
                                                  ("computed-torque-oracle", "ellipse")])
def test_the_own_plant_example_agrees_with_simulate(controller, scenario, capsys):
    import importlib.util
    from pathlib import Path

    path = Path(__file__).resolve().parent.parent / "examples" / "own_plant.py"
    spec = importlib.util.spec_from_file_location("own_plant", path)
    mod = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(mod)
    assert mod.main(controller, scenario, T=1.0) < 1e-12
    assert "own plant vs toolbox.simulate" in capsys.readouterr().out
