"""Regressor form ``Mbar nudot + Cbar nu = Y(nu, nudot) phi``, extracted automatically,
and the base (identifiable) parameter set.

Extraction: every term of the expanded left-hand side is split into a
*parameter monomial* (the factors made only of physical parameters) and a
*signal* (the rest, including the numeric coefficient).  The distinct
monomials, in a canonical order, form ``phi``; ``Y[i, j]`` collects the signals
of monomial ``j`` in row ``i``.  Linearity in ``phi`` holds by construction and
is verified (``Y`` free of parameters, ``Y phi`` equal to the left-hand side).

Base parameters: each column of ``Y`` is written over the distinct signal
monomials as a column of numbers ``K``; the pivot columns of ``rref(K)`` are
kept, and every other column is a fixed combination of them, so its parameter
is merged into the pivots' (``phi_base = phi_p + sum_j c_pj phi_j``).
"""
from __future__ import annotations

from dataclasses import dataclass

import sympy as sp

from .calculus import is_zero


@dataclass(frozen=True)
class Regressor:
    Y: sp.Matrix
    phi: sp.Matrix
    Y_base: sp.Matrix
    phi_base: sp.Matrix
    merged: tuple  # human-readable notes: which parameters only appear in fixed combinations


def _split_term(term: sp.Expr, params: set) -> tuple[sp.Expr, sp.Expr]:
    coeff, factors = term.as_coeff_mul()
    par, sig = sp.Integer(1), sp.Integer(coeff)
    if not isinstance(coeff, sp.Integer):
        sig = coeff
    for f in factors:
        if f.free_symbols and f.free_symbols <= params:
            par *= f
        else:
            sig *= f
    return par, sig


def _monomial_key(mono: sp.Expr, order: list) -> tuple:
    powers = mono.as_powers_dict()
    degree = sum(abs(p) for p in powers.values() if p.is_number)
    idx = sorted(order.index(s) for s in mono.free_symbols)
    return (degree, idx, sp.srepr(mono))


def extract_regressor(lhs: sp.Matrix, parameters: tuple, signals: tuple) -> Regressor:
    params = set(parameters)
    order = list(parameters)
    columns: dict = {}
    for i, entry in enumerate(lhs):
        for term in sp.Add.make_args(sp.expand(entry)):
            if term == 0:
                continue
            par, sig = _split_term(term, params)
            if par == 1:
                raise ValueError(f"regressor: term {term} of row {i} carries no physical parameter")
            columns.setdefault(par, [sp.Integer(0)] * lhs.rows)
            columns[par][i] += sig
    monomials = sorted(columns, key=lambda mm: _monomial_key(mm, order))
    Y = sp.Matrix(lhs.rows, len(monomials), lambda i, j: columns[monomials[j]][i])
    phi = sp.Matrix(monomials)
    leaked = Y.free_symbols & params
    if leaked:
        raise ValueError(f"regressor: Y still depends on parameters {sorted(map(str, leaked))}")
    if not is_zero(Y * phi - lhs):
        raise ValueError("regressor: Y phi does not reproduce the dynamics")
    Y_base, phi_base, merged = base_parameters(Y, phi, signals)
    return Regressor(Y, phi, Y_base, phi_base, merged)


def base_parameters(Y: sp.Matrix, phi: sp.Matrix, signals: tuple):
    """Merge parameters whose regressor columns are linearly dependent."""
    # every entry of Y as a list of (row, signal monomial, numeric coefficient, column)
    pieces = []
    for i in range(Y.rows):
        for j in range(Y.cols):
            for term in sp.Add.make_args(sp.expand(Y[i, j])):
                if term != 0:
                    c, rest = term.as_coeff_Mul()
                    pieces.append(((i, rest), c, j))
    keys = list(dict.fromkeys(key for key, _, _ in pieces))
    K = sp.zeros(len(keys), Y.cols)
    for key, c, j in pieces:
        K[keys.index(key), j] += c
    rref, pivots = K.rref()
    phi_base = []
    merged = []
    for p_row, p in enumerate(pivots):
        combo = phi[p]
        for j in range(Y.cols):
            if j not in pivots and rref[p_row, j] != 0:
                combo += rref[p_row, j] * phi[j]
        phi_base.append(combo)
    for j in range(Y.cols):
        if j not in pivots:
            coeffs = [(phi[p], rref[r, j]) for r, p in enumerate(pivots) if rref[r, j] != 0]
            how = " + ".join(f"({c})*[{s}]" for s, c in coeffs) or "0"
            merged.append(f"column of {phi[j]} = {how}: {phi[j]} only appears in a fixed combination and is merged")
    Y_base = Y.extract(list(range(Y.rows)), list(pivots))
    phi_base = sp.Matrix(phi_base)
    if not is_zero(Y_base * phi_base - Y * phi):
        raise ValueError("regressor: base parameters do not reproduce Y phi")
    return Y_base, phi_base, tuple(merged)
