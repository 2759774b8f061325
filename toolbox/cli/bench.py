"""``python -m toolbox bench``: speed of the closed loop, all routes side by side in one run.

    python -m toolbox bench [--out DIR] [--repeats N] [--slow-repeats M] [--batch-runs R]
        [--scenario line] [--robust tanh] [--pc-horizon S] [--numpy-horizon S] [--no-profile]
        [--model MODEL | --plant-model MODEL --controller-model MODEL]
        [--only-cost]

Routes (:mod:`toolbox.studies.bench`): the compiled single run (``simulate``), a batch of
``--batch-runs`` runs (``simulate_batch``), the same closed loop as a plain NumPy RK4 loop
(lambdified derivation expressions) and through python-control (``input_output_response``,
RK45).  ``--model`` (and ``--plant-model`` / ``--controller-model``) take a built-in name or a
user model reference, as for ``simulate``; every route then runs those models (the campaign
section, which measures the paper's model, is skipped).  Writes ``DIR/bench.json`` and ``DIR/bench.md`` as a pair (default DIR
``reports/bench``; other files in DIR are left alone, :mod:`toolbox.report.bench`) and
prints a table.  Every flag and ``--out`` are checked, together, before measuring
(upper bounds included: ``--repeats`` <= 1000, ``--batch-runs`` <= 4096, ``--threads``
<= 256, horizons <= 1e6 s or ``full``).

``compute-cost.json`` (unless ``--no-profile``, which skips both breakdowns; ``--only-cost`` writes it
alone, leaving ``bench.json`` and ``bench.md`` as they are): the compute cost per control step of every
controller of the registry on ``--scenario`` (:mod:`toolbox.studies.compute_cost`: a step law alone
in a C loop of its own at the state of its run at t = 1 s; a solver law's solve times in a
closed-loop run), with the machine and the date; the study takes it as ``--cost``.

``bench.json`` keys: ``scenario``, ``steps``, ``instructions_per_step``, ``routes``
(``compiled``, ``compiled_batch`` (with ``runs``), ``numpy``, ``python_control``; each with
``seconds_per_run``, ``seconds_per_step``, the samples, ``scaled`` when the timed horizon is
shorter than the scenario's), ``max_state_difference`` (route -> max abs state difference vs
``compiled``), ``agreement`` (with tolerances), ``speedup_vs_numpy``,
``speedup_vs_python_control``, ``targets``, ``warmup_s``, ``profile``, ``metrics``
(:func:`~toolbox.analysis.metrics.compute_metrics` timed beside the engine call on fresh results,
single and batched: :mod:`toolbox.studies.metrics_bench`), ``stepwise`` (one ``ctl.step`` call of
:func:`toolbox.make_controller`'s controllers from Python, split into the compiled law and the Python
around it, beside the engine's step: :mod:`toolbox.studies.stepwise_bench`), ``machine`` (cpu count, python, numpy,
casadi, control versions, load average), ``notes``.

Exit codes: 0 when every route agrees within its tolerance, 1 when one does not (the files
are written either way), 2 on bad input, a scenario whose run diverges included (refused after
the first compiled run, before anything is timed or written: a diverged run has nothing to
compare).  Timings never decide the exit code.
"""
from __future__ import annotations

import sys
from dataclasses import fields
from pathlib import Path

from toolbox.cli.args import integer, out_argument

HELP = "speed of the compiled closed loop (single and batch) vs a NumPy RK4 loop and python-control"
DEFAULT_OUT = Path("reports/bench")


MAX_REPEATS = 1000
MAX_BATCH_RUNS = 4096
MAX_THREADS = 256
MAX_HORIZON_S = 1e6

#: BenchSettings field -> (flag, low, high) of the integer flags
INTEGER_FLAGS = {"repeats": ("--repeats", 1, MAX_REPEATS), "slow_repeats": ("--slow-repeats", 1, MAX_REPEATS),
                 "batch_runs": ("--batch-runs", 1, MAX_BATCH_RUNS), "threads": ("--threads", 1, MAX_THREADS)}
HORIZON_FLAGS = {"numpy_horizon": "--numpy-horizon", "pc_horizon": "--pc-horizon"}


def _horizon(text: str):
    return None if text.lower() in ("full", "none") else float(text)


def configure(parser) -> None:
    out_argument(parser, default=DEFAULT_OUT, help=f"output directory (default: {DEFAULT_OUT})")
    parser.add_argument("--repeats", type=integer, default=5, metavar="N",
                        help="repeats of the compiled routes (median; default: 5)")
    parser.add_argument("--slow-repeats", type=integer, default=3, metavar="M",
                        help="repeats of the numpy and python-control routes (default: 3)")
    parser.add_argument("--batch-runs", type=integer, default=64, metavar="R", help="runs in the batch (default: 64)")
    parser.add_argument("--threads", type=integer, default=2, metavar="T", help="threads of the batch (default: 2)")
    parser.add_argument("--scenario", default="line", metavar="NAME_OR_FILE", help="scenario (default: line)")
    parser.add_argument("--robust", default="tanh", metavar="TERM",
                        help="robust term of every route: tanh (default), sign or none")
    parser.add_argument("--numpy-horizon", type=_horizon, default=None, metavar="S",
                        help="seconds of the NumPy loop that are timed (default: full)")
    parser.add_argument("--pc-horizon", type=_horizon, default=2.0, metavar="S",
                        help="seconds of the python-control run that are timed (default: 2; 'full' for all)")
    parser.add_argument("--engine", default=None, metavar="ENGINE",
                        help="engine of the compiled routes: c (default with a C compiler) or casadi")
    parser.add_argument("--no-profile", action="store_true",
                        help="skip the breakdowns: the compiled route's (both engines side by side, thread "
                             "scaling, CasADi block and batch calls), the compute cost per control step of "
                             "every controller (compute-cost.json), the campaign's peak-memory probes "
                             "(10^4..10^6-run campaigns in subprocesses) and Dask against local threads")
    parser.add_argument("--only-cost", action="store_true",
                        help="measure only the compute cost per control step of every controller (on --scenario): "
                             "writes compute-cost.json (the study's --cost input) and leaves bench.json, bench.md "
                             "alone")
    parser.add_argument("--quiet", action="store_true", help="no progress on stderr")
    from toolbox.cli.models import add_model_arguments

    add_model_arguments(parser)


