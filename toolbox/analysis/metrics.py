"""Performance metrics: small pure functions of a :class:`~toolbox.sim.result.SimulationResult`.

Each function returns a plain Python value (float, bool, list or None) so that
:func:`compute_metrics` is JSON-able as is.

``final_position_error``            ``||(x_r - x, y_r - y)||`` at the last sample
``iae_position``                    integral of that error over the run (trapezoid rule on ``t``)
``max_position_error_after_event``  its maximum over ``t >= event_time`` (None without an event)
``rms_wheel_torque``                ``sqrt(mean_k (tau_r,k^2 + tau_l,k^2) / 2)`` over the steps
``torque_variation_rate``           ``sum (|d tau_r| + |d tau_l|)`` between consecutive steps of the
                                    second half of the run, divided by the time those steps cover
``diverged`` / ``diverged_at``      whether / when the run blew up
``weights_final``                   the network weights at the end (``[]`` without weights)

Divergence has one definition, the simulator's (:mod:`toolbox.sim.result`,
:func:`~toolbox.sim.result.divergence_index`): the first sample at which a recorded
value (``q, nu, W, vc``, an extra such as ``L``, or the torque of the step into it) is
not finite.  ``diverged_at`` is the earlier of that sample's time and
``result.diverged_at``; for a result of the simulator both are the same.

Diverged or failed runs.  A run is *complete* when ``success`` is true and it did
not diverge.  For a run that is not complete, every performance metric (the five
numbers and ``weights_final``) is ``None``: a value computed on the part before
the blow-up would not be comparable with complete runs (an early blow-up would
even score a small integral error).  ``diverged`` and ``diverged_at`` are always
defined.  A metric is never a non-finite number: the RMS torque is recomputed with
scaling when the plain sum overflows, and a value beyond the float range is ``None``.
"""
from __future__ import annotations

import math

import numpy as np

from toolbox.sim.result import SimulationResult, divergence_index

__all__ = [
    "METRIC_NAMES",
    "compute_metrics",
    "diverged",
    "diverged_at",
    "final_position_error",
    "iae_position",
    "is_complete",
    "max_position_error_after_event",
    "rms_wheel_torque",
    "torque_variation_rate",
    "weights_final",
]

METRIC_NAMES = (
    "final_position_error",
    "iae_position",
    "max_position_error_after_event",
    "rms_wheel_torque",
    "torque_variation_rate",
    "diverged",
    "diverged_at",
    "weights_final",
)


def _time_tol(result: SimulationResult) -> float:
    """Tolerance for comparing times with grid points: a billionth of the mean step."""
    span = result.t[-1] - result.t[0]
    return 1e-9 * (span / result.n_steps if result.n_steps else 1.0)


def _all_finite(result: SimulationResult) -> bool:
    """True when no recorded array of ``result`` holds a non-finite entry, by one sum per array
    (a NaN or an infinity anywhere makes the sum non-finite); False means "maybe": a sum can
    also overflow, so :func:`divergence_index` decides then.  Every array the divergence rule
    looks at is among these, so True implies ``divergence_index(result) is None``."""
    arrays = [a for a in (result.q, result.nu, result.W, result.vc, result.tau, *result.extras.values())
              if np.size(a)]
    roots = {id(r): r for r in map(_root, arrays)}
    if len(roots) == 1:  # views of one engine output (the simulator's results): one contiguous sum
        arrays = list(roots.values())
    with np.errstate(over="ignore", invalid="ignore"):
        return all(math.isfinite(float(np.sum(a))) for a in arrays)


def _root(a) -> np.ndarray:
    """The array that ``a`` is a view of (``a`` itself if it owns its data); a superset of
    ``a``'s entries, so a finite sum of it implies a finite ``a``."""
    a = np.asarray(a)
    while isinstance(a.base, np.ndarray):
        a = a.base
    return a


def _first_nonfinite_time(result: SimulationResult) -> float | None:
    if _all_finite(result):
        return None
    k = divergence_index(result)
    return None if k is None else float(result.t[k])


def _finite(value: float) -> float | None:
    return value if math.isfinite(value) else None


def diverged_at(result: SimulationResult) -> float | None:
    """The time the run diverged: the earlier of ``result.diverged_at`` (set by the
    simulator) and the first sample at which a recorded value is not finite (the rule of
    :func:`toolbox.sim.result.divergence_index`: a non-finite torque counts at the end of
    its step), else None."""
    times = [x for x in (result.diverged_at, _first_nonfinite_time(result)) if x is not None]
    return float(min(times)) if times else None


def diverged(result: SimulationResult) -> bool:
    """True when the run diverged (see :func:`diverged_at`)."""
    return diverged_at(result) is not None


def is_complete(result: SimulationResult) -> bool:
    """True when ``success`` is set and the run did not diverge: the metrics are defined."""
    return bool(result.success) and not diverged(result)


