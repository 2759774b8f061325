"""The closed loop of Fig. 2 as python-control I/O systems: a reference loop.

It integrates the loop by an independent route (python-control blocks and ``solve_ivp``) to
cross-check the simulator (tests/test_iosys.py, the bench's ``python_control`` route); that
makes it analysis, not design (``toolbox.design`` runs no simulation).

Blocks (``control.NonlinearIOSystem``, built with ``control.nlsys``; every signal named):

==============  ===============================  =====================================  ==========
block           inputs                           outputs                                states
==============  ===============================  =====================================  ==========
``reference``   --                               x_r, y_r, theta_r, v_r, omega_r,       --
                                                 vdot_r, omegadot_r
``kinematic``   pose, v, omega, reference        e1, e2, e3, v_c, omega_c,              --
                                                 vdot_c, omegadot_c  (19), (21)
``torque``      pose, v, omega, reference        tau_r, tau_l                           W1..Wp (NN;
                                                                                        9 n_h: F&L)
``friction``    v, omega                         taud_1, taud_2  (39)                   --
``robot``       tau_r, tau_l (or v_cmd,          pose (x, y, theta[, wheel angles]),    q, nu
                omega_cmd), taud_1, taud_2       v, omega                               (q, qdot)
==============  ===============================  =====================================  ==========

:func:`closed_loop` connects them by signal name (``control.interconnect`` with implicit
connections) into the loop of Fig. 2: reference -> kinematic controller -> torque controller
-> robot, with the robot's pose and velocity fed back.

Every block evaluates the project's generated CasADi functions (:mod:`toolbox.codegen.functions`):
the robot ``<model>_plant`` (``_plant_full``, ``_kinematics``), the kinematic controller
``<model>_tracking`` and the torque controller the registry's law
(:meth:`toolbox.model.controllers.Controller.law`, composed of ``<model>_nn``, ``_nn_literal``,
``_tracking``, ``_nominal``, ``_wheels``) -- the same expressions the simulator inlines into
its RK4 step.  The friction (39) is the scenario's disturbance model in NumPy.

How Fig. 2 maps: the derived torque law (25) contains the Kanayama command (21) *and its
closed-form rate* (``vdot_c`` from the error dynamics, no measured acceleration), so the torque
block takes the measured state and the reference and evaluates (21) inside its law; the
``kinematic`` block evaluates the same (21) (``<model>_tracking``) as the outer loop's block,
and its outputs ``v_c, omega_c, e1..e3`` are outputs of the interconnection.  (Both are the
same generated expression; the test checks ``v_c`` against the simulator's.)

Not modelled: measurement noise and zero-order-hold control (the simulator's options); a
scenario with noise is refused.  The payload change is a switch of the robot's parameters at
the (step-rounded) event time; the torque limit, when the scenario has one, clips the torque
block's output as in the simulator.

Import cost: python-control is imported inside the functions only.
"""
from __future__ import annotations

import math
from typing import Any, Mapping

import numpy as np

from toolbox.errors import UsageError

__all__ = ["REFERENCE_SIGNALS", "reference_block", "kinematic_block", "torque_block", "friction_block",
           "robot_block", "closed_loop", "initial_state", "simulate_iosys"]

REFERENCE_SIGNALS = ("x_r", "y_r", "theta_r", "v_r", "omega_r", "vdot_r", "omegadot_r")
KINEMATIC_OUTPUTS = ("e1", "e2", "e3", "v_c", "omega_c", "vdot_c", "omegadot_c")
VELOCITY_SIGNALS = ("v", "omega")
TORQUE_SIGNALS = ("tau_r", "tau_l")
VELOCITY_COMMAND = ("v_cmd", "omega_cmd")
DISTURBANCE_SIGNALS = ("taud_1", "taud_2")


# --------------------------------------------------------------------------- helpers


def _scenario(scenario):
    if isinstance(scenario, str):
        from toolbox.model.scenario import load_scenario

        return load_scenario(scenario)
    return scenario


