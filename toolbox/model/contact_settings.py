"""The settings of the MuJoCo contact plant (``plant = "mujoco"``): the scenario's optional
``[contact]`` table, as a frozen, validated record.

It lives in the model layer (plain Python, no MuJoCo) so that :mod:`toolbox.model.scenario`
validates the table when a scenario is loaded; the plant built on it is
:mod:`toolbox.sim.mujoco_plant`.  The other plants ignore the table.

Keys (all optional; the defaults are the dataclass defaults below, each a ``# choice:``)::

    [contact]
    mu = 1.0                  # sliding friction coefficient wheel/floor
    substeps = 2              # MuJoCo steps per scenario step dt (MuJoCo's timestep = dt / substeps)
    solref = [0.001, 1.0]     # MuJoCo contact solref: time constant [s] (>= 2 MuJoCo steps), damping ratio
                              # (default: [4 dt / substeps, 1])
    solimp = [0.95, 0.99, 0.001]  # MuJoCo contact solimp: dmin, dmax, width [m]
    cone = "elliptic"         # MuJoCo friction cone: "elliptic" | "pyramidal"
    wheel_mass = 0.2          # kg per wheel, taken from the chassis (the totals stay the model's)
    wheel_inertia = 1.25e-4   # kg m^2 spin inertia of a wheel where the model has none (paper, com;
                              # default: 0.005 m r^2, 1 % of the mass in forward motion)
    casters = [[0.5, 0.0], [-0.5, 0.0]]  # caster sphere centres (robot frame, m, from the axle midpoint)
    caster_radius = 0.02      # m
    caster_gap = 0.0          # m between a caster and the floor with the robot at rest
    motor_torque_limit = 0    # N m, the motors' torque bound (0: none; the controller saturates at torque_limit)
    motor_speed_limit = 0     # rad/s, wheel speed beyond which a motor gives no torque in the
                              # direction of rotation (0: none)
    slip_threshold = 0.01     # m/s, a wheel slips while its contact point slides faster than this
    runaway_speed = 0         # rad/s, a wheel faster than this ends the run ("wheel runaway");
                              # 0: 10 x the reference's largest wheel speed
    mu_step = { time = 5.0, value = 0.1 }   # the floor's mu changes to value at time (optional)
"""
from __future__ import annotations

import math
from dataclasses import dataclass, fields
from typing import Any, Mapping

from toolbox.core import checks
from toolbox.errors import UsageError

__all__ = ["CONTACT_KEYS", "CONES", "ContactSettings", "parse_contact_table"]

CONES = ("elliptic", "pyramidal")


