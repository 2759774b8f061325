"""Metrics of many runs without their trajectories: ``simulate_metrics(...)``.

``simulate_metrics(*, scenario, controller, variations, threads=None, **options)``
runs ``len(variations)`` variations of ``scenario`` (each a mapping of scenario
overrides, any key: parameters, initial state, gains, friction, the payload drop's
and the friction step's time and size, noise, T...) under ``controller`` and returns, per
run, the metrics of :func:`toolbox.analysis.metrics.compute_metrics` (all but
``weights_final``) as arrays of ``len(variations)``, in the order of ``variations``:

``final_position_error``, ``iae_position``, ``max_position_error_after_event``,
``rms_wheel_torque``, ``torque_variation_rate``   float64, NaN where the metric is None
                                                  (a diverged run, no event, ...)
``diverged``                                      bool
``diverged_at``                                   float64 (``t_k`` of the divergence row), NaN if none
``status``                                        int8: :data:`STATUS_OK` (0) or
                                                  :data:`STATUS_DIVERGED` (1)

``options`` are the :class:`~toolbox.sim.options.SimOptions` keywords of
:func:`toolbox.sim.simulate.simulate_batch` (``overrides`` are applied under every
variation), plus ``cache=`` and ``metrics_engine=`` (below).  ``threads``: default
:data:`~toolbox.sim.options.BATCH_THREADS`.  Bad input raises
:class:`~toolbox.errors.UsageError` naming every problem (of every variation).

Engines (``metrics_engine``)
----------------------------
``'lanes'`` (default with a C compiler)  the campaign engine: the closed-loop step emitted
    lane-wise (:mod:`toolbox.sim.lanes`, 4 runs per AVX2 register, glibc libmvec for
    sin/cos/tanh; its run-constant work in a per-run prologue and divisions by run- or
    step-constants as multiplications by a reciprocal: last bits move, issue 22) in the C
    driver :data:`toolbox.sim.cloop.METRICS_DRIVER_SOURCE`, which
    accumulates the metrics per run while it integrates and stores no trajectory; memory
    grows with the runs (a few hundred bytes of constants and results each), not with the
    steps.  Where the CPU lacks AVX2 (checked at run time) or the lane form cannot be
    compiled, each lane runs the scalar generated step.  Agreement with
    ``compute_metrics`` on the scalar engine's trajectory (tests/test_streaming.py): <=
    1e-12 relative, or <= 1e-13 absolute for the final error (a ~1e-4 m difference of O(1)
    positions: the last bits of libmvec's sin/cos move it by ~1e-15 m).
``'scalar'``  the same driver with the scalar generated step: trajectories bit-identical
    to the C engine's, metrics equal to ``compute_metrics`` to <= 1e-15 relative
    (measured; compensated sums, the same quadrature and divergence rule).
``'reference'``  :func:`~toolbox.sim.simulate.simulate_batch` + ``compute_metrics`` per
    group of variations sharing one input stream (the definition the engines are tested
    against; stores the trajectories of one group at a time).

A controller with ``engine == "solver"`` (the NMPC family: an optimisation per control
period, no law to compile into the step) runs whatever ``metrics_engine`` says, one
variation at a time, through ``simulate_batch`` + ``compute_metrics`` (slow, the same
metrics; ``progress=callable`` is called with 1 after each run).

The runs of one engine call share the time grid, the reference and the noise; event
times (the payload drop, the friction step) are per-run constants of the driver, so
variations of them run together.  Variations are bound and run in blocks of
:data:`BLOCK_RUNS`.  The first variation setting a given set of keys is bound through a
validated scenario copy (``Scenario.with_overrides``, ~0.4-0.7 ms); the next ones setting
the same scalar keys (:data:`FAST_KEYS`: parameters, initial state, gains k1..k3, friction,
the payload, event times) are set into a copy of it, each value checked by its key's rule
(a value that breaks it takes the full route and is reported in the validator's words):
~0.06-0.12 ms per variation, against ~1.5-2 ms of engine time for a 20 s run at 1 ms
steps on 2 cores.
"""
from __future__ import annotations

import math
import threading
from typing import Any, Mapping, Sequence

import numpy as np

from toolbox.core import checks, jsonio
from toolbox.model.scenario_fast import FAST_KEYS
from toolbox.model.scenario_fast import fast_overrides as _fast_scenario
from toolbox.errors import UsageError
from toolbox.sim.options import BATCH_THREADS, MAX_THREADS
from toolbox.sim.steps import c_engine_available

__all__ = ["STREAMING_METRICS", "FLOAT_METRICS", "STATUS_OK", "STATUS_DIVERGED", "simulate_metrics"]

