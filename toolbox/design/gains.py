"""Gain design for the kinematic law (21) (k1, k2, k3) and the velocity loop (K4).

Kinematic gains
---------------
Linearised about the reference (``e = 0``, ``nu = nu_r + dnu``), the posture-error dynamics (20)
of the project's models (pose point a distance ``d`` ahead of the axle) are

    edot = A0 e + B0 dnu,   A0 = [[0, w_r, 0], [-w_r, 0, v_r], [0, 0, 0]],
                            B0 = [[-1, 0], [0, -d], [0, -1]]

and the Kanayama law (21) linearises to ``dnu = K(k) e`` with the *structured* gain

    K(k) = [[k1, 0, 0], [0, k2 v_r, k3 v_r]]

(``toolbox.design.linearize`` computes both exactly from the derivation; the tests check that these
closed forms agree).  The closed loop ``A0 + B0 K(k)`` has the characteristic polynomial

    (s + k1) (s^2 + v_r (k3 + d k2) s + k2 v_r^2) + w_r^2 (s + k3 v_r).

At ``w_r = 0`` it factors: ``e1`` is decoupled with the pole ``-k1`` and ``(e2, e3)`` is a
second-order loop (``w_n = v_r sqrt(k2)``, ``2 zeta w_n = v_r (k3 + d k2)``).  For ``w_r != 0``
the turn rate couples ``e1`` and ``e2``.

:func:`design_kinematic_gains` with ``method="place"`` matches this polynomial to the one of the
requested poles: eliminating ``k2, k3`` leaves a cubic in ``k1`` whose real roots give every
gain set of the Kanayama structure that realises the poles *exactly*; the admissible ones
(``k1, k2, k3 > 0``) are returned as ``candidates`` and the one with the smallest Euclidean
norm is chosen.  ``control.place`` computes the unstructured full-state gain ``K_full`` for the
same poles (for comparison; at ``w_r = 0`` block-wise ``place`` on the ``e1`` and ``(e2, e3)``
subsystems gives exactly the structured gains, which the tests check).

``method="lqr"`` solves ``control.lqr(A0, B0, Q, R, method="scipy")`` and *projects* the
optimal gain onto the structure (``k1 = K11``, ``k2 = K22 / v_r``, ``k3 = K23 / v_r`` in the
``dnu = K e`` sign convention).  The projection is exact at ``w_r = 0, d = 0`` with diagonal
``Q`` and ``R`` (the problem decouples, the off-structure entries are zero); elsewhere the
dropped entries are reported (``projection_error``) and the poles of the *projected* loop are
the ones returned.  So ``lqr-kinematic`` is the Kanayama law (21) with LQR-designed gains, not
a full-state linear feedback: it keeps (21)'s nonlinear form and the Lyapunov proof.

Validity: gains are for ``v_r > 0`` (the law and the proof need a moving reference); the poles
are exact at the design point only: the ``(e2, e3)`` poles scale with ``v_r`` and the coupling
with ``w_r``.  Every design states this in ``validity``.

Velocity gain
-------------
With the network at its ideal weights the velocity error obeys ``Mbar e_c_dot = -(K4 + Cbar) e_c
- k_d rho(e_c) + ...`` (27).  :func:`design_velocity_gain` sets ``K4 = diag(b) Mbar`` (diagonal
``Mbar``) so that ``e_c_dot ~ -diag(b) e_c`` has the requested bandwidth ``b`` [rad/s]; with the
tanh robust term of slope ``k_d / epsilon`` at the origin, that slope can be counted in
(``kd=..., epsilon=...``: ``K4 = diag(b) Mbar - k_d / epsilon``).

Closed forms only: nothing here runs a simulation (the simulated comparison of gain sets is
:mod:`toolbox.studies.gain_study`), and nothing imports python-control, SymPy or the derivation at
module import time.
"""
from __future__ import annotations

import math
from dataclasses import dataclass, field
from typing import Any, Mapping, Sequence

import numpy as np

from toolbox.core import jsonio
from toolbox.errors import UsageError

__all__ = [
    "KinematicDesign",
    "VelocityDesign",
    "error_dynamics_matrices",
    "kanayama_gain_matrix",
    "kinematic_closed_loop",
    "characteristic_coefficients",
    "poles_from_damping",
    "design_kinematic_gains",
    "design_velocity_gain",
    "operating_point",
    "lqr_kinematic_overrides",
    "designed_overrides",
    "kinematic_offset",
    "design_offset",
    "model_parameter_values",
    "DesignError",
]