def final_position_error(result: SimulationResult) -> float | None:
    """``||(x_r - x, y_r - y)||`` at the final time (None for an incomplete run)."""
    if not is_complete(result):
        return None
    return _final(result.position_error)


def _final(e: np.ndarray) -> float | None:
    return _finite(float(e[-1]))


def iae_position(result: SimulationResult) -> float | None:
    """Integral of the position error over the run, trapezoid rule on the sample times."""
    if not is_complete(result):
        return None
    return _iae(result.position_error, result.t)


def _iae(e: np.ndarray, t: np.ndarray) -> float | None:
    with np.errstate(over="ignore"):
        return _finite(float(np.sum(0.5 * (e[1:] + e[:-1]) * np.diff(t))))


def max_position_error_after_event(result: SimulationResult) -> float | None:
    """Maximum position error over the samples with ``t >= event_time``; None when the
    run has no event (or is incomplete)."""
    if not is_complete(result):
        return None
    return _max_after_event(result, result.position_error)


def _max_after_event(result: SimulationResult, e: np.ndarray) -> float | None:
    t_ev = result.event_time
    if t_ev is None:
        return None
    mask = result.t >= t_ev - _time_tol(result)
    if not mask.any():
        return None
    return _finite(float(e[mask].max()))


def rms_wheel_torque(result: SimulationResult) -> float | None:
    """``sqrt(mean over steps of (tau_r^2 + tau_l^2) / 2)``, the RMS of one wheel torque,
    using the torque acting over each step (None for a run without steps)."""
    if not is_complete(result):
        return None
    return _rms(result)


def _rms(result: SimulationResult) -> float | None:
    if result.n_steps == 0:
        return None
    tau = result.tau
    with np.errstate(over="ignore", invalid="ignore"):
        # sum of all squares in one pass (einsum), / (2 N): the mean over steps of (tau_r^2 + tau_l^2) / 2
        rms = float(math.sqrt(float(np.einsum("ij,ij->", tau, tau)) / (2.0 * tau.shape[0])))
        if not math.isfinite(rms):  # the squares overflow (|tau| > 1e154): the same RMS, scaled
            scale = float(np.abs(tau).max())
            s = tau / scale
            rms = scale * float(math.sqrt(np.mean((s[:, 0] ** 2 + s[:, 1] ** 2) / 2.0)))
    return _finite(rms)


def torque_variation_rate(result: SimulationResult) -> float | None:
    """Total variation of the wheel torques per second over the second half of the run.

    The steps counted are those starting at ``t_k >= t_0 + (t_N - t_0) / 2``; the
    variation is ``sum |tau_r,k+1 - tau_r,k| + |tau_l,k+1 - tau_l,k|`` over
    consecutive counted steps (the jump into the first counted step is not
    included), divided by the time those steps cover, ``t_N - t_first``.
    A measure of chattering: 0 for constant torques.
    """
    if not is_complete(result):
        return None
    return _variation_rate(result)


def _variation_rate(result: SimulationResult) -> float | None:
    if result.n_steps == 0:
        return None
    t = result.t
    half = t[0] + (t[-1] - t[0]) / 2
    steps = np.flatnonzero(t[:-1] >= half - _time_tol(result))
    if steps.size == 0:
        return None
    first, last = int(steps[0]), int(steps[-1])
    # the counted steps are one range on a sorted time grid: a slice (np.diff makes a new
    # contiguous array either way, so the sum runs over the same numbers in the same order)
    tau = result.tau[first:last + 1] if last - first + 1 == steps.size else result.tau[steps]
    with np.errstate(over="ignore", invalid="ignore"):
        variation = float(np.abs(np.diff(tau, axis=0)).sum())
        return _finite(variation / float(t[-1] - t[steps[0]]))


def weights_final(result: SimulationResult) -> list[float] | None:
    """The weights at the last sample (``[]`` for a controller without weights)."""
    if not is_complete(result):
        return None
    return [float(w) for w in result.W[-1]]


def compute_metrics(result: SimulationResult) -> dict:
    """All metrics, keyed by :data:`METRIC_NAMES` (JSON-able: floats or None, bool, list):
    the values of the functions above, with the divergence check and the position error
    computed once for all of them."""
    at = diverged_at(result)
    if not (bool(result.success) and at is None):
        return {"final_position_error": None, "iae_position": None, "max_position_error_after_event": None,
                "rms_wheel_torque": None, "torque_variation_rate": None, "diverged": at is not None,
                "diverged_at": at, "weights_final": None}
    e = result.position_error
    return {
        "final_position_error": _final(e),
        "iae_position": _iae(e, result.t),
        "max_position_error_after_event": _max_after_event(result, e),
        "rms_wheel_torque": _rms(result),
        "torque_variation_rate": _variation_rate(result),
        "diverged": False,
        "diverged_at": None,
        "weights_final": [float(w) for w in result.W[-1]],
    }
