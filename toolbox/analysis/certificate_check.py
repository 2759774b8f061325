"""The independent checker of a certificate of :mod:`toolbox.analysis.certify` (``verify --check-certificate``).

It reads the certificate (gzip JSON), and re-verifies it with its own code, none of the
branch-and-bound's: its own interval evaluator (a recursive walk over the SymPy tree; arb for
the rigorous rounding of each endpoint), its own derivatives (SymPy ``diff``) and its own walk
of the box tree.  What is checked:

* (``bind``, the default) L_dot is the derivation's L_dot for the certificate's source (the model
  and the constants, each double as its exact binary rational), rebuilt here;
* the three expressions (L_dot, the squares S, the certified function g) are the SymPy
  ``srepr`` texts whose SHA-256 the file states, with only the box's variables free, and
  ``g - (L_dot + alpha S)`` expands to 0 with ``alpha >= 0`` (so ``g <= 0`` gives ``L_dot <= 0``);
* the tree covers the box exactly: every split point lies strictly inside its node's interval
  and every node is a leaf or has exactly two children (the halves), so the leaves tile the box;
* every stated counterexample outside the tree (``counterexamples``: the region check's worst
  point) lies in the box and L_dot there is > 0 (agreeing with the stated lower bound);
* every certified leaf: each stated monotonicity step (the partial derivative of g has the
  stated sign on the leaf) and then the stated bound form give an upper bound <= 0 which agrees
  with the stated upper (relative 1e-9); a refuted leaf's point lies in the leaf and L_dot there
  is > 0 (and agrees with the stated lower bound); a positive leaf's lower bound is > 0;
* the stated counts and volume fractions are those of the tree.

Any failure rejects the certificate (:class:`CertificateError`, a UsageError: exit 2), naming
every problem found (up to 20).
"""
from __future__ import annotations

import gzip
import hashlib
import json
import math
from fractions import Fraction
from pathlib import Path

from toolbox.errors import UsageError

__all__ = ["CertificateError", "check_certificate", "load_certificate"]

FORMAT = "nhbot-lyapunov-certificate/1"
REL_TOL = Fraction(1, 10 ** 9)
MAX_PROBLEMS = 20


class CertificateError(UsageError):
    """A certificate that does not verify."""


def load_certificate(path) -> dict:
    path = Path(path)
    try:
        raw = path.read_bytes()
    except OSError as exc:
        raise CertificateError(f"cannot read the certificate {path}: {exc.strerror or exc}") from exc
    try:
        data = json.loads(gzip.decompress(raw) if raw[:2] == b"\x1f\x8b" else raw)
    except (OSError, EOFError, ValueError) as exc:
        raise CertificateError(f"{path} is not a gzip JSON certificate: {exc}") from exc
    if not isinstance(data, dict) or data.get("format") != FORMAT:
        raise CertificateError(f"{path}: not a certificate of format {FORMAT!r}")
    return data


# --------------------------------------------------------------------------- intervals (lo, hi) of exact arbs


