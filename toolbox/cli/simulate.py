"""``python -m toolbox simulate``: one scenario under one controller.

    python -m toolbox simulate --scenario line --controller nn [--dt 0.002]
        [--set gains.k1=2] [--set robust=tanh] [--set plant_params.d=0.1] [--out DIR]

``--set KEY=VALUE`` (repeatable): a key of :data:`toolbox.sim.simulate.SIMULATE_OPTIONS`
(``robust``, ``epsilon``, ``plant``, ``plant_model``, ``control_period``,
``plant_params.d``, ``engine`` = ``c`` | ``casadi``, ...) sets that option of :func:`toolbox.sim.simulate.simulate`;
any other key is a scenario override (``gains.k1``, ``initial.x``, ``friction``,
...).  Values are read as JSON (``2``, ``[18, 18]``, ``null``, ``true``), else as a
plain string (``tanh``).  Every problem of every ``--set`` is reported at once
(exit code 2).

With ``--out DIR`` the command writes ``DIR/result.npz``
(:meth:`~toolbox.sim.result.SimulationResult.to_npz`) and ``DIR/metrics.json``
(``{"scenario", "controller", "settings", "metrics", "result": {"file", "sha256"}}``)
as one set (:class:`toolbox.core.outputs.OutputSet`: checked before the run, other
files in DIR left alone).  The pair is consistent by construction: ``metrics.json``
records the SHA-256 of the ``result.npz`` it belongs to and is moved into place
after it, so even a kill between the two moves leaves a mismatch that
``sha256sum DIR/result.npz`` detects.  The metrics are printed to stdout either way
(JSON; non-finite numbers as ``null``, :mod:`toolbox.core.jsonio`).  ``--dt`` and
``--set dt=`` together are an error (give one).  A plausibility warning of the run (e.g. a step
coarse against the loop's fastest time constant: docs/scenario-format.md) is printed to stderr as
``warning: ...`` and recorded in ``metrics.json`` (``settings.warnings``).  A diverging run is not
an error: its metrics say so (exit code 0); bad input exits with 2.  A metric that is null for a
complete run gets a note on stderr saying why (:func:`toolbox.analysis.metrics.undefined_metrics`,
e.g. a torque variation of a run with fewer than two steps in its second half).
"""
from __future__ import annotations

import json
import sys
from pathlib import Path

from toolbox.cli.args import out_argument

HELP = "simulate one scenario under one controller; print the metrics, write metrics.json and result.npz"


def configure(parser) -> None:
    parser.add_argument("--scenario", required=True, metavar="NAME_OR_FILE",
                        help="a scenario name (python -m toolbox scenarios) or a TOML file")
    parser.add_argument("--controller", required=True, metavar="NAME",
                        help="a controller name (python -m toolbox controllers)")
    parser.add_argument("--dt", type=float, metavar="S", help="integration step (overrides the scenario's)")
    parser.add_argument("--set", action="append", default=[], metavar="KEY=VALUE", dest="sets",
                        help="a simulator option or a scenario override (repeatable)")
    from toolbox.cli.models import add_model_arguments

    add_model_arguments(parser)
    out_argument(parser, help="write result.npz and metrics.json here (other files in DIR are left alone)")


MAX_SET_DEPTH = 16  # nesting of a --set value (lists of lists, objects): far more than any option needs


def _depth(text: str) -> int:
    """Bracket nesting of JSON text, ignoring brackets inside strings (no recursion)."""
    depth = deepest = 0
    in_string = escaped = False
    for ch in text:
        if in_string:
            if escaped:
                escaped = False
            elif ch == "\\":
                escaped = True
            elif ch == '"':
                in_string = False
        elif ch == '"':
            in_string = True
        elif ch in "[{":
            depth += 1
            deepest = max(deepest, depth)
        elif ch in "]}":
            depth -= 1
    return deepest


