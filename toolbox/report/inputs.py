"""Checks of the study report's inputs from the other commands (``--errata``, ``--linearization``,
``--verify-report``).

The files are data written by ``python -m derivation`` (``errata.json``) and ``python -m toolbox
linearize`` (``linearization.json``), but a user may point the report at any file.  Each
check walks the parsed JSON and returns **every** problem as a sentence naming the place in
the file (``entry 3: "verdict" missing``, ``scenarios[0].loops.kinematic.samples[2].wn_range:
must be a pair of numbers, got 5``), so the caller can raise one
:class:`~toolbox.errors.UsageError` naming the file; an empty list means the document has
what the report reads.  At most :data:`MAX_LISTED` problems are listed, then a count of the
rest.

What is required (what :mod:`toolbox.report.study` reads, nothing more):

* errata: a non-empty list of objects (or an object holding one, under ``"errata"`` or
  ``"entries"``), each with the strings ``model``, ``equation``, ``quantity``, ``verdict``
  (one of :data:`VERDICTS`) and ``explanation``;
* linearization: an object with a list ``scenarios``; each scenario an object with a string
  ``scenario`` and an object ``loops``; each loop an object with a list ``samples``; each
  sample an object with the numbers ``max_real`` and ``min_zeta``, ``wn_range`` a pair of
  numbers, and the boolean ``stable``;
* verify report (linked, not read, by the report): the ``verify.json`` that ``python -m toolbox
  verify`` writes beside its ``verify.md``: an object with ``format`` = :data:`VERIFY_FORMAT`,
  a non-empty list ``checks`` of objects, each with the string ``controller`` and the string
  ``verdict``, and the lists ``trajectories`` and ``notes``; and the linked ``verify.md``
  non-empty UTF-8 text (:func:`verify_report_problems`).
"""
from __future__ import annotations

from collections.abc import Mapping
from typing import Any

__all__ = ["MAX_LISTED", "VERDICTS", "ERRATA_FIELDS", "VERIFY_FORMAT", "errata_rows", "errata_problems",
           "linearization_problems", "verify_document_problems", "verify_report_problems"]

#: ``format`` of the ``verify.json`` that ``python -m toolbox verify`` writes
VERIFY_FORMAT = "nhbot-lyapunov-verify/1"

#: verdicts ``python -m derivation`` writes
VERDICTS = ("matches", "differs", "holds-only-if", "inconsistent")
#: string fields of an errata entry that the report reads
ERRATA_FIELDS = ("model", "equation", "quantity", "verdict", "explanation")
MAX_LISTED = 12


def _kind(value: Any) -> str:
    if value is None:
        return "null"
    if isinstance(value, bool):
        return "a boolean"
    if isinstance(value, (int, float)):
        return f"the number {value!r}"
    if isinstance(value, str):
        text = value if len(value) <= 40 else value[:37] + "..."
        return f"the string {text!r}"
    if isinstance(value, list):
        return f"a list of {len(value)}"
    if isinstance(value, Mapping):
        return "an object"
    return type(value).__name__


def _got(obj: Mapping, key: str) -> str:
    return _kind(obj[key]) if key in obj else "nothing (missing)"


def _capped(problems: list[str]) -> list[str]:
    if len(problems) <= MAX_LISTED:
        return problems
    return problems[:MAX_LISTED] + [f"... and {len(problems) - MAX_LISTED} more problems"]


def errata_rows(raw: Any) -> list | None:
    """The list of entries in a parsed errata document (the document itself, or the list held
    under ``"errata"`` / ``"entries"``), None when there is none."""
    if isinstance(raw, list):
        return raw
    if isinstance(raw, Mapping):
        for key in ("errata", "entries"):
            if isinstance(raw.get(key), list):
                return raw[key]
    return None


def errata_problems(raw: Any) -> list[str]:
    """Every problem of a parsed ``errata.json`` (see the module docstring)."""
    rows = errata_rows(raw)
    if rows is None:
        return [f"not a list of errata entries (got {_kind(raw)}; python -m derivation writes a list of objects)"]
    if not rows:
        return ["holds no errata entries (python -m derivation writes one per printed equation and model)"]
    problems: list[str] = []
    for i, row in enumerate(rows, 1):
        if not isinstance(row, Mapping):
            problems.append(f"entry {i}: must be an object, got {_kind(row)}")
            continue
        missing = [k for k in ERRATA_FIELDS if k not in row]
        if missing:
            problems.append(f"entry {i}: missing {', '.join(repr(k) for k in missing)}")
        wrong = [f"{k!r} must be a string, got {_kind(row[k])}" for k in ERRATA_FIELDS
                 if k in row and not isinstance(row[k], str)]
        problems += [f"entry {i}: {w}" for w in wrong]
        verdict = row.get("verdict")
        if isinstance(verdict, str) and verdict not in VERDICTS:
            problems.append(f"entry {i}: unknown verdict {verdict!r}; valid: {', '.join(VERDICTS)}")
    return _capped(problems)


def _number(value: Any) -> bool:
    return isinstance(value, (int, float)) and not isinstance(value, bool)


