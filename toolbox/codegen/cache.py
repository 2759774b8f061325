"""Content-hashed cache of compiled CasADi functions.

Contract
--------
``FunctionCache(directory).get(name, key, build)`` returns a ``casadi.Function``
called ``name``.  Files live in ``directory`` under the stem ``f"{name}_{key}"``:

* ``<stem>.so``      compiled shared library (loaded with ``casadi.external``)
* ``<stem>.casadi``  the serialized Function (``Function.save``)

Lookup order:

1. ``<stem>.so`` exists -> ``casadi.external(name, path)``; ``build`` is not
   called.  This warm path needs only casadi: this module never imports SymPy.
2. otherwise the Function is taken from ``<stem>.casadi`` if present, else from
   ``build()`` (which must return a ``casadi.Function`` named ``name``); C code
   is generated into a private temporary directory inside ``directory``,
   compiled with gcc, moved into place with ``os.replace`` and loaded.
3. with no C compiler (``gcc`` not on PATH, or ``NHBOT_NO_COMPILE=1``) and no
   library on disk, the Function runs in the CasADi virtual machine, taken
   from ``<stem>.casadi`` or ``build()``; a one-line notice is printed to
   stderr once per process.  (A library already on disk is still used.)

``key`` must identify the *content* (use ``content_hash`` over everything the
function depends on: the expression source, options, casadi version...).  A
library is never rebuilt under the same file name inside one process, which
matters because ``casadi.external`` (dlopen) keeps the library first loaded
under a path: equal stems mean equal content, so the old one is still right.

Concurrency: several processes (``pytest -n 2``) may miss on the same stem at
once.  Each compiles in its own temporary directory and publishes with an
atomic ``os.replace``; a reader sees either no file or a complete one, and a
library that appears while we are building is used as is.

``stats`` counts, per cache instance: ``built`` (calls of ``build``),
``deserialized`` (Functions read from ``.casadi``), ``compiled`` (gcc runs),
``loaded`` (libraries found already on disk) and ``vm`` (Functions served by
the virtual machine).

The default directory is ``$NHBOT_CACHE`` or ``<repo root>/.cache/functions``.
"""

from __future__ import annotations

import hashlib
import os
import re
import shutil
import subprocess
import sys
import tempfile
from collections.abc import Callable
from pathlib import Path

import casadi as ca

__all__ = ["content_hash", "default_cache_dir", "compiler_available",
           "FunctionCache", "CompileError", "CFLAGS"]

# Compile flags.  Measured here (gcc 12.2, casadi 3.8.2, 2 cores shared with
# other jobs; min CPU time of 3 runs) on an n-state trigonometric system plus
# its Jacobian (bench: f, J and J*J[:,0]):
#   n=12:  4.9k instructions, 112 kB C: -O0 0.23 s, -O1 0.71 s, -O2 0.92 s
#          run per call  -O0 11.0 us, -O1 5.8 us, -O2 5.5 us
#   n=16:  8.6k instructions, 220 kB C: -O0 0.47 s, -O1 1.77 s, -O2 1.93 s
#          run per call  -O0 15.9 us, -O1 13.9 us, -O2 8.1 us
#   n=24: 19.3k instructions, 485 kB C: -O0 1.04 s, -O1 7.42 s, -O2 7.89 s
#          run per call  -O0 42.2 us, -O1 22.7 us, -O2 23.9 us
# -O1 gets most of the run-time gain of -O2 (-O0 is 2x slower to run) for
# 5-25 % less compile time; compile time grows superlinearly (register
# allocation of one huge function body), so big functions dominate either way.
# CodeGenerator(avoid_stack=True) was tried at n=24, -O1: 8.7 s vs 12.6 s
# wall-clock compile in the same session, but 1.5x slower to run; not used.  No -ffast-math: it breaks nan/inf semantics
# (Piecewise without a default branch, sign, comparisons).
CFLAGS: tuple[str, ...] = ("-O1", "-fPIC", "-shared")

_NOTICE = "notice: no C compiler found; using the CasADi virtual machine (slower)"
_notice_shown = False

_NAME_RE = re.compile(r"[A-Za-z_][A-Za-z0-9_]*\Z")
_KEY_RE = re.compile(r"[A-Za-z0-9_]+\Z")


class CompileError(RuntimeError):
    """The C compiler failed on generated code."""


def content_hash(*parts: str | bytes) -> str:
    """sha256 over ``parts`` (str encoded as UTF-8), first 16 hex characters.

    Each part is length-prefixed, so ``("ab", "c")`` and ``("a", "bc")`` differ.
    """
    h = hashlib.sha256()
    for part in parts:
        if isinstance(part, str):
            part = part.encode("utf-8")
        elif not isinstance(part, (bytes, bytearray)):
            raise TypeError(f"content_hash takes str or bytes, got {type(part).__name__}")
        h.update(len(part).to_bytes(8, "little"))
        h.update(part)
    return h.hexdigest()[:16]


