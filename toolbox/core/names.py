"""Names from data as file names and identifiers: a name is data, never a path component as given.

A scenario's or campaign's ``name``, a model's name, a ``--basename``: text a user (or a
shared file) chose.  Wherever such a name becomes part of a file name or of a generated
function's name it goes through one of these two functions:

:func:`file_stem`
    a safe file-name component: ASCII letters, digits, ``_``, ``-`` and ``.`` only, not
    starting with ``.`` or ``-``, at most :data:`MAX_STEM` characters.  A name that is
    already one is kept as it is (``line``, ``paper-wheels``: file names do not change); any
    other (``../../x``, ``a/b``, ``ï``, ``""``, 300 characters) becomes its safe
    characters plus ``-`` and 10 hex digits of the SHA-256 of the name, so that two
    different names never share a file.
:func:`identifier`
    a C / CasADi function-name fragment (:func:`is_identifier`): an ASCII letter first, then
    letters, digits and single underscores, no trailing ``_`` (it is joined to others with
    ``_``; CasADi refuses ``__``, a leading ``_`` and ``null``/``jac``/``hess``), at most
    :data:`MAX_IDENT` characters.  The historic mapping of a model name
    (``paper-wheels`` -> ``paper_wheels``, a handle ``pioneer@1a2b`` -> ``pioneer_1a2b``) is
    kept where it already gives a valid name; anything else gets the digest suffix.
"""
from __future__ import annotations

import hashlib
import re

__all__ = ["file_stem", "identifier", "is_identifier", "MAX_STEM", "MAX_IDENT"]

MAX_STEM = 80
MAX_IDENT = 64
_STEM_OK = re.compile(r"[A-Za-z0-9_][A-Za-z0-9_.-]*\Z")
_CASADI_RESERVED = {"null", "jac", "hess"}
_IDENT_OK = re.compile(r"[A-Za-z](_?[A-Za-z0-9])*\Z")


def _digest(text: str) -> str:
    return hashlib.sha256(text.encode("utf-8", "surrogatepass")).hexdigest()[:10]


def file_stem(name: str, *, max_len: int = MAX_STEM) -> str:
    """``name`` as a safe file-name component (see the module doc)."""
    text = str(name)
    if _STEM_OK.match(text) and len(text) <= max_len and ".." not in text:
        return text
    slug = re.sub(r"[^A-Za-z0-9_.-]+", "_", text)
    slug = re.sub(r"\.{2,}", ".", slug).lstrip(".-")[: max_len - 11].rstrip(".")
    return f"{slug}-{_digest(text)}" if slug else f"n-{_digest(text)}"


def identifier(name: str, *, max_len: int = MAX_IDENT) -> str:
    """``name`` as a C / CasADi identifier fragment (see the module doc)."""
    text = str(name)
    mapped = "".join(ch if (ch.isascii() and ch.isalnum()) or ch == "_" else "_" for ch in text)
    if not mapped[:1].isalpha():
        mapped = f"m_{mapped}"
    historic = re.fullmatch(r"[A-Za-z0-9_.@-]+", text) is not None
    if historic and is_identifier(mapped, max_len=max_len):
        return mapped
    slug = re.sub(r"_+", "_", mapped)[: max_len - 11].rstrip("_")
    return f"{slug}_{_digest(text)}"


def is_identifier(text: str, *, max_len: int = MAX_IDENT) -> bool:
    """Whether ``text`` is a name CasADi and C take, and that joins others with ``_``: an ASCII
    letter first, then letters, digits and single underscores, no ``_`` at the end, not
    ``null``/``jac``/``hess``, at most ``max_len`` characters."""
    return (isinstance(text, str) and len(text) <= max_len and _IDENT_OK.match(text) is not None
            and text.lower() not in _CASADI_RESERVED)
