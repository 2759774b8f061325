"""What a simulation allocates, estimated before anything is allocated, and the refusal.

A run of ``N`` steps has ``N + 1`` rows (the extra row gives the outputs at ``t_N``).
The arrays, 8-byte floats per row (``nu``: the stream width of the layout, ``ny``:
the recorded outputs, ``R``: the runs of a batch, ``G``: the runs in the engine at
once, ``k``: ``record_every``)::

    building the stream   3 sample times + 21 reference values + 5 noise values + nu   (freed after;
                          with k = 1 the results keep the 21 reference values: their ``reference``
                          is a view of the rows at t_k)
    kept for the run      nu (stream U) + 1 (time grid t)
    engine output         G ny; CasADi's engine also pads U (nu) and, for a batch, copies its
                          (block, run, step) output once more (2 G ny)
    divergence scan       G ny / 8 (booleans)
    results (k > 1)       R ny / k + 8 / k (the kept samples of every run, and of t and reference)

The estimate is the sum (an upper bound of the peak).  With ``record_every = 1`` all
``R`` runs are in the engine at once (``G = R``); with ``k > 1`` they run ``threads``
at a time (``G = threads``), each group's full-resolution output freed after its
samples are kept, so a long batch fits in less memory.  The stream and the time grid
are always at full resolution: only fewer steps (a shorter ``T``, a larger ``dt``)
shrink them.
"""
from __future__ import annotations

from dataclasses import dataclass

from toolbox.errors import UsageError
from toolbox.sim.options import MAX_RECORD_EVERY, format_bytes

__all__ = ["MemoryEstimate", "estimate", "check_memory"]

_STREAM_BUILD = 3 + 21 + 5  # times, reference samples, noise (temporaries of the stream)


@dataclass(frozen=True)
class MemoryEstimate:
    """Bytes a run will allocate (see the module docstring), by part."""

    rows: int
    stream_bytes: int
    engine_bytes: int
    result_bytes: int

    @property
    def total(self) -> int:
        return self.stream_bytes + self.engine_bytes + self.result_bytes


def estimate(*, n_steps: int, nu: int, ny: int, runs: int, threads: int, engine: str,
             record_every: int = 1) -> MemoryEstimate:
    """The :class:`MemoryEstimate` of ``runs`` runs of ``n_steps`` steps (see the module docstring)."""
    rows = n_steps + 1
    group = runs if record_every == 1 else min(runs, threads)
    stream = 8 * rows * (_STREAM_BUILD + nu + nu + 1)
    per_row = group * ny * (1 + 1 / 8)
    if engine == "casadi":
        per_row += nu + (2 * group * ny if group > 1 else 0)
    engine_bytes = int(8 * rows * per_row)
    kept = -(-rows // record_every) + 1
    result = 0 if record_every == 1 else 8 * kept * (runs * ny + 8)
    return MemoryEstimate(rows, stream, engine_bytes, result)


def check_memory(*, n_steps: int, dt: float, T: float, nu: int, ny: int, runs: int, threads: int, engine: str,
                 record_every: int, limit: int, limit_source: str) -> MemoryEstimate:
    """The estimate, or a :class:`UsageError` saying what the run needs, the limit, and how to
    proceed (shorter ``T``, larger ``dt``, fewer runs, or the ``record_every`` that fits)."""
    est = estimate(n_steps=n_steps, nu=nu, ny=ny, runs=runs, threads=threads, engine=engine,
                   record_every=record_every)
    if est.total <= limit:
        return est
    what = (f"{runs} run(s) of N = {n_steps} steps (T = {T!r}, dt = {dt!r}) need about {format_bytes(est.total)} "
            f"of memory ({format_bytes(est.stream_bytes)} input stream, {format_bytes(est.engine_bytes)} engine "
            f"output, {format_bytes(est.result_bytes)} kept samples), more than the limit "
            f"{format_bytes(limit)} ({limit_source})")
    ways = ["a shorter T or a larger dt (fewer steps)"]
    if runs > threads:
        ways.append("fewer runs per batch")
    fit = _fitting_record_every(n_steps=n_steps, nu=nu, ny=ny, runs=runs, threads=threads, engine=engine,
                                limit=limit, start=record_every)
    if fit is not None:
        ways.append(f"record_every={fit} (keep every {fit}-th sample; the engine still integrates every step)")
    ways.append("memory_limit=BYTES to allow more")
    raise UsageError(f"{what}; use {', or '.join(ways)}")


def _fitting_record_every(*, n_steps, nu, ny, runs, threads, engine, limit, start) -> int | None:
    """The smallest ``record_every > start`` (doubling, then bisecting) whose estimate fits, or None."""
    def fits(k: int) -> bool:
        return estimate(n_steps=n_steps, nu=nu, ny=ny, runs=runs, threads=threads, engine=engine,
                        record_every=k).total <= limit

    hi = max(2, 2 * start)
    while not fits(hi):
        if hi >= min(MAX_RECORD_EVERY, n_steps + 1):
            return None
        hi = min(2 * hi, MAX_RECORD_EVERY, n_steps + 1)
    lo = start  # does not fit
    while hi - lo > 1:
        mid = (lo + hi) // 2
        if fits(mid):
            hi = mid
        else:
            lo = mid
    return hi
