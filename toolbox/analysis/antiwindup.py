"""The Lyapunov arguments of the learning-law remedies, checked (``verify``: "learning-law remedies").

The remedies (:mod:`toolbox.sim.antiwindup`) change only the weight rate:
``Wdot = Wdot_u + delta`` with ``Wdot_u = sigma_W Gamma Y_c^T e_c`` the derived law.  The only term
of the derivation's ``L_dot`` that contains ``Wdot`` is ``-phi_tilde^T Gamma^-1 Wdot`` (``L ⊃ 1/2
phi_tilde^T Gamma^-1 phi_tilde``, ``phi_tilde = phi - W``), so ``L_dot`` along the modified law is
``L_dot_derived - phi_tilde^T Gamma^-1 delta``.  Two checks:

:func:`projection_check`
    ``delta = Proj(W, Wdot_u) - Wdot_u``.  Symbolically (SymPy, ``p`` generic entries): when the
    operator is active, ``-phi_tilde^T Gamma^-1 delta = (phi_tilde^T W_b)(W_b^T Wdot_u) /
    (W_b^T Gamma W_b)`` (``W_b = W - W_c``) and ``W_b^T Proj = 0`` (the boundary is invariant).
    The sign: active means ``W_b^T Wdot_u > 0`` and ``|W_b| >= W_max``, and by Cauchy-Schwarz
    ``phi_tilde^T W_b <= |W_b| (|phi - W_c| - |W_b|) <= 0`` when ``|phi - W_c| <= W_max``.
    Numerically: the implemented operator (the step's SX :func:`~toolbox.sim.antiwindup.modified_rate`
    and its numpy twin :func:`~toolbox.sim.antiwindup.projection`) on random points on and outside
    the ball, random ``phi`` inside it, random ``Gamma > 0``: the cross term ``-phi_tilde^T
    Gamma^-1 delta`` is never above the tolerance.  With ``phi`` *outside* the ball (the
    assumption broken) the same sampling finds positive cross terms (the check can fail).
:func:`freeze_check`
    ``delta = -Wdot_u`` (learning frozen) is the law with ``sigma_W = 0``: the derivation's
    ``L_dot`` (switches symbolic) is affine in ``sigma_W``, and the left-over while frozen is
    ``L_dot|_{sigma_W=0} - L_dot|_{sigma_W=1} = phi_tilde^T Gamma^-1 Wdot_derived``, checked to be
    ``phi_tilde^T Y_c^T e_c``: linear in ``phi_tilde``, zero at ``e_c = 0``, free of ``W``.  While
    frozen ``phi_tilde`` is constant, so ``|left-over| <= |phi_tilde(t_f)| |Y_c| |e_c|`` against
    ``-e_c^T K4 e_c``: ``e_c`` is ultimately bounded for a bounded reference and the weight part of
    ``L`` cannot grow (the remedy's point); asymptotic tracking is not claimed.

Both return plain data (``ok``, the numbers, the statements).
"""
from __future__ import annotations

import numpy as np

__all__ = ["projection_check", "freeze_check", "remedies_summary", "PROJECTION_STATEMENT", "FREEZE_STATEMENT"]

PROJECTION_STATEMENT = (
    "Wdot = Proj(W, Gamma Y^T e_c) on the ball |W - W_c| <= W_max (Ioannou & Sun, metric Gamma): "
    "L_dot(projected) = L_dot(derived) + (phi~^T W_b)(W_b^T Wdot_u)/(W_b^T Gamma W_b) when active, and "
    "phi~^T W_b <= |W_b|(|phi - W_c| - |W_b|) <= 0 for |phi - W_c| <= W_max: the projected L_dot is never "
    "above the derived one, and |W - W_c| <= W_max is invariant.")
FREEZE_STATEMENT = (
    "Wdot = 0 while a wheel torque saturates (learning frozen) is sigma_W = 0: L_dot(frozen) = L_dot(derived) "
    "+ phi~^T Y_c^T e_c; phi~ is constant while frozen, so the left-over is bounded by |phi~(t_f)| |Y_c| |e_c| "
    "against -e_c^T K4 e_c: e_c ultimately bounded for a bounded reference, no growth of the weight part of L "
    "(no asymptotic tracking claimed while the torque cannot follow).")


