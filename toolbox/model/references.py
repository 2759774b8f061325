"""Reference trajectories of the unicycle "reference robot" of eq. (18).

A reference robot obeys ``xdot_r = v_r cos(theta_r)``, ``ydot_r = v_r sin(theta_r)``,
``thetadot_r = omega_r`` with ``v_r > 0`` (the control law (21) and (29) divide by
``v_r``).  Every reference below is a small frozen dataclass with

``sample(t) -> ndarray (len(t), 7)``
    columns :data:`COLUMNS` = ``[x_r, y_r, theta_r, v_r, omega_r, vdot_r, omegadot_r]``,
    evaluated analytically and vectorised over ``t`` (any order, any spacing).
    ``theta_r = atan2(ydot_r, xdot_r)`` is *continuous* in ``t`` (no 2 pi jumps,
    even for unsorted or coarse ``t``) and ``theta_r(0)`` lies in ``(-pi, pi]``.

``to_spec() -> dict``
    a TOML/JSON-able table that :func:`reference_from_spec` turns back into an
    equal reference.

The references
--------------
:class:`Line`         straight line, constant speed.
:class:`Circle`       circle at constant speed, ``omega_r = +-v_r / radius``.
:class:`Ellipse`      ``(x/a)^2 + (y/b)^2 = 1`` with the *polar angle* about the centre
                      turning at a constant rate (the paper's "constant angular velocity
                      about the path origin"); speed and turn rate vary along the path.
:class:`FigureEight`  lemniscate of Gerono ``x = a sin(phi)``, ``y = b sin(2 phi)``,
                      ``phi`` at a constant rate; ``v_r > 0`` everywhere.
:class:`Waypoints`    a C2 cubic spline through user waypoints travelled at a
                      *constant* speed (arc-length reparametrisation, see the class).

Invalid parameters raise :class:`ReferenceSpecError` (a
:class:`~toolbox.errors.UsageError`) once, naming every problem found; no spec, however
hostile (a list as ``type``, a 400-digit integer), raises anything else.
"""
from __future__ import annotations

import math
from dataclasses import dataclass, field
from typing import Any, ClassVar, Mapping

import numpy as np

from toolbox.core import portable as pm
from toolbox.core.checks import as_float, show
from toolbox.errors import UsageError

__all__ = [
    "COLUMNS",
    "Circle",
    "Ellipse",
    "FigureEight",
    "Line",
    "Reference",
    "ReferenceSpecError",
    "Waypoints",
    "reference_from_spec",
    "reference_types",
]

COLUMNS = ("x_r", "y_r", "theta_r", "v_r", "omega_r", "vdot_r", "omegadot_r")
TWO_PI = 2.0 * math.pi


class ReferenceSpecError(UsageError):
    """Invalid reference parameters or spec; ``problems`` lists every problem found."""

    def __init__(self, problems: list[str] | str, *, context: str = "reference"):
        if isinstance(problems, str):
            problems = [problems]
        head = f"invalid {context} ({len(problems)} problem{'s' if len(problems) != 1 else ''}):"
        super().__init__(problems, message="\n  - ".join([head, *problems]))


# --------------------------------------------------------------------------- helpers


def _is_number(value: Any) -> bool:
    """A finite real number that fits a float (not bool; ``10**400`` is not)."""
    return as_float(value) is not None


def _check_positive(problems: list[str], name: str, value: Any) -> None:
    if not _is_number(value):
        problems.append(f"{name} must be a finite number, got {show(value)}")
    elif value <= 0:
        problems.append(f"{name} must be > 0, got {value!r}")


def _check_finite(problems: list[str], name: str, value: Any) -> None:
    if not _is_number(value):
        problems.append(f"{name} must be a finite number, got {show(value)}")


def _check_bool(problems: list[str], name: str, value: Any) -> None:
    if not isinstance(value, bool):
        problems.append(f"{name} must be true or false, got {value!r}")


def _as_time(t: Any) -> np.ndarray:
    arr = np.atleast_1d(np.asarray(t, dtype=float))
    if arr.ndim != 1:
        raise ValueError(f"t must be a scalar or a 1-D array, got shape {arr.shape}")
    if not np.all(np.isfinite(arr)):
        raise ValueError("t must be finite")
    return arr


def _wrap_to_pi(angle: float) -> float:
    """Map an angle to (-pi, pi]."""
    return math.pi - (math.pi - angle) % TWO_PI


def _unicycle_columns(p1: np.ndarray, p2: np.ndarray, p3: np.ndarray, theta: np.ndarray, pos: np.ndarray) -> np.ndarray:
    """The 7 columns from position ``pos`` and its time derivatives ``p1, p2, p3`` (each (n, 2)).

    ``v = |p1|``, ``omega = (p1 x p2) / v^2``, ``vdot = (p1 . p2) / v`` and
    ``omegadot = (p1 x p3) / v^2 - 2 (p1 x p2) vdot / v^3``.
    """
    v = pm.hypot(p1[:, 0], p1[:, 1])
    cross12 = p1[:, 0] * p2[:, 1] - p1[:, 1] * p2[:, 0]
    dot12 = p1[:, 0] * p2[:, 0] + p1[:, 1] * p2[:, 1]
    cross13 = p1[:, 0] * p3[:, 1] - p1[:, 1] * p3[:, 0]
    omega = cross12 / v**2
    vdot = dot12 / v
    omegadot = cross13 / v**2 - 2.0 * cross12 * vdot / v**3
    return np.column_stack([pos[:, 0], pos[:, 1], theta, v, omega, vdot, omegadot])


