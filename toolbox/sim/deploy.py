"""A deployable controller: everything a sampled controller needs, as numbers and CasADi functions for C.

:func:`controller_export` binds a controller to a scenario exactly as
:func:`toolbox.sim.stepwise.make_controller` does and returns a :class:`ControllerExport`: the
step-wise controller's compiled law (the SX function :func:`toolbox.sim.stepwise.build_law`,
renamed), its constants vector ``c`` (gains, switches, parameters, torque limit, dt, settings),
the initial weights, the reference sampled on the scenario's grid (the very rows ``simulate``
and the step-wise controller use, with the payload flag an oracle reads), the scenario's step
``dt`` and the control period.  For the example program it also has the plant of the run:
``plant_step(xp, u, c, s) -> xp_next`` (one RK4 step of ``dt`` with the command held, the
expressions of :func:`toolbox.sim.integrator.build_step`'s zero-order-hold branch, ``s =
[s_payload, s_friction]``), ``plant_output(xp, c, s) -> (q, nu)`` (what the controller
measures), the initial plant state and the event flags per step.

:mod:`toolbox.codegen.controller_c` turns it into C (``python -m toolbox codegen --controller
NAME --scenario S``), :mod:`toolbox.codegen.fmu_cs` into a co-simulation FMU (``python -m toolbox
fmu --controller-only``).  Refused, each with its reason: the NMPC controllers (a solver at every
step: ``codegen --controller nmpc-rti`` exports the RTI solver), a scenario with measurement noise
(the example plant would not reproduce ``simulate``'s noisy run), continuous control (there is no
continuous control in a sampled controller: the period defaults to the scenario's dt, as for
:func:`~toolbox.sim.stepwise.make_controller`).
"""
from __future__ import annotations

from dataclasses import dataclass
from typing import Any

import casadi as ca
import numpy as np

from toolbox.errors import UsageError

__all__ = ["ControllerExport", "controller_export"]


@dataclass(frozen=True)
class ControllerExport:
    """The numbers and functions of a deployable controller (module docstring).

    ``table``: ``(N + 1, 8)``, row ``k`` = the reference at ``t_k = k dt`` (7) and ``s_payload``;
    ``s_friction``: ``(N + 1,)``, the friction-step flag of step ``k`` (the plant's only)."""

    name: str  # C identifier stem
    controller: str
    scenario: str
    model: str
    output: str  # 'torque' | 'velocity'
    law: ca.Function  # law(m, c) -> (u, Wdot, vc), m = [q (nq), nu (2), W (p), ref (7), s_payload]
    constants: np.ndarray
    W0: np.ndarray
    table: np.ndarray
    dt: float
    control_period: float
    hold_every: int
    nq: int
    plant_step: ca.Function  # (xp, u, c, s) -> xp_next
    plant_output: ca.Function  # (xp, c, s) -> (q, nu)
    x0: np.ndarray  # the plant's initial state
    s_friction: np.ndarray
    settings: dict
    q0: np.ndarray  # what the controller measures at t = 0
    nu0: np.ndarray
    coordinates: tuple[str, ...]  # the names of the measured coordinates

    @property
    def n_weights(self) -> int:
        return int(self.W0.size)

    @property
    def n_steps(self) -> int:
        return int(self.table.shape[0] - 1)

    def spec(self, description: str | None = None):
        """The :class:`toolbox.codegen.controller_c.ControllerSpec` of this export."""
        from toolbox.codegen.controller_c import ControllerSpec

        fields = {k: getattr(self, k) for k in ControllerSpec.__dataclass_fields__ if hasattr(self, k)}
        fields["description"] = description if description is not None else (
            f"controller {self.controller!r}, scenario {self.scenario!r}, model {self.model!r}, control period "
            f"{self.control_period!r} s")
        return ControllerSpec(**fields)