def _param_vector(names, params, extra=None) -> np.ndarray:
    from toolbox.codegen.functions import EXTRA_PARAM_DEFAULTS

    if isinstance(params, Mapping):  # every value by name (a user model's parameters)
        base = {**params, **(extra or {})}
    else:
        base = {"m": params.m, "I": params.I, "d": params.d, "R": params.R, "r": params.r, **(extra or {})}
    out = []
    for n in names:
        if n in base:
            out.append(float(base[n]))
        elif n in EXTRA_PARAM_DEFAULTS:
            out.append(float(EXTRA_PARAM_DEFAULTS[n]))
        else:  # pragma: no cover - every model parameter has a source
            raise UsageError(f"no value for the physical parameter {n}")
    return np.array(out)


def _gain_vector(gains, n_weights: int, learns: bool) -> np.ndarray:
    from toolbox.core.broadcast import per_weight

    problems: list[str] = []
    gamma = per_weight("gains.Gamma", gains.Gamma, n_weights, problems) if learns else (0.0,) * n_weights
    if gamma is None:  # the one broadcasting rule (toolbox.core.broadcast)
        raise UsageError(problems)
    return np.array([gains.k1, gains.k2, gains.k3, *gains.K4, *gains.kd, *gamma], dtype=float)


def _flat(x) -> np.ndarray:
    return np.asarray(x, dtype=float).reshape(-1)


def _pose_names(info) -> tuple[str, ...]:
    return tuple(info.coordinates)


# --------------------------------------------------------------------------- blocks


def reference_block(reference, *, name: str = "reference"):
    """The reference robot (18) as a static system of time: outputs :data:`REFERENCE_SIGNALS`."""
    import control

    def out(t, x, u, params):
        return np.asarray(reference.sample(np.array([t]))[0], dtype=float)

    return control.nlsys(None, out, inputs=0, outputs=list(REFERENCE_SIGNALS), name=name)


def kinematic_block(*, model: str = "paper", gains, params, name: str = "kinematic"):
    """Kanayama's law (21) with the posture error (19) and the closed-form ``vdot_c``
    (``<model>_tracking``): inputs pose, v, omega, reference; outputs
    :data:`KINEMATIC_OUTPUTS`."""
    import control

    from toolbox.codegen import functions as F

    info = F.model_info(model)
    fn = F.compiled(model, "tracking")
    g = _gain_vector(gains, info.n_weights, learns=False)
    p = _param_vector(info.parameters, params)
    nq = info.nq

    def out(t, x, u, _params):
        res = fn(q=u[:nq], nu=u[nq:nq + 2], ref=u[nq + 2:], gains=g, params=p)
        return np.concatenate([_flat(res["e"]), _flat(res["vc"]), _flat(res["vc_dot"])])

    return control.nlsys(None, out, inputs=[*_pose_names(info), *VELOCITY_SIGNALS, *REFERENCE_SIGNALS],
                         outputs=list(KINEMATIC_OUTPUTS), name=name)


def _no_closed_form(ctrl) -> str | None:
    """Why controller ``ctrl`` cannot be a python-control block (None: it can)."""
    if ctrl.engine == "solver":
        return (f"controller {ctrl.name!r} is an optimisation-based law: it solves an optimal control problem at "
                "its own control period (engine 'solver', toolbox.sim.nmpc), so it has no closed-form law to "
                "evaluate in a continuous-time python-control block; simulate it with toolbox.simulate")
    return None


def _weights_layout(ctrl, model: str, fierro_lewis=None) -> tuple[int, np.ndarray | None, np.ndarray]:
    """``(n_w, settings, W0)`` of the law: the weight count and the ``settings`` input as the
    simulator lays them out (:func:`toolbox.sim.integrator.layout` of the run's
    :class:`~toolbox.sim.integrator.StepPlan`: ``9 n_h`` weights and the ``[fierro_lewis]``
    settings vector for ``fierro-lewis``, the model's regressor weights for the ``nn`` laws),
    and fierro-lewis's initial weights (None for the others: the scenario's ``gains.W0``).
    ``fierro_lewis``: the scenario's ``[fierro_lewis]`` table (None: its defaults)."""
    from toolbox.codegen import functions as F
    from toolbox.model import fierro_lewis as FLS
    from toolbox.sim.integrator import StepPlan, layout

    fl = ctrl.family == "fierro_lewis"
    fls = (fierro_lewis if fierro_lewis is not None else FLS.FierroLewisSettings()) if fl else None
    plan = StepPlan.for_controller(ctrl, controller_model=model, plant="reduced", plant_model=model, hold=False,
                                   lyapunov=(), noise=False, robust="sign" if ctrl.robust else None,
                                   n_hidden=fls.n_h if fls is not None else 0)
    info = F.model_info(model)
    lay = layout(plan, info, info)
    settings = fls.settings_vector() if fls is not None else None
    if settings is not None:
        part = lay.sl("c", "settings")
        if settings.size != part.stop - part.start:  # pragma: no cover - layout invariant
            raise RuntimeError(f"the settings vector has {settings.size} entries, the layout {part}")
    return lay.p, settings, (fls.initial_weights() if fls is not None else None)


