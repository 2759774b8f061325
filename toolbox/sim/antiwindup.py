"""Remedies for a learning law that winds up: freeze while saturated, projection of W.

The ``nn`` laws learn by ``Wdot_u = Gamma Y_c^T e_c`` (derived; the sign switch ``sigma_W``
multiplies it).  When the wheels cannot produce the torque the law asks for (a tight
``torque_limit``, a friction or disturbance step larger than the saturated torque can beat,
wheels that slip), ``e_c`` does not decay and ``W`` integrates it without bound: the weights
wind up and the torque the law asks for grows with them.  Two standard remedies, each an
option of :class:`~toolbox.sim.options.SimOptions` (both may be on):

``freeze_when_saturated``
    ``Wdot = 0`` while any wheel torque the law computes is beyond the limit (``|tau_i| >
    torque_limit``), else ``Wdot_u`` ("stop learning while saturated").  Chosen over
    *conditional integration* (freeze only the updates that push further into saturation):
    the torque's dependence on ``W`` is ``Bbar^-1 Y_c`` through a time-varying regressor, so
    "further into saturation" is a statement about one RK4 stage that the next stage can
    reverse; the plain freeze has a one-line Lyapunov statement (below) and cannot let ``W``
    grow while the loop is open.  Only where a torque limit exists: without one it is refused
    (it would never act).
``projection_bound = W_max``
    ``Wdot = Proj(W, Wdot_u)``, the projection operator of Ioannou & Sun (Robust Adaptive
    Control, sec. 4.6, with the metric ``Gamma``) on the ball ``g(W) = |W - W_c|^2 - W_max^2
    <= 0`` centred on the run's initial weights ``W_c = W(0)``::

        Proj = Wdot_u - Gamma grad_g grad_g^T Wdot_u / (grad_g^T Gamma grad_g)
               if g(W) >= 0 and grad_g^T Wdot_u > 0,   else Wdot_u
        (grad_g = 2 (W - W_c); the factor 2 cancels)

    On the boundary ``grad_g^T Proj = 0``: the ball is invariant in continuous time.  RK4's
    stages drift off it by O(h^2); the step then puts the new weights back radially onto the
    ball (:func:`onto_ball`, the Euclidean projection), so ``|W - W_c| <= W_max`` holds on every
    sample (up to one rounding).

Lyapunov arguments (checked in :mod:`toolbox.analysis.antiwindup`, ``verify`` section
"learning-law remedies").  With ``phi_tilde = phi - W`` and ``L ⊃ 1/2 phi_tilde^T Gamma^-1
phi_tilde`` the derivation's ``L_dot`` along a law ``Wdot = Wdot_u + delta`` is
``L_dot_derived - phi_tilde^T Gamma^-1 delta``:

* projection: ``delta = -Gamma W_b W_b^T Wdot_u / (W_b^T Gamma W_b)`` when active (``W_b = W - W_c``),
  so ``-phi_tilde^T Gamma^-1 delta = (phi_tilde^T W_b)(W_b^T Wdot_u) / (W_b^T Gamma W_b) <= 0``:
  active means ``W_b^T Wdot_u > 0`` and ``|W_b| >= W_max``, and ``phi_tilde^T W_b =
  (phi - W_c)^T W_b - |W_b|^2 <= |W_b| (|phi - W_c| - |W_b|) <= 0`` when the true ``phi`` lies in
  the ball (``|phi - W_c| <= W_max``, the projection's one assumption).  ``L_dot`` with
  projection is never above ``L_dot`` without.
* freeze: ``delta = -Wdot_u``; the left-over is the uncancelled cross term
  ``phi_tilde^T Y_c^T e_c`` (with ``sigma_W = 1``).  ``W`` is constant while frozen, so
  ``|phi_tilde^T Y_c^T e_c| <= |phi_tilde(t_f)| |Y_c| |e_c|``: a term linear in ``|e_c|`` against
  ``-e_c^T K4 e_c`` (plus the saturation's own mismatch ``-e_c^T (tau_bar_sat - tau_bar)``, the
  same with and without the remedy): ultimate boundedness of ``e_c`` for bounded ``Y_c``, and
  no growth of the weight part of ``L`` while the torque cannot follow.

The step's run-time constants ``c["antiwindup"] = [freeze (0|1), project (0|1), W_max, W_c (p)]``
(:func:`constants`) switch the remedies; the step is compiled with them only when one is
asked for (:attr:`~toolbox.sim.integrator.StepPlan.antiwindup`), so a run without them has the
step of before (same generated code, same cache key: bit-identical results).
"""
from __future__ import annotations