_IMAG_TOL = 1e-7
_GAIN_FLOOR = 1e-9


class DesignError(UsageError):
    """The inputs admit no design: no finite Riccati solution at the design point, poles the
    Kanayama structure cannot realise with positive gains, or a projected LQR gain that is not
    admissible.  A :class:`~toolbox.errors.UsageError` (so also a ``ValueError``): the inputs
    (design point, poles, weights) are the user's."""


# --------------------------------------------------------------------------- closed forms


def error_dynamics_matrices(v_r: float, omega_r: float = 0.0, d: float = 0.0) -> tuple[np.ndarray, np.ndarray]:
    """``(A0, B0)`` of the linearised posture-error dynamics (see the module docstring)."""
    A0 = np.array([[0.0, omega_r, 0.0], [-omega_r, 0.0, v_r], [0.0, 0.0, 0.0]])
    B0 = np.array([[-1.0, 0.0], [0.0, -d], [0.0, -1.0]])
    return A0, B0


def kanayama_gain_matrix(k1: float, k2: float, k3: float, v_r: float) -> np.ndarray:
    """``K(k)``: the Jacobian of (21) at ``e = 0`` (``dnu = K e``)."""
    return np.array([[k1, 0.0, 0.0], [0.0, k2 * v_r, k3 * v_r]])


def kinematic_closed_loop(k1: float, k2: float, k3: float, v_r: float, omega_r: float = 0.0,
                          d: float = 0.0) -> np.ndarray:
    """``A0 + B0 K(k)``: the linearised kinematic closed loop (20)+(21)."""
    A0, B0 = error_dynamics_matrices(v_r, omega_r, d)
    return A0 + B0 @ kanayama_gain_matrix(k1, k2, k3, v_r)


def characteristic_coefficients(poles: Sequence[complex]) -> np.ndarray:
    """``[a2, a1, a0]`` of ``prod (s - p_i) = s^3 + a2 s^2 + a1 s + a0`` (real)."""
    return np.real(np.poly(np.asarray(poles, dtype=complex)))[1:]


def poles_from_damping(zeta: float, omega_n: float, real_pole: float | None = None) -> tuple[complex, ...]:
    """Three poles: the pair of ``s^2 + 2 zeta w_n s + w_n^2`` and ``real_pole`` (default
    ``-w_n``)."""
    problems = []
    if not _finite(zeta) or zeta <= 0:
        problems.append(f"zeta must be a finite number > 0, got {zeta!r}")
    if not _finite(omega_n) or omega_n <= 0:
        problems.append(f"omega_n must be a finite number > 0, got {omega_n!r}")
    if real_pole is not None and (not _finite(real_pole) or real_pole >= 0):
        problems.append(f"real_pole must be a finite number < 0, got {real_pole!r}")
    if problems:
        raise UsageError(problems)
    pair = np.roots([1.0, 2 * zeta * omega_n, omega_n**2])
    third = -omega_n if real_pole is None else real_pole
    return tuple(complex(p) for p in (*pair, third))


# --------------------------------------------------------------------------- results


@dataclass(frozen=True, eq=False)
class KinematicDesign:
    """Designed ``k1, k2, k3`` of (21) and how they were obtained."""

    k1: float
    k2: float
    k3: float
    method: str
    v_r: float
    omega_r: float
    d: float
    poles: tuple[complex, ...]  # of the structured linearised loop A0 + B0 K(k)
    requested_poles: tuple[complex, ...] | None = None  # place only
    candidates: tuple[tuple[float, float, float], ...] = ()
    K_full: np.ndarray | None = None  # control.place / control.lqr gain, dnu = K_full e
    full_poles: tuple[complex, ...] | None = None
    projection_error: float | None = None  # lqr only: ||K_full - K(k)||_F / ||K_full||_F
    settings: Mapping[str, Any] = field(default_factory=dict)
    notes: tuple[str, ...] = ()

    @property
    def gains(self) -> dict[str, float]:
        return {"k1": self.k1, "k2": self.k2, "k3": self.k3}

    @property
    def validity(self) -> str:
        return (f"valid for v_r > 0; poles exact at the design point (v_r, omega_r) = "
                f"({self.v_r:g}, {self.omega_r:g}) with d = {self.d:g}; elsewhere the (e2, e3) poles "
                f"scale with v_r and w_r couples e1 and e2")

    def overrides(self) -> dict[str, float]:
        """Scenario overrides: ``{"gains.k1": .., "gains.k2": .., "gains.k3": ..}``."""
        return {f"gains.{k}": v for k, v in self.gains.items()}

    def to_dict(self) -> dict:
        def cplx(ps):
            return None if ps is None else [[p.real, p.imag] for p in ps]

        return {
            "method": self.method, "gains": self.gains,
            "design_point": {"v_r": self.v_r, "omega_r": self.omega_r, "d": self.d},
            "poles": cplx(self.poles), "requested_poles": cplx(self.requested_poles),
            "candidates": [list(c) for c in self.candidates],
            "K_full": None if self.K_full is None else np.asarray(self.K_full).tolist(),
            "full_poles": cplx(self.full_poles), "projection_error": self.projection_error,
            "validity": self.validity, "settings": jsonio.to_jsonable(self.settings), "notes": list(self.notes),
        }


