"""Scenarios as data: what to simulate, read from TOML files in ``toolbox/scenarios/``.

A :class:`Scenario` gathers the reference path, the robot's initial state, the
horizon and step, the physical parameters, the controller gains and the
disturbances/events of one simulation case of the paper (section 3).  It holds
no behaviour beyond small helpers (step counts, event lookup, the friction and
payload schedules), and is built only through validation:

``load_scenario(name_or_path)``
    ``"line"``, ``"circle"``, ``"ellipse"`` (see :func:`list_scenarios`) or a path to
    any TOML file with the same layout.
``scenario_from_dict(data)``
    the same from an already-parsed table.
``Scenario.with_overrides({"dt": 0.01, "gains.k1": 2.0, "params.d": 0.1})``
    a validated copy; dotted keys address nested tables, ``None`` removes an
    optional table (``{"friction": None}``).

Validation collects every problem (unknown keys at any level, missing keys,
wrong types, impossible values, inconsistent lengths, events outside the run,
more than :data:`MAX_STEPS` steps, nesting deeper than
:data:`toolbox.core.checks.MAX_NESTING`, a file that is not UTF-8 TOML) and raises
one :class:`ScenarioError` (a :class:`~toolbox.errors.UsageError`) listing them all;
no input raises anything else.  The numeric checks are those of
:mod:`toolbox.core.checks`; the physical parameters (``params.*``, and the
simulator's ``plant_params.*`` / ``controller_params.*``) share
:func:`check_physical_parameter`.

Time grid.  The run has ``N = round(T / dt)`` steps on the grid ``t_k = k dt``
and ends at ``t_final = N dt`` (equal to ``T`` up to rounding when ``T`` is a
multiple of ``dt``; otherwise the difference, below ``dt / 2``, is recorded in
``notes``).  Event times (friction step, payload drop) must fall on step
boundaries so that a fixed-step integrator sees the jump exactly at a step
start; a time that does not is *rounded to the nearest boundary*, the scenario
stores the rounded time (``payload.time`` etc. and :meth:`Scenario.to_dict`) and
``notes`` records the change.  Overrides are applied to the values as given
(before rounding), so changing ``dt`` re-rounds from the requested time.

Plausibility (:mod:`toolbox.model.plausibility`): legal numbers that are almost certainly
wrong -- an angle of more than a full turn in a radian key, a step ``dt`` longer than the
kinematic loop's fastest time constant -- are problems like any other; a step merely coarse
against it is recorded in ``warnings`` (a run carries them in ``settings["warnings"]``).

TOML layout (all tables required unless marked optional)::

    name = "line"                # optional: defaults to the file name
    description = "..."          # optional
    T = 20.0                     # final time [s]
    dt = 1e-3                    # step [s]
    torque_limit = 20.0          # optional: max |wheel torque| [N m]
    [reference]                  # see toolbox.model.references.reference_from_spec
    [initial]   x, y, theta, v = 0, omega = 0
    [params]    m, I, R, r, d = 0 (the paper's robot; a user model: its own names, toolbox.model.params)
    [gains]     k1, k2, k3, K4 = [.,.], kd = [.,.], Gamma = [...], W0 = [...]   (len Gamma == len W0)
    [friction]  f1, f2, step = {time, value}      # optional; step optional
    [payload]   time, m, I                        # optional: new m, I from `time` on
    [noise]     std_pose = 0, std_velocity = 0, seed = 0   # optional
    [fierro_lewis]  n_h, F, G, kappa_e, K_Z, Z_B, kappa, W0, V0_scale, V0_seed  # optional (fierro-lewis)
    [nmpc]      N, control_period, substeps, q_position, ..., solver, max_iter  # optional (toolbox.model.nmpc_settings)
    [contact]   mu, substeps, solref, solimp, casters, motor_torque_limit, ...  # optional (plant "mujoco";
                toolbox.model.contact_settings)
"""
from __future__ import annotations

import copy
import tomllib
from dataclasses import MISSING, dataclass, field
from dataclasses import fields as dataclass_fields
from pathlib import Path
from typing import Any, Mapping

import numpy as np

from toolbox.core import checks, jsonio
from toolbox.core.checks import MAX_NESTING, nesting_depth, show
from toolbox.errors import UsageError
from toolbox.model import fierro_lewis as FLS
from toolbox.model import contact_settings as CTS
from toolbox.model import nmpc_settings as NMS
from toolbox.model import plausibility
from toolbox.model.references import Reference, ReferenceSpecError, Waypoints, reference_from_spec

__all__ = [
    "MAX_STEPS",
    "SCENARIO_DIR",
    "POSITIVE_PARAMETERS",
    "SIGNED_PARAMETERS",
    "check_physical_parameter",
    "Friction",
    "FrictionStep",
    "Gains",
    "InitialState",
    "Noise",
    "Payload",
    "RobotParams",
    "Scenario",
    "ScenarioError",
    "list_scenarios",
    "load_scenario",
    "scenario_from_dict",
    "scenario_toml_text",
]