def _law_function(controller, model: str, n_w: int | None = None, n_settings: int = 0):
    """SX Function ``(q, nu, W, ref, gains, switches, params[, settings]) -> (u, Wdot, vc)`` of the
    registry's law; ``n_w`` weights (None: the model's regressor weights), a ``settings`` input of
    ``n_settings`` entries when the law has one (sizes: :func:`_weights_layout`)."""
    import casadi as ca

    from toolbox.codegen import functions as F
    from toolbox.model.controllers import Signals

    info = F.model_info(model)
    sym = {
        "q": ca.SX.sym("q", info.nq), "nu": ca.SX.sym("nu", 2),
        "W": ca.SX.sym("W", info.n_weights if n_w is None else n_w),
        "ref": ca.SX.sym("ref", 7), "gains": ca.SX.sym("gains", info.n_gains), "switches": ca.SX.sym("switches", 5),
        "params": ca.SX.sym("params", info.n_params),
    }
    if n_settings:
        sym["settings"] = ca.SX.sym("settings", n_settings)
    cmd = controller.law(model, Signals(**sym))
    names = list(sym)
    return ca.Function(f"{F._ident(model)}_{controller.family.replace('-', '_')}_iolaw", [sym[n] for n in names],
                       [cmd.u, cmd.Wdot, cmd.vc], names, ["u", "Wdot", "vc"])


def torque_block(controller: str = "nn", *, model: str = "paper", gains, params, robust: str = "sign",
                 epsilon: float = 0.05, true_params=None, torque_limit: float | None = None,
                 fierro_lewis=None, name: str = "torque"):
    """The torque controller ``controller`` of :mod:`toolbox.model.controllers` (``nn``,
    ``nn-printed``, ``nn-literal``, ``fierro-lewis``, ``computed-torque``,
    ``computed-torque-oracle``, ``kinematic``; ``ideal-kinematic`` outputs the velocity command
    ``v_cmd, omega_cmd``; the solver-engine ``nmpc*`` have no closed form: a UsageError).

    States: the network weights ``W1..Wp`` for a learning law (their rate is the law's
    ``Wdot``; fierro-lewis: ``p = 9 n_h``, W row-major then V row-major), none otherwise.
    ``params``: the nominal parameters the controller assumes; ``true_params(t)`` (a callable)
    for an oracle; ``fierro_lewis``: the scenario's ``[fierro_lewis]`` settings (None: defaults).
    """
    import control

    from toolbox.codegen import functions as F
    from toolbox.model.controllers import get_controller

    ctrl = get_controller(controller)
    why = _no_closed_form(ctrl)
    if why is not None:
        raise UsageError(why)
    info = F.model_info(model)
    n_w_law, settings, _ = _weights_layout(ctrl, model, fierro_lewis)
    fn = _law_function(ctrl, model, n_w_law, 0 if settings is None else settings.size)
    extra = () if settings is None else (settings,)
    # the gains' learning-rate part: the nn laws' Gamma; fierro-lewis tunes with F, G (its settings)
    # and gets zeros there, as in the simulator
    g = _gain_vector(gains, info.n_weights, ctrl.learns and settings is None)
    sw = np.array(ctrl.switches(robust, epsilon), dtype=float)
    p_nom = _param_vector(info.parameters, params)
    if ctrl.true_model and true_params is None:
        raise UsageError(f"controller {controller!r} uses the true current model: give true_params(t)")
    nq = info.nq
    n_w = n_w_law if ctrl.learns else 0
    W_fixed = np.zeros(n_w_law)
    lim = math.inf if torque_limit is None else float(torque_limit)

    def evaluate(t, x, u):
        p = _param_vector(info.parameters, true_params(t)) if ctrl.true_model else p_nom
        W = x if n_w else W_fixed
        return fn(u[:nq], u[nq:nq + 2], W, u[nq + 2:], g, sw, p, *extra)

    def update(t, x, u, _params):
        return _flat(evaluate(t, x, u)[1])

    i_vr = nq + 2 + REFERENCE_SIGNALS.index("v_r")

    def out(t, x, u, _params):
        cmd = _flat(evaluate(t, x, u)[0])
        if u[i_vr] == 0.0 and not np.all(np.isfinite(cmd)):
            # python-control resolves static outputs by fixed-point iteration starting from all
            # inputs 0; at v_r = 0 the printed law (29) divides by zero, and one NaN would spread
            # through the connection matrix (0 * nan).  The laws need v_r > 0: no command there.
            cmd = np.zeros_like(cmd)
        return cmd if ctrl.output == "velocity" else np.clip(cmd, -lim, lim)

    outputs = list(VELOCITY_COMMAND if ctrl.output == "velocity" else TORQUE_SIGNALS)
    inputs = [*_pose_names(info), *VELOCITY_SIGNALS, *REFERENCE_SIGNALS]
    if n_w:
        return control.nlsys(update, out, inputs=inputs, outputs=outputs,
                             states=[f"W{i + 1}" for i in range(n_w)], name=name)
    return control.nlsys(None, out, inputs=inputs, outputs=outputs, name=name)