@dataclass(frozen=True)
class VelocityDesign:
    """``K4 = diag(K4)`` for the velocity-error loop."""

    K4: tuple[float, float]
    bandwidth: tuple[float, float]
    Mbar: tuple[tuple[float, float], tuple[float, float]]
    robust_slope: tuple[float, float] = (0.0, 0.0)
    notes: tuple[str, ...] = ()

    def overrides(self) -> dict[str, list[float]]:
        return {"gains.K4": list(self.K4)}

    def to_dict(self) -> dict:
        return {"K4": list(self.K4), "bandwidth": list(self.bandwidth), "Mbar": [list(r) for r in self.Mbar],
                "robust_slope": list(self.robust_slope), "notes": list(self.notes)}


# --------------------------------------------------------------------------- helpers


def _finite(x: Any) -> bool:
    return isinstance(x, (int, float, np.integer, np.floating)) and not isinstance(x, bool) and math.isfinite(x)


def _sorted_poles(p) -> tuple[complex, ...]:
    p = np.asarray(p, dtype=complex)
    p = p[np.lexsort((p.imag, p.real))]
    return tuple(complex(x) for x in p)


def _check_point(problems: list[str], v_r, omega_r, d) -> None:
    if not _finite(v_r):
        problems.append(f"v_r must be a finite number, got {v_r!r}")
    elif v_r <= 0:
        problems.append(f"v_r must be > 0 (the Kanayama law (21) needs a moving reference), got {v_r!r}")
    if not _finite(omega_r):
        problems.append(f"omega_r must be a finite number, got {omega_r!r}")
    if not _finite(d):
        problems.append(f"d must be a finite number, got {d!r}")


def _check_poles(problems: list[str], poles) -> np.ndarray | None:
    try:
        p = np.asarray(poles, dtype=complex).reshape(-1)
    except (TypeError, ValueError):
        problems.append(f"poles must be 3 numbers (complex allowed), got {poles!r}")
        return None
    if p.size != 3:
        problems.append(f"the kinematic loop has 3 states: give exactly 3 poles, got {p.size}")
        return None
    if not np.all(np.isfinite(p)):
        problems.append(f"poles must be finite, got {list(p)}")
        return None
    unstable = [complex(x) for x in p if x.real >= 0]
    if unstable:
        problems.append(f"poles must have negative real parts, got {unstable}")
    scale = 1.0 + np.abs(p).max()
    cx = [x for x in p if abs(x.imag) > _IMAG_TOL * scale]
    unmatched = []
    left = list(cx)
    while left:
        x = left.pop(0)
        j = next((i for i, y in enumerate(left) if abs(y - np.conj(x)) <= 1e-9 * scale), None)
        if j is None:
            unmatched.append(complex(x))
        else:
            left.pop(j)
    if unmatched:
        problems.append(f"complex poles must come in conjugate pairs; unmatched: {unmatched}")
    return p


