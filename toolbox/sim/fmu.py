"""The plant and the closed loop of a simulation as continuous-time models, for FMU export.

    plant_model(scenario=..., controller=..., **options)        -> OdeModel  (inputs: wheel torques)
    closed_loop_model(scenario=..., controller=..., **options)  -> OdeModel  (no inputs)
    fmu_models(...)                                             -> {"plant": ..., "closed_loop": ...}

The options are those of :func:`toolbox.sim.simulate.simulate` (``robust``, ``epsilon``,
``plant``, ``plant_params``, ``overrides`` ...), checked by the same binding
(:func:`toolbox.sim.simulate._prepare`: every problem named at once), so a model and a
simulation of the same arguments have the same gains, parameters and initial state (the
same :func:`~toolbox.sim.simulate._constants`, placed by the names of
:func:`toolbox.sim.integrator.layout`).  The models are built from the same pieces as the
simulator's step (:func:`toolbox.sim.integrator.build_step`): the plant's right-hand side
(:meth:`toolbox.model.plant.Plant.rhs` over the generated ``<model>_plant`` functions),
the control law (:meth:`toolbox.model.controllers.Controller.law` over ``<model>_nn``,
``_tracking``, ``_nominal``, ``_wheels``), the parameter mapping between the controller's
and the plant's models and the torque saturation -- here in continuous time,
``xdot = f(t, x)``, which the step integrates with RK4 at ``dt``.  The models are then
:class:`toolbox.codegen.fmu.OdeModel` s, built into FMUs by :func:`toolbox.codegen.fmu.build_fmu`.

Variables (``description`` gives each one's meaning and unit):

* states (start values = the scenario's initial state): the plant's (``x``, ``y``,
  ``theta``, ``v``, ``omega``; the full plant ``xdot``, ``ydot``, ``thetadot``; a
  model's wheel angles), then the network weights ``W1`` ... (closed loop, ``nn`` laws; for
  ``fierro-lewis`` ``W_i_j`` (n_h x 2) then ``V_i_j`` (7 x n_h), its weight state's order);
* parameters (start values = the scenario's): the true physical parameters (``m``,
  ``I``, ``d``, ``R``, ``r``), the nominal ones the law uses (``nominal.d`` ...), the
  gains the law uses (``k1`` ... ``gamma_3``), ``epsilon`` (``tanh`` robust term) and
  ``torque_limit`` when the scenario saturates; for ``fierro-lewis`` its ``[fierro_lewis]``
  settings ``fierro_lewis.K_Z``, ``.Z_B``, ``.kappa_e``, ``.kappa`` (when used), ``.F_1`` ... ``.F_n_h``,
  ``.G_1`` ... ``.G_7`` (``n_h`` is structural: a different ``n_h`` is a different FMU);
* inputs (plant only): the wheel torques ``tau_r``, ``tau_l`` [N m] (the velocity
  command ``v_cmd``, ``omega_cmd`` for the kinematic robot of ``ideal-kinematic``);
* outputs: ``pose.x``, ``pose.y``, ``pose.theta``, ``speed.v``, ``speed.omega``; the closed
  loop also ``torque.tau_r``, ``torque.tau_l`` (after saturation; not for the kinematic
  robot), ``command.v_c``, ``command.omega_c`` (21) and ``reference.x_r`` ... ``reference.omega_r``.

The reference inside the closed-loop FMU is the scenario's own reference
(:meth:`~toolbox.model.references.Reference.sample`) tabulated on the simulator's grid
``t_k = k dt`` (at most :data:`MAX_KNOTS` knots: a coarser multiple of ``dt`` beyond)
and interpolated by a cubic B-spline (CasADi ``interpolant('bspline')``, generated into
the FMU): exact at the knots, ~1e-14 between them for the smooth references (line,
circle, ellipse at dt = 1 ms).  It covers ``[0, N dt]``; beyond, it is the spline's
extrapolation: simulate up to the default experiment's stop time ``N dt``.

What cannot be exported (a :class:`~toolbox.errors.UsageError` naming each feature and why,
all at once, before anything is built; :func:`unsupported`):

* the ``sign`` robust term: discontinuous in ``e_c``; in a variable-step solver it chatters
  (8.5e-3 off at rtol 1e-8, 63 s with event indicators): use ``robust = "tanh"`` (the
  boundary layer ``epsilon``) or ``"none"``;
* Coulomb friction (39) ``f sign(v), f sign(omega)``: the same discontinuity in the plant;
  when the law holds a velocity at 0 (``omega`` on the line) the solution slides on it and
  CVode stops (``mxstep`` at t ~ 5.7 s on ``line``); the RK4 step chatters through it at
  ``dt``.  It needs a stick-slip model with events; remove it (``--set friction=null``);
* a zero-order hold (``control_period``): a sampled-data controller (a clocked partition,
  or co-simulation), not an ODE;
* measurement noise: a random sequence drawn per step of the simulator's grid;
* the payload drop: a parameter jump at a time instant that a Model Exchange FMU must
  announce as a time event; the CasADi-generated FMU has no time events.
"""
from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Any

