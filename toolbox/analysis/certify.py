"""A sound certificate of L_dot <= 0 on a box: branch-and-bound with rigorous interval bounds.

Sampling and local search (:mod:`toolbox.analysis.verify`) are evidence; this module gives a
proof or a refutation per box, never a guess.  The function certified is the *exact* SymPy
L_dot of the derivation with the condition's gains, parameters and switches substituted as
exact rationals (the binary value of each double the toolbox uses), so there is no rounding
in the expression.  It is evaluated in interval arithmetic on pairs (lo, hi) of exact numbers,
every operation rounded outwards through python-flint's ``arb`` (each endpoint computed as a
rigorous ball and replaced by the ball's lower or upper end; sin and cos with their extrema
inside the interval, tanh monotone), so an upper bound is an upper bound of the real-number
function.  (Plain midpoint-radius balls were not enough: their 30-bit radii turn ``[0, w]`` into
``[-1e-9 w, w]``, and a derivative that is exactly 0 on a face then has no sign.)

Bounds on a box ``B`` (:meth:`Certifier.bound`):

* the naive interval extension ``g(B)`` (even powers through |x|, so ``x^2 >= 0``; each
  expression and derivative with its common factors taken out, ``sympy.factor_terms``);
* monotonicity: the partial derivatives are enclosed over ``B`` (symbolic derivatives, the
  same evaluator); every variable whose partial has one sign on ``B`` is fixed at the end where
  ``g`` is largest (exact: the supremum over ``B`` is reached on that face).  This handles the
  variables L_dot is affine in (the disturbance, phi_tilde, the reference accelerations) and
  the robust group ``e_i (taud_i - k_d,i sgn e_i)``, whose partial in ``e_i`` is ``taud_i -
  k_d,i - 2 k4_i e_i < 0`` for ``e_i >= 0`` when ``b_d < k_d,i`` -- the analytic bound of the
  decomposition, found by the evaluator;
* the mean-value form ``g(c) + sum_i G_i(B') (B'_i - c_i)`` on the reduced box ``B'``.

The upper bound is the least of them.  ``e_i sgn(e_i)`` is rewritten ``|e_i|`` and each box
lies in one closed orthant of the variables under ``|.|`` (boxes straddling 0 are split there
first), where ``|e_i| = +-e_i`` and ``g`` is smooth, faces included (sgn(0) = 0 makes
``e_i sgn(e_i)`` equal ``|e_i|`` at 0 too).  A bare ``sgn`` left over is an interval function
whose derivative is unbounded where its argument may be 0 (no monotonicity or mean value then).

Semi-definite L_dot.  Where L_dot is only negative semi-definite (the derived law at d = 0: it
vanishes on ``Z = {e1 = e4 = e5 = 0, sin e3 = 0}`` for every e2, phi_tilde) the claim certified
is ``g = L_dot + alpha * S <= 0`` with ``S`` the sum of the squares the decomposition's terms
are made of (``e1^2 + e4^2 + e5^2 + sin(e3)^2`` for the paper model) and a stated
``alpha >= 0`` (default 1/64); so ``L_dot <= -alpha S``, which is ``L_dot <= 0`` on ``Z`` and
strictly negative off it.  Boxes touching ``Z`` are certified when monotonicity pins them onto
``Z``, where ``g`` evaluates to an exact 0 (0 times anything is an exact 0); otherwise they stay
undecided and are counted as such.  (Measured: the derived law at d = 0 on the default region
is certified completely with 108 leaves, 212 boxes evaluated.)

Outcomes per leaf box of the tree: ``certified`` (upper bound of g <= 0), ``positive`` (lower
bound of L_dot > 0 on the whole box), ``refuted`` (a point of the box -- the centre of the face
monotonicity picked, the centre, or a vertex reached by ascent along the signs of the gradient
-- where the interval of L_dot lies above 0: a counterexample), ``undecided`` (when the box
budget runs out).  Points given from outside (``seeds``: the region check's sampling / IPOPT
worst point) are certified as counterexamples too (``CertifyResult.seeded``): they decide the
thin layers (tanh, b_d > k_d) that the bisection does not reach within a small budget.  The
tree, each leaf's bound and the seeded points are the certificate
(:func:`certificate_document`), which :mod:`toolbox.analysis.certificate_check` re-verifies with
its own code.
"""
from __future__ import annotations

import hashlib
import heapq
import math
import time
from dataclasses import dataclass, field
from fractions import Fraction
from typing import Any, Sequence

__all__ = ["CERT_FORMAT", "Certifier", "CertifyResult", "certificate_document", "condition_problem",
           "certify_condition", "fraction_text"]

