"""The comparative study: what runs (the plan) and running it (results + metrics).

No plotting and no file output here: :mod:`toolbox.report.figures` draws from the
results, :mod:`toolbox.report.study` writes the documents.

The plan
--------
:func:`study_plan` lists :class:`RunSpec` objects, one per *distinct*
simulation.  A spec is identified by its :meth:`RunSpec.settings` (scenario,
controller, every simulator option, scenario overrides), so a run needed by
several tables (the ``nn`` baseline is the reference row of every ablation) is
simulated once and listed in each table through :attr:`RunSpec.tables`.

Sections of the plan (``TABLES``):

``main``      every controller on every scenario, the scenario's own settings;
``learning``  (a) ``nn`` without the robust term, and with learning frozen (Gamma = 0);
``gamma``     (b) Gamma = g I for g in GAMMA_SWEEP, derived (``nn``) and printed (``nn-printed``) law;
``robust``    (c) robust term sign vs tanh(e / eps) for eps in EPSILONS;
``step``      (d) every controller at dt = 1e-2 beside dt = 1e-3, and ``nn`` with zero-order-hold
              control at 100 Hz;
``model``     (e) d = 0.1 m, and the ``com`` model as the plant with the ``paper`` model in the controller
              (at d = 0, where the two readings coincide, and at d = 0.1 m).

``quick=True`` runs every scenario at dt = 1e-2 (the scenario override ``dt``)
with a reduced set of ablations.  Its ``main`` runs have exactly the settings
of the full plan's ``step`` runs at dt = 1e-2, so a quick run can be checked
against a committed full report on those runs (matched by settings).

Running
-------
:func:`run_study` simulates the plan (through ``simulate_batch``, one call per
scenario, controller, option set and step; ``batch=False``: run by run), computes
:func:`toolbox.analysis.metrics.compute_metrics` for every run and a learning and a
Lyapunov summary, and never stops on a bad run: an exception or an unsuccessful
or diverged result becomes a :class:`RunRecord` with ``status`` ``"failed"`` or
``"diverged"`` and the message.
"""
from __future__ import annotations

import functools
import sys
import time
from dataclasses import dataclass, field
from types import MappingProxyType
from typing import Any, Callable, Iterable, Mapping, Sequence

import numpy as np

from toolbox.core import jsonio
from toolbox.errors import UsageError, unknown_name
from toolbox.analysis.metrics import compute_metrics, is_complete
from toolbox.model.controllers import CONTROLLERS, controller_names
from toolbox.model.scenario import Scenario, list_scenarios, load_scenario
from toolbox.sim.result import SimulationResult

__all__ = [
    "EPSILONS",
    "GAMMA_SWEEP",
    "MODEL_PARAMETERS",
    "SIMULATE_DEFAULTS",  # noqa: F822 - resolved by the module __getattr__
    "TABLES",
    "ProgressBar",
    "RunRecord",
    "RunSpec",
    "Study",
    "available_controllers",
    "controller_descriptions",
    "learning_summary",
    "lyapunov_summary",
    "run_study",
    "study_plan",
    "true_parameters",
]

#: Keyword options of toolbox.sim.simulate.simulate that a spec may set.  Their defaults,
#: ``SIMULATE_DEFAULTS`` (a read-only mapping option -> default), are
#: :data:`toolbox.sim.options.DEFAULTS` (one place for every default), read when first asked
#: for: ``toolbox.sim.options`` imports CasADi and the plan must not (module ``__getattr__``).
SPEC_OPTIONS = ("plant_model", "controller_model", "robust", "epsilon", "gamma", "control_period", "plant")


@functools.cache
def _simulate_defaults() -> Mapping[str, Any]:
    from toolbox.sim.options import DEFAULTS

    return MappingProxyType({k: DEFAULTS[k] for k in SPEC_OPTIONS})