def default_cache_dir() -> Path:
    """``$NHBOT_CACHE`` if set, else ``<repo root>/.cache/functions``."""
    env = os.environ.get("NHBOT_CACHE")
    if env:
        return Path(env)
    return Path(__file__).resolve().parents[2] / ".cache" / "functions"


def compiler_available(compiler: str = "gcc") -> bool:
    """False when ``NHBOT_NO_COMPILE=1`` or ``compiler`` is not on PATH."""
    if os.environ.get("NHBOT_NO_COMPILE") == "1":
        return False
    return shutil.which(compiler) is not None


def _notice_once() -> None:
    global _notice_shown
    if not _notice_shown:
        _notice_shown = True
        print(_NOTICE, file=sys.stderr, flush=True)


class FunctionCache:
    """Directory of compiled, content-addressed CasADi functions (see module doc)."""

    def __init__(self, directory: str | os.PathLike | None = None, *,
                 compiler: str = "gcc", cflags: tuple[str, ...] = CFLAGS):
        # Absolute: casadi.external (dlopen) searches library paths for bare names.
        self.directory = Path(os.path.abspath(directory if directory is not None
                                              else default_cache_dir()))
        self.compiler = compiler
        self.cflags = tuple(cflags)
        self.stats = {"built": 0, "deserialized": 0, "compiled": 0, "loaded": 0, "vm": 0}

    def __repr__(self) -> str:
        return f"FunctionCache({str(self.directory)!r}, stats={self.stats})"

    def paths(self, name: str, key: str) -> tuple[Path, Path]:
        """``(<stem>.so, <stem>.casadi)`` for ``name`` and ``key``."""
        problems = []
        if not isinstance(name, str) or not _NAME_RE.match(name):
            problems.append(f"name must be a C identifier, got {name!r}")
        if not isinstance(key, str) or not _KEY_RE.match(key):
            problems.append(f"key must be letters, digits or '_', got {key!r}")
        if problems:
            raise ValueError("; ".join(problems))
        stem = f"{name}_{key}"
        return self.directory / f"{stem}.so", self.directory / f"{stem}.casadi"

    def get(self, name: str, key: str, build: Callable[[], ca.Function]) -> ca.Function:
        """The Function ``name`` for content ``key``; ``build`` only on a miss."""
        so_path, fn_path = self.paths(name, key)
        if so_path.exists():
            self.stats["loaded"] += 1
            return ca.external(name, str(so_path))
        self.directory.mkdir(parents=True, exist_ok=True)
        fn = self._function(name, fn_path, build)
        if not compiler_available(self.compiler):
            _notice_once()
            self.stats["vm"] += 1
            return fn
        if so_path.exists():  # another process published it meanwhile
            self.stats["loaded"] += 1
        else:
            self._compile(fn, so_path)
            self.stats["compiled"] += 1
        return ca.external(name, str(so_path))

    # -- helpers ---------------------------------------------------------------

    def _function(self, name: str, fn_path: Path, build) -> ca.Function:
        if fn_path.exists():
            try:
                fn = ca.Function.load(str(fn_path))
            except RuntimeError:
                fn = None  # e.g. written by another casadi version: rebuild
            if fn is not None and fn.name() == name:
                self.stats["deserialized"] += 1
                return fn
        fn = build()
        self.stats["built"] += 1
        if not isinstance(fn, ca.Function):
            raise TypeError(f"build() for {name!r} must return a casadi.Function, "
                            f"got {type(fn).__name__}")
        if fn.name() != name:
            raise ValueError(f"build() returned a Function named {fn.name()!r}, "
                             f"expected {name!r}")
        with tempfile.TemporaryDirectory(dir=self.directory, prefix=".tmp-") as tmp:
            tmp_path = Path(tmp) / fn_path.name
            fn.save(str(tmp_path))
            os.replace(tmp_path, fn_path)
        return fn

    def _compile(self, fn: ca.Function, so_path: Path) -> None:
        with tempfile.TemporaryDirectory(dir=self.directory, prefix=".tmp-") as tmp:
            c_name = so_path.with_suffix(".c").name
            gen = ca.CodeGenerator(c_name, {"with_header": False})
            gen.add(fn)
            c_path = Path(gen.generate(tmp + os.sep))
            tmp_so = Path(tmp) / so_path.name
            cmd = [self.compiler, *self.cflags, str(c_path), "-o", str(tmp_so), "-lm"]
            proc = subprocess.run(cmd, capture_output=True, text=True)
            if proc.returncode != 0:
                raise CompileError(f"{' '.join(cmd)} failed ({proc.returncode}):\n"
                                   f"{proc.stderr[-4000:]}")
            os.replace(tmp_so, so_path)
