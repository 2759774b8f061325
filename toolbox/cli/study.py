"""``python -m toolbox study``: run the comparative study and write its report.

Runs every scenario with every controller and the ablations (see
:mod:`toolbox.studies.study`), then writes ``report.md``, ``report.html`` (self-contained),
``figures/``, ``metrics.json`` and ``metrics.csv`` (and ``animations/``) into
``--out`` as one set: only these names are created or replaced, other files in the
folder are left alone, and a run that fails leaves the previous report complete
(:class:`toolbox.core.outputs.OutputSet`).  ``--out`` and every flag are checked
before the first simulation.  Progress goes to stderr, a summary to stdout.

The report's inputs from the other commands are explicit: ``--errata`` (the
derivation's ``errata.json``), ``--linearization`` (``linearize``'s
``linearization.json``; its ``linearization.md`` / ``gains.md`` beside it are linked)
and ``--verify-report`` (``verify``'s ``verify.md``, linked); ``--cost`` (the bench's
``compute-cost.json``: the compute cost per control step of every controller, measured by
``python -m toolbox bench``; the study times nothing itself) has no default.  Left out, each of the other three defaults
to the folder layout of ``make study``, *next to* ``--out``: ``OUT/../derivation/errata.json``,
``OUT/../control/linearization.json``, ``OUT/../lyapunov/verify.md``, used when present;
``none`` leaves an input out.  A path given explicitly must exist.  Every input is checked
before the first simulation, the verify report too although it is only linked: its
``verify.json`` (beside the ``verify.md``) must be the document ``verify`` writes
(:func:`toolbox.report.inputs.verify_report_problems`).
"""
from __future__ import annotations

import shlex
import sys
import time
from pathlib import Path

from toolbox.cli.args import integer, out_argument

HELP = "run the comparative study (all scenarios x controllers + ablations) and write its report"
DEFAULT_OUT = Path("reports/paper-study")


def configure(parser) -> None:
    out_argument(parser, default=DEFAULT_OUT, help=f"output directory (default: {DEFAULT_OUT}); only the "
                 "report's own files in it are replaced")
    parser.add_argument("--errata", metavar="PATH", help="the derivation's errata.json (default: "
                        "OUT/../derivation/errata.json when present; 'none': no errata)")
    parser.add_argument("--linearization", metavar="PATH", help="linearize's linearization.json (default: "
                        "OUT/../control/linearization.json when present; 'none': no table)")
    parser.add_argument("--verify-report", metavar="PATH", help="verify's verify.md to link (default: "
                        "OUT/../lyapunov/verify.md when present; 'none': no link)")
    parser.add_argument("--cost", metavar="PATH",
                        help="the bench's compute-cost.json (python -m toolbox bench; make study passes "
                             "reports/bench/compute-cost.json when it exists): the section of tracking error against "
                             "compute cost per control step (default: none; the study itself times nothing)")
    parser.add_argument("--scenario", action="append", metavar="NAME",
                        help="scenario(s) to run (repeat or comma-separate; default: all)")
    parser.add_argument("--controller", action="append", metavar="NAME",
                        help="controller(s) to run (repeat or comma-separate; default: all)")
    from toolbox.cli.models import add_model_arguments

    add_model_arguments(parser, separate=False)
    parser.add_argument("--quick", action="store_true",
                        help="reduced plan: dt = 1e-2 everywhere and fewer ablations (for tests)")
    parser.add_argument("--animate", action="store_true", help="also write a GIF per scenario")
    parser.add_argument("--workers", type=integer, default=2, metavar="N",
                        help="processes drawing figures (default: 2)")
    parser.add_argument("--sim-workers", type=integer, default=1, metavar="N",
                        help="processes running simulations (default: 1; simulate_batch already uses 2 threads)")
    parser.add_argument("--no-batch", action="store_true",
                        help="run every simulation on its own (default: runs that differ only in scenario overrides "
                             "go to simulate_batch together)")
    parser.add_argument("--no-figure-cache", action="store_true",
                        help="draw every figure (default: reuse figures whose inputs are unchanged, .cache/figures)")
    parser.add_argument("--quiet", action="store_true", help="no progress bar")
    parser.add_argument("--plant", choices=("mujoco",), default=None,
                        help="'mujoco': instead of the study, the no-slip plant beside the MuJoCo contact plant at the "
                             "friction coefficients --mu (no-slip.md, no-slip.json; toolbox.cli.no_slip)")
    parser.add_argument("--mu", metavar="LIST", default=None,
                        help="with --plant mujoco: friction coefficients, comma-separated (default: 1,0.3,0.1)")


def _command(args) -> str:
    argv = sys.argv[1:]
    if argv[:1] == ["study"]:
        return "python -m toolbox " + " ".join(shlex.quote(a) for a in argv)
    parts = ["python -m toolbox study", f"--out {shlex.quote(str(args.out))}"]
    if getattr(args, "cost", None):
        parts.append(f"--cost {shlex.quote(str(args.cost))}")
    for s in args.scenario or []:
        parts.append(f"--scenario {shlex.quote(s)}")
    for c in args.controller or []:
        parts.append(f"--controller {shlex.quote(c)}")
    parts += [flag for flag, on in (("--quick", args.quick), ("--animate", args.animate), ("--no-batch", args.no_batch))
              if on]
    return " ".join(parts)


MAX_WORKERS = 64

#: the inputs of the report: flag -> (default file next to --out, what it is)
INPUTS = {
    "--errata": ("derivation/errata.json", "the derivation's errata"),
    "--linearization": ("control/linearization.json", "linearize's linearization.json"),
    "--verify-report": ("lyapunov/verify.md", "verify's report"),
}


