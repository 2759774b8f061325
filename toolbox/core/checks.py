"""Central validators of user input: each appends a message naming the input to ``problems``.

Every check has the same contract::

    value = check(name, raw, problems, ...)

It returns the normalised value (a ``float``, a ``tuple`` of floats, an ``int``) when
``raw`` is acceptable, else appends one message that starts with ``name`` and shows
the value received, and returns ``None``.  Nothing is raised, so a validator can
collect every problem and raise once (``toolbox.errors.UsageError``).

A subnormal number (non-zero, below ``sys.float_info.min`` ~ 2.2e-308 in magnitude, e.g.
``1e-320``) is never a usable input: :func:`finite_number` and :func:`finite_vector` refuse
it.  :func:`physical_magnitude` bounds physical values (SI units) to
``[PHYSICAL_MIN, PHYSICAL_MAX]`` in magnitude.

The checks never raise on hostile values: integers too large for a float
(``10**400``), ``bool`` (not a number here), NaN/inf, nested containers, objects
whose ``repr`` is huge (shortened in messages), deep nesting (:func:`nesting_depth`
walks iteratively, without recursion).
"""
from __future__ import annotations

import math
import sys
from collections.abc import Mapping
from typing import Any

__all__ = [
    "MAX_NESTING",
    "as_float",
    "finite_number",
    "finite_positive",
    "finite_nonnegative",
    "finite_vector",
    "integer",
    "one_of",
    "is_subnormal",
    "nesting_depth",
    "physical_magnitude",
    "PHYSICAL_MAX",
    "PHYSICAL_MIN",
    "show",
    "missing_path",
    "cwd_note",
]

#: Deepest nesting of tables/lists accepted in a scenario or an option value.
MAX_NESTING = 32

_SHOW_LIMIT = 80

#: Largest magnitude of a physical value (SI units: a mass in kg, a length in m, a speed in m/s,
#: an initial position): beyond it the value is absurd for a wheeled robot and its squares
#: overflow within a few steps (a run that "diverges at step 0" instead of an error).
PHYSICAL_MAX = 1e9
#: Smallest magnitude of a physical value that must be > 0 (a mass, an inertia, a wheel radius
#: the equations divide by).
PHYSICAL_MIN = 1e-9


def show(value: Any) -> str:
    """``repr(value)``, shortened to about 80 characters (a 400-digit integer, a long list)."""
    try:
        text = repr(value)
    except Exception:  # noqa: BLE001 - a broken __repr__ of a user object
        text = f"<{type(value).__name__}>"
    if len(text) > _SHOW_LIMIT:
        text = f"{text[:_SHOW_LIMIT - 20]}...{text[-12:]} ({len(text)} characters)"
    return text


def as_float(value: Any) -> float | None:
    """``float(value)`` for a finite real number (int, float, numpy scalar; not bool), else None.

    An integer too large for a float (``OverflowError``) is not a finite number."""
    try:
        import numpy as np  # local: the base layer has no hard dependency on numpy
        real = (int, float, np.integer, np.floating)
        boolean = (bool, np.bool_)
    except ImportError:  # pragma: no cover - numpy is a dependency of the toolbox
        real, boolean = (int, float), (bool,)
    if isinstance(value, boolean) or not isinstance(value, real):
        return None
    try:
        out = float(value)
    except (OverflowError, ValueError):
        return None
    return out if math.isfinite(out) else None


def finite_number(name: str, value: Any, problems: list[str], *, minimum: float | None = None,
                  maximum: float | None = None, strict: bool = False) -> float | None:
    """A finite number, optionally ``>= minimum`` (``> minimum`` with ``strict``) and ``<= maximum``."""
    out = as_float(value)
    if out is None:
        problems.append(f"{name} must be a finite number, got {show(value)}")
        return None
    if _subnormal(out):
        problems.append(_subnormal_message(name, value))
        return None
    if minimum is not None:
        if strict and not out > minimum:
            problems.append(f"{name} must be > {minimum:g}, got {show(value)}")
            return None
        if not strict and not out >= minimum:
            problems.append(f"{name} must be >= {minimum:g}, got {show(value)}")
            return None
    if maximum is not None and out > maximum:
        problems.append(f"{name} must be <= {maximum:g}, got {show(value)}")
        return None
    return out


def is_subnormal(x: float) -> bool:
    """True for a non-zero float below ``sys.float_info.min`` in magnitude (``1e-320``)."""
    return x != 0.0 and abs(x) < sys.float_info.min


_subnormal = is_subnormal


def _subnormal_message(name: str, value: Any) -> str:
    return (f"{name} = {show(value)} is a subnormal number (non-zero, below {sys.float_info.min:.3g} in "
            "magnitude): not a usable value (give 0 or a normal number)")


def physical_magnitude(name: str, value: float, problems: list[str], *, positive: bool = False) -> bool:
    """False (and a problem naming ``name``) when the finite number ``value`` is beyond
    :data:`PHYSICAL_MAX` in magnitude, or, with ``positive`` (a value the equations divide by:
    a mass, an inertia, a wheel radius), below :data:`PHYSICAL_MIN`.  A subnormal ``value`` is
    False without a problem: :func:`finite_number` has reported it."""
    if _subnormal(value):
        return False
    if abs(value) > PHYSICAL_MAX:
        problems.append(f"{name} = {show(value)} is beyond {PHYSICAL_MAX:g} in magnitude: not a physical value "
                        "of a wheeled robot (SI units)")
        return False
    if positive and 0 < value < PHYSICAL_MIN:
        problems.append(f"{name} = {show(value)} is below {PHYSICAL_MIN:g}: not a physical value of a wheeled "
                        "robot (SI units; the equations divide by it)")
        return False
    return True