def linearization_problems(raw: Any) -> list[str]:
    """Every problem of a parsed ``linearization.json`` (see the module docstring)."""
    if not isinstance(raw, Mapping):
        return [f"must be an object with a list 'scenarios' (python -m toolbox linearize writes one), got {_kind(raw)}"]
    scenarios = raw.get("scenarios")
    if not isinstance(scenarios, list):
        return [f"'scenarios' must be a list, got {_got(raw, 'scenarios')}"]
    problems: list[str] = []
    for i, sc in enumerate(scenarios):
        where = f"scenarios[{i}]"
        if not isinstance(sc, Mapping):
            problems.append(f"{where}: must be an object, got {_kind(sc)}")
            continue
        if not isinstance(sc.get("scenario"), str):
            problems.append(f"{where}.scenario: must be a string, got {_got(sc, 'scenario')}")
        loops = sc.get("loops")
        if not isinstance(loops, Mapping):
            problems.append(f"{where}.loops: must be an object (loop name -> loop), got {_got(sc, 'loops')}")
            continue
        for name, loop in loops.items():
            lw = f"{where}.loops.{name}"
            samples = loop.get("samples") if isinstance(loop, Mapping) else None
            if not isinstance(samples, list):
                got = _kind(loop) if not isinstance(loop, Mapping) else "'samples' " + _got(loop, "samples")
                problems.append(f"{lw}: must be an object with a list 'samples', got {got}")
                continue
            for j, s in enumerate(samples):
                sw = f"{lw}.samples[{j}]"
                if not isinstance(s, Mapping):
                    problems.append(f"{sw}: must be an object, got {_kind(s)}")
                    continue
                for key in ("max_real", "min_zeta"):
                    if not _number(s.get(key)):
                        problems.append(f"{sw}.{key}: must be a number, got {_got(s, key)}")
                wn = s.get("wn_range")
                if not (isinstance(wn, list) and len(wn) == 2 and all(_number(w) for w in wn)):
                    problems.append(f"{sw}.wn_range: must be a pair of numbers, got {_got(s, 'wn_range')}")
                if not isinstance(s.get("stable"), bool):
                    problems.append(f"{sw}.stable: must be true or false, got {_got(s, 'stable')}")
    return _capped(problems)


def verify_document_problems(raw: Any) -> list[str]:
    """Every problem of a parsed ``verify.json`` (see the module docstring)."""
    if not isinstance(raw, Mapping):
        return [f"must be an object with format {VERIFY_FORMAT!r} (python -m toolbox verify writes one), "
                f"got {_kind(raw)}"]
    problems: list[str] = []
    if raw.get("format") != VERIFY_FORMAT:
        problems.append(f"'format' must be {VERIFY_FORMAT!r}, got {_got(raw, 'format')}")
    checks = raw.get("checks")
    if not isinstance(checks, list) or not checks:
        problems.append(f"'checks' must be a non-empty list of objects, got {_got(raw, 'checks')}")
        checks = []
    for i, c in enumerate(checks):
        if not isinstance(c, Mapping):
            problems.append(f"checks[{i}]: must be an object, got {_kind(c)}")
            continue
        for key in ("controller", "verdict"):
            if not isinstance(c.get(key), str):
                problems.append(f"checks[{i}].{key}: must be a string, got {_got(c, key)}")
    for key in ("trajectories", "notes"):
        if not isinstance(raw.get(key), list):
            problems.append(f"'{key}' must be a list, got {_got(raw, key)}")
    return _capped(problems)


def verify_report_problems(path) -> tuple[list[str], "object | None"]:
    """``(problems, path to link)`` of the verify report named by ``path``: ``NAME.md`` or
    ``NAME.json`` of the pair ``python -m toolbox verify`` writes (``verify.md``, ``verify.json``);
    the other file of the pair is looked up beside it, and the ``.md`` is linked.  Problems
    name the file; none means the pair is one that ``verify`` wrote."""
    import json  # noqa: PLC0415
    from pathlib import Path  # noqa: PLC0415

    path = Path(path)
    doc = path.with_suffix(".json")
    md = path.with_suffix(".md")
    problems: list[str] = []
    if path.suffix not in (".md", ".json"):
        problems.append(f"{path}: not verify's report (give its verify.md, or its verify.json)")
    if not doc.is_file():
        problems.append(f"{doc}: missing (python -m toolbox verify writes verify.json beside verify.md: the "
                        "report linked must be one it wrote)")
    else:
        try:
            raw = json.loads(doc.read_text(encoding="utf-8"), parse_constant=_refuse_constant)
        except (OSError, UnicodeDecodeError, ValueError, RecursionError) as exc:
            problems.append(f"{doc}: not a JSON document ({exc})")
        else:
            problems += [f"{doc}: {p}" for p in verify_document_problems(raw)]
    if not md.is_file():
        problems.append(f"{md}: missing (the verify report to link)")
    else:
        try:
            text = md.read_text(encoding="utf-8")
        except (OSError, UnicodeDecodeError) as exc:
            problems.append(f"{md}: not UTF-8 text ({exc})")
        else:
            if not text.strip():
                problems.append(f"{md}: empty")
    return problems, (None if problems else md)


def _refuse_constant(name: str):
    raise ValueError(f"{name} is not JSON (a non-finite number)")
