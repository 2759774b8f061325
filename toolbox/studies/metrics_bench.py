"""What the trajectory metrics cost beside the simulation they summarise (part of ``bench``).

:func:`metrics_cost` times :func:`toolbox.analysis.metrics.compute_metrics` on fresh results,
side by side with the engine call that made them, in the same loop:

``single``   ``repeats`` times: one :func:`~toolbox.sim.simulate.simulate`, then
             ``compute_metrics`` of its result (the data as the engine left it); the fraction
             is the median metrics time over the median engine call (``settings['timing']['run_s']``).
``batched``  ``repeats`` times: one :func:`~toolbox.sim.simulate.simulate_batch`, then the
             metrics of all its results with :func:`~toolbox.analysis.metrics.compute_metrics_batch`
             on as many threads as the engine had (and, for comparison, ``compute_metrics`` of
             each result one by one); per run, against the batch's engine call divided by its runs.

Each entry also times NumPy, the metrics' definition (``backend="numpy"``), on the same
results, and checks that both give the same metrics (1e-12 relative): a fast number that
disagrees is reported, not hidden.  ``backend`` records which route ``"auto"`` took here
(``"c"``: the compiled kernel of :mod:`toolbox.analysis.metrics_kernel`).
"""
from __future__ import annotations

import math
import statistics
import time
from typing import Any, Callable, Sequence

__all__ = ["metrics_cost", "TARGET_FRACTION"]

#: the issue's bound: metrics below 10 % of the engine time
TARGET_FRACTION = 0.10


def _timed_metrics(results: Sequence, backend: str, threads: int = 1) -> tuple[float, list[dict]]:
    from toolbox.analysis.metrics import compute_metrics, compute_metrics_batch

    t0 = time.perf_counter()
    if threads > 1:
        out = compute_metrics_batch(results, threads=threads, backend=backend)
    else:
        out = [compute_metrics(r, backend=backend) for r in results]
    return time.perf_counter() - t0, out


def _agree(a: dict, b: dict, rtol: float = 1e-12) -> bool:
    for key, x in a.items():
        y = b[key]
        if isinstance(x, float) and isinstance(y, float):
            if not (x == y or abs(x - y) <= rtol * max(abs(x), abs(y))):
                return False
        elif x != y:
            return False
    return True


def _entry(runs: Callable[[], Sequence], repeats: int, threads: int = 1) -> dict:
    engine, auto, loop, numpy, agree, n = [], [], [], [], True, 0
    for _ in range(repeats):
        results = runs()
        n = len(results)
        engine.append(results[0].settings["timing"]["run_s"] / n)
        dt_auto, m_auto = _timed_metrics(results, "auto", threads)
        auto.append(dt_auto / n)
        if threads > 1:  # the same results one by one, for comparison
            dt_loop, m_loop = _timed_metrics(results, "auto")
            loop.append(dt_loop / n)
            agree = agree and m_loop == m_auto
        dt_np, m_np = _timed_metrics(results, "numpy")
        numpy.append(dt_np / n)
        agree = agree and all(_agree(a, b) for a, b in zip(m_auto, m_np))
        del results
    e, a, p = statistics.median(engine), statistics.median(auto), statistics.median(numpy)
    out = {"runs": n, "repeats": repeats, "threads": threads, "engine_seconds_per_run": e,
           "metrics_seconds_per_run": a, "metrics_min_seconds_per_run": min(auto), "numpy_seconds_per_run": p,
           "fraction_of_engine": a / e if e > 0 else math.inf,
           "numpy_fraction_of_engine": p / e if e > 0 else math.inf,
           "speedup_vs_numpy": p / a if a > 0 else math.inf, "agree_with_numpy": agree}
    if loop:
        one_by_one = statistics.median(loop)
        out.update(one_by_one_seconds_per_run=one_by_one,
                   one_by_one_fraction_of_engine=one_by_one / e if e > 0 else math.inf)
    return out


def metrics_cost(single: Callable[[], Any], batch: Callable[[], Sequence], *, repeats: int, threads: int = 2) -> dict:
    """``{"backend", "single", "batched", "target", "measured", "met"}`` (module doc); ``single``
    makes one result, ``batch`` the list of results of one ``simulate_batch`` call (whose metrics
    are taken by :func:`~toolbox.analysis.metrics.compute_metrics_batch` on ``threads`` threads,
    as many as the batch's engine used, and one by one for comparison)."""
    from toolbox.analysis import metrics_kernel

    backend = "c" if metrics_kernel.kernel() is not None else "numpy"
    one = _entry(lambda: [single()], repeats)
    many = _entry(batch, repeats, threads)
    worst = max(one["fraction_of_engine"], many["fraction_of_engine"])
    return {"backend": backend, "single": one, "batched": many, "target": TARGET_FRACTION, "measured": worst,
            "met": worst < TARGET_FRACTION and one["agree_with_numpy"] and many["agree_with_numpy"]}
