"""A contact-physics plant: the robot model as an MJCF, stepped by MuJoCo, with a toolbox controller
closed around it (``simulate(..., plant="mujoco")``; the optional dependency ``mujoco>=3.3``).

The toolbox's own plants assume that the wheels roll without slipping (the constraints of the
model).  Here nothing holds them but friction: the chassis is a free body, the wheels are
bodies on hinges with their spin inertia, spheres of the wheel radius touching a floor plane
with Coulomb friction ``mu`` (MuJoCo's soft contacts), driven by torque motors.  Where the
traction a wheel needs exceeds ``mu`` times its normal load it slips, and the controller -- the
same compiled law as in :mod:`toolbox.sim.stepwise` -- sees the consequences in its measurements.

The MJCF (:func:`mjcf_from_model`) is generated from the robot model (any model of the
supported class, evaluated at the scenario's parameters):

* ``chassis``: a free body whose frame origin is the pose point ``(x, y)`` at the height of the
  wheel axle; mass, mass-centre position and yaw inertia such that chassis + wheels have the
  model's total mass, mass centre and yaw inertia about it (the model's bodies summed; the
  wheels' mass ``contact.wheel_mass`` is taken from the chassis).  Roll and pitch inertia,
  which a planar model has not, are 0.6 x the yaw inertia (a choice; the casters hold the
  chassis level).
* one wheel per input: a ``Force`` input at a point (``scale = 1/r``) or a ``Torque`` input on a
  spin angle of a body (its rolling constraint gives ``r``); a sphere of radius ``r`` on a hinge
  about the robot's lateral axis, spin inertia the model's (``paper-wheels``: ``I_w``) or
  ``contact.wheel_inertia`` where the model has none; a ``<motor>`` on the hinge (positive torque
  drives forward), ``ctrlrange`` from ``contact.motor_torque_limit``.
* casters: frictionless spheres (``contact.casters``; default one ``R`` ahead of and one ``R``
  behind the axle midpoint) ``contact.caster_gap`` above the floor at rest: they catch the
  chassis' pitch (the motors' reaction torque) and carry no load at rest.
* every contact is an explicit ``<pair>`` with the floor: wheels with ``mu`` and the scenario's
  ``solref`` / ``solimp``, casters with ``condim = 1`` (normal force only).

Measurement noise (``[noise]``): Gaussian, added to the pose and speeds the controller is given at
each control step (seeded by ``noise.seed``; not the no-slip simulator's sequence).

Events: the payload change sets the chassis' mass, mass centre and inertia from the new ``m``
and ``I`` at its time; the Coulomb friction (39) of ``[friction]`` (with its step) acts as in the
toolbox's plants, a force ``-(f1 + f(t)) sgn v`` along the heading at the pose point and a torque
``-(f2 + f(t)) sgn omega`` (MuJoCo's ``xfrc_applied``); ``contact.mu_step`` changes the floor's
friction coefficient.

Measured (:meth:`MujocoPlant.measure`): the pose ``x, y, theta`` of the pose point (theta
continuous) and ``v`` (its forward speed), ``omega`` (the heading rate); the controller gets the
pose only.  Further signals (:meth:`MujocoPlant.signals`, the result's extras): ``slip_speed``
(N+1, 2) the horizontal speed of each wheel's material contact point, ``normal_force`` (N+1, 2),
``wheel_speed`` (N+1, 2) the hinges' rates, ``slipping`` (N+1, 2) 1 while ``slip_speed >
contact.slip_threshold``.  A run ends with a divergence reason: ``wheel runaway`` (a wheel faster
than ``contact.runaway_speed``), ``left the floor`` (the chassis tilted by more than 30 degrees,
or no wheel touched the floor for 0.1 s), ``non-finite state``.

The loop (:func:`simulate_mujoco`): every control period ``ctl.step(t, pose, nu)``; each scenario
step ``dt`` is ``contact.substeps`` MuJoCo steps (``implicitfast`` integrator) with the torque
held; samples on the scenario's grid, so :func:`toolbox.analysis.metrics.compute_metrics`
works on the result as on any other.
"""
from __future__ import annotations

import dataclasses
import math
import time
from dataclasses import dataclass
from typing import Any

import numpy as np

from toolbox.core import checks
from toolbox.errors import UsageError
from toolbox.model.contact_settings import ContactSettings

__all__ = ["RobotGeometry", "Wheel", "robot_geometry", "mjcf_from_model", "MujocoPlant", "simulate_mujoco",
           "DIVERGENCE_REASONS", "GRAVITY"]

