"""Model references: a built-in name, a RobotModel object, or a factory in a module or a file.

:func:`resolve_model` turns any *model reference* into the name every other part of the
toolbox takes (options, step plans, generated functions, results):

``"paper"``, ``"com"``, ``"paper-wheels"``
    a model of :func:`derivation.models.registry` (the name itself; no SymPy is imported).
a :class:`derivation.model.RobotModel`
    checked (:func:`derivation.models.check_model`: the supported class, every problem
    named), then registered in this process (:func:`toolbox.codegen.keys.register_model`):
    the name is a handle ``<model name>@<12 hex digits of its canonical digest>``, so two
    models with the same name but other content never share a name, a cache key or a
    result.
``"package.module:function"`` / ``"path/to/robot.py:function"``
    the factory ``function()`` (no arguments) imported from the module or executed from
    the file (relative to the working directory), which must return a RobotModel; then as
    above.  ``"path/to/robot.py"`` alone (or a :class:`pathlib.Path` to it) means its function
    ``robot``.  The shipped examples: ``toolbox.examples_dir() / "robots" / "pioneer.py"``.

Python references are accepted only from the command line and the Python API
(``allow_code=True``, the default).  A reference read from a file (a campaign spec's
``[options]``, anything a shared file can name) is resolved with ``from_file=PATH``: a
built-in registry name only, checked before anything is imported, so a shared file can
never run code (``"os:abort"``, ``"x.py:robot"`` are refused, naming the file); a
scenario file never names a model at all.

Parameter values of a model: its ``nominal`` values (:func:`nominal_values`), overridden
by the scenario's ``[params]``, overridden by ``--set params.NAME=`` (an override of the
scenario) and by explicit ``plant_params`` / ``controller_params``.  See
:func:`parameter_problems` for the rules.

Every problem is a :class:`ModelReferenceError` (a :class:`~toolbox.errors.UsageError`).
"""
from __future__ import annotations

import os
from typing import Any, Mapping

from toolbox.codegen import keys
from toolbox.errors import UsageError

__all__ = ["ModelReferenceError", "resolve_model", "load_model", "model_handle", "nominal_values",
           "parameter_kinds", "scenario_parameter_values", "is_builtin", "describe", "builtin_names", "parameter_problems"]


class ModelReferenceError(UsageError):
    """A model reference that cannot be resolved, or a model outside the supported class."""


_BUILTIN_NAMES: tuple[str, ...] | None = None


def builtin_names() -> tuple[str, ...]:
    """The registry's model names (without importing SymPy)."""
    global _BUILTIN_NAMES
    if _BUILTIN_NAMES is None:
        from toolbox.codegen.functions import _KNOWN_MODELS

        _BUILTIN_NAMES = tuple(_KNOWN_MODELS)
    return _BUILTIN_NAMES


def is_builtin(name: Any) -> bool:
    return isinstance(name, str) and name in builtin_names()


def _is_robot_model(obj: Any) -> bool:
    return type(obj).__name__ == "RobotModel" and type(obj).__module__ == "derivation.model"


def _check(obj: Any, where: str) -> Any:
    from derivation.model import ModelError
    from derivation.models import check_model

    if not _is_robot_model(obj):
        raise ModelReferenceError(f"{where} must give a derivation.model.RobotModel, got {type(obj).__name__}")
    try:
        return check_model(obj)
    except ModelError as exc:
        raise ModelReferenceError([f"model {exc.model_name!r} ({where}): {p}" for p in exc.problems]) from None


def _file_rule(ref: Any, from_file: str) -> None:
    """A model named in a file: a built-in registry name, nothing else (see the module doc)."""
    if not is_builtin(ref):
        raise ModelReferenceError(
            f"model {ref!r} (in {from_file}): a file may name a built-in model only "
            f"({', '.join(builtin_names())}); a Python model ('module:function', 'robot.py:function') "
            "runs code and is given on the command line (--model, --plant-model, --controller-model) "
            "or in the Python API")