SCENARIO_DIR = Path(__file__).resolve().parents[1] / "scenarios"

#: Most steps ``N = round(T / dt)`` a scenario may have (a run of 1e8 steps records
#: ~10 GB; the simulator also checks the memory a run needs before allocating it).
MAX_STEPS = 100_000_000

#: Physical parameters that may be negative or zero (an offset).
SIGNED_PARAMETERS = ("d",)
#: Physical parameters that must be > 0 (a mass, an inertia, a length the equations divide
#: by); any other (e.g. the wheel inertia ``I_w``, 0 for massless wheels) must be >= 0,
#: except :data:`SIGNED_PARAMETERS`.  Every value must be a finite number.
POSITIVE_PARAMETERS = ("m", "I", "R", "r")


class ScenarioError(UsageError):
    """An invalid scenario; ``problems`` lists every problem found."""

    def __init__(self, problems: list[str] | str, *, source: str | None = None):
        if isinstance(problems, str):
            problems = [problems]
        self.source = source
        where = f" {source}" if source else ""
        n = len(problems)
        head = f"invalid scenario{where} ({n} problem{'s' if n != 1 else ''}):"
        super().__init__(problems, message="\n  - ".join([head, *problems]))


def check_physical_parameter(name: str, key: str, value: Any, problems: list[str]) -> float | None:
    """The value of physical parameter ``key`` (shown as ``name``): a finite number, > 0 for
    :data:`POSITIVE_PARAMETERS`, any sign for :data:`SIGNED_PARAMETERS`, else >= 0, within the
    physical magnitudes of :func:`toolbox.core.checks.physical_magnitude`; or a problem and None."""
    if key in SIGNED_PARAMETERS:
        out = checks.finite_number(name, value, problems)
    elif key in POSITIVE_PARAMETERS:
        out = checks.finite_positive(name, value, problems)
    else:
        out = checks.finite_nonnegative(name, value, problems)
    if out is not None and not checks.physical_magnitude(name, out, problems, positive=key in POSITIVE_PARAMETERS):
        return None
    return out


# --------------------------------------------------------------------------- data


@dataclass(frozen=True)
class InitialState:
    """Initial robot state: pose ``(x, y, theta)`` and velocities ``(v, omega)``."""

    x: float
    y: float
    theta: float
    v: float = 0.0
    omega: float = 0.0

    def as_array(self) -> np.ndarray:
        """``[x, y, theta, v, omega]``."""
        return np.array([self.x, self.y, self.theta, self.v, self.omega], dtype=float)


@dataclass(frozen=True)
class RobotParams:
    """Physical parameters: mass ``m`` [kg], yaw inertia ``I`` [kg m^2], half axle
    length ``R`` [m], wheel radius ``r`` [m], mass-centre offset ``d`` [m]."""

    m: float
    I: float  # noqa: E741 - the paper's symbol
    R: float
    r: float
    d: float = 0.0


@dataclass(frozen=True)
class Gains:
    """Controller design parameters of (21), (25), (29), (38).

    ``K4`` and ``kd`` are the diagonals of 2 x 2 matrices; ``Gamma`` the diagonal
    of the learning-rate matrix, one entry per weight; ``W0`` the initial weights.
    """

    k1: float
    k2: float
    k3: float
    K4: tuple[float, float]
    kd: tuple[float, float]
    Gamma: tuple[float, ...]
    W0: tuple[float, ...]

    @property
    def n_weights(self) -> int:
        return len(self.W0)


@dataclass(frozen=True)
class FrictionStep:
    """``f(t) = value`` for ``t >= time``, else 0."""

    time: float
    value: float


@dataclass(frozen=True)
class Friction:
    """Coulomb friction (39): ``F = [(f1 + f(t)) sign(v), (f2 + f(t)) sign(omega)]``."""

    f1: float
    f2: float
    step: FrictionStep | None = None

    def offset(self, t: Any) -> np.ndarray:
        """``f(t)`` (vectorised)."""
        t = np.asarray(t, dtype=float)
        if self.step is None:
            return np.zeros_like(t)
        return np.where(t >= self.step.time, self.step.value, 0.0)

    def levels(self, t: Any) -> np.ndarray:
        """``[f1 + f(t), f2 + f(t)]`` with shape ``t.shape + (2,)``."""
        f = self.offset(t)
        return np.stack([self.f1 + f, self.f2 + f], axis=-1)


@dataclass(frozen=True)
class Payload:
    """From ``time`` on, the robot's mass is ``m`` and its inertia ``I``."""

    time: float
    m: float
    I: float  # noqa: E741


