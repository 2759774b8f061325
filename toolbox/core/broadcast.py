"""One broadcasting rule for per-weight vectors (``Gamma``, ``W0``): used by every command.

A scenario's ``gains.Gamma`` and ``gains.W0`` (and the simulator's ``gamma`` / ``W0``
options) give one entry per network weight; a model has its own weight count (the paper's
3, a user model's 12, ...).  :func:`per_weight` is the rule the simulator, the
linearisation, the verification and the code generators share: a vector of ``n`` entries is
taken as is; a vector whose entries are all equal (``[1, 1, 1]``, ``[1]``) is broadcast to
``n``; anything else is a problem naming both lengths.  An *option* given in code
(``simulate(gamma=..., W0=...)``, ``option=True``) is stricter: one number or exactly ``n``
values, so that ``gamma=[1] * 1000`` for a 3-weight model is an error, not a broadcast.
"""
from __future__ import annotations

from typing import Sequence

__all__ = ["per_weight", "per_weight_problem"]


def per_weight_problem(name: str, length: int, n: int, source: str = "") -> str:
    """The message for a vector ``name`` of ``length`` entries that cannot serve ``n`` weights."""
    return (f"{name}{source} has {length} entries but the controller model has {n} weights "
            "(give one entry per weight, or equal entries to broadcast)")


def per_weight(name: str, value: Sequence[float], n: int, problems: list[str], *,
               source: str = "", option: bool = False, model: str = "") -> tuple[float, ...] | None:
    """``value`` as ``n`` per-weight entries (see the module doc), or a problem and None."""
    value = tuple(value)
    if len(value) == n:
        return value
    if option:
        if len(value) == 1:
            return value * n
        problems.append(f"{name}{source} has {len(value)} entries but the controller model{model} has {n} "
                        f"weights: give one number (the same for every weight) or exactly {n} values")
        return None
    if len(value) >= 1 and len(set(value)) == 1:
        return value[:1] * n  # a uniform vector is broadcast to the model's weight count
    problems.append(per_weight_problem(name, len(value), n, source))
    return None
