"""The options of one simulation: :class:`SimOptions`, a frozen dataclass validated on construction.

Every simulator default lives here (:data:`DEFAULTS`, the field defaults of
:class:`SimOptions`, :data:`BATCH_THREADS`, :data:`MEMORY_FRACTION`); the one physical
default the scenario files do not give (a model extension's wheel inertia ``I_w``) is
:data:`toolbox.codegen.functions.EXTRA_PARAM_DEFAULTS`, re-exported as
:data:`PARAMETER_DEFAULTS`.

``SimOptions(**kw)`` checks every option that does not depend on the scenario or the
controller (types, ranges, names of models, engines, robust terms) and raises one
:class:`~toolbox.errors.UsageError` naming every bad option with the value received;
what depends on them (a parameter name of the controller's model, a vector's length
against the model's weights, ``control_period`` against ``dt`` and ``T``, the
Lyapunov signals a controller defines) is checked when the options are bound to a
scenario and a controller (:mod:`toolbox.sim.simulate`).  ``SimOptions.from_kwargs``
does the same for a keyword bag and also names unknown keywords (with the valid
ones); ``dataclasses.replace(options, robust="tanh")`` re-validates.

Normal forms: vectors are tuples of floats, parameter mappings are read-only
mappings ``name -> float``, ``lyapunov`` is ``None`` (the default: ``L`` when the
controller defines it), ``True`` (all), ``False``/``()`` (none) or a tuple of names.
"""
from __future__ import annotations

import dataclasses
import os
from collections.abc import Mapping
from dataclasses import dataclass, field, fields
from types import MappingProxyType
from typing import Any

from toolbox.codegen import functions as F
from toolbox.core import checks
from toolbox.errors import UsageError
from toolbox.model.controllers import ROBUST_CHOICES
from toolbox.model.loader import model_handle
from toolbox.model.plant import PLANT_KINDS
from toolbox.model.scenario import check_physical_parameter

__all__ = ["SimOptions", "DEFAULTS", "OPTION_NAMES", "BATCH_THREADS", "MEMORY_FRACTION", "ENGINES",
           "PARAMETER_DEFAULTS", "MAX_RECORD_EVERY", "MAX_THREADS"]

#: ``'c'``: the generated step in a C loop (:mod:`toolbox.sim.cloop`, the default with a
#: compiler); ``'casadi'``: compiled 1000-step blocks chained by CasADi (its virtual
#: machine without a compiler).  Both evaluate the same generated step code.
ENGINES = ("c", "casadi")

#: Threads of a batch (:func:`toolbox.sim.simulate.simulate_batch`) unless given.
BATCH_THREADS = 2
#: Most threads a batch may ask for (the C driver uses at most 64).
MAX_THREADS = 64
#: A run may allocate at most this fraction of the machine's physical memory, unless
#: ``memory_limit`` (bytes) says otherwise.
MEMORY_FRACTION = 0.5
#: Largest ``record_every``.
MAX_RECORD_EVERY = 10**9
#: Physical parameters that the scenario files do not give (see the module docstring).
PARAMETER_DEFAULTS = MappingProxyType(dict(F.EXTRA_PARAM_DEFAULTS))

#: 'kinematic' follows from the controller; 'mujoco': the contact-physics plant (toolbox.sim.mujoco_plant)
_USER_PLANTS = (*(k for k in PLANT_KINDS if k != "kinematic"), "mujoco")


def _frozen_params(name: str, value: Any, problems: list[str]) -> Mapping[str, float] | None:
    if value is None:
        return None
    if not isinstance(value, Mapping):
        problems.append(f"{name} must be a mapping NAME -> number (e.g. {{'d': 0.1}}), got {checks.show(value)}")
        return None
    out: dict[str, float] = {}
    n0 = len(problems)
    for key, val in value.items():
        if not isinstance(key, str) or not key:
            problems.append(f"{name}: parameter names must be non-empty strings, got {checks.show(key)}")
            continue
        v = check_physical_parameter(f"{name}.{key}", key, val, problems)
        if v is not None:
            out[key] = v
    return MappingProxyType(out) if len(problems) == n0 else None


def _lyapunov(value: Any, problems: list[str]):
    if value is None or isinstance(value, bool):
        return value
    if isinstance(value, str):
        value = (value,)
    if isinstance(value, (list, tuple)) and all(isinstance(v, str) for v in value):
        return tuple(value)
    problems.append(f"lyapunov must be true, false, null or a list of signal names (L, L_dot), "
                    f"got {checks.show(value)}")
    return None