@dataclass(frozen=True)
class Noise:
    """Gaussian measurement noise: std of the pose (x, y [m], theta [rad]) and the
    velocities (v [m/s], omega [rad/s]); ``seed`` for reproducibility."""

    std_pose: float = 0.0
    std_velocity: float = 0.0
    seed: int = 0


# --------------------------------------------------------------------------- validation helpers

_TOP_REQUIRED = ("T", "dt", "reference", "initial", "params", "gains")
_TOP_OPTIONAL = ("name", "description", "torque_limit", "friction", "payload", "noise", "fierro_lewis", "nmpc",
                 "contact")
_TABLES = {
    "initial": (("x", "y", "theta"), ("v", "omega")),
    "params": (("m", "I", "R", "r"), ("d",)),
    "gains": (("k1", "k2", "k3", "K4", "kd", "Gamma", "W0"), ()),
    "friction": (("f1", "f2"), ("step",)),
    "payload": (("time", "m", "I"), ()),
    "noise": ((), ("std_pose", "std_velocity", "seed")),
    "fierro_lewis": ((), FLS.KEYS),  # the fierro-lewis controller's settings (toolbox.model.fierro_lewis)
    "nmpc": ((), NMS.NMPC_KEYS),  # the NMPC controllers' settings (toolbox.model.nmpc_settings)
    "contact": ((), CTS.CONTACT_KEYS),  # the MuJoCo contact plant's settings (toolbox.model.contact_settings)
}
_STEP_KEYS = ("time", "value")
_OPTIONAL_TABLES = ("friction", "payload", "noise", "fierro_lewis", "nmpc", "contact")


def _is_number(value: Any) -> bool:
    """A finite real number that fits a float (``10**400`` and bools are not)."""
    return checks.as_float(value) is not None


class _Checker:
    """Collects problems while reading a raw table."""

    def __init__(self) -> None:
        self.problems: list[str] = []

    def add(self, msg: str) -> None:
        self.problems.append(msg)

    def keys(self, table: Mapping, where: str, required: tuple, optional: tuple) -> bool:
        unknown = sorted(map(str, set(table) - set(required) - set(optional)))
        prefix = f"{where}." if where else ""
        for k in unknown:
            self.add(f"unknown key {prefix}{k} (valid: {', '.join(sorted((*required, *optional)))})")
        for k in required:
            if table.get(k) is None:
                self.add(f"missing key {prefix}{k}")
        return all(table.get(k) is not None for k in required)

    def number(self, table: Mapping, key: str, where: str, *, default: float | None = None,
               rule: str | None = None) -> float | None:
        name = f"{where}.{key}" if where else key
        if table.get(key) is None:  # absent (a missing required key is reported by keys())
            return default
        val = table[key]
        if rule == ">0":
            out = checks.finite_positive(name, val, self.problems)
        elif rule == ">=0":
            out = checks.finite_nonnegative(name, val, self.problems)
        else:
            out = checks.finite_number(name, val, self.problems)
        # a number that breaks its rule is still returned (as before): later checks may use it
        return out if out is not None or checks.as_float(val) is None else float(val)

    def vector(self, table: Mapping, key: str, where: str, *, length: int | None = None,
               rule: str | None = None) -> tuple[float, ...] | None:
        name = f"{where}.{key}"
        if key not in table:
            return None
        val = table[key]
        n0 = len(self.problems)
        out = checks.finite_vector(name, val, self.problems, length=length, rule=rule)
        if out is None and all(p.startswith(f"{name}[") for p in self.problems[n0:]):
            return tuple(float(x) for x in val)  # only rule violations (reported): keep the values
        return out

    def table(self, data: Mapping, key: str) -> Mapping | None:
        if key not in data or data[key] is None:
            return None
        val = data[key]
        if not isinstance(val, Mapping):
            self.add(f"{key} must be a table, got {show(val)}")
            return None
        return val


def _on_grid(time: float, dt: float) -> tuple[int, float, bool]:
    """Nearest step index, its time, and whether ``time`` was already on the grid."""
    k = int(round(time / dt))
    exact = abs(time - k * dt) <= 1e-9 * dt
    return k, (time if exact else k * dt), exact


