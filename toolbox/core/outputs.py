"""The one writer of a command's ``--out DIR``: a command creates or replaces only the files it owns.

Contract (every command that writes files uses :class:`OutputSet`):

* **Check first.**  :meth:`OutputSet.check` runs before any computation and raises
  :class:`~toolbox.errors.UsageError` naming the flag and the reason when ``--out`` is
  ``""``, an existing file or device (``/dev/null``), below a file, or in a place
  that cannot be written (probed by creating and removing a temporary folder), or
  when one of the command's own names in DIR is taken by the wrong kind of entry
  (a folder where the command writes a file, or the reverse).
* **Stage, then move into place.**  :meth:`OutputSet.staging` yields a
  :class:`Stage`: a temporary folder ``DIR/.tmp-out-*`` (same file system, so
  renames are atomic) where the command writes its files.  When the block ends
  without an exception every staged file is flushed to disk, given mode 0644
  (folders 0755) and moved into ``DIR`` with :func:`os.replace`, in the order
  the command declared its names; a staged folder (``figures/``) replaces the
  old one as a unit.  Nothing else in DIR is touched: user files survive, and
  ``--out .`` in a checkout can never delete anything but the command's own files.
* **Equivalent means unchanged.**  A staged file whose existing counterpart is *equivalent* (the
  numbers within a stated relative tolerance, a figure within a pixel tolerance:
  :mod:`toolbox.core.equivalence`) keeps the old bytes, and the command says so on stderr
  (``kept N existing file(s) ...``): regenerating committed reports on another CPU family leaves
  ``git status`` clean instead of moving last digits.  ``keep_equivalent=False`` turns this off.
* **All old or all new.**  Before a name is replaced its old entry is kept (a hard
  link for files, a rename for folders) in ``DIR/.tmp-old-*``; if a move fails
  the names already moved are put back, so a failure leaves the previous set
  complete.  A failure to write (disk full, permissions, a read-only file system)
  becomes a :class:`UsageError` naming the path; the staging folder is removed.
  Any other exception inside the block propagates unchanged (an internal bug),
  after the same cleanup.  A *killed* process can leave a mixed set during the
  few renames of the commit (a command whose outputs must match records a
  digest of one file in the other, see ``simulate``) and a ``.tmp-*`` folder with the
  toolbox's marker, which the next run removes (:func:`~toolbox.core.atomic.remove_stale_temporaries`:
  only marked temporaries of processes that are gone; a user's ``.tmp-*`` is never touched).
"""
from __future__ import annotations

import errno
import os
import shutil
import stat
import sys
import tempfile
from contextlib import contextmanager
from pathlib import Path
from typing import Iterable, Iterator

from toolbox.core.atomic import FILE_MODE, MARKER, TMP_PREFIX, make_temp_dir, remove_stale_temporaries
from toolbox.errors import UsageError

__all__ = ["OutputSet", "Stage", "DIR_MODE", "check_out"]

DIR_MODE = 0o755

# errors that mean "this place cannot take the files", whatever path they name
_WRITE_ERRNOS = {errno.ENOSPC, errno.EDQUOT, errno.EROFS, errno.EFBIG}
# files larger than this are always replaced (only byte-identical files could be kept, and reading two
# copies of a big table to find out costs more than the rename)
_KEEP_MAX_BYTES = 64 * 2**20


def _describe_os_error(exc: OSError) -> str:
    where = exc.filename if exc.filename is not None else ""
    reason = exc.strerror or str(exc)
    return f"{reason}: {where}" if where else reason


