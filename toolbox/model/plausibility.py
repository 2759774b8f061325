"""Plausibility rules: legal numbers that are almost certainly wrong (docs/scenario-format.md,
"Plausibility checks").

Each rule is a closed form of the scenario's own numbers (IEEE +, *, /, sqrt and comparisons, so
the same inputs give the same verdict on every CPU), applied by the scenario validator
(:mod:`toolbox.model.scenario`) and by the campaign's fast binding
(:mod:`toolbox.model.scenario_fast`, a few float operations per sample):

*Angles in radian keys* (``initial.theta``, ``reference.heading``, ``reference.start_angle``,
``reference.phase``): ``|angle| > 2 pi`` is an error (:func:`radian_angle_problem`): nobody means
more than a full turn, a degree value in a radian key (``theta = 90``) does.

*The step against the closed loop's fastest time constant* (:func:`step_findings`): ``lam`` is
the fastest rate [1/s] of the loop linearised about the reference, from the gains:

* the kinematic loop (21) at ``omega_r = 0`` (:mod:`toolbox.design.gains`): the pole ``-k1`` and
  the roots of ``s^2 + v_r (k3 + d k2) s + k2 v_r^2`` (exact magnitudes), with ``v_r`` the
  reference's largest speed;
* the velocity loop ``Mbar e_c_dot = -K4 e_c``: ``K4[0] / m`` and ``K4[1] / I`` with ``Mbar``
  estimated as ``diag(m, I)`` (exact for the `paper` model at d = 0), the smallest mass and
  inertia of the run (a payload drop counts).

``dt * lam > STEP_ERROR`` (1: the step is longer than the fastest time constant; RK4's
amplification on that mode is then off by > 2 % per step, unstable beyond 2.79) is an error;
``dt * lam > STEP_WARNING`` (0.5: ~1e-3 per step) is a warning, recorded in
``Scenario.warnings`` and in a run's ``settings["warnings"]``.  Not counted: the robust term's
slope (an option), friction and torque limits (they slow the loop down), a user model's own
inertia beyond ``m`` and ``I``.
"""
from __future__ import annotations

import math
from typing import Any

__all__ = ["TWO_PI", "STEP_ERROR", "STEP_WARNING", "radian_angle_problem", "reference_speed", "fastest_rate",
           "step_findings"]

TWO_PI = 2.0 * math.pi
#: ``dt * lam`` above this is an error (the step is longer than the loop's fastest time constant)
STEP_ERROR = 1.0
#: ``dt * lam`` above this is a warning
STEP_WARNING = 0.5

_SPEED_SAMPLES = 1025  # samples of a reference whose speed varies (ellipse, figure eight): one lap


def radian_angle_problem(name: str, value: float, *, degree_key: str | None = None) -> str | None:
    """The problem of an angle in radians with ``|value| > 2 pi`` (None if plausible)."""
    if not abs(value) > TWO_PI:
        return None
    hint = f"give {degree_key} = {value!r} for degrees" if degree_key else \
        f"{value!r} degrees would be {math.radians(value):.6g} rad"
    return (f"{name} = {value!r} is an angle in radians larger than 2 pi = 6.2832 in magnitude (more than a "
            f"full turn: degrees in a radian key?); {hint}")


def reference_speed(reference: Any) -> float | None:
    """The reference's largest speed ``v_r`` [m/s] (its ``speed`` when constant, else the maximum
    over one lap sampled at 1025 points, memoised on the reference); None if unknown."""
    cached = getattr(reference, "_plausible_speed", None)
    if cached is not None:
        return cached
    kind = getattr(reference, "kind", None)
    if kind in ("line", "circle"):
        v = float(reference.speed)
    elif kind == "waypoints":
        v = float(reference.travel_speed)
    elif kind in ("ellipse", "figure_eight"):
        import numpy as np

        lap = TWO_PI / float(reference.rate)
        v = float(np.max(reference.sample(np.linspace(0.0, lap, _SPEED_SAMPLES))[:, 3]))
    else:
        return None
    try:
        object.__setattr__(reference, "_plausible_speed", v)
    except (AttributeError, TypeError):  # pragma: no cover - a reference with __slots__
        pass
    return v


def fastest_rate(*, k1: float, k2: float, k3: float, K4, m: float, I: float, d: float,  # noqa: E741
                 v_r: float, describe: bool = True) -> tuple[float, str]:
    """``(lam, what)``: the fastest rate [1/s] of the linearised closed loop (module docstring)
    and the term that gives it (``""`` without ``describe``)."""
    a = v_r * (k3 + d * k2)
    b = k2 * v_r * v_r
    disc = a * a - 4.0 * b
    lat = (abs(a) + math.sqrt(disc)) / 2.0 if disc >= 0.0 else math.sqrt(b)
    rates = (k1, lat, K4[0] / m, K4[1] / I)
    lam = max(rates)
    which = rates.index(lam)  # the text only for the term that gives it (the fast binding's hot path)
    what = (f"the kinematic pole k1 = {k1:g}",
            f"the kinematic (e2, e3) poles at v_r = {v_r:g} m/s (k2 = {k2:g}, k3 = {k3:g}, d = {d:g})",
            f"the velocity loop K4[0] / m = {K4[0]:g} / {m:g}",
            f"the velocity loop K4[1] / I = {K4[1]:g} / {I:g}")[which] if describe else ""
    return lam, what


def step_findings(*, dt: float, gains, params, payload, reference) -> tuple[list[str], list[str]]:
    """``(problems, warnings)`` of the step ``dt`` against the closed loop's fastest time
    constant (module docstring); empty when a number is missing (other checks name it)."""
    v_r = reference_speed(reference) if reference is not None else None
    if gains is None or params is None or v_r is None:
        return [], []
    m, I = params.m, params.I  # noqa: E741
    if payload is not None:
        m, I = min(m, payload.m), min(I, payload.I)  # noqa: E741
    positive = (dt, v_r, m, I, gains.k1, gains.k2, gains.k3, gains.K4[0], gains.K4[1])
    if not (min(positive) > 0 and max(positive) < math.inf and math.isfinite(params.d)):
        return [], []  # a value that breaks its own rule: named by the validator, no estimate from it
    lam, _ = fastest_rate(k1=gains.k1, k2=gains.k2, k3=gains.k3, K4=gains.K4, m=m, I=I, d=params.d, v_r=v_r,
                          describe=False)
    rho = dt * lam
    if not rho > STEP_WARNING:
        return [], []
    _, what = fastest_rate(k1=gains.k1, k2=gains.k2, k3=gains.k3, K4=gains.K4, m=m, I=I, d=params.d, v_r=v_r)
    text = (f"dt = {dt!r} s against the closed loop's fastest time constant 1/lam = {1.0 / lam:.3g} s "
            f"(lam = {lam:.4g} 1/s, from {what}): dt * lam = {rho:.3g}")
    if rho > STEP_ERROR:
        return [f"{text} > {STEP_ERROR:g}: the step is longer than the loop's fastest time constant (RK4 is "
                f"inaccurate there and unstable beyond 2.79); use dt <= {0.1 / lam:.2g} (dt * lam <= 0.1)"], []
    return [], [f"{text} > {STEP_WARNING:g}: the fastest mode is integrated coarsely (~1e-3 relative error "
                f"per step); dt <= {0.1 / lam:.2g} resolves it"]