def _structured_solutions(coeffs: np.ndarray, v_r: float, omega_r: float, d: float):
    """Every real ``(k1, k2, k3)`` whose loop has characteristic coefficients ``coeffs``,
    and the rejected real ones with the reason."""
    a2, a1, a0 = coeffs
    P = np.polynomial.Polynomial
    k1 = P([0.0, 1.0])
    c = a2 - k1  # v_r (k3 + d k2)
    w = a1 - omega_r**2 - k1 * c  # k2 v_r^2
    u = c - (d / v_r) * w  # k3 v_r
    g = k1 * w + omega_r**2 * u - a0
    roots = g.roots()
    scale = 1.0 + np.abs(roots).max()
    real_roots = sorted({float(np.real(r)) for r in roots if abs(np.imag(r)) <= 1e-6 * scale})
    ok, rejected = [], []
    for r in real_roots:
        # one Newton polish on the real root (repeated roots come back with small imaginary parts)
        dg = g.deriv()(r)
        if dg != 0 and abs(g(r) / dg) < 1e-3 * (1 + abs(r)):
            r = r - g(r) / dg
        kk = (r, w(r) / v_r**2, u(r) / v_r)
        floor = _GAIN_FLOOR * max(1.0, *map(abs, kk))  # a gain at round-off level is a zero gain
        bad = [f"{n} = {val:.6g}" for n, val in zip(("k1", "k2", "k3"), kk) if not val > floor]
        (rejected if bad else ok).append((kk, bad))
    return [k for k, _ in ok], [(k, bad) for k, bad in rejected]


# --------------------------------------------------------------------------- kinematic design


def design_kinematic_gains(*, v_r: float, omega_r: float = 0.0, d: float = 0.0,
                           poles: Sequence[complex] | None = None, zeta: float | None = None,
                           omega_n: float | None = None, real_pole: float | None = None,
                           method: str = "place", Q: Any = None, R: Any = None) -> KinematicDesign:
    """``k1, k2, k3`` of (21) at the design point ``(v_r, omega_r)`` (robot offset ``d``).

    ``method="place"``: give ``poles`` (3, complex in conjugate pairs) or ``zeta, omega_n``
    (and optionally ``real_pole``, default ``-omega_n``).  ``method="lqr"``: weights ``Q`` (3x3,
    default identity) and ``R`` (2x2, default identity) on ``e`` and ``dnu``.  See the module
    docstring for the structure and the projection.  Every problem of the input is reported in
    one :class:`~toolbox.errors.UsageError` (a ``ValueError``); inputs that admit no design (a pole
    set that the structure cannot realise with positive gains, naming the solutions found; no
    finite Riccati solution at the design point; an inadmissible projected LQR gain) raise
    :class:`DesignError` (a ``UsageError``) naming the design point.
    """
    problems: list[str] = []
    _check_point(problems, v_r, omega_r, d)
    if method not in ("place", "lqr"):
        problems.append(f"unknown method {method!r}; valid: lqr, place")
    p = None
    if method == "place":
        spec_damping = zeta is not None or omega_n is not None
        if poles is not None and spec_damping:
            problems.append("give either poles or (zeta, omega_n), not both")
        elif poles is None and not spec_damping:
            problems.append("method 'place' needs poles or (zeta, omega_n)")
        elif poles is not None:
            if real_pole is not None:
                problems.append("real_pole goes with (zeta, omega_n), not with poles")
            p = _check_poles(problems, poles)
        else:
            if zeta is None or omega_n is None:
                problems.append("give both zeta and omega_n")
            else:
                try:
                    p = np.asarray(poles_from_damping(zeta, omega_n, real_pole), dtype=complex)
                except UsageError as exc:
                    problems += exc.problems
        if Q is not None or R is not None:
            problems.append("Q and R go with method 'lqr'")
    elif method == "lqr":
        if poles is not None or zeta is not None or omega_n is not None or real_pole is not None:
            problems.append("poles / zeta / omega_n / real_pole go with method 'place'")
        Q, R = _check_weights(problems, Q, R)
    if problems:
        raise UsageError(problems)
    if method == "place":
        return _design_place(p, float(v_r), float(omega_r), float(d))
    return _design_lqr(Q, R, float(v_r), float(omega_r), float(d))


def _check_weights(problems, Q, R):
    out = []
    for name, M, n, strict in (("Q", Q, 3, False), ("R", R, 2, True)):
        if M is None:
            out.append(np.eye(n))
            continue
        try:
            M = np.asarray(M, dtype=float)
        except (TypeError, ValueError):
            problems.append(f"{name} must be a {n}x{n} matrix, got {M!r}")
            out.append(None)
            continue
        if M.ndim == 1 and M.size == n:
            M = np.diag(M)
        if M.shape != (n, n) or not np.all(np.isfinite(M)):
            problems.append(f"{name} must be a finite {n}x{n} matrix (or its diagonal), got shape {M.shape}")
            out.append(None)
            continue
        if not np.allclose(M, M.T):
            problems.append(f"{name} must be symmetric")
        ev = np.linalg.eigvalsh((M + M.T) / 2)
        if strict and ev.min() <= 0:
            problems.append(f"{name} must be positive definite (eigenvalues {ev.tolist()})")
        if not strict and ev.min() < -1e-12:
            problems.append(f"{name} must be positive semidefinite (eigenvalues {ev.tolist()})")
        out.append(M)
    return out


