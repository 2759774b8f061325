"""When is a regenerated output "the same" as the committed one?  One rule per kind of file.

The toolbox's numbers are reproducible bit for bit on one machine, but not across CPU families:
OpenBLAS picks its kernels by CPU (Haswell vs SkylakeX summation orders in LAPACK's eigenvalue and
Riccati solvers), NumPy dispatches some ufuncs by SIMD features, and a last-bit difference that enters
a simulation moves a trajectory by ~1e-15 relative and a finite-difference statistic by more.  Where the
dependence was cheap to remove it was removed (``toolbox.core.portable``, generated C without FMA or
``-march=native``).  What remains is made harmless here: :class:`~toolbox.core.outputs.OutputSet` keeps a
file that already exists when the new one is *equivalent* to it under this module's rule, so
regenerating the committed reports on another machine leaves ``git status`` clean, and says so.

The rules (``equivalent(name, old, new)``; identical bytes are always equivalent):

* **JSON** (``.json``): the same text outside the numbers (layout, a trailing newline), the same
  structure (same keys in the same order, same list lengths), the
  same strings, booleans, nulls and integers, and every float within :data:`RTOL` relative
  (``|a - b| <= RTOL * max(|a|, |b|)``).  In a *numeric array* (a list whose items are all numbers or
  numeric arrays: a vector, a matrix, a list of poles) the scale is the array's largest magnitude,
  ``|a - b| <= RTOL * max(|a|, |b|, max |array|)``: an entry that is zero up to rounding next to
  entries of order one (a gain matrix's 1e-16 off-diagonal) is compared at the matrix's scale, as
  ``numpy.allclose`` with ``atol`` from the norm would.  An integer is never equal to a float.
* **CSV** (``.csv``): the same text outside the numbers, the same rows and cells; a cell that parses as a number in both files is
  compared as in JSON, any other cell exactly.
* **Rendered text** (``.md``, ``.html``, ``.svg``, ``.txt``): the same text outside numbers; the
  numbers as written (``-0.1234``, ``5.2e-07``, ``1,200``) are equal, or within :data:`RTOL`, or
  (numbers written with a decimal point or an exponent) differ by at most one unit in the
  last digit written (a rounding flip of a value that
  sits on a display boundary; the machine-readable JSON next to the report carries the full value and
  is held to :data:`RTOL`).  Images embedded as ``data:image/png;base64`` are compared by the PNG rule.
* **PNG** (``.png``): the same size, mode and text chunks (the toolbox writes a digest of every
  string drawn in a figure into its metadata, so a changed label, title or tick is always a change),
  and at most :data:`PNG_MAX_PIXEL_FRACTION` of the pixels different with an RMS difference of at most
  :data:`PNG_MAX_RMS` (0–255 scale), the kind of test matplotlib's own image comparison uses.  A curve
  moved by 1e-15 relative changes a few hundred antialiased edge pixels; a curve that moved visibly
  changes thousands.
* **Parquet** (``.parquet``, when pyarrow is installed): the same schema (names, types, metadata)
  and rows; float columns by the JSON rule for floats (each value on its own), others exactly.
* Anything else (``.npz``, ``.so``, ...): identical bytes only.

A file that cannot be parsed as its kind is simply not equivalent (the new one is written).
"""
from __future__ import annotations

import base64
import csv
import io
import json
import math
import re
from pathlib import PurePath
from typing import Any

__all__ = ["RTOL", "PNG_MAX_PIXEL_FRACTION", "PNG_MAX_RMS", "equivalent", "json_equivalent", "numbers_close",
           "describe_rule"]

#: relative tolerance of two floats that count as the same number: above the spread that BLAS kernels
#: give LAPACK's results (~1e-13 relative, and ~sqrt(eps) = 1.5e-8 times the conditioning for a
#: repeated eigenvalue: 3e-9 measured on a double closed-loop pole of the LQR design), far below any
#: difference that a report's reader could see or a scientific conclusion could rest on
RTOL = 1e-8
#: an image is the same when at most this share of its pixels differ ...
PNG_MAX_PIXEL_FRACTION = 1e-3
#: ... and the root-mean-square difference over all channels is at most this (0-255 scale)
PNG_MAX_RMS = 1.0