def _parse(data: Any, source: str | None = None) -> tuple[dict | None, list[str]]:
    """Validate a raw scenario table; return the constructor fields or the problems."""
    c = _Checker()
    if not isinstance(data, Mapping):
        return None, [f"a scenario must be a table, got {type(data).__name__}"]
    if nesting_depth(data) > MAX_NESTING:
        deep = sorted(str(k) for k, v in data.items() if nesting_depth(v) >= MAX_NESTING)
        return None, [f"tables/lists nested deeper than {MAX_NESTING} levels (under {', '.join(deep)})"]
    c.keys(data, "", _TOP_REQUIRED, _TOP_OPTIONAL)

    name = data.get("name", Path(source).stem if source else None)
    if not isinstance(name, str) or not name:
        c.add(f"name must be a non-empty string, got {show(name)}")
    description = data.get("description", "")
    if not isinstance(description, str):
        c.add(f"description must be a string, got {show(description)}")

    T = c.number(data, "T", "", rule=">0")
    dt = c.number(data, "dt", "", rule=">0")
    if T is not None and dt is not None and T > 0 and dt > 0 and dt > T:
        c.add(f"dt = {dt!r} must not exceed T = {T!r}")
    grid_ok = T is not None and dt is not None and 0 < dt <= T
    if grid_ok and not T / dt <= MAX_STEPS + 0.5:
        c.add(f"T = {T!r} and dt = {dt!r} give N = T / dt = {T / dt:.3g} steps, more than {MAX_STEPS:.0e}: "
              "shorten T or enlarge dt")
        grid_ok = False
    n_steps = int(round(T / dt)) if grid_ok else None
    notes: list[str] = []
    if grid_ok and abs(n_steps * dt - T) > 1e-9 * dt:
        notes.append(f"T = {T!r} is not a multiple of dt = {dt!r}: the run has N = {n_steps} steps "
                     f"and ends at t = N dt = {n_steps * dt!r}")

    torque_limit = c.number(data, "torque_limit", "", rule=">0")

    # reference
    reference = None
    ref_spec = c.table(data, "reference")
    if "reference" in data and ref_spec is not None:
        try:
            reference = reference_from_spec(ref_spec)
        except ReferenceSpecError as exc:
            c.problems.extend(f"reference: {p}" for p in exc.problems)
        if isinstance(reference, Waypoints) and not reference.closed and T is not None \
                and T > reference.travel_time * (1 + 1e-12):
            c.add(f"reference: the open waypoint path lasts {reference.travel_time:.6g} s < T = {T!r}")

    def sub(key: str) -> Mapping | None:
        tbl = c.table(data, key)
        if tbl is None:
            return None
        req, opt = _TABLES[key]
        c.keys(tbl, key, req, opt)
        return tbl

    # initial state
    init = sub("initial")
    initial = None
    if init is not None:
        vals = {k: c.number(init, k, "initial", default=0.0 if k in ("v", "omega") else None)
                for k in ("x", "y", "theta", "v", "omega")}
        for k in ("x", "y", "v", "omega"):  # absurd magnitudes (the heading's range is a plausibility matter)
            if vals[k] is not None and not checks.physical_magnitude(f"initial.{k}", vals[k], c.problems):
                vals[k] = None
        if vals["theta"] is not None:
            bad_angle = plausibility.radian_angle_problem("initial.theta", vals["theta"])
            if bad_angle is not None:
                c.add(bad_angle)
        if all(v is not None for v in vals.values()):
            initial = InitialState(**vals)

    # physical parameters
    par = c.table(data, "params")
    params = None
    extra_params: dict[str, float] = {}
    if par is not None:
        # names beyond the paper's five: parameters of a user's model (checked against the
        # model, and for physical sense, when the scenario is run with it)
        extra = tuple(str(k) for k in par if k not in (*_TABLES["params"][0], *_TABLES["params"][1]))
        for k in extra:
            if not k.isidentifier():
                c.add(f"params.{k}: a parameter name must be an identifier (letters, digits, _)")
            else:
                v = c.number(par, k, "params")
                if v is not None:
                    extra_params[k] = v
        # m, I, R, r are the paper robot's: required only when a built-in model is run (the
        # simulator names them then); a user model takes its own (toolbox.model.params)
        c.keys(par, "params", (), (*_TABLES["params"][0], *_TABLES["params"][1], *extra))
        vals = {k: c.number(par, k, "params", rule=None if k in SIGNED_PARAMETERS else ">0")
                for k in ("m", "I", "R", "r")}
        vals["d"] = c.number(par, "d", "params", default=0.0, rule=None if "d" in SIGNED_PARAMETERS else ">0")
        for k, v in [*vals.items(), *extra_params.items()]:  # absurd magnitudes (1e-320, 1e300)
            if v is not None and not checks.physical_magnitude(f"params.{k}", v, c.problems,
                                                               positive=k in POSITIVE_PARAMETERS):
                if k in vals:
                    vals[k] = None
        if all(v is not None for v in vals.values()):
            params = RobotParams(**vals)
        else:  # the paper's parameters given in part: kept by name, as a user model's
            for k in ("m", "I", "R", "r", "d"):
                if vals.get(k) is not None and k in par:
                    extra_params[k] = vals[k]

    # gains
    g = sub("gains")
    gains = None
    if g is not None:
        k = {n: c.number(g, n, "gains", rule=">0") for n in ("k1", "k2", "k3")}
        K4 = c.vector(g, "K4", "gains", length=2, rule=">0")
        # kd = 0 switches the robust term off (an ablation); nothing divides by it.
        kd = c.vector(g, "kd", "gains", length=2, rule=">=0")
        Gamma = c.vector(g, "Gamma", "gains", rule=">=0")
        W0 = c.vector(g, "W0", "gains")
        if Gamma is not None and W0 is not None:
            if len(W0) != len(Gamma):
                c.add(f"gains.Gamma has {len(Gamma)} entries but gains.W0 has {len(W0)}: "
                      "both must have one entry per weight")
        if W0 is not None and len(W0) == 0:
            c.add("gains.W0 must have at least one weight")
        if all(v is not None for v in (*k.values(), K4, kd, Gamma, W0)):
            gains = Gains(K4=K4, kd=kd, Gamma=Gamma, W0=W0, **k)

    def event_time(tbl: Mapping, key: str, where: str) -> float | None:
        t_ev = c.number(tbl, key, where)
        if t_ev is None:
            return None
        name = f"{where}.{key}"
        if t_ev < 0:
            c.add(f"{name} = {t_ev!r} is before the start (t = 0)")
            return None
        if T is not None and t_ev > T:
            c.add(f"{name} = {t_ev!r} is after the final time T = {T!r}")
            return None
        if grid_ok:
            k_ev, t_round, exact = _on_grid(t_ev, dt)
            if k_ev > n_steps:
                c.add(f"{name} = {t_ev!r} rounds to step {k_ev}, after the last step N = {n_steps}")
                return None
            if not exact:
                notes.append(f"{name} = {t_ev!r} is not on a step boundary: rounded to step {k_ev}, "
                             f"t = {t_round!r}")
            t_ev = t_round
        return t_ev

    # friction
    fr = sub("friction")
    friction = None
    if fr is not None:
        f1 = c.number(fr, "f1", "friction", rule=">=0")
        f2 = c.number(fr, "f2", "friction", rule=">=0")
        step = None
        step_ok = True
        if "step" in fr:
            st = fr["step"]
            if not isinstance(st, Mapping):
                c.add(f"friction.step must be a table {{time, value}}, got {show(st)}")
                step_ok = False
            else:
                step_ok = c.keys(st, "friction.step", _STEP_KEYS, ())
                t_st = event_time(st, "time", "friction.step")
                val = c.number(st, "value", "friction.step")
                if t_st is not None and val is not None:
                    step = FrictionStep(t_st, val)
                else:
                    step_ok = False
        if f1 is not None and f2 is not None and step_ok:
            friction = Friction(f1, f2, step)

    # payload
    pl = sub("payload")
    payload = None
    if pl is not None:
        t_pl = event_time(pl, "time", "payload")
        pm = c.number(pl, "m", "payload", rule=">0")
        pI = c.number(pl, "I", "payload", rule=">0")
        if None not in (t_pl, pm, pI):
            payload = Payload(t_pl, pm, pI)

    # noise
    nz = sub("noise")
    noise = None
    if nz is not None:
        sp = c.number(nz, "std_pose", "noise", default=0.0, rule=">=0")
        sv = c.number(nz, "std_velocity", "noise", default=0.0, rule=">=0")
        seed = checks.integer("noise.seed", nz.get("seed", 0), c.problems, minimum=0, maximum=2**64 - 1)
        if None not in (sp, sv, seed):
            noise = Noise(sp, sv, seed)

    # the fierro-lewis controller's settings (absent: its defaults, toolbox.model.fierro_lewis.DEFAULTS)
    fl_tbl = c.table(data, "fierro_lewis")
    fierro_lewis = None
    if fl_tbl is not None:  # the table's own check names unknown keys and bad values
        fierro_lewis = FLS.settings_from_table(fl_tbl, c.problems)
    # the NMPC controllers' settings (absent: toolbox.model.nmpc_settings.NMPCSettings defaults)
    nm_tbl = sub("nmpc")
    nmpc = NMS.parse_nmpc_table(nm_tbl, c.problems) if nm_tbl is not None else None
    # the MuJoCo contact plant's settings (absent: toolbox.model.contact_settings.ContactSettings defaults)
    ct_tbl = sub("contact")
    contact = CTS.parse_contact_table(ct_tbl, c.problems) if ct_tbl is not None else None

    # plausibility (toolbox.model.plausibility): the step against the kinematic loop's fastest time
    # constant (the velocity loop's needs the plant model: checked when a run is bound)
    warnings: list[str] = []
    if grid_ok:  # with every problem found elsewhere (its inputs are None where they have problems)
        bad, warnings = plausibility.step_findings(dt=dt, gains=gains, params=params, reference=reference)
        c.problems.extend(bad)

    if c.problems:
        return None, c.problems
    fields = dict(
        name=name, description=description, reference_spec=copy.deepcopy(dict(ref_spec)),
        initial=initial, T=T, dt=dt, params=params, gains=gains, friction=friction,
        payload=payload, noise=noise, torque_limit=torque_limit, extra_params=extra_params,
        fierro_lewis=fierro_lewis, nmpc=nmpc, contact=contact,
    )
    return {"fields": fields, "notes": tuple(notes), "warnings": tuple(warnings), "reference": reference}, []