import casadi as ca
import numpy as np

from toolbox.codegen import functions as F
from toolbox.codegen.fmu import OdeModel, Variable
from toolbox.errors import UsageError
from toolbox.model.controllers import ROBUST_CHOICES, Signals
from toolbox.model.plant import Plant
from toolbox.sim.integrator import _coords, _param_map, layout

__all__ = ["MAX_KNOTS", "unsupported", "plant_model", "closed_loop_model", "fmu_models", "FmuSource"]

#: most knots of the reference table inside a closed-loop FMU (20 s at dt = 1 ms: 20 001)
MAX_KNOTS = 50_001

_UNITS = {"x": "m", "y": "m", "theta": "rad", "v": "m/s", "omega": "rad/s", "m": "kg", "I": "kg m^2",
          "d": "m", "R": "m", "r": "m", "I_w": "kg m^2"}
_PARAM_TEXT = {"m": "mass", "I": "inertia about the mass centre", "d": "mass centre ahead of the wheel axle",
               "R": "half the wheel track", "r": "wheel radius", "I_w": "wheel inertia"}
_REF_TEXT = (("x_r", "reference x", "m"), ("y_r", "reference y", "m"), ("theta_r", "reference heading", "rad"),
             ("v_r", "reference speed", "m/s"), ("omega_r", "reference turn rate", "rad/s"))
_GAIN_TEXT = {"k1": "tracking gain k1 (21) [1/s]", "k2": "tracking gain k2 (21) [1/m^2]",
              "k3": "tracking gain k3 (21) [1/m]", "k4_1": "velocity-error gain K4[1] (25) [N s]",
              "k4_2": "velocity-error gain K4[2] (25) [N m s]", "kd_1": "robust gain k_d[1] (29) [N]",
              "kd_2": "robust gain k_d[2] (29) [N m]"}


@dataclass(frozen=True)
class FmuSource:
    """What the exported models were made from (JSON-able through :meth:`to_dict`)."""

    scenario: str
    controller: str
    settings: dict

    def to_dict(self) -> dict:
        return {"scenario": self.scenario, "controller": self.controller, "settings": self.settings}


def unsupported(prep) -> list[str]:
    """Why the run ``prep`` (a bound simulation, :func:`toolbox.sim.simulate._prepare`) cannot
    be an FMU: one sentence per feature (empty: it can)."""
    scn, st, ctrl = prep.scenario, prep.settings, prep.controller
    out = []
    if ctrl.robust and st.robust == "sign":
        out.append(f"controller {ctrl.name!r} with robust = 'sign': sign(e_c) is discontinuous and chatters in "
                   "the importing tool's variable-step solver (8.5e-3 off at rtol 1e-8, or 63 s with event "
                   "indicators); export the smooth variant: --set robust=tanh (boundary layer epsilon) or "
                   "robust=none")
    if scn.friction is not None:
        out.append(f"scenario {scn.name!r} has Coulomb friction (39), f sign(v) and f sign(omega): discontinuous "
                   "in the velocities; where the law holds a velocity at 0 the solution slides on the "
                   "discontinuity and a variable-step solver stalls (CVode: mxstep at t ~ 5.7 s on 'line'); it "
                   "needs a stick-slip model with events; export without it: --set friction=null")
    if ctrl.engine == "solver":  # NMPC: no expression to export, and always sampled
        out.append(f"controller {ctrl.name!r} solves an optimal control problem at its control period (engine "
                   "'solver'): not an ODE, and its NLP solver (fatrop/IPOPT) cannot be generated into an FMU; "
                   f"'python -m toolbox codegen --controller {ctrl.name}' exports what can be exported")
    elif st.control_period is not None:
        out.append(f"control_period = {st.control_period!r} (zero-order hold): a sampled-data controller is not "
                   "an ODE (it needs a clocked partition or co-simulation); export the continuous controller "
                   "(leave control_period unset)")
    if scn.noise is not None and (scn.noise.std_pose > 0 or scn.noise.std_velocity > 0):
        out.append(f"scenario {scn.name!r} has measurement noise: a random sequence drawn per simulator step, "
                   "not part of a continuous-time model; export without it: --set noise=null")
    if scn.payload is not None:
        out.append(f"scenario {scn.name!r} drops a payload at t = {scn.payload.time:g} s: a parameter jump that a "
                   "Model Exchange FMU must announce as a time event, which the CasADi-generated FMU does not "
                   "support; export without it: --set payload=null")
    return out


