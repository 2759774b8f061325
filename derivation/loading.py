"""Model factories named by a reference: ``package.module:function`` or ``path/to/robot.py:function``.

:func:`load_reference` imports the module (or executes the file, relative to the working
directory), calls the factory with no arguments and returns what it gives, checked to be
a :class:`~derivation.model.RobotModel` (not checked against the supported class: that is
:func:`derivation.models.check_model`).  ``path/to/robot.py`` alone means its function
``robot``.  Every failure is a :class:`ReferenceProblem` (a ValueError) naming it; the
user's code raising anything is reported with the exception's type and message, and its
``sys.exit()`` (``SystemExit``, at import or in the factory) is a problem too, never the
exit of the calling command.
"""
from __future__ import annotations

import hashlib
import importlib
import importlib.util
import sys
from pathlib import Path

from .model import RobotModel

__all__ = ["ReferenceProblem", "load_reference", "split_reference", "is_reference"]


class ReferenceProblem(ValueError):
    """A model reference that cannot be loaded (one problem, named)."""


def is_reference(ref: str) -> bool:
    """True for text of the form ``module:function`` / ``file.py:function`` / ``file.py``."""
    return isinstance(ref, str) and (ref.endswith(".py") or (":" in ref and not ref.startswith(":")
                                                             and not ref.endswith(":")))


def split_reference(ref: str) -> tuple[str, str]:
    if ref.endswith(".py"):
        return ref, "robot"
    head, sep, func = ref.rpartition(":")
    if not sep or not head or not func:
        raise ReferenceProblem(f"{ref!r} is not a reference 'module:function' or 'path/to/robot.py:function'")
    return head, func


def _load_file(path: Path):
    name = "nhbot_user_model_" + hashlib.sha256(str(path.resolve()).encode()).hexdigest()[:16]
    spec = importlib.util.spec_from_file_location(name, path)
    if spec is None or spec.loader is None:
        raise ReferenceProblem(f"model file {str(path)!r} cannot be imported (not a Python file?)")
    module = importlib.util.module_from_spec(spec)
    sys.modules[name] = module
    try:
        spec.loader.exec_module(module)
    except SystemExit as exc:  # sys.exit() at the top of the file: not an exit of the toolbox
        sys.modules.pop(name, None)
        raise ReferenceProblem(f"model file {str(path)!r} called sys.exit({exc.code!r}) while being imported: a "
                               "model file must define its factory, not exit") from None
    except Exception as exc:  # the user's file: any error is bad input, reported with its type
        sys.modules.pop(name, None)
        raise ReferenceProblem(f"model file {str(path)!r} failed to import: {type(exc).__name__}: {exc}") from exc
    return module


def load_reference(ref: str) -> RobotModel:
    """The RobotModel the factory named by ``ref`` returns (see the module doc)."""
    head, func = split_reference(ref)
    if head.endswith(".py") or "/" in head or "\\" in head:
        path = Path(head)
        if not path.is_file():
            raise ReferenceProblem(f"model file {head!r} not found (relative to {Path.cwd()})")
        module = _load_file(path)
    else:
        try:
            module = importlib.import_module(head)
        except SystemExit as exc:
            raise ReferenceProblem(f"model module {head!r} called sys.exit({exc.code!r}) while being imported: a "
                                   "model module must define its factory, not exit") from None
        except Exception as exc:
            raise ReferenceProblem(f"model module {head!r} cannot be imported: {type(exc).__name__}: {exc}") \
                from exc
    fn = getattr(module, func, None)
    if not callable(fn):
        found = sorted(n for n, v in vars(module).items() if callable(v) and not n.startswith("_")
                       and getattr(v, "__module__", None) == module.__name__)
        raise ReferenceProblem(f"{head!r} has no function {func!r} (functions: {', '.join(found) or 'none'})")
    try:
        obj = fn()
    except SystemExit as exc:  # the factory must return a model: its sys.exit() is not the toolbox's exit
        raise ReferenceProblem(f"model factory {ref!r} called sys.exit({exc.code!r}) instead of returning a "
                               "derivation.model.RobotModel") from None
    except Exception as exc:
        raise ReferenceProblem(f"model factory {ref!r} raised {type(exc).__name__}: {exc}") from exc
    if not isinstance(obj, RobotModel):
        raise ReferenceProblem(f"{ref}() must give a derivation.model.RobotModel, got {type(obj).__name__}")
    return obj