def _heading_about(centre_angle: float, d: np.ndarray) -> np.ndarray:
    """Angle of the vectors ``d`` (n, 2) with the branch cut opposite ``centre_angle``.

    Continuous as long as ``d`` never points in the direction ``centre_angle + pi``.
    """
    c, s = math.cos(centre_angle), math.sin(centre_angle)
    along = c * d[:, 0] + s * d[:, 1]
    across = c * d[:, 1] - s * d[:, 0]
    return centre_angle + pm.arctan2(across, along)


def _branch_offset(theta0: float) -> float:
    """Multiple of 2 pi that brings ``theta0`` into (-pi, pi]."""
    return TWO_PI * math.floor((math.pi - theta0) / TWO_PI)


class Reference:
    """Base class of the references: ``sample(t)`` plus a few conveniences."""

    kind: ClassVar[str] = ""
    columns: ClassVar[tuple[str, ...]] = COLUMNS

    def sample(self, t: Any) -> np.ndarray:  # pragma: no cover - overridden
        raise NotImplementedError

    def initial_pose(self) -> np.ndarray:
        """``[x_r(0), y_r(0), theta_r(0)]``."""
        return self.sample(0.0)[0, :3]

    def to_spec(self) -> dict:  # pragma: no cover - overridden
        raise NotImplementedError


# --------------------------------------------------------------------------- line


@dataclass(frozen=True)
class Line(Reference):
    """Straight line from ``(x0, y0)`` with heading ``heading`` [rad] at constant ``speed`` [m/s]."""

    x0: float
    y0: float
    heading: float
    speed: float

    kind: ClassVar[str] = "line"

    def __post_init__(self) -> None:
        problems: list[str] = []
        _check_finite(problems, "x0", self.x0)
        _check_finite(problems, "y0", self.y0)
        _check_finite(problems, "heading", self.heading)
        _check_positive(problems, "speed (v_r)", self.speed)
        if problems:
            raise ReferenceSpecError(problems, context="line reference")

    def sample(self, t: Any) -> np.ndarray:
        t = _as_time(t)
        c, s = math.cos(self.heading), math.sin(self.heading)
        out = np.zeros((t.size, 7))
        out[:, 0] = self.x0 + self.speed * c * t
        out[:, 1] = self.y0 + self.speed * s * t
        out[:, 2] = _wrap_to_pi(self.heading)
        out[:, 3] = self.speed
        return out

    def to_spec(self) -> dict:
        return {"type": "line", "start": [float(self.x0), float(self.y0)], "heading": float(self.heading),
                "speed": float(self.speed)}


# --------------------------------------------------------------------------- circle


@dataclass(frozen=True)
class Circle(Reference):
    """Circle of centre ``(cx, cy)`` and ``radius`` at constant ``speed``.

    ``start_angle`` is the polar angle of the start point about the centre (the
    start point is ``(cx + radius cos a, cy + radius sin a)``); ``ccw`` gives the
    direction.  ``omega_r = +speed/radius`` (ccw) or ``-speed/radius`` (cw).
    """

    cx: float
    cy: float
    radius: float
    speed: float
    start_angle: float = -math.pi / 2
    ccw: bool = True

    kind: ClassVar[str] = "circle"

    def __post_init__(self) -> None:
        problems: list[str] = []
        _check_finite(problems, "cx", self.cx)
        _check_finite(problems, "cy", self.cy)
        _check_positive(problems, "radius", self.radius)
        _check_positive(problems, "speed (v_r)", self.speed)
        _check_finite(problems, "start_angle", self.start_angle)
        _check_bool(problems, "ccw", self.ccw)
        if problems:
            raise ReferenceSpecError(problems, context="circle reference")

    @classmethod
    def through(cls, centre: tuple[float, float], start: tuple[float, float], speed: float, *, ccw: bool = True) -> "Circle":
        """The circle about ``centre`` through ``start``."""
        dx, dy = start[0] - centre[0], start[1] - centre[1]
        return cls(centre[0], centre[1], math.hypot(dx, dy), speed, math.atan2(dy, dx), ccw)

    @property
    def omega(self) -> float:
        return (1.0 if self.ccw else -1.0) * self.speed / self.radius

    @property
    def lap_time(self) -> float:
        return TWO_PI * self.radius / self.speed

    def sample(self, t: Any) -> np.ndarray:
        t = _as_time(t)
        sign = 1.0 if self.ccw else -1.0
        theta0 = _wrap_to_pi(self.start_angle + sign * math.pi / 2)
        alpha0 = theta0 - sign * math.pi / 2  # same point, angle consistent with theta0
        alpha = alpha0 + self.omega * t
        out = np.zeros((t.size, 7))
        out[:, 0] = self.cx + self.radius * pm.cos(alpha)
        out[:, 1] = self.cy + self.radius * pm.sin(alpha)
        out[:, 2] = theta0 + self.omega * t
        out[:, 3] = self.speed
        out[:, 4] = self.omega
        return out

    def to_spec(self) -> dict:
        return {"type": "circle", "center": [float(self.cx), float(self.cy)], "radius": float(self.radius),
                "speed": float(self.speed), "start_angle": float(self.start_angle), "ccw": bool(self.ccw)}


# --------------------------------------------------------------------------- ellipse