GRAVITY = 9.81
#: the reasons a MuJoCo run ends early
DIVERGENCE_REASONS = ("wheel runaway", "left the floor", "non-finite state")
#: the chassis tilted by more than this (rad) has left the floor
MAX_TILT = math.radians(30.0)
#: no wheel on the floor for this long (s) is leaving the floor
AIRBORNE_TIME = 0.1
#: roll and pitch inertia of the chassis as a fraction of its yaw inertia (a choice)
TILT_INERTIA = 0.6
#: the casters' contact time constant as a multiple of the wheels': CASTER_SOFTNESS^2 times softer, so
#: that casters touching the floor carry ~1 % of the weight at rest (the wheels the rest) yet hold the
#: chassis level under the motors' reaction torque without impacts (a caster above the floor, caught
#: by the chassis' pitch, unloads both wheels for a few steps when it lands)
CASTER_SOFTNESS = 10.0
#: a wheel's spin inertia where the model has none and contact.wheel_inertia is not given: two wheels
#: add this fraction of the robot's mass in forward motion (2 I_w / r^2 = fraction m)
WHEEL_INERTIA_FRACTION = 0.01
#: a state entry beyond this is a divergence (as the toolbox's simulator)
STATE_LIMIT = 1e6


# --------------------------------------------------------------------------- the robot as numbers


@dataclass(frozen=True)
class Wheel:
    """A driven wheel: contact point ``(x, y)`` (robot frame, from the pose point), radius,
    spin inertia (None: the model has none), direction (+1: a positive input drives forward)."""

    name: str
    x: float
    y: float
    radius: float
    spin_inertia: float | None
    sign: float = 1.0


@dataclass(frozen=True)
class RobotGeometry:
    """The model's numbers: total mass, mass centre ``(gx, gy)`` (robot frame), yaw inertia about
    the mass centre, the wheels (right, left: the inputs' order)."""

    mass: float
    gx: float
    gy: float
    inertia: float
    wheels: tuple[Wheel, ...]


def _values(model: str, scenario, plant_params=None) -> dict[str, float]:
    from toolbox.codegen.functions import EXTRA_PARAM_DEFAULTS
    from toolbox.model import loader

    return {**EXTRA_PARAM_DEFAULTS, **loader.scenario_parameter_values(model, scenario), **dict(plant_params or {})}


def robot_geometry(model: str, values: dict[str, float]) -> RobotGeometry:
    """The numbers of ``model`` (a resolved model handle) at the parameter ``values``: its bodies
    summed (mass, mass centre, yaw inertia about it) and its wheels (see the module docstring).
    A model whose inputs are not wheels (a ``Force`` at a point along the heading, or a ``Torque``
    on a spin angle with a rolling constraint) is a :class:`UsageError` naming it."""
    import sympy as sp

    from toolbox.model import loader

    rm = loader.load_model(model)
    subs = {p: values[str(p)] for p in rm.parameters if str(p) in values}
    problems: list[str] = []

    def num(expr, what):
        try:
            v = float(sp.sympify(expr).subs(subs))
        except (TypeError, ValueError):
            problems.append(f"model {rm.name!r}: {what} = {expr} is not a number at the scenario's parameters")
            return 0.0
        return v

    masses, coms, inertias = [], [], []
    spins: dict[Any, tuple[float, tuple[float, float]]] = {}
    for b in rm.bodies:
        m = num(b.mass, f"mass of {b.name}")
        c = (num(b.com[0], f"mass centre of {b.name}"), num(b.com[1], f"mass centre of {b.name}"))
        masses.append(m)
        coms.append(c)
        inertias.append(num(b.inertia, f"inertia of {b.name}"))
        for I_s, angle in b.spins:
            spins[angle] = (num(I_s, f"spin inertia of {b.name}"), c)
    M = sum(masses)
    if not M > 0:
        problems.append(f"model {rm.name!r}: total mass {M!r} must be > 0")
        M = 1.0
    gx = sum(m * c[0] for m, c in zip(masses, coms)) / M
    gy = sum(m * c[1] for m, c in zip(masses, coms)) / M
    IG = sum(i + m * ((c[0] - gx) ** 2 + (c[1] - gy) ** 2) for m, c, i in zip(masses, coms, inertias))
    rates = {c.symbol: c.rate for c in rm.coordinates}
    wheels = []
    for k, inp in enumerate(rm.inputs):
        name = ("right", "left")[k] if k < 2 else f"wheel{k}"
        kind = type(inp).__name__
        if kind == "Force":
            d = (num(inp.direction[0], "direction"), num(inp.direction[1], "direction"))
            scale = num(inp.scale, f"scale of input {inp.input}")
            if abs(d[1]) > 1e-12 or not d[0] > 0 or not scale > 0:
                problems.append(f"model {rm.name!r}: input {inp.input} is not a wheel (a force along the heading, "
                                f"direction (1, 0), scale 1/r > 0; got direction {d}, scale {scale})")
                continue
            p = (num(inp.point[0], "wheel point"), num(inp.point[1], "wheel point"))
            wheels.append(Wheel(name, p[0], p[1], 1.0 / (scale * d[0]), None))
        elif kind == "Torque":
            angle = inp.angle
            if angle not in spins or angle not in rates:
                problems.append(f"model {rm.name!r}: input {inp.input} acts on {angle}, which is not the spin angle "
                                "of a body (a wheel)")
                continue
            I_s, c = spins[angle]
            rate = rates[angle]
            coef = None
            for con in rm.constraints:
                e = sp.expand(con)
                if e.has(rate):
                    coef = num(e.coeff(rate), f"rolling constraint of {angle}")
                    break
            if coef is None or coef == 0:
                problems.append(f"model {rm.name!r}: no rolling constraint gives the radius of the wheel of {angle}")
                continue
            wheels.append(Wheel(name, c[0], c[1], abs(coef), I_s, 1.0 if coef < 0 else -1.0))
        else:
            problems.append(f"model {rm.name!r}: input {inp.input} ({kind}) is not a wheel")
    if len(wheels) != 2 and not problems:
        problems.append(f"model {rm.name!r}: the MuJoCo plant needs two wheels, the model has {len(wheels)}")
    if problems:
        raise UsageError(problems)
    return RobotGeometry(M, gx, gy, IG, tuple(wheels))


