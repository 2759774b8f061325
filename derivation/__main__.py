"""``python -m derivation [--out DIR] [--model NAME ...]``: regenerate the derivation.

Writes ``derivation.md``, ``derived.json``, ``errata.json`` and ``errata.md``
into DIR (default ``reports/derivation/``).  Bad input (an unknown model name,
an ill-posed model) is reported as a message with exit code 2.
"""
from __future__ import annotations

import argparse
import os
import sys
from concurrent.futures import ProcessPoolExecutor
import time
from pathlib import Path

DEFAULT_OUT = Path(__file__).resolve().parent.parent / "reports" / "derivation"


def _one_model(name: str):
    """Derive one model and compare it with the paper (runs in a worker process)."""
    from . import models
    from .derive import derive
    from .errata import errata
    from .export import model_outputs

    t0 = time.perf_counter()
    d = derive(models.registry()[name]())
    out = model_outputs(d, errata(d))
    return name, time.perf_counter() - t0, out


def main(argv: list[str] | None = None) -> int:
    from . import models

    known = models.registry()
    parser = argparse.ArgumentParser(prog="python -m derivation", description=__doc__.splitlines()[0])
    parser.add_argument("--out", type=Path, default=DEFAULT_OUT, help="output directory (default: reports/derivation)")
    parser.add_argument("--model", nargs="+", metavar="NAME", help=f"models to derive (default: all: {', '.join(known)})")
    parser.add_argument("--quiet", action="store_true", help="no progress messages")
    parser.add_argument("--jobs", type=int, default=None, help="worker processes (default: one per core)")
    args = parser.parse_args(argv)
    names = args.model or list(known)
    unknown = [n for n in names if n not in known]
    if unknown:
        print(f"error: unknown model(s) {', '.join(map(repr, unknown))}; known models: {', '.join(known)}", file=sys.stderr)
        return 2
    from .export import render_outputs, write_atomically

    start = time.perf_counter()
    jobs = min(len(names), args.jobs or os.cpu_count() or 1)
    try:
        if jobs > 1:
            # largest models first (they take longest), results kept in the requested order
            order = sorted(names, key=lambda n: -len(known[n]().coordinates))
            with ProcessPoolExecutor(max_workers=jobs) as pool:
                futures = {n: pool.submit(_one_model, n) for n in order}
                results = [futures[n].result() for n in names]
        else:
            results = [_one_model(n) for n in names]
    except ValueError as exc:
        print(f"error: {exc}", file=sys.stderr)
        return 2
    outputs = {}
    for name, seconds, out in results:
        outputs[name] = out
        if not args.quiet:
            print(f"derived {name} (with errata) in {seconds:.1f} s", file=sys.stderr)
    files = render_outputs(outputs)
    write_atomically(args.out, files)
    if not args.quiet:
        print(f"wrote {', '.join(files)} to {args.out} in {time.perf_counter() - start:.1f} s", file=sys.stderr)
    return 0


if __name__ == "__main__":
    sys.exit(main())
