"""Elementwise transcendental functions whose results do not depend on the CPU.

NumPy dispatches its float64 ufuncs at import time on the CPU's SIMD features: on a machine with
AVX-512 (``X86_V4``) ``np.sin``, ``np.cos``, ``np.exp``, ``np.log``, ``np.tanh``, ``np.arctan2``,
``np.power`` ... run vectorised kernels (SVML-derived, up to a few ULP from the correctly rounded
value), on an AVX2 machine several of them fall back to the C library, and forcing another path
(``NPY_DISABLE_CPU_FEATURES``) changes ``np.tanh`` even on one machine.  The last bits of a reference
trajectory then depend on the CPU, the simulation integrates them, and a committed report made on an
Intel machine moves in its last digits on an AMD one.

The functions here evaluate the C library's scalar function (``math.sin`` ...) element by element.
glibc's libm has one code path per function for every x86-64 CPU with FMA (its ``ifunc`` picks the
FMA variant on both CPU families), and NumPy's dispatch is not involved, so the same inputs give the
same bits on every machine of the pinned environment.  They cost ~0.1 us per element (``np.frompyfunc``
over ``math``): use them where a result is committed or compared bit for bit (references, sampled
parameters, trajectory post-processing), not in inner loops (those run in generated C, which calls
libm too).  ``sqrt`` and the arithmetic operators are correctly rounded by IEEE 754 on every path and
need nothing here.

Inputs are anything :func:`numpy.asarray` takes; outputs are float64 arrays of the broadcast shape
(a 0-d array for scalar inputs).
"""
from __future__ import annotations

import math

import numpy as np

__all__ = ["sin", "cos", "tan", "tanh", "exp", "log", "arctan2", "hypot"]


def _unary(fn):
    ufunc = np.frompyfunc(fn, 1, 1)

    def apply(x):
        a = np.asarray(x, dtype=float)
        with np.errstate(all="ignore"):  # libm raises the FPU's flags (an overflow in exp), numpy would warn
            return np.asarray(ufunc(a), dtype=float).reshape(a.shape)

    apply.__name__ = fn.__name__
    apply.__doc__ = f"``math.{fn.__name__}`` elementwise (CPU-independent, see module doc)."
    return apply


def _binary(fn, name):
    ufunc = np.frompyfunc(fn, 2, 1)

    def apply(a, b):
        x, y = np.broadcast_arrays(np.asarray(a, dtype=float), np.asarray(b, dtype=float))
        with np.errstate(all="ignore"):
            return np.asarray(ufunc(x, y), dtype=float).reshape(x.shape)

    apply.__name__ = name
    apply.__doc__ = f"``math.{fn.__name__}`` elementwise (CPU-independent, see module doc)."
    return apply


def _safe_exp(x: float) -> float:
    try:
        return math.exp(x)
    except OverflowError:  # numpy's convention: +inf, not an exception
        return math.inf


def _safe_log(x: float) -> float:
    if x > 0 or math.isnan(x):
        return math.log(x)
    return -math.inf if x == 0 else math.nan


def _safe_tan(x: float) -> float:
    return math.tan(x) if math.isfinite(x) else math.nan


def _safe_trig(fn):
    def f(x: float) -> float:
        return fn(x) if math.isfinite(x) else math.nan
    f.__name__ = fn.__name__
    return f


sin = _unary(_safe_trig(math.sin))
cos = _unary(_safe_trig(math.cos))
tan = _unary(_safe_tan)
tan.__name__ = "tan"
tanh = _unary(math.tanh)
exp = _unary(_safe_exp)
exp.__name__ = "exp"
log = _unary(_safe_log)
log.__name__ = "log"
arctan2 = _binary(math.atan2, "arctan2")
hypot = _binary(math.hypot, "hypot")