# --------------------------------------------------------------------------- MJCF


@dataclass(frozen=True)
class _Layout:
    """The numbers the MJCF is written from (and the payload change rewrites)."""

    geometry: RobotGeometry
    z0: float  # height of the chassis frame (the axle)
    chassis_mass: float
    chassis_com: tuple[float, float]
    chassis_inertia: float  # yaw, about the chassis' own mass centre
    wheel_mass: float
    wheel_spin: tuple[float, ...]
    wheel_yaw: tuple[float, ...]  # each wheel's own inertia about the vertical
    casters: tuple[tuple[float, float], ...]


def _layout(geo: RobotGeometry, contact: ContactSettings) -> _Layout:
    mw = contact.wheel_mass
    n = len(geo.wheels)
    mc = geo.mass - n * mw
    problems = []
    if not mc > 0:
        problems.append(f"contact.wheel_mass = {mw!r}: {n} wheels weigh more than the robot ({geo.mass:g} kg)")
        mc = geo.mass
        mw = 0.0
    spin = tuple(w.spin_inertia if w.spin_inertia is not None else
                 contact.wheel_inertia if contact.wheel_inertia is not None else
                 WHEEL_INERTIA_FRACTION / 2 * geo.mass * w.radius**2 for w in geo.wheels)
    yaw = tuple(TILT_INERTIA * s for s in spin)  # a disc: diametral = spin / 2; 0.6 keeps the triangle rule
    cx = (geo.mass * geo.gx - mw * sum(w.x for w in geo.wheels)) / mc
    cy = (geo.mass * geo.gy - mw * sum(w.y for w in geo.wheels)) / mc
    wheel_part = sum(mw * ((w.x - geo.gx) ** 2 + (w.y - geo.gy) ** 2) + yw for w, yw in zip(geo.wheels, yaw))
    Ic = geo.inertia - wheel_part - mc * ((cx - geo.gx) ** 2 + (cy - geo.gy) ** 2)
    if not Ic > 0:
        problems.append(f"contact.wheel_mass = {mw!r}: the wheels alone have more yaw inertia ({wheel_part:.4g} kg m^2) "
                        f"than the robot ({geo.inertia:.4g} kg m^2); give a smaller wheel mass")
    if problems:
        raise UsageError(problems)
    z0 = max(w.radius for w in geo.wheels)
    ax = sum(w.x for w in geo.wheels) / n
    ay = sum(w.y for w in geo.wheels) / n
    half = 0.5 * math.hypot(geo.wheels[0].x - geo.wheels[1].x, geo.wheels[0].y - geo.wheels[1].y)
    rel = contact.casters or ((half, 0.0), (-half, 0.0))
    casters = tuple((ax + a, ay + b) for a, b in rel)
    return _Layout(geo, z0, mc, (cx, cy), Ic, mw, spin, yaw, casters)


def _f(x: float) -> str:
    return repr(float(x))


def mjcf_from_model(model: str, values: dict[str, float], contact: ContactSettings | None = None, *,
                    dt: float = 1e-3) -> str:
    """The MJCF (XML text) of ``model`` at the parameter ``values`` with the contact settings
    (see the module docstring); MuJoCo's timestep is ``dt / contact.substeps``."""
    contact = contact or ContactSettings()
    lay = _layout(robot_geometry(model, values), contact)
    return _mjcf(lay, contact, dt)


