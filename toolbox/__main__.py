"""``python -m toolbox <command>``: the toolbox's command line.

Each command lives in its own module ``toolbox/cli/<name>.py`` exposing
``HELP`` (one line), ``configure(parser)`` and ``run(args) -> int``; modules
are imported only when their command runs, so ``--help`` and the warm path stay
fast.

Exit codes: 0 success; 2 bad input -- a :class:`toolbox.errors.UsageError` (every
error class of the toolbox subclasses it), printed as a message naming every
problem, never a traceback; 1 an internal bug (any other exception): its traceback
is printed, it is *not* disguised as bad input; 130 interrupted (Ctrl-C); 141 the reader
of standard output went away (``... | head``: like a shell's SIGPIPE, quietly).
"""
from __future__ import annotations

import argparse
import importlib
import sys

COMMANDS = {
    "simulate": "toolbox.cli.simulate",
    "scenarios": "toolbox.cli.listing",
    "controllers": "toolbox.cli.listing",
    "codegen": "toolbox.cli.codegen",
    "bench": "toolbox.cli.bench",
    "study": "toolbox.cli.study",
    "verify": "toolbox.cli.verify",
    "linearize": "toolbox.cli.linearize",
    "fmu": "toolbox.cli.fmu",
    "campaign": "toolbox.cli.campaign",
    "tune": "toolbox.cli.tune",
}


def _load(name: str):
    try:
        return importlib.import_module(COMMANDS[name])
    except ModuleNotFoundError as exc:  # a command whose module is not built yet
        if exc.name == COMMANDS[name]:
            return None
        raise


def main(argv: list[str] | None = None) -> int:
    argv = sys.argv[1:] if argv is None else argv
    parser = argparse.ArgumentParser(prog="python -m toolbox", description=__doc__.splitlines()[0])
    sub = parser.add_subparsers(dest="command", metavar="COMMAND")
    # only the requested command's module is imported (others just get a stub entry)
    wanted = argv[0] if argv and argv[0] in COMMANDS else None
    for name in COMMANDS:
        if name == wanted:
            module = _load(name)
            if module is None:
                print(f"error: command {name!r} is not available in this build", file=sys.stderr)
                return 2
            p = sub.add_parser(name, help=getattr(module, "HELP", ""), description=getattr(module, "HELP", ""))
            if hasattr(module, "configure"):
                module.configure(p, name) if module.configure.__code__.co_argcount == 2 else module.configure(p)
        else:
            sub.add_parser(name, help=f"(run 'python -m toolbox {name} --help')")
    args = parser.parse_args(argv)
    if args.command is None:
        parser.print_help()
        return 2
    module = _load(args.command)
    from toolbox.errors import UsageError

    try:
        return int(module.run(args) or 0)
    except UsageError as exc:
        print(f"error: {exc}", file=sys.stderr)
        return 2
    except BrokenPipeError:
        # the reader closed the pipe: not a bug and not bad input.  Point stdout at devnull so
        # the interpreter's final flush does not raise a second time (Python docs, signal module).
        import os

        devnull = os.open(os.devnull, os.O_WRONLY)
        os.dup2(devnull, sys.stdout.fileno())
        return 141
    except KeyboardInterrupt:
        print(f"interrupted: python -m toolbox {args.command} stopped; outputs unchanged", file=sys.stderr)
        return 130
    except Exception:  # noqa: BLE001 - an internal bug: show it as one
        import traceback

        traceback.print_exc()
        print(f"internal error in python -m toolbox {args.command} (a bug, not bad input; please report it)",
              file=sys.stderr)
        return 1


if __name__ == "__main__":
    sys.exit(main())