class _I:
    def __init__(self):
        import flint  # noqa: PLC0415 - optional dependency

        flint.ctx.prec = 64
        self.arb, self.fmpq = flint.arb, flint.fmpq
        self.inf = flint.arb("inf")
        self.zero = flint.arb(0)

    def q(self, x: Fraction):
        b = self.arb(self.fmpq(x.numerator, x.denominator))
        return b.lower(), b.upper()

    def box(self, a: Fraction, b: Fraction):
        return self.q(a)[0], self.q(b)[1]

    def full(self):
        return -self.inf, self.inf

    def add(self, x, y):
        lo, hi = (x[0] + y[0]).lower(), (x[1] + y[1]).upper()
        return self.full() if lo.is_nan() or hi.is_nan() else (lo, hi)

    def mul(self, x, y):
        if (x[0] == 0 and x[1] == 0) or (y[0] == 0 and y[1] == 0):
            return self.zero, self.zero
        prods = [a * b for a in x for b in y]
        if any(p.is_nan() for p in prods):
            return self.full()
        lo = min((p.lower() for p in prods), key=lambda t: t.mid())
        hi = max((p.upper() for p in prods), key=lambda t: t.mid())
        return lo, hi

    def power(self, x, n: int):
        one = self.arb(1)
        if n == 0:
            return one, one
        if n < 0:
            lo, hi = self.power(x, -n)
            if not (lo > 0 or hi < 0):
                return self.full()
            return (one / hi).lower(), (one / lo).upper()
        lo, hi = x
        if n % 2 == 1 or lo >= 0:
            return (lo ** n).lower(), (hi ** n).upper()
        if hi <= 0:
            return (hi ** n).lower(), (lo ** n).upper()
        m = hi if hi > -lo else -lo
        return self.zero, (m ** n).upper()

    def trig(self, x, fn, peak: float, trough: float):
        lo, hi = x
        one = self.arb(1)
        if not (lo.is_finite() and hi.is_finite()) or float((hi - lo).mid()) > 6:
            return -one, one
        a, b = fn(lo), fn(hi)
        rlo = a.lower() if a.lower() < b.lower() else b.lower()
        rhi = a.upper() if a.upper() > b.upper() else b.upper()
        pi = self.arb.pi()
        for phase, top in ((peak, True), (trough, False)):
            base = math.floor(float(lo.mid()) / (2 * math.pi) - phase / 2) - 2
            for k in range(base, base + 5):
                c = (phase + 2 * k) * pi
                if not (c < lo) and not (c > hi):  # possibly inside: the extremum counts
                    if top:
                        rhi = one
                    else:
                        rlo = -one
        return (rlo if rlo > -one else -one), (rhi if rhi < one else one)

    def absolute(self, x):
        lo, hi = x
        if lo >= 0:
            return x
        if hi <= 0:
            return -hi, -lo
        return self.zero, (hi if hi > -lo else -lo)

    def sign(self, x):
        lo, hi = x
        one = self.arb(1)
        if lo > 0:
            return one, one
        if hi < 0:
            return -one, -one
        return (self.zero if lo >= 0 else -one), (self.zero if hi <= 0 else one)


def _evaluate(expr, env: dict, I: _I, memo: dict):
    """The interval of ``expr`` for the variables' intervals ``env`` (recursive, memoised)."""
    import sympy as sp  # noqa: PLC0415

    hit = memo.get(expr)
    if hit is not None:
        return hit
    if expr.is_Symbol:
        r = env[expr]
    elif expr.is_Rational:
        r = I.q(Fraction(int(expr.p), int(expr.q)))
    elif isinstance(expr, sp.Add):
        args = [_evaluate(a, env, I, memo) for a in expr.args]
        r = args[0]
        for a in args[1:]:
            r = I.add(r, a)
    elif isinstance(expr, sp.Mul):
        args = [_evaluate(a, env, I, memo) for a in expr.args]
        r = args[0]
        for a in args[1:]:
            r = I.mul(r, a)
    elif isinstance(expr, sp.Pow) and expr.exp.is_Integer:
        r = I.power(_evaluate(expr.base, env, I, memo), int(expr.exp))
    elif isinstance(expr, sp.sin):
        r = I.trig(_evaluate(expr.args[0], env, I, memo), lambda t: t.sin(), 0.5, -0.5)
    elif isinstance(expr, sp.cos):
        r = I.trig(_evaluate(expr.args[0], env, I, memo), lambda t: t.cos(), 0.0, 1.0)
    elif isinstance(expr, sp.tanh):
        a = _evaluate(expr.args[0], env, I, memo)
        r = a[0].tanh().lower(), a[1].tanh().upper()
    elif isinstance(expr, sp.Abs):
        r = I.absolute(_evaluate(expr.args[0], env, I, memo))
    elif isinstance(expr, sp.sign):
        r = I.sign(_evaluate(expr.args[0], env, I, memo))
    elif isinstance(expr, sp.DiracDelta) and len(expr.args) == 1:
        a = _evaluate(expr.args[0], env, I, memo)
        r = (I.zero, I.zero) if (a[0] > 0 or a[1] < 0) else I.full()
    else:
        raise CertificateError(f"the checker has no interval rule for {type(expr).__name__}: {expr}")
    memo[expr] = r
    return r


def _SREPR_NAMES() -> dict:
    import sympy as sp  # noqa: PLC0415

    return {n: getattr(sp, n) for n in ("Add", "Mul", "Pow", "Symbol", "Integer", "Rational", "sin", "cos",
                                        "tanh", "Abs", "sign", "DiracDelta", "Float",
                                        "pi")}


def _exact(x) -> Fraction:
    man, exp = x.mid().man_exp()
    return Fraction(int(man)) * Fraction(2) ** int(exp)


# --------------------------------------------------------------------------- the check