def _design_place(p: np.ndarray, v_r: float, omega_r: float, d: float) -> KinematicDesign:
    import control

    coeffs = characteristic_coefficients(p)
    ok, rejected = _structured_solutions(coeffs, v_r, omega_r, d)
    requested = _sorted_poles(p)
    if not ok:
        found = "; ".join(f"(k1, k2, k3) = ({k[0]:.6g}, {k[1]:.6g}, {k[2]:.6g}) has {', '.join(bad)}"
                          for k, bad in rejected) or "no real solution"
        raise DesignError(
            f"the Kanayama structure cannot realise the poles {list(requested)} at v_r = {v_r:g}, "
            f"omega_r = {omega_r:g}, d = {d:g} with k1, k2, k3 > 0: {found}")
    ok.sort(key=lambda k: float(np.linalg.norm(k)))
    k1, k2, k3 = ok[0]
    poles = _sorted_poles(np.linalg.eigvals(kinematic_closed_loop(k1, k2, k3, v_r, omega_r, d)))
    A0, B0 = error_dynamics_matrices(v_r, omega_r, d)
    notes = []
    K_full = full_poles = None
    try:
        F = np.asarray(control.place(A0, B0, list(p)))  # A0 - B0 F
        K_full = -F
        full_poles = _sorted_poles(np.linalg.eigvals(A0 + B0 @ K_full))
    except Exception as exc:  # e.g. a pole of multiplicity > rank(B0) = 2
        notes.append(f"control.place (full-state, for comparison) failed: {exc}")
    if len(ok) > 1:
        notes.append(f"{len(ok)} admissible gain sets realise these poles; the one with the smallest norm is used")
    return KinematicDesign(
        k1=float(k1), k2=float(k2), k3=float(k3), method="place", v_r=v_r, omega_r=omega_r, d=d,
        poles=poles, requested_poles=requested, candidates=tuple(tuple(map(float, k)) for k in ok),
        K_full=K_full, full_poles=full_poles, settings={"poles": [[x.real, x.imag] for x in requested]},
        notes=tuple(notes),
    )


#: a projection error below this (relative, Frobenius) is rounding and is reported as 0.0
PROJECTION_ROUNDING = 1e-12

#: the design points the LQR design accepts, in SI units: lo <= |v_r| <= hi, |omega_r| <= hi, |d| <= hi
LQR_SCALE_RANGE = (1e-6, 1e6)