def _symbolic_projection(p: int) -> dict:
    import sympy as sp

    Wb = sp.Matrix(sp.symbols(f"wb1:{p + 1}", real=True))
    u = sp.Matrix(sp.symbols(f"u1:{p + 1}", real=True))
    g = sp.Matrix(sp.symbols(f"g1:{p + 1}", positive=True))
    phit = sp.Matrix(sp.symbols(f"pt1:{p + 1}", real=True))
    Gamma = sp.diag(*g)
    push = (Wb.T * u)[0, 0]
    denom = (Wb.T * Gamma * Wb)[0, 0]
    proj = u - Gamma * Wb * push / denom  # the active branch, as implemented
    delta = proj - u
    cross = -(phit.T * Gamma.inv() * delta)[0, 0]
    identity = sp.simplify(cross - (phit.T * Wb)[0, 0] * push / denom) == 0
    tangent = sp.simplify((Wb.T * proj)[0, 0]) == 0
    return {"cross_term_identity": bool(identity), "boundary_invariant": bool(tangent)}


def _sample(rng, n: int, p: int, *, phi_inside: bool):
    wmax = rng.uniform(0.2, 5.0, n)
    Wc = rng.normal(0.0, 2.0, (n, p))
    d = rng.normal(size=(n, p))
    d /= np.linalg.norm(d, axis=1, keepdims=True)
    W = Wc + d * (wmax * rng.uniform(1.0, 1.5, n))[:, None]
    W[: n // 4] = Wc[: n // 4] + d[: n // 4] * wmax[: n // 4, None]  # exactly on the boundary
    e = rng.normal(size=(n, p))
    e /= np.linalg.norm(e, axis=1, keepdims=True)
    s = rng.uniform(0.0, 1.0, n) if phi_inside else rng.uniform(1.05, 3.0, n)
    phi = Wc + e * (wmax * s)[:, None]
    Gamma = np.exp(rng.uniform(-3.0, 3.0, (n, p)))
    Wdot_u = rng.normal(0.0, 3.0, (n, p))
    return W, Wc, wmax, phi, Gamma, Wdot_u


def _step_rates(W, Wc, wmax, Gamma, Wdot_u) -> np.ndarray:
    """The step's SX operator (projection on, freeze off, no saturation) evaluated row by row."""
    import casadi as ca

    from toolbox.sim import antiwindup as AW

    n, p = W.shape
    w, g, u, c = (ca.SX.sym(k, p) for k in ("W", "Gamma", "Wdot_u", "W_c"))
    m = ca.SX.sym("W_max")
    aw = ca.vertcat(0, 1, m, c)
    f = ca.Function("proj", [w, u, g, c, m], [AW.modified_rate(u, w, ca.SX.zeros(2), ca.inf, aw, g)])
    out = f.map(n)(W.T, Wdot_u.T, Gamma.T, Wc.T, wmax[None, :])
    return np.asarray(out).T


def projection_check(p: int = 3, samples: int = 20_000, seed: int = 0, tol_rel: float = 1e-12) -> dict:
    """The projection's Lyapunov property (module docstring); ``ok`` when the symbolic identities
    hold, no sample with ``phi`` in the ball has a cross term above ``tol_rel * scale`` (``scale``:
    ``|phi_tilde| |Gamma^-1 delta|``), the step's operator equals the numpy one and keeps the
    boundary tangent, and the broken assumption is detected."""
    from toolbox.sim import antiwindup as AW

    rng = np.random.default_rng(seed)
    sym = _symbolic_projection(p)

    def cross_terms(phi_inside: bool):
        W, Wc, wmax, phi, Gamma, Wdot_u = _sample(rng, samples, p, phi_inside=phi_inside)
        P = np.array([AW.projection(W[i], Wdot_u[i], Gamma[i], Wc[i], wmax[i]) for i in range(samples)])
        delta = (P - Wdot_u) / Gamma
        phit = phi - W
        cross = -np.einsum("ij,ij->i", phit, delta)
        scale = np.linalg.norm(phit, axis=1) * np.linalg.norm(delta, axis=1)
        active = np.any(P != Wdot_u, axis=1)
        return W, Wc, wmax, Gamma, Wdot_u, P, cross, scale, active

    W, Wc, wmax, Gamma, Wdot_u, P, cross, scale, active = cross_terms(True)
    worst = float(np.max(cross / np.maximum(scale, 1e-300)))
    violations = int(np.sum(cross > tol_rel * scale))
    step = _step_rates(W, Wc, wmax, Gamma, Wdot_u)
    step_dev = float(np.max(np.abs(step - P) / (1.0 + np.abs(P))))
    Wb = W - Wc
    tangent = float(np.max(np.abs(np.einsum("ij,ij->i", Wb[active], P[active]))
                           / (np.linalg.norm(Wb[active], axis=1) * np.linalg.norm(P[active], axis=1) + 1e-300)))
    *_, cross_out, scale_out, active_out = cross_terms(False)
    detected = int(np.sum(cross_out > tol_rel * scale_out))
    ok = (sym["cross_term_identity"] and sym["boundary_invariant"] and violations == 0 and step_dev <= 1e-12
          and tangent <= 1e-12 and detected > 0 and int(active.sum()) > 0)
    # rounding-level numbers (~1e-15: their digits are NumPy's SIMD path's and the BLAS kernel's, not the
    # check's) are reported as 0.0 below ROUNDING_LEVEL, so that verify.json is the same on every CPU
    worst, step_dev, tangent = (_rounding(x) for x in (worst, step_dev, tangent))
    return {"name": "projection", "ok": bool(ok), "statement": PROJECTION_STATEMENT, "symbolic": sym,
            "samples": samples, "active_samples": int(active.sum()), "violations": violations,
            "worst_relative_cross_term": worst, "tol_rel": tol_rel,
            "step_vs_numpy_max_rel_dev": step_dev, "boundary_tangency_max": tangent,
            "phi_outside_ball": {"samples": samples, "active_samples": int(active_out.sum()),
                                 "positive_cross_terms": detected,
                                 "note": "the assumption |phi - W_c| <= W_max broken: positive cross terms "
                                         "must be found (the check can fail)"}}


#: a relative deviation or tangency at most this is rounding, reported as 0.0 (see projection_check)
ROUNDING_LEVEL = 1e-12


def _rounding(x: float) -> float:
    return 0.0 if abs(x) <= ROUNDING_LEVEL else x


def freeze_check(model: str = "paper") -> dict:
    """The freeze's left-over on the derivation of ``model`` (module docstring); imports SymPy and
    derives the model (memoised per process)."""
    import sympy as sp

    from derivation import symbols as S
    from derivation.calculus import is_zero, subs_matrix
    from toolbox.codegen import functions as F

    D = F._derivation(model)
    c = D.control
    Ldot = c.L_dot
    affine = sp.expand(sp.diff(Ldot, S.sigma_W, 2)) == 0
    leftover = sp.expand(Ldot.subs(S.sigma_W, 0) - Ldot.subs(S.sigma_W, 1))
    law = c.learning_law.subs(S.sigma_W, 1)
    expected = sp.expand((c.phi_tilde.T * c.Gamma.inv() * law)[0, 0])
    matches = is_zero(leftover - expected)
    y = sp.expand(c.Gamma.inv() * law)  # the left-over's coefficient of phi_tilde: Y_c^T e_c
    vc = D.tracking.vc  # Y_c^T e_c in the error coordinates (nu = v_c - e_c), built independently of the law
    yc = subs_matrix(c.Y_c.T * S.e_c, {S.v: vc[0] - S.e4, S.omega: vc[1] - S.e5})
    is_cross = all(is_zero(sp.expand(a - b)) for a, b in zip(y, yc))
    zero_at_ec = all(is_zero(sp.expand(v.subs({S.e4: 0, S.e5: 0}))) for v in y)
    no_W = not (leftover.free_symbols & set(c.W))
    linear_phit = all(sp.expand(sp.diff(leftover, a, b)) == 0 for a in c.phi_tilde for b in c.phi_tilde)
    ok = bool(affine and matches and is_cross and zero_at_ec and no_W and linear_phit)
    return {"name": "freeze", "ok": ok, "statement": FREEZE_STATEMENT, "model": model,
            "L_dot_affine_in_sigma_W": bool(affine), "leftover_is_phi_tilde_Gamma_inv_Wdot": bool(matches),
            "leftover_is_phi_tilde_Y_c_T_e_c": bool(is_cross),
            "leftover_zero_at_e_c_0": bool(zero_at_ec), "leftover_free_of_W": bool(no_W),
            "leftover_linear_in_phi_tilde": bool(linear_phit),
            "leftover": "phi~^T Y_c^T e_c", "leftover_expanded": str(expected)}


def remedies_summary(model: str = "paper", *, samples: int = 20_000, seed: int = 0) -> dict:
    """Both checks (the ``verify`` section); ``ok`` when both hold."""
    checks = [projection_check(samples=samples, seed=seed), freeze_check(model)]
    return {"ok": all(c["ok"] for c in checks), "checks": checks}
