"""``python -m derivation [--out DIR] [--model NAME ...]``: regenerate the derivation.

Writes ``derivation.md``, ``derived.json``, ``errata.json`` and ``errata.md``
into DIR (default ``reports/derivation/``).  Bad input (an unknown model name,
an ill-posed model) is reported as a message with exit code 2.
"""
from __future__ import annotations

import argparse
import sys
import time
from pathlib import Path

DEFAULT_OUT = Path(__file__).resolve().parent.parent / "reports" / "derivation"


def main(argv: list[str] | None = None) -> int:
    from . import models

    known = models.registry()
    parser = argparse.ArgumentParser(prog="python -m derivation", description=__doc__.splitlines()[0])
    parser.add_argument("--out", type=Path, default=DEFAULT_OUT, help="output directory (default: reports/derivation)")
    parser.add_argument("--model", nargs="+", metavar="NAME", help=f"models to derive (default: all: {', '.join(known)})")
    parser.add_argument("--quiet", action="store_true", help="no progress messages")
    args = parser.parse_args(argv)
    names = args.model or list(known)
    unknown = [n for n in names if n not in known]
    if unknown:
        print(f"error: unknown model(s) {', '.join(map(repr, unknown))}; known models: {', '.join(known)}", file=sys.stderr)
        return 2
    from .derive import derive
    from .errata import errata
    from .export import render, write_atomically

    start = time.perf_counter()
    try:
        derivations = []
        errata_by_model = {}
        for name in names:
            t0 = time.perf_counter()
            d = derive(known[name]())
            derivations.append(d)
            errata_by_model[name] = errata(d)
            if not args.quiet:
                print(f"derived {name} in {time.perf_counter() - t0:.1f} s", file=sys.stderr)
    except ValueError as exc:
        print(f"error: {exc}", file=sys.stderr)
        return 2
    files = render(derivations, errata_by_model)
    write_atomically(args.out, files)
    if not args.quiet:
        print(f"wrote {', '.join(files)} to {args.out} in {time.perf_counter() - start:.1f} s", file=sys.stderr)
    return 0


if __name__ == "__main__":
    sys.exit(main())