def _design_lqr(Q: np.ndarray, R: np.ndarray, v_r: float, omega_r: float, d: float) -> KinematicDesign:
    import control

    A0, B0 = error_dynamics_matrices(v_r, omega_r, d)
    point = f"v_r = {v_r:g}, omega_r = {omega_r:g}, d = {d:g}"
    # Decided before the solver runs, by the design point alone: far outside these ranges the Riccati
    # solution spans > 1e12 in magnitude, and whether scipy's QZ returns "no solution", a huge gain or
    # a plausible one depends on the CPU's BLAS kernel (seen: v_r = 1e-38 refused on Intel/AVX-512,
    # accepted with a diverging loop on AMD/AVX2).  A verdict must not depend on the machine.
    lo, hi = LQR_SCALE_RANGE
    bad_scale = [f"|{n}| = {abs(x):g}" for n, x in (("v_r", v_r),) if not lo <= abs(x) <= hi]
    bad_scale += [f"|{n}| = {abs(x):g}" for n, x in (("omega_r", omega_r), ("d", d)) if abs(x) > hi]
    if bad_scale:
        raise DesignError(f"the LQR design has no finite Riccati solution at {point} that double precision can "
                          f"resolve ({', '.join(bad_scale)}; the design needs {lo:g} <= |v_r| <= {hi:g} m/s and "
                          f"|omega_r| <= {hi:g} rad/s, |d| <= {hi:g} m): the linearised error dynamics are too "
                          "badly scaled at this design point")
    try:
        with np.errstate(all="ignore"):  # scipy's QZ warns on overflow before it gives up
            K, _, E = control.lqr(A0, B0, Q, R, method="scipy")  # dnu = -K e
    except np.linalg.LinAlgError as exc:
        raise DesignError(f"the LQR design has no finite Riccati solution at {point} with Q = {Q.tolist()}, "
                          f"R = {R.tolist()} ({exc}): the linearised error dynamics are too badly scaled at "
                          "this design point") from None
    K_full = -np.asarray(K)
    with np.errstate(all="ignore"):
        k1, k2, k3 = K_full[0, 0], K_full[1, 1] / v_r, K_full[1, 2] / v_r
    if not (np.all(np.isfinite(K_full)) and np.all(np.isfinite([k1, k2, k3]))):
        raise DesignError(f"the LQR design gives non-finite gains (k1, k2, k3) = ({k1:g}, {k2:g}, {k3:g}) at "
                          f"{point}: the linearised error dynamics are too badly scaled at this design point")
    bad = [f"{n} = {val:.6g}" for n, val in zip(("k1", "k2", "k3"), (k1, k2, k3)) if not val > 0]
    if bad:
        raise DesignError(f"the LQR gain projected on the Kanayama structure has non-positive entries "
                         f"({', '.join(bad)}) at v_r = {v_r:g}, omega_r = {omega_r:g}: choose other Q, R")
    K_struct = kanayama_gain_matrix(k1, k2, k3, v_r)
    proj = float(np.linalg.norm(K_full - K_struct) / np.linalg.norm(K_full))
    if proj < PROJECTION_ROUNDING:  # exact up to rounding: its digits are the BLAS kernel's, not the design's
        proj = 0.0
    poles = _sorted_poles(np.linalg.eigvals(A0 + B0 @ K_struct))
    notes = []
    if proj > 1e-9:
        notes.append(f"projection drops {100 * proj:.2g} % of the LQR gain (Frobenius norm): the structured "
                     "loop's poles differ from the LQR poles")
    if max(p.real for p in poles) >= 0:
        raise DesignError(f"the LQR gain projected on the Kanayama structure is not stabilising at "
                         f"v_r = {v_r:g}, omega_r = {omega_r:g} (poles {list(poles)}): choose other Q, R")
    return KinematicDesign(
        k1=float(k1), k2=float(k2), k3=float(k3), method="lqr", v_r=v_r, omega_r=omega_r, d=d,
        poles=poles, K_full=K_full, full_poles=_sorted_poles(E), projection_error=proj,
        settings={"Q": Q.tolist(), "R": R.tolist()}, notes=tuple(notes),
    )


# --------------------------------------------------------------------------- velocity design