def friction_block(friction, *, name: str = "friction"):
    """Coulomb friction (39) ``[(f1 + f(t)) sgn v, (f2 + f(t)) sgn omega]`` (zero without friction)."""
    import control

    def out(t, x, u, params):
        if friction is None:
            return np.zeros(2)
        return np.asarray(friction.levels(t), dtype=float) * np.sign(u)

    return control.nlsys(None, out, inputs=list(VELOCITY_SIGNALS), outputs=list(DISTURBANCE_SIGNALS), name=name)


def robot_block(*, model: str = "paper", params, kind: str = "reduced", name: str = "robot"):
    """The robot: ``kind='reduced'`` (state q, nu; ``<model>_plant``), ``'full'`` (state q,
    qdot; ``<model>_plant_full``, velocities measured as ``nu = V qdot``) or ``'kinematic'``
    (state q, input the velocity command).  ``params(t)`` (a callable) gives the true
    parameters at ``t`` (a payload change), or a fixed :class:`~toolbox.model.scenario.RobotParams`."""
    import control

    from toolbox.codegen import functions as F

    info = F.model_info(model)
    nq = info.nq
    pose = list(_pose_names(info))
    params_at = params if callable(params) else (lambda t: params)

    def p_at(t):
        return _param_vector(info.parameters, params_at(t))

    if kind == "reduced":
        fn = F.compiled(model, "plant")

        def update(t, x, u, _params):
            res = fn(q=x[:nq], nu=x[nq:], tau=u[:2], params=p_at(t), taud=u[2:])
            return np.concatenate([_flat(res["qdot"]), _flat(res["nudot"])])

        def out(t, x, u, _params):
            return np.asarray(x, dtype=float)

        return control.nlsys(update, out, inputs=[*TORQUE_SIGNALS, *DISTURBANCE_SIGNALS],
                             outputs=[*pose, *VELOCITY_SIGNALS], states=[*pose, *VELOCITY_SIGNALS], name=name)
    kin = F.compiled(model, "kinematics")
    if kind == "full":
        fn = F.compiled(model, "plant_full")

        def update(t, x, u, _params):
            res = fn(q=x[:nq], qdot=x[nq:], tau=u[:2], params=p_at(t), taud=u[2:])
            return np.concatenate([x[nq:], _flat(res["qddot"])])

        def out(t, x, u, _params):
            nu = kin(q=x[:nq], nu=np.zeros(2), qdot=x[nq:], params=p_at(t))["nu_of_qdot"]
            return np.concatenate([x[:nq], _flat(nu)])

        return control.nlsys(update, out, inputs=[*TORQUE_SIGNALS, *DISTURBANCE_SIGNALS],
                             outputs=[*pose, *VELOCITY_SIGNALS],
                             states=[*pose, *(f"{c}dot" for c in pose)], name=name)
    if kind == "kinematic":
        def update(t, x, u, _params):
            return _flat(kin(q=x, nu=u[:2], qdot=np.zeros(nq), params=p_at(t))["qdot_of_nu"])

        def out(t, x, u, _params):
            return np.concatenate([x, u[:2]])  # the kinematic robot moves at the commanded velocity

        return control.nlsys(update, out, inputs=list(VELOCITY_COMMAND), outputs=[*pose, *VELOCITY_SIGNALS],
                             states=pose, name=name)
    raise UsageError(f"unknown robot kind {kind!r}; valid: reduced, full, kinematic")