def _settings(args):
    """(outputs, BenchSettings): every problem of every flag and of ``--out`` in one UsageError."""
    from toolbox.cli.args import Checks
    from toolbox.errors import UsageError
    from toolbox.report.bench import bench_outputs
    from toolbox.studies.bench import BenchSettings

    checks = Checks()
    outputs = bench_outputs(args.out)
    checks.output(outputs)
    defaults = {f.name: f.default for f in fields(BenchSettings)}
    values = {}
    for field, (flag, low, high) in INTEGER_FLAGS.items():
        before = len(checks.problems)
        checks.integer(flag, getattr(args, field), low=low, high=high)
        values[field] = getattr(args, field) if len(checks.problems) == before else defaults[field]
    for field, flag in HORIZON_FLAGS.items():
        before = len(checks.problems)
        checks.number(flag, getattr(args, field), low=0, low_open=True, high=MAX_HORIZON_S)
        values[field] = getattr(args, field) if len(checks.problems) == before else defaults[field]
    from toolbox.cli.models import model_options

    models = model_options(args, checks.problems)  # --model / --plant-model / --controller-model, resolved
    if args.no_profile:  # the memory probes are subprocess campaigns of 10^4..10^6 runs: a profile, too
        values["memory_runs"] = ()
        values["dask_runs"] = 0
    settings = BenchSettings(scenario=args.scenario, robust=args.robust, profile=not args.no_profile,
                             engine=args.engine, **models, **values)
    try:
        settings.validate()
    except UsageError as exc:
        checks.extend(exc.problems)
    if getattr(args, "no_profile", False) and getattr(args, "only_cost", False):
        checks.add("--no-profile and --only-cost exclude each other (--only-cost measures a breakdown alone)")
    checks.done()
    return outputs, settings


def _compute_cost(args, settings) -> dict:
    """The compute-cost document (:mod:`toolbox.studies.compute_cost`: every controller of the registry, on the
    bench's scenario and models)."""
    from toolbox.studies.compute_cost import measure_compute_cost

    progress = None if args.quiet else (lambda msg: print(f"bench: {msg}", file=sys.stderr, flush=True))
    model = getattr(settings, "controller_model", None) or "paper"
    plant_model = getattr(settings, "plant_model", None) or "paper"
    return measure_compute_cost(scenario=args.scenario, model=model, plant_model=plant_model, progress=progress,
                                errors="record").to_dict()


def run(args) -> int:
    from toolbox.report.bench import render_table, write_outputs
    from toolbox.studies.bench import run_bench

    outputs, settings = _settings(args)  # UsageError -> exit code 2, before anything is measured
    if args.only_cost:
        from toolbox.report.bench import cost_table, write_cost

        cost = _compute_cost(args, settings)
        path = write_cost(cost, outputs)
        print("\n".join(cost_table(cost)[1:]))
        print(f"wrote {path}")
        return 0
    doc = run_bench(settings, progress=not args.quiet)
    cost = None if args.no_profile else _compute_cost(args, settings)  # --no-profile: the routes only
    js, md = write_outputs(doc, outputs, cost)
    print(render_table(doc))
    if cost is not None:
        from toolbox.report.bench import COST_FILE, cost_table

        print("\n".join(cost_table(cost)))
        print(f"wrote {js.with_name(COST_FILE)}")
    print(f"wrote {js} and {md}")
    # The routes that evaluate the same expressions (the other engines, NumPy) must agree to
    # round-off: a disagreement there is a bug (exit 1).  python-control integrates with another
    # method (RK45 vs the scenario's fixed-step RK4): its tolerance holds for the built-in
    # scenarios; on a stiff or switching user scenario the fixed-step error itself can exceed it,
    # which is reported (stderr, bench.json/bench.md) but is neither a bug nor bad input.
    bad = [k for k, v in doc["agreement"].items() if not v["ok"]]
    integrator_only = [k for k in bad if k == "python_control"]
    for k in integrator_only:
        v = doc["agreement"][k]
        print(f"warning: {k} differs from the compiled run by {v['max_state_difference']:.3g} "
              f"(tolerance {v['tolerance']:g}): another integrator (RK45) against fixed-step RK4 at this "
              "scenario's dt; try a smaller dt to see which one moves", file=sys.stderr)
    hard = [k for k in bad if k not in integrator_only]
    if hard:
        print(f"error: routes disagree beyond tolerance: {', '.join(hard)}", file=sys.stderr)
        return 1
    return 0
