"""Atomic file writes and the toolbox's own temporaries: only what the toolbox made is ever swept.

Every file the toolbox writes (cache entries, reports, results) goes through here:
the bytes are written into a *temporary folder* in the target's directory (same file
system, so ``os.replace`` is atomic), flushed and fsynced, given ordinary permissions
(0644: readable by others, unlike ``tempfile``'s 0600) and moved into place.  A failure
removes the temporary; nothing is left behind by a completed or failed call.

Temporaries.  Every temporary the toolbox makes is a folder made by
:func:`make_temp_dir`: named ``.tmp-<purpose>-<random>`` and holding, from the moment it
is created, the marker file ``.nhbot-temporary`` (JSON: the folder's own name, the host,
the pid and the start time of the process that made it).  A killed process can leave
one; :func:`remove_stale_temporaries` removes a folder only when it is *provably ours and
abandoned*: a real folder (not a link) whose marker is a regular file naming the folder
itself, made on this host by a process that no longer runs (pid gone, or the pid now
belongs to a process started at another time), or made on another host more than
``older_than_s`` ago.  A user's file or folder named ``.tmp-*`` has no such marker and is
never touched.
"""
from __future__ import annotations

import json
import os
import shutil
import socket
import tempfile
import time
from contextlib import contextmanager
from pathlib import Path
from typing import Iterator

__all__ = ["TMP_PREFIX", "MARKER", "atomic_write_bytes", "atomic_write_text", "make_temp_dir", "temp_dir",
           "is_own_temporary", "remove_temporary", "remove_stale_temporaries"]

TMP_PREFIX = ".tmp-"
MARKER = ".nhbot-temporary"
_MARKER_FORMAT = "nhbot-temporary/1"
FILE_MODE = 0o644


def _start_time(pid: int) -> str | None:
    """The start time of process ``pid`` (clock ticks since boot, from ``/proc``), None if unknown."""
    try:
        text = Path(f"/proc/{pid}/stat").read_text()
    except (OSError, ValueError):
        return None
    fields = text.rpartition(")")[2].split()
    return fields[19] if len(fields) > 19 else None  # field 22 of stat(5); the list starts at field 3


_HOST = socket.gethostname()


def make_temp_dir(parent: str | os.PathLike, purpose: str = "") -> Path:
    """A new temporary folder ``parent/.tmp-<purpose>-<random>`` with its marker (see module doc);
    the caller removes it (:func:`remove_temporary`)."""
    prefix = f"{TMP_PREFIX}{purpose}-" if purpose else TMP_PREFIX
    path = Path(tempfile.mkdtemp(prefix=prefix, dir=parent))
    pid = os.getpid()
    mark = {"format": _MARKER_FORMAT, "name": path.name, "host": _HOST, "pid": pid, "start": _start_time(pid)}
    try:
        (path / MARKER).write_text(json.dumps(mark) + "\n", encoding="utf-8")
    except BaseException:
        shutil.rmtree(path, ignore_errors=True)
        raise
    return path


@contextmanager
def temp_dir(parent: str | os.PathLike, purpose: str = "") -> Iterator[Path]:
    """:func:`make_temp_dir` as a context manager: the folder is removed on exit."""
    path = make_temp_dir(parent, purpose)
    try:
        yield path
    finally:
        shutil.rmtree(path, ignore_errors=True)


def _marker(path: Path) -> dict | None:
    """The marker of a temporary folder ``path`` if it is one of ours (see module doc), else None."""
    if not path.name.startswith(TMP_PREFIX):
        return None
    try:
        if not os.path.isdir(path) or os.path.islink(path) or os.path.islink(path / MARKER):
            return None
        if not (path / MARKER).is_file():
            return None
        data = json.loads((path / MARKER).read_text(encoding="utf-8"))
    except (OSError, ValueError):
        return None
    if not isinstance(data, dict) or data.get("format") != _MARKER_FORMAT or data.get("name") != path.name:
        return None
    return data


def is_own_temporary(path: str | os.PathLike) -> bool:
    """Whether ``path`` is a temporary folder made by :func:`make_temp_dir`."""
    return _marker(Path(path)) is not None


def remove_temporary(path: str | os.PathLike) -> None:
    """Remove the temporary folder ``path`` (made by :func:`make_temp_dir`); anything else is left alone."""
    if is_own_temporary(path):
        shutil.rmtree(path, ignore_errors=True)


def _process_gone(pid, start) -> bool:
    if isinstance(pid, bool) or not isinstance(pid, int) or pid <= 0:
        return False  # not a record we can judge: keep it
    try:
        os.kill(pid, 0)
    except ProcessLookupError:
        return True
    except (PermissionError, OverflowError):
        pass
    now = _start_time(pid)
    return start is not None and now is not None and now != start  # the pid was reused


def _abandoned(path: Path, data: dict, older_than_s: float) -> bool:
    if data.get("host") == _HOST:
        return data.get("pid") != os.getpid() and _process_gone(data.get("pid"), data.get("start"))
    try:
        return time.time() - (path / MARKER).lstat().st_mtime >= older_than_s
    except OSError:
        return False


def remove_stale_temporaries(directory: str | os.PathLike, *, older_than_s: float = 3600.0) -> int:
    """Delete the abandoned temporaries of the toolbox in ``directory`` (see the module doc:
    only folders with our marker; never a user's ``.tmp-*`` file or folder).  Returns how many."""
    directory = Path(directory)
    removed = 0
    try:
        entries = list(directory.iterdir())
    except OSError:
        return 0
    for p in entries:
        data = _marker(p)
        if data is None or not _abandoned(p, data, older_than_s):
            continue
        shutil.rmtree(p, ignore_errors=True)
        removed += not os.path.lexists(p)
    return removed


def atomic_write_bytes(path: str | os.PathLike, data: bytes, *, mode: int = FILE_MODE) -> Path:
    """Write ``data`` to ``path`` atomically (see module doc); returns the path."""
    path = Path(path)
    with temp_dir(path.parent, "w") as tmp_dir:
        tmp = tmp_dir / "data"
        with open(tmp, "wb") as fh:
            fh.write(data)
            fh.flush()
            os.fsync(fh.fileno())
        os.chmod(tmp, mode)
        os.replace(tmp, path)
    return path


def atomic_write_text(path: str | os.PathLike, text: str, *, mode: int = FILE_MODE) -> Path:
    """UTF-8 text version of :func:`atomic_write_bytes`."""
    return atomic_write_bytes(path, text.encode("utf-8"), mode=mode)