def _plant_functions(prep, name: str, cache=None) -> tuple[ca.Function, ca.Function]:
    """``plant_step`` and ``plant_output`` of the run ``prep`` (the simulator's expressions)."""
    from toolbox.codegen import functions as F
    from toolbox.model.plant import Plant
    from toolbox.sim.integrator import _coords, layout

    plan = prep.plan
    cinfo, pinfo = F.model_info(plan.controller_model, cache), F.model_info(plan.plant_model, cache)
    lay = layout(plan, cinfo, pinfo)
    plant = Plant(plan.plant, plan.plant_model)
    nxp = lay.sl("x", "plant").stop - lay.sl("x", "plant").start
    xp = ca.SX.sym("xp", nxp)
    uc = ca.SX.sym("u", 2)
    c = ca.SX.sym("c", lay.size("c"))
    s = ca.SX.sym("s", 2)
    Cc = lambda n: c[lay.sl("c", n)]  # noqa: E731
    p_before, p_after = Cc("params_before"), Cc("params_after")
    p_true = p_before + s[0] * (p_after - p_before)
    fr = Cc("friction")
    levels = fr[0:2] + s[1] * fr[2]
    h = Cc("dt")

    def deriv(x, u):  # toolbox.sim.integrator.build_step's deriv
        if plant.kind == "kinematic":
            return plant.rhs(x, u, pinfo, p_true, ca.SX.zeros(2), cache)
        nu_true = plant.velocities(x, pinfo, p_true, cache=cache)
        return plant.rhs(x, u, pinfo, p_true, levels * ca.sign(nu_true), cache)

    k1 = deriv(xp, uc)
    k2 = deriv(xp + h / 2 * k1, uc)
    k3 = deriv(xp + h / 2 * k2, uc)
    k4 = deriv(xp + h * k3, uc)
    xp1 = xp + h / 6 * (k1 + 2 * k2 + 2 * k3 + k4)
    step = ca.Function(f"{name}_plant_step", [xp, uc, c, s], [xp1], ["xp", "u", "c", "s"], ["xp_next"])
    q_m = _coords(plant.coordinates(xp, pinfo), cinfo.nq)
    nu_m = plant.velocities(xp, pinfo, p_true, u=ca.SX.zeros(2), cache=cache) if plant.kind != "kinematic" \
        else ca.SX.zeros(2)
    out = ca.Function(f"{name}_plant_output", [xp, c, s], [q_m, nu_m], ["xp", "c", "s"], ["q", "nu"])
    return step, out


def controller_export(controller: str, *, scenario, model: Any = "paper", name: str | None = None, cache=None,
                      **options: Any) -> ControllerExport:
    """The :class:`ControllerExport` of ``controller`` on ``scenario`` (arguments as for
    :func:`toolbox.sim.stepwise.make_controller`; ``name``: the C stem, default
    ``<controller>`` with ``_`` for ``-``).  Every problem is named in one
    :class:`~toolbox.errors.UsageError`."""
    from toolbox.codegen import functions as F
    from toolbox.model.controllers import CONTROLLERS, get_controller
    from toolbox.sim import simulate as S
    from toolbox.sim.stepwise import build_law, law_plan, make_controller

    problems: list[str] = []
    if controller in CONTROLLERS and get_controller(controller).engine == "solver":
        problems.append(f"controller {controller!r} solves an optimal control problem at every step: it has no "
                        "closed-form law to export as a controller; `codegen --controller nmpc-rti` exports its "
                        "RTI solver (a QP solver in C), the others' NLP functions")
    ctl = None
    try:
        if not problems:
            ctl = make_controller(controller, scenario=scenario, model=model, cache=cache, **options)
    except UsageError as exc:
        problems.extend(exc.problems)
    if ctl is not None:
        scn = ctl.scenario
        if scn.noise is not None and (scn.noise.std_pose > 0 or scn.noise.std_velocity > 0):
            problems.append(f"scenario {scn.name!r} has measurement noise: the exported example plant measures "
                            "without noise and would not reproduce simulate(); override it: --set noise=null")
    if problems or ctl is None:
        raise UsageError(list(dict.fromkeys(problems)))
    prep = ctl._prep
    stem = name or F._ident(controller.replace("-", "_"))
    law0 = build_law(law_plan(prep.plan), prep.controller, cache if cache is not None else F.default_cache())
    m, c = ca.SX.sym("m", law0.nnz_in(0)), ca.SX.sym("c", law0.nnz_in(1))
    law = ca.Function(f"{stem}_law", [m, c], law0.call([m, c]), ["m", "c"], ["u", "Wdot", "vc"])
    table = np.column_stack([ctl._ref, ctl._s_payload])
    from toolbox.sim.integrator import layout

    lay = layout(prep.plan, ctl.cinfo, ctl.pinfo)
    x0, _ = S._constants(prep, lay)
    plant_step, plant_output = _plant_functions(prep, stem, cache)
    xp0 = np.array(x0[lay.sl("x", "plant")], dtype=float)
    q0, nu0 = (np.array(v, dtype=float).ravel() for v in plant_output(xp0, ctl.constants,
                                                                      [table[0, 7], ctl._s_friction[0]]))
    return ControllerExport(
        name=stem, controller=ctl.name, scenario=scn.name, model=str(ctl.model), output=ctl.output, law=law,
        constants=np.array(ctl.constants, dtype=float), W0=np.array(ctl.settings.W0, dtype=float),
        table=np.ascontiguousarray(table, dtype=float), dt=ctl.dt, control_period=ctl.control_period,
        hold_every=int(prep.hold_every), nq=ctl.nq, plant_step=plant_step, plant_output=plant_output,
        x0=xp0, s_friction=np.array(ctl._s_friction, dtype=float), settings=ctl.settings.to_dict(), q0=q0,
        nu0=nu0, coordinates=tuple(ctl.cinfo.coordinates))