def __getattr__(name: str) -> Any:
    if name == "SIMULATE_DEFAULTS":
        return _simulate_defaults()
    raise AttributeError(f"module {__name__!r} has no attribute {name!r}")


GAMMA_SWEEP = (0.0, 1.0, 10.0, 100.0)
L_GROWTH_TOL = 1e-6  # relative to max |L|: a step on which L grows by less is not counted
EPSILONS = (0.01, 0.05)
QUICK_DT = 1e-2
ZOH_PERIOD = 1e-2

TABLES: dict[str, str] = {
    "main": "Every controller, scenario settings",
    "learning": "(a) Robust term and learning switched off",
    "gamma": "(b) Learning rate sweep, derived and printed learning law",
    "robust": "(c) Robust term: sign against tanh",
    "step": "(d) Integration step and zero-order-hold control",
    "model": "(e) Model readings",
}

# The true parameter vector phi of each controller model (the regressor's column order,
# from the derivation: `python -m derivation`, key "phi"), and the identifiable (base)
# combinations phi_base = B phi ("phi_base"); tests/test_study.py checks both against
# the derivation.
MODEL_PARAMETERS: dict[str, dict[str, Any]] = {
    "paper": {
        "phi": ("m", "I", "m d^2"),
        "phi_base": ("m", "I - m d^2"),
        "base_matrix": ((1.0, 0.0, 0.0), (0.0, 1.0, -1.0)),
        "estimate_names": ("W1", "W2 - W3"),
    },
    "com": {
        "phi": ("m", "I", "d m", "m d^2"),
        "phi_base": ("m", "I + m d^2", "d m"),
        "base_matrix": ((1.0, 0.0, 0.0, 0.0), (0.0, 1.0, 0.0, 1.0), (0.0, 0.0, 1.0, 0.0)),
        "estimate_names": ("W1", "W2 + W4", "W3"),
    },
}


def true_parameters(model: str, m: float, I: float, d: float) -> np.ndarray:  # noqa: E741
    """phi of ``model`` (see :data:`MODEL_PARAMETERS`) for the given physical values."""
    if model == "paper":
        return np.array([m, I, m * d * d])
    if model == "com":
        return np.array([m, I, d * m, m * d * d])
    raise unknown_name("model", model, MODEL_PARAMETERS)


# --------------------------------------------------------------------------- the plan


def _freeze(value: Any) -> Any:
    if isinstance(value, Mapping):
        return tuple(sorted((str(k), _freeze(v)) for k, v in value.items()))
    if isinstance(value, (list, tuple)):
        return tuple(_freeze(v) for v in value)
    if isinstance(value, (np.floating, np.integer)):
        return value.item()
    return value


def _thaw(value: Any) -> Any:
    if isinstance(value, tuple):
        return [_thaw(v) for v in value]
    return value


@dataclass(frozen=True)
class RunSpec:
    """One simulation of the study.

    ``options`` are keyword options of ``simulate`` that differ from
    :data:`SIMULATE_DEFAULTS`; ``overrides`` are scenario overrides (dotted keys).
    ``variant`` is the run's name within its scenario and controller (``"baseline"``
    for the scenario's own settings); ``tables`` lists ``(table, row label)`` for
    every table of the report that shows the run.
    """

    scenario: str
    controller: str
    variant: str = "baseline"
    options: tuple = ()
    overrides: tuple = ()
    tables: tuple = ()

    @property
    def key(self) -> str:
        """``scenario/controller/variant``: the run's id in tables, metrics.json and file names."""
        return f"{self.scenario}/{self.controller}/{self.variant}"

    def simulate_options(self) -> dict:
        opts = dict(_simulate_defaults())
        opts.update(dict(self.options))
        return opts

    def overrides_dict(self) -> dict:
        return {k: _thaw(v) for k, v in self.overrides}

    def settings(self) -> dict:
        """Everything that defines the run (JSON-able); equal settings mean the same simulation."""
        return {"scenario": self.scenario, "controller": self.controller, **self.simulate_options(),
                "overrides": self.overrides_dict()}

    def identity(self) -> str:
        return jsonio.dumps(self.settings(), indent=None, sort_keys=True)


