"""The result of one closed-loop simulation, and its file format.

:class:`SimulationResult` holds the sampled run on the step grid ``t_0 .. t_N``
(``N`` steps, ``N + 1`` samples).  Array layouts:

=============  ===========  ==============================================================
``t``          (N+1,)       sample times, strictly increasing
``q``          (N+1, 3)     pose ``[x, y, theta]`` (theta continuous, not wrapped)
``nu``         (N+1, 2)     velocities ``[v, omega]``
``W``          (N+1, p)     network weights (``p`` may be 0 for a controller without any)
``tau``        (N, 2)       wheel torques ``[tau_r, tau_l]``; row ``k`` acts over ``[t_k, t_k+1)``
``reference``  (N+1, 7)     ``[x_r, y_r, theta_r, v_r, omega_r, vdot_r, omegadot_r]``
``vc``         (N+1, 2)     commanded velocities ``v_c = [v_c, omega_c]`` of (21)
``extras``     name -> arr  further signals, e.g. ``"L"``, ``"L_dot"`` (first axis N+1 or N)
=============  ===========  ==============================================================

A run that diverged keeps these shapes; samples after the divergence may be
NaN, and ``diverged_at`` gives the time at which the simulator declared it.
The arrays are stored read-only.

Divergence, one definition (:func:`first_nonfinite_row`, used by the simulator and by
:func:`toolbox.analysis.metrics.diverged_at`): the run diverged at the first sample
``t_k`` at which a recorded value is not finite -- ``q, nu, W, vc`` or an extra with
one row per sample at row ``k``, or ``tau`` (or an extra with one row per step) of the
step *into* ``t_k``, row ``k - 1``.  The simulator turns a state beyond
:data:`toolbox.sim.integrator.DIVERGENCE_LIMIT` into NaN (in the step itself, and for
the initial row), so this rule sees it; it then sets every sample from ``t_k`` on to
NaN, and ``tau[k - 1]``.  A result from the simulator therefore has
``first_nonfinite_row(...) == k`` exactly when ``diverged_at == t[k]``.
"""
from __future__ import annotations

import json
import math
import zipfile
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Mapping

import numpy as np

from toolbox.core import portable as pm
from toolbox.core import jsonio
from toolbox.errors import UsageError
from toolbox.model.references import COLUMNS as REFERENCE_COLUMNS

__all__ = ["REFERENCE_COLUMNS", "ResultError", "SimulationResult", "first_nonfinite_row", "divergence_index", "lyapunov_is_defined",
           "wrap_angle"]

_FORMAT = "nhbot-simulation-result/1"
_ARRAYS = ("t", "q", "nu", "W", "tau", "reference", "vc")


class ResultError(UsageError):
    """Inconsistent result arrays, or a file that is not a result (both are the caller's input:
    :class:`SimulationResult` is a public constructor); ``problems`` lists every problem found."""

    def __init__(self, problems: list[str]):
        problems = list(problems)
        super().__init__(problems, message="\n  - ".join(
            [f"invalid simulation result ({len(problems)} problem(s)):", *problems]))


def first_nonfinite_row(n_samples: int, samples=(), steps=()) -> int | None:
    """The divergence rule of the module docstring: the first sample index ``k`` such that
    an array of ``samples`` (first axis: the samples) has a non-finite entry in row ``k``,
    or an array of ``steps`` (first axis: the steps; row ``j`` acts from ``t_j`` to
    ``t_j+1``, rows ``>= n_samples - 1`` are ignored) has one in row ``k - 1``; None if
    there is none."""
    bad = np.zeros(n_samples, dtype=bool)
    for arr in samples:
        arr = np.asarray(arr)
        if arr.size and arr.shape[0] == n_samples:
            bad |= ~np.isfinite(arr.reshape(n_samples, -1)).all(axis=1)
    for arr in steps:
        arr = np.asarray(arr)
        m = min(arr.shape[0] if arr.ndim else 0, n_samples - 1)
        if arr.size and m > 0:
            bad[1:m + 1] |= ~np.isfinite(arr[:m].reshape(m, -1)).all(axis=1)
    if not bad.any():
        return None
    return int(np.argmax(bad))


