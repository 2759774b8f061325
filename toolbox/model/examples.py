"""Where the shipped examples are: :func:`examples_dir`, so that the README's snippets and a user's
script refer to them from any working directory.

Every path a user gives (a scenario file, a model file ``path/to/robot.py:robot``, ``--out``,
``--cost``, ...) is taken relative to the *current working directory*, as by any Unix tool; the
examples are files of the source checkout (``examples/``: the robot models ``robots/pioneer.py``,
``robots/tool_point.py``, the scenario ``robots/tool_point_route.toml``, the notebook), found
here from the package's own location.
"""
from __future__ import annotations

from pathlib import Path

from toolbox.errors import UsageError

__all__ = ["examples_dir"]

_CHECKOUT = Path(__file__).resolve().parents[2]


def examples_dir() -> Path:
    """The absolute path of the checkout's ``examples/`` folder (a :class:`~toolbox.errors.UsageError`
    naming where it was looked for when the toolbox is installed without its checkout)."""
    path = _CHECKOUT / "examples"
    if not (path / "robots").is_dir():
        raise UsageError(f"the examples are not installed: {str(path)!r} does not exist (they are part of the "
                         "source checkout: clone it, or give your own files' paths, relative to the current "
                         "directory)")
    return path