# --------------------------------------------------------------------------- scenario


@dataclass(frozen=True)
class Scenario:
    """One simulation case (validated on construction; see the module docstring).

    ``reference_spec`` is the reference table as given; ``reference`` the built
    :class:`~toolbox.model.references.Reference`.  ``notes`` records adjustments made
    during validation (rounded event times, ``T`` not a multiple of ``dt``).
    """

    name: str
    description: str
    reference_spec: Mapping[str, Any]
    initial: InitialState
    T: float
    dt: float
    params: RobotParams
    gains: Gains
    friction: Friction | None = None
    payload: Payload | None = None
    noise: Noise | None = None
    torque_limit: float | None = None
    #: ``[params]`` entries beyond m, I, R, r, d (all of them when m, I, R, r are not all given):
    #: parameters of a user's robot model
    extra_params: Mapping[str, float] = field(default_factory=dict)
    #: ``[fierro_lewis]``: settings of the fierro-lewis controller (None: its defaults)
    fierro_lewis: FLS.FierroLewisSettings | None = None
    #: ``[nmpc]``: settings of the NMPC controllers (None: their defaults)
    nmpc: NMS.NMPCSettings | None = None
    #: ``[contact]``: settings of the MuJoCo contact plant (None: their defaults)
    contact: CTS.ContactSettings | None = None
    notes: tuple[str, ...] = field(default=(), compare=False)
    #: plausibility warnings (toolbox.model.plausibility): legal values that are probably not meant
    warnings: tuple[str, ...] = field(default=(), compare=False)
    source: str | None = field(default=None, compare=False)
    reference: Reference = field(init=False, repr=False, compare=False)
    _input: dict = field(default=None, repr=False, compare=False)  # the values as given (before rounding)

    def __post_init__(self) -> None:
        raw = self._input if self._input is not None else self._plain()
        parsed, problems = _parse(self._plain(), self.source)
        if problems:
            raise ScenarioError(problems, source=self.source or self.name)
        for key, val in parsed["fields"].items():
            object.__setattr__(self, key, val)  # normalised values (floats, tuples, rounded times)
        object.__setattr__(self, "notes", tuple(dict.fromkeys((*self.notes, *parsed["notes"]))))
        object.__setattr__(self, "warnings", parsed["warnings"])
        object.__setattr__(self, "reference", parsed["reference"])
        object.__setattr__(self, "_input", copy.deepcopy(raw))

    # -- time grid
    @property
    def n_steps(self) -> int:
        """``N = round(T / dt)``."""
        return int(round(self.T / self.dt))

    def steps(self) -> int:
        """The number of steps ``N = round(T / dt)`` (same as :attr:`n_steps`)."""
        return self.n_steps

    @property
    def t_final(self) -> float:
        """End of the simulated horizon, ``N dt``."""
        return self.n_steps * self.dt

    def time_grid(self) -> np.ndarray:
        """``t_k = k dt`` for ``k = 0..N`` (N + 1 points)."""
        return np.arange(self.n_steps + 1) * self.dt

    def step_index(self, time: float) -> int:
        """Index of the step boundary nearest to ``time``."""
        return int(round(time / self.dt))

    # -- events
    @property
    def events(self) -> tuple[tuple[float, str], ...]:
        """``(time, label)`` of every event, sorted by time."""
        ev = []
        if self.friction is not None and self.friction.step is not None:
            ev.append((self.friction.step.time, f"friction step f(t) = {self.friction.step.value:g}"))
        if self.payload is not None:
            ev.append((self.payload.time, f"payload change m = {self.payload.m:g}, I = {self.payload.I:g}"))
        return tuple(sorted(ev))

    @property
    def event_time(self) -> float | None:
        """Time of the friction step or payload change (the earliest if both), else None."""
        ev = self.events
        return ev[0][0] if ev else None

    @property
    def param_values(self) -> dict[str, float]:
        """Every ``[params]`` entry the scenario gives (the paper's and a user model's, by
        name; ``d`` only when given).  :mod:`toolbox.model.params` turns them into a model's values."""
        vals = {} if self.params is None else _fields_of(self.params)
        vals.update(self.extra_params)
        given = self._input.get("params") if isinstance(self._input, dict) else None
        if not isinstance(given, dict):
            return vals
        return {k: float(vals[k]) for k in given if k in vals}

    def params_at(self, t: float) -> RobotParams | None:
        """The true physical parameters in force at time ``t`` (after a payload change);
        None when the scenario does not give the paper's ``m, I, R, r``."""
        if self.params is None:
            return None
        if self.payload is not None and t >= self.payload.time:
            return RobotParams(self.payload.m, self.payload.I, self.params.R, self.params.r, self.params.d)
        return self.params

    # -- export
    def _plain(self) -> dict:
        def vec(v):
            return None if v is None else [float(x) for x in v]

        d: dict[str, Any] = {
            "name": self.name,
            "description": self.description,
            "T": self.T,
            "dt": self.dt,
            "torque_limit": self.torque_limit,
            "reference": copy.deepcopy(dict(self.reference_spec)) if isinstance(self.reference_spec, Mapping)
            else self.reference_spec,
            "initial": _fields_of(self.initial),
            "params": dict(self.extra_params) if self.params is None else
            {**_fields_of(self.params), **dict(self.extra_params)},
            "gains": None if self.gains is None else {
                "k1": self.gains.k1, "k2": self.gains.k2, "k3": self.gains.k3,
                "K4": vec(self.gains.K4), "kd": vec(self.gains.kd),
                "Gamma": vec(self.gains.Gamma), "W0": vec(self.gains.W0),
            },
            "friction": None if self.friction is None else {
                "f1": self.friction.f1, "f2": self.friction.f2,
                **({} if self.friction.step is None else
                   {"step": {"time": self.friction.step.time, "value": self.friction.step.value}}),
            },
            "payload": _fields_of(self.payload),
            "noise": _fields_of(self.noise),
        }
        if self.fierro_lewis is not None:  # only when given: the other scenarios' dicts are unchanged
            d["fierro_lewis"] = self.fierro_lewis.to_table()
        if self.nmpc is not None:  # only when given, as [fierro_lewis]
            d["nmpc"] = self.nmpc.to_table()
        if self.contact is not None:  # only when given
            d["contact"] = self.contact.to_table()
        return d

    def to_dict(self, *, derived: bool = False) -> dict:
        """Plain JSON-able dict in the TOML layout (absent optional parts are ``None``);
        :func:`scenario_from_dict` rebuilds an equal scenario from it.  With
        ``derived=True`` a ``"derived"`` entry adds N, t_final, events and notes
        (for reports; not accepted back)."""
        d = jsonio.to_jsonable(self._plain())
        if derived:
            d["derived"] = {
                "n_steps": self.n_steps,
                "t_final": self.t_final,
                "event_time": self.event_time,
                "events": [[t, label] for t, label in self.events],
                "notes": list(self.notes),
                "warnings": list(self.warnings),
                "source": self.source,
                "reference": jsonio.to_jsonable(self.reference.to_spec()),
            }
        return d

    def with_overrides(self, overrides: Mapping[str, Any]) -> "Scenario":
        """A validated copy with ``overrides`` applied (dotted keys, e.g. ``"gains.k1"``).

        Overrides act on the values as given (before any rounding of event
        times).  A value of ``None`` for an optional key removes it
        (``"friction"``, ``"payload"``, ``"noise"``, ``"torque_limit"``).  Unknown
        keys, and every problem of the result, are reported in one
        :class:`ScenarioError`.
        """
        data = _copy_plain(self._input)
        problems: list[str] = []
        for key, value in overrides.items():
            if not isinstance(key, str) or not key:
                problems.append(f"override keys must be non-empty strings, got {key!r}")
                continue
            parts = key.split(".")
            node = data
            ok = True
            for i, part in enumerate(parts[:-1]):
                nxt = node.get(part)
                if nxt is None:
                    head = ".".join(parts[: i + 1])
                    if i == 0 and part not in (*_TABLES, "reference"):
                        problems.append(f"unknown override key {key!r}: {head!r} is not a table "
                                        f"(tables: {', '.join(sorted((*_TABLES, 'reference')))})")
                        ok = False
                        break
                    nxt = node[part] = {}
                elif not isinstance(nxt, dict):
                    problems.append(f"override key {key!r}: {'.'.join(parts[: i + 1])!r} is not a table")
                    ok = False
                    break
                node = nxt
            if not ok:
                continue
            leaf = parts[-1]
            if nesting_depth(value) > MAX_NESTING:
                problems.append(f"override {key!r}: value nested deeper than {MAX_NESTING} levels")
                continue
            if value is None:
                node.pop(leaf, None)
            else:
                node[leaf] = copy.deepcopy(value)
        source = f"{self.source or self.name} with overrides"
        if problems:
            parsed, more = _parse(data, None)
            raise ScenarioError(problems + more, source=source)
        return _build(data, source=self.source, label=source, owned=True)


