"""Ultimate bounds where the decrease fails: a certified level c with L_dot < 0 on {L > c} in the box.

Where :mod:`toolbox.analysis.certify` refutes ``L_dot <= 0`` (d != 0, the tanh layer, ...) the
positive set may still be small in L: if ``L_dot < 0`` at every point of the box ``R`` with
``L > c``, and ``c < c_R`` (the least value of L on the faces of R in the *state* coordinates:
the errors e and phi_tilde; the reference and the disturbance are exogenous and assumed to stay
in their boxes), then a run that starts with ``L(0) < c_R`` never leaves ``{L <= max(L(0), c)}``
(so never leaves R) and ends in ``{L <= c}`` (on the compact set ``{c + eps <= L <= L(0)}`` of R,
L_dot has a negative maximum).  With ``L >= k (e1^2 + e2^2)`` on R (checked), the tracking error
is then ultimately at most ``sqrt(c / k)`` metres, and at most ``sqrt(max(L(0), c) / k)`` always.

:func:`ultimate_level` finds c by branch-and-bound in rigorous interval arithmetic (the
evaluator of :mod:`toolbox.analysis.certify`): a leaf is *decreasing* when the upper bound of
L_dot on it is < 0; every other leaf is kept with the upper bound of L on it, and the leaf with
the largest such bound is split next; c is the largest bound left when the budget runs out.
The result states whether ``c < c_R`` (a bound) or not (no bound from this L on this box: e.g.
when L_dot = 0 on {e = 0} for every phi_tilde, c is at least the largest phi_tilde part of L,
which exceeds c_R).  No independent checker exists for this part yet.
"""
from __future__ import annotations

import heapq
import math
import time
from dataclasses import dataclass, replace
from fractions import Fraction
from typing import Sequence

from toolbox.analysis.certify import Certifier, Problem, _exact, _Program, interval, point

__all__ = ["UltimateResult", "ultimate_level"]


@dataclass
class UltimateResult:
    level: Fraction | None  # c (None: every leaf decreasing: c = the least L, reported as such)
    level_region: Fraction  # c_R
    k: Fraction
    radius_m: float | None  # sqrt(c / k) rounded up, when c < c_R
    bound: bool
    leaves: dict
    boxes_evaluated: int
    wall_time_s: float
    obstruction: dict | None = None

    def summary(self) -> dict:
        return {"obstruction": self.obstruction, "level_c": None if self.level is None else float(self.level),
                "level_c_exact_upper": None if self.level is None else str(self.level),
                "level_region_c_R": float(self.level_region), "k": str(self.k),
                "bound": self.bound, "tracking_error_bound_m": self.radius_m,
                "leaves": self.leaves, "boxes_evaluated": self.boxes_evaluated,
                "statement": STATEMENT if self.bound else NO_BOUND,
                "timings_s": {"branch_and_bound": self.wall_time_s}}


STATEMENT = ("L_dot < 0 on {L > c} within the box and c < c_R (the least L on the box's faces in e and phi_tilde): "
             "a run with L(0) < c_R and the reference and disturbance in their boxes keeps L <= max(L(0), c) and ends "
             "in {L <= c}, so ||(e1, e2)|| <= sqrt(c / k) ultimately (L >= k (e1^2 + e2^2) on the box)")
NO_BOUND = ("no bound from this L on this box: the certified level c is not below c_R (the least L on the faces in "
            "e and phi_tilde), so {L <= c} is not known to stay in the box")