from collections.abc import Sequence

import casadi as ca
import numpy as np

__all__ = ["FAMILIES", "n_constants", "constants", "modified_rate", "onto_ball", "projection"]

#: controller families whose learning law the remedies apply to (Gamma: the gains' last p entries)
FAMILIES = ("nn", "nn_literal")


def n_constants(p: int) -> int:
    """Length of the step's ``c["antiwindup"]`` part for ``p`` weights."""
    return 3 + p


def constants(freeze: bool, bound: float | None, center: Sequence[float]) -> list[float]:
    """``[freeze, project, W_max, W_c...]`` (``bound`` None: no projection)."""
    return [1.0 if freeze else 0.0, 0.0 if bound is None else 1.0, 0.0 if bound is None else float(bound),
            *(float(w) for w in center)]


def modified_rate(Wdot: ca.SX, W: ca.SX, tau: ca.SX, lim: ca.SX, aw: ca.SX, Gamma: ca.SX) -> ca.SX:
    """The weight rate with the remedies switched by ``aw`` (see the module docstring): ``tau``
    the law's wheel torques before the clip, ``lim`` the limit, ``Gamma`` the learning gains."""
    freeze, project, wmax, Wc = aw[0], aw[1], aw[2], aw[3:]
    saturated = ca.mmax(ca.fabs(tau) - lim) > 0  # some wheel beyond the limit
    Wdot = ca.if_else(ca.logic_and(freeze > 0, saturated), ca.SX.zeros(Wdot.shape[0]), Wdot)
    Wb = W - Wc
    push = ca.dot(Wb, Wdot)  # grad_g^T Wdot_u / 2
    active = ca.logic_and(project > 0, ca.logic_and(ca.dot(Wb, Wb) >= wmax * wmax, push > 0))
    GWb = Gamma * Wb
    denom = ca.dot(Wb, GWb) + ca.if_else(active, 0, 1)  # never 0/0 off the boundary
    return ca.if_else(active, Wdot - GWb * (push / denom), Wdot)


def onto_ball(W: ca.SX, aw: ca.SX) -> ca.SX:
    """``W`` radially back onto the ball ``|W - W_c| <= W_max`` when the projection is on (the
    Euclidean projection onto the ball), else ``W``."""
    project, wmax, Wc = aw[1], aw[2], aw[3:]
    Wb = W - Wc
    r = ca.norm_2(Wb)
    shrink = ca.logic_and(project > 0, r > wmax)
    return ca.if_else(shrink, Wc + Wb * (wmax / (r + ca.if_else(shrink, 0, 1))), W)


def projection(W: np.ndarray, Wdot_u: np.ndarray, Gamma: np.ndarray, Wc: np.ndarray, wmax: float) -> np.ndarray:
    """The projection operator in numpy (the same formula as :func:`modified_rate`, for checks)."""
    W, Wdot_u, Gamma, Wc = (np.asarray(a, dtype=float) for a in (W, Wdot_u, Gamma, Wc))
    Wb = W - Wc
    push = float(Wb @ Wdot_u)
    if Wb @ Wb >= wmax * wmax and push > 0:
        return Wdot_u - Gamma * Wb * push / float(Wb @ (Gamma * Wb))
    return Wdot_u
