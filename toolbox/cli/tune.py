"""``python -m toolbox tune SPEC.toml``: robust gain tuning over a campaign's samples.

    python -m toolbox tune SPEC.toml [--out DIR] [--resume] [--threads T] [--quiet]
        [--model MODEL] [--plant-model MODEL] [--controller-model MODEL]

Tunes the spec's free gains with CMA-ES on the tuning samples of a campaign's distribution,
keeping the proof's conditions (:mod:`toolbox.studies.tuning`; format:
``docs/tuning-format.md``), checks the chosen set with ``verify``'s region check, measures
it on the held-out samples against the paper's gains, the ``place`` / ``lqr`` designs and
an untuned controller, and writes ``report.md``, ``report.html``, ``tuning.json``,
``trace.csv``, ``provenance.json``, ``figures/`` and ``tuned/<scenario>.toml`` into
``--out`` (:mod:`toolbox.report.tuning`; only these names are replaced).  The optimiser's
state goes to ``DIR/tune-state.json`` after each generation; after a kill ``--resume``
continues from it, bit for bit (a changed spec is refused).  ``--model`` and friends take a
user robot as ``campaign`` does.  Bad input exits with 2, naming every problem.
"""
from __future__ import annotations

import shlex
import sys
import time

from toolbox.cli.args import Checks, integer, out_argument

HELP = "tune controller gains over a campaign's samples (CMA-ES), with the proof's conditions and a held-out check"
DEFAULT_OUT = "tuning"


def configure(parser) -> None:
    parser.add_argument("spec", metavar="SPEC.toml", help="the tuning spec (docs/tuning-format.md)")
    out_argument(parser, default=DEFAULT_OUT, help=f"output directory (default: {DEFAULT_OUT})")
    parser.add_argument("--resume", action="store_true", help="continue from DIR/tune-state.json")
    parser.add_argument("--threads", type=integer, default=2, metavar="T", help="engine threads (default 2)")
    parser.add_argument("--quiet", action="store_true", help="no progress bar")
    from toolbox.cli.models import add_model_arguments  # noqa: PLC0415

    add_model_arguments(parser)


def run(args) -> int:
    from toolbox.errors import UsageError  # noqa: PLC0415
    from toolbox.report import tuning as report  # noqa: PLC0415
    from toolbox.studies import tuning as T  # noqa: PLC0415

    started = time.perf_counter()
    chk = Checks()
    chk.integer("--threads", args.threads, low=1, high=256)
    outputs = report.tuning_outputs(args.out)
    chk.output(outputs)
    spec = None
    try:
        models = {key: ref for key, ref in (("plant_model", args.plant_model or args.model),
                                            ("controller_model", args.controller_model or args.model))
                  if ref is not None}
        spec = T.load_tune_spec(args.spec, models=models)
    except UsageError as exc:
        chk.extend(exc)
    chk.done()
    result = T.tune(spec, work_dir=args.out, resume=args.resume, threads=args.threads, quiet=args.quiet)
    command = "python -m toolbox tune " + " ".join(shlex.quote(a) for a in sys.argv[2:]) \
        if len(sys.argv) > 2 and sys.argv[1] == "tune" else ""
    report.write_tuning(result, outputs, command=command)
    print(f"{report.summary_line(result)} ({time.perf_counter() - started:.1f} s); wrote {args.out}/report.md")
    return 0
