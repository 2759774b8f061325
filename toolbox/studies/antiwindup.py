"""Windup of the ``nn`` learning law, with and without the remedies (plain data, no files).

:func:`windup_comparison` runs ``nn`` on a setting where the wheels cannot produce what the law
asks for -- by default the ``line`` scenario with a tight ``torque_limit`` (0.1 N m per wheel:
at most 4 N m of reduced force) and a friction step of +5 N m (to 5.3 on ``v``, 5.5 on ``omega``) at t = 2 s -- plain, with
learning frozen while saturated, with the projection ``|W - W(0)| <= W_max``, and with both
(:mod:`toolbox.sim.antiwindup`).  It returns per variant the weight excursion ``|W - W(0)|``
(at a quarter, half and the end of the run, and its largest value), the fraction of saturated
steps, the position error and whether the run diverged, and two verdicts:

* ``plain_winds_up``: the plain law's excursion keeps growing (end > 2 x half-way) and ends beyond
  ``W_max``;
* ``remedies_bounded``: with every remedy the excursion stays at or below ``W_max`` and does not
  grow over the second half of the run, and no run diverges.

On this plant the remedies bound the weights; they cannot improve the tracking while the torque
cannot beat the friction (no controller can), and the saturated torques are the same: the
comparison says so (``position_error_end``).  The MuJoCo contact plant with a friction
coefficient ``mu`` (wheel slip) is the setting the issue asks about; the function takes any
scenario and overrides, so the same comparison runs there once that plant exists.
"""
from __future__ import annotations

from collections.abc import Mapping
from typing import Any

import numpy as np

__all__ = ["WINDUP_SETTING", "VARIANTS", "windup_comparison"]

#: the default windup setting (see the module docstring)
WINDUP_SETTING: Mapping[str, Any] = {
    "scenario": "line", "torque_limit": 0.1,
    "overrides": {"friction.step.value": 5.0, "friction.step.time": 2.0, "T": 30.0},
}
#: the variants compared: label -> the options that switch the remedies (``W_MAX`` is filled in)
VARIANTS: tuple[tuple[str, dict], ...] = (
    ("nn", {}),
    ("nn + freeze", {"freeze_when_saturated": True}),
    ("nn + projection", {"projection_bound": "W_MAX"}),
    ("nn + freeze + projection", {"freeze_when_saturated": True, "projection_bound": "W_MAX"}),
)


def _row(label: str, result, limit: float) -> dict:
    W = np.asarray(result.W, dtype=float)
    n = W.shape[0]
    exc = np.linalg.norm(W - W[0], axis=1)
    finite = np.isfinite(exc)
    err = np.linalg.norm(np.asarray(result.q)[:, :2] - np.asarray(result.reference)[:, :2], axis=1)
    tau = np.asarray(result.tau, dtype=float)
    sat = np.any(np.abs(tau) >= limit * (1 - 1e-9), axis=1)
    at = lambda k: float(exc[k]) if finite[k] else None  # noqa: E731
    return {"variant": label, "success": bool(result.success), "message": result.message,
            "W_excursion_quarter": at(n // 4), "W_excursion_half": at(n // 2), "W_excursion_end": at(n - 1),
            "W_excursion_max": float(np.max(exc[finite])) if finite.any() else None,
            "saturated_fraction": float(np.mean(sat)) if sat.size else 0.0,
            "position_error_end": float(err[-1]) if np.isfinite(err[-1]) else None,
            "position_error_rms": float(np.sqrt(np.nanmean(err ** 2))),
            "step_function": result.settings.get("step_function", "")}


def windup_comparison(*, scenario: Any = WINDUP_SETTING["scenario"],
                      torque_limit: float = WINDUP_SETTING["torque_limit"],
                      overrides: Mapping[str, Any] | None = None, projection_bound: float = 5.0,
                      controller: str = "nn", cache=None, **options: Any) -> dict:
    """The comparison of the module docstring (plain data).  ``overrides`` default to
    :data:`WINDUP_SETTING`'s; ``options`` go to every ``simulate`` call (e.g. ``engine``)."""
    from toolbox.sim.simulate import simulate  # noqa: PLC0415 - the study's one simulator call

    over = dict(WINDUP_SETTING["overrides"] if overrides is None else overrides)
    rows = []
    for label, remedy in VARIANTS:
        kw = {k: (projection_bound if v == "W_MAX" else v) for k, v in remedy.items()}
        res = simulate(scenario=scenario, controller=controller, torque_limit=torque_limit, overrides=over,
                       cache=cache, **options, **kw)
        rows.append(_row(label.replace("nn", controller, 1), res, torque_limit))
    plain, remedies = rows[0], rows[1:]
    half, end = plain["W_excursion_half"], plain["W_excursion_end"]
    winds_up = (not plain["success"]) or (half is not None and end is not None and end > 2 * half
                                          and end > projection_bound)
    bounded = all(r["success"] and r["W_excursion_max"] is not None
                  and r["W_excursion_max"] <= projection_bound * (1 + 1e-9)
                  and r["W_excursion_end"] <= r["W_excursion_half"] * (1 + 1e-9) + 1e-12 * projection_bound
                  for r in remedies)
    return {"setting": {"scenario": scenario if isinstance(scenario, str) else getattr(scenario, "name", "?"),
                        "controller": controller, "torque_limit": torque_limit, "overrides": over,
                        "projection_bound": projection_bound},
            "rows": rows, "plain_winds_up": bool(winds_up), "remedies_bounded": bool(bounded),
            "note": "the remedies bound the weights; while the saturated torque cannot beat the disturbance "
                    "the tracking is the same with and without them (compare position_error_end)"}
