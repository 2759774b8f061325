"""Metrics of a contact-physics run (:mod:`toolbox.sim.mujoco_plant`): how much the wheels slipped.

:func:`contact_metrics` reads the extras the MuJoCo plant records (``slip_speed``, ``slipping``,
``wheel_speed``, ``normal_force``, one column per wheel) and the divergence reason in
``settings["contact"]``; :func:`toolbox.analysis.metrics.compute_metrics` adds them to the metrics
of a result that has them (the other plants' results are unchanged).  Up to the divergence
(NaN rows are left out).

``slip_time``            s during which at least one wheel slipped (``slipping``: slip speed above
                         ``contact.slip_threshold``), sample-and-hold over the step
``slip_fraction``        ``slip_time`` / the run's duration up to the divergence
``peak_slip_speed``      m/s, the largest slip speed of a wheel's contact point
``peak_wheel_speed``     rad/s, the largest |wheel speed|
``min_normal_force``     N, the smallest normal force on a wheel (0: a wheel left the floor)
``divergence_reason``    ``wheel runaway`` | ``left the floor`` | ``non-finite state`` | None
"""
from __future__ import annotations

import numpy as np

__all__ = ["CONTACT_METRIC_NAMES", "has_contact_signals", "contact_metrics"]

CONTACT_METRIC_NAMES = ("slip_time", "slip_fraction", "peak_slip_speed", "peak_wheel_speed", "min_normal_force",
                        "divergence_reason")


def has_contact_signals(result) -> bool:
    return all(k in result.extras for k in ("slip_speed", "slipping", "wheel_speed", "normal_force"))


def _peak(a) -> float | None:
    a = np.asarray(a, dtype=float)
    a = a[np.isfinite(a)]
    return float(np.max(np.abs(a))) if a.size else None


def contact_metrics(result) -> dict:
    """The metrics of the module docstring (JSON-able)."""
    ex = result.extras
    t = np.asarray(result.t, dtype=float)
    slipping = np.asarray(ex["slipping"], dtype=float)
    ok = np.isfinite(slipping).all(axis=1)
    n = int(np.argmin(ok)) if not ok.all() else ok.size  # rows before the first NaN row
    any_slip = (slipping[:n] > 0.5).any(axis=1) if n else np.zeros(0, dtype=bool)
    dts = np.diff(t[:n]) if n > 1 else np.zeros(0)
    slip_time = float(np.sum(dts[any_slip[:-1]])) if dts.size else 0.0
    duration = float(t[n - 1] - t[0]) if n > 1 else 0.0
    nf = np.asarray(ex["normal_force"], dtype=float)[:n]
    contact = result.settings.get("contact") or {}
    return {
        "slip_time": slip_time,
        "slip_fraction": slip_time / duration if duration > 0 else None,
        "peak_slip_speed": _peak(np.asarray(ex["slip_speed"])[:n]),
        "peak_wheel_speed": _peak(np.asarray(ex["wheel_speed"])[:n]),
        "min_normal_force": float(np.min(nf)) if nf.size else None,
        "divergence_reason": contact.get("divergence_reason"),
    }