#: the float metrics (NaN where ``compute_metrics`` gives None)
FLOAT_METRICS = ("final_position_error", "iae_position", "max_position_error_after_event", "rms_wheel_torque",
                 "torque_variation_rate")
#: every key of the returned mapping, in order
STREAMING_METRICS = (*FLOAT_METRICS, "diverged", "diverged_at", "status")
STATUS_OK = 0
STATUS_DIVERGED = 1


def _empty(n: int) -> dict[str, np.ndarray]:
    out = {name: np.full(n, np.nan) for name in FLOAT_METRICS}
    out["diverged"] = np.zeros(n, dtype=bool)
    out["diverged_at"] = np.full(n, np.nan)
    out["status"] = np.zeros(n, dtype=np.int8)
    return out


def _check_variations(variations, problems: list[str]) -> list[Mapping[str, Any]]:
    if not isinstance(variations, Sequence) or isinstance(variations, (str, bytes)) or not variations:
        problems.append("variations must be a non-empty list of override mappings "
                        "(an empty dict is the scenario as is)")
        return []
    bad = [i for i, v in enumerate(variations) if not isinstance(v, Mapping)]
    for i in bad[:10]:
        problems.append(f"variation {i}: must be a mapping of scenario overrides, got {checks.show(variations[i])}")
    return list(variations)


def simulate_metrics(*, scenario, controller: str, variations: Sequence[Mapping[str, Any]],
                     threads: int | None = None, **options: Any) -> dict[str, np.ndarray]:
    """Per-run metrics of ``variations`` of ``scenario`` under ``controller``: a dict of arrays
    keyed by :data:`STREAMING_METRICS` (module docstring)."""
    problems: list[str] = []
    variations = _check_variations(variations, problems)
    threads = BATCH_THREADS if threads is None else threads
    threads = checks.integer("threads", threads, problems, minimum=1, maximum=MAX_THREADS) or 1
    if problems:
        raise UsageError(problems)
    engine = options.pop("metrics_engine", None)
    progress = options.pop("progress", None)
    if options.get("plant") == "mujoco":  # contact physics (toolbox.sim.mujoco_plant): one MuJoCo run at a time
        return _mujoco_metrics(scenario=scenario, controller=controller, variations=variations, threads=threads,
                               progress=progress, **options)
    if _engine_of(controller) == "solver":  # NMPC: no compiled law to put in the lanes
        return _per_run_metrics(scenario=scenario, controller=controller, variations=variations,
                                threads=threads, progress=progress, **options)
    if engine == "reference" or not c_engine_available():
        return _reference_metrics(scenario=scenario, controller=controller, variations=variations,
                                  threads=threads, **options)
    if engine not in (None, "lanes", "scalar"):
        raise UsageError([f"metrics_engine must be 'lanes', 'scalar' or 'reference', got {checks.show(engine)}"])
    return _compiled_metrics(scenario, controller, variations, threads, options, lanes=engine != "scalar")


def _engine_of(controller) -> str | None:
    """``Controller.engine`` of a registered controller name (None for anything else: the
    binding reports it)."""
    from toolbox.model.controllers import CONTROLLERS

    ctrl = CONTROLLERS.get(controller) if isinstance(controller, str) else None
    return getattr(ctrl, "engine", None) if ctrl is not None else None


def _per_run_metrics(*, scenario, controller, variations, threads, progress=None, **options
                     ) -> dict[str, np.ndarray]:
    """A controller that the compiled step cannot hold (``engine == "solver"``: NMPC solves an
    optimisation every control period): every variation is validated first (every problem
    raised at once), then run on its own through
    :func:`~toolbox.sim.simulate.simulate_batch` and measured by ``compute_metrics`` (the
    metrics' definition); one trajectory is held at a time.  ``progress(1)`` after each run."""
    from toolbox.analysis.metrics import compute_metrics
    from toolbox.sim import simulate as S

    ctx = _Context(scenario, controller, options)
    _, problems = ctx.bind(variations, 0, len(variations), lambda S_, prep: 0, fast=True)
    problems = ctx.problems + problems
    if problems:
        raise UsageError(list(dict.fromkeys(problems)))
    out = _empty(len(variations))
    for i, var in enumerate(variations):
        (res,) = S.simulate_batch(scenario=scenario, controller=controller, variations=[var], threads=threads,
                                  **options)
        _store(out, i, compute_metrics(res))
        del res
        if progress is not None:
            progress(1)
    return out