def lyapunov_is_defined(gamma) -> bool:
    """Whether a run's Lyapunov function is defined for learning gains ``gamma`` (empty for
    a controller that does not learn): its weight term is ½ W̃ᵀ Γ⁻¹ W̃, so every Γ entry
    must be > 0.  With Γ = 0 (the study's "no learning" ablation) the recorded L is +inf
    by construction and says nothing about the run, so L and L̇ are then left out of the
    divergence rule (they are still recorded as computed)."""
    return all(float(g) > 0 for g in (gamma or ()))


def divergence_index(result: "SimulationResult") -> int | None:
    """:func:`first_nonfinite_row` over the recorded signals of ``result`` (L and L̇ only
    where :func:`lyapunov_is_defined`)."""
    n1 = result.t.size
    samples = [result.q, result.nu, result.W, result.vc]
    steps = [result.tau]
    skip = () if lyapunov_is_defined(result.settings.get("gamma")) else ("L", "L_dot")
    for name, val in result.extras.items():
        if name in skip:
            continue
        if val.ndim >= 1 and val.shape[0] == n1:
            samples.append(val)
        elif val.ndim >= 1 and val.shape[0] == n1 - 1:
            steps.append(val)
    return first_nonfinite_row(n1, samples, steps)


#: position errors below this use hypot (their squares may be subnormal); the compiled metrics
#: kernel (toolbox/analysis/metrics_kernel.py, NH_TINY) uses the same bound
_TINY_ERROR = 1e-150
_HUGE = float(np.finfo(float).max)


def wrap_angle(angle: Any) -> np.ndarray:
    """Map angles to ``(-pi, pi]``."""
    return np.pi - np.mod(np.pi - np.asarray(angle, dtype=float), 2 * np.pi)


def _frozen(a: np.ndarray) -> np.ndarray:
    """A read-only float array with the values of ``a``: ``a`` itself when nothing can write
    to it any more (the simulator hands over read-only views of its output, ~0.1 GB for a
    64-run batch, which are not copied), else a read-only copy."""
    if isinstance(a, np.ndarray) and a.dtype == np.float64 and _read_only(a):
        return a
    a = np.array(a, dtype=float, copy=True)
    a.setflags(write=False)
    return a


def _frozen_any(v: Any) -> Any:
    """An array of any dtype as a read-only array (float ones as :func:`_frozen`); other values as they are."""
    if not isinstance(v, np.ndarray):
        return v
    if v.dtype == np.float64:
        return _frozen(v)
    out = np.array(v, copy=True)
    out.setflags(write=False)
    return out


def _read_only(a: np.ndarray) -> bool:
    """``a`` and every array it is a view of are read-only numpy arrays.  A view of a
    read-only base cannot be made writeable again; the base itself could be, by whoever
    holds it (the simulator keeps no reference to its output arrays)."""
    while True:
        if a.flags.writeable:
            return False
        base = a.base
        if base is None:
            return True
        if not isinstance(base, np.ndarray):
            return False  # a foreign buffer (bytes, mmap, ctypes) may still be written
        a = base