def load_model(ref: Any, *, allow_code: bool = True, from_file: str | None = None):
    """The checked :class:`~derivation.model.RobotModel` of a reference (see the module doc);
    ``from_file``: the file the reference was read from (then a built-in name only)."""
    if from_file is not None:
        _file_rule(ref, from_file)
    if _is_robot_model(ref):
        return _check(ref, "the RobotModel given")
    if isinstance(ref, os.PathLike):  # a model file as a Path: its function ``robot``
        ref = os.fspath(ref)
    if not isinstance(ref, str) or not ref:
        raise ModelReferenceError(f"a model must be a name, a 'module:function' / 'file.py:function' reference "
                                  f"or a RobotModel, got {type(ref).__name__}")
    if keys.is_registered(ref):
        return keys.registered_model(ref)
    if is_builtin(ref):
        from derivation.models import registry

        return registry()[ref]()
    from derivation.loading import ReferenceProblem, is_reference, load_reference

    if not is_reference(ref):
        raise ModelReferenceError(
            f"unknown model {ref!r}: not a built-in model ({', '.join(builtin_names())}) and not a "
            "reference 'module:function' or 'path/to/robot.py:function'")
    if not allow_code:
        raise ModelReferenceError(f"model {ref!r}: only a built-in model name is allowed here "
                                  f"({', '.join(builtin_names())}); Python model files are named on the "
                                  "command line (--model) or in the Python API, never in a scenario file")
    try:
        obj = load_reference(ref)
    except ReferenceProblem as exc:
        raise ModelReferenceError(str(exc)) from exc
    return _check(obj, f"{ref}()")


def resolve_model(ref: Any, *, allow_code: bool = True, from_file: str | None = None) -> str:
    """The name of a model reference that the toolbox takes everywhere (see the module doc):
    a built-in name as is, anything else the handle of the checked, registered model.
    ``from_file``: the file the reference was read from (then a built-in name only)."""
    if from_file is not None:
        _file_rule(ref, from_file)
    if isinstance(ref, str) and (is_builtin(ref) or keys.is_registered(ref)):
        return ref
    return keys.register_model(load_model(ref, allow_code=allow_code))


def model_handle(what: str, ref: Any, problems: list[str]) -> str | None:
    """:func:`resolve_model` with the problem appended to ``problems`` (None then)."""
    try:
        return resolve_model(ref)
    except ModelReferenceError as exc:
        problems.extend(f"{what}: {p}" for p in exc.problems)
        return None


def _registered(name: str):
    return keys.registered_model(name) if keys.is_registered(name) else None


def nominal_values(name: str) -> dict[str, float]:
    """The nominal parameter values of a resolved model (empty for the built-in models,
    whose numbers are the scenario's)."""
    model = _registered(name)
    return {} if model is None else {k: float(v) for k, v in model.nominal}


def scenario_parameter_values(name: str, scenario) -> dict[str, float]:
    """The parameter values a scenario gives a resolved model (one rule:
    :func:`toolbox.model.params.model_values`)."""
    from toolbox.model.params import model_values

    return model_values(name, scenario)


def parameter_kinds(name: str) -> dict[str, str]:
    """``{parameter: 'mass' | 'inertia' | 'positive'}`` of a resolved user model: the values
    that must be > 0 (empty for the built-in models: their rules are the scenario's)."""
    model = _registered(name)
    if model is None:
        return {}
    from derivation.models import _mass_and_inertia_parameters

    kinds = _mass_and_inertia_parameters(model)
    for p in model.parameters:
        if p.is_positive:
            kinds.setdefault(str(p), "positive")
    return kinds


def parameter_problems(what: str, name: str, values: Mapping[str, float]) -> list[str]:
    """Problems of the values of a user model's parameters: a mass, an inertia or a parameter
    declared positive must be > 0."""
    kinds = parameter_kinds(name)
    out = []
    for key, value in values.items():
        kind = kinds.get(key)
        if kind is not None and not value > 0:
            noun = "a mass" if kind == "mass" else "an inertia" if kind == "inertia" else "declared positive"
            out.append(f"{what}.{key} = {value!r}: {key} is {noun} of model {describe(name)} and must be > 0")
    return out


def describe(name: str) -> str:
    """A short text for a resolved model name (a user model's handle shows its name and digest)."""
    model = _registered(name)
    return repr(name) if model is None else f"{model.name!r} ({name})"