def _bind(scenario, controller, cache, kwargs):
    from toolbox.sim.simulate import _prepare

    prep = _prepare(scenario, controller, cache=cache, **kwargs)
    problems = unsupported(prep)
    if problems:
        raise UsageError(["cannot export an FMU: " + p for p in problems])
    return prep


def _ident(text: str) -> str:
    """A valid FMI model identifier and file stem for ``text`` (a scenario's name is data)."""
    from toolbox.core.names import identifier  # noqa: PLC0415

    return identifier(text, max_len=120)


def _state_variables(prep, lay, x0: np.ndarray) -> list[Variable]:
    """The plant's state names ([q, nu], [q, qdot] or [q]) then the weights, with start values."""
    pinfo = prep.options.pinfo
    plant = Plant(prep.settings.plant, prep.settings.plant_model)
    q = list(pinfo.coordinates)
    names = q + {"reduced": ["v", "omega"], "full": [n + "dot" for n in q], "kinematic": []}[plant.kind]
    text = []
    for n in names:
        base = n[:-3] if n.endswith("dot") and n[:-3] in q else n
        unit = _UNITS.get(base, "rad")
        unit = unit + "/s" if base != n else unit
        text.append(f"state {n} [{unit}]")
    if lay.p and prep.plan.family == "fierro_lewis":
        w_names, w_text = _fierro_lewis_weights(prep.plan.n_hidden)
        names += w_names
        text += w_text
    elif lay.p:
        names += list(prep.options.cinfo.weights)
        text += [f"network weight {w} (estimate of {phi})" for w, phi in
                 zip(prep.options.cinfo.weights, prep.options.cinfo.phi)]
    xs = x0[: len(names)]
    return [Variable(n, float(v), d) for n, v, d in zip(names, xs, text)]


#: the Fierro & Lewis network's inputs, in the order of x = [1, v_c, vdot_c, nu] (toolbox.model.fierro_lewis)
_FL_INPUTS = ("bias", "v_c", "omega_c", "vdot_c", "omegadot_c", "v", "omega")
_FL_SETTING_TEXT = {"K_Z": "robust gain K_Z of gamma = -K_Z (||Z||_F + Z_B) e_c [1]",
                    "Z_B": "bound Z_B on the ideal weights' norm in gamma [1]",
                    "kappa_e": "e-modification gain kappa_e of the tuning laws [1]",
                    "kappa": "weight kappa of the kinematic coupling term c_kin in gamma [1]"}


def _fierro_lewis_weights(n_h: int) -> tuple[list[str], list[str]]:
    """Names and descriptions of the fierro-lewis weight state ``[W row-major (n_h x 2), V row-major
    (7 x n_h)]``: ``W_i_j`` (hidden unit i to wheel j's torque), ``V_i_j`` (NN input i to hidden unit j)."""
    names, text = [], []
    for i in range(n_h):
        for j, wheel in enumerate(("tau_bar_1", "tau_bar_2")):
            names.append(f"W_{i + 1}_{j + 1}")
            text.append(f"output-layer weight from hidden unit {i + 1} to {wheel} (Fierro & Lewis)")
    for i, inp in enumerate(_FL_INPUTS):
        for j in range(n_h):
            names.append(f"V_{i + 1}_{j + 1}")
            text.append(f"input-layer weight from NN input {i + 1} ({inp}) to hidden unit {j + 1} (Fierro & Lewis)")
    return names, text