CERT_FORMAT = "nhbot-lyapunov-certificate/1"
PREC = 64  # bits of arb's midpoints (the enclosures are rigorous at any precision)


_FLINT: list = []


def _flint():
    if _FLINT:
        return _FLINT[0]
    try:
        import flint  # noqa: PLC0415 - optional dependency (extra "certify")
    except ImportError as exc:  # pragma: no cover - depends on the installation
        from toolbox.errors import UsageError  # noqa: PLC0415

        raise UsageError("verify --certify needs python-flint (pip install 'nhbot[certify]' or "
                         "pip install python-flint)") from exc
    flint.ctx.prec = PREC
    _FLINT.append(flint)
    return flint


def fraction_text(x: Fraction) -> str:
    return str(x.numerator) if x.denominator == 1 else f"{x.numerator}/{x.denominator}"


# --------------------------------------------------------------------------- the interval evaluator


class _Program:
    """A SymPy expression list compiled into straight-line interval operations (shared nodes once)."""

    def __init__(self, exprs: Sequence, variables: Sequence):
        import sympy as sp  # noqa: PLC0415

        self.sp = sp
        self.var_index = {v: i for i, v in enumerate(variables)}
        self.ops: list[tuple] = []
        self.memo: dict = {}
        self.consts: list = []
        self.outputs = [self._node(e) for e in exprs]

    def _emit(self, op) -> int:
        self.ops.append(op)
        return len(self.ops) - 1

    def _node(self, e) -> int:
        if e in self.memo:
            return self.memo[e]
        sp = self.sp
        flint = _flint()
        if e.is_Symbol:
            if e not in self.var_index:
                raise ValueError(f"symbol {e} of the expression is neither a variable nor substituted")
            k = self._emit(("var", self.var_index[e]))
        elif e.is_Rational:
            k = self._emit(("const", point(Fraction(int(e.p), int(e.q)))))
        elif e.is_Float:
            raise ValueError(f"floating-point constant {e} in the expression (substitute exact rationals)")
        elif e is sp.pi:
            pi = flint.arb.pi()
            k = self._emit(("const", (pi.lower(), pi.upper())))
        elif isinstance(e, sp.Add):
            k = self._emit(("add", tuple(self._node(a) for a in e.args)))
        elif isinstance(e, sp.Mul):
            k = self._emit(("mul", tuple(self._node(a) for a in e.args)))
        elif isinstance(e, sp.Pow):
            base, ex = e.args
            if not ex.is_Integer:
                raise ValueError(f"power with a non-integer exponent: {e}")
            k = self._emit(("pow", self._node(base), int(ex)))
        elif isinstance(e, (sp.sin, sp.cos, sp.tanh, sp.Abs, sp.sign, sp.DiracDelta)):
            if isinstance(e, sp.DiracDelta) and len(e.args) != 1:
                raise ValueError(f"derivative of DiracDelta in the expression: {e}")
            k = self._emit((type(e).__name__, self._node(e.args[0])))
        else:
            raise ValueError(f"no interval rule for the node {type(e).__name__}: {e}")
        self.memo[e] = k
        return k

    def __call__(self, x: Sequence) -> list:
        """The outputs' intervals (lo, hi) (exact arbs) for the variables' intervals ``x``."""
        v: list = [None] * len(self.ops)
        for k, op in enumerate(self.ops):
            kind = op[0]
            if kind == "var":
                r = x[op[1]]
            elif kind == "const":
                r = op[1]
            elif kind == "add":
                a = op[1]
                r = v[a[0]]
                for j in a[1:]:
                    r = iadd(r, v[j])
            elif kind == "mul":
                a = op[1]
                r = v[a[0]]
                for j in a[1:]:
                    r = imul(r, v[j])
            else:
                r = UNARY[kind](v[op[1]], *op[2:])
            v[k] = r
        return [v[k] for k in self.outputs]


# Intervals are pairs (lo, hi) of exact arbs (radius 0); every operation rounds outwards through
# arb's rigorous point evaluations (``.lower()``, ``.upper()`` of the resulting ball).

def _arb():
    return (_FLINT[0] if _FLINT else _flint()).arb


def whole():
    arb = _arb()
    return (-arb("inf"), arb("inf"))


def point(x: Fraction):
    fl = _flint()
    b = fl.arb(fl.fmpq(x.numerator, x.denominator))
    return (b.lower(), b.upper())


def interval(a: Fraction, b: Fraction):
    return (point(a)[0], point(b)[1])


def _ok(r):
    return whole() if (r[0].is_nan() or r[1].is_nan()) else r