def _mjcf(lay: _Layout, contact: ContactSettings, dt: float) -> str:
    h = dt / contact.substeps
    z0 = lay.z0
    Ic = lay.chassis_inertia
    tilt = TILT_INERTIA * Ic
    sr = " ".join(_f(v) for v in (contact.solref or (4.0 * h, 1.0)))
    si = " ".join(_f(v) for v in contact.solimp)
    tc, zeta = contact.solref or (4.0 * h, 1.0)
    src = f"{_f(CASTER_SOFTNESS * tc)} {_f(zeta)}"
    mu = contact.mu
    out = [
        '<mujoco model="nhbot">',
        '  <compiler angle="radian" inertiafromgeom="false"/>',
        f'  <option timestep="{_f(h)}" gravity="0 0 {_f(-GRAVITY)}" integrator="implicitfast" '
        f'cone="{contact.cone}" noslip_iterations="{contact.noslip_iterations}"/>',
        '  <worldbody>',
        '    <geom name="floor" type="plane" size="0 0 1" contype="0" conaffinity="0"/>',
        f'    <body name="chassis" pos="0 0 {_f(z0)}">',
        '      <freejoint name="root"/>',
        f'      <inertial pos="{_f(lay.chassis_com[0])} {_f(lay.chassis_com[1])} 0" mass="{_f(lay.chassis_mass)}" '
        f'diaginertia="{_f(tilt)} {_f(tilt)} {_f(Ic)}"/>',
    ]
    for i, (x, y) in enumerate(lay.casters):
        rc = contact.caster_radius
        out.append(f'      <geom name="caster{i}" type="sphere" size="{_f(rc)}" '
                   f'pos="{_f(x)} {_f(y)} {_f(rc + contact.caster_gap - z0)}" contype="0" conaffinity="0"/>')
    for w, spin, yaw in zip(lay.geometry.wheels, lay.wheel_spin, lay.wheel_yaw):
        mw = max(lay.wheel_mass, 1e-9)
        out += [
            f'      <body name="wheel_{w.name}" pos="{_f(w.x)} {_f(w.y)} {_f(w.radius - z0)}">',
            f'        <joint name="hinge_{w.name}" type="hinge" axis="0 {_f(w.sign)} 0"/>',
            f'        <inertial pos="0 0 0" mass="{_f(mw)}" diaginertia="{_f(yaw)} {_f(spin)} {_f(yaw)}"/>',
            f'        <geom name="tyre_{w.name}" type="sphere" size="{_f(w.radius)}" contype="0" conaffinity="0"/>',
            '      </body>',
        ]
    out += ['    </body>', '  </worldbody>', '  <contact>']
    for w in lay.geometry.wheels:
        out.append(f'    <pair geom1="floor" geom2="tyre_{w.name}" condim="3" friction="{_f(mu)} {_f(mu)} 0 0 0" '
                   f'solref="{sr}" solimp="{si}"/>')
    for i in range(len(lay.casters)):
        out.append(f'    <pair geom1="floor" geom2="caster{i}" condim="1" solref="{src}" solimp="{si}"/>')
    out += ['  </contact>', '  <actuator>']
    lim = contact.motor_torque_limit
    for w in lay.geometry.wheels:
        rng = f' ctrllimited="true" ctrlrange="{_f(-lim)} {_f(lim)}"' if lim > 0 else ' ctrllimited="false"'
        out.append(f'    <motor name="motor_{w.name}" joint="hinge_{w.name}" gear="1"{rng}/>')
    out += ['  </actuator>', '</mujoco>', '']
    return "\n".join(out)


# --------------------------------------------------------------------------- the plant


def _mujoco():
    try:
        import mujoco
    except ImportError as exc:  # pragma: no cover - mujoco is in the lock file
        raise UsageError(["plant 'mujoco' needs the optional dependency mujoco>=3.3 "
                          "(pip install 'nhbot[mujoco]')"]) from exc
    return mujoco