def _mujoco_metrics(*, scenario, controller, variations, threads, progress=None, **options) -> dict[str, np.ndarray]:
    """``plant = "mujoco"``: every variation run on its own through
    :func:`~toolbox.sim.simulate.simulate_batch` (which runs the MuJoCo loop) and measured by
    ``compute_metrics``; ``progress(1)`` after each run."""
    from toolbox.analysis.metrics import compute_metrics
    from toolbox.sim import simulate as S

    out = _empty(len(variations))
    for i, var in enumerate(variations):
        (res,) = S.simulate_batch(scenario=scenario, controller=controller, variations=[var], threads=threads,
                                  **options)
        _store(out, i, compute_metrics(res))
        if progress is not None:
            progress(1)
    return out


def _reference_metrics(*, scenario, controller, variations, threads, **options) -> dict[str, np.ndarray]:
    """Group by shared stream, :func:`simulate_batch` + ``compute_metrics`` (the reference)."""
    from toolbox.analysis.metrics import compute_metrics
    from toolbox.sim import simulate as S

    groups = _groups(scenario, controller, variations, options)
    out = _empty(len(variations))
    for idx in groups:
        results = S.simulate_batch(scenario=scenario, controller=controller,
                                   variations=[variations[i] for i in idx], threads=threads, **options)
        for i, res in zip(idx, results):
            _store(out, i, compute_metrics(res))
    return out


def _store(out: dict[str, np.ndarray], i: int, m: Mapping[str, Any]) -> None:
    for name in FLOAT_METRICS:
        v = m[name]
        out[name][i] = math.nan if v is None else float(v)
    out["diverged"][i] = bool(m["diverged"])
    out["diverged_at"][i] = math.nan if m["diverged_at"] is None else float(m["diverged_at"])
    out["status"][i] = STATUS_DIVERGED if m["diverged"] else STATUS_OK


def _groups(scenario, controller, variations, options) -> list[list[int]]:
    """Indices of the variations grouped by what a batch shares (stream and plan), in order
    of first appearance.  Every variation is validated (all problems raised at once)."""
    return [idx for idx, _ in _prepared_groups(scenario, controller, variations, options,
                                               key=lambda S, prep: (S._stream_signature(prep), prep.plan))]


def _shared_signature(S, prep):
    """What the runs of one compiled call share: the stream without the event flags (the
    event rows are per-run constants of the campaign driver) and the plan."""
    s = prep.scenario
    return (s.n_steps, s.dt, jsonio.dumps(s.reference.to_spec(), indent=None, sort_keys=True), s.noise,
            prep.hold_every, prep.plan)


def _prepared_groups(scenario, controller, variations, options, *, key):
    """``[(indices, preps)]``: the variations bound to runs, grouped by ``key(S, prep)``."""
    ctx = _Context(scenario, controller, options)
    groups, problems = ctx.bind(variations, 0, len(variations), key)
    problems = ctx.problems + problems
    if problems:
        raise UsageError(list(dict.fromkeys(problems)))
    return groups


class _Context:
    """The options, controller and base scenario of a call, checked once."""

    def __init__(self, scenario, controller, options):
        from toolbox.sim import simulate as S

        self.S = S
        self.problems: list[str] = []
        given = options.get("options")
        self.sim = S.SimOptions.collect(self.problems, given,
                                        **{k: v for k, v in options.items() if k not in ("options", "cache")})
        self.opts = S._options(controller, self.sim, cache=options.get("cache"), problems=self.problems)
        self.base = S._load(self.problems, scenario)
        self.base_over = dict(S._given_overrides(self.sim, given, options) or {})
        #: per set of variation keys, the first fully bound variation: (prep, group key, variation)
        self.templates: dict[frozenset, tuple[Any, Any, Mapping[str, Any]]] = {}
        # the designed gains of lqr-kinematic depend on the scenario: always the full route
        self.fast_ok = self.opts is not None and self.opts.controller.gain_design != "lqr"

    def bind(self, variations, start: int, stop: int, key, *, fast: bool = False, keyed: bool = False):
        """Variations ``start:stop`` bound to runs and grouped by ``key(S, prep)``, and their
        problems (``variation i: ...``).

        ``fast`` (only for a ``key`` that the scalar keys of :data:`FAST_KEYS` do not change,
        such as :func:`_shared_signature`): a variation setting the same keys as an earlier,
        fully validated one (its *template*), all of them in :data:`FAST_KEYS`, is bound by
        setting its values into a copy of the template's scenario (:func:`_fast_scenario`:
        each value checked by the scenario validator's rule for that key) and then through the
        simulator's own ``_bind``; a value that breaks its rule takes the full route, so its
        problem is reported in the validator's words."""
        S = self.S
        problems: list[str] = []
        keys: dict[Any, tuple[list[int], list]] = {}
        for i in range(start, min(stop, len(variations))):
            mine: list[str] = []
            var = dict(variations[i])
            over = {**self.base_over, **var}
            prep, k = None, None
            tkey = frozenset(var) if fast and self.fast_ok and var and all(isinstance(n, str) for n in var) \
                else None
            tmpl = self.templates.get(tkey) if tkey is not None else None
            if tmpl is not None:
                # keys beyond FAST_KEYS only with the template's very value (a fixed draw such as T)
                same = tmpl[2]
                todo = {n: v for n, v in var.items() if not _same_value(v, same[n])}
                if all(n in FAST_KEYS for n in todo):
                    scn = _fast_scenario(tmpl[0].scenario, todo) if todo else tmpl[0].scenario
                    if scn is not None:
                        prep = S._bind(self.opts, scn, overrides=over, problems=mine)
                        k = tmpl[1]
            if prep is None and not mine:
                scn = S._with_overrides(mine, self.base, over)
                prep = (S._bind(self.opts, scn, overrides=over, problems=mine)
                        if self.opts is not None and scn is not None else None)
                if prep is not None:
                    k = key(S, prep)
                    if tkey is not None and tmpl is None:
                        self.templates[tkey] = (prep, k, var)
            problems.extend(f"variation {i}: {p}" for p in mine)
            if prep is not None:
                entry = keys.setdefault(k, ([], []))
                entry[0].append(i)
                entry[1].append(prep)
        if keyed:  # (group key, indices, preps)
            return [(k, idx, preps) for k, (idx, preps) in keys.items()], problems
        return list(keys.values()), problems