def iadd(a, b):
    return _ok(((a[0] + b[0]).lower(), (a[1] + b[1]).upper()))


def isub(a, b):
    return _ok(((a[0] - b[1]).lower(), (a[1] - b[0]).upper()))


def imul(a, b):
    if a[0] == a[1] == 0 or b[0] == b[1] == 0:
        z = _arb()(0)
        return (z, z)
    ps = [a[0] * b[0], a[0] * b[1], a[1] * b[0], a[1] * b[1]]
    if any(p.is_nan() for p in ps):
        return whole()
    lo, hi = ps[0].lower(), ps[0].upper()
    for p in ps[1:]:
        lo, hi = lo.min(p.lower()), hi.max(p.upper())
    return (lo, hi)


def _ipow(a, n: int):
    if n == 0:
        one = _arb()(1)
        return (one, one)
    if n < 0:
        lo, hi = _ipow(a, -n)
        if lo <= 0 <= hi or not (lo > 0 or hi < 0):
            return whole()
        return ((1 / hi).lower(), (1 / lo).upper())
    lo, hi = a
    if n % 2 == 1 or lo >= 0:
        return ((lo ** n).lower(), (hi ** n).upper())
    if hi <= 0:
        return ((hi ** n).lower(), (lo ** n).upper())
    m = (-lo).max(hi)
    return (_arb()(0), (m ** n).upper())


def _periodic(a, f, top: float, bottom: float):
    """sin (top at pi/2, bottom at -pi/2) or cos (top at 0, bottom at pi): the endpoint values
    and every extremum the interval may contain (undecided containment counts as contained)."""
    arb = _arb()
    lo, hi = a
    if not (lo.is_finite() and hi.is_finite()) or (hi - lo) > 7:
        return (arb(-1), arb(1))
    fl_, fh = f(lo), f(hi)
    rlo, rhi = fl_.lower().min(fh.lower()), fl_.upper().max(fh.upper())
    pi = arb.pi()
    for phase, value in ((top, 1), (bottom, -1)):
        k0 = math.floor(float(((lo.mid() - phase * pi) / (2 * pi)).mid())) - 1
        for k in range(k0, k0 + 4):
            c = (phase + 2 * k) * pi
            if not (c < lo) and not (c > hi):
                if value == 1:
                    rhi = arb(1)
                else:
                    rlo = arb(-1)
    return (rlo.max(arb(-1)), rhi.min(arb(1)))


def _isin(a):
    return _periodic(a, lambda t: t.sin(), 0.5, -0.5)


def _icos(a):
    return _periodic(a, lambda t: t.cos(), 0.0, 1.0)


def _itanh(a):
    return (a[0].tanh().lower(), a[1].tanh().upper())


def _iabs(a):
    lo, hi = a
    if lo >= 0:
        return a
    if hi <= 0:
        return (-hi, -lo)
    return (_arb()(0), (-lo).max(hi))


def _isign(a):
    arb = _arb()
    lo, hi = a
    if lo > 0:
        return (arb(1), arb(1))
    if hi < 0:
        return (arb(-1), arb(-1))
    return (arb(0) if lo >= 0 else arb(-1), arb(0) if hi <= 0 else arb(1))


def _idelta(a):
    z = _arb()(0)
    return (z, z) if (a[0] > 0 or a[1] < 0) else whole()


UNARY: dict = {"pow": _ipow, "sin": _isin, "cos": _icos, "tanh": _itanh, "Abs": _iabs, "sign": _isign,
         "DiracDelta": _idelta}


# --------------------------------------------------------------------------- the problem


@dataclass
class Problem:
    """``g = f + alpha * S <= 0`` on the box ``lo <= x <= hi`` (exact rationals)."""

    names: tuple[str, ...]
    variables: tuple  # SymPy symbols, in the order of names
    lo: tuple[Fraction, ...]
    hi: tuple[Fraction, ...]
    f: Any  # L_dot with every constant substituted (SymPy)
    squares: Any  # S (SymPy), >= 0
    alpha: Fraction
    label: str = ""
    source: dict = field(default_factory=dict)

    @property
    def g(self):
        import sympy as sp  # noqa: PLC0415

        return self.f + sp.Rational(self.alpha.numerator, self.alpha.denominator) * self.squares


def abs_rewrite(expr, variables):
    """``x * sign(x) -> Abs(x)`` for the variables ``x`` (the robust term's ``e_i sgn(e_i)``)."""
    import sympy as sp  # noqa: PLC0415

    for x in variables:
        if expr.has(sp.sign(x)):
            expr = sp.expand(expr).subs(x * sp.sign(x), sp.Abs(x))
    return expr