@dataclass(frozen=True)
class SimOptions:
    """The options of a simulation (see the module docstring); validated on construction.

    ``plant_model`` / ``controller_model``   robot model simulated / assumed by the controller: a model
                                              reference (:mod:`toolbox.model.loader`: a built-in name, a
                                              RobotModel, ``module:function``, ``file.py:function``),
                                              stored as its resolved name
    ``robust``, ``epsilon``                   robust term of the ``nn`` laws: sign | tanh | none, boundary layer
    ``gamma``, ``W0``                         learning gains / initial weights (None: the scenario's)
    ``control_period``                        None: continuous control; else a zero-order hold [s]
    ``plant``                                 ``'reduced'`` or ``'full'`` equations, or ``'mujoco'`` (contact
                                              physics, :mod:`toolbox.sim.mujoco_plant`)
    ``overrides``                             scenario overrides (``{"gains.k1": 2.0}``)
    ``plant_params`` / ``controller_params``  true / nominal physical parameters that differ from the scenario's
    ``lyapunov``                              which of ``L``, ``L_dot`` to record
    ``torque_limit``                          overrides the scenario's saturation [N m]
    ``engine``                                ``'c'`` | ``'casadi'`` | None (the default engine)
    ``record_every``                          keep every k-th sample in the result (the engine integrates
                                              every step; ``1`` keeps all)
    ``memory_limit``                          most bytes a run may allocate (None: :data:`MEMORY_FRACTION` of
                                              the physical memory)
    ``freeze_when_saturated``                 learning frozen (Wdot = 0) while a wheel torque is saturated
                                              (the ``nn`` laws; needs a torque limit; :mod:`toolbox.sim.antiwindup`)
    ``projection_bound``                      W_max: Wdot = Proj(W, Gamma Y^T e_c) keeps |W - W(0)| <= W_max
                                              (the ``nn`` laws; None: no projection)
    """

    plant_model: Any = "paper"
    controller_model: Any = "paper"
    robust: str = "sign"
    epsilon: float = 0.05
    gamma: tuple[float, ...] | None = None
    W0: tuple[float, ...] | None = None
    control_period: float | None = None
    plant: str = "reduced"
    overrides: Mapping[str, Any] = field(default_factory=lambda: MappingProxyType({}))
    plant_params: Mapping[str, float] | None = None
    controller_params: Mapping[str, float] | None = None
    lyapunov: bool | tuple[str, ...] | None = None
    torque_limit: float | None = None
    engine: str | None = None
    record_every: int = 1
    memory_limit: int | None = None
    freeze_when_saturated: bool = False
    projection_bound: float | None = None

    def __post_init__(self) -> None:
        problems: list[str] = []
        self._normalise(problems)
        if problems:
            raise UsageError(problems)

    def _normalise(self, problems: list[str]) -> None:
        put = lambda name, value: object.__setattr__(self, name, value)  # noqa: E731
        for name in ("plant_model", "controller_model"):  # a built-in name, or any model reference
            handle = model_handle(name, getattr(self, name), problems)
            if handle is not None:
                put(name, handle)
        checks.one_of("robust term", self.robust, ROBUST_CHOICES, problems)
        checks.one_of("plant", self.plant, _USER_PLANTS, problems)
        if self.engine is not None:
            checks.one_of("engine", self.engine, ENGINES, problems)
        eps = checks.finite_positive("epsilon", self.epsilon, problems)
        if eps is not None:
            put("epsilon", eps)
        if self.gamma is not None:
            put("gamma", checks.finite_vector("gamma", self.gamma, problems, rule=">=0", scalar=True))
        if self.W0 is not None:
            put("W0", checks.finite_vector("W0", self.W0, problems, scalar=True))
        for name in ("control_period", "torque_limit"):
            if getattr(self, name) is not None:
                put(name, checks.finite_positive(name, getattr(self, name), problems))
        over = self.overrides
        if over is None:
            over = {}
        if not isinstance(over, Mapping):
            problems.append(f"overrides must be a mapping of scenario keys to values, got {checks.show(over)}")
            over = {}
        elif checks.nesting_depth(over) > checks.MAX_NESTING:
            problems.append(f"overrides nested deeper than {checks.MAX_NESTING} levels")
            over = {}
        put("overrides", MappingProxyType(dict(over)))
        for name in ("plant_params", "controller_params"):
            put(name, _frozen_params(name, getattr(self, name), problems))
        put("lyapunov", _lyapunov(self.lyapunov, problems))
        every = checks.integer("record_every", self.record_every, problems, minimum=1, maximum=MAX_RECORD_EVERY)
        if every is not None:
            put("record_every", every)
        if self.memory_limit is not None:
            lim = checks.finite_positive("memory_limit (bytes)", self.memory_limit, problems)
            if lim is not None:
                put("memory_limit", int(lim))
        freeze = checks.boolean("freeze_when_saturated", self.freeze_when_saturated, problems)
        if freeze is not None:
            put("freeze_when_saturated", freeze)
        if self.projection_bound is not None:
            put("projection_bound", checks.finite_positive("projection_bound (W_max)", self.projection_bound,
                                                           problems))

    # -- construction from keywords
    @classmethod
    def from_kwargs(cls, base: "SimOptions | None" = None, **kwargs: Any) -> "SimOptions":
        """``base`` (default: all defaults) with ``kwargs`` replaced; unknown keywords and every
        bad value are named in one :class:`UsageError`."""
        problems: list[str] = []
        opts = cls.collect(problems, base, **kwargs)
        if problems:
            raise UsageError(list(dict.fromkeys(problems)))
        return opts

    @classmethod
    def collect(cls, problems: list[str], base: "SimOptions | None" = None, **kwargs: Any) -> "SimOptions | None":
        """As :meth:`from_kwargs`, with the problems appended to ``problems`` (None if any)."""
        if base is not None and not isinstance(base, SimOptions):
            problems.append(f"options must be a SimOptions, got {checks.show(base)}")
            base = None
        unknown = sorted(set(kwargs) - set(OPTION_NAMES))
        if unknown:
            problems.append(f"unknown option(s) {', '.join(unknown)} "
                            f"(valid: {', '.join(sorted(OPTION_NAMES))})")
        known = {k: v for k, v in kwargs.items() if k in OPTION_NAMES}
        try:
            if base is None:
                return cls(**known)
            return dataclasses.replace(base, **known)
        except UsageError as exc:
            problems.extend(exc.problems)
            return None

    # -- export
    def changed(self) -> dict[str, Any]:
        """The options that differ from :data:`DEFAULTS` (plain values)."""
        out = {}
        for f in fields(self):
            value = _plain(getattr(self, f.name))
            if value != _plain(DEFAULTS[f.name]):
                out[f.name] = value
        return out

    def to_dict(self) -> dict[str, Any]:
        """Every option as plain JSON-able values."""
        return {f.name: _plain(getattr(self, f.name)) for f in fields(self)}

    def __repr__(self) -> str:
        changed = self.changed()
        inner = ", ".join(f"{k}={v!r}" for k, v in changed.items())
        return f"SimOptions({inner})" if inner else "SimOptions()"

    __str__ = __repr__

    def memory_limit_bytes(self) -> tuple[int, str]:
        """``(limit, where it comes from)``: ``memory_limit``, else :data:`MEMORY_FRACTION` of the
        physical memory (``os.sysconf``), else no limit (a very large number)."""
        if self.memory_limit is not None:
            return self.memory_limit, "memory_limit"
        total = physical_memory()
        if total is None:
            return 2**62, "no limit (physical memory unknown)"
        return int(MEMORY_FRACTION * total), f"{MEMORY_FRACTION:g} of the physical memory ({format_bytes(total)})"