class MujocoPlant:
    """The robot in MuJoCo: ``reset(q0, nu0)``, ``step(tau, dt)``, ``measure() -> (q, nu)``,
    ``signals()`` (see the module docstring).  ``model`` a resolved model handle, ``values`` its
    parameters; ``friction``: the scenario's :class:`~toolbox.model.scenario.Friction` or None."""

    def __init__(self, model: str, values: dict[str, float], contact: ContactSettings | None = None, *,
                 dt: float = 1e-3, friction=None):
        mj = _mujoco()
        self._mj = mj
        self.contact = contact or ContactSettings()
        self.model_name = model
        self.values = dict(values)
        self._lay = _layout(robot_geometry(model, values), self.contact)
        self.xml = _mjcf(self._lay, self.contact, dt)
        self.m = mj.MjModel.from_xml_string(self.xml)
        self.d = mj.MjData(self.m)
        self.timestep = float(self.m.opt.timestep)
        self.friction = friction
        self._friction_offset = 0.0
        self._chassis = mj.mj_name2id(self.m, mj.mjtObj.mjOBJ_BODY, "chassis")
        wheels = self._lay.geometry.wheels
        self._wheel_bodies = [mj.mj_name2id(self.m, mj.mjtObj.mjOBJ_BODY, f"wheel_{w.name}") for w in wheels]
        self._tyres = [mj.mj_name2id(self.m, mj.mjtObj.mjOBJ_GEOM, f"tyre_{w.name}") for w in wheels]
        self._hinge_dof = [int(self.m.jnt_dofadr[mj.mj_name2id(self.m, mj.mjtObj.mjOBJ_JOINT, f"hinge_{w.name}")])
                           for w in wheels]
        self._hinge_qpos = [int(self.m.jnt_qposadr[mj.mj_name2id(self.m, mj.mjtObj.mjOBJ_JOINT, f"hinge_{w.name}")])
                            for w in wheels]
        # the wheels' <pair>s (MuJoCo orders the pairs by their geoms, not as written)
        self._wheel_pairs = [i for i in range(self.m.npair)
                             if {int(self.m.pair_geom1[i]), int(self.m.pair_geom2[i])} & set(self._tyres)]
        self._radius = np.array([w.radius for w in wheels])
        self._sign = np.array([w.sign for w in wheels])
        self._tyre_index = {int(g): i for i, g in enumerate(self._tyres)}
        self._theta = 0.0
        self._elliptic = self.contact.cone == "elliptic"
        self._vel6 = np.zeros(6)
        self._force6 = np.zeros(6)

    # -- events
    def set_mu(self, mu: float) -> None:
        """The floor's friction coefficient (the wheels' contact pairs)."""
        for i in self._wheel_pairs:
            self.m.pair_friction[i, 0] = mu
            self.m.pair_friction[i, 1] = mu

    def set_mass(self, m: float, I: float) -> None:  # noqa: E741 - the paper's symbol
        """A payload change: the model's ``m`` and ``I`` become these (chassis recomputed)."""
        vals = {**self.values, "m": m, "I": I}
        lay = _layout(robot_geometry(self.model_name, vals), self.contact)
        b = self._chassis
        self.m.body_mass[b] = lay.chassis_mass
        self.m.body_ipos[b, :2] = lay.chassis_com
        self.m.body_inertia[b] = (TILT_INERTIA * lay.chassis_inertia,) * 2 + (lay.chassis_inertia,)
        # the model's derived constants (subtree masses, the solver's inverse weights) for the new mass;
        # mj_setConst works on a data at qpos0, so not on the run's own
        self._mj.mj_setConst(self.m, self._mj.MjData(self.m))

    def set_friction_offset(self, f: float) -> None:
        """The Coulomb friction's step ``f(t)`` (eq. 39)."""
        self._friction_offset = float(f)

    # -- state
    def reset(self, q0, nu0) -> None:
        """Pose ``q0 = (x, y, theta)`` of the pose point, speeds ``nu0 = (v, omega)``, wheels rolling."""
        mj, m, d = self._mj, self.m, self.d
        mj.mj_resetData(m, d)
        x, y, th = (float(v) for v in q0[:3])
        v, w = (float(s) for s in nu0)
        d.qpos[0:3] = (x, y, self._lay.z0)
        d.qpos[3:7] = (math.cos(th / 2), 0.0, 0.0, math.sin(th / 2))
        geo = self._lay.geometry
        ax = sum(wh.x for wh in geo.wheels) / len(geo.wheels)
        ay = sum(wh.y for wh in geo.wheels) / len(geo.wheels)
        # rolling without slip: the axle midpoint A moves along the heading at v_A, a point P at
        # v_A h + omega z x (P - A), so the pose point's forward speed is v = v_A + omega ay
        vA = v - w * ay
        c, s = math.cos(th), math.sin(th)
        vx_b, vy_b = vA - w * (0.0 - ay), w * (0.0 - ax)  # robot frame velocity of the pose point
        d.qvel[0:3] = (c * vx_b - s * vy_b, s * vx_b + c * vy_b, 0.0)
        d.qvel[3:6] = (0.0, 0.0, w)
        for wh, dof in zip(geo.wheels, self._hinge_dof):
            d.qvel[dof] = wh.sign * (vA - w * (wh.y - ay)) / wh.radius
        self._theta = th
        self._friction_offset = 0.0
        self._settle()

    def _total_normal(self) -> float:
        mj, m, d = self._mj, self.m, self.d
        mj.mj_forward(m, d)
        total = 0.0
        for j in range(d.ncon):
            mj.mj_contactForce(m, d, j, self._force6)
            total += self._force6[0]
        return total

    def _settle(self) -> None:
        """Sink the robot into the (soft) floor to where the contacts carry its weight, so that the
        run does not start with a drop (bisection on the height, 40 halvings of ``r / 10``)."""
        weight = float(np.sum(self.m.body_mass)) * GRAVITY
        z_hi = self._lay.z0
        z_lo = z_hi - 0.1 * min(self._radius)
        for _ in range(40):
            mid = 0.5 * (z_lo + z_hi)
            self.d.qpos[2] = mid
            if self._total_normal() > weight:
                z_lo = mid
            else:
                z_hi = mid
        self.d.qpos[2] = 0.5 * (z_lo + z_hi)
        self._mj.mj_forward(self.m, self.d)

    def step(self, tau, dt: float) -> None:
        """Hold the wheel torques ``tau`` for ``dt`` (a whole number of MuJoCo steps)."""
        n = max(1, round(dt / self.timestep))
        mj, m, d = self._mj, self.m, self.d
        lim = self.contact.motor_speed_limit
        u = np.asarray(tau, dtype=float) * self._sign
        d.ctrl[:] = u
        step, friction = mj.mj_step, self.friction is not None
        for _ in range(n):
            if lim > 0:
                speed = d.qvel[self._hinge_dof]
                d.ctrl[:] = np.where((np.abs(speed) >= lim) & (u * speed > 0), 0.0, u)
            if friction:
                self._apply_friction()
            step(m, d)
        self._track_heading()

    def _apply_friction(self) -> None:
        d = self.d
        fo = self._friction_offset
        f1, f2 = self.friction.f1 + fo, self.friction.f2 + fo
        th = self._heading()
        c, s = math.cos(th), math.sin(th)
        qv = d.qvel
        v = float(c * qv[0] + s * qv[1])
        w = self._omega()
        sv = (v > 0) - (v < 0)
        sw = (w > 0) - (w < 0)
        fx, fy = -f1 * sv * c, -f1 * sv * s
        b = self._chassis
        p, g = d.xpos[b], d.xipos[b]
        ax, ay, az = p[0] - g[0], p[1] - g[1], p[2] - g[2]  # the pose point from the chassis' mass centre
        # force at the pose point = force at the mass centre + (arm x F); plus the torque -f2 sgn omega
        d.xfrc_applied[b] = (fx, fy, 0.0, -az * fy, az * fx, ax * fy - ay * fx - f2 * sw)

    def _heading(self) -> float:
        qw, qx, qy, qz = self.d.qpos[3:7]
        return math.atan2(2.0 * (qw * qz + qx * qy), 1.0 - 2.0 * (qy * qy + qz * qz))

    def _track_heading(self) -> None:
        yaw = self._heading()
        self._theta += (yaw - self._theta + math.pi) % (2.0 * math.pi) - math.pi

    def _omega(self) -> float:
        R, w = self.d.xmat[self._chassis], self.d.qvel
        return float(R[6] * w[3] + R[7] * w[4] + R[8] * w[5])

    def measure(self) -> tuple[np.ndarray, np.ndarray]:
        """``(q, nu)``: the pose ``[x, y, theta]`` of the pose point (theta continuous) and ``[v, omega]``."""
        d = self.d
        th = self._theta
        v = math.cos(th) * d.qvel[0] + math.sin(th) * d.qvel[1]
        return np.array([d.qpos[0], d.qpos[1], th]), np.array([v, self._omega()])

    def wheel_speeds(self) -> np.ndarray:
        return self.d.qvel[self._hinge_dof] * self._sign

    def signals(self) -> dict[str, np.ndarray]:
        """``slip_speed``, ``normal_force``, ``wheel_speed`` (one entry per wheel) and ``tilt`` (rad)."""
        mj, m, d = self._mj, self.m, self.d
        slip = np.zeros(len(self._tyres))
        vel, body = self._vel6, mj.mjtObj.mjOBJ_BODY
        for i, b in enumerate(self._wheel_bodies):
            mj.mj_objectVelocity(m, d, body, b, vel, 0)
            r = -self._radius[i]  # the material point below the centre: v + omega x (0, 0, -r)
            slip[i] = math.hypot(vel[3] + vel[1] * r, vel[4] - vel[0] * r)
        normal = np.zeros(len(self._tyres))
        n = d.ncon
        if n:
            con = d.contact
            pairs, adr, dim = con.geom.tolist(), con.efc_address.tolist(), con.dim.tolist()
            f = d.efc_force
            elliptic, tyre = self._elliptic, self._tyre_index
            for j in range(n):
                g1, g2 = pairs[j]
                i = tyre.get(g1, tyre.get(g2))
                if i is None:
                    continue
                a = adr[j]
                # the normal force: the first row of an elliptic cone, the sum of a pyramid's edges
                normal[i] += f[a] if elliptic or dim[j] == 1 else float(np.sum(f[a:a + 2 * (dim[j] - 1)]))
        tilt = math.acos(max(-1.0, min(1.0, float(d.xmat[self._chassis, 8]))))
        return {"slip_speed": slip, "normal_force": normal, "wheel_speed": self.wheel_speeds(), "tilt": tilt}


