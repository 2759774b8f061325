"""The finished chunks of a campaign on disk, so that a killed campaign can resume.

``DIR/chunks/manifest.json`` records the spec's digest, the engine and the digest of the
toolbox's source (:func:`source_digest`: the code that computed the chunks); each finished
chunk is one ``.npz`` (metric arrays, no pickle) written atomically
(:func:`toolbox.core.atomic.atomic_write_bytes`) as soon as it completes, at the path
of its task key (``00-line/nn/000003.npz``).  A reader sees a chunk complete or not at
all; a chunk that cannot be read back is computed again.

The manifest also records the *layout* of the chunks (``layout``: the folder of each
scenario, the controllers, the number of chunks), so the chunk files this campaign wrote
are known by name: ``open(resume=True)`` reads those only, and refuses
(:class:`~toolbox.errors.UsageError`) chunks made from another spec or engine, or by
another version of the toolbox's source (a resumed campaign after a code change would mix
the results of two versions); ``open(resume=False)`` removes the chunk files the old
manifest names (and the folders they leave empty), nothing else: a user's file in
``DIR/chunks`` stays.  A ``chunks`` that is a symbolic link, a file, or holds a link where
a chunk folder goes is refused before anything is computed.
"""
from __future__ import annotations

import functools
import hashlib
import io
import os
import re
import zipfile
from pathlib import Path
from typing import Mapping

import numpy as np

from toolbox.core.atomic import atomic_write_bytes, atomic_write_text
from toolbox.errors import UsageError

__all__ = ["ChunkStore", "MANIFEST", "source_digest"]

MANIFEST = "manifest.json"
FORMAT = 3  # 2: with the source digest; 3: with the layout (the chunk files by name)
_CHUNK_FILE = re.compile(r"\d{6}\.npz\Z")
ROOT = Path(__file__).resolve().parents[2]


@functools.lru_cache(maxsize=None)
def source_digest() -> str:
    """SHA-256 over what determines a chunk's numbers besides its spec: the paths and bytes of
    ``toolbox/**/*.py``, ``toolbox/scenarios/*.toml``, ``derivation/**/*.py`` and the casadi
    version, read once per process (the code this process runs)."""
    import casadi  # noqa: PLC0415

    h = hashlib.sha256()
    files = sorted([*ROOT.glob("toolbox/**/*.py"), *ROOT.glob("toolbox/scenarios/*.toml"),
                    *ROOT.glob("derivation/**/*.py")])
    for path in files:
        if "__pycache__" in path.parts:
            continue
        h.update(path.relative_to(ROOT).as_posix().encode() + b"\0" + path.read_bytes() + b"\0")
    h.update(f"casadi {getattr(casadi, '__version__', '?')}".encode())
    return h.hexdigest()


