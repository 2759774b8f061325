"""A directory of cache entries that are trusted only after their digests are checked.

Contract
--------
An *entry* is a stem (``<name>_<key>``) and one or more files, each named by its
*role* (the file suffix: ``.so``, ``.casadi``, ``.json``, ``.png``...).  Its manifest
``<stem>.manifest.json`` is written LAST, after the files are complete and in place::

    {"format": "nhbot-cache-entry/1", "stem": "<stem>",
     "files": {"<role>": {"name": "<file name>", "sha256": "<hex>", "size": <bytes>}, ...},
     "inputs": {"<role>": {... what the file was built from: key inputs, versions ...}}}

:meth:`Store.lookup` returns a role's path only if the manifest names the entry's
stem, the file exists and its size and SHA-256 equal the manifest's.  Anything else
(no manifest, garbage JSON, a missing, truncated or altered file, a file copied from
another entry) is a *miss*: the caller rebuilds and :meth:`Store.publish` replaces the
file and the manifest.  A miss is never an error of the user's input.

Digests are memoised per process on ``(path, device, inode, size, mtime_ns,
ctime_ns)``: a file that is rewritten or replaced is hashed again (``ctime`` cannot be
set back by ``touch``), an unchanged one is only ``stat``-ed.

Shared libraries.  ``dlopen`` (``casadi.external``, ``ctypes.CDLL``) keeps the first
library loaded under a path for the life of the process.  Every path handed to it is
recorded (:func:`mark_loaded`); a rebuild of a role whose usual path was loaded in
this process is published under a new name ``<stem>-<nonce><role>`` and the manifest
points to it.

Writes.  Files are given ordinary permissions (0644; shared libraries and executables 0755;
directories 0755) and moved into place with ``os.replace``; publishing holds an
exclusive ``flock`` on the directory so that the file and its manifest change
together (readers take no lock: they see the old entry, the new one, or a miss).
Temporaries are folders made by :func:`toolbox.core.atomic.make_temp_dir` (named
``.tmp-<pid>-*``, with the toolbox's marker inside); when a store is opened (once per
process and directory) those of processes that no longer run are deleted
(:func:`toolbox.core.atomic.remove_stale_temporaries`: a file or folder without the
marker, a user's or another program's, is never touched).

The directory.  A cache directory that cannot be one (``$NHBOT_CACHE`` naming a file,
``/dev/null``, a dangling link, a path below a file, a place without write permission) is
a :class:`CacheDirectoryError` (a :class:`~toolbox.errors.UsageError`) naming it; an
entry's file that is something else than a regular file (a folder where a library should
be) is a miss, and the rebuild is published under a new name beside it.
"""
from __future__ import annotations

import fcntl
import hashlib
import json
import os
import re
import secrets
import shutil
from contextlib import contextmanager
from pathlib import Path

from toolbox.core.atomic import MARKER, TMP_PREFIX, atomic_write_text, make_temp_dir, remove_stale_temporaries, \
    remove_temporary
from toolbox.errors import UsageError

__all__ = ["CacheDirectoryError", "FORMAT", "MANIFEST_SUFFIX", "FILE_MODE", "LIB_MODE", "DIR_MODE", "Store", "file_digest",
           "mark_loaded", "was_loaded", "temp_prefix"]

FORMAT = "nhbot-cache-entry/1"
MANIFEST_SUFFIX = ".manifest.json"
FILE_MODE, LIB_MODE, DIR_MODE = 0o644, 0o755, 0o755
#: roles published executable (0755): shared libraries and the compute-cost harness (toolbox/codegen/harness.py)
EXECUTABLE_ROLES = (".so", ".exe")

_ROLE_RE = re.compile(r"(\.[A-Za-z0-9_]+)+\Z")
_STEM_RE = re.compile(r"[A-Za-z0-9_][A-Za-z0-9_.-]*\Z")
_DIGESTS: dict[str, tuple[tuple[int, ...], str]] = {}
_LOADED: set[str] = set()
_OPENED: set[str] = set()


class CacheDirectoryError(UsageError):
    """A cache directory that cannot be used (see the module doc)."""


def temp_prefix() -> str:
    """Prefix of this process's temporaries (``.tmp-<pid>-``)."""
    return f"{TMP_PREFIX}{os.getpid()}-"


def _signature(st: os.stat_result) -> tuple[int, ...]:
    return (st.st_dev, st.st_ino, st.st_size, st.st_mtime_ns, st.st_ctime_ns)