def _tunable(prep, lay) -> dict[int, tuple[str, str]]:
    """Entries of the constants ``c`` that may be FMU parameters: index -> (name, description)."""
    cinfo, pinfo = prep.options.cinfo, prep.options.pinfo
    out: dict[int, tuple[str, str]] = {}
    g0 = lay.c["gains"][0]
    for j, name in enumerate(cinfo.gains):
        text = _GAIN_TEXT.get(name) or f"learning rate {name} (38)"
        out[g0 + j] = (name, text)
    s0 = lay.c["switches"][0]
    out[s0 + F.SWITCH_NAMES.index("epsilon")] = ("epsilon", "boundary layer of the tanh robust term (29) [m/s]")
    n0 = lay.c["params_nominal"][0]
    for j, name in enumerate(cinfo.parameters):
        out[n0 + j] = (f"nominal.{name}", f"{_PARAM_TEXT.get(name, name)} the controller assumes "
                                          f"[{_UNITS.get(name, '1')}]")
    b0 = lay.c["params_before"][0]
    for j, name in enumerate(pinfo.parameters):
        out[b0 + j] = (name, f"{_PARAM_TEXT.get(name, name)} of the robot [{_UNITS.get(name, '1')}]")
    out[lay.c["torque_limit"][0]] = ("torque_limit", "each wheel torque is clipped to +- this [N m]")
    if prep.plan.n_settings:  # fierro-lewis: [K_Z, Z_B, kappa_e, kappa, F (n_h), G (7)], the [fierro_lewis] table
        from toolbox.model.fierro_lewis import SETTING_NAMES

        k0 = lay.c["settings"][0]
        n_h = prep.plan.n_hidden
        for j, name in enumerate(SETTING_NAMES):
            out[k0 + j] = (f"fierro_lewis.{name}", _FL_SETTING_TEXT[name])
        for j in range(n_h):
            out[k0 + len(SETTING_NAMES) + j] = (f"fierro_lewis.F_{j + 1}",
                                                f"output-layer tuning gain F[{j + 1}, {j + 1}] (hidden unit {j + 1}) [1]")
        for j, inp in enumerate(_FL_INPUTS):
            out[k0 + len(SETTING_NAMES) + n_h + j] = (f"fierro_lewis.G_{j + 1}",
                                                      f"input-layer tuning gain G[{j + 1}, {j + 1}] (NN input {inp}) [1]")
    return out


def _parameters(prep, lay, c0: np.ndarray, expr: ca.SX, c: ca.SX):
    """``(variables, p, c_of_p)``: the tunable entries of ``c`` that ``expr`` depends on become
    FMU parameters (symbols ``p``); every other entry is its value in ``c_of_p``."""
    tun = _tunable(prep, lay)
    entries, syms, variables = [], [], []
    for i in range(lay.size("c")):
        if i in tun and np.isfinite(c0[i]) and ca.depends_on(expr, c[i]):
            name, text = tun[i]
            s = ca.SX.sym(name)
            syms.append(s)
            entries.append(s)
            variables.append(Variable(name, float(c0[i]), text))
        else:
            entries.append(ca.SX(float(c0[i])))
    return variables, ca.vertcat(*syms) if syms else ca.SX(0, 1), ca.vertcat(*entries)


def _reference_spline(scn) -> ca.Function:
    """``ref(t) -> [x_r, y_r, theta_r, v_r, omega_r, vdot_r, omegadot_r]``: the scenario's reference
    sampled on the grid (every ``stride``-th point, and ``N dt``) and interpolated by a cubic B-spline."""
    N, dt = scn.n_steps, scn.dt
    stride = max(1, math.ceil(N / (MAX_KNOTS - 1)))
    k = np.arange(0, N + 1, stride)
    if k[-1] != N:
        k = np.append(k, N)
    t = k * dt
    values = np.asarray(scn.reference.sample(t), dtype=float)
    return ca.interpolant("reference", "bspline", [t], values.ravel(order="C"))