def check_out(raw, *, flag: str = "--out", files: Iterable[str] = (), subdirs: Iterable[str] = ()) -> list[str]:
    """Problems (strings, none when usable) of ``raw`` as an output folder; see :meth:`OutputSet.check`."""
    if raw is None:
        return []
    text = os.fspath(raw)
    if text == "" or text.strip() == "":
        return [f"{flag}: empty path (give a directory, e.g. {flag} results)"]
    if "\0" in text:
        return [f"{flag} {text!r}: the path contains a NUL character"]
    out = Path(text)
    try:
        st = out.stat()
    except FileNotFoundError:
        st = None
    except NotADirectoryError:
        st = None
    except OSError as exc:
        return [f"{flag} {text}: cannot be used ({_describe_os_error(exc)})"]
    if st is not None and not stat.S_ISDIR(st.st_mode):
        kind = "an existing file" if stat.S_ISREG(st.st_mode) else "not a directory (a device or special file)"
        return [f"{flag} {text}: is {kind}; give a directory (the command writes several files into it)"]
    # the nearest existing ancestor must be a directory we can create entries in
    probe_dir = out
    if st is None:
        probe_dir = out.absolute().parent
        while True:
            try:
                pst = probe_dir.stat()
            except (FileNotFoundError, NotADirectoryError):
                if probe_dir.parent == probe_dir:
                    return [f"{flag} {text}: no existing parent folder"]
                probe_dir = probe_dir.parent
                continue
            except OSError as exc:
                return [f"{flag} {text}: cannot be used ({_describe_os_error(exc)})"]
            if not stat.S_ISDIR(pst.st_mode):
                return [f"{flag} {text}: {probe_dir} is a file, not a directory"]
            break
    try:
        probe = tempfile.mkdtemp(prefix=TMP_PREFIX + "probe-", dir=probe_dir)
        os.rmdir(probe)
    except OSError as exc:
        return [f"{flag} {text}: cannot write in {probe_dir} ({exc.strerror or exc})"]
    problems = []
    if st is not None:
        for name in files:
            p = out / name
            if p.is_dir() and not p.is_symlink():
                problems.append(f"{flag} {text}: {p} is a folder, but the command writes a file of that name")
        for name in subdirs:
            p = out / name
            if p.exists() and not p.is_dir():
                problems.append(f"{flag} {text}: {p} is a file, but the command writes a folder of that name")
            elif p.is_symlink():
                problems.append(f"{flag} {text}: {p} is a symbolic link; the command replaces that folder, "
                                "remove the link first")
    return problems


class Stage:
    """The temporary folder a command writes its outputs into (see :class:`OutputSet`)."""

    def __init__(self, root: Path, owner: "OutputSet"):
        self.root = root
        self._owner = owner

    def path(self, name: str) -> Path:
        """Where to write the owned file or folder ``name`` (for writers that take a path:
        ``savefig``, ``np.savez``, a code generator).  Folders of a nested name are created."""
        self._owner._require_owned(name)
        p = self.root / name
        p.parent.mkdir(parents=True, exist_ok=True)
        return p

    def write_bytes(self, name: str, data: bytes) -> Path:
        p = self.path(name)
        p.write_bytes(data)
        return p

    def write_text(self, name: str, text: str) -> Path:
        p = self.path(name)
        p.write_bytes(text.encode("utf-8"))
        return p

    def write_json(self, name: str, obj, *, indent: int | None = 1, sort_keys: bool = False) -> Path:
        """Strict JSON under :mod:`toolbox.core.jsonio`'s convention, with a trailing newline."""
        from toolbox.core.jsonio import dumps  # noqa: PLC0415

        return self.write_text(name, dumps(obj, indent=indent, sort_keys=sort_keys) + "\n")

    def mkdir(self, name: str) -> Path:
        """The owned folder ``name`` (e.g. ``figures``), created empty in the stage."""
        if name not in self._owner.subdirs:
            raise ValueError(f"{name!r} is not a folder this command owns ({', '.join(self._owner.subdirs)})")
        p = self.root / name
        p.mkdir(parents=True, exist_ok=True)
        return p