class ChunkStore:
    """The chunks folder of one campaign (``digest``: :attr:`CampaignSpec.digest`)."""

    def __init__(self, root: Path, *, digest: str, engine: str, source: str | None = None,
                 keys=()):
        self.root = Path(root)
        self.digest = digest
        self.engine = engine
        #: the source digest the chunks must have been computed with (default: this process's)
        self.source = source_digest() if source is None else source
        #: the task keys of the campaign (``<scenario folder>/<controller>/<chunk:06d>``)
        self.keys = tuple(keys)

    def _layout(self) -> dict:
        folders: dict[str, set[str]] = {}
        n = 0
        for key in self.keys:
            folder, ctrl, chunk = key.split("/")
            folders.setdefault(folder, set()).add(ctrl)
            n = max(n, int(chunk) + 1)
        return {"folders": {f: sorted(c) for f, c in sorted(folders.items())}, "chunks": n}

    def _manifest(self) -> dict:
        return {"format": FORMAT, "spec_sha256": self.digest, "engine": self.engine, "source_sha256": self.source,
                "layout": self._layout()}

    def problems(self) -> list[str]:
        """Why the chunks folder cannot be used (see the module doc); none when it can."""
        where = f"{self.root}"
        if os.path.islink(self.root):
            return [f"{where} is a symbolic link; the campaign writes its chunks there (a folder it owns): "
                    "remove the link, or give another --out"]
        if os.path.lexists(self.root) and not self.root.is_dir():
            return [f"{where} is a file, but the campaign writes its chunks into a folder of that name"]
        out = []
        man = self.root / MANIFEST
        if os.path.islink(man) or (os.path.lexists(man) and not man.is_file()):
            out.append(f"{man} is not a file; the campaign writes its chunk manifest under that name")
        dirs = {}
        for key in self.keys:
            folder, ctrl, _ = key.split("/")
            dirs.setdefault((folder, ctrl), None)
        for folder, ctrl in dirs:
            for p in (self.root / folder, self.root / folder / ctrl):
                if os.path.islink(p) or (os.path.lexists(p) and not p.is_dir()):
                    out.append(f"{p} is {'a symbolic link' if os.path.islink(p) else 'a file'}; the campaign "
                               "writes chunk files into a folder of that name")
            d = self.root / folder / ctrl
            if d.is_dir() and not os.path.islink(d):
                for p in d.iterdir():
                    if _CHUNK_FILE.match(p.name) and (p.is_symlink() or not p.is_file()):
                        out.append(f"{p} is not a file; the campaign writes a chunk file under that name")
        return list(dict.fromkeys(out))

    def _remove_old(self, old: dict) -> None:
        """Remove the chunk files an old manifest's layout names, and the folders left empty."""
        layout = old.get("layout")
        if not isinstance(layout, dict) or not isinstance(layout.get("folders"), dict):
            return  # a manifest without a layout (format 2): its chunks are not known by name, keep them
        n = layout.get("chunks")
        n = n if isinstance(n, int) and not isinstance(n, bool) and n >= 0 else 0
        for folder, ctrls in layout["folders"].items():
            if not isinstance(folder, str) or not isinstance(ctrls, list) or "/" in folder or folder in ("", ".", ".."):
                continue
            base = self.root / folder
            for ctrl in ctrls:
                if not isinstance(ctrl, str) or "/" in ctrl or ctrl in ("", ".", ".."):
                    continue
                d = base / ctrl
                if os.path.islink(d) or not d.is_dir():
                    continue
                for p in d.iterdir():
                    if _CHUNK_FILE.match(p.name) and int(p.name[:6]) < n and p.is_file() and not p.is_symlink():
                        p.unlink()
                _rmdir_if_empty(d)
            if not os.path.islink(base):
                _rmdir_if_empty(base)

    def open(self, *, resume: bool) -> dict[str, dict[str, np.ndarray]]:
        """Prepare the folder; with ``resume`` return the chunks already finished (by key)."""
        from toolbox.core.jsonio import dumps, loads  # noqa: PLC0415

        problems = self.problems()
        if problems:
            raise UsageError(problems)
        man = self.root / MANIFEST
        found: dict[str, dict[str, np.ndarray]] = {}
        old = None
        if man.is_file() and not man.is_symlink():
            try:
                old = loads(man.read_text(encoding="utf-8"))
            except (OSError, ValueError, UnicodeDecodeError):
                old = None
        if resume and man.is_file():
            if isinstance(old, dict) and old.get("format") in (1, 2):
                raise UsageError(f"--resume: the chunks in {self.root} were written by an older toolbox (chunk "
                                 f"manifest format {old.get('format')}: "
                                 + ("without its source digest, so they may come from other code"
                                    if old.get("format") == 1 else "without the names of its chunk files")
                                 + "); run without --resume to start over (the old chunks are replaced)")
            if not isinstance(old, dict) or old.get("format") != FORMAT:
                raise UsageError(f"--resume: {man} is not a campaign chunk manifest; run without --resume "
                                 "to start over")
            if old.get("spec_sha256") != self.digest or old.get("engine") != self.engine:
                raise UsageError(
                    f"--resume: the chunks in {self.root} belong to another campaign (spec sha256 "
                    f"{str(old.get('spec_sha256'))[:12]}..., engine {old.get('engine')}); this one is "
                    f"{self.digest[:12]}..., engine {self.engine}: the spec, a base scenario, --runs, --seed or "
                    "the chunk size changed. Run without --resume to start over (the old chunks are replaced)")
            if old.get("source_sha256") != self.source:
                raise UsageError(
                    f"--resume: the chunks in {self.root} were computed by another version of the toolbox's source "
                    f"(source sha256 {str(old.get('source_sha256'))[:12]}...; this code is {self.source[:12]}...): "
                    "resuming would mix the results of two versions of the code. Run without --resume to start "
                    "over (the old chunks are replaced), or go back to the code that wrote them")
            for key in self.keys:
                p = self.root / f"{key}.npz"
                got = self._read(p) if p.is_file() else None
                if got is not None:
                    found[key] = got
            return found
        if isinstance(old, dict):
            self._remove_old(old)
        self.root.mkdir(parents=True, exist_ok=True)
        atomic_write_text(man, dumps(self._manifest()) + "\n")
        return found

    @staticmethod
    def _read(path: Path) -> dict[str, np.ndarray] | None:
        try:
            with np.load(path, allow_pickle=False) as z:
                return {k: z[k] for k in z.files}
        except (OSError, ValueError, zipfile.BadZipFile, EOFError, KeyError):
            return None

    def write(self, key: str, arrays: Mapping[str, np.ndarray]) -> Path:
        """Write one finished chunk atomically."""
        path = self.root / f"{key}.npz"
        path.parent.mkdir(parents=True, exist_ok=True)
        buf = io.BytesIO()
        np.savez(buf, **{k: np.asarray(v) for k, v in arrays.items()})
        return atomic_write_bytes(path, buf.getvalue())


def _rmdir_if_empty(path: Path) -> None:
    try:
        path.rmdir()
    except OSError:
        pass  # not empty (a user's file), or gone