def _copy_plain(data: Any) -> Any:
    """A copy of plain TOML-like data (dicts, lists, tuples of scalars), as ``copy.deepcopy``
    gives it for such data but without its memo machinery (the input of a validated scenario
    holds nothing else; any other object is deep-copied)."""
    if isinstance(data, dict):
        return {k: _copy_plain(v) for k, v in data.items()}
    if isinstance(data, list):
        return [_copy_plain(v) for v in data]
    if isinstance(data, tuple):
        return tuple(_copy_plain(v) for v in data)
    if data is None or isinstance(data, (str, int, float, bool)):
        return data
    return copy.deepcopy(data)


def _fields_of(obj: Any) -> dict | None:
    """Fields of a flat settings dataclass as a dict (None for None)."""
    if obj is None:
        return None
    return {k: getattr(obj, k) for k in obj.__dataclass_fields__}


def _build(data: Mapping, *, source: str | None, label: str | None = None, owned: bool = False) -> Scenario:
    """The validated :class:`Scenario` of ``data`` (every problem in one :class:`ScenarioError`).

    ``data`` is parsed once here; the instance is then assembled from the parsed, normalised
    fields directly, without the public constructor's second parse in ``__post_init__`` (the
    same :func:`_parse` on the same values: a test compares both routes field by field).
    ``owned``: ``data`` is this module's private copy (``with_overrides``), not copied again.
    This is the hot path of a batch or campaign (one scenario per variation)."""
    parsed, problems = _parse(data, source)
    if problems:
        raise ScenarioError(problems, source=label or source)
    raw = dict(data) if owned else copy.deepcopy(dict(data))
    scn = object.__new__(Scenario)
    values = {**parsed["fields"], "source": source, "reference": parsed["reference"], "_input": raw,
              "notes": tuple(dict.fromkeys(parsed["notes"])), "warnings": parsed["warnings"]}
    for f in dataclass_fields(Scenario):
        if f.name in values:
            object.__setattr__(scn, f.name, values[f.name])
        elif f.default is not MISSING:
            object.__setattr__(scn, f.name, f.default)
        elif f.default_factory is not MISSING:
            object.__setattr__(scn, f.name, f.default_factory())
        else:  # pragma: no cover - _parse returns every required field
            raise RuntimeError(f"_parse returned no value for the field {f.name!r}")
    return scn