def ultimate_level(problem: Problem, L, *, state: Sequence[int], xy: tuple[int, int], k: Fraction,
                   budget: int = 2000) -> UltimateResult:
    """c, c_R and the tracking-error bound for L_dot = ``problem.f`` and the Lyapunov function ``L``
    (SymPy, constants substituted) on ``problem``'s box; ``state``: indices of the state
    coordinates (their faces bound the box), ``xy``: the position errors, ``k``: L >= k (x^2 + y^2)."""
    import sympy as sp  # noqa: PLC0415

    t0 = time.perf_counter()
    cert = Certifier(replace(problem, alpha=Fraction(0), squares=sp.Integer(0)))
    V = list(problem.variables)
    # cos(a) = 1 - 2 sin(a/2)^2 (an identity): (1 - cos e3) becomes a square, its sign visible to intervals
    L = sp.expand(L.replace(sp.cos, lambda a: 1 - 2 * sp.sin(a / 2) ** 2))
    Lp = _Program([L], V)
    x, y = V[xy[0]], V[xy[1]]
    rest = _Program([L - sp.Rational(k.numerator, k.denominator) * (x**2 + y**2)], V)

    def L_range(lo, hi):
        return Lp([interval(a, b) for a, b in zip(lo, hi)])[0]

    lo0, hi0 = list(problem.lo), list(problem.hi)
    box0 = [interval(a, b) for a, b in zip(lo0, hi0)]
    if not rest(box0)[0][0] >= 0:
        raise ValueError(f"L >= {k} (x^2 + y^2) is not shown on the box")
    # c_R: the least L on the faces of the box in the state coordinates (naive lower bounds)
    c_R = None
    for i in state:
        for end in (lo0[i], hi0[i]):
            lo, hi = list(lo0), list(hi0)
            lo[i] = hi[i] = end
            low = L_range(lo, hi)[0]
            c_R = low if c_R is None or low < c_R else c_R
    # branch and bound: split the non-decreasing leaf with the largest upper bound of L
    heap: list = []
    counter = 0
    evaluated = 0
    counts = {"decreasing": 0, "kept": 0}
    stack = [(lo0, hi0)]
    level = None
    while stack or heap:
        if stack:
            lo, hi = stack.pop()
            straddle = next((i for i in cert.abs_vars if lo[i] < 0 < hi[i]), None)
            if straddle is not None:
                a_hi, b_lo = list(hi), list(lo)
                a_hi[straddle] = b_lo[straddle] = Fraction(0)
                stack += [(lo, a_hi), (b_lo, hi)]
                continue
            evaluated += 1
            b = cert.bound(lo, hi)  # alpha = 0: the upper bound of L_dot
            if b["upper"] < 0:
                counts["decreasing"] += 1
                continue
            counter += 1
            up = L_range(lo, hi)[1]
            heapq.heappush(heap, (-float(up.mid()), counter, _exact(up), lo, hi, b["grad"]))
            continue
        if evaluated >= budget:
            break
        _, _, up, lo, hi, grad = heapq.heappop(heap)
        j = _widest_contribution(cert, grad, lo, hi)
        if j is None:  # a point: nothing left to split
            level = Fraction(up)
            heapq.heappush(heap, (-float(level), 0, up, lo, hi, grad))
            break
        m = (lo[j] + hi[j]) / 2
        a_hi, b_lo = list(hi), list(lo)
        a_hi[j] = b_lo[j] = m
        stack += [(lo, a_hi), (b_lo, hi)]
    counts["kept"] = len(heap)
    level = Fraction(heap[0][2]) if heap else None
    in_f = problem.f.free_symbols
    # an obstruction: a point of a kept leaf with L_dot >= 0 shows that no valid c is below L there
    obstruction = None
    for lo, hi in [(lo0, hi0)] + [(h[3], h[4]) for h in sorted(heap, key=lambda h: h[0])[:8]]:
        far = [b if abs(b) >= abs(a) else a for a, b in zip(lo, hi)]  # the vertex farthest from 0
        # far in the variables L_dot does not depend on, nearest to 0 in the others
        mixed = [f_ if V[i] not in in_f else min(max(Fraction(0), a), b) for i, (a, b, f_) in enumerate(zip(lo, hi, far))]
        for z in (mixed, far, [(a + b) / 2 for a, b in zip(lo, hi)]):
            ld = cert.value(z)
            if ld[0] >= 0:
                low = Fraction(_exact(L_range(z, z)[0]))
                if obstruction is None or low > obstruction[0]:
                    obstruction = (low, z, Fraction(_exact(ld[0])))
    c_R_exact = Fraction(_exact(c_R))
    ok = level is None or level < c_R_exact
    radius = None
    if ok and level is not None:
        r = point(level / k)[1].sqrt().upper()
        radius = math.nextafter(float(r.mid()), math.inf)  # rounded up past the float of the exact bound
    out = UltimateResult(level, c_R_exact, k, radius, ok, counts, evaluated, time.perf_counter() - t0)
    if obstruction is not None:
        out.obstruction = {"L": float(obstruction[0]), "L_exact_lower": str(obstruction[0]),
                           "L_dot_lower": str(obstruction[2]),
                           "point": dict(zip(problem.names, (str(t) for t in obstruction[1]))),
                           "no_level_below_c_R": bool(obstruction[0] >= c_R_exact),
                           "meaning": "L_dot >= 0 at this point (certified), so no level c below its L makes "
                                      "L_dot < 0 on {L > c}" + ("; its L is >= c_R: no ultimate bound from this L "
                                                                "on this box exists" if obstruction[0] >= c_R_exact
                                                                else "")}
    return out


def _widest_contribution(cert: Certifier, grad, lo, hi):
    best, j = None, None
    for i, gi in enumerate(grad):
        w = hi[i] - lo[i]
        if w == 0:
            continue
        mag = (-gi[0]).max(gi[1])
        s = float(mag.mid()) * float(w) if mag.is_finite() else float("inf")
        key = (s, float(w / cert.scale[i]) if cert.scale[i] else 0.0)
        if best is None or key > best:
            best, j = key, i
    return j


def condition_ultimate(fns, cond, base_region, scenario, *, budget: int = 2000) -> UltimateResult:
    """:func:`ultimate_level` for a region check of ``verify`` (its L_dot, box and L; k = k1)."""
    from toolbox.analysis.certify import _rational, condition_problem  # noqa: PLC0415
    from toolbox.codegen import functions as F  # noqa: PLC0415

    problem = condition_problem(fns, cond, base_region, scenario)
    L = F._derivation(fns.model).quantities["L"][0, 0]
    consts = problem.source["constants"]
    free = {str(s): s for s in L.free_symbols if s not in set(problem.variables)}
    missing = sorted(n for n in free if n not in consts)
    if missing:
        raise ValueError(f"no value for the constants {', '.join(missing)} of L")
    L = L.xreplace({free[n]: _rational(consts[n]) for n in free})
    k = Fraction(float(consts["k1"]))
    state = [i for i, n in enumerate(problem.names) if n.startswith(("e", "phitilde_"))]
    return ultimate_level(problem, L, state=state, xy=(0, 1), k=k, budget=budget)