def _same_value(a, b) -> bool:
    """``a`` is ``b``'s value exactly (same type, equal; a NaN is never the same)."""
    return type(a) is type(b) and isinstance(a, (int, float, str, bool)) and a == b




#: variations bound (scenario copies, constants) and run per engine call: memory is bounded by
#: two blocks, whatever the number of variations; the engine call of a block overlaps the
#: binding of the next, so a small block hides the binding (~0.1 ms per run) behind the engine
#: (~1 ms per run of the 20 s line on 2 cores). The results do not depend on it (every run has
#: its own lane; padding lanes repeat a run)
BLOCK_RUNS = 128

#: the input stream of a group signature (_shared_signature), shared by the engine calls of
#: every block and every call in this process (the event flag columns of ``U``, which differ
#: between runs, are not read by the campaign driver: each run's event rows are its constants)
_STREAMS: dict[Any, np.ndarray] = {}
_STREAMS_MAX = 4
_STREAM_BYTES = 8 * 2 ** 20


_STREAMS_LOCK = threading.Lock()


def _shared_stream(S, key, first) -> np.ndarray:
    with _STREAMS_LOCK:
        U = _STREAMS.get(key)
    if U is None:
        U = S._stream(first.scenario, first.hold_every)
        U.setflags(write=False)
        if U.nbytes <= _STREAM_BYTES:  # a long run's stream is not kept beyond its call
            with _STREAMS_LOCK:
                while len(_STREAMS) >= _STREAMS_MAX:
                    _STREAMS.pop(next(iter(_STREAMS)), None)
                _STREAMS[key] = U
    return U


def _compiled_metrics(scenario, controller, variations, threads, options, *, lanes: bool = True
                      ) -> dict[str, np.ndarray]:
    """The campaign engine: blocks of :data:`BLOCK_RUNS` variations; per group of runs of a
    block sharing a stream, one call of the compiled lane driver
    (:func:`toolbox.sim.steps.metrics_function`).  A problem in any variation stops the
    runs, the remaining variations are still checked, and every problem is raised at once.

    The engine call of a block runs in a helper thread (the C call releases the GIL) while
    this thread binds the next block; results do not depend on the timing (each run's
    numbers go to its own rows)."""
    from concurrent.futures import ThreadPoolExecutor

    ctx = _Context(scenario, controller, options)
    problems = list(ctx.problems)
    out = _empty(len(variations))
    pending: list = []
    with ThreadPoolExecutor(max_workers=1, thread_name_prefix="nhbot-campaign") as pool:
        for b0 in range(0, len(variations), BLOCK_RUNS):
            groups, mine = ctx.bind(variations, b0, b0 + BLOCK_RUNS, _shared_signature, fast=True, keyed=True)
            problems += mine
            for f in pending:  # the previous block: at most two blocks are held
                f.result()  # an engine error surfaces here
            pending = []
            if problems:
                continue
            pending += [pool.submit(_run_group, out, idx, preps, threads, lanes, key) for key, idx, preps in groups]
            del groups
        for f in pending:
            f.result()
    if problems:
        raise UsageError(list(dict.fromkeys(problems)))
    return out