@dataclass(frozen=True)
class ContactSettings:
    """The contact plant's settings (see the module docstring); invalid values raise a
    :class:`~toolbox.errors.UsageError` naming every bad one."""

    # choice: mu = 1 (rubber on concrete ~0.8-1): the "high friction" the no-slip model assumes
    mu: float = 1.0
    # choice: 2 MuJoCo steps per dt = 1e-3 s (5e-4 s): the contact time constant below is then 8 steps
    substeps: int = 2
    # choice: None = [4 h, 1] (h = MuJoCo's timestep), critically damped.  The soft friction's creep
    # (the contact points slide ~ time constant x traction / mass) is what separates MuJoCo from the
    # no-slip plant at high mu: measured over 10 s on the circle against paper-wheels (same torques),
    # 19 mm at 4 ms, 8.1 mm at 2 ms (= 4 h at dt = 1e-3, substeps 2), 2.8 mm at 1 ms, 1.4 mm at 0.5 ms:
    # linear in the time constant, so in h.  2 h (MuJoCo's stiffest) chatters: the wheels lose the
    # floor for single steps at mu = 1 and bounce off it while slipping at mu = 0.05
    solref: tuple[float, float] | None = None
    # choice: MuJoCo's default impedance shape with dmin raised to 0.95 (less creep under friction)
    solimp: tuple[float, float, float] = (0.95, 0.99, 0.001)
    # choice: the elliptic cone, the physical Coulomb cone (pyramidal approximates it)
    cone: str = "elliptic"
    # choice: 0 (MuJoCo's default): measured below
    noslip_iterations: int = 0
    # choice: 2 % of the paper's 10 kg per wheel
    wheel_mass: float = 0.2
    # choice: None = 0.005 m r^2 for the models without wheel inertia (paper, com, a Force-input user
    # model): the two wheels' spin then add 2 I_w / r^2 = 1 % to the robot's mass in forward motion
    # (the no-slip model has none).  Much less makes a slipping wheel spin up without bound (1e-5 on the
    # paper robot reaches 500 rad/s within 0.04 s at mu = 0.3 on the circle); paper-wheels has its I_w
    wheel_inertia: float | None = None
    # choice: a front and a rear caster on the centre line, R from the axle; empty: the default
    casters: tuple[tuple[float, float], ...] = ()
    caster_radius: float = 0.02
    # choice: 0, touching the floor, through contacts 100 x softer than the wheels' (toolbox.sim.mujoco_plant.
    # CASTER_SOFTNESS): ~1 % of the weight at rest; with a gap, the chassis pitches under the motors'
    # reaction torque until a caster lands, and the landing unloads both wheels for a few steps
    caster_gap: float = 0.0
    motor_torque_limit: float = 0.0
    motor_speed_limit: float = 0.0
    # choice: 1 cm/s, 10x the creep MuJoCo's soft friction shows at mu = 1 while rolling
    slip_threshold: float = 0.01
    runaway_speed: float = 0.0
    mu_step: tuple[float, float] | None = None  # (time, value)

    def __post_init__(self) -> None:
        problems = _problems(self.to_table(), "contact")
        if problems:
            raise UsageError(problems)
        put = lambda k, v: object.__setattr__(self, k, v)  # noqa: E731
        if self.solref is not None:
            put("solref", tuple(float(v) for v in self.solref))
        put("solimp", tuple(float(v) for v in self.solimp))
        put("casters", tuple((float(a), float(b)) for a, b in self.casters))
        if self.mu_step is not None:
            put("mu_step", (float(self.mu_step[0]), float(self.mu_step[1])))

    def to_table(self) -> dict:
        """The values as a ``[contact]`` TOML table (JSON-able)."""
        d = {f.name: getattr(self, f.name) for f in fields(self)}
        for k in ("solref", "solimp"):
            d[k] = list(d[k]) if isinstance(d[k], (list, tuple)) else d[k]
        for k in ("solref", "wheel_inertia"):
            if d[k] is None:
                del d[k]
        if isinstance(d["casters"], (list, tuple)):
            d["casters"] = [list(c) if isinstance(c, (list, tuple)) else c for c in d["casters"]]
        if d["mu_step"] is None:
            del d["mu_step"]
        elif isinstance(d["mu_step"], (list, tuple)) and len(d["mu_step"]) == 2:
            d["mu_step"] = {"time": d["mu_step"][0], "value": d["mu_step"][1]}
        return d

    def replace(self, **changes: Any) -> "ContactSettings":
        return ContactSettings(**{**{f.name: getattr(self, f.name) for f in fields(self)}, **changes})


CONTACT_KEYS = tuple(f.name for f in fields(ContactSettings))