# --------------------------------------------------------------------------- loading


def scenario_from_dict(data: Mapping[str, Any], *, source: str | None = None) -> Scenario:
    """Validate a parsed scenario table (e.g. from ``tomllib`` or :meth:`Scenario.to_dict`)."""
    return _build(data, source=source)


def list_scenarios() -> list[str]:
    """Names of the scenarios shipped in ``toolbox/scenarios/``."""
    return sorted(p.stem for p in SCENARIO_DIR.glob("*.toml"))


def _resolve(name_or_path: str | Path) -> Path:
    if isinstance(name_or_path, Path) or str(name_or_path).endswith(".toml") or "/" in str(name_or_path) \
            or "\\" in str(name_or_path):
        path = Path(name_or_path)
        try:
            is_file = path.is_file()
        except (OSError, ValueError):  # e.g. an embedded NUL byte, a name too long
            is_file = False
        if not is_file:
            raise ScenarioError(f"no scenario file {show(str(path))}{checks.cwd_note(name_or_path)}")
        return path
    names = list_scenarios()
    if name_or_path not in names:
        raise ScenarioError(f"unknown scenario {name_or_path!r}; valid names: {', '.join(names)} "
                            "(or give the path of a .toml file)")
    return SCENARIO_DIR / f"{name_or_path}.toml"