@dataclass(frozen=True)
class Ellipse(Reference):
    """Ellipse ``((x-cx)/a)^2 + ((y-cy)/b)^2 = 1`` with the polar angle turning uniformly.

    The reference point is the point of the ellipse at *polar* angle ``psi`` about
    the centre (``tan psi = (y-cy)/(x-cx)``, not the eccentric angle):

        rho(psi) = a b / sqrt((b cos psi)^2 + (a sin psi)^2),
        p = centre + rho(psi) (cos psi, sin psi),
        psi(t) = psi0 +- rate t          (+ for ccw).

    One lap takes ``2 pi / rate``.  With ``g = b^2 + (a^2 - b^2) sin^2 psi`` the
    derivatives of ``rho = a b g^(-1/2)`` are written out by hand, then
    ``p' = rho' u + rho n``, ``p'' = (rho'' - rho) u + 2 rho' n``,
    ``p''' = (rho''' - 3 rho') u + (3 rho'' - rho) n`` (``u = (cos, sin)``,
    ``n = (-sin, cos)``) and the time derivatives are ``psidot^k p^(k)``.  The
    heading is ``psi + atan2(s rho, s rho')`` (``s = +-1``), continuous because
    ``rho > 0``; so ``v_r >= rate * min(a, b) > 0``.
    """

    a: float
    b: float
    rate: float
    start_angle: float = -math.pi / 2
    ccw: bool = True
    cx: float = 0.0
    cy: float = 0.0

    kind: ClassVar[str] = "ellipse"

    def __post_init__(self) -> None:
        problems: list[str] = []
        _check_positive(problems, "a", self.a)
        _check_positive(problems, "b", self.b)
        _check_positive(problems, "rate", self.rate)
        _check_finite(problems, "start_angle", self.start_angle)
        _check_bool(problems, "ccw", self.ccw)
        _check_finite(problems, "cx", self.cx)
        _check_finite(problems, "cy", self.cy)
        if problems:
            raise ReferenceSpecError(problems, context="ellipse reference")

    @property
    def lap_time(self) -> float:
        return TWO_PI / self.rate

    def radius_at(self, psi: Any) -> np.ndarray:
        """``rho(psi)``: distance from the centre to the ellipse at polar angle ``psi``."""
        psi = np.asarray(psi, dtype=float)
        return self.a * self.b / np.sqrt((self.b * pm.cos(psi)) ** 2 + (self.a * pm.sin(psi)) ** 2)

    def _rho_derivatives(self, psi: np.ndarray) -> tuple[np.ndarray, ...]:
        a, b = self.a, self.b
        k = a * a - b * b
        s2, c2 = pm.sin(2 * psi), pm.cos(2 * psi)
        g = b * b + k * pm.sin(psi) ** 2
        g1 = k * s2
        g2 = 2 * k * c2
        g3 = -4 * k * s2
        ab = a * b
        rho = ab * g**-0.5
        rho1 = -0.5 * ab * g**-1.5 * g1
        rho2 = ab * (0.75 * g**-2.5 * g1**2 - 0.5 * g**-1.5 * g2)
        rho3 = ab * (-1.875 * g**-3.5 * g1**3 + 2.25 * g**-2.5 * g1 * g2 - 0.5 * g**-1.5 * g3)
        return rho, rho1, rho2, rho3

    def sample(self, t: Any) -> np.ndarray:
        t = _as_time(t)
        sign = 1.0 if self.ccw else -1.0
        rate = sign * self.rate  # psidot
        psi = self.start_angle + rate * t
        rho, r1, r2, r3 = self._rho_derivatives(psi)
        u = np.column_stack([pm.cos(psi), pm.sin(psi)])
        n = np.column_stack([-u[:, 1], u[:, 0]])
        pos = np.array([self.cx, self.cy]) + rho[:, None] * u
        p1 = rate * (r1[:, None] * u + rho[:, None] * n)
        p2 = rate**2 * ((r2 - rho)[:, None] * u + (2 * r1)[:, None] * n)
        p3 = rate**3 * ((r3 - 3 * r1)[:, None] * u + (3 * r2 - rho)[:, None] * n)
        theta = psi + pm.arctan2(sign * rho, sign * r1)
        rho0, r10 = (float(x[0]) for x in self._rho_derivatives(np.array([self.start_angle]))[:2])
        theta += _branch_offset(self.start_angle + math.atan2(sign * rho0, sign * r10))
        return _unicycle_columns(p1, p2, p3, theta, pos)

    def to_spec(self) -> dict:
        return {"type": "ellipse", "a": float(self.a), "b": float(self.b), "rate": float(self.rate),
                "start_angle": float(self.start_angle), "ccw": bool(self.ccw),
                "center": [float(self.cx), float(self.cy)]}


# --------------------------------------------------------------------------- figure eight


