"""Performance metrics: small pure functions of a :class:`~toolbox.sim.result.SimulationResult`.

Each function returns a plain Python value (float, bool, list or None) so that
:func:`compute_metrics` is JSON-able as is.

``final_position_error``            ``||(x_r - x, y_r - y)||`` at the last sample
``iae_position``                    integral of that error over the run (trapezoid rule on ``t``)
``max_position_error_after_event``  its maximum over ``t >= event_time`` (None without an event)
``rms_wheel_torque``                ``sqrt(mean_k (tau_r,k^2 + tau_l,k^2) / 2)`` over the steps
``torque_variation_rate``           ``sum (|d tau_r| + |d tau_l|)`` between consecutive steps of the
                                    second half of the run, divided by the time those steps cover
                                    (None when the second half has fewer than two steps: there is
                                    no variation to measure; :func:`undefined_metrics` says so)
``peak_wheel_speed``                ``max_k max(|v_k + R omega_k|, |v_k - R omega_k|) / r`` [rad/s], the
                                    largest spin rate of either wheel of the no-slip robot (``R`` the
                                    half-track, ``r`` the wheel radius of the plant's parameters,
                                    ``settings["plant_params"]``); None when the plant has no ``R``
                                    and ``r`` (a user model without them).  A MuJoCo run has the
                                    *measured* wheel speed under this name instead
                                    (:mod:`toolbox.analysis.contact_metrics`)
``diverged`` / ``diverged_at``      whether / when the run blew up
``weights_final``                   the network weights at the end (``[]`` without weights)

Divergence has one definition, the simulator's (:mod:`toolbox.sim.result`,
:func:`~toolbox.sim.result.divergence_index`): the first sample at which a recorded
value (``q, nu, W, vc``, an extra such as ``L``, or the torque of the step into it) is
not finite.  ``diverged_at`` is the earlier of that sample's time and
``result.diverged_at``; for a result of the simulator both are the same.

Diverged or failed runs.  A run is *complete* when ``success`` is true and it did
not diverge.  For a run that is not complete, every performance metric (the five
numbers and ``weights_final``) is ``None``: a value computed on the part before
the blow-up would not be comparable with complete runs (an early blow-up would
even score a small integral error).  ``diverged`` and ``diverged_at`` are always
defined.  A metric is never a non-finite number: the RMS torque is recomputed with
scaling when the plain sum overflows, and a value beyond the float range is ``None``.
:func:`undefined_metrics` gives the reason of every ``None`` (the CLI prints them).

The argument is checked first: anything but a :class:`~toolbox.sim.result.SimulationResult`
(``None``, a number, a path, a dict) is a :class:`~toolbox.errors.UsageError` naming it.

Two implementations.  The functions below are the definition, in NumPy.  When the
compiled kernel of :mod:`toolbox.analysis.metrics_kernel` is available (a C compiler, or
its verified library in the function cache), :func:`compute_metrics` and the single-metric
functions compute the same numbers in two C passes over the strided columns instead
(about 10x faster: ~60 us against ~0.8 ms for the 20,001 rows of the 20 s line); sums are
compensated there, so the two agree to rounding (1e-13 relative, tested) and decide
divergence and ``None`` identically.  ``compute_metrics(result, backend="numpy")`` forces
the definition.
"""
from __future__ import annotations

import math
from typing import Sequence

import numpy as np

from toolbox.analysis import metrics_kernel
from toolbox.core import checks
from toolbox.errors import UsageError
from toolbox.sim.result import SimulationResult, divergence_index

__all__ = [
    "BACKENDS",
    "METRIC_NAMES",
    "compute_metrics",
    "compute_metrics_batch",
    "diverged",
    "diverged_at",
    "final_position_error",
    "iae_position",
    "is_complete",
    "max_position_error_after_event",
    "peak_wheel_speed",
    "rms_wheel_torque",
    "torque_variation_rate",
    "undefined_metrics",
    "weights_final",
]

METRIC_NAMES = (
    "final_position_error",
    "iae_position",
    "max_position_error_after_event",
    "rms_wheel_torque",
    "torque_variation_rate",
    "peak_wheel_speed",
    "diverged",
    "diverged_at",
    "weights_final",
)