def _plain(value: Any) -> Any:
    if isinstance(value, Mapping):
        return {str(k): _plain(v) for k, v in value.items()}
    if isinstance(value, (list, tuple)):
        return [_plain(v) for v in value]
    return value


def physical_memory() -> int | None:
    """Bytes of physical memory (``os.sysconf``), or None where unknown."""
    try:
        return int(os.sysconf("SC_PAGE_SIZE")) * int(os.sysconf("SC_PHYS_PAGES"))
    except (AttributeError, OSError, ValueError):  # pragma: no cover - not POSIX
        return None


def format_bytes(n: float) -> str:
    """``1.5 GB`` style (powers of 1000)."""
    for unit in ("B", "kB", "MB", "GB", "TB", "PB"):
        if abs(n) < 1000 or unit == "PB":
            return f"{n:.3g} {unit}" if unit != "B" else f"{int(n)} B"
        n /= 1000.0
    return f"{n:.3g} PB"  # pragma: no cover


#: The names of the options (the keywords of ``simulate`` besides scenario, controller, cache).
OPTION_NAMES: tuple[str, ...] = tuple(f.name for f in fields(SimOptions))
#: Every option's default, in one place (the field defaults of :class:`SimOptions`).
DEFAULTS: Mapping[str, Any] = MappingProxyType({f.name: getattr(SimOptions(), f.name) for f in fields(SimOptions)})