def srepr_digest(expr) -> tuple[str, str]:
    import sympy as sp  # noqa: PLC0415

    text = sp.srepr(expr)
    return text, hashlib.sha256(text.encode("utf-8")).hexdigest()


# --------------------------------------------------------------------------- branch and bound


@dataclass
class _Node:
    lo: list
    hi: list
    vol: Fraction
    split: tuple | None = None  # (variable index, point)
    children: tuple = ()
    leaf: dict | None = None
    up: float = math.inf  # the parent's upper bound of g (a priority)


@dataclass
class CertifyResult:
    problem: Problem
    root: _Node
    counts: dict
    volumes: dict
    budget: int
    boxes_evaluated: int
    wall_time_s: float
    counterexample: dict | None
    verdict: str
    seeded: list = field(default_factory=list)  # certified counterexamples at given points (outside the tree)

    @property
    def boxes_per_second(self) -> float:
        return self.boxes_evaluated / self.wall_time_s if self.wall_time_s > 0 else float("nan")

    def summary(self) -> dict:
        return {"label": self.problem.label, "verdict": self.verdict, "leaves": self.counts,
                "volume_fraction": {k: float(v) for k, v in self.volumes.items()},
                "budget": self.budget, "boxes_evaluated": self.boxes_evaluated,
                "alpha": fraction_text(self.problem.alpha),
                "claim": CLAIM, "counterexample": self.counterexample, "seeded_counterexamples": len(self.seeded),
                "wall_time_s": self.wall_time_s, "boxes_per_second": self.boxes_per_second}


CLAIM = ("on every certified box, L_dot + alpha * S <= 0 (S = the sum of the squares the decomposition's terms "
         "are made of), so L_dot <= -alpha S <= 0 there; at every refuted point L_dot > 0; on every positive box "
         "L_dot > 0 throughout")


