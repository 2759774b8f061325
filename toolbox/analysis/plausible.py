"""Implausible runs: a run that did not diverge, but whose numbers no real robot produces.

A run is *implausible* when its RMS wheel torque (``rms_wheel_torque``) exceeds the torque
bound, or its peak wheel speed (``peak_wheel_speed``) exceeds the wheel-speed bound:

* torque bound: the scenario's ``torque_limit`` when it has one, else :data:`PLAUSIBLE_TORQUE`
  (the RMS is at most the peak, so no motor of the robot delivered it);
* wheel-speed bound: the scenario's ``[contact] motor_speed_limit`` when it has one (> 0), else
  :data:`PLAUSIBLE_WHEEL_SPEED`.

One rule for the study and the campaign reports (:mod:`toolbox.report.study`,
:mod:`toolbox.report.headlines`, :mod:`toolbox.report.campaign`): such runs are flagged, counted
apart from the diverged ones, and never ranked or put into statistics.  A metric that is None
(undefined, e.g. no wheel parameters) never makes a run implausible.
"""
from __future__ import annotations

import math
from typing import Any, Mapping

__all__ = ["PLAUSIBLE_TORQUE", "PLAUSIBLE_WHEEL_SPEED", "bound", "implausible_reasons", "is_implausible"]

#: the RMS wheel torque (N m) above which a run counts as implausible when its scenario has no
#: ``torque_limit``
# choice: 100 N m: 50x the largest torque the paper's robot uses on its scenarios (~2 N m,
# computed-torque's initial transient) and far beyond any wheel motor of a 10-30 kg robot; the
# issue's runs at 1,200 N m are 600x
PLAUSIBLE_TORQUE = 100.0

#: the wheel spin rate (rad/s) above which a run counts as implausible when its scenario has no
#: ``[contact] motor_speed_limit``
# choice: 1000 rad/s = 9,550 rpm at the wheel, beyond the no-load speed of any geared wheel motor
# (hub and geared DC motors of small robots: 100-600 rpm at the wheel, ~10-60 rad/s); the paper's
# robot (r = 0.05 m) at its 0.5 m/s reference spins its wheels at ~10 rad/s, 100x below
PLAUSIBLE_WHEEL_SPEED = 1000.0


def bound(limit: Any, default: float) -> float:
    """``limit`` as a bound when it is a finite number > 0 (a scenario's limit), else ``default``."""
    if isinstance(limit, bool):
        return default
    try:
        v = float(limit)
    except (TypeError, ValueError):
        return default
    return v if math.isfinite(v) and v > 0 else default


def _number(v: Any) -> float | None:
    if isinstance(v, bool) or not isinstance(v, (int, float)):
        return None
    v = float(v)
    return v if math.isfinite(v) else None


def implausible_reasons(metrics: Mapping[str, Any], torque_bound: float = PLAUSIBLE_TORQUE,
                        speed_bound: float = PLAUSIBLE_WHEEL_SPEED) -> dict[str, tuple[float, float]]:
    """``{"torque" | "wheel speed": (value, bound)}`` for each bound the run's ``metrics`` (a
    :func:`~toolbox.analysis.metrics.compute_metrics` dict) exceed; empty for a plausible run, a
    diverged run, or metrics that are None."""
    if metrics.get("diverged"):
        return {}
    out = {}
    tq = _number(metrics.get("rms_wheel_torque"))
    if tq is not None and tq > torque_bound:
        out["torque"] = (tq, float(torque_bound))
    ws = _number(metrics.get("peak_wheel_speed"))
    if ws is not None and ws > speed_bound:
        out["wheel speed"] = (ws, float(speed_bound))
    return out


def is_implausible(metrics: Mapping[str, Any], torque_bound: float = PLAUSIBLE_TORQUE,
                   speed_bound: float = PLAUSIBLE_WHEEL_SPEED) -> bool:
    """Whether :func:`implausible_reasons` names any bound."""
    return bool(implausible_reasons(metrics, torque_bound, speed_bound))