class _Checker:
    def __init__(self, data: dict):
        import sympy as sp  # noqa: PLC0415

        self.sp = sp
        self.problems: list[str] = []
        self.I = _I()
        names = data.get("variables")
        box = data.get("box")
        if not (isinstance(names, list) and isinstance(box, list) and len(names) == len(box) and names):
            raise CertificateError("the certificate's variables and box do not match")
        self.vars = [sp.Symbol(n, real=True) for n in names]
        try:
            self.lo = [Fraction(a) for a, _ in box]
            self.hi = [Fraction(b) for _, b in box]
            self.alpha = Fraction(data["alpha"])
        except (TypeError, ValueError, KeyError) as exc:
            raise CertificateError(f"the box or alpha is not exact rationals: {exc}") from exc
        if any(not a < b for a, b in zip(self.lo, self.hi)) or self.alpha < 0:
            raise CertificateError("the box needs lo < hi in every variable and alpha >= 0")
        exprs = {}
        for key in ("L_dot", "squares", "certified_function"):
            item = data.get(key) or {}
            text = item.get("srepr", "")
            if hashlib.sha256(text.encode("utf-8")).hexdigest() != item.get("sha256"):
                raise CertificateError(f"{key}: the SHA-256 of the expression does not match (tampered)")
            try:  # srepr text, evaluated with no builtins and only these SymPy classes in scope
                e = eval(text, dict(_SREPR_NAMES(), __builtins__={}))  # noqa: S307
            except Exception as exc:  # noqa: BLE001 - any parse failure is a bad certificate
                raise CertificateError(f"{key}: not a SymPy srepr text: {exc}") from exc
            stray = sorted(str(s) for s in e.free_symbols if s not in set(self.vars))
            if stray:
                raise CertificateError(f"{key}: symbols other than the box's variables: {', '.join(stray)}")
            exprs[key] = e
        f, S, g = exprs["L_dot"], exprs["squares"], exprs["certified_function"]
        alpha = sp.Rational(self.alpha.numerator, self.alpha.denominator)
        if sp.expand(g - f - alpha * S) != 0:
            raise CertificateError("the certified function is not L_dot + alpha * squares")
        if S != 0 and not all(isinstance(t, sp.Pow) and t.exp == 2 for t in sp.Add.make_args(S)):
            raise CertificateError("the squares are not a sum of squares")
        self.f_original = f
        self.f, self.g = self._rewrite(f), self._rewrite(g)
        self.abs_vars = {self.vars.index(a.args[0]) for e in (self.f, self.g) for a in e.atoms(sp.Abs)
                         if a.args[0] in self.vars}
        self._forms: dict = {}
        self.counts = {"certified": 0, "refuted": 0, "positive": 0, "undecided": 0}
        self.volumes = {k: Fraction(0) for k in self.counts}

    def _rewrite(self, e):
        sp = self.sp
        e = sp.expand(e)
        for x in self.vars:
            if e.has(sp.sign(x)):
                e = e.subs(x * sp.sign(x), sp.Abs(x))
        return e

    def forms(self, signs: tuple):
        """(g, grad g, f, grad f) on one orthant of the |x| variables."""
        if signs not in self._forms:
            sp = self.sp
            rep = {sp.Abs(self.vars[i]): s * self.vars[i] for i, s in signs}
            out = []
            for e in (self.g, self.f):
                e = sp.expand(e.xreplace(rep))
                out += [sp.factor_terms(e), [sp.factor_terms(sp.diff(e, x)) for x in self.vars]]
            self._forms[signs] = tuple(out)
        return self._forms[signs]

    def _orthant(self, lo, hi, where):
        signs = []
        for i in sorted(self.abs_vars):
            if lo[i] >= 0:
                signs.append((i, 1))
            elif hi[i] <= 0:
                signs.append((i, -1))
            else:
                raise CertificateError(f"{where}: the leaf straddles 0 in {self.vars[i]} (under |.|)")
        return tuple(signs)

    def ev(self, e, lo, hi):
        env = {x: self.I.box(a, b) for x, a, b in zip(self.vars, lo, hi)}
        return _evaluate(e, env, self.I, {})

    def mean_value(self, e, grad, lo, hi):
        c = [(a + b) / 2 for a, b in zip(lo, hi)]
        r = self.ev(e, c, c)
        for i, gi in enumerate(grad):
            if lo[i] != hi[i]:
                r = self.I.add(r, self.I.mul(self.ev(gi, lo, hi), self.I.box(lo[i] - c[i], hi[i] - c[i])))
        return r

    def problem(self, msg: str) -> None:
        self.problems.append(msg)
        if len(self.problems) >= MAX_PROBLEMS:
            raise CertificateError(self.problems + ["(stopped after 20 problems)"])

    @staticmethod
    def _agrees(mine: Fraction, stated: Fraction) -> bool:
        return abs(mine - stated) <= REL_TOL * max(Fraction(1, 10 ** 12), abs(stated), abs(mine))

    def leaf(self, node: dict, lo, hi, vol: Fraction, where: str) -> None:
        status = node.get("status")
        if status not in self.counts:
            self.problem(f"{where}: unknown leaf status {status!r}")
            return
        self.counts[status] += 1
        self.volumes[status] += vol
        if status == "undecided":
            return
        try:
            signs = self._orthant(lo, hi, where)
        except CertificateError as exc:
            self.problem(str(exc.problems[0] if exc.problems else exc))
            return
        g, gg, f, fg = self.forms(signs)
        if status == "certified":
            lo2, hi2 = list(lo), list(hi)
            fixes = node.get("fix", [])
            for i, side in fixes:
                d = self.ev(gg[i], lo, hi)
                if side == "hi" and d[0] >= 0:
                    lo2[i] = hi2[i]
                elif side == "lo" and d[1] <= 0:
                    hi2[i] = lo2[i]
                else:
                    self.problem(f"{where}: the partial of g in {self.vars[i]} does not have the sign that "
                                 f"fixes it at {side}")
                    return
            form = node.get("form")
            if form == "naive":
                up = self.ev(g, lo2, hi2)[1]
            elif form == "mean-value":
                up = self.mean_value(g, gg, lo2, hi2)[1]
            else:
                self.problem(f"{where}: unknown bound form {form!r}")
                return
            mine = _exact(up) if up.is_finite() else Fraction(10 ** 30)
            if mine > 0:
                self.problem(f"{where}: upper bound of g is {float(mine):.6g} > 0 (not certified)")
            elif not self._agrees(mine, Fraction(node.get("upper", "1"))):
                self.problem(f"{where}: the stated upper bound {node.get('upper')} is not the bound "
                             f"{float(mine):.12g} of the stated form")
        elif status == "refuted":
            try:
                z = [Fraction(t) for t in node["point"]]
            except (KeyError, TypeError, ValueError):
                self.problem(f"{where}: a refuted leaf needs an exact point")
                return
            if len(z) != len(lo) or any(not (a <= t <= b) for t, a, b in zip(z, lo, hi)):
                self.problem(f"{where}: the counterexample point is not in its leaf")
                return
            low = _exact(self.ev(f, z, z)[0])
            if not low > 0:
                self.problem(f"{where}: L_dot at the counterexample is not certified > 0")
            elif not self._agrees(low, Fraction(node.get("lower", "0"))):
                self.problem(f"{where}: the stated lower bound {node.get('lower')} at the point is not "
                             f"{float(low):.12g}")
        else:  # positive
            form = node.get("form")
            if form == "naive":
                low_b = self.ev(f, lo, hi)[0]
            elif form == "mean-value":
                low_b = self.mean_value(f, fg, lo, hi)[0]
            else:
                self.problem(f"{where}: unknown bound form {form!r}")
                return
            low = _exact(low_b) if low_b.is_finite() else Fraction(-(10 ** 30))
            if not low > 0 or not self._agrees(low, Fraction(node.get("lower", "0"))):
                self.problem(f"{where}: the lower bound of L_dot on the leaf is {float(low):.6g}, "
                             f"stated {node.get('lower')}")

    def point(self, cx, where: str) -> None:
        """A counterexample outside the tree: an exact point of the box with L_dot > 0."""
        if not isinstance(cx, dict):
            self.problem(f"{where}: not a counterexample")
            return
        try:
            z = [Fraction(t) for t in cx["point"]]
            stated = Fraction(cx["lower"])
        except (KeyError, TypeError, ValueError):
            self.problem(f"{where}: a counterexample needs an exact point and lower bound")
            return
        if len(z) != len(self.lo) or any(not (a <= t <= b) for t, a, b in zip(z, self.lo, self.hi)):
            self.problem(f"{where}: the point is not in the box")
            return
        try:
            signs = self._orthant(z, z, where)
        except CertificateError as exc:
            self.problem(str(exc.problems[0] if exc.problems else exc))
            return
        low = _exact(self.ev(self.forms(signs)[2], z, z)[0])
        if not low > 0 or not self._agrees(low, stated):
            self.problem(f"{where}: L_dot at the point is >= {float(low):.6g}, stated {cx['lower']}")

    def walk(self, tree: dict) -> None:
        stack = [(tree, list(self.lo), list(self.hi), Fraction(1), "root")]
        while stack:
            node, lo, hi, vol, where = stack.pop()
            if not isinstance(node, dict):
                self.problem(f"{where}: not a node")
                continue
            if "split" not in node:
                if "children" in node:
                    self.problem(f"{where}: children without a split")
                    continue
                self.leaf(node, lo, hi, vol, where)
                continue
            kids = node.get("children")
            try:
                j, x = int(node["split"][0]), Fraction(node["split"][1])
            except (TypeError, ValueError, IndexError):
                self.problem(f"{where}: malformed split {node.get('split')!r}")
                continue
            if not (isinstance(kids, list) and len(kids) == 2) or not 0 <= j < len(lo) or not lo[j] < x < hi[j]:
                self.problem(f"{where}: a split needs two children and a point strictly inside its interval")
                continue
            w = hi[j] - lo[j]
            hi_a, lo_b = list(hi), list(lo)
            hi_a[j], lo_b[j] = x, x
            stack.append((kids[1], lo_b, list(hi), vol * (hi[j] - x) / w, f"{where}.1"))
            stack.append((kids[0], list(lo), hi_a, vol * (x - lo[j]) / w, f"{where}.0"))