class _PlanBuilder:
    def __init__(self, controllers: Sequence[str]):
        self.controllers = list(controllers)
        self.specs: dict[str, RunSpec] = {}

    def add(self, table: str, label: str, scenario: str, controller: str, variant: str,
            base: Mapping[str, Any], *, overrides: Mapping[str, Any] | None = None, **options) -> None:
        if controller not in self.controllers:
            return
        opts = {k: v for k, v in options.items() if _simulate_defaults().get(k, object()) != v}
        unknown = set(options) - set(_simulate_defaults())
        if unknown:  # pragma: no cover - programming error in the plan
            raise ValueError(f"unknown simulate options {sorted(unknown)}")
        ov = dict(base)
        ov.update(overrides or {})
        spec = RunSpec(scenario, controller, variant, _freeze(opts), _freeze(ov))
        ident = spec.identity()
        if ident in self.specs:
            old = self.specs[ident]
            if (table, label) not in old.tables:
                self.specs[ident] = RunSpec(old.scenario, old.controller, old.variant, old.options,
                                            old.overrides, old.tables + ((table, label),))
            return
        self.specs[ident] = RunSpec(scenario, controller, variant, spec.options, spec.overrides,
                                    ((table, label),))

    def plan(self) -> list[RunSpec]:
        return list(self.specs.values())


def _g(x: float) -> str:
    return f"{x:g}"