def finite_positive(name: str, value: Any, problems: list[str], *, maximum: float | None = None) -> float | None:
    """A finite number ``> 0`` (the check of masses, lengths, steps, gains...)."""
    return finite_number(name, value, problems, minimum=0.0, strict=True, maximum=maximum)


def finite_nonnegative(name: str, value: Any, problems: list[str]) -> float | None:
    """A finite number ``>= 0``."""
    return finite_number(name, value, problems, minimum=0.0)


def finite_vector(name: str, value: Any, problems: list[str], *, length: int | None = None,
                  rule: str | None = None, scalar: bool = False) -> tuple[float, ...] | None:
    """A list/tuple of finite numbers (``scalar=True`` also accepts one number, as a 1-vector).

    ``length``: the required number of entries; ``rule``: ``">0"`` or ``">=0"`` for every entry
    (each offending entry is named ``name[i]``)."""
    if scalar and as_float(value) is not None:
        value = [value]
    if not isinstance(value, (list, tuple)):
        problems.append(f"{name} must be a list of finite numbers, got {show(value)}")
        return None
    vals = [as_float(v) for v in value]
    if any(v is None for v in vals):
        problems.append(f"{name} must be a list of finite numbers, got {show(value)}")
        return None
    if length is not None and len(vals) != length:
        problems.append(f"{name} must have {length} entries, got {len(vals)}")
        return None
    n0 = len(problems)
    for i, v in enumerate(vals):
        if _subnormal(v):
            problems.append(_subnormal_message(f"{name}[{i}]", value[i]))
        elif rule == ">0" and not v > 0:
            problems.append(f"{name}[{i}] must be > 0, got {show(value[i])}")
        elif rule == ">=0" and not v >= 0:
            problems.append(f"{name}[{i}] must be >= 0, got {show(value[i])}")
    return None if len(problems) > n0 else tuple(vals)


def integer(name: str, value: Any, problems: list[str], *, minimum: int | None = None,
            maximum: int | None = None) -> int | None:
    """An integer (Python or numpy; not bool, not a float) within ``[minimum, maximum]``."""
    try:
        import numpy as np
        ints, boolean = (int, np.integer), (bool, np.bool_)
    except ImportError:  # pragma: no cover
        ints, boolean = (int,), (bool,)
    if isinstance(value, boolean) or not isinstance(value, ints):
        problems.append(f"{name} must be an integer, got {show(value)}")
        return None
    out = int(value)
    if minimum is not None and out < minimum:
        problems.append(f"{name} must be an integer >= {minimum}, got {show(value)}")
        return None
    if maximum is not None and out > maximum:
        problems.append(f"{name} must be an integer <= {maximum}, got {show(value)}")
        return None
    return out


def boolean(name: str, value: Any, problems: list[str]) -> bool | None:
    """``True`` or ``False`` (Python or numpy bool; not 0/1, not a string)."""
    try:
        import numpy as np
        kinds: tuple = (bool, np.bool_)
    except ImportError:  # pragma: no cover
        kinds = (bool,)
    if not isinstance(value, kinds):
        problems.append(f"{name} must be true or false, got {show(value)}")
        return None
    return bool(value)


def one_of(name: str, value: Any, valid, problems: list[str]) -> Any:
    """``value`` if it is one of ``valid`` (compared as strings only: a list or dict never matches)."""
    valid = tuple(valid)
    if isinstance(value, str) and value in valid:
        return value
    problems.append(f"unknown {name} {show(value)}; valid: {', '.join(map(str, valid))}")
    return None


def nesting_depth(value: Any, limit: int = MAX_NESTING) -> int:
    """Depth of nested mappings/lists/tuples in ``value`` (0 for a scalar), counted without
    recursion and only up to ``limit + 1`` (deeper is reported as ``limit + 1``)."""
    deepest = 0
    stack = [(value, 0)]
    while stack:
        node, depth = stack.pop()
        if isinstance(node, Mapping):
            children = list(node.values())
        elif isinstance(node, (list, tuple)):
            children = list(node)
        else:
            continue
        depth += 1
        if depth > limit:
            return limit + 1
        deepest = max(deepest, depth)
        stack.extend((child, depth) for child in children)
    return deepest



def cwd_note(raw: Any) -> str:
    """`` (relative to the current directory /x/y)`` for a relative path the user gave, else ``""``:
    every path a user gives is taken from the current working directory, as by any Unix tool
    (never from the toolbox's checkout), and a message about a missing one says which it was."""
    import os

    try:
        if isinstance(raw, (str, os.PathLike)) and not os.path.isabs(os.fspath(raw)):
            return f" (relative to the current directory {os.getcwd()})"
    except (OSError, ValueError):  # a removed working directory, an embedded NUL byte
        pass
    return ""


def missing_path(label: str, raw: Any, what: str = "file") -> str:
    """The message for a path the user gave that is not there: ``LABEL 'path': no such WHAT``
    and, for a relative path, the directory it was taken from (:func:`cwd_note`)."""
    import os

    # a path is named in full (never abbreviated like other values: the user must find it)
    text = repr(os.fspath(raw)) if isinstance(raw, (str, os.PathLike)) else show(raw)
    return f"{label} {text}: no such {what}{cwd_note(raw)}"