def derivation_L_dot(source: dict, names):
    """L_dot of the derivation for the certificate's ``source`` (model, constants): the derivation's
    expression with each stated constant as the exact binary rational of its double."""
    import sympy as sp  # noqa: PLC0415

    from toolbox.codegen import functions as F  # noqa: PLC0415

    Ld = F._derivation(source["model"]).quantities["L_dot"][0, 0]
    consts = source.get("constants", {})
    free = {str(s): s for s in Ld.free_symbols if str(s) not in set(names)}
    missing = sorted(n for n in free if n not in consts)
    if missing:
        raise CertificateError(f"the certificate's source gives no value for {', '.join(missing)}")
    rep = {}
    for n, sym in free.items():
        q = Fraction(float(consts[n]))
        rep[sym] = sp.Rational(q.numerator, q.denominator)
    return sp.expand(Ld.xreplace(rep))


def check_certificate(data_or_path, *, bind: bool = True) -> dict:
    """Re-verify a certificate (a path or its loaded dict); returns the verdict and the counts,
    raises :class:`CertificateError` listing the problems when it does not verify.  ``bind``: also
    rebuild L_dot from the derivation for the certificate's source (model and constants) and
    require the certificate's L_dot to be that expression (so the certificate is about the
    toolbox's L_dot, not any function)."""
    data = data_or_path if isinstance(data_or_path, dict) else load_certificate(data_or_path)
    ck = _Checker(data)
    bound_to = None
    source = data.get("source") or {}
    if bind and source.get("model"):
        import sympy as sp  # noqa: PLC0415

        expected = derivation_L_dot(source, [str(v) for v in ck.vars])
        if sp.expand(ck.f_original - expected) != 0:
            raise CertificateError(f"L_dot of the certificate is not the derivation's L_dot of model "
                                   f"{source['model']!r} with the stated constants")
        bound_to = f"the derivation's L_dot of model {source['model']!r} with the stated constants"
    ck.walk(data.get("tree") or {})
    seeded = data.get("counterexamples", [])
    for k, cx in enumerate(seeded if isinstance(seeded, list) else [None]):
        ck.point(cx, f"counterexamples[{k}]")
    stated = data.get("summary", {})
    if stated.get("leaves") != ck.counts:
        ck.problems.append(f"the stated leaf counts {stated.get('leaves')} are not the tree's {ck.counts}")
    if ck.problems:
        raise CertificateError(ck.problems)
    if ck.counts["refuted"] or ck.counts["positive"] or seeded:
        verdict = "refuted"
    elif ck.counts["undecided"]:
        verdict = "undecided"
    else:
        verdict = "certified"
    if stated.get("verdict") != verdict:
        raise CertificateError(f"the stated verdict {stated.get('verdict')!r} is not the tree's {verdict!r}")
    return {"verdict": verdict, "label": data.get("label", ""), "leaves": ck.counts, "bound_to": bound_to,
            "volume_fraction": {k: float(v) for k, v in ck.volumes.items()},
            "variables": [str(v) for v in ck.vars]}