def _problems(values: Mapping[str, Any], where: str) -> list[str]:
    p: list[str] = []
    pre = f"{where}." if where else ""

    def num(v) -> float | None:
        f = checks.as_float(v)
        return None if isinstance(v, bool) or f is None or not math.isfinite(f) else f

    def number(name, rule):
        v = num(values.get(name))
        ok = v is not None and (v > 0 if rule == ">0" else v >= 0)
        if not ok:
            shown = "> 0" if rule == ">0" else ">= 0"
            p.append(f"{pre}{name} must be a finite number {shown}, got {checks.show(values.get(name))}")

    number("mu", ">=0")
    for name in ("wheel_mass", "caster_radius"):
        number(name, ">0")
    if values.get("wheel_inertia") is not None:
        number("wheel_inertia", ">0")
    for name in ("caster_gap", "motor_torque_limit", "motor_speed_limit", "runaway_speed"):
        number(name, ">=0")
    number("slip_threshold", ">0")
    ns = values.get("noslip_iterations")
    if isinstance(ns, bool) or not isinstance(ns, int) or not 0 <= ns <= 1000:
        p.append(f"{pre}noslip_iterations must be an integer in [0, 1000], got {checks.show(ns)}")
    sub = values.get("substeps")
    if isinstance(sub, bool) or not isinstance(sub, int) or not 1 <= sub <= 1000:
        p.append(f"{pre}substeps must be an integer in [1, 1000], got {checks.show(sub)}")

    def vector(name, n, rule):
        v = values.get(name)
        entries = list(v) if isinstance(v, (list, tuple)) else None
        vals = [num(e) for e in entries] if entries is not None else None
        if vals is None or len(vals) != n or any(x is None or not rule(x) for x in vals):
            return p.append(f"{pre}{name} must be {n} finite numbers ({RULES[name]}), got {checks.show(v)}")
        return vals

    RULES = {"solref": "time constant > 0, damping ratio > 0",
             "solimp": "0 < dmin <= dmax < 1, width > 0"}
    if values.get("solref") is not None:
        vector("solref", 2, lambda x: x > 0)
    si = vector("solimp", 3, lambda x: x > 0)
    if si is not None and not (si[0] <= si[1] < 1):
        p.append(f"{pre}solimp must be {RULES['solimp']}, got {checks.show(values.get('solimp'))}")
    if values.get("cone") not in CONES:
        p.append(f"{pre}cone must be one of {', '.join(CONES)}, got {checks.show(values.get('cone'))}")
    cs = values.get("casters")
    ok = isinstance(cs, (list, tuple)) and len(cs) <= 8 and all(
        isinstance(c, (list, tuple)) and len(c) == 2 and all(num(x) is not None for x in c) for c in cs)
    if not ok:
        p.append(f"{pre}casters must be a list of at most 8 points [x, y] (m, robot frame, from the axle "
                 f"midpoint), got {checks.show(cs)}")
    st = values.get("mu_step")
    if st is not None:
        good = isinstance(st, Mapping) and set(st) == {"time", "value"} and num(st.get("time")) is not None \
            and num(st.get("time")) >= 0 and num(st.get("value")) is not None and num(st.get("value")) >= 0
        if not good and isinstance(st, (list, tuple)) and len(st) == 2:
            good = num(st[0]) is not None and num(st[0]) >= 0 and num(st[1]) is not None and num(st[1]) >= 0
        if not good:
            p.append(f"{pre}mu_step must be a table {{time = t >= 0, value = mu >= 0}}, got {checks.show(st)}")
    return p


def parse_contact_table(table: Mapping[str, Any], problems: list[str]) -> ContactSettings | None:
    """The settings of a scenario's ``[contact]`` table (unknown keys are reported by the
    scenario's key check); every bad value goes to ``problems`` (None then)."""
    defaults = {f.name: getattr(ContactSettings(), f.name) for f in fields(ContactSettings)}
    values = {**defaults, **{k: v for k, v in table.items() if k in CONTACT_KEYS}}
    if isinstance(values.get("solref"), list):
        values["solref"] = tuple(values["solref"])
    mine = _problems(values, "contact")
    if mine:
        problems.extend(mine)
        return None
    st = values.get("mu_step")
    if isinstance(st, Mapping):
        values["mu_step"] = (st["time"], st["value"])
    if isinstance(values.get("casters"), list):
        values["casters"] = tuple(tuple(c) for c in values["casters"])
    return ContactSettings(**values)