def _outputs_pose(plant, pinfo, xp, p_true, nu) -> tuple[list[ca.SX], list[Variable]]:
    q = plant.coordinates(xp, pinfo)
    outs = [q[0], q[1], q[2], nu[0], nu[1]]
    var = [Variable("pose.x", 0.0, "robot position x [m]"), Variable("pose.y", 0.0, "robot position y [m]"),
           Variable("pose.theta", 0.0, "robot heading [rad]"), Variable("speed.v", 0.0, "forward speed [m/s]"),
           Variable("speed.omega", 0.0, "turn rate [rad/s]")]
    return outs, var


def _model_name(prep, what: str) -> str:
    return _ident(f"nhbot_{prep.scenario.name}_{prep.controller.name}_{what}")


def closed_loop_model(*, scenario, controller: str, cache=None, **options: Any) -> OdeModel:
    """The plant with the controller in the loop, ``xdot = f(t, x)``, as an :class:`OdeModel`
    (see the module docstring); ``options`` as for :func:`toolbox.sim.simulate.simulate`."""
    return _closed_loop(_bind(scenario, controller, cache, options))


def plant_model(*, scenario, controller: str, cache=None, **options: Any) -> OdeModel:
    """The plant the simulation of these arguments integrates, driven by its inputs (wheel
    torques), as an :class:`OdeModel`; ``controller`` selects the plant kind (the kinematic
    robot for ``ideal-kinematic``) and the initial state."""
    return _plant(_bind(scenario, controller, cache, options))


def fmu_models(*, scenario, controller: str, cache=None, **options: Any) -> tuple[dict[str, OdeModel], FmuSource]:
    """``({"plant": ..., "closed_loop": ...}, source)`` for one set of arguments (checked once)."""
    prep = _bind(scenario, controller, cache, options)
    return ({"plant": _plant(prep), "closed_loop": _closed_loop(prep)},
            FmuSource(prep.scenario.name, prep.controller.name, prep.settings.to_dict()))


def _layout_and_constants(prep):
    from toolbox.sim.simulate import _constants

    lay = layout(prep.plan, prep.options.cinfo, prep.options.pinfo)
    x0, c0 = _constants(prep, lay)
    return lay, x0, c0