class OutputSet:
    """The files (``files``) and folders (``subdirs``) a command owns in ``out``.

    ``files`` may contain ``*`` patterns (``L_*.png``) for names known only after the
    computation; the order of the concrete names is the order of the commit (list a
    file that indexes another one last, e.g. ``("result.npz", "metrics.json")``)."""

    def __init__(self, out, *, files: Iterable[str] = (), subdirs: Iterable[str] = (), flag: str = "--out",
                 keep_equivalent: bool = True, quiet: bool = False):
        self.raw = out
        self.flag = flag
        self.files = tuple(files)
        self.subdirs = tuple(subdirs)
        self.keep_equivalent = keep_equivalent
        self.quiet = quiet
        #: after a commit: the files whose old content was kept (equivalent, not identical)
        self.kept_equivalent: list[str] = []
        self._checked = False

    @property
    def out(self) -> Path:
        return Path(os.fspath(self.raw))

    # ------------------------------------------------------------------ checking
    def problems(self) -> list[str]:
        concrete = [f for f in self.files if "*" not in f and "/" not in f]
        problems = check_out(self.raw, flag=self.flag, files=concrete, subdirs=self.subdirs)
        self._checked = not problems
        return problems

    def check(self) -> "OutputSet":
        """Raise :class:`UsageError` if ``out`` cannot take the outputs (call before computing)."""
        problems = self.problems()
        if problems:
            raise UsageError(problems)
        return self

    # ------------------------------------------------------------------ ownership
    def owns(self, name: str) -> bool:
        import fnmatch  # noqa: PLC0415

        top = name.split("/", 1)[0]
        if top in self.subdirs:
            return True
        return "/" not in name and any(fnmatch.fnmatchcase(name, pat) for pat in self.files)

    def _require_owned(self, name: str) -> None:
        if not name or name.startswith("/") or ".." in Path(name).parts or not self.owns(name):
            raise ValueError(f"{name!r} is not an output this command owns "
                             f"(files: {', '.join(self.files) or '-'}; folders: {', '.join(self.subdirs) or '-'})")

    def _order(self, names: Iterable[str]) -> list[str]:
        """Commit order: owned folders, then files matched by a pattern (figures), then the
        declared file names in their declared order (the documents that refer to the rest)."""
        def rank(n: str) -> tuple:
            if n in self.subdirs:
                return (0, self.subdirs.index(n), n)
            if n in self.files:
                return (2, self.files.index(n), n)
            return (1, 0, n)
        return sorted(names, key=rank)

    # ------------------------------------------------------------------ writing
    @contextmanager
    def staging(self) -> Iterator[Stage]:
        """Yield a :class:`Stage`; on a clean exit move the staged outputs into ``out``."""
        if not self._checked:
            self.check()
        out = self.out
        created: list[Path] = []
        ok = False
        try:
            missing = []
            p = out
            while not p.exists():
                missing.append(p)
                p = p.parent
            out.mkdir(parents=True, exist_ok=True)
            created = [m for m in reversed(missing)]
            for m in created:
                os.chmod(m, DIR_MODE)
            remove_stale_temporaries(out)
            root = make_temp_dir(out, "out")
        except OSError as exc:
            self._remove_created(created)
            raise self._write_error(exc) from None
        try:
            yield Stage(root, self)
            if self.keep_equivalent:
                self._keep_equivalent(root)
            self._finish(root)
            self._commit(root)
            ok = True
        except OSError as exc:
            if not self._is_write_error(exc):
                raise
            raise self._write_error(exc) from None
        finally:
            shutil.rmtree(root, ignore_errors=True)
            if not ok:
                self._remove_created(created)

    def write(self, files: dict[str, str | bytes]) -> list[Path]:
        """Stage and commit ``{name: text or bytes}`` in one go; returns the final paths."""
        with self.staging() as st:
            for name, data in files.items():
                if isinstance(data, bytes):
                    st.write_bytes(name, data)
                else:
                    st.write_text(name, data)
        return [self.out / n for n in files]

    def _remove_created(self, created: list[Path]) -> None:
        """Folders this call created are removed again if they stayed empty (a failed run)."""
        for p in reversed(created):
            try:
                p.rmdir()
            except OSError:
                break

    def _is_write_error(self, exc: OSError) -> bool:
        """A failure of the place (disk full, read-only, quota) or of a path inside ``out``."""
        if exc.errno in _WRITE_ERRNOS:
            return True
        for name in (exc.filename, getattr(exc, "filename2", None)):
            if name is None:
                continue
            try:
                p = Path(os.fsdecode(name)).absolute()
            except (TypeError, ValueError):
                continue
            if p == self.out.absolute() or self.out.absolute() in p.parents:
                return True
        return False

    def _write_error(self, exc: OSError) -> UsageError:
        return UsageError(f"{self.flag} {os.fspath(self.raw)}: could not write the outputs "
                          f"({_describe_os_error(exc)}); the previous outputs are unchanged")

    def _keep_equivalent(self, root: Path) -> None:
        """Put the old bytes back into the stage for every staged file whose existing counterpart in
        ``out`` is equivalent to it but not identical (:mod:`toolbox.core.equivalence`: numbers within
        a stated relative tolerance, figures within a pixel tolerance), so that regenerating on another
        CPU family leaves committed files untouched; the names are recorded and printed."""
        from toolbox.core.equivalence import describe_rule, equivalent  # noqa: PLC0415

        out = self.out
        kept = []
        for dirpath, _dirnames, filenames in os.walk(root):
            for fn in sorted(filenames):
                staged = Path(dirpath) / fn
                rel = staged.relative_to(root)
                old_path = out / rel
                try:
                    st = old_path.lstat()
                except OSError:
                    continue
                if not stat.S_ISREG(st.st_mode) or st.st_size > _KEEP_MAX_BYTES:
                    continue
                new = staged.read_bytes()
                old = old_path.read_bytes()
                if old != new and equivalent(rel.name, old, new):
                    staged.write_bytes(old)
                    kept.append(rel.as_posix())
        self.kept_equivalent = kept
        if kept and not self.quiet:
            names = ", ".join(kept[:8]) + (f" and {len(kept) - 8} more" if len(kept) > 8 else "")
            sys.stderr.write(f"kept {len(kept)} existing file(s) in {os.fspath(self.raw)} whose new content is "
                             f"equivalent ({describe_rule()}): {names}\n")

    def _finish(self, root: Path) -> None:
        """fsync every staged file, set modes 0644 / 0755, check every name is owned."""
        for entry in root.iterdir():
            if entry.name == MARKER:
                continue
            if not self.owns(entry.name):  # pragma: no cover - Stage.path refuses such names
                raise ValueError(f"staged {entry.name!r} is not an output this command owns")
        for dirpath, _dirnames, filenames in os.walk(root):
            os.chmod(dirpath, DIR_MODE)
            for fn in filenames:
                if fn == MARKER and dirpath == str(root):
                    continue
                p = os.path.join(dirpath, fn)
                os.chmod(p, FILE_MODE)
                fd = os.open(p, os.O_RDONLY)
                try:
                    os.fsync(fd)
                finally:
                    os.close(fd)

    def _commit(self, root: Path) -> None:
        out = self.out
        names = self._order(e.name for e in root.iterdir() if e.name != MARKER)
        backup = make_temp_dir(out, "old")
        kept: list[str] = []  # old entries saved in backup
        moved: list[str] = []  # new entries in place
        try:
            for name in names:
                src, dst = root / name, out / name
                is_dir = src.is_dir()
                if os.path.lexists(dst):
                    if is_dir:
                        os.rename(dst, backup / name)  # the old folder leaves as a unit
                    else:
                        try:
                            os.link(dst, backup / name, follow_symlinks=False)
                        except OSError:
                            if dst.is_symlink():
                                os.symlink(os.readlink(dst), backup / name)
                            else:
                                shutil.copy2(dst, backup / name)
                    kept.append(name)
                os.replace(src, dst)  # a file: atomic replace; a folder: dst is free now
                moved.append(name)
        except BaseException:
            self._rollback(root, backup, kept, moved)
            raise
        finally:
            shutil.rmtree(backup, ignore_errors=True)
        _fsync_dir(out)

    def _rollback(self, root: Path, backup: Path, kept: list[str], moved: list[str]) -> None:
        out = self.out
        for name in reversed(moved):
            try:
                os.replace(out / name, root / name)
            except OSError:
                pass
        for name in kept:
            try:
                if os.path.lexists(out / name):
                    p = out / name
                    if p.is_dir() and not p.is_symlink():
                        shutil.rmtree(p, ignore_errors=True)
                os.replace(backup / name, out / name)
            except OSError:
                pass


def _fsync_dir(path: Path) -> None:
    try:
        fd = os.open(path, os.O_RDONLY)
    except OSError:
        return
    try:
        os.fsync(fd)
    except OSError:
        pass
    finally:
        os.close(fd)