def study_plan(scenarios: Sequence[str] | None = None, controllers: Sequence[str] | None = None, *,
               quick: bool = False, n_weights: Mapping[str, int] | None = None,
               model: str | None = None) -> list[RunSpec]:
    """The runs of the study (see the module docstring), restricted to ``scenarios`` and
    ``controllers`` (default: all).  ``n_weights`` maps a scenario to its number of
    weights (for Gamma = g I; default: read from the scenario).  ``scenarios`` may name
    TOML files (``*.toml``).  ``model``: a resolved model name (a built-in name or a user
    model's handle, :func:`toolbox.model.loader.resolve_model`) for the plant and the
    controller of every run; the model-readings table (e), which compares the built-in
    paper and com models, is then left out."""
    if model is not None:
        import dataclasses as _dc

        plan = study_plan(scenarios, controllers, quick=quick, n_weights=n_weights)
        out = []
        for spec in plan:
            if any(t == "model" for t, _ in spec.tables):
                tables = tuple(tl for tl in spec.tables if tl[0] != "model")
                if not tables:
                    continue
                spec = _dc.replace(spec, tables=tables)
            opts = dict(spec.options)
            opts.update(plant_model=model, controller_model=model)
            out.append(_dc.replace(spec, options=_freeze(opts)))
        return out
    all_scenarios = list_scenarios()
    scenarios = list(scenarios) if scenarios else [s for s in ("line", "circle", "ellipse") if s in all_scenarios] \
        + [s for s in all_scenarios if s not in ("line", "circle", "ellipse")]
    valid_controllers = available_controllers()
    controllers = list(controllers) if controllers else list(valid_controllers)
    problems = [str(unknown_name("scenario", s, all_scenarios)) for s in scenarios
                if s not in all_scenarios and not str(s).endswith(".toml")]
    problems += [str(unknown_name("controller", c, valid_controllers)) for c in controllers
                 if c not in valid_controllers]
    if problems:
        raise UsageError(problems)
    problems += _name_collisions(scenarios)
    if problems:
        raise UsageError(problems)
    b = _PlanBuilder(controllers)
    base = {"dt": QUICK_DT} if quick else {}
    for sc in scenarios:
        n = (n_weights or {}).get(sc) or load_scenario(sc).gains.n_weights
        gam = lambda g: {"gains.Gamma": [float(g)] * n}  # noqa: E731
        # main
        for c in controllers:
            b.add("main", c, sc, c, "baseline", base)
        # (a) robust term off, learning frozen
        b.add("learning", "nn (baseline)", sc, "nn", "baseline", base)
        b.add("learning", "nn without robust term", sc, "nn", "no-robust", base, robust="none")
        b.add("learning", "nn with learning frozen (Gamma = 0)", sc, "nn", "Gamma=0", base, overrides=gam(0))
        # (b) Gamma sweep, derived and printed learning laws
        sweep = (0.0, 10.0) if quick else GAMMA_SWEEP
        for ctrl in ("nn", "nn-printed"):
            for g in sweep:
                if g == 1.0:
                    b.add("gamma", f"{ctrl}, Gamma = 1 I (baseline)", sc, ctrl, "baseline", base)
                else:
                    b.add("gamma", f"{ctrl}, Gamma = {_g(g)} I", sc, ctrl, f"Gamma={_g(g)}", base,
                          overrides=gam(g))
            if quick:
                b.add("gamma", f"{ctrl}, Gamma = 1 I (baseline)", sc, ctrl, "baseline", base)
        # (c) robust term shape
        b.add("robust", "sign (baseline)", sc, "nn", "baseline", base)
        for eps in ((0.05,) if quick else EPSILONS):
            b.add("robust", f"tanh, eps = {_g(eps)}", sc, "nn", f"tanh-eps={_g(eps)}", base,
                  robust="tanh", epsilon=eps)
        # (d) integration step and zero-order hold
        if not quick:
            for c in controllers:
                b.add("step", f"{c}, dt = 1e-3 (baseline)", sc, c, "baseline", base)
                b.add("step", f"{c}, dt = 1e-2", sc, c, "dt=0.01", base, overrides={"dt": QUICK_DT})
            b.add("step", "nn, dt = 1e-3, control held at 100 Hz", sc, "nn", "zoh-100Hz", base,
                  control_period=ZOH_PERIOD)
        # (e) model readings (at d = 0 the com and paper models coincide: the com plant is
        # also run with d = 0.1, where they differ)
        d01 = {"params.d": 0.1}
        for c in (("nn",) if quick else ("nn", "computed-torque")):
            b.add("model", f"{c} (baseline: paper model, d = 0)", sc, c, "baseline", base)
            b.add("model", f"{c}, d = 0.1 m", sc, c, "d=0.1", base, overrides=d01)
            if not quick:
                b.add("model", f"{c}, plant com, controller paper, d = 0", sc, c, "plant=com", base,
                      plant_model="com")
            b.add("model", f"{c}, plant com, controller paper, d = 0.1 m", sc, c, "plant=com,d=0.1", base,
                  plant_model="com", overrides=d01)
    return b.plan()


def _name_collisions(scenarios) -> list[str]:
    """Scenarios of one study that carry the same name (a file's ``name`` key, else its stem):
    the report names figures and sections by it, so the second would overwrite the first's."""
    by_name: dict[str, list[str]] = {}
    for sc in dict.fromkeys(scenarios):
        by_name.setdefault(load_scenario(sc).name, []).append(str(sc))
    return [f"scenarios {', '.join(map(repr, given))} are all named {name!r}: the report names figures and "
            f"sections by the scenario's name, so give each file its own `name = \"...\"`"
            for name, given in by_name.items() if len(given) > 1]


def available_controllers() -> tuple[str, ...]:
    """The controllers of the study: every entry of the registry
    (:data:`toolbox.model.controllers.CONTROLLERS`), in its order, which is the report's."""
    return controller_names()


def controller_descriptions() -> dict[str, str]:
    """name -> the registry's description on one line (for the report's controller table)."""
    return {name: " ".join(c.description.split()) for name, c in CONTROLLERS.items()}


# --------------------------------------------------------------------------- summaries


