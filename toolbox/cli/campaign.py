"""``python -m toolbox campaign SPEC.toml``: a robustness campaign and its report.

    python -m toolbox campaign SPEC.toml [--runs N] [--seed S] [--out DIR] [--workers K]
        [--scheduler local|dask|tcp://HOST:PORT] [--resume] [--keep-worst K] [--quiet]
        [--model MODEL] [--plant-model MODEL] [--controller-model MODEL]

Samples the spec's uncertain inputs (:mod:`toolbox.studies.campaign`), runs every sample
under every controller (the same samples for each: a paired comparison) through the
metrics engine in chunks, and writes ``campaign.parquet``, ``campaign.csv``,
``campaign.json``, ``provenance.json``, ``report.md``, ``report.html``, ``figures/`` and
``worst/`` into ``--out`` (:mod:`toolbox.report.campaign`; only these names are replaced).
Finished chunks go to ``DIR/chunks/`` as they complete; after a kill, ``--resume``
continues from them and gives the same table, bit for bit (a changed spec is refused).

``--scheduler dask`` starts a ``dask.distributed.LocalCluster`` of ``--workers`` workers;
``--scheduler tcp://HOST:PORT`` sends the chunks to a running Dask scheduler (start one
with ``dask scheduler``, and workers on each machine with ``dask worker tcp://HOST:8786``;
each worker needs this toolbox with its ``cluster`` extra and a C compiler, the step is
built or loaded from the worker's content-keyed cache).  The progress bar (runs/s, ETA)
is silent with ``--quiet``, under CI, or when stderr is not a terminal.  Bad input exits
with 2, naming every problem.

``--model`` / ``--plant-model`` / ``--controller-model`` take a robot model as ``simulate``
does (:mod:`toolbox.cli.models`: a built-in name, ``module:function`` or
``path/to/robot.py:function``) for every run; the model's content is part of the spec's
digest (a changed model file is another campaign for ``--resume``), and Dask workers load it
from its reference (a file path must exist on every worker machine).
"""
from __future__ import annotations

import shlex
import sys
import time

from toolbox.cli.args import Checks, integer, out_argument

HELP = "run a robustness campaign (sampled parameters x controllers) and write its table and report"
DEFAULT_OUT = "campaign"


def configure(parser) -> None:
    parser.add_argument("spec", metavar="SPEC.toml", help="the campaign spec (see toolbox.studies.campaign)")
    parser.add_argument("--runs", type=integer, metavar="N", help="samples per scenario (replaces the spec's)")
    parser.add_argument("--seed", type=integer, metavar="S", help="seed of the draws (replaces the spec's)")
    out_argument(parser, default=DEFAULT_OUT, help=f"output directory (default: {DEFAULT_OUT}); chunks go to "
                 "DIR/chunks")
    parser.add_argument("--workers", type=integer, default=1, metavar="K",
                        help="chunks run at the same time (threads locally; Dask workers with --scheduler dask)")
    parser.add_argument("--threads", type=integer, default=2, metavar="T", help="engine threads per chunk (default 2)")
    parser.add_argument("--scheduler", default="local", metavar="local|dask|tcp://HOST:PORT",
                        help="where the chunks run (default: local threads)")
    parser.add_argument("--resume", action="store_true", help="continue from the finished chunks in DIR/chunks")
    parser.add_argument("--keep-worst", type=integer, default=3, metavar="K",
                        help="re-run the K worst samples per scenario with full trajectories (default 3)")
    parser.add_argument("--engine", default="streaming", choices=("streaming", "trajectory"),
                        help="metrics engine (trajectory: full trajectories + compute_metrics, the slow check)")
    parser.add_argument("--quiet", action="store_true", help="no progress bar")
    from toolbox.cli.models import add_model_arguments  # noqa: PLC0415

    add_model_arguments(parser)


def run(args) -> int:
    from toolbox.report import campaign as report  # noqa: PLC0415
    from toolbox.studies import campaign as C  # noqa: PLC0415

    started = time.perf_counter()
    chk = Checks()
    chk.integer("--workers", args.workers, low=1, high=1024)
    chk.integer("--threads", args.threads, low=1, high=256)
    chk.integer("--keep-worst", args.keep_worst, low=0, high=100)
    C.check_scheduler(args.scheduler, chk.problems)
    outputs = report.campaign_outputs(args.out)
    chk.output(outputs)
    spec = None
    try:
        models = {key: ref for key, ref in (("plant_model", args.plant_model or args.model),
                                            ("controller_model", args.controller_model or args.model))
                  if ref is not None}
        spec = C.load_spec(args.spec, runs=args.runs, seed=args.seed, models=models)
    except Exception as exc:  # a UsageError: its problems join the others
        from toolbox.errors import UsageError  # noqa: PLC0415

        if not isinstance(exc, UsageError):
            raise
        chk.extend(exc)
    chk.done()
    result = C.run_campaign(spec, work_dir=args.out, resume=args.resume, scheduler=args.scheduler,
                            workers=args.workers, threads=args.threads, engine=args.engine, quiet=args.quiet)
    worst = C.worst_trajectories(result, args.keep_worst)
    command = "python -m toolbox campaign " + " ".join(shlex.quote(a) for a in sys.argv[2:]) \
        if len(sys.argv) > 2 and sys.argv[1] == "campaign" else ""
    report.write_campaign(result, outputs, worst=worst, command=command)
    t = result.timings
    print(f"campaign {spec.name}: {result.n_rows} runs ({t['chunks_run']} chunks run, {t['chunks_reused']} reused) "
          f"in {time.perf_counter() - started:.1f} s; wrote {args.out}/report.md, campaign.parquet, campaign.csv")
    return 0