class Certifier:
    """Branch-and-bound over ``problem``'s box (see the module docstring)."""

    def __init__(self, problem: Problem):
        import sympy as sp  # noqa: PLC0415

        self.flint = _flint()
        self.p = problem
        self.n = len(problem.variables)
        V = list(problem.variables)
        g = abs_rewrite(problem.g, V)
        f = abs_rewrite(problem.f, V)
        self.g_expr, self.f_expr = g, f
        self.abs_vars = sorted({self.p.variables.index(a.args[0]) for a in (g.atoms(sp.Abs) | f.atoms(sp.Abs))
                                if a.args[0] in V})
        bad = [str(a) for a in (g.atoms(sp.Abs) | f.atoms(sp.Abs)) if a.args[0] not in V]
        if bad:
            raise ValueError(f"|.| of an expression that is not a variable: {', '.join(bad)}")
        self._programs: dict = {}
        self.scale = [hi - lo for lo, hi in zip(problem.lo, problem.hi)]

    # -- programs per orthant of the |.| variables
    def _program(self, signs: tuple):
        if signs not in self._programs:
            import sympy as sp  # noqa: PLC0415

            V = list(self.p.variables)
            rep = {sp.Abs(V[i]): s * V[i] for i, s in zip(self.abs_vars, signs)}
            g = sp.expand(self.g_expr.xreplace(rep))
            f = sp.expand(self.f_expr.xreplace(rep))
            ft = sp.factor_terms  # common factors out of sums: sharper enclosures (an identity)
            gg = [ft(g), *[ft(sp.diff(g, x)) for x in V]]
            fg = [ft(f), *[ft(sp.diff(f, x)) for x in V]]
            self._programs[signs] = (_Program(gg, V), _Program(fg[:1], V), _Program(fg, V))
        return self._programs[signs]

    def _signs(self, lo, hi) -> tuple:
        return tuple(1 if lo[i] >= 0 else -1 for i in self.abs_vars)

    def _boxes(self, lo, hi):
        return [interval(a, b) for a, b in zip(lo, hi)]

    def _mean_value(self, g_c, G, lo, hi, c):
        mv = g_c
        for i in range(self.n):
            if lo[i] != hi[i]:
                mv = iadd(mv, imul(G[i], interval(lo[i] - c[i], hi[i] - c[i])))
        return mv

    # -- bounds
    def bound(self, lo, hi) -> dict:
        """Upper bound of g on [lo, hi] (one orthant), with the steps that give it."""
        prog, _, _ = self._program(self._signs(lo, hi))
        out = prog(self._boxes(lo, hi))
        G0 = out[1:]
        best = {"form": "naive", "fix": [], "upper": out[0][1]}
        lo2, hi2 = list(lo), list(hi)
        fix = []
        for i, gi in enumerate(G0):
            if lo2[i] == hi2[i]:
                continue
            if gi[0] >= 0:
                lo2[i] = hi2[i]
                fix.append([i, "hi"])
            elif gi[1] <= 0:
                hi2[i] = lo2[i]
                fix.append([i, "lo"])
        if fix:
            out2 = prog(self._boxes(lo2, hi2))
            G = out2[1:]
            if out2[0][1] < best["upper"]:
                best = {"form": "naive", "fix": fix, "upper": out2[0][1]}
        else:
            G = G0
        c = [(a + b) / 2 for a, b in zip(lo2, hi2)]
        mv = self._mean_value(prog(self._boxes(c, c))[0], G, lo2, hi2, c)
        if mv[1] < best["upper"]:
            best = {"form": "mean-value", "fix": fix, "upper": mv[1]}
        best["grad"] = G0
        best["face"] = (lo2, hi2)
        return best

    def value(self, z):
        """The interval of L_dot (f) at the exact point z."""
        _, fprog, _ = self._program(self._signs(z, z))
        return fprog(self._boxes(z, z))[0]

    def lower_f(self, lo, hi):
        """A lower bound of L_dot (f) on the box: max(naive, mean-value about the centre)."""
        _, fprog, fgrad = self._program(self._signs(lo, hi))
        out = fgrad(self._boxes(lo, hi))
        c = [(a + b) / 2 for a, b in zip(lo, hi)]
        mv = self._mean_value(fprog(self._boxes(c, c))[0], out[1:], lo, hi, c)
        return (out[0][0], "naive") if out[0][0] > mv[0] else (mv[0], "mean-value")

    # -- the search
    def certify_points(self, points) -> list[dict]:
        """The given points (e.g. the sampling / IPOPT worst point of the region check) where L_dot
        is certified > 0: ``[{point, lower}]`` (exact; points outside the box are clipped into it)."""
        out = []
        for pt in points:
            z = [min(max(Fraction(float(t)), a), b) for t, a, b in zip(pt, self.p.lo, self.p.hi)]
            val = self.value(z)
            if val[0] > 0:
                out.append({"point": [fraction_text(t) for t in z], "lower": _exact(val[0])})
        return out

    def run(self, budget: int = 2000, *, exhaustive: bool = False, time_limit: float | None = None,
            seeds=()) -> CertifyResult:
        t0 = time.perf_counter()
        seeded = self.certify_points(seeds)
        lo, hi = list(self.p.lo), list(self.p.hi)
        root = _Node(lo, hi, Fraction(1))
        # two queues over the same open boxes: the largest volume (for the certified volume) and the
        # largest parent upper bound (towards the maximum of g: refutations); popped in turn
        by_vol: list = [(-root.vol, 0, root)]
        by_up: list = [(-math.inf, 0, root)]
        counter = 0
        evaluated = 0
        pops = 0
        open_nodes = 1
        counterexample = None
        while open_nodes:
            if evaluated >= budget or (time_limit is not None and time.perf_counter() - t0 > time_limit):
                break
            heap = by_up if pops % 2 else by_vol
            pops += 1
            while heap[0][2].leaf is not None or heap[0][2].children:
                heapq.heappop(heap)
            node = heapq.heappop(heap)[2]
            open_nodes -= 1
            # split a box straddling 0 in a |.| variable first (no evaluation needed)
            straddle = next((i for i in self.abs_vars if node.lo[i] < 0 < node.hi[i]), None)
            up = node.up
            if straddle is not None:
                kids = self._split(node, straddle, Fraction(0))
            else:
                evaluated += 1
                leaf, j, up = self._decide(node.lo, node.hi, exhaustive)
                if leaf is not None:
                    node.leaf = leaf
                    if leaf["status"] == "refuted" and (counterexample is None or
                                                        Fraction(leaf["lower"]) > Fraction(counterexample["lower"])):
                        counterexample = leaf
                    continue
                kids = self._split(node, j, (node.lo[j] + node.hi[j]) / 2)
            for k in kids:
                counter += 1
                k.up = up
                heapq.heappush(by_vol, (-k.vol, counter, k))
                heapq.heappush(by_up, (-up, counter, k))
                open_nodes += 1
        for node in _leaves(root):
            if node.leaf is None:
                node.leaf = {"status": "undecided"}
        counts = {"certified": 0, "refuted": 0, "positive": 0, "undecided": 0}
        volumes: dict = {}
        for leaf_node in _leaves(root):
            s = leaf_node.leaf["status"]
            counts[s] += 1
            volumes[s] = volumes.get(s, Fraction(0)) + leaf_node.vol
        volumes = {k: volumes.get(k, Fraction(0)) for k in counts}
        if counts["refuted"] or counts["positive"] or seeded:
            verdict = "refuted"
        elif counts["undecided"]:
            verdict = "undecided"
        else:
            verdict = "certified"
        for sd in seeded:
            if counterexample is None or Fraction(sd["lower"]) > Fraction(counterexample["lower"]):
                counterexample = sd
        wall = time.perf_counter() - t0
        return CertifyResult(self.p, root, counts, volumes, budget, evaluated, wall, counterexample, verdict, seeded)

    def _split(self, node: _Node, j: int, x: Fraction):
        a_hi = list(node.hi)
        a_hi[j] = x
        b_lo = list(node.lo)
        b_lo[j] = x
        w = node.hi[j] - node.lo[j]
        left = _Node(list(node.lo), a_hi, node.vol * (x - node.lo[j]) / w)
        right = _Node(b_lo, list(node.hi), node.vol * (node.hi[j] - x) / w)
        node.split = (j, x)
        node.children = (left, right)
        return left, right

    def _candidates(self, lo, hi, lo2, hi2):
        """Points tried as counterexamples: the centre of the face monotonicity picked, the centre,
        then the vertex the gradient of L_dot at the centre points to (L_dot is affine in many
        variables, whose largest values lie at vertices)."""
        c = [(p + q) / 2 for p, q in zip(lo, hi)]
        yield [(p + q) / 2 for p, q in zip(lo2, hi2)]
        yield c
        z = c
        for it in range(3):  # ascent over vertices: each coordinate to the end its partial points to
            _, _, fgrad = self._program(self._signs(z, z))
            G = fgrad(self._boxes(z, z))[1:]
            z = [b if g[0] > 0 else a if g[1] < 0 else (b if it == 0 else t) for a, b, t, g in zip(lo, hi, z, G)]
            yield z

    def _decide(self, lo, hi, exhaustive: bool):
        b = self.bound(lo, hi)
        if b["upper"] <= 0:
            return {"status": "certified", "form": b["form"], "fix": b["fix"], "upper": _exact(b["upper"])}, None, 0.0
        # a counterexample: the centre of the face monotonicity picked, then the centre
        lo2, hi2 = b["face"]
        best_z, best_low = None, None
        for z in self._candidates(lo, hi, lo2, hi2):
            val = self.value(z)
            if val[0] > 0 and (best_low is None or val[0] > best_low):
                best_z, best_low = z, val[0]
        if best_z is not None:
            low, form = self.lower_f(lo, hi)
            if low > 0:
                return {"status": "positive", "form": form, "lower": _exact(low)}, None, 0.0
            if not exhaustive:
                return {"status": "refuted", "point": [fraction_text(t) for t in best_z],
                        "lower": _exact(best_low)}, None, 0.0
        # bisect: the largest mean-value contribution |G_i| w_i, else the widest scaled width
        best: tuple = (-1.0, 0.0)
        j = None
        for i, gi in enumerate(b["grad"]):
            w = hi[i] - lo[i]
            if w == 0:
                continue
            mag = (-gi[0]).max(gi[1])
            s = float(mag.mid()) * float(w) if mag.is_finite() else math.inf
            s = s if s > 0 else 0.0
            key = (s, float(w / self.scale[i]) if self.scale[i] else 0.0)
            if j is None or key > best:
                best, j = key, i
        return None, j, float(b["upper"].mid())