#: ``backend`` of :func:`compute_metrics`: the compiled kernel when available, else NumPy
#: (``"auto"``); the kernel, or an error when it cannot be had (``"c"``); NumPy (``"numpy"``)
BACKENDS = ("auto", "c", "numpy")


def _require_result(result, where: str = "compute_metrics") -> None:
    """A :class:`UsageError` naming ``result`` when it is not a SimulationResult."""
    if not isinstance(result, SimulationResult):
        hint = (" (load a saved run with SimulationResult.from_npz(path))" if isinstance(result, (str, bytes))
                or hasattr(result, "__fspath__") else "")
        raise UsageError(f"{where}: result must be a toolbox.SimulationResult (what toolbox.simulate returns), "
                         f"got {type(result).__name__} {checks.show(result)}{hint}")


def _kernel(backend: str = "auto") -> "metrics_kernel.MetricsKernel | None":
    if backend == "numpy":
        return None
    if not isinstance(backend, str) or backend not in BACKENDS:
        raise UsageError(f"backend must be one of {', '.join(BACKENDS)}, got {checks.show(backend)}")
    k = metrics_kernel.kernel()
    if k is None and backend == "c":
        raise RuntimeError("the compiled metrics kernel is not available here (no compiler and no cached library)")
    return k


def _time_tol(result: SimulationResult) -> float:
    """Tolerance for comparing times with grid points: a billionth of the mean step."""
    span = result.t[-1] - result.t[0]
    return 1e-9 * (span / result.n_steps if result.n_steps else 1.0)


def _recorded(result: SimulationResult) -> list[np.ndarray]:
    """The arrays the divergence rule looks at (non-empty ones)."""
    return [a for a in (result.q, result.nu, result.W, result.vc, result.tau, *result.extras.values()) if a.size]


def _all_finite(result: SimulationResult, kernel=None) -> bool:
    """True when no recorded array of ``result`` holds a non-finite entry; False means "maybe",
    and :func:`divergence_index` decides then.  Every array the divergence rule looks at is
    among these, so True implies ``divergence_index(result) is None``.

    When the arrays are views into one float64 block (the simulator's results), the span of
    memory they cover (:func:`_block`) is checked in one contiguous pass.  NumPy: one sum per
    array (a NaN or an infinity anywhere makes the sum non-finite; a sum can also overflow,
    hence "maybe"); the kernel tests the exponent bits (exact)."""
    block = _block(result)
    arrays = _recorded(result) if block is None else [block]
    if kernel is not None:
        return all(kernel.all_finite(a) for a in arrays)
    with np.errstate(over="ignore", invalid="ignore"):
        return all(math.isfinite(float(np.sum(a))) for a in arrays)