@dataclass(frozen=True)
class FigureEight(Reference):
    """Lemniscate of Gerono: ``x = cx + a sin(phi)``, ``y = cy + b sin(2 phi)``.

    ``phi(t) = phase + rate t`` (``- rate t`` when ``reverse``).  ``a`` and ``b``
    are the half-width and half-height; one lap takes ``2 pi / rate``.  The
    velocity ``phidot (a cos phi, 2 b cos 2 phi)`` never vanishes (where
    ``cos phi = 0``, ``cos 2 phi = -1``), so ``v_r > 0``; it never points straight
    down (up when reversed), which places the branch cut of the heading where the
    curve never goes and keeps ``theta_r`` continuous and analytic.
    """

    a: float
    b: float
    rate: float
    phase: float = 0.0
    reverse: bool = False
    cx: float = 0.0
    cy: float = 0.0

    kind: ClassVar[str] = "figure_eight"

    def __post_init__(self) -> None:
        problems: list[str] = []
        _check_positive(problems, "a", self.a)
        _check_positive(problems, "b", self.b)
        _check_positive(problems, "rate", self.rate)
        _check_finite(problems, "phase", self.phase)
        _check_bool(problems, "reverse", self.reverse)
        _check_finite(problems, "cx", self.cx)
        _check_finite(problems, "cy", self.cy)
        if problems:
            raise ReferenceSpecError(problems, context="figure-eight reference")

    @property
    def lap_time(self) -> float:
        return TWO_PI / self.rate

    def _derivs(self, phi: np.ndarray, c: float):
        a, b = self.a, self.b
        pos = np.column_stack([self.cx + a * pm.sin(phi), self.cy + b * pm.sin(2 * phi)])
        p1 = c * np.column_stack([a * pm.cos(phi), 2 * b * pm.cos(2 * phi)])
        p2 = c**2 * np.column_stack([-a * pm.sin(phi), -4 * b * pm.sin(2 * phi)])
        p3 = c**3 * np.column_stack([-a * pm.cos(phi), -8 * b * pm.cos(2 * phi)])
        return pos, p1, p2, p3

    def sample(self, t: Any) -> np.ndarray:
        t = _as_time(t)
        c = -self.rate if self.reverse else self.rate
        centre = math.pi / 2 if self.reverse else -math.pi / 2
        pos, p1, p2, p3 = self._derivs(self.phase + c * t, c)
        theta = _heading_about(centre, p1)
        _, d0, _, _ = self._derivs(np.array([self.phase]), c)
        theta += _branch_offset(float(_heading_about(centre, d0)[0]))
        return _unicycle_columns(p1, p2, p3, theta, pos)

    def to_spec(self) -> dict:
        return {"type": "figure_eight", "a": float(self.a), "b": float(self.b), "rate": float(self.rate),
                "phase": float(self.phase), "reverse": bool(self.reverse),
                "center": [float(self.cx), float(self.cy)]}


# --------------------------------------------------------------------------- waypoints

_GL_X, _GL_W = np.polynomial.legendre.leggauss(8)
_SUBDIV = 32  # arc-length / heading table intervals per spline segment


def _solve_tridiagonal(lower: np.ndarray, diag: np.ndarray, upper: np.ndarray, rhs: np.ndarray) -> np.ndarray:
    """``x`` with ``lower[i] x[i-1] + diag[i] x[i] + upper[i] x[i+1] = rhs[i]`` (``lower[0]`` and
    ``upper[-1]`` are ignored; ``rhs`` one column per right-hand side): the Thomas algorithm, O(n),
    in Python floats (IEEE operations one by one: the same bits on every CPU, unlike a BLAS-backed
    solve); without pivoting, which the spline's strictly diagonally dominant systems do not need."""
    n = len(diag)
    a, b, c = lower.tolist(), diag.tolist(), upper.tolist()
    cols = np.asarray(rhs, dtype=float).reshape(n, -1).T.tolist()
    cp = [0.0] * n
    denom = b[0]
    cp[0] = c[0] / denom if n > 1 else 0.0
    outs = []
    for d in cols:
        dp = [0.0] * n
        dp[0] = d[0] / b[0]
        outs.append(dp)
    for i in range(1, n):
        denom = b[i] - a[i] * cp[i - 1]
        if i < n - 1:
            cp[i] = c[i] / denom
        for d, dp in zip(cols, outs):
            dp[i] = (d[i] - a[i] * dp[i - 1]) / denom
    for dp in outs:
        for i in range(n - 2, -1, -1):
            dp[i] -= cp[i] * dp[i + 1]
    return np.array(outs).T.reshape(np.shape(rhs))


def _solve_cyclic_tridiagonal(lower: np.ndarray, diag: np.ndarray, upper: np.ndarray,
                              rhs: np.ndarray) -> np.ndarray:
    """As :func:`_solve_tridiagonal` with the corners ``A[0, n-1] = lower[0]`` and
    ``A[n-1, 0] = upper[-1]`` (a periodic spline): Sherman-Morrison on the tridiagonal solve, O(n)."""
    n = len(diag)  # n >= 2 (with n = 2 the corners add to the band's entries, which B + u v' also gives)
    gamma = -diag[0]
    d = diag.astype(float).copy()
    d[0] -= gamma
    d[-1] -= upper[-1] * lower[0] / gamma
    u = np.zeros(n)
    u[0], u[-1] = gamma, upper[-1]
    y = _solve_tridiagonal(lower, d, upper, np.column_stack([rhs, u]))
    x, z = y[:, :-1], y[:, -1]
    v_last = lower[0] / gamma  # v = [1, 0, ..., 0, lower[0] / gamma]
    factor = (x[0] + v_last * x[-1]) / (1.0 + z[0] + v_last * z[-1])
    return x - z[:, None] * factor[None, :]