def design_velocity_gain(bandwidth: float | Sequence[float], *, Mbar: Any = None, params: Any = None,
                         model: str = "paper", kd: Sequence[float] | None = None,
                         epsilon: float | None = None) -> VelocityDesign:
    """``K4 = diag(bandwidth) diag(Mbar)`` (minus the tanh slope ``kd / epsilon`` if given).

    ``Mbar``: the nominal 2x2 reduced inertia; or ``params`` (:class:`~toolbox.model.scenario.RobotParams`
    or mapping) to take it from the derivation of ``model`` (exact: ``Mbar`` is the inverse of the
    disturbance-input block of the linearised closed loop, see :mod:`toolbox.design.linearize`).
    """
    problems: list[str] = []
    try:
        b = np.asarray(bandwidth, dtype=float).reshape(-1)
        if b.size == 1:
            b = np.repeat(b, 2)
        if b.size != 2 or not np.all(np.isfinite(b)) or np.any(b <= 0):
            problems.append(f"bandwidth must be one or two finite numbers > 0 [rad/s], got {bandwidth!r}")
    except (TypeError, ValueError):
        problems.append(f"bandwidth must be one or two finite numbers > 0 [rad/s], got {bandwidth!r}")
        b = None
    if (Mbar is None) == (params is None):
        problems.append("give exactly one of Mbar or params")
    if (kd is None) != (epsilon is None):
        problems.append("kd and epsilon go together (the tanh robust term's slope kd / epsilon)")
    slope = np.zeros(2)
    if kd is not None and epsilon is not None:
        try:
            kdv = np.asarray(kd, dtype=float).reshape(-1)
            kdv = np.repeat(kdv, 2) if kdv.size == 1 else kdv
            if kdv.size != 2 or np.any(kdv <= 0) or not _finite(epsilon) or epsilon <= 0:
                raise ValueError
            slope = kdv / float(epsilon)
        except (TypeError, ValueError):
            problems.append(f"kd must be two numbers > 0 and epsilon a number > 0, got {kd!r}, {epsilon!r}")
    M = None
    if Mbar is not None:
        try:
            M = np.asarray(Mbar, dtype=float)
            if M.shape != (2, 2) or not np.all(np.isfinite(M)):
                raise ValueError
            if np.any(np.diag(M) <= 0):
                problems.append(f"Mbar must have a positive diagonal, got {M.tolist()}")
        except (TypeError, ValueError):
            problems.append(f"Mbar must be a finite 2x2 matrix, got {Mbar!r}")
            M = None
    if problems:
        raise UsageError(problems)
    if M is None:
        from toolbox.design.linearize import mbar

        M = mbar(params, model)
    notes = []
    if abs(M[0, 1]) + abs(M[1, 0]) > 1e-12 * np.abs(M).max():
        notes.append("Mbar is not diagonal: K4 uses its diagonal (the loop is then only approximately decoupled)")
    K4 = b * np.diag(M) - slope
    if np.any(K4 <= 0):
        raise DesignError(f"the requested bandwidth {b.tolist()} rad/s is below what the tanh robust term "
                         f"already gives (kd / epsilon / diag(Mbar) = {(slope / np.diag(M)).tolist()} rad/s): "
                         f"K4 would be {K4.tolist()} (must be > 0)")
    return VelocityDesign(K4=(float(K4[0]), float(K4[1])), bandwidth=(float(b[0]), float(b[1])),
                          Mbar=((float(M[0, 0]), float(M[0, 1])), (float(M[1, 0]), float(M[1, 1]))),
                          robust_slope=(float(slope[0]), float(slope[1])), notes=tuple(notes))


# --------------------------------------------------------------------------- scenarios


def operating_point(scenario: Any, n: int = 721) -> tuple[float, float]:
    """``(v_r, omega_r)`` at which to design for ``scenario``: the reference's mean over the
    first lap (the exact values for a line or a circle)."""
    from toolbox.design.linearize import lap_time

    t = np.linspace(0.0, lap_time(scenario), n)
    s = scenario.reference.sample(t)
    return float(np.mean(s[:, 3])), float(np.mean(s[:, 4]))


def _scenario(scenario):
    if isinstance(scenario, str):
        from toolbox.model.scenario import load_scenario

        return load_scenario(scenario)
    return scenario


def _is_user_model(model: Any) -> bool:
    from toolbox.model.loader import is_builtin

    return model is not None and not is_builtin(model)


def model_parameter_values(model: str | None, scenario: Any) -> Any:
    """The physical parameters the design uses for ``model`` on ``scenario``: the scenario's
    :class:`~toolbox.model.scenario.RobotParams` for a built-in model (or None), a user model's
    nominal values overridden by the scenario's ``[params]`` otherwise
    (:func:`toolbox.model.loader.scenario_parameter_values`)."""
    sc = _scenario(scenario)
    if not _is_user_model(model):
        return sc.params
    from toolbox.model.loader import scenario_parameter_values

    return scenario_parameter_values(model, sc)


#: design point of the structure check of :func:`kinematic_offset` (any v_r > 0, omega_r != 0)
_OFFSET_CHECK_POINT = (1.0, 0.5)


