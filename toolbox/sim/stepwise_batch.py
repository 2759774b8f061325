"""Many step-wise controllers in one call per step: a campaign against a plant of one's own.

::

    ctl = toolbox.make_controller_batch("nn", scenario="circle", variations=[{}, {"params.m": 12.0}, ...],
                                        control_period=0.01)
    ctl.reset()
    tau = ctl.step(t, Q, NU)      # Q: (n, nq) or (n, 3) poses, NU: (n, 2) speeds -> (n, 2) torques

The runs are variations of one scenario as in :func:`toolbox.sim.simulate.simulate_batch` (scenario
overrides on top of the ``overrides`` option: gains, parameters, initial weights, settings of
the law), sharing what one call shares: the controller and its models, the time grid, the
reference, the event times and the control period (a variation that changes them is refused).
Each run is exactly the single controller of :func:`toolbox.sim.stepwise.make_controller` with
its variation: the same compiled law (CasADi ``map`` over the runs of the one compiled
function, ``threads`` at a time), the same constants, the same weight rule element by element,
hence the same commands bit for bit (``tests/test_stepwise.py``).

Divergence is reported as the simulator reports it, not raised (one robot's blow-up does not stop
a campaign): a run whose measurement, weights or command is not finite is marked in
:attr:`BatchController.diverged_at` (the time of its first such step) and its commands are NaN
from then on.  Shapes and times are checked and raise :class:`~toolbox.errors.UsageError`.
The solver-based controllers (NMPC) solve one OCP per robot: use one
:func:`~toolbox.sim.stepwise.make_controller` per robot.
"""
from __future__ import annotations

import math
from typing import Any, Mapping, Sequence

import casadi as ca
import numpy as np

from toolbox.core import checks
from toolbox.errors import UsageError
from toolbox.sim.stepwise import GRID_TOLERANCE, OPTIONS, StepwiseController, law_function

__all__ = ["BatchController", "make_controller_batch"]


def make_controller_batch(controller: str, *, scenario, variations: Sequence[Mapping[str, Any]],
                          model: Any = "paper", threads: int = 1, cache=None, **options: Any) -> "BatchController":
    """``len(variations)`` step-wise controllers of ``controller`` stepped together (module
    docstring); ``options`` as for :func:`~toolbox.sim.stepwise.make_controller`, applied to every
    run; ``threads``: CasADi threads over the runs.  Every problem is named in one
    :class:`~toolbox.errors.UsageError`."""
    from toolbox.sim import simulate as S  # noqa: PLC0415

    problems: list[str] = []
    unknown = sorted(set(options) - set(OPTIONS))
    if unknown:
        problems.append(f"make_controller_batch: option(s) {', '.join(unknown)} do not apply to a step-wise "
                        f"controller (valid: {', '.join(OPTIONS)})")
    if not isinstance(variations, Sequence) or isinstance(variations, (str, bytes)) or not variations:
        problems.append("variations must be a non-empty list of scenario-override mappings "
                        "(an empty dict is the scenario as is)")
        variations = []
    threads = checks.integer("threads", threads, problems, minimum=1, maximum=64) or 1
    kwargs = {k: v for k, v in options.items() if k in OPTIONS}
    kwargs.setdefault("plant_model", model)
    base = dict(kwargs.pop("overrides", None) or {})
    preps = []
    for i, var in enumerate(variations):
        if not isinstance(var, Mapping):
            problems.append(f"variation {i}: must be a mapping of scenario overrides, got {checks.show(var)}")
            continue
        try:
            preps.append(S._prepare(scenario, controller, cache=cache, controller_model=model,
                                    overrides={**base, **dict(var)}, **kwargs))
        except UsageError as exc:
            problems.extend(f"variation {i}: {p}" for p in exc.problems)
    if not problems and preps[0].controller.engine == "solver":
        problems.append(f"controller {preps[0].controller.name!r} solves an optimisation per robot: use one "
                        "make_controller per robot (a batch shares one compiled law)")
    if not problems:
        sig0 = S._stream_signature(preps[0])
        for i, prep in enumerate(preps[1:], 1):
            if S._stream_signature(prep) != sig0 or prep.plan != preps[0].plan:
                problems.append(f"variation {i} changes what the runs share (time grid, reference, event times, "
                                "control period, or the controller's structure)")
    if problems:
        raise UsageError(list(dict.fromkeys(problems)))
    return BatchController(preps, threads, cache)