@dataclass(frozen=True)
class Waypoints(Reference):
    """A C2 cubic spline through ``points`` travelled at constant ``speed``.

    *Curve.*  A cubic spline ``p(u)`` in the chord-length parameter ``u`` (knots
    at the cumulative distances between waypoints): *natural* (zero curvature at
    the ends) for an open path, *periodic* (C2 across the closing point) when
    ``closed``.  Being C2, the curvature and therefore ``omega_r`` are
    continuous; ``omegadot_r`` exists everywhere except at the knots, where it
    jumps (the third derivative of a cubic spline is piecewise constant).

    *Timing.*  Constant speed: the arc length ``s(u)`` is tabulated with 8-point
    Gauss-Legendre quadrature on 32 sub-intervals per segment and inverted by
    Newton's method at each query (exact to rounding, not a lookup), so
    ``v_r = speed``, ``vdot_r = 0``, ``omega_r = speed * kappa`` and
    ``omegadot_r = speed^2 dkappa/ds``.  Give ``speed`` *or* ``duration`` (the
    time to travel the whole path, one lap when closed).  An open path is
    defined for ``0 <= t <= duration`` only; a closed one repeats.

    Validation: at least 3 distinct points, no zero-length segment (a closing
    point equal to the first one is dropped when ``closed``), and no cusp of
    the spline (``|p'(u)| > 0``, so the heading is defined and ``v_r > 0``).
    """

    points: tuple[tuple[float, float], ...]
    speed: float | None = None
    duration: float | None = None
    closed: bool = False

    kind: ClassVar[str] = "waypoints"

    _knots: np.ndarray = field(init=False, repr=False, compare=False)
    _coef: np.ndarray = field(init=False, repr=False, compare=False)
    _u_grid: np.ndarray = field(init=False, repr=False, compare=False)
    _s_grid: np.ndarray = field(init=False, repr=False, compare=False)
    _theta_grid: np.ndarray = field(init=False, repr=False, compare=False)
    _speed: float = field(init=False, repr=False, compare=False)

    def __post_init__(self) -> None:
        problems: list[str] = []
        pts = self._validated_points(problems)
        given = [k for k in ("speed", "duration") if getattr(self, k) is not None]
        if len(given) != 1:
            problems.append(f"give exactly one of speed or duration, got {given or 'neither'}")
        for k in given:
            _check_positive(problems, k, getattr(self, k))
        _check_bool(problems, "closed", self.closed)
        if problems:
            raise ReferenceSpecError(problems, context="waypoints reference")
        object.__setattr__(self, "points", tuple((float(x), float(y)) for x, y in pts))
        if self.closed and np.allclose(pts[0], pts[-1], rtol=0, atol=1e-12 * (1 + np.abs(pts).max())):
            pts = pts[:-1]
        self._build(pts, problems)
        if problems:
            raise ReferenceSpecError(problems, context="waypoints reference")

    def _validated_points(self, problems: list[str]) -> np.ndarray:
        try:
            pts = np.asarray(self.points, dtype=float)
        except (TypeError, ValueError, OverflowError):
            problems.append("points must be a list of [x, y] pairs")
            return np.zeros((0, 2))
        if pts.ndim != 2 or pts.shape[1] != 2:
            problems.append(f"points must be a list of [x, y] pairs, got shape {pts.shape}")
            return np.zeros((0, 2))
        if not np.all(np.isfinite(pts)):
            problems.append("points must be finite")
            return pts
        distinct = np.unique(pts, axis=0)
        if len(distinct) < 3:
            problems.append(f"need at least 3 distinct points, got {len(distinct)}")
        seg = pm.hypot(*np.diff(pts, axis=0).T)
        scale = 1.0 + np.abs(pts).max()
        zero = [i for i, L in enumerate(seg) if L <= 1e-12 * scale and not (self.closed and i == len(seg) - 1)]
        if zero:
            problems.append(f"zero-length segment(s) between points {', '.join(f'{i}-{i + 1}' for i in zero)}")
        return pts

    # -- spline construction
    def _build(self, pts: np.ndarray, problems: list[str]) -> None:
        closed = bool(self.closed)
        nodes = np.vstack([pts, pts[:1]]) if closed else pts
        h = pm.hypot(*np.diff(nodes, axis=0).T)
        if closed and h[-1] <= 1e-12 * (1.0 + np.abs(pts).max()):
            problems.append("zero-length closing segment")
            return
        n = len(h)  # number of segments
        knots = np.concatenate([[0.0], np.cumsum(h)])
        delta = np.diff(nodes, axis=0) / h[:, None]
        # second derivatives M at the knots: a tridiagonal system (cyclic when closed), solved
        # in O(n) by the Thomas algorithm (a dense solve is O(n^3) time and O(n^2) memory: 20,000 waypoints
        # took minutes and 3 GB); diagonally dominant, so it is well conditioned
        rhs = 6 * (delta[1:] - delta[:-1]) if not closed else 6 * (delta - np.roll(delta, 1, axis=0))
        if closed:
            M = _solve_cyclic_tridiagonal(np.roll(h, 1), 2 * (np.roll(h, 1) + h), h, rhs)
            M = np.vstack([M, M[:1]])
        else:
            M = np.zeros((n + 1, 2))  # natural spline: M_0 = M_n = 0
            if n > 1:
                M[1:n] = _solve_tridiagonal(h[:-1], 2 * (h[:-1] + h[1:]), h[1:], rhs)
        coef = np.empty((n, 4, 2))  # p = c0 + c1 s + c2 s^2 + c3 s^3, s = u - knot_i
        coef[:, 0] = nodes[:-1]
        coef[:, 1] = delta - h[:, None] * (2 * M[:-1] + M[1:]) / 6
        coef[:, 2] = M[:-1] / 2
        coef[:, 3] = (M[1:] - M[:-1]) / (6 * h[:, None])
        object.__setattr__(self, "_knots", knots)
        object.__setattr__(self, "_coef", coef)

        # arc-length and heading tables on a fine grid aligned with the knots
        frac = np.linspace(0.0, 1.0, _SUBDIV + 1)[:-1]
        u_grid = np.concatenate([(knots[:-1, None] + h[:, None] * frac[None, :]).ravel(), knots[-1:]])
        lo, hi = u_grid[:-1], u_grid[1:]
        s_inc = self._arc(lo, hi)
        s_grid = np.concatenate([[0.0], np.cumsum(s_inc)])
        d1 = self._eval(u_grid, 1)
        speed_u = np.sqrt(d1[:, 0] * d1[:, 0] + d1[:, 1] * d1[:, 1])  # IEEE-exact, as in _arc
        if speed_u.min() <= 1e-6 * speed_u.max():
            problems.append("the spline through these points has a cusp (|dp/du| = 0): heading undefined, v_r = 0")
            return
        theta_grid = np.unwrap(pm.arctan2(d1[:, 1], d1[:, 0]))
        if np.abs(np.diff(theta_grid)).max() > math.pi / 4:
            problems.append("the spline turns too sharply between waypoints (near-cusp); space the points more evenly")
            return
        theta_grid += _branch_offset(float(theta_grid[0]))
        object.__setattr__(self, "_u_grid", u_grid)
        object.__setattr__(self, "_s_grid", s_grid)
        object.__setattr__(self, "_theta_grid", theta_grid)
        L = float(s_grid[-1])
        object.__setattr__(self, "_speed", float(self.speed) if self.speed is not None else L / float(self.duration))

    def _segment(self, u: np.ndarray) -> np.ndarray:
        return np.clip(np.searchsorted(self._knots, u, side="right") - 1, 0, len(self._knots) - 2)

    def _eval(self, u: np.ndarray, order: int, seg: np.ndarray | None = None) -> np.ndarray:
        """``d^order p / du^order`` at ``u`` (n, 2)."""
        if seg is None:
            seg = self._segment(u)
        s = (u - self._knots[seg])[:, None]
        c = self._coef[seg]
        if order == 0:
            return c[:, 0] + s * (c[:, 1] + s * (c[:, 2] + s * c[:, 3]))
        if order == 1:
            return c[:, 1] + s * (2 * c[:, 2] + 3 * s * c[:, 3])
        if order == 2:
            return 2 * c[:, 2] + 6 * s * c[:, 3]
        return 6 * c[:, 3] + 0 * s

    def _arc(self, lo: np.ndarray, hi: np.ndarray, seg: np.ndarray | None = None) -> np.ndarray:
        """Arc length from ``lo`` to ``hi`` (same segment) by 8-point Gauss-Legendre."""
        mid, half = (lo + hi) / 2, (hi - lo) / 2
        uq = (mid[:, None] + half[:, None] * _GL_X[None, :]).ravel()
        segq = None if seg is None else np.repeat(seg, len(_GL_X))
        if segq is None:
            segq = np.repeat(self._segment(mid), len(_GL_X))
        # p'(u) per component, the arithmetic of _eval(uq, 1) without gathering the (nodes, 4, 2)
        # coefficient block (256 nodes per segment: 5e6 for 20,000 waypoints), and |p'| by
        # sqrt(x^2 + y^2): IEEE-exact operations (the same bits on every CPU, as the libm route of
        # toolbox.core.portable) at NumPy speed
        s = uq - self._knots[segq]
        sq = []
        for k in (0, 1):
            c1, c2, c3 = (self._coef[:, j, k][segq] for j in (1, 2, 3))
            dk = c1 + s * (2 * c2 + 3 * s * c3)
            sq.append(dk * dk)
        f = np.sqrt(sq[0] + sq[1]).reshape(-1, len(_GL_X))
        return half * (f @ _GL_W)

    @property
    def length(self) -> float:
        """Arc length of the path (one lap when closed)."""
        return float(self._s_grid[-1])

    @property
    def travel_speed(self) -> float:
        """``v_r`` (given, or ``length / duration``)."""
        return self._speed

    @property
    def travel_time(self) -> float:
        """Time to travel the whole path (one lap when closed)."""
        return self.length / self._speed

    @property
    def knot_times(self) -> np.ndarray:
        """Times at which the reference passes the waypoints (first lap; the last is ``travel_time``).

        ``omegadot_r`` jumps at these times."""
        return self._s_grid[::_SUBDIV] / self._speed

    def _u_of_s(self, s: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Invert the arc length: ``u`` with ``s(u) = s`` (Newton from the table's linear guess)."""
        j = np.clip(np.searchsorted(self._s_grid, s, side="right") - 1, 0, len(self._s_grid) - 2)
        lo, hi = self._u_grid[j], self._u_grid[j + 1]
        s_lo, s_hi = self._s_grid[j], self._s_grid[j + 1]
        seg = self._segment((lo + hi) / 2)
        # derivative coefficients per query, x and y separately: p'(x) = c1 + 2 c2 x + 3 c3 x^2
        cx1, cx2, cx3 = (self._coef[seg, k, 0][:, None] for k in (1, 2, 3))
        cy1, cy2, cy3 = (self._coef[seg, k, 1][:, None] for k in (1, 2, 3))
        base = self._knots[seg]
        a = lo - base  # local parameter of the sub-interval start
        b = (lo + (hi - lo) * (s - s_lo) / (s_hi - s_lo)) - base
        b_max = hi - base
        tol = 1e-14 * (1.0 + float(self._s_grid[-1]))
        for _ in range(10):
            mid, half = (a + b) / 2, (b - a) / 2
            x = mid[:, None] + half[:, None] * _GL_X[None, :]  # (n, 8) Gauss-Legendre nodes on [a, b]
            dx = cx1 + x * (2 * cx2 + 3 * x * cx3)
            dy = cy1 + x * (2 * cy2 + 3 * x * cy3)
            F = s_lo + half * (np.sqrt(dx * dx + dy * dy) @ _GL_W) - s
            bb = b[:, None]
            sp = pm.hypot(cx1 + bb * (2 * cx2 + 3 * bb * cx3), cy1 + bb * (2 * cy2 + 3 * bb * cy3))[:, 0]
            b = np.clip(b - F / sp, a, b_max)
            if np.abs(F).max(initial=0.0) < tol:
                break
        return base + b, seg

    def sample(self, t: Any) -> np.ndarray:
        t = _as_time(t)
        L, V = self.length, self._speed
        s = V * t
        if self.closed:
            s = np.mod(s, L)
        else:
            tol = 1e-9 * (1.0 + self.travel_time)
            if t.min() < -tol or t.max() > self.travel_time + tol:
                raise ValueError(
                    f"open waypoint path is defined for 0 <= t <= {self.travel_time:.6g} s, "
                    f"got t in [{t.min():.6g}, {t.max():.6g}]"
                )
            s = np.clip(s, 0.0, L)
        u, seg = self._u_of_s(s)
        pos = self._eval(u, 0, seg)
        d1, d2, d3 = (self._eval(u, k, seg) for k in (1, 2, 3))
        n = pm.hypot(d1[:, 0], d1[:, 1])
        cr12 = d1[:, 0] * d2[:, 1] - d1[:, 1] * d2[:, 0]
        cr13 = d1[:, 0] * d3[:, 1] - d1[:, 1] * d3[:, 0]
        dot12 = d1[:, 0] * d2[:, 0] + d1[:, 1] * d2[:, 1]
        kappa = cr12 / n**3
        dkappa_du = cr13 / n**3 - 3 * cr12 * dot12 / n**5
        raw = pm.arctan2(d1[:, 1], d1[:, 0])
        guess = np.interp(u, self._u_grid, self._theta_grid)
        theta = raw + TWO_PI * np.round((guess - raw) / TWO_PI)
        if self.closed:
            turn = TWO_PI * round((self._theta_grid[-1] - self._theta_grid[0]) / TWO_PI)  # turning per lap
            theta = theta + turn * np.floor(V * t / L)
        out = np.empty((t.size, 7))
        out[:, 0:2] = pos
        out[:, 2] = theta
        out[:, 3] = V
        out[:, 4] = V * kappa
        out[:, 5] = 0.0
        out[:, 6] = V**2 * dkappa_du / n
        return out

    def to_spec(self) -> dict:
        spec: dict = {"type": "waypoints", "points": [list(p) for p in self.points], "closed": bool(self.closed)}
        if self.speed is not None:
            spec["speed"] = float(self.speed)
        else:
            spec["duration"] = float(self.duration)
        return spec


# --------------------------------------------------------------------------- specs

_COMMON = {"type"}
_SPEC_KEYS = {
    "line": {"start", "heading", "heading_deg", "speed"},
    "circle": {"center", "radius", "speed", "start", "start_angle", "start_angle_deg", "ccw"},
    "ellipse": {"a", "b", "rate", "center", "start", "start_angle", "start_angle_deg", "ccw"},
    "figure_eight": {"a", "b", "rate", "center", "phase", "phase_deg", "reverse"},
    "waypoints": {"points", "speed", "duration", "closed"},
}


def reference_types() -> tuple[str, ...]:
    """The ``type`` values :func:`reference_from_spec` accepts."""
    return tuple(_SPEC_KEYS)


def _pair(problems: list[str], spec: Mapping, key: str, default=None):
    if key not in spec:
        if default is None:
            problems.append(f"missing key {key!r}")
        return default
    val = spec[key]
    if (not isinstance(val, (list, tuple)) or len(val) != 2 or not all(_is_number(x) for x in val)):
        problems.append(f"{key} must be a pair of finite numbers [x, y], got {show(val)}")
        return None
    return float(val[0]), float(val[1])


def _number(problems: list[str], spec: Mapping, key: str, *, required: bool = True):
    if key not in spec:
        if required:
            problems.append(f"missing key {key!r}")
        return None
    val = spec[key]
    if not _is_number(val):
        problems.append(f"{key} must be a finite number, got {show(val)}")
        return None
    return float(val)


def _angle(problems: list[str], spec: Mapping, key: str, *, required: bool, default: float | None = None):
    """An angle given as ``key`` [rad] or ``key_deg`` [deg] (not both)."""
    deg_key = f"{key}_deg"
    if key in spec and deg_key in spec:
        problems.append(f"give {key} or {deg_key}, not both")
        return None
    if deg_key in spec:
        val = _number(problems, spec, deg_key)
        return None if val is None else math.radians(val)
    if key in spec:
        val = _number(problems, spec, key)
        if val is not None:  # plausibility: more than a full turn in radians is degrees given in radians
            from toolbox.model.plausibility import radian_angle_problem

            bad = radian_angle_problem(key, val, degree_key=deg_key)
            if bad is not None:
                problems.append(bad)
                return None
        return val
    if required:
        problems.append(f"missing key {key!r} (or {deg_key!r})")
    return default


def _flag(problems: list[str], spec: Mapping, key: str, default: bool) -> bool:
    val = spec.get(key, default)
    if not isinstance(val, bool):
        problems.append(f"{key} must be true or false, got {show(val)}")
        return default
    return val


def _start_polar(problems, spec, centre, on_curve, what):
    """Start polar angle from ``start`` (a point, checked to lie on the curve) or ``start_angle[_deg]``."""
    if "start" in spec and ("start_angle" in spec or "start_angle_deg" in spec):
        problems.append("give start or start_angle(_deg), not both")
        return None
    if "start" in spec:
        p = _pair(problems, spec, "start")
        if p is None or centre is None:
            return None
        dx, dy = p[0] - centre[0], p[1] - centre[1]
        if math.hypot(dx, dy) == 0.0:
            problems.append("start must differ from center")
            return None
        ang = math.atan2(dy, dx)
        err = on_curve(ang, (dx, dy))
        if err is not None and err > 1e-6:
            problems.append(f"start {list(p)} is not on the {what} (relative distance {err:.3g})")
        return ang
    return _angle(problems, spec, "start_angle", required=False, default=-math.pi / 2)


def reference_from_spec(spec: Mapping[str, Any]) -> Reference:
    """Build a reference from a TOML/JSON table.

    ``type`` selects the class; angles may be given in radians (``heading``,
    ``start_angle``, ``phase``) or degrees (``..._deg``)::

        {type = "line", start = [1, 2], heading_deg = 25.56, speed = 0.5}
        {type = "circle", center = [2, 2], radius = 1, start = [2, 1], speed = 1, ccw = true}
        {type = "ellipse", a = 1.5, b = 1, rate = 0.5, start = [0, -1], ccw = true}   # center defaults to [0, 0]
        {type = "figure_eight", a = 2, b = 1, rate = 0.3, center = [0, 0]}
        {type = "waypoints", points = [[0, 0], [2, 1], [4, 0]], speed = 0.5, closed = false}

    ``circle``/``ellipse``: ``start`` is a point on the curve (checked), else
    ``start_angle`` is the polar angle of the start about the centre (default
    -90 deg, the bottom).  Raises :class:`ReferenceSpecError` naming every problem.
    """
    if not isinstance(spec, Mapping):
        raise ReferenceSpecError([f"a reference spec must be a table, got {type(spec).__name__}"])
    kind = spec.get("type")
    if not isinstance(kind, str) or kind not in _SPEC_KEYS:  # a list or table as type is not hashable
        raise ReferenceSpecError([f"type must be one of {', '.join(map(repr, _SPEC_KEYS))}; got {show(kind)}"])
    problems: list[str] = []
    unknown = sorted(map(str, set(spec) - _SPEC_KEYS[kind] - _COMMON))
    if unknown:
        problems.append(f"unknown key(s) for type {kind!r}: {', '.join(unknown)} "
                        f"(valid: {', '.join(sorted(_SPEC_KEYS[kind]))})")
    ctor: Any = None
    if kind == "line":
        start = _pair(problems, spec, "start")
        heading = _angle(problems, spec, "heading", required=True)
        speed = _number(problems, spec, "speed")
        ctor = lambda: Line(start[0], start[1], heading, speed)  # noqa: E731
    elif kind == "circle":
        centre = _pair(problems, spec, "center")
        radius = _number(problems, spec, "radius")
        speed = _number(problems, spec, "speed")
        ccw = _flag(problems, spec, "ccw", True)
        start = _start_polar(
            problems, spec, centre,
            lambda ang, d: abs(math.hypot(*d) - radius) / radius if radius else None, "circle")
        ctor = lambda: Circle(centre[0], centre[1], radius, speed, start, ccw)  # noqa: E731
    elif kind == "ellipse":
        centre = _pair(problems, spec, "center", default=(0.0, 0.0))
        a, b = _number(problems, spec, "a"), _number(problems, spec, "b")
        rate = _number(problems, spec, "rate")
        ccw = _flag(problems, spec, "ccw", True)

        def on_ellipse(ang, d):
            if not a or not b or a <= 0 or b <= 0:
                return None
            return abs((d[0] / a) ** 2 + (d[1] / b) ** 2 - 1.0)

        start = _start_polar(problems, spec, centre, on_ellipse, "ellipse")
        ctor = lambda: Ellipse(a, b, rate, start, ccw, centre[0], centre[1])  # noqa: E731
    elif kind == "figure_eight":
        centre = _pair(problems, spec, "center", default=(0.0, 0.0))
        a, b = _number(problems, spec, "a"), _number(problems, spec, "b")
        rate = _number(problems, spec, "rate")
        phase = _angle(problems, spec, "phase", required=False, default=0.0)
        reverse = _flag(problems, spec, "reverse", False)
        ctor = lambda: FigureEight(a, b, rate, phase, reverse, centre[0], centre[1])  # noqa: E731
    else:  # waypoints
        pts = spec.get("points")
        if pts is None:
            problems.append("missing key 'points'")
        elif not isinstance(pts, (list, tuple)) or not all(
            isinstance(p, (list, tuple)) and len(p) == 2 and all(_is_number(x) for x in p) for p in pts
        ):
            problems.append("points must be a list of [x, y] number pairs")
            pts = None
        speed = _number(problems, spec, "speed", required=False)
        duration = _number(problems, spec, "duration", required=False)
        closed = _flag(problems, spec, "closed", False)
        ctor = lambda: Waypoints(tuple(tuple(p) for p in pts), speed, duration, closed)  # noqa: E731
    if problems:
        raise ReferenceSpecError(problems, context=f"{kind} reference")
    try:
        return ctor()
    except ReferenceSpecError:
        raise
    except (TypeError, ValueError) as exc:  # pragma: no cover - defensive
        raise ReferenceSpecError([str(exc)], context=f"{kind} reference") from exc