def kinematic_offset(model: str, params: Any) -> float:
    """The distance ``d`` of ``model``'s pose point ahead of its wheel axle, as the posture-error
    dynamics see it: ``-B0[1, 1]`` of the exact linearisation of the model's derived error
    dynamics (:func:`toolbox.design.linearize.linearize`, loop ``"error"``) at ``params``.

    The Kanayama design of this module assumes ``A0, B0`` of the module docstring for some
    ``d``; the model's linearisation is compared with them (at ``v_r = 1, omega_r = 0.5``, to
    1e-9) and a model whose error dynamics have another structure is a :class:`DesignError`
    naming the entries that differ.  Kinematic only: masses and inertias do not enter."""
    from toolbox.design.linearize import linearize

    v_r, w_r = _OFFSET_CHECK_POINT
    lin = linearize("error", v_r=v_r, omega_r=w_r, params=params, model=model)
    d = float(-lin.B[1, 1])
    A0, B0 = error_dynamics_matrices(v_r, w_r, d)
    bad = [f"{name}[{i}, {j}] = {M[i, j]:.6g} (expected {E[i, j]:.6g})"
           for name, M, E in (("A0", lin.A, A0), ("B0", lin.B, B0))
           for i in range(M.shape[0]) for j in range(M.shape[1])
           if not abs(M[i, j] - E[i, j]) <= 1e-9 * (1.0 + abs(E[i, j]))]
    if bad or not math.isfinite(d):
        from toolbox.model.loader import describe

        raise DesignError(f"model {describe(model)}: its linearised posture-error dynamics do not have the "
                          f"structure the Kanayama gain design assumes (pose point a distance d ahead of the "
                          f"axle): {'; '.join(bad) or f'd = {d!r}'}")
    return d


def design_offset(sc: Any, model: str | None) -> tuple[float, str]:
    """``(d, where it comes from)`` for the design on ``sc``: ``params.d`` for a built-in model,
    :func:`kinematic_offset` of a user model."""
    if not _is_user_model(model):
        return float(sc.params.d), f"params.d = {sc.params.d!r}"
    from toolbox.model.loader import describe

    d = kinematic_offset(model, model_parameter_values(model, sc))
    return d, f"pose point {d:g} m ahead of the axle of model {describe(model)}"


def lqr_kinematic_overrides(scenario: Any, *, Q: Any = None, R: Any = None,
                            at: tuple[float, float] | None = None, model: str | None = None) -> dict[str, float]:
    """Scenario overrides ``{"gains.k1", "gains.k2", "gains.k3"}`` from the LQR design at the
    scenario's :func:`operating_point` (or ``at = (v_r, omega_r)``): what the ``lqr-kinematic``
    controller runs with.  ``model``: the controller's model (a resolved name,
    :func:`toolbox.model.loader.resolve_model`); for a user model the pose point's offset ``d``
    comes from its own error dynamics (:func:`kinematic_offset`), for a built-in model (and
    None) from the scenario's ``params.d``."""
    sc = _scenario(scenario)
    d, d_source = design_offset(sc, model)
    if at is not None:
        v_r, w_r = at
        source = "the given design point"
    else:
        with np.errstate(all="ignore"):
            v_r, w_r = operating_point(sc)
        source = (f"the scenario's operating point (the reference's mean speed and turn rate over a lap, "
                  f"from {_reference_inputs(sc)}; {d_source})")
    try:
        return design_kinematic_gains(v_r=v_r, omega_r=w_r, d=d, method="lqr", Q=Q, R=R).overrides()
    except UsageError as exc:
        raise DesignError([f"lqr-kinematic: k1, k2, k3 cannot be designed at {source}: {p}"
                           for p in exc.problems]) from None


def _reference_inputs(sc: Any) -> str:
    """The reference's own fields that set the operating point, as ``reference.KEY = VALUE``."""
    ref = sc.reference
    keys = [k for k in ("speed", "duration", "radius") if isinstance(getattr(ref, k, None), (int, float))]
    return ", ".join(f"reference.{k} = {getattr(ref, k)!r}" for k in keys) or f"the {type(ref).__name__} reference"


def designed_overrides(scenario: Any, *, kinematic: Mapping[str, Any] | None = None,
                       velocity_bandwidth: float | Sequence[float] | None = None,
                       at: tuple[float, float] | None = None, model: str | None = None) -> dict[str, Any]:
    """Overrides for ``scenario`` from a kinematic design (``kinematic`` = keyword arguments of
    :func:`design_kinematic_gains` other than the design point) and, optionally, a velocity
    bandwidth (``gains.K4`` from the nominal ``Mbar`` of ``model``, default the paper's, at the
    scenario's parameters: :func:`model_parameter_values`)."""
    sc = _scenario(scenario)
    v_r, w_r = at if at is not None else operating_point(sc)
    out: dict[str, Any] = {}
    if kinematic is not None:
        d, _ = design_offset(sc, model)
        out.update(design_kinematic_gains(v_r=v_r, omega_r=w_r, d=d, **dict(kinematic)).overrides())
    if velocity_bandwidth is not None:
        out.update(design_velocity_gain(velocity_bandwidth, params=model_parameter_values(model, sc),
                                        model=model or "paper").overrides())
    return out