def _exact(x) -> str:
    """An exact arb (a bound: radius 0) as a fraction string."""
    man, exp = x.mid().man_exp()
    man, exp = int(man), int(exp)
    v = Fraction(man) * (Fraction(2) ** exp)
    return fraction_text(v)


def _leaves(node: _Node):
    stack = [node]
    while stack:
        nd = stack.pop()
        if nd.children:
            stack.extend(nd.children)
        else:
            yield nd


# --------------------------------------------------------------------------- the certificate file


def _tree(node: _Node) -> dict:
    if node.children and node.split is not None:
        return {"split": [node.split[0], fraction_text(node.split[1])],
                "children": [_tree(node.children[0]), _tree(node.children[1])]}
    return dict(node.leaf or {"status": "undecided"})


def certificate_document(result: CertifyResult) -> dict:
    """The certificate: the problem (exact box, expressions as srepr + SHA-256) and the box tree."""
    p = result.problem
    g_text, g_hash = srepr_digest(p.g)
    f_text, f_hash = srepr_digest(p.f)
    s_text, s_hash = srepr_digest(p.squares)
    return {
        "format": CERT_FORMAT,
        "label": p.label,
        "claim": CLAIM,
        "variables": list(p.names),
        "box": [[fraction_text(a), fraction_text(b)] for a, b in zip(p.lo, p.hi)],
        "alpha": fraction_text(p.alpha),
        "L_dot": {"srepr": f_text, "sha256": f_hash},
        "squares": {"srepr": s_text, "sha256": s_hash},
        "certified_function": {"srepr": g_text, "sha256": g_hash, "is": "L_dot + alpha * squares"},
        "source": p.source,
        "summary": {k: v for k, v in result.summary().items() if k not in ("wall_time_s", "boxes_per_second")},
        "tree": _tree(result.root),
        "counterexamples": result.seeded,
        "rules": {
            "tree": "a node is a leaf or {split: [variable index, point], children: [lower part, upper part]}; "
                    "the root is the box; a split point lies strictly inside the node's interval",
            "orthants": "x sgn(x) is |x|; |x| of a variable is +-x on a leaf (no leaf straddles 0 in such a variable)",
            "certified": "fix: [[i, 'lo'|'hi'], ...] variables whose partial derivative of the certified function "
                         "has one sign on the leaf, set to the end where the function is largest; then the "
                         "bound by form 'naive' (interval extension) or 'mean-value' (about the centre of the "
                         "fixed box) is an upper bound <= the stated upper <= 0",
            "refuted": "point (exact) inside the leaf, L_dot there >= the stated lower > 0",
            "counterexamples": "points (exact) of the box given to the branch-and-bound (the region check's worst "
                               "point), L_dot there >= the stated lower > 0",
            "positive": "lower bound of L_dot on the leaf by form 'naive' or 'mean-value' >= lower > 0",
        },
    }


