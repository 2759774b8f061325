"""The finished chunks of a campaign on disk, so that a killed campaign can resume.

``DIR/chunks/manifest.json`` records the spec's digest, the engine and the digest of the
toolbox's source (:func:`source_digest`: the code that computed the chunks); each finished
chunk is one ``.npz`` (metric arrays, no pickle) written atomically
(:func:`toolbox.core.atomic.atomic_write_bytes`) as soon as it completes, at the path
of its task key (``00-line/nn/000003.npz``).  A reader sees a chunk complete or not at
all; a chunk that cannot be read back is computed again.

``open(resume=True)`` refuses (:class:`~toolbox.errors.UsageError`) chunks made from
another spec or engine, or by another version of the toolbox's source (a resumed
campaign after a code change would mix the results of two versions); ``open(resume=False)`` removes the old chunks (this folder
belongs to the campaign command) and starts a new manifest.
"""
from __future__ import annotations

import functools
import hashlib
import io
import shutil
import zipfile
from pathlib import Path
from typing import Mapping

import numpy as np

from toolbox.core.atomic import atomic_write_bytes, atomic_write_text
from toolbox.errors import UsageError

__all__ = ["ChunkStore", "MANIFEST", "source_digest"]

MANIFEST = "manifest.json"
FORMAT = 2  # 2: with the source digest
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

    def __init__(self, root: Path, *, digest: str, engine: str, source: str | None = None):
        self.root = Path(root)
        self.digest = digest
        self.engine = engine
        #: the source digest the chunks must have been computed with (default: this process's)
        self.source = source_digest() if source is None else source

    def _manifest(self) -> dict:
        return {"format": FORMAT, "spec_sha256": self.digest, "engine": self.engine, "source_sha256": self.source}

    def open(self, *, resume: bool) -> dict[str, dict[str, np.ndarray]]:
        """Prepare the folder; with ``resume`` return the chunks already finished (by key)."""
        from toolbox.core.jsonio import dumps, loads  # noqa: PLC0415

        man = self.root / MANIFEST
        found: dict[str, dict[str, np.ndarray]] = {}
        if resume and man.is_file():
            try:
                old = loads(man.read_text(encoding="utf-8"))
            except (OSError, ValueError, UnicodeDecodeError):
                old = None
            if isinstance(old, dict) and old.get("format") == 1:
                raise UsageError(f"--resume: the chunks in {self.root} were written by an older toolbox that did "
                                 "not record its source digest, so they may come from other code; run without "
                                 "--resume to start over (the old chunks are replaced)")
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
            for p in sorted(self.root.rglob("*.npz")):
                got = self._read(p)
                if got is not None:
                    found[p.relative_to(self.root).with_suffix("").as_posix()] = got
            return found
        if self.root.exists():
            shutil.rmtree(self.root)
        self.root.mkdir(parents=True)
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