def _closed_loop(prep) -> OdeModel:
    plan, opts, scn, ctrl = prep.plan, prep.options, prep.scenario, prep.controller
    cinfo, pinfo, cache = opts.cinfo, opts.pinfo, prep.cache
    lay, x0, c0 = _layout_and_constants(prep)
    plant = Plant(plan.plant, plan.plant_model)
    t = ca.SX.sym("t")
    x = ca.SX.sym("x", lay.size("x"))
    c = ca.SX.sym("c", lay.size("c"))
    C = lambda name: c[lay.sl("c", name)]  # noqa: E731
    X = lambda name: x[lay.sl("x", name)]  # noqa: E731
    ref = _reference_spline(scn)(t)
    gains, switches = C("gains"), C("switches")
    if plan.robust is not None:  # structural, as in the step: the unused term is dropped
        rho_sign, rho_tanh = ROBUST_CHOICES[plan.robust]
        switches = ca.vertcat(switches[0], rho_sign, rho_tanh, switches[3], switches[4])
    # no payload drop, no friction (refused by unsupported()): the true parameters are constant
    p_true = C("params_before")
    p_true_ctrl = _param_map(pinfo.parameters, p_true, cinfo.parameters, C("params_nominal"))
    p_ctrl = p_true_ctrl if plan.true_model else C("params_nominal")
    xp, W = X("plant"), X("W")
    settings = C("settings") if plan.n_settings else None  # fierro-lewis's settings input, as in build_step
    q = plant.coordinates(xp, pinfo)
    nu = plant.velocities(xp, pinfo, p_true, u=ca.SX.zeros(2), cache=cache) if plant.kind != "kinematic" \
        else ca.SX.zeros(2)
    sig = Signals(_coords(q, cinfo.nq), nu, W, ref, gains, switches, p_ctrl, settings)
    cmd = ctrl.law(plan.controller_model, sig, cache)
    u = cmd.u
    limited = plan.output == "torque" and math.isfinite(c0[lay.sl("c", "torque_limit")][0])
    if limited:
        lim = C("torque_limit")
        u = ca.fmin(ca.fmax(u, -lim), lim)
    Wdot = cmd.Wdot if plan.learns else ca.SX(0, 1)
    xdot = ca.vertcat(plant.rhs(xp, u, pinfo, p_true, ca.SX.zeros(2), cache), Wdot)
    if plant.kind == "kinematic":
        nu = u
    y, outputs = _outputs_pose(plant, pinfo, xp, p_true, nu)
    if plant.kind != "kinematic":
        y += [u[0], u[1]]
        outputs += [Variable("torque.tau_r", 0.0, "right wheel torque (after saturation) [N m]"),
                    Variable("torque.tau_l", 0.0, "left wheel torque (after saturation) [N m]")]
    y += [cmd.vc[0], cmd.vc[1]]
    outputs += [Variable("command.v_c", 0.0, "velocity command v_c (21) [m/s]"),
                Variable("command.omega_c", 0.0, "turn-rate command omega_c (21) [rad/s]")]
    y += [ref[i] for i in range(len(_REF_TEXT))]
    outputs += [Variable(f"reference.{n}", 0.0, f"{text} [{unit}]") for n, text, unit in _REF_TEXT]
    xdot, y = ca.vertcat(*[xdot]), ca.vertcat(*y)
    params, p, c_of_p = _parameters(prep, lay, c0, ca.vertcat(xdot, y), c)
    f = ca.Function("f", [t, x, c], [xdot, y])
    xd2, y2 = f(t, x, c_of_p)
    states = _state_variables(prep, lay, x0)
    rhs = ca.Function(f"{_model_name(prep, 'closed_loop')}_rhs", [t, x, p, ca.SX(0, 1)], ca.cse([xd2, y2]),
                      ["t", "x", "p", "u"], ["xdot", "y"])
    return OdeModel(_model_name(prep, "closed_loop"), rhs, tuple(states), tuple(params), (), tuple(outputs),
                    stop_time=scn.t_final)


def _plant(prep) -> OdeModel:
    plan, opts = prep.plan, prep.options
    pinfo, cache = opts.pinfo, prep.cache
    lay, x0, c0 = _layout_and_constants(prep)
    plant = Plant(plan.plant, plan.plant_model)
    t = ca.SX.sym("t")
    n_plant = plant.state_size(pinfo)
    xp = ca.SX.sym("x", plant.state_size(pinfo))
    c = ca.SX.sym("c", lay.size("c"))
    u = ca.SX.sym("u", 2)
    p_true = c[lay.sl("c", "params_before")]
    xdot = plant.rhs(xp, u, pinfo, p_true, ca.SX.zeros(2), cache)
    nu = u if plant.kind == "kinematic" else plant.velocities(xp, pinfo, p_true, cache=cache)
    y, outputs = _outputs_pose(plant, pinfo, xp, p_true, nu)
    y = ca.vertcat(*y)
    params, p, c_of_p = _parameters(prep, lay, c0, ca.vertcat(xdot, y), c)
    f = ca.Function("f", [t, xp, c, u], [xdot, y])
    xd2, y2 = f(t, xp, c_of_p, u)
    if plant.kind == "kinematic":
        inputs = (Variable("v_cmd", 0.0, "forward speed of the kinematic robot [m/s]"),
                  Variable("omega_cmd", 0.0, "turn rate of the kinematic robot [rad/s]"))
    else:
        inputs = (Variable("tau_r", 0.0, "right wheel torque [N m]"),
                  Variable("tau_l", 0.0, "left wheel torque [N m]"))
    states = _state_variables(prep, lay, x0)[:n_plant]
    rhs = ca.Function(f"{_model_name(prep, 'plant')}_rhs", [t, xp, p, u], ca.cse([xd2, y2]),
                      ["t", "x", "p", "u"], ["xdot", "y"])
    return OdeModel(_model_name(prep, "plant"), rhs, tuple(states), tuple(params), inputs, tuple(outputs),
                    stop_time=prep.scenario.t_final)