def learning_summary(result: SimulationResult, scenario: Scenario, controller_model: str = "paper") -> dict | None:
    """Identifiable weight combinations against the true base parameters.

    Returns None unless the run is complete and its weights have the length of
    ``controller_model``'s phi.  ``true``/``estimate`` are the base parameters
    at the end (after any payload change); ``before_event`` the same just before
    the event; ``relative_error`` per base parameter at the end; ``settled``:
    the estimate moved by less than 1 % of its size over the last 10 % of the run.
    """
    info = MODEL_PARAMETERS.get(controller_model)
    if info is None or not is_complete(result) or result.n_weights != len(info["phi"]):
        return None
    B = np.array(info["base_matrix"])
    est = result.W @ B.T
    p = scenario.params

    def truth(t: float) -> np.ndarray:
        pp = scenario.params_at(t)
        return B @ true_parameters(controller_model, pp.m, pp.I, p.d)

    t_end = float(result.t[-1])
    out = {
        "names": list(info["phi_base"]),
        "estimate_names": list(info["estimate_names"]),
        "true": truth(t_end).tolist(),
        "estimate": est[-1].tolist(),
    }
    true_end = np.asarray(out["true"])
    out["relative_error"] = (np.abs(est[-1] - true_end) / np.maximum(np.abs(true_end), 1e-12)).tolist()
    tail = result.t >= result.t[0] + 0.9 * (t_end - result.t[0])
    drift = np.ptp(est[tail], axis=0)
    scale = np.maximum(np.abs(est[-1]), 1e-9)
    out["drift_last_10pct"] = drift.tolist()
    out["settled"] = bool(np.all(drift <= 0.01 * scale))
    t_ev = result.event_time
    if t_ev is not None:
        k = int(np.searchsorted(result.t, t_ev, side="left"))
        k = max(k - 1, 0)
        out["before_event"] = {"time": float(result.t[k]), "true": truth(float(result.t[k])).tolist(),
                               "estimate": est[k].tolist()}
    return out


def lyapunov_summary(result: SimulationResult) -> dict | None:
    """Summary of ``result.extras["L"]``: start and end values, the share of steps on which
    L grew (by more than :data:`L_GROWTH_TOL` times max |L|: below that, growth is the
    integrator's round-off), the largest growth, and L's maximum after the event."""
    L = result.extras.get("L")
    if L is None or np.ndim(L) != 1 or L.size < 2 or not is_complete(result):
        return None
    L = np.asarray(L, dtype=float)
    if not np.all(np.isfinite(L)):
        return None
    dL = np.diff(L)
    tol = L_GROWTH_TOL * max(float(np.max(np.abs(L))), 1e-12)
    up = dL > tol
    out = {"L0": float(L[0]), "L_final": float(L[-1]), "L_max": float(L.max()),
           "increase_fraction": float(up.mean()), "max_increase": float(max(dL.max(), 0.0))}
    t = result.t if L.size == result.t.size else result.t[: L.size]
    t_ev = result.event_time
    if t_ev is not None:
        after = t >= t_ev - 1e-9
        if after.any():
            out["L_after_event_max"] = float(L[after].max())
    return out


# --------------------------------------------------------------------------- running