def _block(result: SimulationResult) -> np.ndarray | None:
    """The contiguous stretch of memory that the recorded arrays are views into, as a flat
    float64 array (a superset of their entries: a finite block implies finite arrays), or None
    when they are not views of one C-contiguous float64 array or the stretch is more than twice
    their size (then each array is checked on its own)."""
    arrays = _recorded(result)
    if not arrays:
        return None
    root = _root(arrays[0])
    if (root.dtype != np.float64 or not root.flags.c_contiguous or not root.flags.aligned
            or any(_root(a) is not root for a in arrays[1:])):
        return None
    base = root.__array_interface__["data"][0]
    bounds = [_bounds(a) for a in arrays]
    lo, hi = min(b[0] for b in bounds), max(b[1] for b in bounds)
    if hi - lo > 2 * 8 * sum(a.size for a in arrays) or (lo - base) % 8 or (hi - lo) % 8:
        return None
    start = (lo - base) // 8
    return root.reshape(-1)[start:start + (hi - lo) // 8]


def _bounds(a: np.ndarray) -> tuple[int, int]:
    """``[lo, hi)``: the bytes a non-empty array's entries occupy."""
    lo = hi = a.ctypes.data
    for n, st in zip(a.shape, a.strides):
        if st < 0:
            lo += (n - 1) * st
        else:
            hi += (n - 1) * st
    return lo, hi + a.itemsize


def _root(a) -> np.ndarray:
    """The array that ``a`` is a view of (``a`` itself if it owns its data)."""
    a = np.asarray(a)
    while isinstance(a.base, np.ndarray):
        a = a.base
    return a


def _first_nonfinite_time(result: SimulationResult, kernel=None) -> float | None:
    if _all_finite(result, kernel):
        return None
    k = divergence_index(result)
    return None if k is None else float(result.t[k])


def _finite(value: float) -> float | None:
    return value if math.isfinite(value) else None


def diverged_at(result: SimulationResult) -> float | None:
    """The time the run diverged: the earlier of ``result.diverged_at`` (set by the
    simulator) and the first sample at which a recorded value is not finite (the rule of
    :func:`toolbox.sim.result.divergence_index`: a non-finite torque counts at the end of
    its step), else None."""
    _require_result(result, "diverged_at")
    return _diverged_at(result, _kernel())


def _diverged_at(result: SimulationResult, kernel) -> float | None:
    times = [x for x in (result.diverged_at, _first_nonfinite_time(result, kernel)) if x is not None]
    return float(min(times)) if times else None


def diverged(result: SimulationResult) -> bool:
    """True when the run diverged (see :func:`diverged_at`)."""
    return diverged_at(result) is not None


def is_complete(result: SimulationResult) -> bool:
    """True when ``success`` is set and the run did not diverge: the metrics are defined."""
    _require_result(result, "is_complete")
    return bool(result.success) and not diverged(result)


def final_position_error(result: SimulationResult) -> float | None:
    """``||(x_r - x, y_r - y)||`` at the final time (None for an incomplete run)."""
    if not is_complete(result):
        return None
    return _tracking(result, _kernel())["final_position_error"]


def _final(e: np.ndarray) -> float | None:
    return _finite(float(e[-1]))


def iae_position(result: SimulationResult) -> float | None:
    """Integral of the position error over the run, trapezoid rule on the sample times."""
    if not is_complete(result):
        return None
    return _tracking(result, _kernel())["iae_position"]


def _iae(e: np.ndarray, t: np.ndarray) -> float | None:
    with np.errstate(over="ignore"):
        return _finite(float(np.sum(0.5 * (e[1:] + e[:-1]) * np.diff(t))))


def max_position_error_after_event(result: SimulationResult) -> float | None:
    """Maximum position error over the samples with ``t >= event_time``; None when the
    run has no event (or is incomplete)."""
    if not is_complete(result):
        return None
    return _tracking(result, _kernel())["max_position_error_after_event"]


def _max_after_event(result: SimulationResult, e: np.ndarray) -> float | None:
    t_ev = result.event_time
    if t_ev is None:
        return None
    mask = result.t >= t_ev - _time_tol(result)
    if not mask.any():
        return None
    return _finite(float(e[mask].max()))


def rms_wheel_torque(result: SimulationResult) -> float | None:
    """``sqrt(mean over steps of (tau_r^2 + tau_l^2) / 2)``, the RMS of one wheel torque,
    using the torque acting over each step (None for a run without steps)."""
    if not is_complete(result):
        return None
    return _tracking(result, _kernel())["rms_wheel_torque"]


def _rms(result: SimulationResult) -> float | None:
    if result.n_steps == 0:
        return None
    tau = result.tau
    with np.errstate(over="ignore", invalid="ignore", under="ignore"):
        # sum of all squares in one pass (einsum), / (2 N): the mean over steps of (tau_r^2 + tau_l^2) / 2
        rms = float(math.sqrt(float(np.einsum("ij,ij->", tau, tau)) / (2.0 * tau.shape[0])))
    if not _RMS_TINY <= rms <= _RMS_HUGE:
        rms = _rms_scaled(tau)
    return _finite(rms)


#: outside this range the plain RMS's squares may have over- or underflowed (|tau| > 1e154 or
#: < 1e-154): the scaled form is used instead (and 0.0 stays 0.0)
_RMS_TINY, _RMS_HUGE = 1e-140, 1e140


def _rms_scaled(tau: np.ndarray) -> float:
    """The RMS of :func:`_rms` with the torques scaled by their largest magnitude first."""
    with np.errstate(over="ignore", invalid="ignore"):
        scale = float(np.abs(tau).max())
        if scale == 0.0 or not math.isfinite(scale):
            return scale
        s = tau / scale
        return scale * float(math.sqrt(np.mean((s[:, 0] ** 2 + s[:, 1] ** 2) / 2.0)))


def torque_variation_rate(result: SimulationResult) -> float | None:
    """Total variation of the wheel torques per second over the second half of the run.

    The steps counted are those starting at ``t_k >= t_0 + (t_N - t_0) / 2``; the
    variation is ``sum |tau_r,k+1 - tau_r,k| + |tau_l,k+1 - tau_l,k|`` over
    consecutive counted steps (the jump into the first counted step is not
    included), divided by the time those steps cover, ``t_N - t_first``.
    A measure of chattering: 0 for constant torques; None when fewer than two steps are
    counted (a run of one or two steps).
    """
    if not is_complete(result):
        return None
    return _tracking(result, _kernel())["torque_variation_rate"]


def _counted_steps(result: SimulationResult) -> int:
    """The number of steps :func:`torque_variation_rate` counts (those of the second half)."""
    if result.n_steps == 0:
        return 0
    t = result.t
    return int(np.count_nonzero(t[:-1] >= t[0] + (t[-1] - t[0]) / 2 - _time_tol(result)))


def _variation_rate(result: SimulationResult) -> float | None:
    if result.n_steps == 0:
        return None
    t = result.t
    half = t[0] + (t[-1] - t[0]) / 2
    steps = np.flatnonzero(t[:-1] >= half - _time_tol(result))
    if steps.size < 2:  # no consecutive pair of steps: no variation to measure
        return None
    first, last = int(steps[0]), int(steps[-1])
    # the counted steps are one range on a sorted time grid: a slice (np.diff makes a new
    # contiguous array either way, so the sum runs over the same numbers in the same order)
    tau = result.tau[first:last + 1] if last - first + 1 == steps.size else result.tau[steps]
    with np.errstate(over="ignore", invalid="ignore"):
        variation = float(np.abs(np.diff(tau, axis=0)).sum())
        return _finite(variation / float(t[-1] - t[steps[0]]))


def _wheel_geometry(result: SimulationResult) -> tuple[float, float] | None:
    """``(R, r)`` of the plant that produced ``result`` (``settings["plant_params"]``), or None when
    they are not both finite numbers with ``r > 0`` (a user model without wheel parameters)."""
    params = result.settings.get("plant_params")
    if not isinstance(params, dict):
        return None
    R, r = params.get("R"), params.get("r")
    if isinstance(R, bool) or isinstance(r, bool) or not isinstance(R, (int, float)) \
            or not isinstance(r, (int, float)):
        return None
    R, r = float(R), float(r)
    if not (math.isfinite(R) and math.isfinite(r) and r > 0):
        return None
    return R, r


def peak_wheel_speed(result: SimulationResult) -> float | None:
    """``max over the samples of max(|v + R omega|, |v - R omega|) / r`` [rad/s]: the largest spin
    rate of either wheel of the no-slip robot, from ``result.nu = [v, omega]`` and the plant's
    half-track ``R`` and wheel radius ``r`` (None for an incomplete run, or a plant without ``R``
    and ``r``; :func:`undefined_metrics` says which)."""
    if not is_complete(result):
        return None
    return _peak_wheel_speed(result)


def _peak_wheel_speed(result: SimulationResult) -> float | None:
    geometry = _wheel_geometry(result)
    if geometry is None or result.nu.shape[0] == 0:
        return None
    R, r = geometry
    v, w = result.nu[:, 0], result.nu[:, 1]
    with np.errstate(over="ignore", invalid="ignore"):
        # max(|v + R w|, |v - R w|) = |v| + |R w|: one pass without the two sums' cancellation
        peak = float(np.max(np.abs(v) + abs(R) * np.abs(w))) / r
    return _finite(peak)


def weights_final(result: SimulationResult) -> list[float] | None:
    """The weights at the last sample (``[]`` for a controller without weights)."""
    if not is_complete(result):
        return None
    return [float(w) for w in result.W[-1]]


def _tracking(result: SimulationResult, kernel, block: np.ndarray | None = None) -> dict | None:
    """The five performance metrics of a complete run, from the kernel or (``kernel`` None) NumPy.
    With the kernel and a ``block``, the block's finiteness is checked in the same pass: None
    when it is not all finite."""
    if kernel is None:
        e = result.position_error
        return {"final_position_error": _final(e), "iae_position": _iae(e, result.t),
                "max_position_error_after_event": _max_after_event(result, e),
                "rms_wheel_torque": _rms(result), "torque_variation_rate": _variation_rate(result)}
    t, n = result.t, result.n_steps
    tol = _time_tol(result)
    # the samples from the event on, and the steps of the second half: suffixes of the sorted grid
    # (the masks of _max_after_event and _variation_rate)
    t_ev = result.event_time
    k_event = t.size if t_ev is None else int(np.searchsorted(t, t_ev - tol, side="left"))
    k_first = int(np.searchsorted(t[:-1], t[0] + (t[-1] - t[0]) / 2 - tol, side="left"))
    e_fin, iae, e_max, sumsq, variation, finite = kernel.track(t, result.q, result.reference, result.tau,
                                                               k_event, k_first, block)
    if not finite:
        return None
    rms = None
    if n:
        rms = math.sqrt(sumsq / (2.0 * n))
        if not _RMS_TINY <= rms <= _RMS_HUGE:  # squares that may have over- or underflowed: the scaled form
            rms = _rms_scaled(result.tau)
    rate = None
    if n and k_first < n - 1:  # at least two counted steps (one consecutive pair)
        with np.errstate(over="ignore", invalid="ignore"):
            rate = variation / float(t[-1] - t[k_first])
    return {"final_position_error": _finite(e_fin), "iae_position": _finite(iae),
            "max_position_error_after_event": None if k_event >= t.size else _finite(e_max),
            "rms_wheel_torque": None if rms is None else _finite(rms),
            "torque_variation_rate": None if rate is None else _finite(rate)}


def compute_metrics(result: SimulationResult, *, backend: str = "auto") -> dict:
    """All metrics, keyed by :data:`METRIC_NAMES` (JSON-able: floats or None, bool, list):
    the values of the functions above, with the divergence check and the position error
    computed once for all of them.  ``backend``: one of :data:`BACKENDS` (module doc).
    ``result`` must be a SimulationResult (else a :class:`~toolbox.errors.UsageError`); a contact-physics
    run (plant ``'mujoco'``) also gets its slip metrics (:mod:`toolbox.analysis.contact_metrics`)."""
    _require_result(result)
    from toolbox.analysis.contact_metrics import contact_metrics, has_contact_signals

    if has_contact_signals(result):
        # the measured wheel speed of the contact physics replaces the no-slip one (not computed)
        return {**_compute_metrics(result, backend, wheel_speed=False), **contact_metrics(result)}
    return _compute_metrics(result, backend)


def _compute_metrics(result: SimulationResult, backend: str, wheel_speed: bool = True) -> dict:
    kernel = _kernel(backend)
    if kernel is not None and result.success and result.diverged_at is None:
        # the simulator's results: the block's finiteness and the metrics in one pass
        block = _block(result)
        if block is not None:
            values = _tracking(result, kernel, block)
            if values is not None:
                return {**values, "peak_wheel_speed": _peak_wheel_speed(result) if wheel_speed else None,
                        "diverged": False, "diverged_at": None,
                        "weights_final": [float(w) for w in result.W[-1]]}
    at = _diverged_at(result, kernel)
    if not (bool(result.success) and at is None):
        return {"final_position_error": None, "iae_position": None, "max_position_error_after_event": None,
                "rms_wheel_torque": None, "torque_variation_rate": None, "peak_wheel_speed": None,
                "diverged": at is not None, "diverged_at": at, "weights_final": None}
    return {**_tracking(result, kernel), "peak_wheel_speed": _peak_wheel_speed(result) if wheel_speed else None,
            "diverged": False, "diverged_at": None, "weights_final": [float(w) for w in result.W[-1]]}


def compute_metrics_batch(results: "Sequence[SimulationResult]", *, threads: int = 2,
                          backend: str = "auto") -> list[dict]:
    """:func:`compute_metrics` of each result, in order, on ``threads`` threads (the compiled
    kernel releases the GIL, so the passes over the runs' memory overlap; with NumPy, or one
    result, the results are done one after the other).  The metrics are the same as one by one.

    For the results of a :func:`~toolbox.sim.simulate.simulate_batch` call: a 64-run batch of
    the 20 s line leaves ~130 MB of output, out of the caches by the time the metrics read it;
    reading it is then bound by memory bandwidth, which two threads about double."""
    problems: list[str] = []
    checks.integer("threads", threads, problems, minimum=1)
    if isinstance(results, (str, bytes, SimulationResult)) or not hasattr(results, "__iter__"):
        problems.append(f"compute_metrics_batch: results must be a list of toolbox.SimulationResult, got "
                        f"{type(results).__name__} {checks.show(results)}")
        results = []
    results = list(results)
    problems += [f"compute_metrics_batch: results[{i}] must be a toolbox.SimulationResult, got "
                 f"{type(r).__name__} {checks.show(r)}" for i, r in enumerate(results)
                 if not isinstance(r, SimulationResult)][:10]
    if problems:
        raise UsageError(problems)
    _kernel(backend)  # a bad backend fails here, once, and the kernel is built before the threads start
    if threads == 1 or len(results) < 2 or _kernel(backend) is None:
        return [compute_metrics(r, backend=backend) for r in results]
    from concurrent.futures import ThreadPoolExecutor  # noqa: PLC0415

    with ThreadPoolExecutor(max_workers=min(threads, len(results))) as pool:
        return list(pool.map(lambda r: compute_metrics(r, backend=backend), results))


def undefined_metrics(result: SimulationResult, metrics: dict | None = None) -> dict[str, str]:
    """``{metric: why it is None}`` for each performance metric of :func:`compute_metrics` that
    is None (``metrics``: its output, if already computed), e.g. a torque variation of a run
    whose second half has fewer than two steps.  Empty when every metric is defined."""
    _require_result(result, "undefined_metrics")
    metrics = compute_metrics(result) if metrics is None else metrics
    at = metrics.get("diverged_at")
    if not result.success or at is not None:
        why = f"the run diverged at t = {at:g}" if at is not None else "the run did not succeed"
        return {k: f"{why}: the metrics of an incomplete run are not defined"
                for k in METRIC_NAMES if metrics.get(k) is None and k not in ("diverged", "diverged_at")}
    n = int(result.n_steps)
    reasons = {
        "final_position_error": "not a finite number",
        "iae_position": "not a finite number (beyond the float range)",
        "max_position_error_after_event": ("the scenario has no event (friction step or payload drop)"
                                           if result.event_time is None else "no sample at or after the event"),
        "rms_wheel_torque": "the run has no step" if n == 0 else "beyond the float range",
        "torque_variation_rate": (f"needs at least two steps in the second half of the run (consecutive "
                                  f"torques to compare); the run has {n} step{'s' if n != 1 else ''}"
                                  if _counted_steps(result) < 2 else "beyond the float range"),
        "peak_wheel_speed": ("the plant model has no wheel parameters R (half-track) and r (wheel radius) "
                             "in settings['plant_params'] (a user model without them)"
                             if _wheel_geometry(result) is None else "beyond the float range"),
    }
    from toolbox.analysis.contact_metrics import has_contact_signals  # noqa: PLC0415

    if has_contact_signals(result):  # its peak_wheel_speed is the measured one (contact_metrics)
        del reasons["peak_wheel_speed"]
    return {k: why for k, why in reasons.items() if metrics.get(k) is None}
