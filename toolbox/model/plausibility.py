"""Plausibility rules: legal numbers that are almost certainly wrong (docs/scenario-format.md,
"Plausibility checks").

Each rule is a closed form of the scenario's own numbers (IEEE +, *, /, sqrt and comparisons, so
the same inputs give the same verdict on every CPU), applied by the scenario validator
(:mod:`toolbox.model.scenario`) and by the campaign's fast binding
(:mod:`toolbox.model.scenario_fast`, a few float operations per sample):

*Angles in radian keys* (``initial.theta``, ``reference.heading``, ``reference.start_angle``,
``reference.phase``): ``|angle| > 2 pi`` is an error (:func:`radian_angle_problem`): nobody means
more than a full turn, a degree value in a radian key (``theta = 90``) does.

*The step against the closed loop's fastest time constant*: ``lam`` is the fastest rate [1/s] of
the loop linearised about the reference, from the gains:

* the kinematic loop (21) at ``omega_r = 0`` (:mod:`toolbox.design.gains`): the pole ``-k1`` and
  the roots of ``s^2 + v_r (k3 + d k2) s + k2 v_r^2`` (exact magnitudes), with ``v_r`` the
  reference's largest speed: :func:`step_findings`, checked with the scenario (model-free);
* the velocity loop ``Mbar e_c_dot = -K4 e_c``: ``K4[0] / m`` and ``K4[1] / I`` with ``Mbar``
  estimated as ``diag(m, I)`` (exact for the `paper` model at d = 0) at the plant's parameters, the
  smaller mass and inertia of a payload drop: :func:`velocity_step_findings`, checked when a run
  of a controller with a velocity loop is bound to a *built-in* plant model (a user model's inertia
  is in its own parameters: not estimated).

For the kinematic loop ``dt * lam > STEP_ERROR`` (1: the step is longer than the fastest time
constant; RK4's amplification on that mode is then off by > 2 % per step, unstable beyond 2.79)
is an error and ``dt * lam > STEP_WARNING`` (0.5: 4e-4 per step, :func:`rk4_error`) a warning, recorded in
``Scenario.warnings`` and a run's ``settings["warnings"]``; for the velocity loop both are
warnings (the run's, saying when RK4 is unstable there): an estimate at the plant's parameters,
which a campaign samples after its spec is checked, where a diverging sample is a result.  Not counted:
the robust term's slope (an option), friction and torque limits (they slow the loop down).
"""
from __future__ import annotations

import math
from typing import Any

__all__ = ["TWO_PI", "STEP_ERROR", "STEP_WARNING", "RK4_LIMIT", "rk4_error", "radian_angle_problem", "reference_speed", "kinematic_rate",
           "velocity_rate", "fastest_rate", "step_findings", "velocity_step_findings"]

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


def kinematic_rate(*, k1: float, k2: float, k3: float, d: float, v_r: float,
                   describe: bool = True) -> tuple[float, str]:
    """``(lam, what)``: the fastest rate [1/s] of the kinematic loop (21) linearised at
    ``omega_r = 0`` (the pole ``-k1`` and the exact roots of its (e2, e3) quadratic) and the
    term that gives it (``""`` without ``describe``)."""
    a = v_r * (k3 + d * k2)
    b = k2 * v_r * v_r
    disc = a * a - 4.0 * b
    lat = (abs(a) + math.sqrt(disc)) / 2.0 if disc >= 0.0 else math.sqrt(b)
    if k1 >= lat:
        return k1, (f"the kinematic pole k1 = {k1:g}" if describe else "")
    return lat, (f"the kinematic (e2, e3) poles at v_r = {v_r:g} m/s (k2 = {k2:g}, k3 = {k3:g}, d = {d:g})"
                 if describe else "")


def velocity_rate(*, K4, m: float, I: float, describe: bool = True) -> tuple[float, str]:  # noqa: E741
    """``(lam, what)``: the velocity loop's rate ``max(K4[0] / m, K4[1] / I)`` [1/s] (Mbar
    estimated as ``diag(m, I)``) and the term that gives it."""
    r0, r1 = K4[0] / m, K4[1] / I
    if r0 >= r1:
        return r0, (f"the velocity loop K4[0] / m = {K4[0]:g} / {m:g}" if describe else "")
    return r1, (f"the velocity loop K4[1] / I = {K4[1]:g} / {I:g}" if describe else "")


def fastest_rate(*, k1: float, k2: float, k3: float, K4, m: float, I: float, d: float,  # noqa: E741
                 v_r: float) -> tuple[float, str]:
    """The larger of :func:`kinematic_rate` and :func:`velocity_rate`."""
    kin = kinematic_rate(k1=k1, k2=k2, k3=k3, d=d, v_r=v_r)
    vel = velocity_rate(K4=K4, m=m, I=I)
    return kin if kin[0] >= vel[0] else vel