@dataclass
class RunRecord:
    """One run of the study: its spec, outcome and numbers (``result`` kept in memory only)."""

    spec: RunSpec
    status: str  # "ok" | "diverged" | "failed"
    message: str
    metrics: dict
    wall_time: float
    result: SimulationResult | None = None
    learning: dict | None = None
    lyapunov: dict | None = None
    simulator_settings: dict = field(default_factory=dict)

    @property
    def ok(self) -> bool:
        return self.status == "ok"

    def as_row(self) -> dict:
        """The JSON row of metrics.json."""
        s = self.spec
        return {
            "id": s.key, "scenario": s.scenario, "controller": s.controller, "variant": s.variant,
            "kind": CONTROLLERS[s.controller].kind if s.controller in CONTROLLERS else "controller",
            "tables": [list(t) for t in s.tables], "status": self.status, "message": self.message,
            "settings": s.settings(), "metrics": self.metrics, "learning": self.learning,
            "lyapunov": self.lyapunov, "wall_time": round(self.wall_time, 4),
            "limits": self.limits(),
        }

    def limits(self) -> dict:
        """The run's effective ``torque_limit`` [N m] and ``motor_speed_limit`` [rad/s] (None: none), the
        bounds of the implausible-run rule (:mod:`toolbox.analysis.plausible`)."""
        sim = self.simulator_settings or {}
        contact = sim.get("contact") if isinstance(sim.get("contact"), dict) else {}
        return {"torque_limit": sim.get("torque_limit"), "motor_speed_limit": contact.get("motor_speed_limit")}


@dataclass
class Study:
    """The outcome of :func:`run_study`: records in plan order, base scenarios, timings."""

    records: list[RunRecord]
    scenarios: dict[str, Scenario]
    quick: bool = False
    timings: dict[str, float] = field(default_factory=dict)

    def get(self, scenario: str, controller: str, variant: str = "baseline") -> RunRecord | None:
        return self._index().get(f"{scenario}/{controller}/{variant}")

    def _index(self) -> dict[str, RunRecord]:
        return {r.spec.key: r for r in self.records}

    def table(self, name: str, scenario: str | None = None) -> list[tuple[str, RunRecord]]:
        """``(row label, record)`` of a report table, in plan order."""
        rows = []
        for r in self.records:
            if scenario is not None and r.spec.scenario != scenario:
                continue
            rows.extend((label, r) for t, label in r.spec.tables if t == name)
        return rows

    @property
    def scenario_names(self) -> list[str]:
        return list(dict.fromkeys(r.spec.scenario for r in self.records))

    @property
    def controller_names(self) -> list[str]:
        return list(dict.fromkeys(r.spec.controller for r in self.records if any(t == "main" for t, _ in r.spec.tables)))

    def rows(self) -> list[dict]:
        return [r.as_row() for r in self.records]


class ProgressBar:
    """One text bar over all runs on ``stream`` (stderr): ``[#####-----]  12/84  line/nn  3.1 s``."""

    def __init__(self, total: int, stream=None, width: int = 30):
        self.total = max(int(total), 1)
        self.stream = sys.stderr if stream is None else stream
        self.width = width
        self.done = 0
        self.start = time.perf_counter()
        self._tty = bool(getattr(self.stream, "isatty", lambda: False)())

    def update(self, n: int = 1, label: str = "") -> None:
        self.done = min(self.done + n, self.total)
        fill = int(round(self.width * self.done / self.total))
        bar = "#" * fill + "-" * (self.width - fill)
        line = f"[{bar}] {self.done:>3}/{self.total} {time.perf_counter() - self.start:6.1f} s  {label}"
        if self._tty:
            self.stream.write("\r" + line[:120].ljust(120))
        else:
            self.stream.write(line + "\n")
        self.stream.flush()

    def close(self) -> None:
        if self._tty:
            self.stream.write("\n")
            self.stream.flush()


def _default_simulators() -> tuple[Callable, Callable | None]:
    from toolbox.sim.simulate import simulate, simulate_batch  # noqa: PLC0415 - imported only to run

    return simulate, simulate_batch


def _record(spec: RunSpec, result: SimulationResult | None, error: BaseException | None, wall: float,
            scenario: Scenario | None) -> RunRecord:
    if result is None:
        msg = f"{type(error).__name__}: {error}" if error is not None else "no result"
        return RunRecord(spec, "failed", " ".join(msg.split())[:500], _empty_metrics(), wall)
    metrics = compute_metrics(result)
    if metrics["diverged"]:
        status = "diverged"
    elif not result.success:
        status = "failed"
    else:
        status = "ok"
    message = result.message or ""
    if status == "diverged" and not message:
        message = f"diverged at t = {metrics['diverged_at']:.4g} s"
    learning = lyap = None
    if status == "ok" and scenario is not None:
        learning = learning_summary(result, scenario, spec.simulate_options()["controller_model"])
        lyap = lyapunov_summary(result)
    return RunRecord(spec, status, message, metrics, wall, result, learning, lyap,
                     jsonio.to_jsonable(dict(result.settings)))