def parse_value(text: str):
    """JSON if it parses, else the plain string.  Raises ValueError for a value nested more than
    :data:`MAX_SET_DEPTH` levels deep (JSON's parser would exhaust the recursion limit)."""
    if _depth(text) > MAX_SET_DEPTH:
        raise ValueError(f"the value is nested more than {MAX_SET_DEPTH} levels deep")
    try:
        return json.loads(text)
    except (ValueError, RecursionError):
        return text


def parse_sets(items, options) -> tuple[dict, dict, list[str]]:
    """``(simulate keyword options, scenario overrides, problems)`` from ``KEY=VALUE`` items.

    ``plant_params.NAME`` / ``controller_params.NAME`` collect into a mapping."""
    kwargs: dict = {}
    overrides: dict = {}
    problems: list[str] = []
    for item in items:
        key, sep, raw = item.partition("=")
        key = key.strip()
        if not sep or not key:
            problems.append(f"--set {item!r}: expected KEY=VALUE")
            continue
        try:
            value = parse_value(raw.strip())
        except ValueError as exc:
            problems.append(f"--set {key}: {exc}")
            continue
        head, _, rest = key.partition(".")
        if head in options and head.endswith("_params") and rest:
            kwargs.setdefault(head, {})[rest] = value
        elif key in options:
            if key.endswith("_params") and not isinstance(value, dict):
                problems.append(f"--set {key}: give {key}.NAME=VALUE or a JSON object, got {raw!r}")
                continue
            kwargs[key] = value
        else:
            overrides[key] = value
    return kwargs, overrides, problems


OUTPUT_FILES = ("result.npz", "metrics.json")  # commit order: the index (metrics.json) last


def _file_digest(path: Path) -> str:
    import hashlib

    h = hashlib.sha256()
    with open(path, "rb") as fh:
        for block in iter(lambda: fh.read(1 << 20), b""):
            h.update(block)
    return h.hexdigest()


def _override_key_problems(overrides: dict) -> list[str]:
    """Unknown ``--set`` scenario keys, checked against a built-in scenario when the requested
    one could not be loaded (so that both problems are named at once)."""
    from toolbox.errors import UsageError
    from toolbox.model.scenario import ScenarioError, list_scenarios, load_scenario

    if not overrides:
        return []
    try:
        load_scenario(list_scenarios()[0]).with_overrides(overrides)
    except (UsageError, ScenarioError) as exc:
        return [f"--set: {p}" for p in exc.problems
                if p.startswith(("unknown key", "unknown override key")) or "is not a table" in p]
    return []