def write_certificate(doc: dict) -> bytes:
    import gzip  # noqa: PLC0415
    import json  # noqa: PLC0415

    return gzip.compress(json.dumps(doc, separators=(",", ":")).encode("utf-8"), mtime=0)


# --------------------------------------------------------------------------- a condition of verify


def _rational(x: float):
    import sympy as sp  # noqa: PLC0415

    fr = Fraction(float(x))
    return sp.Rational(fr.numerator, fr.denominator)


def condition_problem(fns, cond, base_region, scenario, *, alpha: Fraction = Fraction(1, 64)) -> Problem:
    """The :class:`Problem` of one region check of ``verify``: L_dot of the derivation with the
    condition's gains, parameters and switches as exact rationals, on the condition's box."""
    import sympy as sp  # noqa: PLC0415

    from derivation import symbols as S  # noqa: PLC0415
    from toolbox.analysis.lyapunov import SWITCH_NAMES  # noqa: PLC0415
    from toolbox.analysis.region import point_names  # noqa: PLC0415
    from toolbox.analysis.verify import _params_with_d  # noqa: PLC0415
    from toolbox.codegen import functions as F  # noqa: PLC0415

    region = cond.region(base_region)
    D = F._derivation(fns.model)
    q = D.quantities
    ctrl = D.control
    Ld = q["L_dot"][0, 0]
    gains = fns.gains_vector(scenario.gains)
    params = _params_with_d(fns, scenario, cond.d)
    sw = cond.switches().as_array()
    values = {**dict(zip(fns.gain_names, gains)), **dict(zip(fns.param_names, params)),
              **dict(zip(SWITCH_NAMES, sw))}
    variables = (*S.e_M, *S.e_c, *ctrl.phi_tilde, S.v_r, S.omega_r, S.vdot_r, S.omegadot_r, *S.tau_d_bar)
    names = point_names(fns.n_weights)
    if tuple(str(v) for v in variables) != tuple(names):  # pragma: no cover - the layout of the point
        raise AssertionError((variables, names))
    free = {str(s): s for s in Ld.free_symbols if s not in set(variables)}
    rep = {free[k]: _rational(v) for k, v in values.items() if k in free}
    missing = sorted(set(free) - {str(k) for k in rep})
    if missing:
        raise ValueError(f"no value for the constants {', '.join(missing)} of L_dot")
    f = sp.expand(Ld.xreplace(rep))
    squares = []
    for t in q["L_dot_terms"]:
        for fac in sp.Mul.make_args(t):
            if (isinstance(fac, sp.Pow) and fac.exp.is_Integer and fac.exp % 2 == 0
                    and fac.base.free_symbols and fac.base.free_symbols <= set(variables)):
                squares.append(fac.base ** 2)
    S_ = sp.Add(*sorted(set(squares), key=sp.default_sort_key)) if squares else sp.Integer(0)
    lo, hi = region.bounds(fns.n_weights)
    return Problem(names=tuple(names), variables=tuple(variables),
                   lo=tuple(Fraction(float(a)) for a in lo), hi=tuple(Fraction(float(b)) for b in hi),
                   f=f, squares=S_, alpha=Fraction(alpha), label=cond.label,
                   source={"model": fns.model, "controller": cond.controller, "condition": cond.to_dict(),
                           "constants": {k: float(v) for k, v in values.items()},
                           "constants_rule": "each double as its exact binary rational",
                           "region": region.to_dict(fns.n_weights)})