def _empty_metrics() -> dict:
    return {"final_position_error": None, "iae_position": None, "max_position_error_after_event": None,
            "rms_wheel_torque": None, "torque_variation_rate": None, "peak_wheel_speed": None, "diverged": False,
            "diverged_at": None, "weights_final": None}


def _batch_groups(plan: Sequence[RunSpec]) -> list[list[RunSpec]]:
    """Runs that differ only in scenario overrides other than the step (same scenario,
    controller, simulator options and dt): one ``simulate_batch`` call each."""
    groups: dict[tuple, list[RunSpec]] = {}
    for spec in plan:
        dt = spec.overrides_dict().get("dt")
        groups.setdefault((spec.scenario, spec.controller, spec.options, dt), []).append(spec)
    return list(groups.values())


def run_study(plan: Sequence[RunSpec], *, simulate: Callable | None = None,
              simulate_batch: Callable | None = None, progress: ProgressBar | None | bool = True,
              quick: bool = False, batch: bool = True, workers: int = 1) -> Study:
    """Simulate every run of ``plan`` and compute its numbers (see the module docstring).

    ``simulate`` / ``simulate_batch`` default to :mod:`toolbox.sim.simulate`'s (injectable for
    tests); they are called with ``scenario=``, ``controller=`` (and ``variations=``) and every
    option of :data:`SIMULATE_DEFAULTS` as keywords.  ``batch=True`` (default) sends runs that differ only in scenario overrides
    to ``simulate_batch`` in one call (measured, warm caches, full plan: 4.2-4.7 s of
    simulation against 7.3 s run by run).  ``progress=True`` draws a
    :class:`ProgressBar` on stderr.  ``workers > 1``
    runs the work in that many forked processes: the unit of work is every run of one
    scenario and controller (they share compiled functions), largest first.
    """
    if simulate is None:
        simulate, default_batch = _default_simulators()
        if simulate_batch is None:
            simulate_batch = default_batch
    scenarios: dict[str, Scenario] = {}
    for spec in plan:
        if spec.scenario not in scenarios:
            scenarios[spec.scenario] = load_scenario(spec.scenario)
    bar = ProgressBar(len(plan)) if progress is True else (progress or None)
    records: dict[str, RunRecord] = {}
    t0 = time.perf_counter()
    groups = _batch_groups(plan) if (batch and simulate_batch is not None) else [[s] for s in plan]
    units: dict[tuple[str, str], list[list[RunSpec]]] = {}
    for g in groups:
        units.setdefault((g[0].scenario, g[0].controller), []).append(g)
    unit_list = sorted(units.values(), key=lambda u: -_unit_cost(u, scenarios))

    def take(recs: list[tuple[str, RunRecord]]) -> None:
        for ident, rec in recs:
            records[ident] = rec
            if bar:
                bar.update(1, rec.spec.key)

    global _UNIT_STATE
    ctx = None
    if workers > 1 and len(unit_list) > 1:
        import multiprocessing as mp  # noqa: PLC0415

        if "fork" in mp.get_all_start_methods():
            ctx = mp.get_context("fork")
    try:
        if ctx is not None:
            _UNIT_STATE = (unit_list, scenarios, simulate, simulate_batch)
            with ctx.Pool(min(workers, len(unit_list))) as pool:
                for recs in pool.imap_unordered(_run_unit_index, range(len(unit_list)), chunksize=1):
                    take(recs)
        else:
            for unit in unit_list:
                take(_run_unit(unit, scenarios, simulate, simulate_batch))
    finally:
        _UNIT_STATE = None
        if bar:
            bar.close()
    study = Study([records[s.identity()] for s in plan], scenarios, quick=quick)
    study.timings["simulation"] = time.perf_counter() - t0
    return study