def _positive(*values: float) -> bool:
    return min(values) > 0 and max(values) < math.inf


#: RK4's stability limit on the negative real axis (|R(z)| = 1 at z = -2.785)
RK4_LIMIT = 2.785


def _verdict(dt: float, lam: float, what, *, errors: bool = True) -> tuple[list[str], list[str]]:
    """``dt * lam`` judged: above :data:`STEP_ERROR` an error (``errors``; else a warning that says
    so), above :data:`STEP_WARNING` a warning."""
    rho = dt * lam
    if not rho > STEP_WARNING:
        return [], []
    text = (f"dt = {dt!r} s against the closed loop's fastest time constant 1/lam = {1.0 / lam:.3g} s "
            f"(lam = {lam:.4g} 1/s, from {what()}): dt * lam = {rho:.3g}")
    if rho > STEP_ERROR:
        long = (f"{text} > {STEP_ERROR:g}: the step is longer than the loop's fastest time constant (RK4 is "
                f"inaccurate there and unstable beyond {RK4_LIMIT:g}")
        if errors:
            return [f"{long}); use dt <= {0.1 / lam:.2g} (dt * lam <= 0.1)"], []
        unstable = ": the run may diverge" if rho > RK4_LIMIT else ""
        return [], [f"{long}{unstable}); dt <= {0.1 / lam:.2g} resolves it"]
    return [], [f"{text} > {STEP_WARNING:g}: the fastest mode is integrated coarsely ({rk4_error(rho):.1g} "
                f"relative error per step); dt <= {0.1 / lam:.2g} resolves it"]


def rk4_error(rho: float) -> float:
    """RK4's relative error per step on the mode ``x' = -lam x`` at ``dt * lam = rho``: its amplification
    ``1 - rho + rho^2/2 - rho^3/6 + rho^4/24`` against ``exp(-rho)`` (shown in the messages only)."""
    amp = 1.0 - rho + rho * rho / 2.0 - rho ** 3 / 6.0 + rho ** 4 / 24.0
    return abs(amp * math.exp(rho) - 1.0)


def step_findings(*, dt: float, gains, params, reference) -> tuple[list[str], list[str]]:
    """``(problems, warnings)`` of the step ``dt`` against the kinematic loop's fastest time
    constant (the scenario's own numbers: checked by the scenario validator); empty when a
    number is missing or breaks its own rule (other checks name it)."""
    v_r = reference_speed(reference) if reference is not None else None
    if gains is None or v_r is None:
        return [], []
    d = params.d if params is not None else 0.0  # no paper parameters (a user model's scenario): d = 0
    if not (_positive(dt, v_r, gains.k1, gains.k2, gains.k3) and math.isfinite(d)):
        return [], []
    from toolbox.core.checks import PHYSICAL_MAX  # noqa: PLC0415

    if v_r > PHYSICAL_MAX:  # not a speed of a wheeled robot: said by its key, not as a time constant of 0 s
        key = {"line": "reference.speed", "circle": "reference.speed",
               "waypoints": "reference.travel_speed"}.get(getattr(reference, "kind", ""), "the reference's speed")
        return [f"{key}: the reference's largest speed v_r = {v_r:g} m/s is beyond {PHYSICAL_MAX:g} m/s: not a "
                "physical speed of a wheeled robot (SI units)"], []
    kw = dict(k1=gains.k1, k2=gains.k2, k3=gains.k3, d=d, v_r=v_r)
    lam, _ = kinematic_rate(**kw, describe=False)
    return _verdict(dt, lam, lambda: kinematic_rate(**kw)[1])


def velocity_step_findings(*, dt: float, K4, m: float, I: float,  # noqa: E741
                           payload=None) -> tuple[list[str], list[str]]:
    """``([], warnings)`` of the step ``dt`` against the velocity loop's fastest time constant, with
    the plant's mass ``m`` and inertia ``I`` (the smaller ones after a payload drop): checked when a
    run is bound to a built-in plant model (:mod:`toolbox.sim.simulate`).  Only warnings, never an
    error: an estimate at the plant's parameters, which a campaign samples after its spec was
    checked (a diverging sample is a result there, not bad input)."""
    if payload is not None:
        m, I = min(m, payload.m), min(I, payload.I)  # noqa: E741
    if not _positive(dt, m, I, K4[0], K4[1]):
        return [], []
    lam, _ = velocity_rate(K4=K4, m=m, I=I, describe=False)
    return _verdict(dt, lam, lambda: velocity_rate(K4=K4, m=m, I=I)[1], errors=False)