@dataclass(frozen=True, eq=False)
class SimulationResult:
    """One simulated run; see the module docstring for the array layouts."""

    scenario: str
    controller: str
    t: np.ndarray
    q: np.ndarray
    nu: np.ndarray
    W: np.ndarray
    tau: np.ndarray
    reference: np.ndarray
    vc: np.ndarray
    extras: Mapping[str, np.ndarray] = field(default_factory=dict)
    events: tuple[tuple[float, str], ...] = ()
    settings: Mapping[str, Any] = field(default_factory=dict)
    success: bool = True
    message: str = ""
    diverged_at: float | None = None
    #: per-control-step solver record of an optimisation-based controller (NMPC, see
    #: :mod:`toolbox.sim.nmpc`): ``solve_time`` (s), ``iterations``, ``success`` (bool) as arrays,
    #: ``status`` (list of str), ...; None for the other controllers
    solver: Mapping[str, Any] | None = None

    def __post_init__(self) -> None:
        problems: list[str] = []
        for name in ("scenario", "controller", "message"):
            if not isinstance(getattr(self, name), str):
                problems.append(f"{name} must be a string, got {getattr(self, name)!r}")
        if not isinstance(self.success, (bool, np.bool_)):
            problems.append(f"success must be a bool, got {self.success!r}")
        arrays = {}
        for name in _ARRAYS:
            raw = getattr(self, name)
            if name == "W" and raw is None:
                raw = np.zeros((np.shape(self.t)[0] if np.ndim(self.t) == 1 else 0, 0))
            try:
                arrays[name] = np.asarray(raw, dtype=float)
            except (TypeError, ValueError):
                problems.append(f"{name} must be a numeric array")
        if "t" in arrays:
            t = arrays["t"]
            if t.ndim != 1 or t.size < 1:
                problems.append(f"t must be a non-empty 1-D array, got shape {t.shape}")
            else:
                n1 = t.size
                if not np.all(np.isfinite(t)):
                    problems.append("t must be finite")
                elif n1 > 1 and not np.all(np.diff(t) > 0):
                    problems.append("t must be strictly increasing")
                want = {"q": (n1, 3), "nu": (n1, 2), "tau": (n1 - 1, 2), "reference": (n1, 7), "vc": (n1, 2)}
                for name, shape in want.items():
                    if name in arrays and arrays[name].shape != shape:
                        problems.append(f"{name} must have shape {shape}, got {arrays[name].shape}")
                if "W" in arrays:
                    W = arrays["W"]
                    if W.ndim == 1 and W.size == 0:
                        W = arrays["W"] = np.zeros((n1, 0))
                    if W.ndim != 2 or W.shape[0] != n1:
                        problems.append(f"W must have shape ({n1}, p), got {W.shape}")
        extras = {}
        if not isinstance(self.extras, Mapping):
            problems.append("extras must be a mapping of name -> array")
        else:
            for key, val in self.extras.items():
                if not isinstance(key, str) or not key.isidentifier():
                    problems.append(f"extras names must be identifiers, got {key!r}")
                    continue
                try:
                    extras[key] = _frozen(val)
                except (TypeError, ValueError):
                    problems.append(f"extras[{key!r}] must be a numeric array")
        events = []
        try:
            for time, label in self.events:
                events.append((float(time), str(label)))
        except (TypeError, ValueError):
            problems.append(f"events must be a sequence of (time, label), got {self.events!r}")
        if self.diverged_at is not None and (not isinstance(self.diverged_at, (int, float, np.floating))
                                              or not math.isfinite(self.diverged_at)):
            problems.append(f"diverged_at must be a finite time or None, got {self.diverged_at!r}")
        if not isinstance(self.settings, Mapping):
            problems.append("settings must be a mapping")
        if self.solver is not None and not isinstance(self.solver, Mapping):
            problems.append(f"solver must be a mapping or None, got {type(self.solver).__name__}")
        if problems:
            raise ResultError(problems)
        for name, arr in arrays.items():
            object.__setattr__(self, name, _frozen(arr))
        object.__setattr__(self, "extras", extras)
        object.__setattr__(self, "events", tuple(sorted(events)))
        object.__setattr__(self, "settings", dict(self.settings))
        object.__setattr__(self, "success", bool(self.success))
        if self.diverged_at is not None:
            object.__setattr__(self, "diverged_at", float(self.diverged_at))
        if self.solver is not None:
            object.__setattr__(self, "solver", {k: _frozen_any(v) for k, v in self.solver.items()})

    # -- sizes
    @property
    def n_steps(self) -> int:
        """``N``: the number of steps (``len(t) - 1``)."""
        return self.t.size - 1

    @property
    def n_weights(self) -> int:
        return self.W.shape[1]

    @property
    def final_time(self) -> float:
        return float(self.t[-1])

    # -- derived signals
    @property
    def position_error(self) -> np.ndarray:
        """``||(x_r - x, y_r - y)||`` at every sample, shape (N+1,).

        ``sqrt(dx^2 + dy^2)``, as the campaign engine's C driver computes it (and ~3x faster
        than ``np.hypot``); at the samples where that is not finite or below 1e-150 (a square
        over- or underflows although the differences are finite, or an input is not finite),
        ``hypot``'s value."""
        with np.errstate(over="ignore", invalid="ignore", under="ignore"):
            dx = self.reference[:, 0] - self.q[:, 0]
            dy = self.reference[:, 1] - self.q[:, 1]
            e = np.sqrt(dx * dx + dy * dy)
            if not (np.isfinite(e.sum()) and (e.size == 0 or e.min() >= _TINY_ERROR)):
                bad = ~((e >= _TINY_ERROR) & (e <= _HUGE))
                e[bad] = pm.hypot(dx[bad], dy[bad])
        return e

    @property
    def tracking_error_frame(self) -> np.ndarray:
        """``e_M = [e1, e2, e3]`` of (19): ``rot(theta) (q_r - q)`` in the robot frame,
        with ``e3 = theta_r - theta`` wrapped to ``(-pi, pi]``; shape (N+1, 3)."""
        dx = self.reference[:, 0] - self.q[:, 0]
        dy = self.reference[:, 1] - self.q[:, 1]
        c, s = pm.cos(self.q[:, 2]), pm.sin(self.q[:, 2])
        return np.column_stack([c * dx + s * dy, -s * dx + c * dy,
                                wrap_angle(self.reference[:, 2] - self.q[:, 2])])

    @property
    def velocity_error(self) -> np.ndarray:
        """``e_c = v_c - v = [e4, e5]`` of (22), shape (N+1, 2)."""
        return self.vc - self.nu

    @property
    def event_time(self) -> float | None:
        """Time of the first event, or None."""
        return self.events[0][0] if self.events else None

    # -- export
    def table(self) -> dict[str, np.ndarray]:
        """Column name -> 1-D array of length N+1, for CSV or dataframe export.

        Step quantities (``tau`` and length-N extras) are aligned with the start of
        their step and padded with NaN at the last sample.  Two-dimensional
        extras are split into ``name_1, name_2, ...``; other shapes are left out.
        """
        n1 = self.t.size

        def pad(a: np.ndarray) -> np.ndarray:
            return a if a.shape[0] == n1 else np.concatenate([a, np.full((n1 - a.shape[0],) + a.shape[1:], np.nan)])

        e = self.tracking_error_frame
        tau = pad(self.tau)
        cols: dict[str, np.ndarray] = {
            "t": self.t, "x": self.q[:, 0], "y": self.q[:, 1], "theta": self.q[:, 2],
            "v": self.nu[:, 0], "omega": self.nu[:, 1],
        }
        cols.update({name: self.reference[:, i] for i, name in enumerate(REFERENCE_COLUMNS)})
        cols.update({"vc_v": self.vc[:, 0], "vc_omega": self.vc[:, 1],
                     "tau_r": tau[:, 0], "tau_l": tau[:, 1],
                     "e1": e[:, 0], "e2": e[:, 1], "e3": e[:, 2],
                     "position_error": self.position_error})
        cols.update({f"W{i + 1}": self.W[:, i] for i in range(self.n_weights)})
        for key, val in self.extras.items():
            if val.ndim == 0 or val.shape[0] not in (n1, n1 - 1) or val.ndim > 2:
                continue
            val = pad(val)
            if val.ndim == 1:
                cols[key] = val
            else:
                cols.update({f"{key}_{j + 1}": val[:, j] for j in range(val.shape[1])})
        return cols

    def to_pandas(self) -> Any:
        """The run as a :class:`pandas.DataFrame`: index ``t`` [s], one named column per signal
        (pose, speeds, reference, ``v_c``, torques, errors ``e1..e5``, weights ``W1..Wp``, the
        extras such as ``L``), the units in ``df.attrs["units"]`` and the run's metadata and
        settings in ``df.attrs``; see :mod:`toolbox.sim.frames` (needs pandas: the ``pandas`` extra)."""
        from toolbox.sim.frames import result_frame  # noqa: PLC0415 (pandas only when asked for)

        return result_frame(self)

    def plot(self, ax: Any = None, **kwargs: Any) -> tuple[Any, Any]:
        """The paper's four panels of this run (Figs 3-5: path, tracking errors, velocities, wheel
        torques; ``panels=`` chooses others, e.g. ``"weights"``), drawn on a new
        :class:`matplotlib.figure.Figure` (no pyplot state) or onto the axes ``ax``.  Returns
        ``(fig, axes)``; see :func:`toolbox.sim.timeplot.plot_results` for the keywords."""
        from toolbox.sim.timeplot import plot_results  # noqa: PLC0415 (matplotlib only when asked for)

        return plot_results([self], ax=ax, **kwargs)

    def to_npz(self, path: str | Path) -> Path:
        """Write to a compressed ``.npz`` (arrays, plus the metadata as JSON);
        :meth:`from_npz` reads it back without pickling.  Settings must be
        JSON-able under :mod:`toolbox.core.jsonio` (numpy values and tuples are stored as
        lists, non-finite numbers as ``null``)."""
        path = Path(path)
        meta = {
            "format": _FORMAT, "scenario": self.scenario, "controller": self.controller,
            "events": [[t, label] for t, label in self.events], "settings": self.settings,
            "success": self.success, "message": self.message, "diverged_at": self.diverged_at,
            "extras": sorted(self.extras),
        }
        payload = {name: getattr(self, name) for name in _ARRAYS}
        payload.update({f"extra__{k}": v for k, v in self.extras.items()})
        if self.solver is not None:  # arrays as arrays (no pickle), the rest (str lists, numbers) in the JSON
            arrays = {k: v for k, v in self.solver.items() if isinstance(v, np.ndarray)}
            meta["solver"] = {k: v for k, v in self.solver.items() if k not in arrays}
            meta["solver_arrays"] = sorted(arrays)
            payload.update({f"solver__{k}": v for k, v in arrays.items()})
        payload["meta"] = np.array(jsonio.dumps(meta, indent=None))
        with path.open("wb") as fh:
            np.savez_compressed(fh, **payload)
        return path

    @classmethod
    def from_npz(cls, path: str | Path) -> "SimulationResult":
        """Read a file written by :meth:`to_npz`; a missing, unreadable or foreign file is a
        :class:`ResultError` naming it."""
        try:
            with np.load(Path(path), allow_pickle=False) as data:
                meta = json.loads(str(data["meta"]))
                if not isinstance(meta, dict) or meta.get("format") != _FORMAT:
                    fmt = meta.get("format") if isinstance(meta, dict) else None
                    raise ResultError([f"{path}: not a simulation result file (format {fmt!r})"])
                arrays = {name: data[name] for name in _ARRAYS}
                extras = {k: data[f"extra__{k}"] for k in meta["extras"]}
                solver = None
                if meta.get("solver") is not None:
                    solver = {**meta["solver"], **{k: data[f"solver__{k}"] for k in meta.get("solver_arrays", [])}}
            kw = dict(scenario=meta["scenario"], controller=meta["controller"],
                      events=tuple((t, label) for t, label in meta["events"]), settings=meta["settings"],
                      success=meta["success"], message=meta["message"], diverged_at=meta["diverged_at"],
                      solver=solver)
        except ResultError:
            raise
        except (OSError, EOFError, ValueError, KeyError, TypeError, zipfile.BadZipFile) as exc:
            raise ResultError([f"{path}: cannot read a simulation result ({type(exc).__name__}: {exc})"]) from None
        return cls(**kw, **arrays, extras=extras)