def _read_text(path: Path) -> str:
    """The UTF-8 text of a scenario file; an unreadable or non-UTF-8 file is a
    :class:`ScenarioError` naming it."""
    try:
        return path.read_text(encoding="utf-8")
    except UnicodeDecodeError as exc:
        raise ScenarioError(f"{str(path)!r} is not UTF-8 text (byte {exc.start}: {exc.reason}); "
                            "a scenario file must be UTF-8 TOML", source=str(path)) from None
    except OSError as exc:
        raise ScenarioError(f"cannot read scenario file {str(path)!r}: {exc.strerror or exc}",
                            source=str(path)) from None


def scenario_toml_text(name_or_path: str | Path) -> str:
    """The text of a scenario's TOML file (by name or path)."""
    return _read_text(_resolve(name_or_path))


def _parse_toml(text: str, source: str) -> dict:
    try:
        return tomllib.loads(text)
    except tomllib.TOMLDecodeError as exc:
        raise ScenarioError(f"{source!r}: TOML syntax error: {exc}", source=source) from None
    except RecursionError:
        raise ScenarioError(f"{source!r}: tables/lists nested too deeply for the TOML reader (at most "
                            f"{MAX_NESTING} levels are accepted)", source=source) from None


def load_scenario(name_or_path: str | Path) -> Scenario:
    """Load and validate a scenario by name (:func:`list_scenarios`) or from a TOML path."""
    path = _resolve(name_or_path)
    return _build(_parse_toml(_read_text(path), str(path)), source=str(path))

