"""``python -m derivation [--out DIR] [--model NAME ...] [--jobs N]``: regenerate the derivation.

Writes ``derivation.md``, ``derived.json``, ``errata.json`` and ``errata.md`` into DIR
(default ``reports/derivation``, relative to the working directory) as one set, with the
toolbox's output writer (:class:`toolbox.core.outputs.OutputSet`): only these four names
are created or replaced, other files in DIR are left alone, a failure leaves the previous
set complete.

Exit codes: 0 done; 2 bad input (an unknown model name, ``--jobs`` out of range, an
unusable ``--out`` -- all named at once, before any derivation -- or an ill-posed
model); 130 interrupted (Ctrl-C stops the workers at once, one line on stderr).

Worker processes (``--jobs`` > 1) never outlive this process: on Linux each asks the
kernel to kill it when its parent dies (``prctl(PR_SET_PDEATHSIG, SIGKILL)``), and every
worker also watches its parent id and exits when it changes (other systems; and the
window before the ``prctl`` call).  Workers ignore SIGINT; the parent kills them.
"""
from __future__ import annotations

import argparse
import os
import signal
import sys
import threading
import time
from concurrent.futures import ProcessPoolExecutor
from pathlib import Path

DEFAULT_OUT = Path("reports") / "derivation"
FILES = ("derived.json", "errata.json", "errata.md", "derivation.md")
MAX_JOBS = 256
PR_SET_PDEATHSIG = 1


def _robot(ref: str):
    """The RobotModel of a registry name or a factory reference ``module:function`` /
    ``path/to/robot.py:function`` (:func:`toolbox.model.loader.load_model`: checked)."""
    from . import models

    from .loading import load_reference

    known = models.registry()
    if ref in known:
        return known[ref]()
    return models.check_model(load_reference(ref))


def _one_model(name: str):
    """Derive one model and compare it with the paper (runs in a worker process)."""
    from .derive import derive
    from .errata import errata
    from .export import model_outputs

    from . import models

    t0 = time.perf_counter()
    robot = _robot(name)
    d = derive(robot)
    # the printed paper's equations are its robot's: only the built-in models are compared with them
    out = model_outputs(d, errata(d) if name in models.registry() else [])
    name = robot.name
    return name, time.perf_counter() - t0, out


def _die_with_parent(parent: int) -> None:
    """Worker initializer: never outlive ``parent`` (see the module doc); ignore Ctrl-C."""
    signal.signal(signal.SIGINT, signal.SIG_IGN)
    if sys.platform.startswith("linux"):
        try:
            import ctypes

            libc = ctypes.CDLL(None, use_errno=True)
            libc.prctl(PR_SET_PDEATHSIG, signal.SIGKILL, 0, 0, 0)
        except (OSError, AttributeError):  # pragma: no cover - no libc prctl: the watcher below suffices
            pass
    if os.getppid() != parent:  # the parent died before prctl took effect
        os._exit(1)

    def watch() -> None:
        while True:
            time.sleep(0.5)
            if os.getppid() != parent:
                os._exit(1)

    threading.Thread(target=watch, name="parent-watch", daemon=True).start()


def _kill_workers(pool: ProcessPoolExecutor) -> None:
    for proc in list(getattr(pool, "_processes", {}).values()):
        try:
            proc.kill()
        except (OSError, ValueError, AttributeError):
            pass
    pool.shutdown(wait=False, cancel_futures=True)


def _derive_all(names: list[str], jobs: int, known) -> list:
    if jobs <= 1:
        return [_one_model(n) for n in names]
    # largest models first (they take longest), results kept in the requested order
    order = sorted(names, key=lambda n: -len(known[n]().coordinates) if n in known else 0)
    pool = ProcessPoolExecutor(max_workers=jobs, initializer=_die_with_parent, initargs=(os.getpid(),))
    try:
        futures = {n: pool.submit(_one_model, n) for n in order}
        results = [futures[n].result() for n in names]
    except BaseException:
        _kill_workers(pool)
        raise
    pool.shutdown(wait=True)
    return results


def main(argv: list[str] | None = None) -> int:
    from toolbox.core.outputs import OutputSet

    from . import models

    known = models.registry()
    parser = argparse.ArgumentParser(prog="python -m derivation", description=__doc__.splitlines()[0])
    parser.add_argument("--out", type=str, default=str(DEFAULT_OUT),
                        help=f"output directory (default: {DEFAULT_OUT}); only the four files above are replaced")
    parser.add_argument("--model", nargs="+", metavar="MODEL",
                        help=f"models to derive: registry names (default: all: {', '.join(known)}) or factories "
                             "module:function / path/to/robot.py:function returning a RobotModel")
    parser.add_argument("--quiet", action="store_true", help="no progress messages")
    parser.add_argument("--jobs", type=int, default=None,
                        help=f"worker processes, 1..{MAX_JOBS} (default: one per core)")
    args = parser.parse_args(argv)
    names = args.model or list(known)
    problems = []
    from .loading import is_reference

    for n in names:
        if n in known:
            continue
        if not is_reference(n):
            problems.append(f"unknown model {n!r}; known models: {', '.join(known)} (or a factory "
                            "module:function / path/to/robot.py:function)")
            continue
        try:
            _robot(n)  # checked before any derivation: every problem of the model named
        except ValueError as exc:  # derivation.loading.ReferenceProblem, derivation.model.ModelError
            problems += getattr(exc, "problems", None) or [str(exc)]
    if args.jobs is not None and not 1 <= args.jobs <= MAX_JOBS:
        problems.append(f"--jobs must be between 1 and {MAX_JOBS}, got {args.jobs}")
    outputs = OutputSet(args.out, files=FILES)
    problems += outputs.problems()  # before any derivation
    if problems:
        print("error: " + ("\n  - ".join(["invalid input:", *problems]) if len(problems) > 1 else problems[0]),
              file=sys.stderr)
        return 2
    from .export import render_outputs

    start = time.perf_counter()
    jobs = min(len(names), args.jobs or os.cpu_count() or 1)
    try:
        results = _derive_all(names, jobs, known)
        outs = {}
        for name, seconds, out in results:
            outs[name] = out
            if not args.quiet:
                print(f"derived {name} (with errata) in {seconds:.1f} s", file=sys.stderr)
        files = render_outputs(outs)
        outputs.write(files)
    except KeyboardInterrupt:
        print(f"interrupted: python -m derivation stopped; {args.out} unchanged", file=sys.stderr)
        return 130
    except ValueError as exc:  # an ill-posed model, or an unwritable --out (UsageError)
        print(f"error: {exc}", file=sys.stderr)
        return 2
    if not args.quiet:
        print(f"wrote {', '.join(files)} to {args.out} in {time.perf_counter() - start:.1f} s", file=sys.stderr)
    return 0


if __name__ == "__main__":
    sys.exit(main())