_TEXT_SUFFIXES = {".md", ".html", ".htm", ".svg", ".txt"}
_NUMBER = re.compile(r"(?<![\w.])[-+]?(?:\d{1,3}(?:,\d{3})+|\d+)(?:\.\d+)?(?:[eE][-+]?\d+)?(?![\w])")
_DATA_PNG = re.compile(r"data:image/png;base64,([A-Za-z0-9+/=]+)")


def describe_rule() -> str:
    """One line for a command's output: what "unchanged" means."""
    return (f"every number within {RTOL:g} relative (text: or one unit in the last printed digit), "
            f"figures with the same text and <= {100 * PNG_MAX_PIXEL_FRACTION:g} % of pixels different")


def numbers_close(a: float, b: float, rtol: float = RTOL, scale: float = 0.0) -> bool:
    """``a == b`` (NaN equal to NaN, infinities by sign), or within ``rtol`` relative to the larger of
    ``|a|``, ``|b|`` and ``scale``."""
    if a == b:
        return True
    if math.isnan(a) or math.isnan(b):
        return math.isnan(a) and math.isnan(b)
    if math.isinf(a) or math.isinf(b):
        return False
    return abs(a - b) <= rtol * max(abs(a), abs(b), scale)


def equivalent(name: str | PurePath, old: bytes, new: bytes) -> bool:
    """Whether ``new`` may be replaced by ``old`` (the file already in place) under the rule of
    ``name``'s kind (see the module doc)."""
    if old == new:
        return True
    suffix = PurePath(name).suffix.lower()
    try:
        if suffix == ".json":
            a, b = old.decode("utf-8"), new.decode("utf-8")
            return _same_skeleton(a, b) and _json_equal(json.loads(a), json.loads(b))
        if suffix == ".csv":
            a, b = old.decode("utf-8"), new.decode("utf-8")
            return _same_skeleton(a, b) and _csv_equal(a, b)
        if suffix in _TEXT_SUFFIXES:
            return _text_equal(old.decode("utf-8"), new.decode("utf-8"))
        if suffix == ".png":
            return _png_equal(old, new)
        if suffix == ".parquet":
            return _parquet_equal(old, new)
    except (ValueError, UnicodeDecodeError, OSError, SyntaxError, ImportError):
        return False
    return False


# ----------------------------------------------------------------------------- JSON and CSV
def _same_skeleton(a: str, b: str) -> bool:
    """The same text outside the numbers: a change of layout (indentation, a trailing newline, key
    order, quoting) is a change of the file, only the numbers' last digits may differ."""
    return _NUMBER.split(a) == _NUMBER.split(b)


def json_equivalent(a: Any, b: Any) -> bool:
    """The JSON rule on parsed documents (plain ``dict``/``list``/numbers, as :func:`json.loads` gives):
    what a test compares a fresh computation with a committed file by."""
    return _json_equal(a, b)


def _numeric_scale(a: list) -> float | None:
    """The largest finite magnitude in ``a`` if ``a`` is a numeric array (items: numbers, None for a
    non-finite entry, or numeric arrays), else None."""
    best = 0.0
    for x in a:
        if isinstance(x, bool):
            return None
        if isinstance(x, (int, float)):
            if math.isfinite(x):
                best = max(best, abs(x))
        elif isinstance(x, list):
            s = _numeric_scale(x)
            if s is None:
                return None
            best = max(best, s)
        elif x is not None:
            return None
    return best


def _json_equal(a: Any, b: Any, scale: float = 0.0) -> bool:
    if type(a) is not type(b):
        return False
    if isinstance(a, dict):
        return list(a) == list(b) and all(_json_equal(a[k], b[k]) for k in a)
    if isinstance(a, list):
        if len(a) != len(b):
            return False
        if not scale:
            sa, sb = _numeric_scale(a), _numeric_scale(b)
            scale = max(sa, sb) if sa is not None and sb is not None else 0.0
        return all(_json_equal(x, y, scale) for x, y in zip(a, b))
    if isinstance(a, float):
        return numbers_close(a, b, scale=scale)
    return a == b


def _as_number(cell: str) -> float | None:
    try:
        return float(cell)
    except ValueError:
        return None