# --------------------------------------------------------------------------- the loop


def closed_loop(scenario: Any, controller: str = "nn", *, model: str = "paper", robust: str = "sign",
                epsilon: float = 0.05, plant: str = "reduced", name: str = "fig2", plant_model: str | None = None):
    """The closed loop of Fig. 2 for ``scenario`` (a :class:`~toolbox.model.scenario.Scenario` or a
    name) and ``controller``, as a ``control.InterconnectedSystem`` without external inputs.

    Outputs: the robot's pose and velocities, the wheel torques (or the velocity command), the
    kinematic block's ``e1..e3, v_c, omega_c``; states: the robot's, then the weights.
    The robot and the controller use the same ``model`` unless ``plant_model`` names the robot's.
    Parameter values: the scenario's ``params`` (the controller's) and ``params_at(t)`` (the
    robot's), a :class:`~toolbox.model.scenario.RobotParams` or a mapping of every parameter.
    """
    import control

    from toolbox.codegen import functions as F
    from toolbox.model.controllers import get_controller

    sc = _scenario(scenario)
    problems = []
    try:
        ctrl = get_controller(controller)
    except ValueError as exc:
        problems.append(str(exc))
        ctrl = None
    if robust not in ("sign", "tanh", "none"):
        problems.append(f"unknown robust term {robust!r}; valid: sign, tanh, none")
    if not isinstance(epsilon, (int, float)) or not math.isfinite(epsilon) or epsilon <= 0:
        problems.append(f"epsilon must be a finite number > 0, got {epsilon!r}")
    if plant not in ("reduced", "full"):
        problems.append(f"unknown plant {plant!r}; valid: reduced, full")
    if sc.noise is not None and (sc.noise.std_pose > 0 or sc.noise.std_velocity > 0):
        problems.append("the I/O model is deterministic: a scenario with measurement noise is not supported")
    if ctrl is not None and _no_closed_form(ctrl) is not None:
        problems.append(_no_closed_form(ctrl))
    if problems:
        raise UsageError(problems)
    plant_model = model if plant_model is None else plant_model
    info = F.model_info(plant_model)
    kind = "kinematic" if ctrl.output == "velocity" else plant
    blocks = [
        reference_block(sc.reference),
        kinematic_block(model=model, gains=sc.gains, params=sc.params),
        torque_block(controller, model=model, gains=sc.gains, params=sc.params, robust=robust, epsilon=epsilon,
                     true_params=sc.params_at, torque_limit=sc.torque_limit,
                     fierro_lewis=getattr(sc, "fierro_lewis", None)),
        robot_block(model=plant_model, params=sc.params_at, kind=kind),
    ]
    if kind != "kinematic":
        blocks.append(friction_block(sc.friction))
    command = list(VELOCITY_COMMAND if kind == "kinematic" else TORQUE_SIGNALS)
    outputs = [*_pose_names(info), *VELOCITY_SIGNALS, *command, "e1", "e2", "e3", "v_c", "omega_c"]
    ignore = ["vdot_c", "omegadot_c"]  # the kinematic block's rate outputs (inside the torque law)
    return control.interconnect(blocks, inplist=[], outlist=outputs, outputs=outputs, name=name,
                                ignore_outputs=ignore)