class BatchController(StepwiseController):
    """``n`` step-wise controllers of one law (use :func:`make_controller_batch`).  Attributes as
    :class:`~toolbox.sim.stepwise.StepwiseController`'s (those of the first run), plus ``n``,
    ``threads``, ``constants`` (``(n, nc)``: each run's), ``W`` (``(n, p)``), ``diverged_at``."""

    def __init__(self, preps, threads: int = 1, cache=None):
        from toolbox.sim import simulate as S  # noqa: PLC0415

        super().__init__(preps[0], cache)
        n = self.n = len(preps)
        self.threads = min(threads, n)
        self.law: ca.Function = law_function(preps[0].plan, preps[0].controller, cache)
        C = np.stack([S._constants(p, self._lay)[1] for p in preps])
        C.setflags(write=False)
        self.constants = C
        self._C = np.array(C)
        nq, p = self.nq, self.n_weights
        self._sl_q, self._sl_nu = slice(0, nq), slice(nq, nq + 2)
        self._sl_W = slice(nq + 2, nq + 2 + p)
        self._sl_ref = slice(nq + 2 + p, nq + 9 + p)
        self._i_pay = nq + 9 + p
        self._M = np.zeros((n, nq + 10 + p))  # column-major (nm x n) as CasADi reads it
        self._W = self._M[:, self._sl_W]
        self._U = np.zeros((n, 2))
        self._Wdot = np.zeros((n, p))
        self._Vc = np.zeros((n, 2))
        fn = self.law.map(n, "thread", self.threads) if self.threads > 1 else self.law.map(n)
        self._fn = fn
        self._buf, self._trigger = fn.buffer()
        self._buf.set_arg(0, self._M.reshape(-1))
        self._buf.set_arg(1, self._C.reshape(-1))
        self._buf.set_res(0, self._U.reshape(-1))
        if p:
            self._buf.set_res(1, self._Wdot.reshape(-1))
        self._buf.set_res(2, self._Vc.reshape(-1))
        self._W0 = np.stack([np.array(pr.settings.W0, dtype=float) for pr in preps]) if p else np.zeros((n, 0))
        self.reset()

    def reset(self, state=None) -> None:
        """Back to the start: every run at its ``W0``, no step yet, nothing diverged."""
        if state is not None:
            raise UsageError("reset: a batch restarts from its initial weights only (no snapshot)")
        self._t: float | None = None
        self._W[:] = self._W0
        self._U[:] = 0.0
        self._Wdot[:] = 0.0
        self._Vc[:] = 0.0
        self.diverged_at = np.full(self.n, np.nan)

    @property
    def state(self):
        """``{"t", "W", "Wdot", "u", "vc", "diverged_at"}`` (copies; ``(n, ...)`` arrays)."""
        return {"t": self._t, "W": self._W.copy(), "Wdot": self._Wdot.copy(), "u": self._U.copy(),
                "vc": self._Vc.copy(), "diverged_at": self.diverged_at.copy()}

    @property
    def W(self) -> np.ndarray:
        return self._W.copy()

    def _advance(self, elapsed: float) -> None:
        dt = self.dt
        n = round(elapsed / dt)
        if n >= 1 and abs(elapsed - n * dt) <= GRID_TOLERANCE * dt:
            h = dt
        else:
            n = max(1, math.ceil(elapsed / dt))
            h = elapsed / n
        hw = h * self._Wdot
        if n <= 8:
            for _ in range(n):
                self._W += hw
        else:
            acc = np.empty((n + 1, *self._W.shape))
            acc[0] = self._W
            acc[1:] = hw
            self._W[:] = np.add.accumulate(acc, axis=0)[-1]

    def step(self, t: float, Q, NU) -> np.ndarray:
        """The ``(n, 2)`` commands at ``t`` for the measured ``Q`` (``(n, nq)``, or ``(n, 3)`` poses)
        and ``NU`` (``(n, 2)``); a run that diverged has NaN commands (see :attr:`diverged_at`)."""
        problems: list[str] = []
        tf = checks.finite_number("t", t, problems)
        if tf is not None and self._t is not None and not tf > self._t:
            problems.append(f"t = {tf!r} must be after the previous step's t = {self._t!r} (reset() to start over)")
        Qa, NUa = _matrix("Q", Q, self.n, (self.nq, 3), problems), _matrix("NU", NU, self.n, (2,), problems)
        if problems or tf is None or Qa is None or NUa is None:
            raise UsageError([f"{self.name} batch step: {p}" for p in problems])
        M = self._M
        if self._t is not None and self.n_weights:
            self._advance(tf - self._t)
        M[:, self._sl_q] = 0.0
        M[:, :Qa.shape[1]] = Qa
        M[:, self._sl_nu] = NUa
        k = self._row(tf)
        M[:, self._sl_ref] = self.reference(tf)
        M[:, self._i_pay] = self._flags(tf, k)[0]
        self._trigger()
        with np.errstate(invalid="ignore"):
            ok = np.isfinite(M).all(axis=1) & np.isfinite(self._U).all(axis=1)
        new = ~ok & np.isnan(self.diverged_at)
        self.diverged_at[new] = tf
        bad = ~np.isnan(self.diverged_at)
        if bad.any():  # a diverged run stays diverged: NaN commands and weights
            self._U[bad] = np.nan
            self._W[bad] = np.nan
            self._Wdot[bad] = np.nan
        self._t = tf
        return self._U.copy()


def _matrix(name: str, value, n: int, widths: tuple[int, ...], problems: list[str]) -> np.ndarray | None:
    widths = tuple(dict.fromkeys(widths))
    try:
        a = np.asarray(value, dtype=float)
    except (TypeError, ValueError):
        problems.append(f"{name} must be an array of numbers, got {checks.show(value)}")
        return None
    if a.ndim != 2 or a.shape[0] != n or a.shape[1] not in widths:
        problems.append(f"{name} must have shape ({n}, {' or '.join(map(str, widths))}), got {a.shape}")
        return None
    return a