# --------------------------------------------------------------------------- the closed loop


def _runaway_speed(scn, geo: RobotGeometry, contact: ContactSettings) -> float:
    if contact.runaway_speed > 0:
        return contact.runaway_speed
    ref = scn.reference.sample(scn.time_grid())
    v, w = np.abs(ref[:, 3]).max(), np.abs(ref[:, 4]).max()
    reach = max(math.hypot(wh.x, wh.y) for wh in geo.wheels) + 1e-12
    rmin = min(wh.radius for wh in geo.wheels)
    return 10.0 * (v + reach * w) / rmin + 10.0 / rmin  # + 10 m/s / r: a robot at rest gets a finite bound


def simulate_mujoco(*, scenario, controller: str, plant_model: Any = "paper", controller_model: Any = "paper",
                    cache=None, record_every: int = 1, anti_windup: bool = False, weight_bound: float | None = None,
                    **options: Any):
    """The closed loop of ``controller`` around the MuJoCo plant of ``plant_model`` on ``scenario``
    (see the module docstring): a :class:`~toolbox.sim.result.SimulationResult` with the extras
    ``slip_speed``, ``normal_force``, ``wheel_speed``, ``slipping`` and ``settings["contact"]``
    (the settings used, the divergence reason, the MuJoCo timestep, the wall time).
    ``options``: those of :func:`toolbox.sim.stepwise.make_controller` (``control_period``,
    ``robust``, ``gamma``, ``W0``, ``overrides``, ``plant_params``, ``controller_params``,
    ``torque_limit``, ...).

    Two guards of the learning laws against slipping wheels (controller options of this loop;
    both act on the step-wise controller's state between steps, :meth:`StepwiseController.reset`):
    ``anti_windup``: learning frozen while the command is saturated (a wheel torque at the
    torque limit: the weight rate of that step is set to 0, so the weights hold until the
    command leaves the limit); ``weight_bound``: the projection of ``W`` onto the ball ``|W| <=
    weight_bound`` at each control step (the weights are scaled back onto it and the outward part of
    the rate is removed; between steps the held rate may carry them past it by one period's change)."""
    from toolbox.model import loader
    from toolbox.sim.result import SimulationResult
    from toolbox.sim.stepwise import OPTIONS, make_controller

    problems: list[str] = []
    ignored = {"engine", "memory_limit", "lyapunov", "plant"}
    unknown = sorted(set(options) - set(OPTIONS) - ignored)
    if unknown:
        problems.append(f"option(s) {', '.join(unknown)} do not apply to the mujoco plant "
                        f"(valid: {', '.join(sorted((*OPTIONS, 'record_every')))})")
    if options.get("lyapunov"):
        problems.append("lyapunov: the mujoco plant records no Lyapunov function (its state is not the model's)")
    if options.get("plant", "mujoco") != "mujoco":
        problems.append(f"simulate_mujoco runs plant 'mujoco', got plant={options['plant']!r}")
    every = checks.integer("record_every", record_every, problems, minimum=1)
    if not isinstance(anti_windup, bool):
        problems.append(f"anti_windup must be true or false, got {checks.show(anti_windup)}")
    if weight_bound is not None:
        weight_bound = checks.finite_positive("weight_bound", weight_bound, problems)
    pm = loader.model_handle("plant_model", plant_model, problems)
    cm = loader.model_handle("controller_model", controller_model, problems)
    kw = {k: v for k, v in options.items() if k in OPTIONS and k != "plant_model" and v is not None}
    ctl = None
    if pm is not None and cm is not None and not unknown:
        try:
            ctl = make_controller(controller, scenario=scenario, model=cm, cache=cache, plant_model=pm, **kw)
        except UsageError as exc:
            problems.extend(exc.problems)
    if ctl is not None and ctl.output != "torque":
        problems.append(f"controller {controller!r} commands velocities; the mujoco plant is driven by wheel torques "
                        "(use a torque controller)")
    if ctl is not None and (anti_windup or weight_bound is not None) and ctl.n_weights == 0:
        problems.append(f"anti_windup / weight_bound: controller {controller!r} has no weights to guard")
    tlim = None
    if ctl is not None:
        tlim = options.get("torque_limit") or ctl.scenario.torque_limit
        if anti_windup and tlim is None:
            problems.append("anti_windup needs a torque limit (torque_limit, or the scenario's): learning is frozen "
                            "while the command sits at it")
    if problems:
        raise UsageError(list(dict.fromkeys(problems)))
    scn = ctl.scenario
    contact = scn.contact or ContactSettings()
    values = _values(pm, scn, options.get("plant_params"))
    dt = float(scn.dt)
    plant = MujocoPlant(pm, values, contact, dt=dt, friction=scn.friction)
    geo = plant._lay.geometry
    runaway = _runaway_speed(scn, geo, contact)
    N = scn.n_steps
    H = max(1, round(ctl.control_period / dt))
    nw = ctl.n_weights
    t = scn.time_grid()
    Q = np.full((N + 1, 3), np.nan)
    NU = np.full((N + 1, 2), np.nan)
    Wr = np.full((N + 1, nw), np.nan)
    VC = np.full((N + 1, 2), np.nan)
    TAU = np.full((N, 2), np.nan)
    nwh = len(geo.wheels)
    SLIP, NF, WS = (np.full((N + 1, nwh), np.nan) for _ in range(3))
    init = scn.initial
    plant.reset((init.x, init.y, init.theta), (init.v, init.omega))
    if contact.mu_step is not None:
        plant.set_mu(contact.mu)
    k_pay = scn.step_index(scn.payload.time) if scn.payload is not None else None
    fs = scn.friction.step if scn.friction is not None else None
    k_fr = scn.step_index(fs.time) if fs is not None else None
    k_mu = scn.step_index(min(contact.mu_step[0], scn.t_final)) if contact.mu_step is not None else None
    ctl.reset()
    reason, k_div = None, None
    guard = anti_windup or weight_bound is not None
    noise = scn.noise if scn.noise is not None and (scn.noise.std_pose > 0 or scn.noise.std_velocity > 0) else None
    rng = np.random.default_rng(noise.seed) if noise is not None else None
    frozen_steps = projected_steps = 0
    airborne = 0.0
    tau = np.zeros(2)
    clock = time.perf_counter
    t_ctl = t_plant = 0.0
    wall = clock()

    state = [ctl.state]  # the controller's state changes only in ctl.step (and the guards' reset)

    def record(k):
        q, nu = plant.measure()
        Q[k], NU[k] = q, nu
        s = plant.signals()
        SLIP[k], NF[k], WS[k] = s["slip_speed"], s["normal_force"], s["wheel_speed"]
        st = state[0]
        if nw:
            if st.t is None:
                Wr[k] = ctl.settings.W0
            else:
                Wr[k] = st.W + (t[k] - st.t) * st.Wdot
        VC[k] = st.vc if st.t is not None else np.nan
        return q, nu, s

    q, nu, s = record(0)
    for k in range(N):
        if k_pay is not None and k == k_pay:
            plant.set_mass(scn.payload.m, scn.payload.I)
        if k_fr is not None and k == k_fr:
            plant.set_friction_offset(fs.value)
        if k_mu is not None and k == k_mu:
            plant.set_mu(contact.mu_step[1])
        if k % H == 0:
            c0 = clock()
            if noise is not None:  # the scenario's measurement noise on what the controller sees
                tau = ctl.step(t[k], q + noise.std_pose * rng.standard_normal(3),
                               nu + noise.std_velocity * rng.standard_normal(2))
            else:
                tau = ctl.step(t[k], q, nu)
            if guard:
                st = ctl.state
                W, Wd = np.array(st.W), np.array(st.Wdot)
                changed = False
                if anti_windup and np.max(np.abs(tau)) >= tlim * (1.0 - 1e-12):
                    Wd[:] = 0.0
                    changed = True
                    frozen_steps += 1
                if weight_bound is not None:
                    nrm = float(np.linalg.norm(W))
                    if nrm > weight_bound:
                        W *= weight_bound / nrm
                        changed = True
                        projected_steps += 1
                    if nrm >= weight_bound * (1.0 - 1e-12):
                        out = float(W @ Wd)
                        if out > 0:
                            Wd -= out / float(W @ W) * W
                            changed = True
                if changed:
                    ctl.reset(dataclasses.replace(st, W=W, Wdot=Wd))
            state[0] = ctl.state
            t_ctl += clock() - c0
            VC[k] = state[0].vc
        TAU[k] = tau
        c0 = clock()
        plant.step(tau, dt)
        t_plant += clock() - c0
        q, nu, s = record(k + 1)
        if not float(np.max(np.abs(plant.d.qpos))) < STATE_LIMIT or not math.isfinite(q[2] + nu[0] + nu[1]):
            reason = "non-finite state"
        elif np.max(np.abs(s["wheel_speed"])) > runaway:
            reason = "wheel runaway"
        else:
            airborne = airborne + dt if not np.any(s["normal_force"] > 0) else 0.0
            if s["tilt"] > MAX_TILT or airborne >= AIRBORNE_TIME:
                reason = "left the floor"
        if reason is not None:
            k_div = k + 1
            break
    if N and np.isnan(VC[0]).all():
        VC[0] = VC[min(1, N)]
    wall = clock() - wall
    if k_div is not None:
        for a in (Q, NU, Wr, VC, SLIP, NF, WS):
            a[k_div:] = np.nan
        TAU[k_div - 1:] = np.nan
    # vc at the samples between control steps: the held one
    for k in range(1, N + 1):
        if np.isnan(VC[k]).all() and (k_div is None or k < k_div):
            VC[k] = VC[k - 1]
    slipping = np.where(np.isfinite(SLIP), (SLIP > contact.slip_threshold).astype(float), np.nan)
    keep = np.arange(0, N + 1, every)
    if keep[-1] != N:
        keep = np.append(keep, N)
    extras = {"slip_speed": SLIP[keep], "normal_force": NF[keep], "wheel_speed": WS[keep],
              "slipping": slipping[keep]}
    ref = np.asarray(scn.reference.sample(t), dtype=float)
    settings = dict(ctl.settings.to_dict())
    settings["plant"] = "mujoco"
    settings["engine"] = "mujoco"
    settings["contact"] = {**contact.to_table(), "mujoco_timestep": plant.timestep, "runaway_speed_used": runaway,
                           "divergence_reason": reason, "wall_time": wall, "mujoco_version": plant._mj.__version__,
                           "controller_time": t_ctl, "plant_time": t_plant,
                           "anti_windup": anti_windup, "weight_bound": weight_bound,
                           "frozen_steps": frozen_steps, "projected_steps": projected_steps,
                           "mujoco_steps": (k_div if k_div is not None else N) * round(dt / plant.timestep)}
    diverged_at = None if k_div is None else float(t[k_div])
    message = "ok" if reason is None else f"{reason} at t = {diverged_at:.6g} s (step {k_div})"
    tau_rows = TAU if every == 1 else np.array([TAU[a] for a in keep[:-1]])
    return SimulationResult(
        scenario=scn.name, controller=ctl.name, t=t[keep], q=Q[keep], nu=NU[keep], W=Wr[keep], tau=tau_rows,
        reference=ref[keep], vc=VC[keep], extras=extras, events=scn.events, settings=settings,
        success=reason is None, message=message, diverged_at=diverged_at)