def resolve_inputs(args, checks) -> dict[str, Path | None]:
    """{flag: path or None}: an explicit path must exist; a default one is used when present."""
    out = Path(args.out or ".").absolute()
    got: dict[str, Path | None] = {}
    for flag, (default, what) in INPUTS.items():
        raw = getattr(args, flag[2:].replace("-", "_"))
        if raw is None:
            path = out.parent / default
            got[flag] = path if path.is_file() else None
        elif raw.strip().lower() == "none":
            got[flag] = None
        elif raw == "" or not Path(raw).is_file():
            from toolbox.core.checks import missing_path

            checks.add(f"{missing_path(flag, raw)} ({what})")
            got[flag] = None
        else:
            got[flag] = Path(raw)
    return got


def run(args) -> int:
    from toolbox.cli.args import Checks, selection
    from toolbox.errors import UsageError
    from toolbox.report.study import load_compute_cost, load_errata, load_linearization, report_outputs, write_report
    from toolbox.studies.study import run_study, study_plan

    checks = Checks()
    if getattr(args, "plant", None) == "mujoco":  # the no-slip assumption (toolbox.cli.no_slip)
        from toolbox.cli import no_slip
        from toolbox.cli.models import resolve_one

        scenarios, controllers = selection(args.scenario), selection(args.controller)
        checks.names("--scenario", scenarios, kind="scenario")
        checks.names("--controller", controllers, kind="controller")
        model = resolve_one("--model", args.model, checks.problems) if args.model is not None else None
        return no_slip.run(args, checks, [s for s in scenarios or () if s], [c for c in controllers or () if c],
                           model)
    if getattr(args, "mu", None) is not None:
        checks.add("--mu needs --plant mujoco")
    outputs = report_outputs(args.out)
    checks.output(outputs)
    checks.integer("--workers", args.workers, low=1, high=MAX_WORKERS)
    checks.integer("--sim-workers", args.sim_workers, low=1, high=MAX_WORKERS)
    scenarios, controllers = selection(args.scenario), selection(args.controller)
    checks.names("--scenario", scenarios, kind="scenario")
    from toolbox.cli.models import resolve_one

    model = resolve_one("--model", args.model, checks.problems) if args.model is not None else None
    checks.names("--controller", controllers, kind="controller")
    inputs = resolve_inputs(args, checks)
    errata = linearization = None
    for flag, load in (("--errata", load_errata), ("--linearization", load_linearization)):
        if inputs[flag] is not None:
            try:
                value = load(inputs[flag])
            except UsageError as exc:
                checks.extend([f"{flag}: {p}" for p in exc.problems])
                continue
            if flag == "--errata":
                errata = value
            else:
                linearization = value
    if inputs["--verify-report"] is not None:  # linked, not read: checked to be verify's report
        from toolbox.report.inputs import verify_report_problems

        bad, inputs["--verify-report"] = verify_report_problems(inputs["--verify-report"])
        checks.extend([f"--verify-report: {p}" for p in bad])
    cost = None
    if args.cost is not None:
        if args.cost == "" or not Path(args.cost).is_file():
            from toolbox.core.checks import missing_path

            checks.add(f"{missing_path('--cost', args.cost)} (the bench's compute-cost.json: make bench)")
        else:
            try:
                cost = load_compute_cost(args.cost)
            except UsageError as exc:
                checks.extend([f"--cost: {p}" for p in exc.problems])
    plan = None
    try:
        plan = study_plan([s for s in scenarios or () if s] or None, [c for c in controllers or () if c] or None,
                          quick=args.quick, **({"model": model} if model else {}))
    except UsageError as exc:
        checks.extend(exc.problems)
    checks.done()  # every problem at once, before the first simulation
    lin = inputs["--linearization"]
    links = {"errata": inputs["--errata"] and inputs["--errata"].with_name("errata.md"),
             "lyapunov": inputs["--verify-report"],
             "linearize": lin and lin.with_name("linearization.md"), "gains": lin and lin.with_name("gains.md")}
    t0 = time.perf_counter()
    if not args.quiet:
        print(f"study: {len(plan)} runs{' (quick)' if args.quick else ''}", file=sys.stderr)
    study = run_study(plan, progress=not args.quiet, quick=args.quick, workers=args.sim_workers,
                      batch=not args.no_batch)
    if not args.quiet:
        print(f"study: simulations done in {study.timings['simulation']:.1f} s; drawing figures", file=sys.stderr)
    data = write_report(study, outputs, command=_command(args), animate=args.animate, workers=args.workers,
                        errata=errata, linearization=linearization, links=links, compute_cost=cost,
                        progress=not args.quiet, started=t0, figure_cache=not args.no_figure_cache)
    total = time.perf_counter() - t0
    bad = [r for r in study.records if r.status != "ok"]
    print(f"wrote {args.out}/report.md, report.html, metrics.json, metrics.csv, "
          f"{len(data.figures)} figures{', animations' if data.animations else ''}")
    print(f"{len(study.records)} runs, {len(bad)} not completed"
          + (": " + ", ".join(f"{r.spec.key} ({r.status})" for r in bad[:10]) if bad else ""))
    fs = data.figure_stats
    print("timings: " + ", ".join(f"{k} {v:.1f} s" for k, v in data.timings.items() if k != "total")
          + f"; total {total:.1f} s" + (f" (figures: {fs.get('drawn', 0)} drawn, {fs.get('cached', 0)} cached)"
                                         if fs else ""))
    return 0