def _csv_equal(a: str, b: str) -> bool:
    ra, rb = list(csv.reader(io.StringIO(a))), list(csv.reader(io.StringIO(b)))
    if len(ra) != len(rb):
        return False
    for row_a, row_b in zip(ra, rb):
        if len(row_a) != len(row_b):
            return False
        for x, y in zip(row_a, row_b):
            if x == y:
                continue
            fx, fy = _as_number(x), _as_number(y)
            if fx is None or fy is None or not numbers_close(fx, fy):
                return False
    return True


# ----------------------------------------------------------------------------- rendered text
def _split_images(text: str) -> tuple[str, list[str]]:
    images: list[str] = []

    def keep(m: re.Match) -> str:
        images.append(m.group(1))
        return "data:image/png;base64,@IMAGE@"
    return _DATA_PNG.sub(keep, text), images


def _last_digit_unit(token: str) -> float:
    """The value of one unit in the last digit written in ``token`` (``"0.123"`` -> 1e-3)."""
    mant, _, exp = token.replace(",", "").lower().partition("e")
    decimals = len(mant.split(".", 1)[1]) if "." in mant else 0
    return 10.0 ** (int(exp or 0) - decimals)


def _text_numbers_close(x: str, y: str) -> bool:
    fx, fy = float(x.replace(",", "")), float(y.replace(",", ""))
    if numbers_close(fx, fy):
        return True
    if not any(c in t for t in (x, y) for c in ".eE"):  # integers (counts, sizes) are exact
        return False
    unit = max(_last_digit_unit(x), _last_digit_unit(y))
    # one unit in the last written digit, with a margin for the decimal -> binary conversion
    return abs(fx - fy) <= unit * (1 + 1e-9)


def _text_equal(a: str, b: str) -> bool:
    a, images_a = _split_images(a)
    b, images_b = _split_images(b)
    if len(images_a) != len(images_b):
        return False
    parts_a, parts_b = _NUMBER.split(a), _NUMBER.split(b)
    if parts_a != parts_b:  # the text between the numbers, and the count of numbers
        return False
    nums_a, nums_b = _NUMBER.findall(a), _NUMBER.findall(b)
    if not all(x == y or _text_numbers_close(x, y) for x, y in zip(nums_a, nums_b)):
        return False
    return all(x == y or _png_equal(base64.b64decode(x), base64.b64decode(y)) for x, y in zip(images_a, images_b))


# ----------------------------------------------------------------------------- images
def _png_equal(a: bytes, b: bytes) -> bool:
    import numpy as np  # noqa: PLC0415
    from PIL import Image  # noqa: PLC0415  (matplotlib's own dependency)

    with Image.open(io.BytesIO(a)) as ia, Image.open(io.BytesIO(b)) as ib:
        if ia.size != ib.size or ia.mode != ib.mode:
            return False
        if dict(ia.text) != dict(ib.text):  # type: ignore[attr-defined]
            return False
        pa = np.asarray(ia.convert("RGBA"), dtype=np.int16)
        pb = np.asarray(ib.convert("RGBA"), dtype=np.int16)
    diff = np.abs(pa - pb)
    changed = int(np.count_nonzero(diff.max(axis=2)))
    if changed > PNG_MAX_PIXEL_FRACTION * diff.shape[0] * diff.shape[1]:
        return False
    rms = float(np.sqrt(np.mean(diff.astype(np.float64) ** 2)))
    return rms <= PNG_MAX_RMS


# ----------------------------------------------------------------------------- tables
def _parquet_equal(a: bytes, b: bytes) -> bool:
    import numpy as np  # noqa: PLC0415
    import pyarrow as pa  # noqa: PLC0415
    import pyarrow.parquet as pq  # noqa: PLC0415

    ta, tb = pq.read_table(pa.BufferReader(a)), pq.read_table(pa.BufferReader(b))
    if not ta.schema.equals(tb.schema, check_metadata=True) or ta.num_rows != tb.num_rows:
        return False
    for name in ta.column_names:
        ca, cb = ta.column(name), tb.column(name)
        if ca.equals(cb):
            continue
        if not pa.types.is_floating(ca.type):
            return False
        x = ca.to_numpy(zero_copy_only=False).astype(np.float64)
        y = cb.to_numpy(zero_copy_only=False).astype(np.float64)
        same = (x == y) | (np.isnan(x) & np.isnan(y))
        with np.errstate(invalid="ignore"):
            close = np.abs(x - y) <= RTOL * np.maximum(np.abs(x), np.abs(y))
        if not np.all(same | close):
            return False
    return True