def initial_state(scenario: Any, controller: str = "nn", *, model: str = "paper", plant: str = "reduced",
                  sys=None, plant_model: str | None = None) -> np.ndarray:
    """The interconnection's initial state: the scenario's pose and velocity (wheel angles 0),
    then the initial weights ``W0`` for a learning controller."""
    from toolbox.codegen import functions as F
    from toolbox.model.controllers import get_controller

    sc = _scenario(scenario)
    ctrl = get_controller(controller)
    why = _no_closed_form(ctrl)
    if why is not None:
        raise UsageError(why)
    plant_model = model if plant_model is None else plant_model
    info = F.model_info(plant_model)
    n_weights, _, fl_W0 = _weights_layout(ctrl, model, getattr(sc, "fierro_lewis", None))
    q = np.zeros(info.nq)
    q[:3] = [sc.initial.x, sc.initial.y, sc.initial.theta]
    nu = np.array([sc.initial.v, sc.initial.omega])
    if ctrl.output == "velocity":
        xp = q
    elif plant == "full":
        kin = F.compiled(plant_model, "kinematics")
        p = _param_vector(info.parameters, sc.params)
        xp = np.concatenate([q, _flat(kin(q=q, nu=nu, qdot=np.zeros(info.nq), params=p)["qdot_of_nu"])])
    else:
        xp = np.concatenate([q, nu])
    W0 = (list(sc.gains.W0) if fl_W0 is None else list(fl_W0)) if ctrl.learns else []
    if ctrl.learns and len(W0) != n_weights:
        from toolbox.core.broadcast import per_weight

        problems: list[str] = []
        W0 = per_weight("gains.W0", W0, n_weights, problems)  # the one broadcasting rule
        if W0 is None:
            raise UsageError(problems)
    x0 = np.concatenate([xp, np.asarray(W0, dtype=float)])
    if sys is None:
        return x0
    # the interconnection orders states by block ("robot_x", ..., "torque_W1", ...): map by name
    robot = [f"robot_{n}" for n in _robot_state_names(info, ctrl, plant)]
    weights = [f"torque_W{i + 1}" for i in range(len(W0))]
    by_name = dict(zip(robot + weights, x0))
    missing = [n for n in sys.state_labels if n not in by_name]
    if missing or len(by_name) != sys.nstates:  # pragma: no cover - layout invariant
        raise RuntimeError(f"initial state does not match the interconnection's states {sys.state_labels}")
    return np.array([by_name[n] for n in sys.state_labels])


def _robot_state_names(info, ctrl, plant) -> list[str]:
    pose = list(_pose_names(info))
    if ctrl.output == "velocity":
        return pose
    if plant == "full":
        return [*pose, *(f"{c}dot" for c in pose)]
    return [*pose, *VELOCITY_SIGNALS]


def simulate_iosys(scenario: Any, controller: str = "nn", *, T: float | None = None, t_eval=None,
                   model: str = "paper", robust: str = "sign", epsilon: float = 0.05, plant: str = "reduced",
                   rtol: float = 1e-8, atol: float = 1e-10, method: str = "RK45"):
    """``control.input_output_response`` of :func:`closed_loop` from the scenario's initial
    state over ``[0, T]`` (default: the scenario's horizon), reported at ``t_eval`` (default: the
    scenario's step grid up to ``T``).  Returns python-control's ``TimeResponseData``
    (``.outputs`` and ``.states`` by name through ``.output_labels`` / ``.state_labels``)."""
    import control

    sc = _scenario(scenario)
    sys_ = closed_loop(sc, controller, model=model, robust=robust, epsilon=epsilon, plant=plant)
    x0 = initial_state(sc, controller, model=model, plant=plant, sys=sys_)
    if t_eval is None:
        horizon = sc.t_final if T is None else float(T)
        n = int(round(horizon / sc.dt))
        t_eval = np.arange(n + 1) * sc.dt
    t_eval = np.asarray(t_eval, dtype=float)
    return control.input_output_response(
        sys_, t_eval, 0.0, x0, solve_ivp_method=method,
        solve_ivp_kwargs={"rtol": rtol, "atol": atol}, return_states=True)