def certify_condition(fns, cond, base_region, scenario, *, budget: int = 2000,
                      alpha: Fraction = Fraction(1, 64), time_limit: float | None = None, seeds=()) -> CertifyResult:
    problem = condition_problem(fns, cond, base_region, scenario, alpha=alpha)
    return Certifier(problem).run(budget, time_limit=time_limit, seeds=seeds)


def counterexample_state(fns, cond, scenario, leaf: dict) -> dict:
    """A refuted point as the closed-loop state ``simulate`` can start from (robot at the origin)."""
    import numpy as np  # noqa: PLC0415

    from toolbox.analysis.verify import _closed_loop_state, _params_with_d  # noqa: PLC0415

    z = np.array([float(Fraction(t)) for t in leaf["point"]])
    c = fns.constants(fns.gains_vector(scenario.gains), _params_with_d(fns, scenario, cond.d), cond.switches())
    state = _closed_loop_state(fns, z, c, cond.switches())
    return {"point": leaf["point"], "L_dot_lower_bound": leaf["lower"], "L_dot_generated_function": float(
        fns.at_point(z, c)["L_dot"]), "closed_loop_state": state}


def certificate_name(label: str) -> str:
    """``certificate-<condition>.json.gz`` (the label made file-name safe)."""
    import re  # noqa: PLC0415

    slug = re.sub(r"[^A-Za-z0-9.]+", "-", label).strip("-.").lower() or "condition"
    return f"certificate-{slug}.json.gz"


def certify_run(run, *, budget: int = 2000, alpha: Fraction = Fraction(1, 64), progress=None,
                ultimate: bool = False) -> list[dict]:
    """A certificate per condition of a :class:`~toolbox.analysis.verify.VerifyRun` (the same
    conditions, region and gains as its region checks): ``[{file, data (gzip bytes), summary}]``.
    ``ultimate``: where the decrease is not certified, also the ultimate bound
    (:func:`toolbox.analysis.ultimate.condition_ultimate`, same budget) in ``summary["ultimate"]``."""
    from toolbox.analysis.lyapunov import lyapunov_functions  # noqa: PLC0415
    from toolbox.analysis.verify import default_conditions  # noqa: PLC0415
    from toolbox.model.scenario import load_scenario  # noqa: PLC0415

    say = progress or (lambda msg: None)
    s = run.settings
    fns = lyapunov_functions(s.model)
    gscen = load_scenario(s.gains_scenario)
    conditions = s.conditions or default_conditions(s.epsilon, min(gscen.gains.kd), leftover=run.leftover or None)
    out = []
    for cond in conditions:
        if cond.controller not in s.controllers:
            continue
        say(f"certificate: {cond.controller} / {cond.label}")
        # the worst point of the region check (sampling + IPOPT: its last bits depend on the BLAS kernel
        # under IPOPT's linear solver), rounded to 6 significant digits before it is certified: the
        # certificate (committed, compared byte for byte) must not depend on the CPU, and a rounded point
        # is as good a counterexample (its L_dot > 0 is proven at the exact rational it is)
        seeds = [[float(f"{x:.6g}") for x in c["argmax"]["point"].values()] for c in run.checks
                 if c["controller"] == cond.controller and c["condition"]["label"] == cond.label]
        res = certify_condition(fns, cond, run.region, gscen, budget=budget, alpha=alpha, seeds=seeds)
        summary = res.summary()
        summary["controller"] = cond.controller
        summary["timings_s"] = {"branch_and_bound": summary.pop("wall_time_s"),
                                "boxes_per_second": summary.pop("boxes_per_second")}
        if res.counterexample is not None:
            summary["counterexample"] = counterexample_state(fns, cond, gscen, res.counterexample)
        if ultimate and res.verdict != "certified":
            from toolbox.analysis.ultimate import condition_ultimate  # noqa: PLC0415

            say(f"ultimate bound: {cond.controller} / {cond.label}")
            summary["ultimate"] = condition_ultimate(fns, cond, run.region, gscen, budget=budget).summary()
        name = certificate_name(cond.label)
        summary["file"] = name
        out.append({"file": name, "data": write_certificate(certificate_document(res)), "summary": summary})
    return out
