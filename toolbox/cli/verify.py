"""``python -m toolbox verify``: numerical verification of the Lyapunov decrease (section 2.3).

Region checks (sampling + IPOPT search of L_dot over a box) and, along the paper's
runs, L(t) and the exact L_dot(t).  Writes ``verify.json``, ``verify.md`` and its
figures (``region_checks.png``, ``region_layer_*.png``, ``L_*.png``) into ``--out``
(default ``reports/lyapunov``) as one set (:mod:`toolbox.report.verify`); other files
in the folder are left alone.  Every flag and ``--out`` are checked, together, before
the computation.
"""
from __future__ import annotations

import argparse
import math
import sys
from pathlib import Path

HELP = "numerical verification of the Lyapunov decrease: region sampling, IPOPT search, trajectories"
DEFAULT_OUT = Path("reports/lyapunov")


from toolbox.cli.args import integer as _int, out_argument

MAX_SAMPLES = 5_000_000  # points per region check held in memory at once (~0.1 kB each)
MAX_STARTS = 1000
MAX_THREADS = 256
MAX_SEED = 2 ** 63 - 1
MAX_BUDGET = 10_000_000


def configure(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("--controller", nargs="+", metavar="NAME",
                        help="controllers with a learning law: nn, nn-printed (default: both)")
    parser.add_argument("--scenario", nargs="+", metavar="NAME",
                        help="scenarios for the trajectory checks (default: line circle ellipse)")
    out_argument(parser, default=DEFAULT_OUT, help=f"output directory (default {DEFAULT_OUT})")
    parser.add_argument("--samples", type=_int, default=1_000_000, help="points per region check (default 1e6)")
    parser.add_argument("--starts", type=_int, default=8,
                        help="IPOPT starts per sign orthant: this many best samples and this many random (default 8)")
    parser.add_argument("--seed", type=_int, default=0, help="random seed (default 0)")
    parser.add_argument("--tol-rel", type=float, default=1e-9,
                        help="violation when L_dot > tol_rel * scale + tol_abs (default 1e-9)")
    parser.add_argument("--tol-abs", type=float, default=1e-12, help="see --tol-rel (default 1e-12)")
    parser.add_argument("--vr-min", type=float, default=None, help="smallest reference speed of the region (default 0.1)")
    parser.add_argument("--vr-max", type=float, default=None, help="largest reference speed (default 1.5)")
    parser.add_argument("--bd", type=float, default=None,
                        help="disturbance bound |taud_i| <= b_d of the region (default 0.8; must be < k_d)")
    parser.add_argument("--phit-bound", type=float, default=None, help="|phitilde_i| bound (default 20)")
    parser.add_argument("--epsilon", type=float, default=0.05, help="tanh boundary layer of the tanh check (default 0.05)")
    parser.add_argument("--allow-outside-assumptions", action="store_true",
                        help="accept a region with v_r_min <= 0 or b_d >= k_d (the proof's assumptions fail there)")
    parser.add_argument("--gains-scenario", default=None,
                        help="scenario whose gains and parameters the region checks use (default: the first "
                             "--scenario given, else line)")
    from toolbox.cli.models import REFERENCE_HELP

    parser.add_argument("--model", default="paper", help=f"robot model of the derivation: {REFERENCE_HELP} "
                                                         "(default paper)")
    parser.add_argument("--threads", type=_int, default=2, help="threads of the batched evaluation (default 2)")
    parser.add_argument("--no-region", action="store_true", help="skip the region checks")
    parser.add_argument("--no-trajectories", action="store_true", help="skip the trajectory checks")
    parser.add_argument("--no-remedies", action="store_true",
                        help="skip the Lyapunov checks of the learning-law remedies (projection, freeze)")
    parser.add_argument("--no-figures", action="store_true", help="write no figures")
    parser.add_argument("--quiet", action="store_true", help="no progress messages")
    parser.add_argument("--certify", action="store_true",
                        help="also prove or refute L_dot <= 0 on each check's box by interval branch-and-bound "
                             "(python-flint); writes certificate-<condition>.json.gz")
    parser.add_argument("--budget", type=_int, default=2000,
                        help="boxes evaluated per certificate (default 2000)")
    parser.add_argument("--alpha", default="1/64",
                        help="certify L_dot <= -alpha * (sum of the decomposition's squares), an exact rational "
                             ">= 0 (default 1/64)")
    parser.add_argument("--ultimate", action="store_true",
                        help="with --certify: where the decrease is not certified, a certified level c with "
                             "L_dot < 0 on {L > c} and the tracking-error bound it gives (same --budget)")
    parser.add_argument("--check-certificate", metavar="FILE", default=None,
                        help="re-verify a certificate file independently and exit (0: it verifies, 2: rejected)")


def _settings(args):
    from toolbox.analysis.region import Region
    from toolbox.analysis.verify import CONTROLLERS, PAPER_SCENARIOS, VerifySettings
    from toolbox.cli.args import Checks
    from toolbox.errors import UsageError
    from toolbox.model.scenario import ScenarioError, list_scenarios, load_scenario
    from toolbox.report.verify import verify_outputs

    checks = Checks()
    outputs = verify_outputs(args.out)
    checks.output(outputs)
    problems = checks.problems
    controllers = tuple(args.controller or CONTROLLERS)
    for c in controllers:
        if c not in CONTROLLERS:
            problems.append(f"unknown controller {c!r}; valid (controllers with a learning law): "
                            f"{', '.join(CONTROLLERS)}")
    scenarios = tuple(args.scenario or PAPER_SCENARIOS)
    for s in scenarios:
        if s not in list_scenarios() and not s.endswith(".toml"):
            problems.append(f"unknown scenario {s!r}; valid: {', '.join(list_scenarios())} (or a .toml path)")
        elif not args.no_trajectories:
            try:
                load_scenario(s)
            except (UsageError, ScenarioError) as exc:
                problems.extend(f"--scenario {s}: {p}" for p in exc.problems)
    for name in ("tol_rel", "tol_abs"):
        v = getattr(args, name)
        if not (math.isfinite(v) and v >= 0):
            problems.append(f"--{name.replace('_', '-')} must be a finite number >= 0, got {v!r}")
    checks.integer("--samples", args.samples, low=1, high=MAX_SAMPLES)
    checks.integer("--starts", args.starts, low=0, high=MAX_STARTS)
    checks.integer("--threads", args.threads, low=1, high=MAX_THREADS)
    checks.integer("--seed", args.seed, low=0, high=MAX_SEED)
    checks.integer("--budget", args.budget, low=1, high=MAX_BUDGET)
    if args.ultimate and not args.certify:
        problems.append("--ultimate needs --certify")
    from fractions import Fraction

    try:
        alpha = Fraction(args.alpha)
        if alpha < 0:
            problems.append(f"--alpha must be >= 0, got {args.alpha!r}")
    except (ValueError, ZeroDivisionError):
        problems.append(f"--alpha must be an exact rational such as 1/64 or 0.01, got {args.alpha!r}")
    if not (math.isfinite(args.epsilon) and args.epsilon > 0):
        problems.append(f"--epsilon must be a finite number > 0, got {args.epsilon!r}")
    from toolbox.cli.models import resolve_one

    model = resolve_one("--model", args.model, problems)
    gains_scenario = None
    # the region checks take the gains of the scenario the user names (the first --scenario)
    gains_name = args.gains_scenario or (args.scenario[0] if args.scenario else "line")
    try:
        gains_scenario = load_scenario(gains_name)
    except (UsageError, ScenarioError) as exc:
        problems.extend(f"--gains-scenario: {p}" for p in exc.problems)
    region = None
    if gains_scenario is not None:
        changes = {k: v for k, v in (("v_r_min", args.vr_min), ("v_r_max", args.vr_max), ("b_d", args.bd),
                                     ("phit_bound", args.phit_bound)) if v is not None}
        try:
            region = Region(kd=gains_scenario.gains.kd, allow_outside_assumptions=args.allow_outside_assumptions,
                            **changes)
        except UsageError as exc:
            problems.extend(exc.problems)
    checks.done()
    return outputs, VerifySettings(controllers=controllers, scenarios=scenarios, samples=args.samples, seed=args.seed,
                          starts=args.starts, tol_rel=args.tol_rel, tol_abs=args.tol_abs, region=region,
                          gains_scenario=gains_name, model=model, epsilon=args.epsilon,
                          threads=args.threads, region_checks=not args.no_region,
                          trajectories=not args.no_trajectories, remedies=not args.no_remedies)


def _check_certificate(path: str) -> int:
    from toolbox.analysis.certificate_check import check_certificate

    res = check_certificate(path)  # a CertificateError (UsageError) when rejected: exit 2
    vf = res["volume_fraction"]
    print(f"certificate {path} verifies: {res['label']}: {res['verdict']} "
          f"(leaves {', '.join(f'{k} {v}' for k, v in res['leaves'].items())}; volume "
          f"{', '.join(f'{k} {100 * v:.4g} %' for k, v in vf.items())})"
          + (f"; L_dot is {res['bound_to']}" if res["bound_to"] else ""))
    return 0


def run(args) -> int:
    if args.check_certificate is not None:
        return _check_certificate(args.check_certificate)
    outputs, settings = _settings(args)  # every problem at once, --out included, before computing
    from toolbox.analysis.verify import run_verify
    from toolbox.report.verify import write_report

    say = (lambda msg: None) if args.quiet else (lambda msg: print(msg, file=sys.stderr, flush=True))
    if args.certify:
        from toolbox.analysis.certify import _flint

        _flint()  # python-flint installed? (a UsageError before the computation)
    result = run_verify(settings, progress=say)
    certificates = None
    if args.certify:
        from fractions import Fraction

        from toolbox.analysis.certify import certify_run

        certificates = certify_run(result, budget=args.budget, alpha=Fraction(args.alpha), progress=say,
                                   ultimate=args.ultimate)
        for c in certificates:
            print(f"{'certificate':>10}  {c['summary']['label']:<52} {c['summary']['verdict']:<10} "
                  f"leaves {c['summary']['leaves']}")
    command = "python -m toolbox verify " + " ".join(sys.argv[2:]) if sys.argv[1:2] == ["verify"] else ""
    out = write_report(result, outputs, command=command.strip(), figures=not args.no_figures,
                       certificates=certificates)
    for c in result.checks:
        print(f"{c['controller']:>10}  {c['condition']['label']:<52} max L_dot = {c['max_L_dot']:+.4g}  "
              f"{c['verdict']}")
    for tr in result.trajectories:
        print(f"{tr['scenario']:>8} / {tr['controller']:<10} fraction L_dot > tol = "
              f"{tr['fraction_L_dot_positive']:.4g}, max L_dot = {tr['max_L_dot']:+.4g}, "
              f"L(0) = {tr['L0']:.4g}, L(T) = {tr['L_final']:.4g}")
    print(f"wrote {out / 'verify.md'} and {out / 'verify.json'}")
    return 0  # verdicts are findings, not failures: 0 whenever the run completed