def run(args) -> int:
    from toolbox.analysis.metrics import compute_metrics, undefined_metrics
    from toolbox.cli.args import Checks
    from toolbox.core import jsonio
    from toolbox.core.outputs import OutputSet
    from toolbox.errors import UsageError
    from toolbox.model.scenario import ScenarioError, load_scenario
    from toolbox.sim.simulate import SIMULATE_OPTIONS, simulate

    checks = Checks()
    outputs = OutputSet(args.out, files=OUTPUT_FILES) if args.out is not None else None
    checks.output(outputs)  # before any computation
    out_ok = not checks.problems
    kwargs, overrides, bad = parse_sets(args.sets, SIMULATE_OPTIONS)
    checks.extend(bad)
    from toolbox.cli.models import model_options

    for key, name in model_options(args, checks.problems).items():  # --model / --plant-model / ...
        if key in kwargs:
            checks.add(f"--set {key}= and a model flag both name the {key.split('_')[0]}'s model: give one")
        kwargs[key] = name
    if args.dt is not None:
        before = len(checks.problems)
        checks.number("--dt", args.dt, low=0, low_open=True)
        if "dt" in overrides:
            checks.add(f"--dt {args.dt!r} and --set dt={overrides['dt']!r} both set the step: give only one")
        elif len(checks.problems) == before:
            overrides["dt"] = args.dt
    scenario = None
    try:
        scenario = load_scenario(args.scenario)
    except (UsageError, ScenarioError) as exc:
        checks.extend(exc.problems)
        checks.extend(_override_key_problems(overrides))
    if scenario is not None and out_ok:  # simulate() validates its options, then runs: not for an unusable --out
        try:
            result = simulate(scenario=scenario, controller=args.controller, overrides=overrides, **kwargs)
        except (UsageError, ScenarioError) as exc:
            checks.extend(exc.problems)
    if checks.problems:
        from toolbox.model.controllers import CONTROLLERS

        if scenario is None and args.controller not in CONTROLLERS:
            checks.add(f"unknown controller {args.controller!r}; valid: {', '.join(CONTROLLERS)}")
        checks.done()
    metrics = compute_metrics(result)
    doc = {"scenario": result.scenario, "controller": result.controller, "settings": result.settings,
           "metrics": metrics}
    if result.solver is not None:  # an optimisation-based controller (NMPC): its solves, failures listed
        doc["solver"] = _solver_record(result)
    if outputs is not None:
        with outputs.staging() as stage:
            npz = stage.path("result.npz")
            result.to_npz(npz)
            # the pair is consistent by construction: metrics.json names the digest of the result.npz it
            # belongs to, and is moved into place after it (a mismatch is detectable: sha256sum result.npz)
            doc["result"] = {"file": "result.npz", "sha256": _file_digest(npz)}
            stage.write_json("metrics.json", doc, indent=2)
    print(jsonio.dumps(metrics, indent=2))
    for warning in result.settings.get("warnings", ()):  # also in metrics.json (settings.warnings)
        print(f"warning: {warning}", file=sys.stderr)
    if result.solver is not None:
        rec = _solver_record(result)
        print(f"solver: {rec['solver']} ({rec['method']}), {rec['n_solves']} solves, {rec['n_failed']} failed"
              + (f" (fallbacks: {rec['fallbacks']})" if rec["n_failed"] else "")
              + f"; solve time median {rec['solve_time_ms']['median']:.3g} ms, p99 {rec['solve_time_ms']['p99']:.3g}"
              f" ms, max {rec['solve_time_ms']['max']:.3g} ms; iterations median {rec['iterations_median']:g}"
              f", max {rec['iterations_max']:g}"
              + (f"; {rec['time_limit_hits']} solve(s) past the wall-time limit" if rec["time_limit_hits"] else "")
              + (f"; {rec['note']}" if rec["note"] else ""), file=sys.stderr)
    if not result.success:
        print(f"note: {result.message}", file=sys.stderr)
    else:
        for name, why in undefined_metrics(result, metrics).items():  # a null metric is never silent
            if not (name == "max_position_error_after_event" and result.event_time is None):  # by design
                print(f"note: {name} is null: {why}", file=sys.stderr)
    return 0


def _solver_record(result) -> dict:
    """The solver summary of an NMPC run and every failed control step (time, status, fallback)."""
    import numpy as np

    sv = result.solver
    times = np.asarray(sv["solve_time"], dtype=float) * 1e3
    ok = np.asarray(sv["success"], dtype=bool)
    failed = [{"t": float(sv["t"][j]), "status": sv["status"][j], "fallback": sv["fallback"][j]}
              for j in np.flatnonzero(~ok)]
    return {"solver": sv["solver"], "method": sv["method"], "note": sv.get("note", ""), "n_solves": int(ok.size),
            "n_failed": int((~ok).sum()),
            "fallbacks": {f: sum(1 for x in failed if x["fallback"] == f) for f in {x["fallback"] for x in failed}},
            "solve_time_ms": {"median": float(np.median(times)) if times.size else float("nan"),
                              "p99": float(np.percentile(times, 99)) if times.size else float("nan"),
                              "max": float(times.max()) if times.size else float("nan")},
            "iterations_median": float(np.median(sv["iterations"])) if ok.size else float("nan"),
            "iterations_max": float(np.max(sv["iterations"])) if ok.size else float("nan"),
            "time_limit_hits": int(np.sum(sv.get("time_limit_hit", ()))),
            "failed_steps": failed}