_UNIT_STATE: tuple | None = None


def _unit_cost(unit: list[list[RunSpec]], scenarios: Mapping[str, Scenario]) -> float:
    cost = 0.0
    for g in unit:
        sc = scenarios[g[0].scenario]
        dt = g[0].overrides_dict().get("dt", sc.dt)
        cost += 1.0 + len(g) * sc.T / dt / 20000.0  # a build per group, plus the steps
    return cost


def _run_unit_index(i: int) -> list[tuple[str, RunRecord]]:
    unit_list, scenarios, simulate, simulate_batch = _UNIT_STATE
    return _run_unit(unit_list[i], scenarios, simulate, simulate_batch)


def _run_unit(unit: list[list[RunSpec]], scenarios, simulate, simulate_batch) -> list[tuple[str, RunRecord]]:
    out = []
    for group in unit:
        if len(group) > 1 and simulate_batch is not None:
            got = _run_batch(group, scenarios, simulate_batch)
            if got is not None:
                out += [(spec.identity(), rec) for spec, rec in zip(group, got)]
                continue
        out += [(spec.identity(), _run_one(spec, scenarios, simulate)) for spec in group]
    return out


def _scenario_for(spec: RunSpec, scenarios: Mapping[str, Scenario]) -> Scenario:
    sc = scenarios[spec.scenario]
    ov = spec.overrides_dict()
    return sc.with_overrides(ov) if ov else sc


def _run_one(spec: RunSpec, scenarios: Mapping[str, Scenario], simulate: Callable) -> RunRecord:
    t = time.perf_counter()
    scenario = None
    try:
        scenario = _scenario_for(spec, scenarios)
        result = simulate(scenario=scenario, controller=spec.controller, **spec.simulate_options())
        err = None
    except Exception as exc:  # noqa: BLE001 - a failed run is reported, not raised
        result, err = None, exc
    return _record(spec, result, err, time.perf_counter() - t, scenario)


def _run_batch(group: Sequence[RunSpec], scenarios: Mapping[str, Scenario],
               simulate_batch: Callable) -> list[RunRecord] | None:
    """One ``simulate_batch(scenario=, controller=, variations=[overrides...], **options)`` call
    for runs that differ only in overrides (None: not batchable; the caller then runs them
    one by one, which also records any error run by run)."""
    spec0 = group[0]
    try:
        scs = [_scenario_for(s, scenarios) for s in group]
    except Exception:  # noqa: BLE001 - invalid overrides: report them run by run
        return None
    if len({(s.dt, s.n_steps) for s in scs}) != 1:
        return None  # a batch shares the time grid
    t = time.perf_counter()
    try:
        results = list(simulate_batch(scenario=scenarios[spec0.scenario], controller=spec0.controller,
                                      variations=[s.overrides_dict() for s in group],
                                      **spec0.simulate_options()))
    except Exception:  # noqa: BLE001 - fall back to single runs, which record the error
        return None
    if len(results) != len(group):
        return None
    wall = (time.perf_counter() - t) / len(group)
    out = []
    for spec, sc, res in zip(group, scs, results):
        if isinstance(res, BaseException):
            out.append(_record(spec, None, res, wall, sc))
        else:
            out.append(_record(spec, res, None, wall, sc))
    return out


def parse_selection(values: Iterable[str] | None) -> list[str] | None:
    """``--scenario a,b --scenario c`` -> ``["a", "b", "c"]`` (None when not given)."""
    if not values:
        return None
    out: list[str] = []
    for v in values:
        out.extend(x.strip() for x in str(v).split(",") if x.strip())
    return list(dict.fromkeys(out)) or None