def file_digest(path: str | os.PathLike) -> tuple[str, int] | None:
    """``(sha256 hex, size)`` of a regular file (memoised, see module doc); None if absent."""
    path = str(path)
    try:
        st = os.stat(path)
    except OSError:
        return None
    if not os.path.isfile(path):
        return None
    sig = _signature(st)
    hit = _DIGESTS.get(path)
    if hit is not None and hit[0] == sig:
        return hit[1], st.st_size
    h = hashlib.sha256()
    try:
        with open(path, "rb") as fh:
            for block in iter(lambda: fh.read(1 << 20), b""):
                h.update(block)
    except OSError:
        return None
    digest = h.hexdigest()
    _DIGESTS[path] = (sig, digest)
    return digest, st.st_size


def mark_loaded(path: str | os.PathLike) -> None:
    """Record that ``path`` is about to be ``dlopen``-ed in this process."""
    _LOADED.add(os.path.abspath(str(path)))


def was_loaded(path: str | os.PathLike) -> bool:
    return os.path.abspath(str(path)) in _LOADED


def _sweep(directory: Path) -> int:
    """Remove the abandoned temporaries of the toolbox (see module doc)."""
    return remove_stale_temporaries(directory)


class Store:
    """Verified entries in one directory (see the module docstring)."""

    def __init__(self, directory: str | os.PathLike):
        self.directory = Path(os.path.abspath(directory))

    def __repr__(self) -> str:
        return f"Store({str(self.directory)!r})"

    # -- opening -------------------------------------------------------------------
    def open(self) -> "Store":
        """Create the directory (0755) and collect stale temporaries, once per process."""
        key = str(self.directory)
        if not self.directory.is_dir():
            try:
                self._make_directory()
            except OSError as exc:
                raise self._unusable(exc) from None
        if key not in _OPENED:
            if not os.access(self.directory, os.W_OK | os.X_OK):
                raise CacheDirectoryError(f"cache directory {self.directory}: not writable (set NHBOT_CACHE / "
                                          "NHBOT_FIGURE_CACHE to a folder you can write)")
            _sweep(self.directory)
            _OPENED.add(key)
        return self

    def _unusable(self, exc: OSError) -> CacheDirectoryError:
        p, why = self.directory, exc.strerror or str(exc)
        while not os.path.lexists(p) and p.parent != p:
            p = p.parent
        if os.path.islink(p) and not p.exists():
            why = f"{p} is a link to nothing ({os.readlink(p)})"
        elif p.exists() and not p.is_dir():
            why = f"{p} is {'a file' if p.is_file() else 'not a directory (a device or special file)'}"
        return CacheDirectoryError(f"cache directory {self.directory}: cannot be used ({why}); set NHBOT_CACHE / "
                                   "NHBOT_FIGURE_CACHE to a folder (it is created if missing)")

    def _make_directory(self) -> None:
        """Create the directory and the parents it lacks with mode 0755 (not the umask's)."""
        missing = []
        p = self.directory
        while not p.exists():
            missing.append(p)
            p = p.parent
        self.directory.mkdir(parents=True, exist_ok=True)
        for p in missing:
            try:
                os.chmod(p, DIR_MODE)
            except OSError:
                pass

    @contextmanager
    def temp_dir(self):
        """A private build directory inside the store (its path as a string; removed on exit)."""
        self.open()
        path = make_temp_dir(self.directory, str(os.getpid()))
        try:
            yield str(path)
        finally:
            shutil.rmtree(path, ignore_errors=True)

    def temp_file(self, role: str) -> Path:
        """A fresh empty temporary file in the store, alone in a temporary folder of its own
        (:meth:`publish` removes both; a caller that does not publish calls :meth:`discard`)."""
        self.open()
        path = make_temp_dir(self.directory, str(os.getpid())) / f"tmp{role}"
        path.touch()
        return path

    @staticmethod
    def discard(tmp: str | os.PathLike) -> None:
        """Remove a temporary file of :meth:`temp_file` and its folder."""
        tmp = Path(tmp)
        tmp.unlink(missing_ok=True)
        try:
            alone = [p.name for p in tmp.parent.iterdir()] == [MARKER]
        except OSError:
            return
        if alone:
            remove_temporary(tmp.parent)

    # -- reading -------------------------------------------------------------------
    def manifest_path(self, stem: str) -> Path:
        _check_stem(stem)
        return self.directory / f"{stem}{MANIFEST_SUFFIX}"

    def manifest(self, stem: str) -> dict | None:
        """The entry's manifest as written (not verified), or None when absent or malformed."""
        try:
            data = json.loads(self.manifest_path(stem).read_bytes())
        except (OSError, ValueError, RecursionError):
            return None
        if (not isinstance(data, dict) or data.get("format") != FORMAT or data.get("stem") != stem
                or not isinstance(data.get("files"), dict)):
            return None
        return data

    def lookup(self, stem: str, role: str) -> Path | None:
        """The verified file of ``role`` in entry ``stem``, or None (a miss: rebuild)."""
        data = self.manifest(stem)
        if data is None:
            return None
        return self._verified(data, role)

    def present(self, stem: str, role: str) -> bool:
        """Something claims to be ``role`` of ``stem`` (the usual file, or a manifest record),
        verified or not: after a failed :meth:`lookup` it was rejected."""
        data = self.manifest(stem)
        return (self.directory / f"{stem}{role}").exists() or (data is not None and role in data["files"])

    def _verified(self, data: dict, role: str) -> Path | None:
        rec = data["files"].get(role)
        if not isinstance(rec, dict):
            return None
        name = rec.get("name")
        if not isinstance(name, str) or "/" in name or not name.startswith(data["stem"]) \
                or not name.endswith(role):
            return None
        path = self.directory / name
        got = file_digest(path)
        if got is None or got[0] != rec.get("sha256") or got[1] != rec.get("size"):
            return None
        return path

    def read_bytes(self, stem: str, role: str) -> bytes | None:
        """The verified bytes of a role (checked against the manifest as read), or None."""
        manifest = self.manifest(stem)
        path = None if manifest is None else self._verified(manifest, role)
        if path is None:
            return None
        try:
            data = path.read_bytes()
        except OSError:
            return None
        if hashlib.sha256(data).hexdigest() != manifest["files"][role]["sha256"]:
            return None  # replaced between the check and the read
        return data

    def read_json(self, stem: str, role: str = ".json"):
        """The verified JSON document of a role, or None."""
        data = self.read_bytes(stem, role)
        if data is None:
            return None
        try:
            return json.loads(data)
        except ValueError:
            return None

    # -- writing -------------------------------------------------------------------
    @contextmanager
    def _locked(self):
        fd = os.open(self.directory, os.O_RDONLY)
        try:
            fcntl.flock(fd, fcntl.LOCK_EX)
            yield
        finally:
            os.close(fd)  # releases the lock

    def publish(self, stem: str, role: str, tmp: str | os.PathLike, *, inputs: dict | None = None,
                keep_existing: bool = True) -> tuple[Path, bool]:
        """Move the complete temporary file ``tmp`` into entry ``stem`` as ``role``, then
        rewrite the manifest.  Returns ``(path, published)``: with ``keep_existing`` a
        verified file that another process published meanwhile is kept (``tmp`` is
        removed, ``published`` False)."""
        _check_stem(stem)
        if not _ROLE_RE.match(role):
            raise ValueError(f"role must be a file suffix such as '.so', got {role!r}")
        tmp = Path(tmp)
        self.open()
        try:
            os.chmod(tmp, LIB_MODE if role in EXECUTABLE_ROLES else FILE_MODE)
            got = file_digest(tmp)
            if got is None:
                raise FileNotFoundError(f"cannot publish {tmp}: no such file")
            with self._locked():
                data = self.manifest(stem) or {"format": FORMAT, "stem": stem, "files": {}, "inputs": {}}
                if keep_existing:
                    existing = self._verified(data, role)
                    if existing is not None:
                        return existing, False
                old = data["files"].get(role, {}).get("name") if isinstance(data["files"].get(role), dict) else None
                target = self.directory / f"{stem}{role}"
                if was_loaded(target) or (os.path.lexists(target) and not os.path.isfile(target)) \
                        or os.path.islink(target):  # loaded here, or not a file we may replace
                    target = self.directory / f"{stem}-{secrets.token_hex(4)}{role}"
                os.replace(tmp, target)
                digest = file_digest(target)
                if digest is None or digest[0] != got[0]:
                    raise OSError(f"{target} changed while being published")
                data["files"][role] = {"name": target.name, "sha256": digest[0], "size": digest[1]}
                if not isinstance(data.get("inputs"), dict):
                    data["inputs"] = {}
                data["inputs"][role] = dict(inputs or {})
                atomic_write_text(self.manifest_path(stem), json.dumps(data, indent=1, sort_keys=True) + "\n")
                if old and old != target.name and old != f"{stem}{role}" and not was_loaded(self.directory / old) \
                        and "/" not in old and os.path.isfile(self.directory / old):
                    (self.directory / old).unlink(missing_ok=True)  # a superseded renamed build
                return target, True
        finally:
            self.discard(tmp)

    def publish_bytes(self, stem: str, role: str, data: bytes, **kw) -> tuple[Path, bool]:
        tmp = self.temp_file(role)
        tmp.write_bytes(data)
        return self.publish(stem, role, tmp, **kw)

    def publish_json(self, stem: str, doc, role: str = ".json", **kw) -> tuple[Path, bool]:
        return self.publish_bytes(stem, role, (json.dumps(doc, indent=1) + "\n").encode(), **kw)


def _check_stem(stem: str) -> None:
    if not isinstance(stem, str) or not _STEM_RE.match(stem) or ".." in stem:
        raise ValueError(f"cache stem must be letters, digits, '_', '-' or '.', got {stem!r}")