def _run_group(out, idx, preps, threads: int, lanes: bool, key=None) -> None:
    from toolbox.sim import simulate as S
    from toolbox.sim.integrator import layout
    from toolbox.sim.steps import metrics_function

    first = preps[0]
    scn = first.scenario
    lay = layout(first.plan, first.options.cinfo, first.options.pinfo)
    lib, _ = metrics_function(first.plan, first.controller, first.cache, lanes=lanes)
    U = S._stream(scn, first.hold_every) if key is None else _shared_stream(S, key, first)
    consts = [S._constants(p, lay) for p in preps]
    X0 = np.stack([x for x, _ in consts])
    C = np.stack([c for _, c in consts])
    N = scn.n_steps
    t = scn.time_grid()
    tol = 1e-9 * ((t[-1] - t[0]) / N if N else 1.0)
    EV = np.array([_event_rows(p.scenario, t, tol) for p in preps], dtype=np.int64).reshape(-1, 3)
    half = t[0] + (t[-1] - t[0]) / 2
    counted = np.flatnonzero(t[:-1] >= half - tol)
    k_half = int(counted[0]) if counted.size else N + 1
    raw = lib.run(X0, C, U, EV, _columns(lay), scn.dt, k_half, threads)
    _finish(out, np.asarray(idx), raw, t, N, k_half, EV[:, 2])


def _event_rows(scn, t: np.ndarray, tol: float) -> tuple[int, int, int]:
    """``(k_payload, k_friction, k_event)`` of one run: the rows from which the payload and
    the friction flags are 1 (``len(t) + 1``: never), and the first row of the maximum
    error after the first event (the rule of
    :func:`toolbox.analysis.metrics.max_position_error_after_event`)."""
    never = t.size + 1
    kp = scn.step_index(scn.payload.time) if scn.payload is not None else never
    fr = scn.friction
    kf = scn.step_index(fr.step.time) if fr is not None and fr.step is not None else never
    events = scn.events
    kev = int(np.searchsorted(t, events[0][0] - tol, side="left")) if events else never
    return kp, kf, kev


def _columns(lay) -> np.ndarray:
    """The driver's ``LAY``: columns of the flags and the reference position in ``u``, of the
    position, the torque and the state's extent in ``y``."""
    from toolbox.sim.integrator import Layout, STREAM_PARTS

    u = Layout._ranges(STREAM_PARTS)
    n_state = lay.y["W"][1]
    if lay.y["q"][0] != 0 or lay.y["nu"][0] != lay.y["q"][1] or lay.y["W"][0] != lay.y["nu"][1]:
        raise RuntimeError("layout: y must start with q, nu, W")  # pragma: no cover - layout invariant
    return np.array([u["s_payload"][0], u["s_friction"][0], u["ref0"][0], u["ref0"][0] + 1,
                     lay.y["q"][0], lay.y["q"][0] + 1, lay.y["tau"][0], n_state], dtype=np.int64)


def _finish(out, idx, raw, t, N, k_half, kev) -> None:
    """The metrics of ``compute_metrics`` from the driver's sums (module doc: None -> NaN)."""
    div = raw[:, 6].astype(np.int64)
    diverged = div >= 0
    ok = ~diverged
    with np.errstate(over="ignore", invalid="ignore", divide="ignore"):
        final = raw[:, 0]
        iae = raw[:, 1]
        emax = np.where(kev <= N, raw[:, 2], np.nan)
        if N > 0:
            rms = np.sqrt(raw[:, 3] / N)
            scaled = 2.0 ** 600 * np.sqrt(raw[:, 4] / N)
            rms = np.where(np.isfinite(rms), rms, scaled)
        else:
            rms = np.full(raw.shape[0], np.nan)
        if k_half < N - 1:  # at least two counted steps (a consecutive pair), as compute_metrics
            rate = raw[:, 5] / float(t[-1] - t[k_half])
        else:
            rate = np.full(raw.shape[0], np.nan)
    for name, val in zip(FLOAT_METRICS, (final, iae, emax, rms, rate)):
        val = np.where(ok & np.isfinite(val), val, np.nan)
        out[name][idx] = val
    out["diverged"][idx] = diverged
    out["diverged_at"][idx] = np.where(diverged, t[np.clip(div, 0, N)], np.nan)
    out["status"][idx] = np.where(diverged, STATUS_DIVERGED, STATUS_OK)
